//! The scheduler: jobs, tasks, workers and leases in memory, every change journalled
//! through `Journal`. This is the coordinator's state machine; [`crate::server`] exposes it
//! over gRPC.
//!
//! Scheduling: queued tasks are ordered by priority (higher first), then by job submission,
//! then by task creation (FIFO). A worker asking for work gets the first task it may run
//! (capability, not blocklisted for the task's kind in that job, not a task that already
//! failed on it while another worker could take it); among the first few candidates of equal
//! priority it prefers one whose inputs it produced (cache locality).
//!
//! Leases: a lease lasts `lease_ttl` and is renewed by heartbeats naming it. An expired lease
//! requeues its task; after a restart every running task gets one TTL for its worker to
//! re-register and claim it. Every worker message names `(lease_id, epoch)`; a message whose
//! lease is not the task's current one is rejected, and a completion is idempotent per
//! `(task, attempt)`.
//!
//! This module holds the policy, the state and the [`Scheduler`]'s API; its private
//! submodules hold the pieces: the request types (`requests`), client views (`views`), job
//! events (`events`), the dispatch queue (`index`), lease expiries and holder checks
//! (`leases`), job and task state transitions (`transitions`), rebuilding from the journal
//! (`restore`) and the steps of a submission (`submission`).

mod events;
mod index;
mod leases;
mod requests;
mod restore;
mod submission;
mod transitions;
mod views;

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use glimpse_common::display::ExposureProbe;
use tokio::sync::{Notify, broadcast};

use crate::jobspec::JobSummary;
use crate::journal::{Commit, Journal};
use crate::model::*;
use crate::plan::{self, JobContext, Plan};
use crate::store::{Mutation, Snapshot};

pub(crate) use events::{JobEvent, JobEventKind, Watch};
pub(crate) use requests::{
    CompleteRequest, FailRequest, LeaseRef, LeasedTask, RegisterRequest, RegisterResponse,
    SubmitRequest, SubmitResponse,
};
pub use views::{JobView, WorkerView};

use events::EVENT_BUFFER;
use index::{DispatchIndex, QueueKey};
use leases::LeaseExpiries;
use transitions::describe;
use views::{job_view, view_of};

/// Scheduling and failure policy.
#[derive(Clone, Debug)]
pub struct Policy {
    pub(crate) lease_ttl: Duration,
    pub(crate) heartbeat_interval: Duration,
    /// Failures (task faults and lease expiries) after which a task, and its job, fail.
    pub(crate) max_attempts: u32,
    /// Failures of one task kind in one job after which a worker gets no more of them.
    pub(crate) blocklist_after: u32,
    /// A worker reporting less free cache space than this gets no lease.
    pub(crate) min_cache_free_bytes: u64,
    pub cache_dir: PathBuf,
    /// Accept `mode = "noop"` jobs (empty tasks: the dispatch benchmark and protocol tests).
    pub(crate) allow_noop_jobs: bool,
    /// Resolves each job's `auto` exposure at submission (`None`: the workers do).
    pub(crate) exposure_probe: Option<Arc<dyn ExposureProbe>>,
}

impl Default for Policy {
    fn default() -> Self {
        Policy {
            lease_ttl: Duration::from_secs(10),
            heartbeat_interval: Duration::from_secs(3),
            max_attempts: 3,
            blocklist_after: 2,
            min_cache_free_bytes: 256 << 20,
            cache_dir: PathBuf::from("cache"),
            allow_noop_jobs: false,
            exposure_probe: None,
        }
    }
}

/// Errors that cross the RPC boundary; `crate::convert` maps them to gRPC codes.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SchedError {
    #[error("{0} not found")]
    NotFound(String),
    #[error("{}{message}", if field.is_empty() { String::new() } else { format!("field `{field}`: ") })]
    InvalidArgument { field: String, message: String },
    /// The caller's worker session is unknown or stale: it must register again.
    #[error("{0}")]
    StaleSession(String),
    /// The request names something that exists with other content (an idempotency key).
    #[error("{0}")]
    AlreadyExists(String),
    #[error("{0}")]
    Internal(String),
}

