//! `glimpse bench dynamic` (being written).

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct BenchDynamicArgs {
    /// The job file (TOML).
    pub job: Option<PathBuf>,
}

pub fn run(_args: BenchDynamicArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse bench dynamic` is not built yet")
}
