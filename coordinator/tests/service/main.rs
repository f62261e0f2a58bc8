//! The coordinator service's tests — the job API, the dashboard, failures, leases, recovery
//! and the stores — as one test binary (one link instead of one per file), with the shared
//! harness in `common`. Run one area with `cargo test -p glimpse-coordinator --test service
//! MODULE`.

mod common;

mod api;
mod dashboard;
mod failures;
mod leases;
mod recovery;
mod store;
