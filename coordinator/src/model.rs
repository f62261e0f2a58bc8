//! The coordinator's domain types: jobs, tasks, leases, workers and job events, as the
//! scheduler holds them in memory and the [`crate::store`] journals them. The gRPC messages
//! are mapped to and from these in `crate::convert` only.

use std::collections::BTreeMap;

use glimpse_common::cache::CacheKey;
use glimpse_common::job::Mode;
use serde::{Deserialize, Serialize};

pub(crate) use crate::ids::{JobId, LeaseId, TaskId, WorkerId};

/// Milliseconds since the Unix epoch (wall clock; used for display and journal timestamps).
pub(crate) type UnixMs = i64;

pub(crate) fn now_unix_ms() -> UnixMs {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub(crate) fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskState {
    /// Waiting for a worker.
    Queued,
    /// Leased to a worker.
    Running,
    Succeeded,
    /// Out of attempts (or failed permanently).
    Failed,
    /// Its job ended before it ran to completion.
    Cancelled,
}

impl TaskState {
    pub(crate) fn is_terminal(self) -> bool {
        matches!(
            self,
            TaskState::Succeeded | TaskState::Failed | TaskState::Cancelled
        )
    }
    pub fn as_str(self) -> &'static str {
        match self {
            TaskState::Queued => "queued",
            TaskState::Running => "running",
            TaskState::Succeeded => "succeeded",
            TaskState::Failed => "failed",
            TaskState::Cancelled => "cancelled",
        }
    }
}

/// What a task does; mirrors `glimpse.v1.TaskKind`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    RayTrace,
    Warp,
    Photon,
    Aqm,
    Composite,
    Reconstruct,
    Noop,
}

impl TaskKind {
    pub(crate) const ALL: [TaskKind; 7] = [
        TaskKind::RayTrace,
        TaskKind::Warp,
        TaskKind::Photon,
        TaskKind::Aqm,
        TaskKind::Composite,
        TaskKind::Reconstruct,
        TaskKind::Noop,
    ];
    pub fn as_str(self) -> &'static str {
        match self {
            TaskKind::RayTrace => "ray_trace",
            TaskKind::Warp => "warp",
            TaskKind::Photon => "photon",
            TaskKind::Aqm => "aqm",
            TaskKind::Composite => "composite",
            TaskKind::Reconstruct => "reconstruct",
            TaskKind::Noop => "noop",
        }
    }
    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

/// One job as journalled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    pub id: JobId,
    pub name: String,
    /// The caller's key for this submission; `None`: every submission creates a job.
    #[serde(default, deserialize_with = "empty_is_none")]
    pub idempotency_key: Option<String>,
    pub job_toml: String,
    pub base_dir: String,
    /// Which plan renders the job.
    pub mode: Mode,
    pub frames: u32,
    pub priority: i32,
    /// Global submission order (FIFO among equal priorities).
    pub seq: u64,
    pub state: JobState,
    /// Why the job failed or was cancelled (`None` while it has not).
    #[serde(default, deserialize_with = "empty_is_none")]
    pub reason: Option<String>,
    pub submitted_unix_ms: UnixMs,
    pub finished_unix_ms: UnixMs,
    /// Cache key of every frame, `None` while it is not done. Journals written before it was
    /// optional hold `""` for none.
    #[serde(deserialize_with = "empty_are_none")]
    pub frame_keys: Vec<Option<CacheKey>>,
    /// The plan's own state (JSON), journalled with every step so that a plan whose tasks
    /// come from earlier results resumes after a restart.
    pub plan_state: String,
    /// The job's display exposure (docs/display.md), resolved at submission; `None` for jobs
    /// journalled before it was.
    #[serde(default)]
    pub display_exposure: Option<f64>,
}

/// An optional string that journals written before it was optional hold as `""` for none.
fn empty_is_none<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: From<String>,
{
    Ok(Option::<String>::deserialize(d)?
        .filter(|s| !s.is_empty())
        .map(T::from))
}

/// [`empty_is_none`] for every element of a list.
/// Frame keys, of which journals written before they were optional hold `""` for none.
fn empty_are_none<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Vec<Option<CacheKey>>, D::Error> {
    Vec::<Option<String>>::deserialize(d)?
        .into_iter()
        .map(|k| match k.filter(|k| !k.is_empty()) {
            None => Ok(None),
            Some(k) => CacheKey::parse(&k).map(Some),
        })
        .collect::<Result<_, _>>()
        .map_err(serde::de::Error::custom)
}

/// The lease a running task is held under.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Lease {
    pub lease_id: LeaseId,
    pub worker_id: WorkerId,
    /// The holder's session epoch when the lease was granted (or re-bound on re-register).
    pub epoch: u64,
    pub granted_unix_ms: UnixMs,
}

