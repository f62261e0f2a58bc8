//! `glimpse example` (being written).

#[derive(Debug, clap::Args)]
pub struct ExampleArgs {}

pub fn run(_args: ExampleArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse example` is not built yet")
}
