//! The `glimpse` command line, the one crate that uses both the coordinator library and the
//! worker library: `glimpse run` starts both in one process, `glimpse serve` the coordinator
//! (handing it the workers' renderer for the exposure probe), `glimpse render`/`aqm` call the
//! kernels directly. Each subcommand lives in its own module; this one only dispatches.
//! [`report`] draws a finished job's plots with [`plot`].

use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub mod aqm;
pub mod bench;
pub mod client;
pub mod example;
pub mod export;
pub mod logging;
pub mod plot;
pub mod render;
pub mod report;
pub mod serve;

#[derive(Debug, Parser)]
#[command(
    name = "glimpse",
    version,
    about = "Perceptually guided distributed animation rendering"
)]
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
    Run(client::RunArgs),
    /// Serve the coordinator.
    Serve(serve::ServeArgs),
    /// Submit a job to a coordinator.
    Submit(client::SubmitArgs),
    /// Watch a job's progress and logs.
    Watch(client::WatchArgs),
    /// Show one job or all jobs.
    Status(client::StatusArgs),
    /// Cancel a job.
    Cancel(client::CancelArgs),
    /// List the workers a coordinator knows.
    Workers(client::WorkersArgs),
    /// Write a succeeded job's frames from the coordinator as an animated PNG, an MP4 or PNGs.
    Export(export::ExportArgs),
    /// Run a worker (the same as `glimpse-worker …`; `glimpse run` uses it when the separate
    /// binary is not built).
    #[command(hide = true)]
    Worker {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
}

pub fn run(cli: Cli) -> ExitCode {
    if let Command::Worker { args } = cli.command {
        // The worker sets up its own logging.
        let argv = std::iter::once(std::ffi::OsString::from("glimpse-worker")).chain(args);
        return glimpse_worker::daemon::main_from(argv);
    }
    logging::init(cli.log_format);
    let result = match cli.command {
        Command::Render(args) => render::run(args),
        Command::Example(args) => example::run(args),
        Command::Aqm(args) => aqm::run(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Run(args) => client::run_local(args),
        Command::Serve(args) => serve::serve(args),
        Command::Submit(args) => client::submit(args),
        Command::Watch(args) => client::watch(args),
        Command::Status(args) => client::status(args),
        Command::Cancel(args) => client::cancel(args),
        Command::Workers(args) => client::workers(args),
        Command::Export(args) => export::run(args),
        Command::Worker { .. } => unreachable!("handled above"),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
