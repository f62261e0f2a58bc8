//! `glimpse bench …`: benchmarks that print ratios measured in one run.

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Ray-tracer throughput against bare obvhs traversal.
    Raytrace(crate::render::BenchRaytraceArgs),
    /// AQM time per pair against its FFT bound.
    Aqm(crate::aqm::BenchAqmArgs),
    /// Dispatch throughput and lease latency through the real gRPC path.
    Dispatch(crate::serve::BenchDispatchArgs),
    /// Walkthrough mode against `full`: time, CPU and quality per preset and threshold.
    Walkthrough(crate::bench_walkthrough::BenchWalkthroughArgs),
    /// Dynamic mode: temporal photon reuse against per-frame photons and a reference.
    Dynamic(crate::bench_dynamic::BenchDynamicArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Raytrace(args) => crate::render::bench_raytrace(args),
        BenchCommand::Aqm(args) => crate::aqm::bench_aqm(args),
        BenchCommand::Dispatch(args) => crate::serve::bench_dispatch(args),
        BenchCommand::Walkthrough(args) => crate::bench_walkthrough::run(args),
        BenchCommand::Dynamic(args) => crate::bench_dynamic::run(args),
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
