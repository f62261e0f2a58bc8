//! Records the plans' unit tests drive their plans with.

use super::NewTask;
use crate::jobspec::{self, JobSummary};
use crate::model::{JobRecord, JobState, TaskRecord, TaskState};

/// The cache key named `name` in a test (a real content key, so it parses).
pub(super) fn key(name: &str) -> glimpse_common::cache::CacheKey {
    glimpse_common::cache::CacheKey::derive("test", &[name.as_bytes()])
}

/// The summary of a job of `mode` with `frames` frames and `[photons]` = `photons`, as
/// [`jobspec::validate`] makes it (no scene read: no frame keys, nothing else derived).
pub(super) fn summary(mode: &str, frames: u32, photons: serde_json::Value) -> JobSummary {
    let job = serde_json::json!({
        "scene": "scene.obj",
        "mode": mode,
        "frames": frames,
        "photons": photons,
    });
    let text = toml::to_string(&job).expect("a TOML table");
    jobspec::validate(&text, std::path::Path::new("/jobs/job.toml")).expect("a valid job")
}

/// A running job of `mode` with `frames` frames and no plan state yet.
pub(super) fn job(mode: &str, frames: u32) -> JobRecord {
    JobRecord {
        id: "job-1".into(),
        name: "t".into(),
        idempotency_key: None,
        job_toml: String::new(),
        base_dir: String::new(),
        mode: glimpse_common::job::Mode::from_name(mode).expect("a mode name"),
        frames,
        priority: 0,
        seq: 1,
        state: JobState::Running,
        reason: None,
        submitted_unix_ms: 0,
        finished_unix_ms: 0,
        frame_keys: vec![None; frames as usize],
        plan_state: String::new(),
        display_exposure: None,
    }
}

/// `t` as a succeeded task that took `cpu_seconds` of CPU and as many wall seconds.
pub(super) fn task_record(t: &NewTask, cpu_seconds: f64) -> TaskRecord {
    TaskRecord {
        id: "t".into(),
        job_id: "job-1".into(),
        kind: t.kind,
        stage: t.stage.clone(),
        params_json: serde_json::to_string(&t.params).unwrap(),
        input_keys: t.input_keys.clone(),
        output_keys: t.output_keys.clone(),
        priority: 0,
        seq: 0,
        state: TaskState::Succeeded,
        attempt: 1,
        failures: 0,
        max_attempts: 3,
        lease: None,
        failed_workers: Vec::new(),
        completed_attempt: 1,
        result_json: String::new(),
        error: None,
        worker_id: None,
        cpu_seconds,
        wall_seconds: cpu_seconds,
    }
}
