//! # bps-cli
//!
//! The `bps` command line (`cargo install --path crates/bps-cli`): off-policy estimates from
//! logged trajectories, the true value of a policy, the exact MSE oracle of the paper's
//! gridworlds or of a user's tabular MDP with its best softmax behavior policy, and the
//! variance-optimal time-dependent behavior policy (`design`). The README lists every command
//! with an example.
//!
//! This library is the binary's implementation, shared with the workspace's `cargo xtask`
//! (which forwards the same commands and reuses [`domains`]); its errors are `anyhow` messages
//! for a terminal, not a library API. Library users read logged data with [`ope_data`].
//!
//! - [`Cli`] and [`Command`]: the parsed command line; [`Command::run`] runs one.
//! - [`domains`]: the names of domains and policies (`gridworld`, `pi1`, a policy file) and
//!   their evaluation, exact or by Monte Carlo; [`shipped`]: the evaluation policies, embedded.
//! - [`tabular`]: the tabular problems of the exact commands (`--domain` or `--mdp FILE`) and
//!   the policies that fit them.
//! - [`ask_tell`]: `bps ask` and `bps tell`, a search whose batches run in the user's system.
//! - [`report`]: prints an error as one line, each cause once.

/// `println!` that returns a [`output::StdoutError`] instead of panicking when standard output
/// cannot be written (a full disk, a closed pipe): `outln!("{x}")?;`.
#[macro_export]
macro_rules! outln {
    () => {
        $crate::output::write_line(format_args!(""))
    };
    ($($arg:tt)*) => {
        $crate::output::write_line(format_args!($($arg)*))
    };
}

pub mod args;
pub mod ask_tell;
pub mod bpg;
pub mod design;
pub mod domains;
pub mod estimate;
pub mod exact_mse;
pub mod ground_truth;
pub mod intervals;
pub mod output;
pub mod progress;
pub mod search;
pub mod shipped;
pub mod tabular;

use std::process::ExitCode;

/// The user-facing commands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Estimate a policy's value from logged trajectories (JSON Lines).
    Estimate(estimate::Args),
    /// The true value of a policy: exact on the gridworlds, Monte Carlo otherwise.
    GroundTruth(ground_truth::Args),
    /// The exact per-trajectory MSE of IS, PDIS or DR under a behavior policy (gridworlds or
    /// an MDP file).
    ExactMse(exact_mse::Args),
    /// The best softmax behavior policy by descent on the exact MSE (gridworlds or an MDP file).
    BestBehavior(exact_mse::BestArgs),
    /// The variance-optimal time-dependent behavior policy for PDIS or DR, in closed form
    /// (gridworlds or an MDP file).
    Design(design::Args),
    /// One behavior policy search run (BPG, PDIS-BPG, DR-BPG, Oracle-CEM or MC).
    Bpg(bpg::Args),
    /// Ask/tell, step 1: write the behavior policy to run next in your own system (--init
    /// creates the search's state file).
    Ask(ask_tell::AskArgs),
    /// Ask/tell, step 2: tell the search the batch you ran (JSON Lines) and print the
    /// estimate so far.
    Tell(ask_tell::TellArgs),
}

impl Command {
    /// Runs the command, printing its result on standard output.
    pub fn run(&self) -> anyhow::Result<()> {
        match self {
            Self::Estimate(args) => estimate::run(args),
            Self::GroundTruth(args) => ground_truth::run(args),
            Self::ExactMse(args) => exact_mse::run(args),
            Self::BestBehavior(args) => exact_mse::best(args),
            Self::Design(args) => design::run(args),
            Self::Bpg(args) => bpg::run(args),
            Self::Ask(args) => ask_tell::ask(args),
            Self::Tell(args) => ask_tell::tell(args),
        }
    }
}

/// The `bps` command line.
#[derive(clap::Parser)]
#[command(
    name = "bps",
    version,
    about = "Data-efficient off-policy evaluation: estimates from logged data, ground truth, \
             and the exact MSE of behavior policies"
)]
pub struct Cli {
    /// The command to run.
    #[command(subcommand)]
    pub command: Command,
}

/// The exit code of a command's result; an error is printed on standard error as one line,
/// `error: ` and its causes, each cause once (a cause that repeats what was already said, such
/// as an I/O error quoted by the error above it, is left out). A closed pipe on standard output
/// (`bps … | head`) ends the command quietly with status 141, as SIGPIPE ends standard Unix
/// tools (128 + 13).
pub fn report(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) if output::is_closed_pipe(&error) => ExitCode::from(141),
        Err(error) => {
            eprintln!("error: {}", error_message(&error));
            ExitCode::FAILURE
        }
    }
}

/// The chain of causes of `error`, joined by `: `, without the ones already contained in the
/// text before them.
pub fn error_message(error: &anyhow::Error) -> String {
    let mut message = String::new();
    for cause in error.chain() {
        let text = cause.to_string();
        if message.contains(&text) {
            continue;
        }
        if !message.is_empty() {
            message.push_str(": ");
        }
        message.push_str(&text);
    }
    message
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cause_already_quoted_is_not_repeated() {
        let io = std::io::Error::from_raw_os_error(21);
        let quoted = ope_policies::Error::Io {
            action: "write",
            path: "/tmp".into(),
            source: io,
        };
        let error = anyhow::Error::new(quoted).context("cannot save the best behavior policy");
        assert_eq!(
            error_message(&error),
            "cannot save the best behavior policy: cannot write /tmp: Is a directory (os error 21)"
        );
        let chained = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_message(&chained), "outer: inner");
    }
}