/// One task as journalled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    pub id: TaskId,
    pub job_id: JobId,
    pub kind: TaskKind,
    /// Plan stage for progress display ("frames", "keyframes", "aqm", …).
    pub stage: String,
    pub params_json: String,
    pub input_keys: Vec<CacheKey>,
    pub output_keys: Vec<CacheKey>,
    pub priority: i32,
    /// Global creation order.
    pub seq: u64,
    pub state: TaskState,
    /// Leases granted so far; the current lease is attempt `attempt`.
    pub attempt: u32,
    /// Failures that count against `max_attempts` (task faults and lease expiries).
    pub failures: u32,
    pub max_attempts: u32,
    pub lease: Option<Lease>,
    /// Workers this task failed on; it is not retried there while others can run it.
    pub failed_workers: Vec<WorkerId>,
    /// The attempt whose completion was accepted (0: none).
    pub completed_attempt: u32,
    pub result_json: String,
    /// The last failure's message (`None` once the task succeeds, or when it never failed).
    #[serde(default, deserialize_with = "empty_is_none")]
    pub error: Option<String>,
    /// The worker of the latest lease (`None` while it never had one).
    #[serde(default, deserialize_with = "empty_is_none")]
    pub worker_id: Option<WorkerId>,
    pub cpu_seconds: f64,
    pub wall_seconds: f64,
}

/// A worker as journalled (so ids and epochs survive a coordinator restart).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkerRecord {
    pub id: WorkerId,
    pub hostname: String,
    /// The IP address the worker registered from, as the coordinator saw it.
    #[serde(default)]
    pub address: String,
    pub threads: u32,
    pub capabilities: Vec<TaskKind>,
    pub epoch: u64,
    pub tasks_completed: u64,
    pub tasks_failed: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogLevel {
    Debug,
    Info,
    Warn,
    Error,
}

/// A decision a plan took from a task result ("segment 3 split, d_AQM 14.2 %").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub(crate) stage: String,
    pub(crate) message: String,
    pub(crate) detail: BTreeMap<String, String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    pub unix_ms: UnixMs,
    pub level: LogLevel,
    pub message: String,
    /// The worker and task the line came from (`None`: the coordinator's own line).
    #[serde(default, deserialize_with = "empty_is_none")]
    pub worker_id: Option<WorkerId>,
    #[serde(default, deserialize_with = "empty_is_none")]
    pub task_id: Option<TaskId>,
}

/// A journalled job event; progress snapshots are derived, never journalled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventBody {
    Decision(Decision),
    Log(LogLine),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    pub job_id: JobId,
    /// Monotone per job.
    pub sequence: u64,
    pub body: EventBody,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The task record as a journal written before `error` was optional holds it.
    fn journalled_task(error: &str) -> String {
        serde_json::json!({
            "id": "t1", "job_id": "j1", "kind": "ray_trace", "stage": "frames",
            "params_json": "{}", "input_keys": [], "output_keys": [], "priority": 0,
            "seq": 1, "state": "queued", "attempt": 0, "failures": 0, "max_attempts": 3,
            "lease": null, "failed_workers": [], "completed_attempt": 0, "result_json": "",
            "error": error, "worker_id": "", "cpu_seconds": 0.0, "wall_seconds": 0.0,
        })
        .to_string()
    }

    #[test]
    fn empty_strings_of_older_journals_read_as_none() {
        let t: TaskRecord = serde_json::from_str(&journalled_task("")).unwrap();
        assert_eq!((t.error.as_ref(), t.worker_id.as_ref()), (None, None));
        assert_eq!(t.id, "t1");
        let t: TaskRecord = serde_json::from_str(&journalled_task("disk full")).unwrap();
        assert_eq!(t.error.as_deref(), Some("disk full"));
        // And what is written now reads back the same.
        let again: TaskRecord = serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
        assert_eq!(again, t);
        let none = TaskRecord { error: None, ..t };
        let again: TaskRecord =
            serde_json::from_str(&serde_json::to_string(&none).unwrap()).unwrap();
        assert_eq!(again.error, None);
    }

    #[test]
    fn frames_not_done_in_older_journals_read_as_none() {
        let job = serde_json::json!({
            "id": "job-1", "name": "t", "job_toml": "", "base_dir": "", "mode": "full",
            "frames": 2, "priority": 0, "seq": 1, "state": "running",
            "submitted_unix_ms": 0, "finished_unix_ms": 0,
            "frame_keys": ["", "ab".repeat(32)], "plan_state": "",
        });
        let job: JobRecord = serde_json::from_value(job).unwrap();
        assert_eq!(
            job.frame_keys,
            [None, Some(CacheKey::parse(&"ab".repeat(32)).unwrap())]
        );
        assert_eq!((job.idempotency_key, job.reason), (None, None));
    }
}
