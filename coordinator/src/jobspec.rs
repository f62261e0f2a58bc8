//! Validation of a submitted job file on the coordinator. Errors name the field so
//! `SubmitJob` answers `InvalidArgument: field \`frames\`: …`.
//!
//! Two levels: [`validate`] checks, from the TOML alone, what dispatch depends on (mode,
//! frame count); it is also how a restarted coordinator re-reads journalled jobs. [`prepare`]
//! (at submission) parses the full job model (`glimpse_common::job::JobSpec`), loads the
//! scene from the shared filesystem (a missing or broken scene is an error now, not after
//! every worker failed on it; dynamic jobs load it with its animation), collects the
//! scene-dependent warnings and derives every
//! frame's content key (`glimpse_common::cache::CacheKey::for_frame`: scene digest, camera,
//! render settings, frame, seed, code version).

use std::path::Path;

use glimpse_common::cache::{CacheKey, FrameKeyInputs};
use glimpse_common::display::ExposureProbe;
use glimpse_common::job::{JobSpec, MAX_FRAMES, Mode};
use serde_json::Value;

#[derive(Clone, Debug, PartialEq)]
pub struct JobSummary {
    pub mode: Mode,
    pub frames: u32,
    /// The job as sorted JSON (every field).
    pub canonical: Value,
    pub warnings: Vec<String>,
    /// Cache key of every fully ray-traced frame (set by [`prepare`]; empty for `noop` jobs
    /// and for jobs rebuilt from the journal).
    pub frame_keys: Vec<String>,
    /// Dynamic jobs: the scene does not move (no animation, no `[[motion]]`), so one photon
    /// solution serves every frame (set by [`prepare`]).
    pub static_scene: bool,
    /// Walkthrough and full jobs with `indirect = "photons"`: the content scope of their one
    /// photon mesh solution (set by [`prepare`]; every frame key covers it). Equal for jobs
    /// that differ only in `mode`, so a walkthrough and a full render share the solution.
    pub indirect_scope: Option<String>,
    /// The job's display exposure (docs/display.md): `[display]`'s number, or the `auto`
    /// probe of frame 0 made once here and journalled (set by [`prepare`]).
    pub display_exposure: Option<f64>,
}

/// A job-file error: `field` is the dotted TOML path ("" for a syntax error).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}{message}", if field.is_empty() { String::new() } else { format!("field `{field}`: ") })]
pub struct JobError {
    pub field: String,
    pub message: String,
}

fn field_error(field: &str, message: impl Into<String>) -> JobError {
    JobError {
        field: field.to_string(),
        message: message.into(),
    }
}

/// The largest image side, as the renderer's limit says.
const MAX_SIDE: i64 = glimpse_common::camera::MAX_IMAGE_SIDE as i64;

pub fn validate(job_toml: &str) -> Result<JobSummary, JobError> {
    let table: toml::Table = job_toml.parse().map_err(|e: toml::de::Error| {
        let line = e
            .span()
            .map(|s| {
                job_toml[..s.start.min(job_toml.len())]
                    .lines()
                    .count()
                    .max(1)
            })
            .unwrap_or(1);
        JobError {
            field: String::new(),
            message: format!("line {line}: {}", e.message()),
        }
    })?;
    let mode = match table.get("mode") {
        None => Mode::default(),
        Some(value) => value.as_str().and_then(Mode::from_name).ok_or_else(|| {
            let names = Mode::ALL.map(Mode::as_str);
            field_error("mode", format!("expected one of {names:?}, got {value}"))
        })?,
    };
    let frames = match table.get("frames") {
        None => {
            return Err(field_error(
                "frames",
                "missing (the number of frames to render)",
            ));
        }
        Some(toml::Value::Integer(n)) if (1..=MAX_FRAMES as i64).contains(n) => *n as u32,
        Some(other) => {
            return Err(field_error(
                "frames",
                format!("expected an integer in 1..={MAX_FRAMES}, got {other}"),
            ));
        }
    };
    if mode != Mode::Noop {
        match table.get("scene") {
            Some(toml::Value::String(s)) if !s.trim().is_empty() => {}
            None => return Err(field_error("scene", "missing (path of the scene file)")),
            Some(other) => {
                return Err(field_error(
                    "scene",
                    format!("expected a path string, got {other}"),
                ));
            }
        }
    }
    if let Some(size) = table.get("size") {
        let ok = size.as_array().is_some_and(|a| {
            a.len() == 2
                && a.iter()
                    .all(|v| v.as_integer().is_some_and(|n| (1..=MAX_SIDE).contains(&n)))
        });
        if !ok {
            return Err(field_error(
                "size",
                format!("expected [width, height] in pixels (1..={MAX_SIDE}), got {size}"),
            ));
        }
    }
    let warnings = Vec::new();
    let canonical = serde_json::to_value(&table)
        .map_err(|e| field_error("", format!("cannot canonicalise the job: {e}")))?;
    Ok(JobSummary {
        mode,
        frames,
        canonical,
        warnings,
        frame_keys: Vec::new(),
        static_scene: false,
        indirect_scope: None,
        display_exposure: None,
    })
}

fn from_common(err: glimpse_common::Error) -> JobError {
    use glimpse_common::Error;
    match err {
        Error::JobField { field, message, .. } | Error::Invalid { field, message } => {
            JobError { field, message }
        }
        Error::JobSyntax { line, message, .. } => JobError {
            field: String::new(),
            message: format!("line {line}: {message}"),
        },
        other @ (Error::Scene { .. } | Error::Io { .. }) => JobError {
            field: "scene".into(),
            message: other.to_string(),
        },
        other => JobError {
            field: String::new(),
            message: other.to_string(),
        },
    }
}

