//! Validation of a submitted job file on the coordinator: what the scheduler needs (mode,
//! frame count) and a canonical form that content keys are derived from. Errors name the
//! field so `SubmitJob` answers `InvalidArgument: field \`frames\`: …`.
//!
//! The full job model is `glimpse_common::job` (scene, camera path, display, quality); the
//! workers parse it. This module checks only what dispatch depends on, so a coordinator
//! need not read scenes.

use serde_json::Value;

/// Upper bound on frames per job (a typo guard; 10 minutes at 60 fps is 36,000).
pub const MAX_FRAMES: u32 = 1_000_000;

/// Modes a job file may name. `noop` is the dispatch benchmark's job: `frames` no-op tasks.
pub const MODES: [&str; 4] = ["full", "walkthrough", "dynamic", "noop"];

#[derive(Clone, Debug, PartialEq)]
pub struct JobSummary {
    pub mode: String,
    pub frames: u32,
    /// The job as sorted JSON (every field), for content keys.
    pub canonical: Value,
    pub warnings: Vec<String>,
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

pub fn validate(job_toml: &str) -> Result<JobSummary, JobError> {
    let table: toml::Table = job_toml.parse().map_err(|e: toml::de::Error| {
        let line = e
            .span()
            .map(|s| job_toml[..s.start.min(job_toml.len())].lines().count().max(1))
            .unwrap_or(1);
        JobError {
            field: String::new(),
            message: format!("line {line}: {}", e.message()),
        }
    })?;
    let mode = match table.get("mode") {
        None => "walkthrough".to_string(),
        Some(toml::Value::String(m)) if MODES.contains(&m.as_str()) => m.clone(),
        Some(other) => {
            return Err(field_error(
                "mode",
                format!("expected one of {MODES:?}, got {other}"),
            ));
        }
    };
    let frames = match table.get("frames") {
        None => return Err(field_error("frames", "missing (the number of frames to render)")),
        Some(toml::Value::Integer(n)) if (1..=MAX_FRAMES as i64).contains(n) => *n as u32,
        Some(other) => {
            return Err(field_error(
                "frames",
                format!("expected an integer in 1..={MAX_FRAMES}, got {other}"),
            ));
        }
    };
    if mode != "noop" {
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
                    .all(|v| v.as_integer().is_some_and(|n| (1..=65536).contains(&n)))
        });
        if !ok {
            return Err(field_error(
                "size",
                format!("expected [width, height] in pixels (1..=65536), got {size}"),
            ));
        }
    }
    let mut warnings = Vec::new();
    if mode == "walkthrough" || mode == "dynamic" {
        warnings.push(format!(
            "mode `{mode}`: its plan is not built yet; every frame is fully ray traced (`full`)"
        ));
    }
    let canonical = serde_json::to_value(&table)
        .map_err(|e| field_error("", format!("cannot canonicalise the job: {e}")))?;
    Ok(JobSummary {
        mode,
        frames,
        canonical,
        warnings,
    })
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
    }
}
