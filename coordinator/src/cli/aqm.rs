//! `glimpse aqm` (being written).

#[derive(Debug, clap::Args)]
pub struct AqmArgs {}

pub fn run(_args: AqmArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse aqm` is not built yet")
}

#[derive(Debug, clap::Args)]
pub struct BenchAqmArgs {}

pub fn bench_aqm(_args: BenchAqmArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse bench aqm` is not built yet")
}
