//! The dispatch index: jobs, tasks, workers and leases in memory, every change journalled
//! through [`Journal`]. This is the coordinator's state machine; [`crate::server`] exposes it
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

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use glimpse_common::display::ExposureProbe;
use glimpse_common::task::{TaskOutcome, TaskParams};
use tokio::sync::{Notify, broadcast};

use crate::jobspec::{self, JobSummary};
use crate::journal::{Commit, Journal};
use crate::model::*;
use crate::plan::{self, CompletedTask, JobContext, Plan, PlanEnd, PlanStep};
use crate::store::{Mutation, Snapshot};

/// Scheduling and failure policy.
#[derive(Clone, Debug)]
pub struct Policy {
    pub lease_ttl: Duration,
    pub heartbeat_interval: Duration,
    /// Failures (task faults and lease expiries) after which a task, and its job, fail.
    pub max_attempts: u32,
    /// Failures of one task kind in one job after which a worker gets no more of them.
    pub blocklist_after: u32,
    /// A worker reporting less free cache space than this gets no lease.
    pub min_cache_free_bytes: u64,
    pub cache_dir: PathBuf,
    /// Accept `mode = "noop"` jobs (empty tasks: the dispatch benchmark and protocol tests).
    pub allow_noop_jobs: bool,
    /// Resolves each job's `auto` exposure at submission (`None`: the workers do).
    pub exposure_probe: Option<Arc<dyn ExposureProbe>>,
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

/// Verifies the cached entries among `keys` (missing ones are skipped); damaged ones are
/// quarantined by the check.
fn quarantine_damaged(cache_dir: &std::path::Path, keys: &[String]) {
    let Ok(cache) = glimpse_common::cache::FrameCache::open(cache_dir) else {
        return;
    };
    for key in keys {
        if let Ok(key) = glimpse_common::cache::CacheKey::parse(key)
            && (cache.contains(&key) || cache.contains_blob(&key))
            && let Err(why) = cache.verify(&key)
        {
            tracing::warn!("cached frame {why}: it will be rendered again");
        }
    }
}

/// Longest a submission's validation (scene load, frame keys) may take.
const VALIDATION_TIMEOUT: Duration = Duration::from_secs(300);

/// Errors that cross the RPC boundary; [`crate::convert`] maps them to gRPC codes.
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

/// One stage's counters as shown to clients.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageView {
    pub stage: String,
    pub done: u64,
    pub total: u64,
    pub running: u64,
    pub failed: u64,
}

/// A job's status as shown to clients.
#[derive(Clone, Debug, PartialEq)]
pub struct JobView {
    pub record: JobRecord,
    pub frames_done: u32,
    pub stages: Vec<StageView>,
    /// Why the job makes no progress now ("" when it does or is finished).
    pub waiting: String,
    /// CPU time the workers reported for the job's completed tasks, in seconds.
    pub worker_cpu_seconds: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub enum JobEventKind {
    Snapshot(JobView),
    Progress(JobView),
    Decision(Decision),
    Log(LogLine),
}

#[derive(Clone, Debug, PartialEq)]
pub struct JobEvent {
    pub sequence: u64,
    pub kind: JobEventKind,
}

/// What `WatchJob` starts from: the current state, recent log lines, and the live feed
/// (subscribed under the same lock, so nothing falls between them).
pub struct Watch {
    pub snapshot: JobEvent,
    pub backlog: Vec<JobEvent>,
    /// `None` when the job has already ended.
    pub live: Option<broadcast::Receiver<Arc<JobEvent>>>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct WorkerView {
    pub record: WorkerRecord,
    pub alive: bool,
    pub last_heartbeat_unix_ms: UnixMs,
    pub running_task_ids: Vec<String>,
    /// The unfinished jobs and task kinds the worker is blocklisted for (it failed them
    /// `Policy::blocklist_after` times), in job order.
    pub blocklisted: Vec<(String, TaskKind)>,
}

/// A lease handed to a worker.
#[derive(Clone, Debug, PartialEq)]
pub struct LeasedTask {
    pub task: TaskRecord,
    pub job_toml: String,
    pub base_dir: String,
    pub display_exposure: Option<f64>,
    pub lease_ttl: Duration,
}

/// A worker's reference to one lease.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LeaseRef {
    pub lease_id: String,
    pub task_id: String,
    pub attempt: u32,
}

pub struct SubmitRequest {
    pub job_toml: String,
    pub base_dir: String,
    /// The job file's name, for messages.
    pub job_file: String,
    pub idempotency_key: String,
    pub name: String,
    pub priority: i32,
}

pub struct SubmitResponse {
    pub job_id: String,
    pub created: bool,
    pub warnings: Vec<String>,
}

pub struct RegisterRequest {
    pub hostname: String,
    /// The peer address of the registration ("" when unknown).
    pub address: String,
    pub threads: u32,
    pub capabilities: Vec<TaskKind>,
    pub previous_worker_id: String,
    pub held_leases: Vec<LeaseRef>,
}

pub struct RegisterResponse {
    pub worker_id: String,
    pub epoch: u64,
}

pub struct CompleteRequest {
    pub worker_id: String,
    pub epoch: u64,
    pub lease: LeaseRef,
    pub output_keys: Vec<String>,
    pub result_json: String,
    pub cpu_seconds: f64,
    pub wall_seconds: f64,
}

pub struct FailRequest {
    pub worker_id: String,
    pub epoch: u64,
    pub lease: LeaseRef,
    pub error: String,
    pub worker_fault: bool,
    pub permanent: bool,
}

/// Log lines kept per job for late watchers.
const LOG_BACKLOG: usize = 1000;
/// Candidates of equal priority scanned for a cache-locality match.
const AFFINITY_SCAN: usize = 16;
/// Broadcast buffer per job; a watcher that falls further behind gets a fresh snapshot.
const EVENT_BUFFER: usize = 1024;

type QueueKey = (Reverse<i32>, u64, u64, String);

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
    task_ids: Vec<String>,
    open_tasks: usize,
    stages: BTreeMap<String, StageCounts>,
    /// Failures per (worker, kind).
    failures_by_worker: HashMap<(String, TaskKind), u32>,
    /// CPU seconds of the completed tasks (as their workers reported them).
    cpu_seconds: f64,
    next_event_seq: u64,
    events: broadcast::Sender<Arc<JobEvent>>,
    logs: VecDeque<JobEvent>,
}

