//! `glimpse`: the command line. `main` parses flags and hands them to [`glimpse_cli::run`].
use clap::Parser;

fn main() -> std::process::ExitCode {
    glimpse_cli::run(glimpse_cli::Cli::parse())
}
