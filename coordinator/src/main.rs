//! `glimpse`: the command line. `main` parses flags and hands them to [`glimpse_coordinator::cli::run`].
use clap::Parser;

fn main() -> std::process::ExitCode {
    glimpse_coordinator::cli::run(glimpse_coordinator::cli::Cli::parse())
}
