//! The stateless worker process, `glimpse-worker`.
//!
//! All of its state is the shared cache and the coordinator: it registers, long-polls for
//! leases, heartbeats, runs each task on a dedicated rayon pool, writes the task's outputs
//! atomically to the cache under their content keys and only then reports completion.
//!
//! * `session` — the protocol loop (register, lease, heartbeat, report, shutdown).
//! * `execute` — running one task: parameters, per-job scene + BVH cache, cancellable tracing.
//! * `dynamic` — the dynamic-mode tasks (photon batches, segmentation, noise tests, frames).
//! * [`kernels`] — the adapter to the job spec, scene loaders, ray tracer and frame cache.
//! * `sys` — CPU time and free disk space from the OS.

pub(crate) mod dynamic;
pub(crate) mod execute;
pub mod kernels;
pub(crate) mod session;
pub(crate) mod sys;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

use glimpse_common::rpc::{self as connect, Secret};
use glimpse_common::telemetry::{LogFormat, init_logging};
pub(crate) use session::{Exit, WorkerConfig};

/// Exit code when the coordinator refuses the worker's token.
const EXIT_UNAUTHENTICATED: u8 = 2;
/// Exit code when the coordinator refuses the worker for another reason that a retry cannot
/// fix (it does not see the coordinator's frame cache).
const EXIT_REFUSED: u8 = 3;
/// Exit code when the stop grace ran out (or the parent died) before every report was
/// acknowledged; the finished outputs are in the cache.
pub(crate) const EXIT_STOP_GRACE: u8 = 4;

/// A stateless Glimpse worker: leases tasks from a coordinator and writes their results to the
/// shared frame cache.
#[derive(Parser)]
#[command(name = "glimpse-worker", version)]
struct WorkerArgs {
    /// Coordinator gRPC URL, e.g. http://127.0.0.1:50051 (https:// with --ca-cert for TLS).
    #[arg(long, env = "GLIMPSE_COORDINATOR")]
    pub(crate) coordinator: String,
    /// The shared frame cache directory (the same storage the coordinator and other workers
    /// see, e.g. an NFS mount).
    #[arg(long, env = "GLIMPSE_CACHE")]
    pub(crate) cache: PathBuf,
    /// Ray-tracing threads (default: all cores).
    #[arg(long, env = "GLIMPSE_WORKER_THREADS")]
    pub(crate) threads: Option<usize>,
    /// File holding the worker token (takes precedence over GLIMPSE_WORKER_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Worker token; prefer --token-file or the environment over the command line.
    #[arg(long, env = "GLIMPSE_WORKER_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<Secret>,
    /// PEM CA certificate to verify the coordinator's TLS certificate.
    #[arg(long)]
    ca_cert: Option<PathBuf>,
    /// PEM certificate chain this worker presents to a coordinator that requires client
    /// certificates (mutual TLS); with --tls-key.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Name reported to the coordinator (default: the host name).
    #[arg(long)]
    pub(crate) name: Option<String>,
    /// Longest wait of one lease request, milliseconds.
    #[arg(long, default_value_t = 5000)]
    lease_wait_ms: u64,
    /// Do not lease while the cache has fewer free bytes than this.
    #[arg(long, default_value_t = 256 * 1024 * 1024)]
    pub(crate) min_free_bytes: u64,
    /// After SIGTERM, seconds the current task may still run before it is released.
    #[arg(long, default_value_t = 20)]
    pub(crate) drain_timeout_s: u64,
    /// After SIGTERM, seconds until the worker exits whatever it is waiting for (a drained
    /// task, an unacknowledged report to a coordinator that is gone). Finished outputs stay
    /// in the cache. Must exceed --drain-timeout-s; the default is Kubernetes' default pod
    /// termination grace period.
    #[arg(long, default_value_t = 30)]
    pub(crate) stop_grace_s: u64,
    /// Exit as soon as standard input reaches end of file. A parent that starts the worker
    /// with a pipe on its stdin (as `glimpse run` does) takes the worker down with it when it
    /// dies, even by SIGKILL.
    #[arg(long)]
    pub(crate) exit_with_stdin: bool,
    /// Fault injection for tests: sleep this many milliseconds before each band of rows, so
    /// a task is reliably "in the middle" when a test kills or pauses the worker. Also read
    /// from the environment, so workers that `glimpse run` starts inherit it.
    #[arg(
        long,
        env = "GLIMPSE_FAULT_BAND_DELAY_MS",
        default_value_t = 0,
        hide = true
    )]
    fault_band_delay_ms: u64,
    /// Log format on stderr (filter with RUST_LOG, default info).
    #[arg(long, value_enum, default_value_t = LogFormat::Auto)]
    log_format: LogFormat,
}

fn hostname() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| {
            std::fs::read_to_string("/proc/sys/kernel/hostname")
                .ok()
                .map(|h| h.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

impl WorkerArgs {
    fn into_config(self) -> anyhow::Result<WorkerConfig> {
        let threads = self.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        anyhow::ensure!(threads >= 1, "--threads must be at least 1");
        anyhow::ensure!(
            self.stop_grace_s > self.drain_timeout_s,
            "--stop-grace-s ({}) must be longer than --drain-timeout-s ({}): the grace covers \
             the drain and the reports after it",
            self.stop_grace_s,
            self.drain_timeout_s
        );
        Ok(WorkerConfig {
            coordinator: connect::normalize_url(&self.coordinator),
            cache_dir: self.cache,
            threads,
            token: connect::resolve_token(self.token.as_ref(), self.token_file.as_deref())?,
            tls: connect::ClientTls::from_flags(self.ca_cert, self.tls_cert, self.tls_key)?,
            hostname: self.name.unwrap_or_else(hostname),
            lease_wait: Duration::from_millis(self.lease_wait_ms.clamp(10, 60_000)),
            min_free_bytes: self.min_free_bytes,
            drain_timeout: Duration::from_secs(self.drain_timeout_s),
            stop_grace: Duration::from_secs(self.stop_grace_s),
            exit_with_stdin: self.exit_with_stdin,
            band_delay: Duration::from_millis(self.fault_band_delay_ms),
        })
    }
}

/// Entry point of `glimpse-worker`.
pub fn main() -> ExitCode {
    main_from(std::env::args_os())
}

/// The worker with the given command line (the first item is the program name); also run by
/// `glimpse worker …`, so a local run needs only the `glimpse` binary.
pub fn main_from<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let args = WorkerArgs::parse_from(args);
    init_logging(args.log_format);
    let config = match args.into_config() {
        Ok(config) => config,
        Err(err) => {
            eprintln!("glimpse-worker: {err:#}");
            return ExitCode::FAILURE;
        }
    };
    // The runtime only does I/O (gRPC, timers); tracing runs on the executor's rayon pool.
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("glimpse-worker-io")
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(err) => {
            eprintln!("glimpse-worker: cannot start the async runtime: {err}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(session::run(config)) {
        Ok(Exit::Graceful) => ExitCode::SUCCESS,
        Ok(Exit::Unauthenticated(message)) => {
            eprintln!("glimpse-worker: {message}");
            ExitCode::from(EXIT_UNAUTHENTICATED)
        }
        Ok(Exit::Refused(message)) => {
            eprintln!("glimpse-worker: {message}");
            ExitCode::from(EXIT_REFUSED)
        }
        Err(err) => {
            eprintln!("glimpse-worker: {err:#}");
            ExitCode::FAILURE
        }
    }
}
