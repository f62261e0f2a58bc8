//! The one place gRPC messages ([`glimpse_proto::pb`]) are mapped to and from the
//! coordinator's domain types, and [`SchedError`] to gRPC status codes.

use glimpse_common::cache::CacheKey;
use glimpse_proto::pb;
use tonic::Status;

use crate::model::{JobState, LogLevel, LogLine, TaskKind};
use crate::scheduler::{
    JobEvent, JobEventKind, JobView, LeaseRef, LeasedTask, SchedError, WorkerView,
};

impl From<SchedError> for Status {
    fn from(err: SchedError) -> Self {
        match &err {
            SchedError::NotFound(_) => Status::not_found(err.to_string()),
            SchedError::InvalidArgument { .. } => Status::invalid_argument(err.to_string()),
            SchedError::StaleSession(_) => Status::failed_precondition(err.to_string()),
            SchedError::AlreadyExists(_) => Status::already_exists(err.to_string()),
            SchedError::Internal(_) => Status::internal(err.to_string()),
        }
    }
}

fn job_state_to_pb(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

pub(crate) fn job_state_from_pb(s: i32) -> Option<JobState> {
    Some(match pb::JobState::try_from(s).ok()? {
        pb::JobState::Queued => JobState::Queued,
        pb::JobState::Running => JobState::Running,
        pb::JobState::Succeeded => JobState::Succeeded,
        pb::JobState::Failed => JobState::Failed,
        pb::JobState::Cancelled => JobState::Cancelled,
        pb::JobState::Unspecified => return None,
    })
}

fn task_kind_to_pb(k: TaskKind) -> pb::TaskKind {
    match k {
        TaskKind::RayTrace => pb::TaskKind::RayTrace,
        TaskKind::Warp => pb::TaskKind::Warp,
        TaskKind::Photon => pb::TaskKind::Photon,
        TaskKind::Aqm => pb::TaskKind::Aqm,
        TaskKind::Composite => pb::TaskKind::Composite,
        TaskKind::Reconstruct => pb::TaskKind::Reconstruct,
        TaskKind::Noop => pb::TaskKind::Noop,
    }
}

pub(crate) fn task_kind_from_pb(k: i32) -> Option<TaskKind> {
    Some(match pb::TaskKind::try_from(k).ok()? {
        pb::TaskKind::RayTrace => TaskKind::RayTrace,
        pb::TaskKind::Warp => TaskKind::Warp,
        pb::TaskKind::Photon => TaskKind::Photon,
        pb::TaskKind::Aqm => TaskKind::Aqm,
        pb::TaskKind::Composite => TaskKind::Composite,
        pb::TaskKind::Reconstruct => TaskKind::Reconstruct,
        pb::TaskKind::Noop => TaskKind::Noop,
        pb::TaskKind::Unspecified => return None,
    })
}

/// An optional id on the wire: the empty string for none (proto3 has no optional strings
/// here; docs/protocol.md).
fn on_wire<T: AsRef<str>>(id: &Option<T>) -> String {
    id.as_ref()
        .map(|i| i.as_ref().to_string())
        .unwrap_or_default()
}

/// An optional id from the wire: the empty string is none.
pub(crate) fn from_wire<T: From<String>>(id: String) -> Option<T> {
    (!id.is_empty()).then(|| T::from(id))
}

/// Cache keys from the wire, each checked ([`CacheKey::parse`]: 64 hex digits).
pub(crate) fn cache_keys(keys: &[String]) -> Result<Vec<CacheKey>, String> {
    keys.iter()
        .map(|k| CacheKey::parse(k).map_err(|e| format!("output key {k:?}: {e}")))
        .collect()
}

pub(crate) fn job_status(v: &JobView) -> pb::JobStatus {
    let r = &v.record;
    pb::JobStatus {
        job_id: r.id.to_string(),
        name: r.name.clone(),
        state: job_state_to_pb(r.state) as i32,
        mode: r.mode.as_str().into(),
        frames: r.frames,
        frames_done: v.frames_done,
        stages: v
            .stages
            .iter()
            .map(|s| pb::StageProgress {
                stage: s.stage.clone(),
                done: s.done,
                total: s.total,
                running: s.running,
                failed: s.failed,
            })
            .collect(),
        reason: r.reason.clone().unwrap_or_default(),
        waiting: v.waiting.clone(),
        submitted_unix_ms: r.submitted_unix_ms,
        finished_unix_ms: r.finished_unix_ms,
        // On the wire a frame not done yet has the empty key (docs/protocol.md).
        frame_keys: r
            .frame_keys
            .iter()
            .map(|k| k.as_ref().map(CacheKey::to_string).unwrap_or_default())
            .collect(),
        display_exposure: r.display_exposure,
        idempotency_key: r.idempotency_key.clone().unwrap_or_default(),
        priority: r.priority,
    }
}

fn log_level_to_pb(l: LogLevel) -> pb::LogLevel {
    match l {
        LogLevel::Debug => pb::LogLevel::Debug,
        LogLevel::Info => pb::LogLevel::Info,
        LogLevel::Warn => pb::LogLevel::Warn,
        LogLevel::Error => pb::LogLevel::Error,
    }
}

fn log_line_to_pb(l: &LogLine) -> pb::LogLine {
    pb::LogLine {
        unix_ms: l.unix_ms,
        level: log_level_to_pb(l.level) as i32,
        message: l.message.clone(),
        worker_id: on_wire(&l.worker_id),
        task_id: on_wire(&l.task_id),
    }
}

pub(crate) fn log_line_from_pb(l: pb::LogLine) -> LogLine {
    LogLine {
        unix_ms: if l.unix_ms == 0 {
            crate::model::now_unix_ms()
        } else {
            l.unix_ms
        },
        level: match pb::LogLevel::try_from(l.level).unwrap_or(pb::LogLevel::Info) {
            pb::LogLevel::Debug => LogLevel::Debug,
            pb::LogLevel::Warn => LogLevel::Warn,
            pb::LogLevel::Error => LogLevel::Error,
            _ => LogLevel::Info,
        },
        message: l.message,
        worker_id: from_wire(l.worker_id),
        task_id: from_wire(l.task_id),
    }
}

pub(crate) fn job_event(e: &JobEvent) -> pb::JobEvent {
    use pb::job_event::Event;
    let event = match &e.kind {
        JobEventKind::Snapshot(v) => Event::Snapshot(job_status(v)),
        JobEventKind::Progress(v) => Event::Progress(job_status(v)),
        JobEventKind::Decision(d) => Event::Decision(pb::Decision {
            stage: d.stage.clone(),
            message: d.message.clone(),
            detail: d.detail.clone().into_iter().collect(),
        }),
        JobEventKind::Log(l) => Event::Log(log_line_to_pb(l)),
    };
    pb::JobEvent {
        sequence: e.sequence,
        event: Some(event),
    }
}

pub(crate) fn worker_info(w: &WorkerView) -> pb::WorkerInfo {
    pb::WorkerInfo {
        worker_id: w.record.id.to_string(),
        hostname: w.record.hostname.clone(),
        address: w.record.address.clone(),
        threads: w.record.threads,
        capabilities: w
            .record
            .capabilities
            .iter()
            .map(|k| task_kind_to_pb(*k) as i32)
            .collect(),
        alive: w.alive,
        last_heartbeat_unix_ms: w.last_heartbeat_unix_ms,
        running_task_ids: w.running_task_ids.iter().map(|t| t.to_string()).collect(),
        tasks_completed: w.record.tasks_completed,
        tasks_failed: w.record.tasks_failed,
    }
}

pub(crate) fn lease_ref_from_pb(l: Option<pb::LeaseRef>) -> Result<LeaseRef, Status> {
    let l = l.ok_or_else(|| Status::invalid_argument("field `lease`: missing"))?;
    Ok(LeaseRef {
        lease_id: l.lease_id.into(),
        task_id: l.task_id.into(),
        attempt: l.attempt,
    })
}

pub(crate) fn lease_ref_to_pb(l: &LeaseRef) -> pb::LeaseRef {
    pb::LeaseRef {
        lease_id: l.lease_id.to_string(),
        task_id: l.task_id.to_string(),
        attempt: l.attempt,
    }
}

pub(crate) fn task_to_pb(t: LeasedTask) -> pb::Task {
    let lease_id = t
        .task
        .lease
        .as_ref()
        .map(|l| l.lease_id.to_string())
        .unwrap_or_default();
    pb::Task {
        task_id: t.task.id.into(),
        job_id: t.task.job_id.into(),
        kind: task_kind_to_pb(t.task.kind) as i32,
        attempt: t.task.attempt,
        lease_id,
        lease_ttl_ms: t.lease_ttl.as_millis() as u32,
        job_toml: t.job_toml,
        base_dir: t.base_dir,
        params_json: t.task.params_json,
        input_keys: t.task.input_keys.iter().map(CacheKey::to_string).collect(),
        output_keys: t.task.output_keys.iter().map(CacheKey::to_string).collect(),
        display_exposure: t.display_exposure,
    }
}
