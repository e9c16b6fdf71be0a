//! `cargo xtask`: the project's own work (reproduce, merge, bench, train-policies, coverage) and,
//! forwarded to the same code as the `bps` command line, the user-facing commands (estimate,
//! ground-truth, bpg, exact-mse, best-behavior). One module per subcommand; run
//! `cargo xtask --help` for the list.

mod bench;
mod coverage;
mod domains;
mod plot;
mod progress;
mod reproduce;
mod train_policies;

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
    /// The `bps` command line's commands, by the same names.
    #[command(flatten)]
    User(bps_cli::Command),
    /// Measure BPG's environment steps per second against the minimal loop, in and out of process.
    Bench(bench::Args),
    /// Train the shipped evaluation policies (REINFORCE, TRPO); --check verifies them.
    TrainPolicies(train_policies::Args),
    /// Reproduce the paper's experiments and write a report.
    Reproduce(reproduce::Args),
    /// Combine the output folders of sharded `reproduce --shard I/N` runs.
    Merge(reproduce::MergeArgs),
    /// Measure how often each interval method covers the exact value on the gridworlds.
    Coverage(coverage::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::User(command) => command.run(),
        Command::Bench(args) => bench::run(&args),
        Command::TrainPolicies(args) => train_policies::run(&args),
        Command::Reproduce(args) => reproduce::run(&args),
        Command::Merge(args) => reproduce::merge(&args),
        Command::Coverage(args) => coverage::run(&args),
    };
    bps_cli::report(result)
}
