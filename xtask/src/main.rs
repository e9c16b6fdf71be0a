//! `cargo xtask`: the project's command line. One module per subcommand; run
//! `cargo xtask --help` for the list.

mod bench;
mod estimate;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "cargo xtask",
    about = "Build, test and reproduce the bps experiments"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Estimate a policy's value from logged trajectories (JSON Lines).
    Estimate(estimate::Args),
    /// Measure environment steps per second during BPG against a bare loop.
    Bench(bench::Args),
    /// Reproduce the paper's experiments and write a report.
    Reproduce,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Estimate(args) => estimate::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Reproduce => Err(anyhow::anyhow!(
            "the experiments are not built yet: `cargo xtask reproduce` will run MC, BPG and \
             Oracle-CEM on the 4x4 gridworld (π1, π2), MC, BPG, DR and DR-BPG on the stochastic \
             gridworld, MC and BPG on cart-pole swing-up and acrobot, a step-size sweep and an \
             unbiasedness check, and write results/REPORT.md"
        )),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
