//! State transitions of jobs and tasks: applying a plan's step (new tasks queued, frames
//! recorded, the job's end), completions and failures, requeues and terminal states. Each
//! keeps the counters, the dispatch index and the leases consistent and pushes what changed
//! onto the caller's journal transaction.

use std::time::Instant;

use glimpse_common::task::{TaskOutcome, TaskParams};
use tokio::sync::broadcast;

use super::{CompleteRequest, FailRequest, Policy, State, TaskEntry};
use crate::model::{
    JobId, JobState, LogLevel, TaskId, TaskKind, TaskRecord, TaskState, WorkerId, now_unix_ms,
};
use crate::plan::{CompletedTask, JobContext, NewTask, PlanEnd, PlanStep};
use crate::store::Mutation;

impl State {
    /// Applies a plan step: new tasks queued, frames recorded, decisions announced, maybe
    /// the job's end. Pushes the job record last-written to `tx` when it changed.
    pub(super) fn apply_step(&mut self, job_id: &JobId, step: PlanStep, tx: &mut Vec<Mutation>) {
        let now = Instant::now();
        for d in step.decisions {
            self.decision(job_id, d, tx);
        }
        let job = self.jobs.get_mut(job_id).expect("job exists");
        // The job record is rewritten only when it changed (it holds every frame key).
        let mut changed = false;
        for (frame, key) in step.frames_done {
            if let Some(slot) = job.record.frame_keys.get_mut(frame as usize) {
                *slot = Some(key);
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
            let record = new_task_record(job_id, seq, priority, nt);
            let c = job.stages.entry(record.stage.clone()).or_default();
            c.total += 1;
            job.open_tasks += 1;
            job.task_ids.push(record.id.clone());
            tx.push(Mutation::PutTask(record.clone()));
            added.push(TaskEntry {
                record,
                job_seq,
                recovered: false,
                leased_at: None,
                queued_at: now,
            });
        }
        for entry in added {
            let kind = entry.record.kind;
            self.index.push(entry.queue_key(), kind);
            self.index.publish_queue_depth(kind);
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
    pub(super) fn set_task_terminal(
        &mut self,
        task_id: &TaskId,
        to: TaskState,
        tx: &mut Vec<Mutation>,
    ) {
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
            let key = t.queue_key();
            self.index.remove(&key, kind);
            self.index.publish_queue_depth(kind);
        }
        tx.push(Mutation::PutTask(self.tasks[task_id].record.clone()));
        if from == TaskState::Running {
            self.leases.remove(task_id);
            if let Some(w) = worker.as_ref().and_then(|w| self.workers.get_mut(w)) {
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
    pub(super) fn requeue(
        &mut self,
        task_id: &TaskId,
        why: &str,
        counts: bool,
        tx: &mut Vec<Mutation>,
    ) {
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
        t.leased_at = None;
        t.queued_at = Instant::now();
        let worker = t.record.worker_id.clone();
        let kind = t.record.kind;
        let stage = t.record.stage.clone();
        let job_id = t.record.job_id.clone();
        let key = t.queue_key();
        tx.push(Mutation::PutTask(t.record.clone()));
        self.index.push(key, kind);
        self.index.publish_queue_depth(kind);
        metrics::counter!("glimpse_tasks_requeued_total", "kind" => kind.as_str()).increment(1);
        self.leases.remove(task_id);
        if let Some(w) = worker.as_ref().and_then(|w| self.workers.get_mut(w)) {
            w.running.remove(task_id);
        }
        if let Some(job) = self.jobs.get_mut(&job_id) {
            let c = job.stages.entry(stage).or_default();
            c.running = c.running.saturating_sub(1);
        }
        self.log(
            &job_id,
            LogLevel::Warn,
            format!(
                "task {task_id} requeued: {why} (worker {})",
                worker.as_ref().map_or("", WorkerId::as_str)
            ),
            tx,
        );
        self.progress(&job_id);
    }

    pub(super) fn accept_completion(
        &mut self,
        req: CompleteRequest,
        policy: &Policy,
        tx: &mut Vec<Mutation>,
    ) {
        let task_id = req.lease.task_id.clone();
        let t = self.tasks.get_mut(&task_id).expect("checked by the caller");
        t.record.completed_attempt = req.lease.attempt;
        t.record.result_json = req.result_json;
        t.record.cpu_seconds = req.cpu_seconds;
        t.record.wall_seconds = req.wall_seconds;
        t.record.error = None;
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
            self.index.record_producer(key, req.worker_id.clone());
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

    pub(super) fn task_failed(
        &mut self,
        req: FailRequest,
        policy: &Policy,
        tx: &mut Vec<Mutation>,
    ) {
        let task_id = req.lease.task_id.clone();
        let t = self.tasks.get_mut(&task_id).expect("checked by the caller");
        let kind = t.record.kind;
        let job_id = t.record.job_id.clone();
        t.record.error = Some(req.error.clone()).filter(|e| !e.is_empty());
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
    fn blocklisted_everywhere(&self, job_id: &JobId, kind: TaskKind, policy: &Policy) -> bool {
        let Some(job) = self.jobs.get(job_id) else {
            return false;
        };
        let now = Instant::now();
        let mut capable = self
            .workers
            .values()
            .filter(|w| {
                w.is_alive(now, policy.lease_ttl)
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
    pub(super) fn finish_job(
        &mut self,
        job_id: &JobId,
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
        let open: Vec<TaskId> = job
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
        tracing::info!(job = %job_id, state = state.as_str(), reason = %reason, "job ended");
        job.record.reason = Some(reason).filter(|r| !r.is_empty());
        job.record.finished_unix_ms = now_unix_ms();
        metrics::counter!("glimpse_jobs_finished_total", "state" => state.as_str()).increment(1);
        self.log(job_id, level, message, tx);
        tx.push(Mutation::PutJob(self.jobs[job_id].record.clone()));
        self.progress(job_id);
        // Closing the broadcast ends every watcher's stream after the final event.
        let job = self.jobs.get_mut(job_id).expect("checked");
        job.events = broadcast::channel(1).0;
    }
}

/// The record of a task a plan step adds to job `job_id` (priority `job_priority`), queued.
fn new_task_record(job_id: &JobId, seq: u64, job_priority: i32, nt: NewTask) -> TaskRecord {
    TaskRecord {
        id: TaskId::from(format!("{job_id}.{seq}")),
        job_id: job_id.clone(),
        kind: nt.kind,
        stage: nt.stage,
        params_json: serde_json::to_string(&nt.params).expect("task params serialise"),
        input_keys: nt.input_keys,
        output_keys: nt.output_keys,
        priority: job_priority.saturating_add(nt.priority_offset),
        seq,
        state: TaskState::Queued,
        attempt: 0,
        failures: 0,
        max_attempts: 0,
        lease: None,
        failed_workers: Vec::new(),
        completed_attempt: 0,
        result_json: String::new(),
        error: None,
        worker_id: None,
        cpu_seconds: 0.0,
        wall_seconds: 0.0,
    }
}

/// The task as named in messages: its kind, and its frame for a ray-tracing task.
pub(super) fn describe(t: &TaskRecord) -> String {
    match serde_json::from_str::<TaskParams>(&t.params_json)
        .as_ref()
        .map(TaskParams::base)
    {
        Ok(TaskParams::RayTrace { frame, .. }) => format!("{} of frame {frame}", t.kind.as_str()),
        _ => t.kind.as_str().to_string(),
    }
}
