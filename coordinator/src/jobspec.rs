//! Validation of a submitted job file on the coordinator. Errors name the field so
//! `SubmitJob` answers `InvalidArgument: field \`frames\`: …`.
//!
//! Two levels: [`validate`] parses the job model (`glimpse_common::job::JobSpec`, the one
//! parser) from the text alone; it is also how a restarted coordinator re-reads journalled
//! jobs. [`prepare`] (at submission) also loads the
//! scene from the shared filesystem (a missing or broken scene is an error now, not after
//! every worker failed on it; dynamic jobs load it with its animation), collects the
//! scene-dependent warnings and derives every
//! frame's content key (`glimpse_common::cache::CacheKey::for_frame`: scene digest, camera,
//! render settings, frame, seed, code version).

use std::path::Path;

use glimpse_common::cache::{CacheKey, FrameKeyInputs};
use glimpse_common::display::ExposureProbe;
use glimpse_common::job::{JobSpec, Mode};
use serde_json::Value;

#[derive(Clone, Debug, PartialEq)]
pub struct JobSummary {
    /// The job as parsed and range-checked: the one job model, which the plans read.
    pub(crate) spec: JobSpec,
    /// The job as written, as sorted JSON (every field the file sets, none defaulted): what
    /// the content scopes of photon solutions hash, so that equal job files share them.
    pub(crate) canonical: Value,
    pub(crate) warnings: Vec<String>,
    /// Cache key of every fully ray-traced frame (set by [`prepare`]; empty for `noop` jobs
    /// and for jobs rebuilt from the journal).
    pub frame_keys: Vec<CacheKey>,
    /// Dynamic jobs: the scene does not move (no animation, no `[[motion]]`), so one photon
    /// solution serves every frame (set by [`prepare`]).
    pub(crate) static_scene: bool,
    /// Walkthrough and full jobs with `indirect = "photons"`: the content scope of their one
    /// photon mesh solution (set by [`prepare`]; every frame key covers it). Equal for jobs
    /// that differ only in `mode`, so a walkthrough and a full render share the solution.
    pub(crate) indirect_scope: Option<String>,
    /// The job's display exposure (docs/display.md): `[display]`'s number, or the `auto`
    /// probe of frame 0 made once here and journalled (set by [`prepare`]).
    pub(crate) display_exposure: Option<f64>,
}

impl JobSummary {
    pub fn mode(&self) -> Mode {
        self.spec.mode
    }

    pub fn frames(&self) -> u32 {
        self.spec.frames
    }
}

/// A job-file error: `field` is the dotted TOML path ("" for a syntax error).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}{message}", if field.is_empty() { String::new() } else { format!("field `{field}`: ") })]
pub struct JobError {
    pub(crate) field: String,
    pub(crate) message: String,
}

fn field_error(field: &str, message: impl Into<String>) -> JobError {
    JobError {
        field: field.to_string(),
        message: message.into(),
    }
}

/// Parses and range-checks the job (`glimpse_common::job::JobSpec::parse`, which resolves
/// relative paths against `job_path`'s directory) without reading the scene: how a submission
/// is first checked and how a restarted coordinator re-reads its journalled jobs.
pub fn validate(job_toml: &str, job_path: &Path) -> Result<JobSummary, JobError> {
    let spec = JobSpec::parse(job_toml, job_path).map_err(from_common)?;
    let table: toml::Table = toml::from_str(job_toml)
        .map_err(|e| field_error("", format!("cannot canonicalise the job: {e}")))?;
    let canonical = serde_json::to_value(&table)
        .map_err(|e| field_error("", format!("cannot canonicalise the job: {e}")))?;
    Ok(JobSummary {
        spec,
        canonical,
        warnings: Vec::new(),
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
    let plain = !job_file.is_empty()
        && Path::new(job_file).file_name() == Some(std::ffi::OsStr::new(job_file));
    let file = if plain { job_file } else { "job.toml" };
    let mut summary = validate(job_toml, &base_dir.join(file))?;
    if summary.mode() == Mode::Noop {
        return Ok(summary);
    }
    let spec = summary.spec.clone();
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
fn indirect_scope(canonical: &Value, direct_frame_keys: &[CacheKey]) -> String {
    let mut job = canonical.clone();
    if let Some(table) = job.as_object_mut() {
        table.remove("mode");
    }
    let job = job.to_string();
    let mut parts: Vec<&[u8]> = vec![job.as_bytes()];
    parts.extend(direct_frame_keys.iter().map(|k| k.as_str().as_bytes()));
    CacheKey::derive("indirect-scope", &parts).to_string()
}

/// Every frame's ray-trace key; `extra` covers what else the frames depend on (the photon
/// solution's scope).
fn frame_keys(
    spec: &JobSpec,
    scene: &glimpse_common::scene::Scene,
    extra: &[&[u8]],
) -> Result<Vec<CacheKey>, JobError> {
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
            }))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(text: &str) -> Result<JobSummary, JobError> {
        validate(text, Path::new("/jobs/job.toml"))
    }

    #[test]
    fn names_the_bad_field() {
        let err = check("scene = \"a.gltf\"\nframes = -3\n").unwrap_err();
        assert_eq!(err.field, "frames");
        let err = check("frames = 3\n").unwrap_err();
        assert_eq!(err.field, "scene");
        let err = check("scene = \"a.obj\"\n").unwrap_err();
        assert_eq!(err.field, "frames");
        let err = check("scene = \"a.obj\"\nframes = 3\nmode = \"fast\"\n").unwrap_err();
        assert_eq!(err.field, "mode");
        let err = check("scene = \"a.obj\"\nframes = 3\nsize = [0, 2]\n").unwrap_err();
        assert_eq!(err.field, "size");
        let err =
            check("scene = \"a.obj\"\nframes = 3\n[photons]\nd_thr_pct = -1.0\n").unwrap_err();
        assert_eq!(err.field, "photons.d_thr_pct");
        let err = check("scene = \nframes = 3\n").unwrap_err();
        assert!(err.message.starts_with("line 1"), "{err}");
    }

    #[test]
    fn a_noop_job_needs_no_scene_and_others_do() {
        let s = check("mode = \"noop\"\nframes = 4\n").unwrap();
        assert_eq!((s.mode(), s.frames()), (Mode::Noop, 4));
        let err = check("mode = \"full\"\nframes = 4\n").unwrap_err();
        assert_eq!(err.field, "scene");
    }

    #[test]
    fn the_plans_read_the_parsed_job() {
        let s = check(
            "scene = \"a.obj\"\nmode = \"dynamic\"\nframes = 2\n[photons]\nmax_doublings = 2\n",
        )
        .unwrap();
        assert_eq!(s.spec.photon_settings().max_doublings, 2);
        assert_eq!(s.spec.scene, Path::new("/jobs/a.obj"));
        assert_eq!(s.canonical["photons"]["max_doublings"], 2);
    }

    #[test]
    fn accepts_a_full_job() {
        let s = check("scene = \"a.gltf\"\nmode = \"full\"\nframes = 12\n").unwrap();
        assert_eq!((s.mode().as_str(), s.frames()), ("full", 12));
        assert!(s.warnings.is_empty());
        let s = check("scene = \"a.gltf\"\nmode = \"dynamic\"\nframes = 12\n").unwrap();
        assert_eq!(s.mode(), Mode::Dynamic);
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    }
}
