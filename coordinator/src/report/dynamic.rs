//! Plots of a dynamic job (being written).

use std::path::{Path, PathBuf};

/// Write the dynamic plots into `out`; returns the files written.
pub fn write_plots(_plan: &serde_json::Value, _out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    Ok(Vec::new())
}