/// Full validation at submission (blocking: reads the scene). `base_dir` is where relative
/// paths in the job resolve; `job_file` names the file in messages (`job.toml` when it is
/// empty or not a plain file name). `probe` resolves an `auto` exposure (without one it is
/// left to the workers).
pub fn prepare(
    job_toml: &str,
    base_dir: &Path,
    job_file: &str,
    probe: Option<&dyn ExposureProbe>,
) -> Result<JobSummary, JobError> {
    let mut summary = validate(job_toml)?;
    if summary.mode == Mode::Noop {
        return Ok(summary);
    }
    let plain = !job_file.is_empty()
        && Path::new(job_file).file_name() == Some(std::ffi::OsStr::new(job_file));
    let file = if plain { job_file } else { "job.toml" };
    let spec = JobSpec::parse(job_toml, &base_dir.join(file)).map_err(from_common)?;
    // Dynamic jobs load the scene's animation and the job's `[[motion]]` too (the glTF digest
    // covers its animation), exactly as the workers do.
    let (scene, animation) = if spec.mode == Mode::Dynamic {
        let (scene, animation) = spec.load_animated_scene().map_err(from_common)?;
        summary.static_scene = animation.is_static();
        (scene, Some(animation))
    } else {
        let scene =
            glimpse_common::scene::load(&spec.scene, &spec.load_options()).map_err(from_common)?;
        (scene, None)
    };
    spec.validate_for_scene(&scene).map_err(from_common)?;
    summary.warnings.extend(spec.warnings_for_scene(&scene));
    if let Some(probe) = probe {
        let display = probe
            .display_for_scene(&spec, &scene, animation.as_ref())
            .map_err(|e| {
                field_error(
                    "display.exposure",
                    format!("the auto exposure's probe: {e}"),
                )
            })?;
        if let Some(warning) = display.auto.as_ref().and_then(|a| a.warning.clone()) {
            summary.warnings.push(format!(
                "display.exposure: auto exposure {}: {warning}",
                display.transform.exposure
            ));
        }
        summary.display_exposure = Some(display.transform.exposure);
    } else {
        summary.display_exposure = spec.display.fixed_exposure();
    }
    summary.frame_keys = frame_keys(&spec, &scene, &[])?;
    if spec.mode != Mode::Dynamic && spec.photon_indirect() {
        let scope = indirect_scope(&summary.canonical, &summary.frame_keys);
        summary.frame_keys = frame_keys(&spec, &scene, &[scope.as_bytes()])?;
        summary.indirect_scope = Some(scope);
    }
    Ok(summary)
}

/// The content scope of a walkthrough or full job's photon solution: the job as written
/// without its `mode`, and every frame's direct-light ray-trace key (scene digest, cameras,
/// render settings, seed, code version).
pub fn indirect_scope(canonical: &Value, direct_frame_keys: &[String]) -> String {
    let mut job = canonical.clone();
    if let Some(table) = job.as_object_mut() {
        table.remove("mode");
    }
    let job = job.to_string();
    let mut parts: Vec<&[u8]> = vec![job.as_bytes()];
    parts.extend(direct_frame_keys.iter().map(|k| k.as_bytes()));
    CacheKey::derive("indirect-scope", &parts).to_string()
}

/// Every frame's ray-trace key; `extra` covers what else the frames depend on (the photon
/// solution's scope).
fn frame_keys(
    spec: &JobSpec,
    scene: &glimpse_common::scene::Scene,
    extra: &[&[u8]],
) -> Result<Vec<String>, JobError> {
    (0..spec.frames)
        .map(|frame| {
            let camera = spec.camera_at_frame(scene, frame).map_err(from_common)?;
            Ok(CacheKey::for_frame(&FrameKeyInputs {
                kind: "raytrace",
                scene_digest: &scene.digest,
                camera: &camera,
                settings: &spec.render,
                frame,
                seed: spec.seed,
                mask: None,
                base: None,
                extra,
            })
            .to_string())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_bad_field() {
        let err = validate("scene = \"a.gltf\"\nframes = -3\n").unwrap_err();
        assert_eq!(err.field, "frames");
        let err = validate("frames = 3\n").unwrap_err();
        assert_eq!(err.field, "scene");
        let err = validate("scene = \"a\"\nframes = 3\nmode = \"fast\"\n").unwrap_err();
        assert_eq!(err.field, "mode");
        let err = validate("scene = \"a\"\nframes = 3\nsize = [0, 2]\n").unwrap_err();
        assert_eq!(err.field, "size");
        let err = validate("scene = \nframes = 3\n").unwrap_err();
        assert!(err.message.starts_with("line 1"), "{err}");
    }

    #[test]
    fn accepts_a_full_job() {
        let s = validate("scene = \"a.gltf\"\nmode = \"full\"\nframes = 12\n").unwrap();
        assert_eq!((s.mode.as_str(), s.frames), ("full", 12));
        assert!(s.warnings.is_empty());
        let s = validate("scene = \"a.gltf\"\nmode = \"dynamic\"\nframes = 12\n").unwrap();
        assert_eq!(s.mode, Mode::Dynamic);
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    }
}
