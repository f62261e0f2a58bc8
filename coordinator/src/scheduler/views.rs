//! Read-only views of the scheduler's state as clients see them (jobs with their stage
//! counters and why they wait, workers with their leases and blocklists): functions over
//! [`State`] that copy out what a response or a dashboard page needs.

use std::time::Instant;

use super::{JobEntry, Policy, State, WorkerEntry};
use crate::model::{JobId, JobRecord, TaskId, TaskKind, UnixMs, WorkerId, WorkerRecord};

/// One stage's counters as shown to clients.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct StageView {
    pub(crate) stage: String,
    pub(crate) done: u64,
    pub(crate) total: u64,
    pub(crate) running: u64,
    pub(crate) failed: u64,
}

/// A job's status as shown to clients.
#[derive(Clone, Debug, PartialEq)]
pub struct JobView {
    pub(crate) record: JobRecord,
    pub(crate) frames_done: u32,
    pub(crate) stages: Vec<StageView>,
    /// Why the job makes no progress now ("" when it does or is finished).
    pub(crate) waiting: String,
    /// CPU time the workers reported for the job's completed tasks, in seconds.
    pub worker_cpu_seconds: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct WorkerView {
    pub record: WorkerRecord,
    pub alive: bool,
    pub(crate) last_heartbeat_unix_ms: UnixMs,
    pub(crate) running_task_ids: Vec<TaskId>,
    /// The unfinished jobs and task kinds the worker is blocklisted for (it failed them
    /// `Policy::blocklist_after` times), in job order.
    pub blocklisted: Vec<(JobId, TaskKind)>,
}

/// The job's status without its waiting reason (which needs the workers: [`view_of`]).
pub(super) fn job_view(job: &JobEntry) -> JobView {
    JobView {
        frames_done: job.record.frame_keys.iter().flatten().count() as u32,
        stages: job
            .stages
            .iter()
            .map(|(stage, c)| StageView {
                stage: stage.clone(),
                done: c.done,
                total: c.total,
                running: c.running,
                failed: c.failed,
            })
            .collect(),
        record: job.record.clone(),
        waiting: String::new(),
        worker_cpu_seconds: job.cpu_seconds,
    }
}

/// The job's status with why it waits, if it does.
pub(super) fn view_of(st: &State, job: &JobEntry, policy: &Policy) -> JobView {
    JobView {
        waiting: waiting_reason(st, job, policy),
        ..job_view(job)
    }
}

/// Why a job that is not finished makes no progress now, or `""`: it has tasks waiting,
/// none running, and no live worker that could take one (none connected, or every live
/// worker's cache below the lease minimum).
fn waiting_reason(st: &State, job: &JobEntry, policy: &Policy) -> String {
    if job.record.state.is_terminal() || job.open_tasks == 0 {
        return String::new();
    }
    if job.stages.values().any(|c| c.running > 0) {
        return String::new();
    }
    let now = Instant::now();
    let live: Vec<&WorkerEntry> = st
        .workers
        .values()
        .filter(|w| w.is_alive(now, policy.lease_ttl))
        .collect();
    if live.is_empty() {
        return "waiting for a worker: none is connected".into();
    }
    let min = policy.min_cache_free_bytes;
    let low: Vec<String> = live
        .iter()
        .filter_map(|w| {
            w.cache_free_bytes
                .filter(|f| *f < min)
                .map(|f| format!("{} has {} MiB", w.record.id, f >> 20))
        })
        .collect();
    if low.len() == live.len() {
        return format!(
            "waiting: every worker's cache has less free space than the {} MiB a lease \
             needs ({}); free space in the cache or lower --min-cache-free-mb",
            min >> 20,
            low.join(", ")
        );
    }
    String::new()
}

/// Every known worker, sorted by id.
pub(super) fn worker_views(st: &State, policy: &Policy) -> Vec<WorkerView> {
    let now = Instant::now();
    let mut out: Vec<WorkerView> = st
        .workers
        .values()
        .map(|w| WorkerView {
            record: w.record.clone(),
            alive: w.is_alive(now, policy.lease_ttl),
            last_heartbeat_unix_ms: w.last_seen_unix_ms,
            running_task_ids: w.running.iter().cloned().collect(),
            blocklisted: blocklisted_for(st, &w.record.id, policy.blocklist_after),
        })
        .collect();
    out.sort_by(|a, b| a.record.id.cmp(&b.record.id));
    out
}

/// The unfinished jobs and task kinds `worker_id` is blocklisted for (failed
/// `blocklist_after` times), in job order.
fn blocklisted_for(
    st: &State,
    worker_id: &WorkerId,
    blocklist_after: u32,
) -> Vec<(JobId, TaskKind)> {
    let mut out = Vec::new();
    for id in st.job_order.values() {
        let Some(job) = st.jobs.get(id).filter(|j| !j.record.state.is_terminal()) else {
            continue;
        };
        let mut kinds: Vec<TaskKind> = job
            .failures_by_worker
            .iter()
            .filter(|((w, _), n)| w == worker_id && **n >= blocklist_after)
            .map(|((_, kind), _)| *kind)
            .collect();
        kinds.sort_by_key(|k| k.as_str());
        out.extend(kinds.into_iter().map(|k| (id.clone(), k)));
    }
    out
}
