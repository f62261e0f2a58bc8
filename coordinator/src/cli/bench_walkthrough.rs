//! `glimpse bench walkthrough` (being written).

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct BenchWalkthroughArgs {
    /// The job file (TOML).
    pub job: Option<PathBuf>,
}

pub fn run(_args: BenchWalkthroughArgs) -> anyhow::Result<()> {
    anyhow::bail!("`glimpse bench walkthrough` is not built yet")
}
