//! The `bps` binary: parses the command line and runs the command (see the crate's README).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = bps_cli::Cli::parse();
    bps_cli::report(cli.command.run())
}
