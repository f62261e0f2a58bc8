//! `glimpse serve` and `glimpse bench dispatch` (being written).

#[derive(Debug, clap::Args)]
pub struct ServeArgs {}

pub fn serve(_args: ServeArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse serve` is not built yet")
}

#[derive(Debug, clap::Args)]
pub struct BenchDispatchArgs {}

pub fn bench_dispatch(_args: BenchDispatchArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse bench dispatch` is not built yet")
}
