//! What callers send the scheduler and what it hands back to workers: the plain request and
//! response types of its job and worker API, mapped to and from gRPC messages in
//! [`crate::convert`] and [`crate::server`].

use std::time::Duration;

use glimpse_common::cache::CacheKey;

use crate::model::{JobId, LeaseId, TaskId, TaskKind, TaskRecord, WorkerId};

/// A lease handed to a worker.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct LeasedTask {
    pub(crate) task: TaskRecord,
    pub(crate) job_toml: String,
    pub(crate) base_dir: String,
    pub(crate) display_exposure: Option<f64>,
    pub(crate) lease_ttl: Duration,
}

/// A worker's reference to one lease.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct LeaseRef {
    pub(crate) lease_id: LeaseId,
    pub(crate) task_id: TaskId,
    pub(crate) attempt: u32,
}

pub(crate) struct SubmitRequest {
    pub(crate) job_toml: String,
    pub(crate) base_dir: String,
    /// The job file's name, for messages.
    pub(crate) job_file: String,
    /// The caller's key for this submission (`None`: always a new job).
    pub(crate) idempotency_key: Option<String>,
    pub(crate) name: String,
    pub(crate) priority: i32,
}

pub(crate) struct SubmitResponse {
    pub(crate) job_id: JobId,
    pub(crate) created: bool,
    pub(crate) warnings: Vec<String>,
}

pub(crate) struct RegisterRequest {
    pub(crate) hostname: String,
    /// The peer address of the registration ("" when unknown).
    pub(crate) address: String,
    pub(crate) threads: u32,
    pub(crate) capabilities: Vec<TaskKind>,
    /// The id this worker had before (`None`: a first registration).
    pub(crate) previous_worker_id: Option<WorkerId>,
    pub(crate) held_leases: Vec<LeaseRef>,
}

pub(crate) struct RegisterResponse {
    pub(crate) worker_id: WorkerId,
    pub(crate) epoch: u64,
}

pub(crate) struct CompleteRequest {
    pub(crate) worker_id: WorkerId,
    pub(crate) epoch: u64,
    pub(crate) lease: LeaseRef,
    pub(crate) output_keys: Vec<CacheKey>,
    pub(crate) result_json: String,
    pub(crate) cpu_seconds: f64,
    pub(crate) wall_seconds: f64,
}

pub(crate) struct FailRequest {
    pub(crate) worker_id: WorkerId,
    pub(crate) epoch: u64,
    pub(crate) lease: LeaseRef,
    pub(crate) error: String,
    pub(crate) worker_fault: bool,
    pub(crate) permanent: bool,
}
