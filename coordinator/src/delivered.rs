//! A job's frames as the viewer sees them: a finished frame from the cache through the job's
//! one display transform (docs/display.md), as PNG bytes — what `ExportFrames` streams and the
//! dashboard shows.

use std::path::Path;

use glimpse_common::display::DisplayTransform;

use crate::model::JobRecord;

/// The job's display transform (its `[display]` at the journalled exposure) and frame rate;
/// an error for a job journalled without an exposure.
pub(crate) fn job_display(record: &JobRecord) -> Result<(DisplayTransform, f64), String> {
    let exposure = record.display_exposure.ok_or_else(|| {
        format!(
            "job {} has no journalled display exposure (it was submitted to a coordinator \
             that did not resolve one)",
            record.id
        )
    })?;
    let job_path = Path::new(&record.base_dir).join("job.toml");
    let spec = glimpse_common::job::JobSpec::parse(&record.job_toml, &job_path)
        .map_err(|e| format!("job {}: its job file: {e}", record.id))?;
    Ok((spec.display.transform(exposure), spec.fps))
}

/// The frame cached under `key` in `cache_dir`, encoded through `display` as an 8-bit sRGB
/// PNG. CPU and disk work: call it off the async runtime.
pub(crate) fn frame_png(
    cache_dir: &Path,
    key: &glimpse_common::cache::CacheKey,
    display: &DisplayTransform,
) -> Result<Vec<u8>, String> {
    let cache = glimpse_common::cache::FrameCache::open(cache_dir).map_err(|e| e.to_string())?;
    let frame = cache
        .get_frame(key)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("{key} is not in the cache"))?;
    glimpse_common::frame_io::encode_png_preview(Path::new(key.as_str()), &frame, display)
        .map_err(|e| e.to_string())
}
