//! Job events: what watchers of a job receive (snapshots, progress, plan decisions, log
//! lines), the per-job log backlog kept for late watchers, and the [`State`] methods that
//! number, broadcast and journal them.

use std::sync::Arc;

use tokio::sync::broadcast;

use super::views::job_view;
use super::{JobEntry, JobView, State};
use crate::model::{Decision, EventBody, EventRecord, JobId, LogLevel, LogLine, now_unix_ms};
use crate::store::Mutation;

/// Log lines kept per job for late watchers.
const LOG_BACKLOG: usize = 1000;
/// Broadcast buffer per job; a watcher that falls further behind gets a fresh snapshot.
pub(super) const EVENT_BUFFER: usize = 1024;

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum JobEventKind {
    Snapshot(JobView),
    Progress(JobView),
    Decision(Decision),
    Log(LogLine),
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct JobEvent {
    pub(crate) sequence: u64,
    pub(crate) kind: JobEventKind,
}

/// What `WatchJob` starts from: the current state, recent log lines, and the live feed
/// (subscribed under the same lock, so nothing falls between them).
pub(crate) struct Watch {
    pub(crate) snapshot: JobEvent,
    pub(crate) backlog: Vec<JobEvent>,
    /// `None` when the job has already ended.
    pub(crate) live: Option<broadcast::Receiver<Arc<JobEvent>>>,
}

/// Appends a log event to the job's backlog, dropping the oldest beyond [`LOG_BACKLOG`].
pub(super) fn push_log(job: &mut JobEntry, event: JobEvent) {
    if job.logs.len() >= LOG_BACKLOG {
        job.logs.pop_front();
    }
    job.logs.push_back(event);
}

impl State {
    fn emit(&mut self, job_id: &JobId, kind: JobEventKind) -> u64 {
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
    pub(super) fn progress(&mut self, job_id: &JobId) {
        let Some(job) = self.jobs.get(job_id) else {
            return;
        };
        if job.events.receiver_count() == 0 {
            return;
        }
        let view = job_view(job);
        self.emit(job_id, JobEventKind::Progress(view));
    }

    pub(super) fn log(
        &mut self,
        job_id: &JobId,
        level: LogLevel,
        message: String,
        tx: &mut Vec<Mutation>,
    ) {
        self.log_line(
            job_id,
            LogLine {
                unix_ms: now_unix_ms(),
                level,
                message,
                worker_id: None,
                task_id: None,
            },
            tx,
        );
    }

    pub(super) fn log_line(&mut self, job_id: &JobId, line: LogLine, tx: &mut Vec<Mutation>) {
        let sequence = self.emit(job_id, JobEventKind::Log(line.clone()));
        tx.push(Mutation::AppendEvent(EventRecord {
            job_id: job_id.clone(),
            sequence,
            body: EventBody::Log(line),
        }));
    }

    pub(super) fn decision(&mut self, job_id: &JobId, d: Decision, tx: &mut Vec<Mutation>) {
        let sequence = self.emit(job_id, JobEventKind::Decision(d.clone()));
        tx.push(Mutation::AppendEvent(EventRecord {
            job_id: job_id.clone(),
            sequence,
            body: EventBody::Decision(d),
        }));
    }
}
