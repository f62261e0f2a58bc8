//! `tracing` setup for the command line: the worker's (one setup for every Glimpse process).

pub use glimpse_worker::daemon::{LogFormat, init_logging as init};
