//! `glimpse render` (being written).

#[derive(Debug, clap::Args)]
pub struct RenderArgs {}

pub fn run(_args: RenderArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse render` is not built yet")
}

#[derive(Debug, clap::Args)]
pub struct BenchRaytraceArgs {}

pub fn bench_raytrace(_args: BenchRaytraceArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse bench raytrace` is not built yet")
}
