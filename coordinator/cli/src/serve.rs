//! `glimpse serve`: run the coordinator until SIGINT/SIGTERM.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use glimpse_common::rpc::Secret;
use glimpse_coordinator::server::{CoordinatorConfig, TlsPaths, start};
use glimpse_worker::render::exposure::RendererProbe;

fn parse_secret(s: &str) -> Result<Secret, String> {
    if s.trim().is_empty() {
        Err("the token is empty".into())
    } else {
        Ok(Secret::new(s.trim()))
    }
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// gRPC address. A non-loopback address requires both tokens.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// SQLite state file (journal of jobs, tasks, workers and events).
    #[arg(long, default_value = "glimpse-state.db", conflicts_with = "in_memory")]
    pub state: PathBuf,
    /// Keep state in memory only (lost when the coordinator stops).
    #[arg(long)]
    pub in_memory: bool,
    /// The shared frame cache directory, as the coordinator sees it.
    #[arg(long, default_value = "cache")]
    pub cache: PathBuf,
    /// Serve Prometheus metrics at http://ADDR/metrics.
    #[arg(long)]
    pub metrics: Option<SocketAddr>,
    /// Serve the web dashboard at http://ADDR/ (off unless asked for; bind a loopback address
    /// unless others should see it). It is read-only; cancelling a job from it needs the
    /// submit token.
    #[arg(long)]
    pub http: Option<SocketAddr>,
    /// File holding the token clients must present (or env GLIMPSE_SUBMIT_TOKEN).
    #[arg(long)]
    pub submit_token_file: Option<PathBuf>,
    #[arg(long, env = "GLIMPSE_SUBMIT_TOKEN", hide = true, hide_env_values = true, value_parser = parse_secret)]
    pub submit_token: Option<Secret>,
    /// File holding the token workers must present (or env GLIMPSE_WORKER_TOKEN).
    #[arg(long)]
    pub worker_token_file: Option<PathBuf>,
    #[arg(long, env = "GLIMPSE_WORKER_TOKEN", hide = true, hide_env_values = true, value_parser = parse_secret)]
    pub worker_token: Option<Secret>,
    /// TLS certificate chain (PEM); with --tls-key, serve TLS.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Require client certificates signed by this CA (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Lease time-to-live; a worker silent this long loses its tasks.
    #[arg(long, default_value_t = 10_000)]
    pub lease_ttl_ms: u64,
    /// Heartbeat interval advised to workers (default: a third of the lease TTL).
    #[arg(long)]
    pub heartbeat_ms: Option<u64>,
    /// Failures after which a task (and its job) fail.
    #[arg(long, default_value_t = 3)]
    pub max_attempts: u32,
    /// Failures of one task kind in a job after which a worker is blocklisted for them.
    #[arg(long, default_value_t = 2)]
    pub blocklist_after: u32,
    /// Workers with less free cache space (MiB) get no lease.
    #[arg(long, default_value_t = 256)]
    pub min_cache_free_mb: u64,
    /// Accept `mode = "noop"` jobs (empty tasks, for protocol tests).
    #[arg(long, hide = true)]
    pub allow_noop_jobs: bool,
}

impl ServeArgs {
    fn config(self) -> anyhow::Result<CoordinatorConfig> {
        let submit_token = match (&self.submit_token_file, self.submit_token) {
            (Some(f), _) => Some(Secret::from_file(f)?),
            (None, t) => t,
        };
        let worker_token = match (&self.worker_token_file, self.worker_token) {
            (Some(f), _) => Some(Secret::from_file(f)?),
            (None, t) => t,
        };
        if !self.listen.ip().is_loopback() && (submit_token.is_none() || worker_token.is_none()) {
            anyhow::bail!(
                "refusing to listen on non-loopback address {} without both tokens: give \
                 --submit-token-file and --worker-token-file (or GLIMPSE_SUBMIT_TOKEN and \
                 GLIMPSE_WORKER_TOKEN)",
                self.listen
            );
        }
        if self.tls_cert.is_none() && !self.listen.ip().is_loopback() {
            tracing::warn!(
                "serving without TLS on a non-loopback address: tokens travel in clear text"
            );
        }
        anyhow::ensure!(
            self.lease_ttl_ms >= 50,
            "--lease-ttl-ms must be at least 50"
        );
        let lease_ttl = Duration::from_millis(self.lease_ttl_ms);
        let heartbeat_interval =
            Duration::from_millis(self.heartbeat_ms.unwrap_or(self.lease_ttl_ms / 3));
        let tls = match (self.tls_cert, self.tls_key) {
            (Some(cert), Some(key)) => Some(TlsPaths {
                cert,
                key,
                client_ca: self.tls_client_ca,
            }),
            _ => None,
        };
        Ok(CoordinatorConfig {
            listen: self.listen,
            state_path: (!self.in_memory).then_some(self.state),
            cache_dir: self.cache,
            submit_token,
            worker_token,
            tls,
            lease_ttl,
            heartbeat_interval,
            metrics_listen: self.metrics,
            http_listen: self.http,
            max_attempts: self.max_attempts,
            blocklist_after: self.blocklist_after,
            min_cache_free_bytes: self.min_cache_free_mb << 20,
            exposure_probe: Some(std::sync::Arc::new(RendererProbe)),
            allow_noop_jobs: self.allow_noop_jobs,
            ..CoordinatorConfig::default()
        })
    }
}

pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("glimpse-coord")
        .build()?;
    runtime.block_on(async move {
        let running = start(config).await?;
        eprintln!("glimpse coordinator listening on {}", running.url());
        if let Some(m) = running.metrics_addr() {
            eprintln!("metrics at http://{m}/metrics");
        }
        if let Some(d) = running.http_addr() {
            eprintln!("dashboard at http://{d}/");
        }
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r?,
            _ = term.recv() => {}
        }
        tracing::info!("shutting down");
        running.shutdown().await
    })
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn config(args: &[&str]) -> anyhow::Result<CoordinatorConfig> {
        let cli = Cli::try_parse_from(std::iter::once("serve").chain(args.iter().copied()))?;
        cli.serve.config()
    }

    #[test]
    fn refuses_a_public_address_without_tokens() {
        let err = config(&["--listen", "0.0.0.0:50051", "--in-memory"]).unwrap_err();
        assert!(err.to_string().contains("refusing"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        let submit = dir.path().join("submit");
        std::fs::write(&submit, "s3cret\n").unwrap();
        let err = config(&[
            "--listen",
            "0.0.0.0:50051",
            "--submit-token-file",
            submit.to_str().unwrap(),
        ])
        .unwrap_err();
        assert!(
            err.to_string().contains("refusing"),
            "one token is not enough: {err}"
        );
        let worker = dir.path().join("worker");
        std::fs::write(&worker, "w0rker").unwrap();
        let c = config(&[
            "--listen",
            "0.0.0.0:50051",
            "--submit-token-file",
            submit.to_str().unwrap(),
            "--worker-token-file",
            worker.to_str().unwrap(),
        ])
        .unwrap();
        assert_eq!(c.submit_token.as_ref().unwrap().expose(), "s3cret");
        assert!(
            !format!("{c:?}").contains("s3cret"),
            "tokens must not print"
        );
        // Loopback needs no token.
        let c = config(&["--in-memory"]).unwrap();
        assert!(c.state_path.is_none() && c.submit_token.is_none());
        assert!(c.heartbeat_interval < c.lease_ttl);
    }
}