struct TaskEntry {
    record: TaskRecord,
    job_seq: u64,
    lease_expiry: Option<Instant>,
    /// Running when the coordinator restarted: an expiry is not the task's fault.
    recovered: bool,
    leased_at: Option<Instant>,
    queued_at: Instant,
}

struct WorkerEntry {
    record: WorkerRecord,
    /// Registered with this coordinator process (false for workers loaded from the journal).
    connected: bool,
    last_seen: Instant,
    last_seen_unix_ms: UnixMs,
    running: HashSet<String>,
    /// Free bytes in the worker's view of the cache, as last reported (`None`: not yet).
    cache_free_bytes: Option<u64>,
}

struct State {
    jobs: HashMap<String, JobEntry>,
    job_order: BTreeMap<u64, String>,
    idempotency: HashMap<String, String>,
    tasks: HashMap<String, TaskEntry>,
    queue: BTreeSet<QueueKey>,
    queued_by_kind: [u64; 7],
    running: HashMap<String, Instant>,
    workers: HashMap<String, WorkerEntry>,
    /// Which worker wrote each cache key (for locality).
    produced_by: HashMap<String, String>,
    next_job_seq: u64,
    next_task_seq: u64,
    next_worker: u64,
    next_lease: u64,
    boot: String,
    /// Bumped on every job event: what the dashboard's live views wait on.
    changes: tokio::sync::watch::Sender<u64>,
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
    pub fn new(policy: Policy, journal: Journal, snapshot: Snapshot) -> Result<Self, SchedError> {
        let now = Instant::now();
        let mut state = State {
            jobs: HashMap::new(),
            job_order: BTreeMap::new(),
            idempotency: HashMap::new(),
            tasks: HashMap::new(),
            queue: BTreeSet::new(),
            queued_by_kind: [0; 7],
            running: HashMap::new(),
            workers: HashMap::new(),
            produced_by: HashMap::new(),
            next_job_seq: 1,
            next_task_seq: 1,
            next_worker: 1,
            next_lease: 1,
            boot: boot_nonce(),
            changes: tokio::sync::watch::channel(0).0,
        };
        for job in snapshot.jobs {
            let summary = jobspec::validate(&job.job_toml).map_err(|e| {
                SchedError::Internal(format!("journalled job {} no longer parses: {e}", job.id))
            })?;
            state.next_job_seq = state.next_job_seq.max(job.seq + 1);
            if !job.idempotency_key.is_empty() {
                state
                    .idempotency
                    .insert(job.idempotency_key.clone(), job.id.clone());
            }
            state.job_order.insert(job.seq, job.id.clone());
            let plan = plan::for_mode(&summary.mode);
            state.jobs.insert(
                job.id.clone(),
                JobEntry {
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
                    record: job,
                },
            );
        }
        for event in snapshot.events {
            if let Some(job) = state.jobs.get_mut(&event.job_id) {
                job.next_event_seq = job.next_event_seq.max(event.sequence + 1);
                if let EventBody::Log(line) = event.body {
                    push_log(
                        job,
                        JobEvent {
                            sequence: event.sequence,
                            kind: JobEventKind::Log(line),
                        },
                    );
                }
            }
        }
        for w in snapshot.workers {
            state.next_worker += 1;
            state.workers.insert(
                w.id.clone(),
                WorkerEntry {
                    record: w,
                    connected: false,
                    last_seen: now,
                    last_seen_unix_ms: 0,
                    running: HashSet::new(),
                    cache_free_bytes: None,
                },
            );
        }
        for mut task in snapshot.tasks {
            state.next_task_seq = state.next_task_seq.max(task.seq + 1);
            let Some(job) = state.jobs.get_mut(&task.job_id) else {
                continue;
            };
            job.task_ids.push(task.id.clone());
            let counts = job.stages.entry(task.stage.clone()).or_default();
            counts.total += 1;
            // A job that ended while its tasks' last writes were in flight.
            if job.record.state.is_terminal() && !task.state.is_terminal() {
                task.state = TaskState::Cancelled;
            }
            match task.state {
                TaskState::Queued => {
                    job.open_tasks += 1;
                }
                TaskState::Running => {
                    job.open_tasks += 1;
                    counts.running += 1;
                }
                TaskState::Succeeded => counts.done += 1,
                TaskState::Failed => counts.failed += 1,
                TaskState::Cancelled => {}
            }
            for w in &task.failed_workers {
                *job.failures_by_worker
                    .entry((w.clone(), task.kind))
                    .or_default() += 1;
            }
            if task.state == TaskState::Succeeded {
                job.cpu_seconds += task.cpu_seconds;
                for key in &task.output_keys {
                    state
                        .produced_by
                        .insert(key.clone(), task.worker_id.clone());
                }
            }
            let job_seq = job.record.seq;
            let mut entry = TaskEntry {
                job_seq,
                lease_expiry: None,
                recovered: false,
                leased_at: None,
                queued_at: now,
                record: task,
            };
            match entry.record.state {
                TaskState::Queued => {
                    state.queue.insert(queue_key(&entry));
                    state.queued_by_kind[entry.record.kind.index()] += 1;
                }
                TaskState::Running => {
                    // Wait one TTL for the worker to re-register and claim it.
                    let expiry = now + policy.lease_ttl;
                    entry.lease_expiry = Some(expiry);
                    entry.recovered = true;
                    state.running.insert(entry.record.id.clone(), expiry);
                    if let Some(w) = state.workers.get_mut(&entry.record.worker_id) {
                        w.running.insert(entry.record.id.clone());
                    }
                }
                _ => {}
            }
            state.tasks.insert(entry.record.id.clone(), entry);
        }
        for kind in TaskKind::ALL {
            metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
                .set(state.queued_by_kind[kind.index()] as f64);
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

    pub async fn submit(&self, req: SubmitRequest) -> Result<SubmitResponse, SchedError> {
        if !req.base_dir.is_empty() && !std::path::Path::new(&req.base_dir).is_absolute() {
            return Err(SchedError::InvalidArgument {
                field: "base_dir".into(),
                message: format!("must be an absolute path, got {:?}", req.base_dir),
            });
        }
        // Cheap checks first, then (off the async runtime) the scene and the frame keys.
        let cheap = jobspec::validate(&req.job_toml).map_err(|e| SchedError::InvalidArgument {
            field: e.field,
            message: e.message,
        })?;
        if cheap.mode == "noop" && !self.policy.allow_noop_jobs {
            return Err(SchedError::InvalidArgument {
                field: "mode".into(),
                message: "\"noop\" is internal (the dispatch benchmark's empty tasks): use \
                          \"full\", \"walkthrough\" or \"dynamic\""
                    .into(),
            });
        }
        if let Some(id) = self.lock().resubmitted(&req)? {
            return Ok(SubmitResponse {
                job_id: id,
                created: false,
                warnings: Vec::new(),
            });
        }
        let (toml, base, file) = (
            req.job_toml.clone(),
            PathBuf::from(&req.base_dir),
            req.job_file.clone(),
        );
        // Bounded: a submission that cannot be validated in time is refused, not left
        // hanging (the scene is read from regular files only, but a slow share can stall).
        let cache_dir = self.policy.cache_dir.clone();
        let probe = self.policy.exposure_probe.clone();
        let validation = tokio::task::spawn_blocking(move || {
            let summary = jobspec::prepare(&toml, &base, &file, probe.as_deref())?;
            // Frames a plan would reuse must verify: a damaged one is quarantined here, so
            // the plan sees it missing and renders it again.
            quarantine_damaged(&cache_dir, &summary.frame_keys);
            Ok::<_, jobspec::JobError>(summary)
        });
        let summary = tokio::time::timeout(VALIDATION_TIMEOUT, validation)
            .await
            .map_err(|_| SchedError::InvalidArgument {
                field: "scene".into(),
                message: format!(
                    "loading the scene and validating the job took longer than {} s: refused",
                    VALIDATION_TIMEOUT.as_secs()
                ),
            })?
            .map_err(|e| SchedError::Internal(format!("job validation panicked: {e}")))?
            .map_err(|e| SchedError::InvalidArgument {
                field: e.field,
                message: e.message,
            })?;
        let plan = plan::for_mode(&summary.mode);
        let (resp, commit) = {
            let mut st = self.lock();
            if let Some(id) = st.resubmitted(&req)? {
                return Ok(SubmitResponse {
                    job_id: id,
                    created: false,
                    warnings: summary.warnings,
                });
            }
            let seq = st.next_job_seq;
            st.next_job_seq += 1;
            let id = format!("job-{seq:06}-{}", &st.boot[..4]);
            let record = JobRecord {
                id: id.clone(),
                name: if req.name.is_empty() {
                    id.clone()
                } else {
                    req.name
                },
                idempotency_key: req.idempotency_key.clone(),
                job_toml: req.job_toml,
                base_dir: req.base_dir,
                mode: plan.name().to_string(),
                frames: summary.frames,
                priority: req.priority,
                seq,
                state: JobState::Queued,
                reason: String::new(),
                submitted_unix_ms: now_unix_ms(),
                finished_unix_ms: 0,
                frame_keys: vec![String::new(); summary.frames as usize],
                plan_state: String::new(),
                display_exposure: summary.display_exposure,
            };
            let entry = JobEntry {
                record,
                summary: summary.clone(),
                plan: plan.clone(),
                task_ids: Vec::new(),
                open_tasks: 0,
                stages: BTreeMap::new(),
                failures_by_worker: HashMap::new(),
                cpu_seconds: 0.0,
                next_event_seq: 1,
                events: broadcast::channel(EVENT_BUFFER).0,
                logs: VecDeque::new(),
            };
            if !req.idempotency_key.is_empty() {
                st.idempotency.insert(req.idempotency_key, id.clone());
            }
            st.job_order.insert(seq, id.clone());
            st.jobs.insert(id.clone(), entry);
            let mut tx = Vec::new();
            let step = {
                let job = &st.jobs[&id];
                let ctx = JobContext {
                    job: &job.record,
                    summary: &job.summary,
                    cache_dir: &self.policy.cache_dir,
                    open_tasks: 0,
                };
                plan.initial_tasks(&ctx)
            };
            metrics::counter!("glimpse_frames_cached_total")
                .increment(step.frames_done.len() as u64);
            metrics::counter!("glimpse_jobs_submitted_total").increment(1);
            let n_tasks = step.new_tasks.len();
            st.log(
                &id,
                LogLevel::Info,
                format!(
                    "job submitted: mode {}, {} frames, {} tasks",
                    plan.name(),
                    summary.frames,
                    n_tasks
                ),
                &mut tx,
            );
            for w in &summary.warnings {
                st.log(&id, LogLevel::Warn, w.clone(), &mut tx);
            }
            st.apply_step(&id, step, &mut tx);
            let job = &st.jobs[&id];
            tx.insert(0, Mutation::PutJob(job.record.clone()));
            let commit = self.journal.write(tx);
            (
                SubmitResponse {
                    job_id: id,
                    created: true,
                    warnings: summary.warnings,
                },
                commit,
            )
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await?;
        Ok(resp)
    }

    /// A receiver that sees a new value whenever any job has an event (progress, a decision,
    /// a log line, its end).
    pub fn subscribe_changes(&self) -> tokio::sync::watch::Receiver<u64> {
        self.lock().changes.subscribe()
    }

    /// The most recent log lines of job `job_id` (up to `lines`), oldest first.
    pub fn recent_logs(&self, job_id: &str, lines: usize) -> Vec<LogLine> {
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
            .map(|job| self.view_of(&st, job))
            .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))
    }

    /// The job's plan report (`Plan::report`) and its mode.
    pub fn job_report(&self, job_id: &str) -> Result<(String, serde_json::Value), SchedError> {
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

    pub fn list_jobs(&self, states: &[JobState], limit: usize) -> Vec<JobView> {
        let st = self.lock();
        let limit = if limit == 0 { usize::MAX } else { limit };
        st.job_order
            .values()
            .filter_map(|id| st.jobs.get(id))
            .filter(|j| states.is_empty() || states.contains(&j.record.state))
            .take(limit)
            .map(|job| self.view_of(&st, job))
            .collect()
    }

    pub async fn cancel_job(&self, job_id: &str, reason: &str) -> Result<JobView, SchedError> {
        let (view, commit) = {
            let mut st = self.lock();
            let job = st
                .jobs
                .get(job_id)
                .ok_or_else(|| SchedError::NotFound(format!("job {job_id}")))?;
            if job.record.state.is_terminal() {
                return Ok(job_view(job));
            }
            let reason = if reason.is_empty() {
                "cancelled by the user".to_string()
            } else {
                format!("cancelled: {reason}")
            };
            let mut tx = Vec::new();
            st.finish_job(job_id, JobState::Cancelled, reason, &mut tx);
            (job_view(&st.jobs[job_id]), self.journal.write(tx))
        };
        Self::durable(commit).await?;
        Ok(view)
    }

    pub fn watch(&self, job_id: &str, backlog_lines: usize) -> Result<Watch, SchedError> {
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
    pub fn snapshot_event(&self, job_id: &str) -> Option<JobEvent> {
        let st = self.lock();
        st.jobs.get(job_id).map(|job| JobEvent {
            sequence: job.next_event_seq - 1,
            kind: JobEventKind::Snapshot(job_view(job)),
        })
    }

    pub fn list_workers(&self) -> Vec<WorkerView> {
        let st = self.lock();
        let now = Instant::now();
        let mut out: Vec<WorkerView> = st
            .workers
            .values()
            .map(|w| WorkerView {
                record: w.record.clone(),
                alive: self.alive(w, now),
                last_heartbeat_unix_ms: w.last_seen_unix_ms,
                running_task_ids: w.running.iter().cloned().collect(),
                blocklisted: self.blocklisted_for(&st, &w.record.id),
            })
            .collect();
        out.sort_by(|a, b| a.record.id.cmp(&b.record.id));
        out
    }

    /// The unfinished jobs and task kinds `worker_id` is blocklisted for, in job order.
    fn blocklisted_for(&self, st: &State, worker_id: &str) -> Vec<(String, TaskKind)> {
        let mut out = Vec::new();
        for id in st.job_order.values() {
            let Some(job) = st.jobs.get(id).filter(|j| !j.record.state.is_terminal()) else {
                continue;
            };
            let mut kinds: Vec<TaskKind> = job
                .failures_by_worker
                .iter()
                .filter(|((w, _), n)| w == worker_id && **n >= self.policy.blocklist_after)
                .map(|((_, kind), _)| *kind)
                .collect();
            kinds.sort_by_key(|k| k.as_str());
            out.extend(kinds.into_iter().map(|k| (id.clone(), k)));
        }
        out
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

    /// Why a job that is not finished makes no progress now, or `""`: it has tasks waiting,
    /// none running, and no live worker that could take one (none connected, or every live
    /// worker's cache below the lease minimum).
    fn waiting_reason(&self, st: &State, job: &JobEntry) -> String {
        if job.record.state.is_terminal() || job.open_tasks == 0 {
            return String::new();
        }
        if job.stages.values().any(|c| c.running > 0) {
            return String::new();
        }
        let now = Instant::now();
        let live: Vec<&WorkerEntry> = st.workers.values().filter(|w| self.alive(w, now)).collect();
        if live.is_empty() {
            return "waiting for a worker: none is connected".into();
        }
        let min = self.policy.min_cache_free_bytes;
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

    fn view_of(&self, st: &State, job: &JobEntry) -> JobView {
        JobView {
            waiting: self.waiting_reason(st, job),
            ..job_view(job)
        }
    }

    fn alive(&self, w: &WorkerEntry, now: Instant) -> bool {
        w.connected && now.duration_since(w.last_seen) <= self.policy.lease_ttl
    }

    // ---------------------------------------------------------------------------------
    // Worker API
    // ---------------------------------------------------------------------------------

    pub async fn register(&self, req: RegisterRequest) -> Result<RegisterResponse, SchedError> {
        let (resp, commit) = {
            let mut st = self.lock();
            let now = Instant::now();
            let mut tx = Vec::new();
            let previous = (!req.previous_worker_id.is_empty())
                .then_some(req.previous_worker_id.as_str())
                .filter(|id| st.workers.contains_key(*id))
                .map(str::to_string);
            let id = match previous {
                Some(id) => id,
                None => {
                    let n = st.next_worker;
                    st.next_worker += 1;
                    format!("w-{}-{n}", st.boot)
                }
            };
            let epoch = st.workers.get(&id).map_or(1, |w| w.record.epoch + 1);
            let (completed, failed) = st.workers.get(&id).map_or((0, 0), |w| {
                (w.record.tasks_completed, w.record.tasks_failed)
            });
            let held: HashSet<&str> = req
                .held_leases
                .iter()
                .map(|l| l.lease_id.as_str())
                .collect();
            let previous_running: Vec<String> = st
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
                            .is_some_and(|l| held.contains(l.lease_id.as_str()))
                });
                if holds {
                    let expiry = now + self.policy.lease_ttl;
                    let t = st.tasks.get_mut(&task_id).expect("checked");
                    t.lease_expiry = Some(expiry);
                    t.recovered = false;
                    st.running.insert(task_id.clone(), expiry);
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
        let alive = st.workers.values().filter(|w| self.alive(w, now)).count();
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
    pub async fn lease(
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
        let blocked = |w: &str| {
            job.failures_by_worker
                .get(&(w.to_string(), t.kind))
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
                    && self.alive(w, now)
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
        let mut chosen: Option<QueueKey> = None;
        let mut scanned = 0;
        for key in st.queue.iter() {
            if let Some(first) = &chosen
                && (key.0 != first.0 || scanned >= AFFINITY_SCAN)
            {
                break;
            }
            let task = &st.tasks[&key.3];
            if !self.eligible(st, task, worker) {
                continue;
            }
            let local = task
                .record
                .input_keys
                .iter()
                .any(|k| st.produced_by.get(k).is_some_and(|w| w == worker_id));
            if local || task.record.input_keys.is_empty() {
                chosen = Some(key.clone());
                break;
            }
            if chosen.is_none() {
                chosen = Some(key.clone());
            }
            scanned += 1;
        }
        let key = chosen?;
        st.queue.remove(&key);
        let now = Instant::now();
        let lease_id = format!("l-{}-{}", st.boot, st.next_lease);
        st.next_lease += 1;
        let epoch = st.workers[worker_id].record.epoch;
        let task_id = key.3;
        let task = st.tasks.get_mut(&task_id).expect("queued task exists");
        task.record.state = TaskState::Running;
        task.record.attempt += 1;
        task.record.worker_id = worker_id.to_string();
        task.record.lease = Some(Lease {
            lease_id,
            worker_id: worker_id.to_string(),
            epoch,
            granted_unix_ms: now_unix_ms(),
        });
        let expiry = now + self.policy.lease_ttl;
        task.lease_expiry = Some(expiry);
        task.recovered = false;
        task.leased_at = Some(now);
        metrics::histogram!("glimpse_task_queue_seconds", "kind" => task.record.kind.as_str())
            .record(now.duration_since(task.queued_at).as_secs_f64());
        let record = task.record.clone();
        let kind = record.kind;
        st.queued_by_kind[kind.index()] -= 1;
        metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
            .set(st.queued_by_kind[kind.index()] as f64);
        metrics::counter!("glimpse_tasks_dispatched_total", "kind" => kind.as_str()).increment(1);
        st.running.insert(task_id.clone(), expiry);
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
    pub fn heartbeat(
        &self,
        worker_id: &str,
        epoch: u64,
        leases: &[LeaseRef],
        cache_free_bytes: u64,
    ) -> (Vec<LeaseRef>, bool) {
        let mut st = self.lock();
        if self.check_session(&mut st, worker_id, epoch).is_err() {
            return (Vec::new(), true);
        }
        self.note_cache_space(&mut st, worker_id, cache_free_bytes);
        let expiry = Instant::now() + self.policy.lease_ttl;
        let mut cancelled = Vec::new();
        for l in leases {
            let current = st.tasks.get(&l.task_id).is_some_and(|t| {
                t.record.state == TaskState::Running
                    && t.record.attempt == l.attempt
                    && t.record
                        .lease
                        .as_ref()
                        .is_some_and(|x| x.lease_id == l.lease_id && x.worker_id == worker_id)
            });
            if current {
                st.tasks.get_mut(&l.task_id).expect("checked").lease_expiry = Some(expiry);
                st.running.insert(l.task_id.clone(), expiry);
            } else {
                cancelled.push(l.clone());
            }
        }
        (cancelled, false)
    }

    /// Whether `lease` is the current lease of its task, held by `worker_id` from session
    /// `epoch` or later.
    fn lease_is_current(st: &State, worker_id: &str, epoch: u64, lease: &LeaseRef) -> bool {
        st.tasks.get(&lease.task_id).is_some_and(|t| {
            t.record.state == TaskState::Running
                && t.record.attempt == lease.attempt
                && t.record.lease.as_ref().is_some_and(|l| {
                    l.lease_id == lease.lease_id && l.worker_id == worker_id && epoch >= l.epoch
                })
        }) && st
            .workers
            .get(worker_id)
            .is_some_and(|w| epoch <= w.record.epoch)
    }

    /// Accepts a completion if its lease is current (or was accepted before: idempotent per
    /// `(task, attempt)`); returns whether it is accepted.
    pub async fn complete(&self, req: CompleteRequest) -> Result<bool, SchedError> {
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
            if !Self::lease_is_current(&st, &req.worker_id, req.epoch, &req.lease) {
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

    pub async fn fail(&self, req: FailRequest) -> Result<(), SchedError> {
        let commit = {
            let mut st = self.lock();
            if !Self::lease_is_current(&st, &req.worker_id, req.epoch, &req.lease) {
                return Ok(());
            }
            let mut tx = Vec::new();
            st.task_failed(req, &self.policy, &mut tx);
            self.journal.write(tx)
        };
        self.work_available.notify_waiters();
        Self::durable(commit).await
    }

    pub async fn release(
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
    pub fn report_log(&self, worker_id: &str, epoch: u64, lease: &LeaseRef, lines: Vec<LogLine>) {
        let mut st = self.lock();
        if !Self::lease_is_current(&st, worker_id, epoch, lease) {
            return;
        }
        let job_id = st.tasks[&lease.task_id].record.job_id.clone();
        let mut tx = Vec::new();
        for mut line in lines {
            line.worker_id = worker_id.to_string();
            line.task_id = lease.task_id.clone();
            st.log_line(&job_id, line, &mut tx);
        }
        self.journal.write_async(tx);
    }

    /// Requeues every task whose lease has expired and marks silent workers dead. Returns the
    /// number of leases that expired.
    /// A worker's process is known to have exited (its supervisor saw it): its leases expire
    /// now instead of after their TTL, and it is no longer alive. Returns the leases expired.
    pub fn worker_exited(&self, hostname: &str) -> usize {
        {
            let mut st = self.lock();
            let now = Instant::now();
            let held: Vec<String> = st
                .workers
                .values_mut()
                .filter(|w| w.record.hostname == hostname && w.connected)
                .flat_map(|w| {
                    w.connected = false;
                    w.running.iter().cloned().collect::<Vec<_>>()
                })
                .collect();
            for task_id in held {
                if let Some(e) = st.running.get_mut(&task_id) {
                    *e = now;
                }
            }
        }
        self.expire_leases()
    }

    pub fn expire_leases(&self) -> usize {
        let now = Instant::now();
        let mut st = self.lock();
        let expired: Vec<String> = st
            .running
            .iter()
            .filter(|(_, e)| **e <= now)
            .map(|(id, _)| id.clone())
            .collect();
        let mut tx = Vec::new();
        for task_id in &expired {
            let Some(t) = st.tasks.get(task_id) else {
                st.running.remove(task_id);
                continue;
            };
            if t.record.state != TaskState::Running {
                st.running.remove(task_id);
                continue;
            }
            let recovered = t.recovered;
            metrics::counter!("glimpse_lease_expiries_total").increment(1);
            let worker = t.record.worker_id.clone();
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

fn queue_key(t: &TaskEntry) -> QueueKey {
    (
        Reverse(t.record.priority),
        t.job_seq,
        t.record.seq,
        t.record.id.clone(),
    )
}

fn describe(t: &TaskRecord) -> String {
    match serde_json::from_str::<TaskParams>(&t.params_json)
        .as_ref()
        .map(TaskParams::base)
    {
        Ok(TaskParams::RayTrace { frame, .. }) => format!("{} of frame {frame}", t.kind.as_str()),
        _ => t.kind.as_str().to_string(),
    }
}

fn job_view(job: &JobEntry) -> JobView {
    JobView {
        frames_done: job
            .record
            .frame_keys
            .iter()
            .filter(|k| !k.is_empty())
            .count() as u32,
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

fn push_log(job: &mut JobEntry, event: JobEvent) {
    if job.logs.len() >= LOG_BACKLOG {
        job.logs.pop_front();
    }
    job.logs.push_back(event);
}

impl State {
    /// The job an earlier submission with this request's idempotency key created, if any.
    /// A key names one submission, as in every idempotent API (Stripe's, Google's AIP-155):
    /// a retry of the same request gets the job it made; the key with another request is an
    /// error, never a silent answer about a job the caller did not ask for.
    fn resubmitted(&self, req: &SubmitRequest) -> Result<Option<String>, SchedError> {
        if req.idempotency_key.is_empty() {
            return Ok(None);
        }
        let Some(id) = self.idempotency.get(&req.idempotency_key) else {
            return Ok(None);
        };
        let Some(job) = self.jobs.get(id) else {
            return Ok(Some(id.clone()));
        };
        let r = &job.record;
        let same_name = if req.name.is_empty() {
            r.name == r.id
        } else {
            r.name == req.name
        };
        let mut differs = Vec::new();
        if r.job_toml != req.job_toml {
            differs.push("job_toml");
        }
        if r.base_dir != req.base_dir {
            differs.push("base_dir");
        }
        if !same_name {
            differs.push("name");
        }
        if r.priority != req.priority {
            differs.push("priority");
        }
        if differs.is_empty() {
            Ok(Some(id.clone()))
        } else {
            Err(SchedError::AlreadyExists(format!(
                "field `idempotency_key`: {:?} already names job {id}, submitted with another \
                 {}: use a new key for a new job",
                req.idempotency_key,
                differs.join(", ")
            )))
        }
    }

    fn emit(&mut self, job_id: &str, kind: JobEventKind) -> u64 {
        let Some(job) = self.jobs.get_mut(job_id) else {
            return 0;
        };
        let sequence = job.next_event_seq;
        job.next_event_seq += 1;
        self.changes.send_modify(|n| *n = n.wrapping_add(1));
        let event = JobEvent { sequence, kind };
        if matches!(event.kind, JobEventKind::Log(_)) {
            push_log(job, event.clone());
        }
        if job.events.receiver_count() > 0 {
            let _ = job.events.send(Arc::new(event));
        }
        sequence
    }

    /// Broadcasts the job's status to its watchers (if any).
    fn progress(&mut self, job_id: &str) {
        let Some(job) = self.jobs.get(job_id) else {
            return;
        };
        if job.events.receiver_count() == 0 {
            return;
        }
        let view = job_view(job);
        self.emit(job_id, JobEventKind::Progress(view));
    }

    fn log(&mut self, job_id: &str, level: LogLevel, message: String, tx: &mut Vec<Mutation>) {
        self.log_line(
            job_id,
            LogLine {
                unix_ms: now_unix_ms(),
                level,
                message,
                worker_id: String::new(),
                task_id: String::new(),
            },
            tx,
        );
    }

    fn log_line(&mut self, job_id: &str, line: LogLine, tx: &mut Vec<Mutation>) {
        let sequence = self.emit(job_id, JobEventKind::Log(line.clone()));
        tx.push(Mutation::AppendEvent(EventRecord {
            job_id: job_id.to_string(),
            sequence,
            body: EventBody::Log(line),
        }));
    }

    fn decision(&mut self, job_id: &str, d: Decision, tx: &mut Vec<Mutation>) {
        let sequence = self.emit(job_id, JobEventKind::Decision(d.clone()));
        tx.push(Mutation::AppendEvent(EventRecord {
            job_id: job_id.to_string(),
            sequence,
            body: EventBody::Decision(d),
        }));
    }

    /// Applies a plan step: new tasks queued, frames recorded, decisions announced, maybe
    /// the job's end. Pushes the job record last-written to `tx` when it changed.
    fn apply_step(&mut self, job_id: &str, step: PlanStep, tx: &mut Vec<Mutation>) {
        let now = Instant::now();
        for d in step.decisions {
            self.decision(job_id, d, tx);
        }
        let job = self.jobs.get_mut(job_id).expect("job exists");
        // The job record is rewritten only when it changed (it holds every frame key).
        let mut changed = false;
        for (frame, key) in step.frames_done {
            if let Some(slot) = job.record.frame_keys.get_mut(frame as usize) {
                *slot = key;
                changed = true;
            }
        }
        if let Some(s) = step.plan_state {
            job.record.plan_state = s;
            changed = true;
        }
        let job_seq = job.record.seq;
        let priority = job.record.priority;
        let mut added = Vec::with_capacity(step.new_tasks.len());
        for nt in step.new_tasks {
            let seq = self.next_task_seq;
            self.next_task_seq += 1;
            let record = TaskRecord {
                id: format!("{job_id}.{seq}"),
                job_id: job_id.to_string(),
                kind: nt.kind,
                stage: nt.stage,
                params_json: serde_json::to_string(&nt.params).expect("task params serialise"),
                input_keys: nt.input_keys,
                output_keys: nt.output_keys,
                priority: priority.saturating_add(nt.priority_offset),
                seq,
                state: TaskState::Queued,
                attempt: 0,
                failures: 0,
                max_attempts: 0,
                lease: None,
                failed_workers: Vec::new(),
                completed_attempt: 0,
                result_json: String::new(),
                error: String::new(),
                worker_id: String::new(),
                cpu_seconds: 0.0,
                wall_seconds: 0.0,
            };
            let c = job.stages.entry(record.stage.clone()).or_default();
            c.total += 1;
            job.open_tasks += 1;
            job.task_ids.push(record.id.clone());
            tx.push(Mutation::PutTask(record.clone()));
            added.push(TaskEntry {
                record,
                job_seq,
                lease_expiry: None,
                recovered: false,
                leased_at: None,
                queued_at: now,
            });
        }
        for entry in added {
            let kind = entry.record.kind;
            self.queue.insert(queue_key(&entry));
            self.queued_by_kind[kind.index()] += 1;
            metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
                .set(self.queued_by_kind[kind.index()] as f64);
            self.tasks.insert(entry.record.id.clone(), entry);
        }
        match step.done {
            Some(PlanEnd::Succeeded) => {
                self.finish_job(job_id, JobState::Succeeded, String::new(), tx)
            }
            Some(PlanEnd::Failed(reason)) => self.finish_job(job_id, JobState::Failed, reason, tx),
            None => {
                if changed {
                    tx.push(Mutation::PutJob(self.jobs[job_id].record.clone()));
                }
                self.progress(job_id);
            }
        }
    }

    /// Moves a non-terminal task to a terminal state, keeping counters right.
    fn set_task_terminal(&mut self, task_id: &str, to: TaskState, tx: &mut Vec<Mutation>) {
        let Some(t) = self.tasks.get_mut(task_id) else {
            return;
        };
        let from = t.record.state;
        if from.is_terminal() {
            return;
        }
        t.record.state = to;
        let kind = t.record.kind;
        let stage = t.record.stage.clone();
        let job_id = t.record.job_id.clone();
        let worker = t.record.worker_id.clone();
        if from == TaskState::Queued {
            let key = queue_key(t);
            self.queue.remove(&key);
            self.queued_by_kind[kind.index()] -= 1;
            metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
                .set(self.queued_by_kind[kind.index()] as f64);
        }
        tx.push(Mutation::PutTask(self.tasks[task_id].record.clone()));
        if from == TaskState::Running {
            self.running.remove(task_id);
            if let Some(w) = self.workers.get_mut(&worker) {
                w.running.remove(task_id);
            }
        }
        if let Some(job) = self.jobs.get_mut(&job_id) {
            job.open_tasks = job.open_tasks.saturating_sub(1);
            let c = job.stages.entry(stage).or_default();
            if from == TaskState::Running {
                c.running = c.running.saturating_sub(1);
            }
            match to {
                TaskState::Succeeded => c.done += 1,
                TaskState::Failed => c.failed += 1,
                _ => {}
            }
        }
    }

    /// Gives a running task back to the queue; `counts` charges the failure to the task.
    fn requeue(&mut self, task_id: &str, why: &str, counts: bool, tx: &mut Vec<Mutation>) {
        let Some(t) = self.tasks.get_mut(task_id) else {
            return;
        };
        if t.record.state != TaskState::Running {
            return;
        }
        t.record.state = TaskState::Queued;
        if counts {
            t.record.failures += 1;
        }
        t.lease_expiry = None;
        t.leased_at = None;
        t.queued_at = Instant::now();
        let worker = t.record.worker_id.clone();
        let kind = t.record.kind;
        let stage = t.record.stage.clone();
        let job_id = t.record.job_id.clone();
        let key = queue_key(t);
        tx.push(Mutation::PutTask(t.record.clone()));
        self.queue.insert(key);
        self.queued_by_kind[kind.index()] += 1;
        metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
            .set(self.queued_by_kind[kind.index()] as f64);
        metrics::counter!("glimpse_tasks_requeued_total", "kind" => kind.as_str()).increment(1);
        self.running.remove(task_id);
        if let Some(w) = self.workers.get_mut(&worker) {
            w.running.remove(task_id);
        }
        if let Some(job) = self.jobs.get_mut(&job_id) {
            let c = job.stages.entry(stage).or_default();
            c.running = c.running.saturating_sub(1);
        }
        self.log(
            &job_id,
            LogLevel::Warn,
            format!("task {task_id} requeued: {why} (worker {worker})"),
            tx,
        );
        self.progress(&job_id);
    }

    fn accept_completion(&mut self, req: CompleteRequest, policy: &Policy, tx: &mut Vec<Mutation>) {
        let task_id = req.lease.task_id.clone();
        let t = self.tasks.get_mut(&task_id).expect("checked by the caller");
        t.record.completed_attempt = req.lease.attempt;
        t.record.result_json = req.result_json;
        t.record.cpu_seconds = req.cpu_seconds;
        t.record.wall_seconds = req.wall_seconds;
        t.record.error.clear();
        if let Some(at) = t.leased_at {
            metrics::histogram!("glimpse_task_duration_seconds", "kind" => t.record.kind.as_str())
                .record(at.elapsed().as_secs_f64());
        }
        metrics::counter!("glimpse_tasks_completed_total", "kind" => t.record.kind.as_str())
            .increment(1);
        let job_id = t.record.job_id.clone();
        if let Some(job) = self.jobs.get_mut(&job_id) {
            job.cpu_seconds += req.cpu_seconds;
        }
        for key in req.output_keys {
            self.produced_by.insert(key, req.worker_id.clone());
        }
        if let Some(w) = self.workers.get_mut(&req.worker_id) {
            w.record.tasks_completed += 1;
            // Journalled with the result, so the counters survive a coordinator restart.
            tx.push(Mutation::PutWorker(w.record.clone()));
        }
        self.set_task_terminal(&task_id, TaskState::Succeeded, tx);
        let Some(job) = self.jobs.get(&job_id) else {
            return;
        };
        if job.record.state.is_terminal() {
            return;
        }
        let task = &self.tasks[&task_id].record;
        let params =
            serde_json::from_str::<TaskParams>(&task.params_json).unwrap_or(TaskParams::Noop);
        let outcome = if task.result_json.is_empty() {
            TaskOutcome::default()
        } else {
            serde_json::from_str::<TaskOutcome>(&task.result_json).unwrap_or_else(|err| {
                tracing::warn!(task = %task_id, %err, "unreadable task result; treating as empty");
                TaskOutcome::default()
            })
        };
        let ctx = JobContext {
            job: &job.record,
            summary: &job.summary,
            cache_dir: &policy.cache_dir,
            open_tasks: job.open_tasks,
        };
        let step = job.plan.on_task_complete(
            &ctx,
            &CompletedTask {
                task,
                params,
                outcome,
            },
        );
        self.apply_step(&job_id, step, tx);
    }

    fn task_failed(&mut self, req: FailRequest, policy: &Policy, tx: &mut Vec<Mutation>) {
        let task_id = req.lease.task_id.clone();
        let t = self.tasks.get_mut(&task_id).expect("checked by the caller");
        let kind = t.record.kind;
        let job_id = t.record.job_id.clone();
        t.record.error = req.error.clone();
        if !t.record.failed_workers.contains(&req.worker_id) {
            t.record.failed_workers.push(req.worker_id.clone());
        }
        metrics::counter!("glimpse_tasks_failed_total", "kind" => kind.as_str()).increment(1);
        if let Some(w) = self.workers.get_mut(&req.worker_id) {
            w.record.tasks_failed += 1;
            tx.push(Mutation::PutWorker(w.record.clone()));
        }
        let what = describe(&self.tasks[&task_id].record);
        let fault = if req.worker_fault {
            "worker fault"
        } else {
            "task fault"
        };
        self.log(
            &job_id,
            LogLevel::Warn,
            format!(
                "task {task_id} ({what}) failed on worker {} ({fault}): {}",
                req.worker_id, req.error
            ),
            tx,
        );
        let failures = {
            let job = self.jobs.get_mut(&job_id).expect("task's job exists");
            let n = job
                .failures_by_worker
                .entry((req.worker_id.clone(), kind))
                .or_default();
            *n += 1;
            *n
        };
        if failures == policy.blocklist_after {
            metrics::counter!("glimpse_workers_blocklisted_total").increment(1);
            self.log(
                &job_id,
                LogLevel::Warn,
                format!(
                    "worker {} blocklisted for {} tasks in this job after {failures} failures",
                    req.worker_id,
                    kind.as_str()
                ),
                tx,
            );
        }
        // Worker faults do not count against the task, up to a hard cap on leases.
        self.requeue(&task_id, "failed", !req.worker_fault, tx);
        let t = &self.tasks[&task_id].record;
        let exhausted = t.failures >= policy.max_attempts
            || t.attempt >= policy.max_attempts.saturating_mul(4).max(8);
        if req.permanent || exhausted {
            let reason = if req.permanent {
                format!(
                    "task {task_id} ({what}) failed permanently on worker {}: {}",
                    req.worker_id, req.error
                )
            } else {
                format!(
                    "task {task_id} ({what}) failed after {} attempts; last error on worker {}: {}",
                    t.attempt, req.worker_id, req.error
                )
            };
            self.set_task_terminal(&task_id, TaskState::Failed, tx);
            self.finish_job(&job_id, JobState::Failed, reason, tx);
        } else if !req.worker_fault && self.blocklisted_everywhere(&job_id, kind, policy) {
            // Flamenco's rule: a job that no available worker may run any more fails with
            // its error, instead of waiting forever for a worker that is not blocklisted.
            let reason = format!(
                "task {task_id} ({what}) cannot run: every available worker is blocklisted \
                 for {} tasks in this job after failing them; last error on worker {}: {}",
                kind.as_str(),
                req.worker_id,
                req.error
            );
            self.set_task_terminal(&task_id, TaskState::Failed, tx);
            self.finish_job(&job_id, JobState::Failed, reason, tx);
        }
    }

    /// There are live workers able to run `kind`, and each is blocklisted for it in `job_id`.
    fn blocklisted_everywhere(&self, job_id: &str, kind: TaskKind, policy: &Policy) -> bool {
        let Some(job) = self.jobs.get(job_id) else {
            return false;
        };
        let now = Instant::now();
        let mut capable = self
            .workers
            .values()
            .filter(|w| {
                w.connected
                    && now.duration_since(w.last_seen) <= policy.lease_ttl
                    && (w.record.capabilities.is_empty() || w.record.capabilities.contains(&kind))
            })
            .peekable();
        capable.peek().is_some()
            && capable.all(|w| {
                job.failures_by_worker
                    .get(&(w.record.id.clone(), kind))
                    .is_some_and(|n| *n >= policy.blocklist_after)
            })
    }

    /// Ends a job: every open task is cancelled (running ones reach their workers through
    /// the next heartbeat answer), the end is journalled and announced.
    fn finish_job(
        &mut self,
        job_id: &str,
        state: JobState,
        reason: String,
        tx: &mut Vec<Mutation>,
    ) {
        let Some(job) = self.jobs.get(job_id) else {
            return;
        };
        if job.record.state.is_terminal() {
            return;
        }
        let open: Vec<String> = job
            .task_ids
            .iter()
            .filter(|id| {
                self.tasks
                    .get(*id)
                    .is_some_and(|t| !t.record.state.is_terminal())
            })
            .cloned()
            .collect();
        for id in open {
            self.set_task_terminal(&id, TaskState::Cancelled, tx);
        }
        let message = match state {
            JobState::Succeeded => "job succeeded".to_string(),
            _ => format!("job {}: {reason}", state.as_str()),
        };
        let level = if state == JobState::Succeeded {
            LogLevel::Info
        } else {
            LogLevel::Error
        };
        let job = self.jobs.get_mut(job_id).expect("checked");
        job.record.state = state;
        job.record.reason = reason;
        job.record.finished_unix_ms = now_unix_ms();
        metrics::counter!("glimpse_jobs_finished_total", "state" => state.as_str()).increment(1);
        tracing::info!(job = %job_id, state = state.as_str(), reason = %job.record.reason, "job ended");
        self.log(job_id, level, message, tx);
        tx.push(Mutation::PutJob(self.jobs[job_id].record.clone()));
        self.progress(job_id);
        // Closing the broadcast ends every watcher's stream after the final event.
        let job = self.jobs.get_mut(job_id).expect("checked");
        job.events = broadcast::channel(1).0;
    }
}
