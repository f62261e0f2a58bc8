//! Plots of a finished job, drawn from its plan report (`Plan::report`, served by
//! `GetJobReport`): `glimpse run` writes them next to `report.json`.

pub mod dynamic;
pub mod walkthrough;

use std::path::{Path, PathBuf};

/// Write the plots of a job's mode into `out`; returns the files written.
pub fn write_plots(
    mode: &str,
    plan: &serde_json::Value,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    if plan.is_null() {
        return Ok(Vec::new());
    }
    match mode {
        "walkthrough" => walkthrough::write_plots(plan, out),
        "dynamic" => dynamic::write_plots(plan, out),
        _ => Ok(Vec::new()),
    }
}