#[derive(Clone, Copy, Debug, Default)]
struct StageCounts {
    done: u64,
    total: u64,
    running: u64,
    failed: u64,
}

struct JobEntry {
    record: JobRecord,
    summary: JobSummary,
    plan: Arc<dyn Plan>,
    /// The job's tasks in creation order.
    task_ids: Vec<TaskId>,
    open_tasks: usize,
    stages: BTreeMap<String, StageCounts>,
    /// Failures per (worker, kind).
    failures_by_worker: HashMap<(WorkerId, TaskKind), u32>,
    /// CPU seconds of the completed tasks (as their workers reported them).
    cpu_seconds: f64,
    next_event_seq: u64,
    events: broadcast::Sender<Arc<JobEvent>>,
    logs: VecDeque<JobEvent>,
}

impl JobEntry {
    /// A job without tasks or events yet.
    fn new(record: JobRecord, summary: JobSummary, plan: Arc<dyn Plan>) -> Self {
        JobEntry {
            record,
            summary,
            plan,
            task_ids: Vec::new(),
            open_tasks: 0,
            stages: BTreeMap::new(),
            failures_by_worker: HashMap::new(),
            cpu_seconds: 0.0,
            next_event_seq: 1,
            events: broadcast::channel(EVENT_BUFFER).0,
            logs: VecDeque::new(),
        }
    }
}

struct TaskEntry {
    record: TaskRecord,
    job_seq: u64,
    /// Running when the coordinator restarted: an expiry is not the task's fault.
    recovered: bool,
    leased_at: Option<Instant>,
    queued_at: Instant,
}

impl TaskEntry {
    /// The task's place in the dispatch queue.
    fn queue_key(&self) -> QueueKey {
        QueueKey::new(
            self.record.priority,
            self.job_seq,
            self.record.seq,
            self.record.id.clone(),
        )
    }
}

struct WorkerEntry {
    record: WorkerRecord,
    /// Registered with this coordinator process (false for workers loaded from the journal).
    connected: bool,
    last_seen: Instant,
    last_seen_unix_ms: UnixMs,
    running: HashSet<TaskId>,
    /// Free bytes in the worker's view of the cache, as last reported (`None`: not yet).
    cache_free_bytes: Option<u64>,
}

impl WorkerEntry {
    /// Connected to this process and heard from within `lease_ttl`.
    fn is_alive(&self, now: Instant, lease_ttl: Duration) -> bool {
        self.connected && now.duration_since(self.last_seen) <= lease_ttl
    }
}

struct State {
    jobs: HashMap<JobId, JobEntry>,
    job_order: BTreeMap<u64, JobId>,
    /// Idempotency key → the job it created.
    idempotency: HashMap<String, JobId>,
    tasks: HashMap<TaskId, TaskEntry>,
    /// The queued tasks in dispatch order, and who produced each cache key.
    index: DispatchIndex,
    /// When the lease of each running task expires.
    leases: LeaseExpiries,
    workers: HashMap<WorkerId, WorkerEntry>,
    next_job_seq: u64,
    next_task_seq: u64,
    next_worker: u64,
    next_lease: u64,
    boot: String,
    /// Bumped on every job event: what the dashboard's live views wait on.
    changes: tokio::sync::watch::Sender<u64>,
}

impl State {
    /// No jobs, tasks or workers; leases last `lease_ttl`.
    fn empty(lease_ttl: Duration) -> Self {
        State {
            jobs: HashMap::new(),
            job_order: BTreeMap::new(),
            idempotency: HashMap::new(),
            tasks: HashMap::new(),
            index: DispatchIndex::default(),
            leases: LeaseExpiries::new(lease_ttl),
            workers: HashMap::new(),
            next_job_seq: 1,
            next_task_seq: 1,
            next_worker: 1,
            next_lease: 1,
            boot: boot_nonce(),
            changes: tokio::sync::watch::channel(0).0,
        }
    }
}

