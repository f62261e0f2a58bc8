//! What callers send the scheduler and what it hands back to workers: the plain request and
//! response types of its job and worker API, mapped to and from gRPC messages in
//! [`crate::convert`] and [`crate::server`].

use std::time::Duration;

use glimpse_common::cache::CacheKey;

use crate::model::{JobId, LeaseId, TaskId, TaskKind, TaskRecord, WorkerId};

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
    pub lease_id: LeaseId,
    pub task_id: TaskId,
    pub attempt: u32,
}

pub struct SubmitRequest {
    pub job_toml: String,
    pub base_dir: String,
    /// The job file's name, for messages.
    pub job_file: String,
    /// The caller's key for this submission (`None`: always a new job).
    pub idempotency_key: Option<String>,
    pub name: String,
    pub priority: i32,
}

pub struct SubmitResponse {
    pub job_id: JobId,
    pub created: bool,
    pub warnings: Vec<String>,
}

pub struct RegisterRequest {
    pub hostname: String,
    /// The peer address of the registration ("" when unknown).
    pub address: String,
    pub threads: u32,
    pub capabilities: Vec<TaskKind>,
    /// The id this worker had before (`None`: a first registration).
    pub previous_worker_id: Option<WorkerId>,
    pub held_leases: Vec<LeaseRef>,
}

pub struct RegisterResponse {
    pub worker_id: WorkerId,
    pub epoch: u64,
}

pub struct CompleteRequest {
    pub worker_id: WorkerId,
    pub epoch: u64,
    pub lease: LeaseRef,
    pub output_keys: Vec<CacheKey>,
    pub result_json: String,
    pub cpu_seconds: f64,
    pub wall_seconds: f64,
}

pub struct FailRequest {
    pub worker_id: WorkerId,
    pub epoch: u64,
    pub lease: LeaseRef,
    pub error: String,
    pub worker_fault: bool,
    pub permanent: bool,
}
