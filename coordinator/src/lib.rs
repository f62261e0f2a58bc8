//! The Glimpse coordinator: job plans, durable state, scheduling and leases, served over gRPC;
//! and the subcommands of the `glimpse` command line ([`cli`]).

pub mod cli;
