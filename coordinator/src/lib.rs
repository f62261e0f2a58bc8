//! The Glimpse coordinator: job plans, durable state, scheduling and leases, served over gRPC;
//! and the subcommands of the `glimpse` command line ([`cli`]).
//!
//! How the pieces fit: [`server::start`] opens the [`store`] (SQLite journal or memory),
//! rebuilds the [`scheduler`] from it and serves the gRPC API; RPCs are mapped to domain
//! types ([`model`]) in [`convert`]; the scheduler turns jobs into tasks through their
//! [`plan`], leases tasks to workers, and writes every change through the group-committing
//! [`journal`]. [`auth`] checks bearer tokens; [`jobspec`] validates submitted job files. [`report`] draws
//! a finished job's plots with [`plot`].

pub mod auth;
pub mod cli;
pub mod convert;
pub mod dashboard;
pub mod delivered;
pub mod jobspec;
pub mod journal;
pub mod model;
pub mod plan;
pub mod plot;
pub mod report;
pub mod scheduler;
pub mod server;
pub mod store;
