//! Plots of a walkthrough job (being written).

use std::path::{Path, PathBuf};

/// Write the walkthrough plots into `out`; returns the files written.
pub fn write_plots(_plan: &serde_json::Value, _out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    Ok(Vec::new())
}
