//! `glimpse bench …`: benchmarks that print ratios measured in one run (docs/BENCHMARKS.md
//! holds the figures). The kernel benches (`raytrace`, `aqm`) time one kernel against its
//! bare bound; `dispatch` drives the coordinator with simulated workers; the two plan benches
//! (`walkthrough`, `dynamic`) run whole jobs through [`harness`], which owns what they share:
//! editing the job, running one configuration, the reference and the per-frame quality.

pub mod aqm;
pub mod delivered;
pub mod dispatch;
pub mod dynamic;
pub mod harness;
pub mod raytrace;
pub mod walkthrough;

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Ray-tracer throughput against bare obvhs traversal.
    Raytrace(raytrace::BenchRaytraceArgs),
    /// AQM time per pair against its FFT bound.
    Aqm(aqm::BenchAqmArgs),
    /// Dispatch throughput and lease latency through the real gRPC path.
    Dispatch(dispatch::BenchDispatchArgs),
    /// Walkthrough mode against `full`: time, CPU and quality per preset and threshold.
    Walkthrough(walkthrough::BenchWalkthroughArgs),
    /// Dynamic mode: temporal photon reuse against per-frame photons and a reference.
    Dynamic(dynamic::BenchDynamicArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Raytrace(args) => raytrace::run(args),
        BenchCommand::Aqm(args) => aqm::run(args),
        BenchCommand::Dispatch(args) => dispatch::run(args),
        BenchCommand::Walkthrough(args) => walkthrough::run(args),
        BenchCommand::Dynamic(args) => dynamic::run(args),
    }
}

/// Print worker CPU by pipeline stage per configuration (`docs/report.md`): seconds and the
/// share of the configuration's CPU, stages in the order of the pipelines.
pub fn print_cpu_by_stage(rows: &[(String, &std::collections::BTreeMap<String, f64>)]) {
    use glimpse_worker::stage::Stage;
    let present: Vec<&str> = Stage::ALL
        .iter()
        .map(|s| s.name())
        .filter(|name| rows.iter().any(|(_, by)| by.contains_key(*name)))
        .collect();
    if present.is_empty() {
        return;
    }
    println!("worker CPU by stage, s (% of the configuration's CPU):");
    for (name, by_stage) in rows {
        let total: f64 = by_stage.values().sum();
        let cells: Vec<String> = present
            .iter()
            .filter_map(|stage| {
                let s = *by_stage.get(*stage)?;
                let pct = if total > 0.0 { 100.0 * s / total } else { 0.0 };
                Some(format!("{stage} {s:.1} ({pct:.0} %)"))
            })
            .collect();
        let cells = if cells.is_empty() {
            "not split".to_string()
        } else {
            cells.join(", ")
        };
        println!("  {name}: {cells}");
    }
}
