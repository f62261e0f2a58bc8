//! `tracing` setup for the command line: the one setup every Glimpse process uses.

pub use glimpse_common::telemetry::{LogFormat, init_logging as init};