/// The coordinator's state machine. Cheap to share (`Arc`).
pub struct Scheduler {
    state: Mutex<State>,
    /// Woken whenever tasks become queued (long-polling `LeaseTask` callers wait on it).
    work_available: Notify,
    journal: Journal,
    policy: Policy,
}

fn boot_nonce() -> String {
    let mut h = blake3::Hasher::new();
    h.update(&now_unix_ms().to_le_bytes());
    h.update(&std::process::id().to_le_bytes());
    let t = Instant::now();
    h.update(format!("{t:?}").as_bytes());
    h.finalize().to_hex()[..8].to_string()
}

impl Scheduler {
    /// Rebuilds the index from `snapshot` (what the store held) and starts scheduling.
    pub(crate) fn new(
        policy: Policy,
        journal: Journal,
        snapshot: Snapshot,
    ) -> Result<Self, SchedError> {
        let state = State::restore(snapshot, policy.lease_ttl, Instant::now())?;
        for kind in TaskKind::ALL {
            state.index.publish_queue_depth(kind);
        }
        metrics::gauge!("glimpse_workers_alive").set(0.0);
        Ok(Scheduler {
            state: Mutex::new(state),
            work_available: Notify::new(),
            journal,
            policy,
        })
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock is a bug; keep serving what is consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    async fn durable(commit: Commit) -> Result<(), SchedError> {
        match commit.await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(SchedError::Internal(e)),
            Err(_) => Err(SchedError::Internal(
                "the journal writer has stopped".into(),
            )),
        }
    }

    // ---------------------------------------------------------------------------------
    // Job API
    // ---------------------------------------------------------------------------------

