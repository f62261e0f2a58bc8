//! The `glimpse` subcommands. Each lives in its own module; this one only dispatches.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub mod aqm;
pub mod bench;
pub mod example;
pub mod logging;
pub mod render;
pub mod service;

#[derive(Debug, Parser)]
#[command(name = "glimpse", version, about = "Perceptually guided distributed animation rendering")]
pub struct Cli {
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = logging::LogFormat::Auto)]
    pub log_format: logging::LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render one fully ray-traced frame of a scene or of a job's camera path.
    Render(render::RenderArgs),
    /// Write an example scene generated in code.
    Example(example::ExampleArgs),
    /// Compare two frames with the Animation Quality Metric.
    Aqm(aqm::AqmArgs),
    /// Benchmarks that print ratios measured in one run.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run a job end to end on this machine: a coordinator plus local workers over loopback gRPC.
    Run(service::RunArgs),
    /// Serve the coordinator.
    Serve(service::ServeArgs),
    /// Submit a job to a coordinator.
    Submit(service::SubmitArgs),
    /// Watch a job's progress and logs.
    Watch(service::WatchArgs),
    /// Show one job or all jobs.
    Status(service::StatusArgs),
    /// Cancel a job.
    Cancel(service::CancelArgs),
    /// List the workers a coordinator knows.
    Workers(service::WorkersArgs),
}

pub fn run(cli: Cli) -> ExitCode {
    logging::init(cli.log_format);
    let result = match cli.command {
        Command::Render(args) => render::run(args),
        Command::Example(args) => example::run(args),
        Command::Aqm(args) => aqm::run(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Run(args) => service::run_local(args),
        Command::Serve(args) => service::serve(args),
        Command::Submit(args) => service::submit(args),
        Command::Watch(args) => service::watch(args),
        Command::Status(args) => service::status(args),
        Command::Cancel(args) => service::cancel(args),
        Command::Workers(args) => service::workers(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
