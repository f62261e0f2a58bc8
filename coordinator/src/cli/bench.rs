//! `glimpse bench …`: benchmarks that print ratios measured in one run.

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Ray-tracer throughput against bare obvhs traversal.
    Raytrace(crate::cli::render::BenchRaytraceArgs),
    /// AQM time per pair against its FFT bound.
    Aqm(crate::cli::aqm::BenchAqmArgs),
    /// Dispatch throughput and lease latency through the real gRPC path.
    Dispatch(crate::cli::serve::BenchDispatchArgs),
    /// Walkthrough mode against `full`: time, CPU and quality per preset and threshold.
    Walkthrough(crate::cli::bench_walkthrough::BenchWalkthroughArgs),
    /// Dynamic mode: temporal photon reuse against per-frame photons and a reference.
    Dynamic(crate::cli::bench_dynamic::BenchDynamicArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Raytrace(args) => crate::cli::render::bench_raytrace(args),
        BenchCommand::Aqm(args) => crate::cli::aqm::bench_aqm(args),
        BenchCommand::Dispatch(args) => crate::cli::serve::bench_dispatch(args),
        BenchCommand::Walkthrough(args) => crate::cli::bench_walkthrough::run(args),
        BenchCommand::Dynamic(args) => crate::cli::bench_dynamic::run(args),
    }
}
