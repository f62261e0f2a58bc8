//! The coordinator's durable journal behind a trait (Ballista style): the scheduler keeps the
//! dispatch index in memory and writes every state change here as a [`Mutation`]; one
//! [`Store::commit`] is one transaction, so a task's result and the tasks a plan creates
//! from it become durable together. On start the scheduler rebuilds its index from
//! [`Store::load`].
//!
//! Two implementations: [`MemoryStore`] (unit tests, `state_path = None`) and
//! [`SqliteStore`] (WAL mode, `synchronous = NORMAL`; the default).

mod memory;
mod sqlite;

pub use memory::MemoryStore;
pub use sqlite::SqliteStore;

use crate::model::{EventRecord, JobRecord, TaskRecord, WorkerRecord};

/// One journalled change. Records are written whole (upsert by id).
#[derive(Clone, Debug, PartialEq)]
pub enum Mutation {
    PutJob(JobRecord),
    PutTask(TaskRecord),
    PutWorker(WorkerRecord),
    AppendEvent(EventRecord),
}

/// Everything a store holds, as loaded on start.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    /// In submission order.
    pub jobs: Vec<JobRecord>,
    /// In creation order.
    pub tasks: Vec<TaskRecord>,
    pub workers: Vec<WorkerRecord>,
    /// Per job in sequence order.
    pub events: Vec<EventRecord>,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Another job already has this idempotency key; nothing of the batch was applied.
    #[error("idempotency key {key:?} already belongs to job {job_id}")]
    DuplicateIdempotencyKey { key: String, job_id: String },
    #[error("state store: {0}")]
    Backend(String),
}

impl From<rusqlite::Error> for StoreError {
    fn from(err: rusqlite::Error) -> Self {
        StoreError::Backend(err.to_string())
    }
}

impl From<serde_json::Error> for StoreError {
    fn from(err: serde_json::Error) -> Self {
        StoreError::Backend(format!("record encoding: {err}"))
    }
}

/// A transactional journal of coordinator state.
pub trait Store: Send + 'static {
    /// Everything stored, to rebuild the in-memory index.
    fn load(&mut self) -> Result<Snapshot, StoreError>;
    /// Applies `batch` atomically: all of it or (on error) none of it.
    fn commit(&mut self, batch: &[Mutation]) -> Result<(), StoreError>;
}

/// Opens the store a coordinator is configured with: SQLite at `path`, or in memory.
pub(crate) fn open(path: Option<&std::path::Path>) -> Result<Box<dyn Store>, StoreError> {
    match path {
        Some(path) => Ok(Box::new(SqliteStore::open(path)?)),
        None => Ok(Box::new(MemoryStore::default())),
    }
}
