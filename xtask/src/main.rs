//! `cargo xtask`: the project's command line. One module per subcommand; run
//! `cargo xtask --help` for the list.

mod bench;
mod bpg;
mod domains;
mod estimate;
mod exact_mse;
mod ground_truth;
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
    /// Estimate a policy's value from logged trajectories (JSON Lines).
    Estimate(estimate::Args),
    /// Measure environment steps per second during BPG against a bare loop.
    Bench(bench::Args),
    /// The true value of a policy: exact on the gridworlds, Monte Carlo otherwise.
    GroundTruth(ground_truth::Args),
    /// Train the shipped evaluation policies (REINFORCE, TRPO); --check verifies them.
    TrainPolicies(train_policies::Args),
    /// The exact per-trajectory MSE of IS, PDIS or DR under a behavior policy (gridworlds).
    ExactMse(exact_mse::Args),
    /// The best softmax behavior policy by descent on the exact MSE (gridworlds).
    BestBehavior(exact_mse::BestArgs),
    /// One behavior policy search run (BPG, PDIS-BPG, DR-BPG, Oracle-CEM or MC).
    Bpg(bpg::Args),
    /// Reproduce the paper's experiments and write a report.
    Reproduce(reproduce::Args),
    /// Combine the output folders of sharded `reproduce --shard I/N` runs.
    Merge(reproduce::MergeArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Estimate(args) => estimate::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::GroundTruth(args) => ground_truth::run(&args),
        Command::TrainPolicies(args) => train_policies::run(&args),
        Command::Bpg(args) => bpg::run(&args),
        Command::ExactMse(args) => exact_mse::run(&args),
        Command::BestBehavior(args) => exact_mse::best(&args),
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
