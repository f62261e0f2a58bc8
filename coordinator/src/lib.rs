//! The Glimpse coordinator: job plans, durable state, scheduling and leases, served over gRPC,
//! and the web dashboard. The `glimpse` command line that starts it is its own crate
//! (`coordinator/cli`).
//!
//! How the pieces fit: [`server::start`] opens the [`store`] (SQLite journal or memory),
//! rebuilds the [`scheduler`] from it and serves the gRPC API; RPCs are mapped to domain
//! types ([`model`]) in `convert`; the scheduler turns jobs into tasks through their
//! [`plan`], leases tasks to workers, and writes every change through the group-committing
//! `journal`. [`jobspec`] validates submitted job files; `dashboard`
//! serves the jobs' pages.

pub(crate) mod convert;
pub(crate) mod dashboard;
pub(crate) mod delivered;
pub mod ids;
pub mod jobspec;
pub(crate) mod journal;
pub mod model;
pub mod plan;
pub mod scheduler;
pub mod server;
pub mod store;
