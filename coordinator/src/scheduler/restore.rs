//! Rebuilding the scheduler's in-memory state from what the store journalled: jobs with their
//! idempotency keys, log backlogs, workers (not connected until they register again) and
//! tasks with their counters, queue places and, for running ones, one TTL for their worker
//! to reclaim them.

use std::time::{Duration, Instant};

use super::events::push_log;
use super::{JobEntry, JobEvent, JobEventKind, SchedError, State, TaskEntry, WorkerEntry};
use crate::jobspec;
use crate::model::{EventBody, EventRecord, JobRecord, TaskRecord, TaskState, WorkerRecord};
use crate::plan;
use crate::store::Snapshot;

impl State {
    /// The state `snapshot` describes, as of `now`.
    pub(super) fn restore(
        snapshot: Snapshot,
        lease_ttl: Duration,
        now: Instant,
    ) -> Result<State, SchedError> {
        let mut state = State::empty(lease_ttl);
        for job in snapshot.jobs {
            state.restore_job(job)?;
        }
        for event in snapshot.events {
            state.restore_event(event);
        }
        for worker in snapshot.workers {
            state.restore_worker(worker, now);
        }
        for task in snapshot.tasks {
            state.restore_task(task, now);
        }
        Ok(state)
    }

    fn restore_job(&mut self, job: JobRecord) -> Result<(), SchedError> {
        let job_path = std::path::Path::new(&job.base_dir).join("job.toml");
        let summary = jobspec::validate(&job.job_toml, &job_path).map_err(|e| {
            SchedError::Internal(format!("journalled job {} no longer parses: {e}", job.id))
        })?;
        self.next_job_seq = self.next_job_seq.max(job.seq + 1);
        if let Some(key) = &job.idempotency_key {
            self.idempotency.insert(key.clone(), job.id.clone());
        }
        self.job_order.insert(job.seq, job.id.clone());
        let plan = plan::for_mode(summary.mode());
        self.jobs
            .insert(job.id.clone(), JobEntry::new(job, summary, plan));
        Ok(())
    }

    /// Continues the job's event numbering after `event`; a log line joins its backlog.
    fn restore_event(&mut self, event: EventRecord) {
        if let Some(job) = self.jobs.get_mut(&event.job_id) {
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

    fn restore_worker(&mut self, record: WorkerRecord, now: Instant) {
        self.next_worker += 1;
        self.workers.insert(
            record.id.clone(),
            WorkerEntry {
                record,
                connected: false,
                last_seen: now,
                last_seen_unix_ms: 0,
                running: Default::default(),
                cache_free_bytes: None,
            },
        );
    }

    /// Counts the task in its job, queues it if it was queued, and gives a running one's
    /// worker one TTL to re-register and claim it. A task of an unknown job is dropped.
    fn restore_task(&mut self, mut task: TaskRecord, now: Instant) {
        self.next_task_seq = self.next_task_seq.max(task.seq + 1);
        let Some(job) = self.jobs.get_mut(&task.job_id) else {
            return;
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
            if let Some(worker) = &task.worker_id {
                for key in &task.output_keys {
                    self.index.record_producer(key.clone(), worker.clone());
                }
            }
        }
        let job_seq = job.record.seq;
        let mut entry = TaskEntry {
            job_seq,
            recovered: false,
            leased_at: None,
            queued_at: now,
            record: task,
        };
        match entry.record.state {
            TaskState::Queued => {
                self.index.push(entry.queue_key(), entry.record.kind);
            }
            TaskState::Running => {
                // Wait one TTL for the worker to re-register and claim it.
                entry.recovered = true;
                self.leases.grant(&entry.record.id, now);
                if let Some(w) =
                    (entry.record.worker_id.as_ref()).and_then(|w| self.workers.get_mut(w))
                {
                    w.running.insert(entry.record.id.clone());
                }
            }
            _ => {}
        }
        self.tasks.insert(entry.record.id.clone(), entry);
    }
}