    pub(crate) async fn submit(&self, req: SubmitRequest) -> Result<SubmitResponse, SchedError> {
        // Cheap checks first, then (off the async runtime) the scene and the frame keys.
        submission::check_request(&req, &self.policy).await?;
        if let Some(id) = self.lock().resubmitted(&req)? {
            return Ok(SubmitResponse {
                job_id: id,
                created: false,
                warnings: Vec::new(),
            });
        }
        let summary = submission::validate_job(&req, &self.policy).await?;
        let plan = plan::for_mode(summary.mode());
        let (resp, commit) = {
            let mut st = self.lock();
            if let Some(id) = st.resubmitted(&req)? {
                return Ok(SubmitResponse {
                    job_id: id,
                    created: false,
                    warnings: summary.warnings,
                });
            }
            self.admit_job(&mut st, req, summary, plan)
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await?;
        Ok(resp)
    }

    /// A receiver that sees a new value whenever any job has an event (progress, a decision,
    /// a log line, its end).
    pub(crate) fn subscribe_changes(&self) -> tokio::sync::watch::Receiver<u64> {
        self.lock().changes.subscribe()
    }

    /// The most recent log lines of job `job_id` (up to `lines`), oldest first.
    pub(crate) fn recent_logs(&self, job_id: &str, lines: usize) -> Vec<LogLine> {
        let st = self.lock();
        let Some(job) = st.jobs.get(job_id) else {
            return Vec::new();
        };
        let skip = job.logs.len().saturating_sub(lines);
        job.logs
            .iter()
            .skip(skip)
            .filter_map(|e| match &e.kind {
                JobEventKind::Log(l) => Some(l.clone()),
                _ => None,
            })
            .collect()
    }

    pub fn get_job(&self, job_id: &str) -> Result<JobView, SchedError> {
        let st = self.lock();
        st.jobs
            .get(job_id)
            .map(|job| view_of(&st, job, &self.policy))
            .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))
    }

    /// The job's plan report (`Plan::report`) and its mode.
    pub(crate) fn job_report(
        &self,
        job_id: &str,
    ) -> Result<(String, serde_json::Value), SchedError> {
        let st = self.lock();
        let job = st
            .jobs
            .get(job_id)
            .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))?;
        let ctx = JobContext {
            job: &job.record,
            summary: &job.summary,
            cache_dir: &self.policy.cache_dir,
            open_tasks: job.open_tasks,
        };
        Ok((job.plan.name().to_string(), job.plan.report(&ctx)))
    }

    /// Every task of a job (finished ones included), in creation order: for reports such as
    /// `glimpse run`'s `report.json`. Empty for an unknown job.
    pub fn job_tasks(&self, job_id: &str) -> Vec<TaskRecord> {
        let st = self.lock();
        let Some(job) = st.jobs.get(job_id) else {
            return Vec::new();
        };
        job.task_ids
            .iter()
            .filter_map(|id| st.tasks.get(id).map(|t| t.record.clone()))
            .collect()
    }

    pub(crate) fn list_jobs(&self, states: &[JobState], limit: usize) -> Vec<JobView> {
        let st = self.lock();
        let limit = if limit == 0 { usize::MAX } else { limit };
        st.job_order
            .values()
            .filter_map(|id| st.jobs.get(id))
            .filter(|j| states.is_empty() || states.contains(&j.record.state))
            .take(limit)
            .map(|job| view_of(&st, job, &self.policy))
            .collect()
    }

    pub(crate) async fn cancel_job(
        &self,
        job_id: &str,
        reason: &str,
    ) -> Result<JobView, SchedError> {
        let (view, commit) = {
            let mut st = self.lock();
            let job = st
                .jobs
                .get(job_id)
                .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))?;
            if job.record.state.is_terminal() {
                return Ok(job_view(job));
            }
            let job_id = job.record.id.clone();
            let reason = if reason.is_empty() {
                "cancelled by the user".to_string()
            } else {
                format!("cancelled: {reason}")
            };
            let mut tx = Vec::new();
            st.finish_job(&job_id, JobState::Cancelled, reason, &mut tx);
            (job_view(&st.jobs[&job_id]), self.journal.write(tx))
        };
        Self::durable(commit).await?;
        Ok(view)
    }

    pub(crate) fn watch(&self, job_id: &str, backlog_lines: usize) -> Result<Watch, SchedError> {
        let st = self.lock();
        let job = st
            .jobs
            .get(job_id)
            .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))?;
        let live = (!job.record.state.is_terminal()).then(|| job.events.subscribe());
        let backlog_lines = if backlog_lines == 0 {
            100
        } else {
            backlog_lines
        };
        let skip = job.logs.len().saturating_sub(backlog_lines);
        Ok(Watch {
            snapshot: JobEvent {
                sequence: job.next_event_seq - 1,
                kind: JobEventKind::Snapshot(job_view(job)),
            },
            backlog: job.logs.iter().skip(skip).cloned().collect(),
            live,
        })
    }

    /// A current snapshot (for a watcher that fell behind the live feed).
    pub(crate) fn snapshot_event(&self, job_id: &str) -> Option<JobEvent> {
        let st = self.lock();
        st.jobs.get(job_id).map(|job| JobEvent {
            sequence: job.next_event_seq - 1,
            kind: JobEventKind::Snapshot(job_view(job)),
        })
    }

    pub fn list_workers(&self) -> Vec<WorkerView> {
        views::worker_views(&self.lock(), &self.policy)
    }

    /// Records a worker's free cache space; says so in the coordinator's log when it falls
    /// below the lease minimum or recovers.
    fn note_cache_space(&self, st: &mut State, worker_id: &str, free: u64) {
        let min = self.policy.min_cache_free_bytes;
        let Some(w) = st.workers.get_mut(worker_id) else {
            return;
        };
        let was_low = w.cache_free_bytes.is_some_and(|f| f < min);
        w.cache_free_bytes = Some(free);
        match (was_low, free < min) {
            (false, true) => tracing::warn!(
                worker = %worker_id,
                free_mib = free >> 20,
                min_mib = min >> 20,
                "worker's cache is nearly full: it gets no tasks until space is freed"
            ),
            (true, false) => {
                tracing::info!(worker = %worker_id, free_mib = free >> 20, "worker's cache has space again")
            }
            _ => {}
        }
    }

    // ---------------------------------------------------------------------------------
    // Worker API
    // ---------------------------------------------------------------------------------

    pub(crate) async fn register(
        &self,
        req: RegisterRequest,
    ) -> Result<RegisterResponse, SchedError> {
        let (resp, commit) = {
            let mut st = self.lock();
            let now = Instant::now();
            let mut tx = Vec::new();
            let previous = req
                .previous_worker_id
                .filter(|id| st.workers.contains_key(id));
            let id = match previous {
                Some(id) => id,
                None => {
                    let n = st.next_worker;
                    st.next_worker += 1;
                    WorkerId::from(format!("w-{}-{n}", st.boot))
                }
            };
            let epoch = st.workers.get(&id).map_or(1, |w| w.record.epoch + 1);
            let (completed, failed) = st.workers.get(&id).map_or((0, 0), |w| {
                (w.record.tasks_completed, w.record.tasks_failed)
            });
            let held: HashSet<&LeaseId> = req.held_leases.iter().map(|l| &l.lease_id).collect();
            let previous_running: Vec<TaskId> = st
                .workers
                .get(&id)
                .map(|w| w.running.iter().cloned().collect())
                .unwrap_or_default();
            let mut kept = HashSet::new();
            for task_id in previous_running {
                let holds = st.tasks.get(&task_id).is_some_and(|t| {
                    t.record.state == TaskState::Running
                        && t.record
                            .lease
                            .as_ref()
                            .is_some_and(|l| held.contains(&l.lease_id))
                });
                if holds {
                    st.tasks.get_mut(&task_id).expect("checked").recovered = false;
                    st.leases.grant(&task_id, now);
                    kept.insert(task_id);
                } else if st
                    .tasks
                    .get(&task_id)
                    .is_some_and(|t| t.record.state == TaskState::Running)
                {
                    // The new session does not hold it: give it back without penalty.
                    st.requeue(&task_id, "released on re-register", false, &mut tx);
                }
            }
            let record = WorkerRecord {
                id: id.clone(),
                hostname: req.hostname,
                address: req.address,
                threads: req.threads,
                capabilities: req.capabilities,
                epoch,
                tasks_completed: completed,
                tasks_failed: failed,
            };
            tx.push(Mutation::PutWorker(record.clone()));
            st.workers.insert(
                id.clone(),
                WorkerEntry {
                    record,
                    connected: true,
                    last_seen: now,
                    last_seen_unix_ms: now_unix_ms(),
                    running: kept,
                    cache_free_bytes: None,
                },
            );
            self.update_alive_gauge(&st);
            tracing::debug!(worker = %id, epoch, "worker registered");
            (
                RegisterResponse {
                    worker_id: id,
                    epoch,
                },
                self.journal.write(tx),
            )
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await?;
        Ok(resp)
    }

    fn update_alive_gauge(&self, st: &State) {
        let now = Instant::now();
        let alive = st
            .workers
            .values()
            .filter(|w| w.is_alive(now, self.policy.lease_ttl))
            .count();
        metrics::gauge!("glimpse_workers_alive").set(alive as f64);
    }

    fn check_session(&self, st: &mut State, worker_id: &str, epoch: u64) -> Result<(), SchedError> {
        match st.workers.get_mut(worker_id) {
            Some(w) if w.connected && w.record.epoch == epoch => {
                w.last_seen = Instant::now();
                w.last_seen_unix_ms = now_unix_ms();
                Ok(())
            }
            Some(w) if w.connected => Err(SchedError::StaleSession(format!(
                "worker {worker_id}: epoch {epoch} is stale (current {}): register again",
                w.record.epoch
            ))),
            _ => Err(SchedError::StaleSession(format!(
                "worker {worker_id} is not registered with this coordinator: register again"
            ))),
        }
    }

    /// Long poll for a task: returns one as soon as the worker may run one, or `None` after
    /// `wait`.
    pub(crate) async fn lease(
        &self,
        worker_id: &str,
        epoch: u64,
        wait: Duration,
        cache_free_bytes: u64,
    ) -> Result<Option<LeasedTask>, SchedError> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let notified = self.work_available.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut st = self.lock();
                self.check_session(&mut st, worker_id, epoch)?;
                self.note_cache_space(&mut st, worker_id, cache_free_bytes);
                if cache_free_bytes >= self.policy.min_cache_free_bytes
                    && let Some(leased) = self.try_lease(&mut st, worker_id)
                {
                    return Ok(Some(leased));
                }
            }
            tokio::select! {
                _ = &mut notified => {}
                _ = tokio::time::sleep_until(deadline) => return Ok(None),
            }
            if cache_free_bytes < self.policy.min_cache_free_bytes {
                // Free space is only re-measured by the worker's next request.
                tokio::time::sleep_until(deadline).await;
                return Ok(None);
            }
        }
    }

    fn eligible(&self, st: &State, task: &TaskEntry, worker: &WorkerEntry) -> bool {
        let t = &task.record;
        if !worker.record.capabilities.is_empty() && !worker.record.capabilities.contains(&t.kind) {
            return false;
        }
        let Some(job) = st.jobs.get(&t.job_id) else {
            return false;
        };
        let blocked = |w: &WorkerId| {
            job.failures_by_worker
                .get(&(w.clone(), t.kind))
                .is_some_and(|n| *n >= self.policy.blocklist_after)
        };
        if blocked(&worker.record.id) {
            return false;
        }
        if t.failed_workers.contains(&worker.record.id) {
            // Not on the same worker again, unless no other live worker could take it.
            let now = Instant::now();
            let other = st.workers.values().any(|w| {
                w.record.id != worker.record.id
                    && w.is_alive(now, self.policy.lease_ttl)
                    && (w.record.capabilities.is_empty() || w.record.capabilities.contains(&t.kind))
                    && !t.failed_workers.contains(&w.record.id)
                    && !blocked(&w.record.id)
            });
            if other {
                return false;
            }
        }
        true
    }

    fn try_lease(&self, st: &mut State, worker_id: &str) -> Option<LeasedTask> {
        let worker = st.workers.get(worker_id)?;
        let key = st.index.pick(
            worker_id,
            |task_id| st.tasks[task_id].record.input_keys.as_slice(),
            |task_id| self.eligible(st, &st.tasks[task_id], worker),
        )?;
        let now = Instant::now();
        let lease_id = LeaseId::from(format!("l-{}-{}", st.boot, st.next_lease));
        st.next_lease += 1;
        let epoch = st.workers[worker_id].record.epoch;
        let task_id = key.task_id().clone();
        let task = st.tasks.get_mut(&task_id).expect("queued task exists");
        task.record.state = TaskState::Running;
        task.record.attempt += 1;
        task.record.worker_id = Some(WorkerId::from(worker_id));
        task.record.lease = Some(Lease {
            lease_id,
            worker_id: WorkerId::from(worker_id),
            epoch,
            granted_unix_ms: now_unix_ms(),
        });
        task.recovered = false;
        task.leased_at = Some(now);
        metrics::histogram!("glimpse_task_queue_seconds", "kind" => task.record.kind.as_str())
            .record(now.duration_since(task.queued_at).as_secs_f64());
        let record = task.record.clone();
        let kind = record.kind;
        st.index.remove(&key, kind);
        st.index.publish_queue_depth(kind);
        metrics::counter!("glimpse_tasks_dispatched_total", "kind" => kind.as_str()).increment(1);
        st.leases.grant(&task_id, now);
        st.workers
            .get_mut(worker_id)
            .expect("worker exists")
            .running
            .insert(task_id);
        let mut tx = vec![Mutation::PutTask(record.clone())];
        let job = st.jobs.get_mut(&record.job_id).expect("task's job exists");
        let c = job.stages.entry(record.stage.clone()).or_default();
        c.running += 1;
        if job.record.state == JobState::Queued {
            job.record.state = JobState::Running;
            tx.push(Mutation::PutJob(job.record.clone()));
        }
        let leased = LeasedTask {
            job_toml: job.record.job_toml.clone(),
            base_dir: job.record.base_dir.clone(),
            display_exposure: job.record.display_exposure,
            task: record,
            lease_ttl: self.policy.lease_ttl,
        };
        let job_id = leased.task.job_id.clone();
        st.progress(&job_id);
        self.journal.write_async(tx);
        Some(leased)
    }

    /// Renews the leases the worker names; answers the ones it must abandon, and whether it
    /// must register again.
    pub(crate) fn heartbeat(
        &self,
        worker_id: &str,
        epoch: u64,
        held_leases: &[LeaseRef],
        cache_free_bytes: u64,
    ) -> (Vec<LeaseRef>, bool) {
        let mut st = self.lock();
        if self.check_session(&mut st, worker_id, epoch).is_err() {
            return (Vec::new(), true);
        }
        self.note_cache_space(&mut st, worker_id, cache_free_bytes);
        let now = Instant::now();
        let mut cancelled = Vec::new();
        for l in held_leases {
            let current = st
                .tasks
                .get(&l.task_id)
                .is_some_and(|t| leases::held_by(&t.record, worker_id, l));
            if current {
                st.leases.renew(&l.task_id, now);
            } else {
                cancelled.push(l.clone());
            }
        }
        (cancelled, false)
    }

    /// Whether `lease` is the current lease of its task, held by `worker_id` from session
    /// `epoch` or later.
    fn lease_is_current(st: &State, worker_id: &str, epoch: u64, lease: &LeaseRef) -> bool {
        leases::is_current(
            st.tasks.get(&lease.task_id).map(|t| &t.record),
            st.workers.get(worker_id).map(|w| w.record.epoch),
            worker_id,
            epoch,
            lease,
        )
    }

    /// Accepts a completion if its lease is current (or was accepted before: idempotent per
    /// `(task, attempt)`); returns whether it is accepted.
    pub(crate) async fn complete(&self, req: CompleteRequest) -> Result<bool, SchedError> {
        let commit = {
            let mut st = self.lock();
            let Some(task) = st.tasks.get(&req.lease.task_id) else {
                return Ok(false);
            };
            let r = &task.record;
            if r.state == TaskState::Succeeded
                && r.completed_attempt == req.lease.attempt
                && r.lease
                    .as_ref()
                    .is_some_and(|l| l.lease_id == req.lease.lease_id)
            {
                return Ok(true);
            }
            if !Self::lease_is_current(&st, req.worker_id.as_str(), req.epoch, &req.lease) {
                metrics::counter!("glimpse_completions_rejected_total").increment(1);
                tracing::warn!(task = %req.lease.task_id, lease = %req.lease.lease_id,
                    worker = %req.worker_id, "rejected a completion whose lease is not current");
                return Ok(false);
            }
            if let Some(missing) = r.output_keys.iter().find(|k| !req.output_keys.contains(k)) {
                return Err(SchedError::InvalidArgument {
                    field: "output_keys".into(),
                    message: format!("task {} must write {missing}", r.id),
                });
            }
            let mut tx = Vec::new();
            st.accept_completion(req, &self.policy, &mut tx);
            self.journal.write(tx)
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await?;
        Ok(true)
    }

    pub(crate) async fn fail(&self, req: FailRequest) -> Result<(), SchedError> {
        let commit = {
            let mut st = self.lock();
            if !Self::lease_is_current(&st, req.worker_id.as_str(), req.epoch, &req.lease) {
                return Ok(());
            }
            let mut tx = Vec::new();
            st.task_failed(req, &self.policy, &mut tx);
            self.journal.write(tx)
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await
    }

    pub(crate) async fn release(
        &self,
        worker_id: &str,
        epoch: u64,
        lease: &LeaseRef,
    ) -> Result<(), SchedError> {
        let commit = {
            let mut st = self.lock();
            if !Self::lease_is_current(&st, worker_id, epoch, lease) {
                return Ok(());
            }
            let mut tx = Vec::new();
            st.requeue(&lease.task_id, "released by its worker", false, &mut tx);
            self.journal.write(tx)
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await
    }

    /// Appends worker log lines to a job's log (only while the lease is current).
    pub(crate) fn report_log(
        &self,
        worker_id: &str,
        epoch: u64,
        lease: &LeaseRef,
        lines: Vec<LogLine>,
    ) {
        let mut st = self.lock();
        if !Self::lease_is_current(&st, worker_id, epoch, lease) {
            return;
        }
        let job_id = st.tasks[&lease.task_id].record.job_id.clone();
        let mut tx = Vec::new();
        for mut line in lines {
            line.worker_id = Some(WorkerId::from(worker_id));
            line.task_id = Some(lease.task_id.clone());
            st.log_line(&job_id, line, &mut tx);
        }
        self.journal.write_async(tx);
    }

    /// A worker's process is known to have exited (its supervisor saw it): its leases expire
    /// now instead of after their TTL, and it is no longer alive. Returns the leases expired.
    pub fn worker_exited(&self, hostname: &str) -> usize {
        {
            let mut st = self.lock();
            let now = Instant::now();
            let held: Vec<TaskId> = st
                .workers
                .values_mut()
                .filter(|w| w.record.hostname == hostname && w.connected)
                .flat_map(|w| {
                    w.connected = false;
                    w.running.iter().cloned().collect::<Vec<_>>()
                })
                .collect();
            for task_id in held {
                st.leases.expire(&task_id, now);
            }
        }
        self.expire_leases()
    }

    /// Requeues every task whose lease has expired and marks silent workers dead. Returns the
    /// number of leases that expired.
    pub(crate) fn expire_leases(&self) -> usize {
        let now = Instant::now();
        let mut st = self.lock();
        let expired = st.leases.expired(now);
        let mut tx = Vec::new();
        for task_id in &expired {
            let Some(t) = st.tasks.get(task_id) else {
                st.leases.remove(task_id);
                continue;
            };
            if t.record.state != TaskState::Running {
                st.leases.remove(task_id);
                continue;
            }
            let recovered = t.recovered;
            metrics::counter!("glimpse_lease_expiries_total").increment(1);
            let worker = t.record.worker_id.clone().unwrap_or_default();
            tracing::warn!(task = %task_id, %worker, "lease expired; requeueing");
            st.requeue(task_id, "lease expired", !recovered, &mut tx);
            if let Some(t) = st.tasks.get(task_id)
                && t.record.state == TaskState::Queued
                && t.record.failures >= self.policy.max_attempts
            {
                let job_id = t.record.job_id.clone();
                let reason = format!(
                    "task {task_id} ({}) lost its worker {} times (last on worker {worker}); giving up",
                    describe(&t.record),
                    t.record.failures
                );
                st.set_task_terminal(task_id, TaskState::Failed, &mut tx);
                st.finish_job(&job_id, JobState::Failed, reason, &mut tx);
            }
        }
        self.update_alive_gauge(&st);
        let n = expired.len();
        let any = !tx.is_empty();
        self.journal.write_async(tx);
        drop(st);
        if any {
            self.work_available.notify_waiters();
        }
        n
    }
}
