//! `cargo xtask`: the project's command line. One module per subcommand; run
//! `cargo xtask --help` for the list.

mod estimate;
mod reproduce;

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
    /// Reproduce the paper's experiments and write a report.
    Reproduce(reproduce::Args),
    /// Combine the output folders of sharded `reproduce --shard I/N` runs.
    Merge(reproduce::MergeArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Estimate(args) => estimate::run(&args),
        Command::Reproduce(args) => reproduce::run(&args),
        Command::Merge(args) => reproduce::merge(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
