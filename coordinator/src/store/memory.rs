//! The in-memory [`Store`]: the same semantics as SQLite (atomic batches, unique idempotency
//! keys), nothing durable. Used by unit tests and by coordinators started without a state file.

use std::collections::{BTreeMap, HashMap};

use super::{Mutation, Snapshot, Store, StoreError};
use crate::model::{EventRecord, JobId, JobRecord, TaskId, TaskRecord, WorkerId, WorkerRecord};

#[derive(Default)]
pub struct MemoryStore {
    jobs: BTreeMap<u64, JobRecord>,
    job_seq: HashMap<JobId, u64>,
    /// Idempotency key → its job.
    keys: HashMap<String, JobId>,
    tasks: BTreeMap<u64, TaskRecord>,
    task_seq: HashMap<TaskId, u64>,
    workers: BTreeMap<WorkerId, WorkerRecord>,
    events: BTreeMap<(JobId, u64), EventRecord>,
}

impl MemoryStore {
    fn check(&self, batch: &[Mutation]) -> Result<(), StoreError> {
        let mut keys: HashMap<&str, &str> = HashMap::new();
        for m in batch {
            if let Mutation::PutJob(job) = m {
                let Some(key) = job.idempotency_key.as_deref() else {
                    continue;
                };
                let owner = keys
                    .get(key)
                    .copied()
                    .or_else(|| self.keys.get(key).map(JobId::as_str));
                if let Some(owner) = owner
                    && owner != job.id.as_str()
                {
                    return Err(StoreError::DuplicateIdempotencyKey {
                        key: key.to_string(),
                        job_id: owner.to_string(),
                    });
                }
                keys.insert(key, job.id.as_str());
            }
        }
        Ok(())
    }
}

impl Store for MemoryStore {
    fn load(&mut self) -> Result<Snapshot, StoreError> {
        Ok(Snapshot {
            jobs: self.jobs.values().cloned().collect(),
            tasks: self.tasks.values().cloned().collect(),
            workers: self.workers.values().cloned().collect(),
            events: self.events.values().cloned().collect(),
        })
    }

    fn commit(&mut self, batch: &[Mutation]) -> Result<(), StoreError> {
        self.check(batch)?;
        for m in batch {
            match m {
                Mutation::PutJob(job) => {
                    if let Some(key) = &job.idempotency_key {
                        self.keys.insert(key.clone(), job.id.clone());
                    }
                    let seq = *self.job_seq.entry(job.id.clone()).or_insert(job.seq);
                    self.jobs.insert(seq, job.clone());
                }
                Mutation::PutTask(task) => {
                    let seq = *self.task_seq.entry(task.id.clone()).or_insert(task.seq);
                    self.tasks.insert(seq, task.clone());
                }
                Mutation::PutWorker(w) => {
                    self.workers.insert(w.id.clone(), w.clone());
                }
                Mutation::AppendEvent(e) => {
                    self.events
                        .insert((e.job_id.clone(), e.sequence), e.clone());
                }
            }
        }
        Ok(())
    }
}
