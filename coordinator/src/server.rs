//! The coordinator as a service: [`start`] opens the journal, rebuilds the scheduler from
//! it and serves `glimpse.v1.JobService` and `glimpse.v1.WorkerService` (plus gRPC health and
//! reflection, so `grpcurl` works) on one port, and Prometheus metrics on another.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! use glimpse_coordinator::server::{CoordinatorConfig, start};
//! let config = CoordinatorConfig {
//!     listen: "127.0.0.1:0".parse()?, // port 0: any free port
//!     state_path: Some("out/state.db".into()),
//!     cache_dir: "out/cache".into(),
//!     ..CoordinatorConfig::default()
//! };
//! let running = start(config).await?;
//! println!("coordinator at {}", running.url()); // http://127.0.0.1:PORT
//! // … start workers against running.url(), submit jobs …
//! running.shutdown().await?;
//! # Ok(()) }
//! ```

use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use anyhow::Context;
use glimpse_common::cache::CacheKey;
use glimpse_proto::pb;
use glimpse_proto::pb::job_service_server::{JobService, JobServiceServer};
use glimpse_proto::pb::worker_service_server::{WorkerService, WorkerServiceServer};
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use crate::convert;
use crate::journal::Journal;
use crate::scheduler::{
    CompleteRequest, FailRequest, JobEvent, JobEventKind, Policy, RegisterRequest, Scheduler,
    SubmitRequest,
};
use glimpse_common::display::ExposureProbe;
use glimpse_common::rpc::{RequireToken, Secret};

/// PEM files for TLS.
#[derive(Clone, Debug)]
pub struct TlsPaths {
    pub cert: PathBuf,
    pub key: PathBuf,
    /// When set, workers and clients must present a certificate signed by this CA (mTLS).
    pub client_ca: Option<PathBuf>,
}

/// Everything a coordinator is started with. `Debug` is safe to log: tokens are [`Secret`]s.
#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    /// gRPC address; port 0 picks a free port (see [`RunningCoordinator::url`]).
    pub listen: SocketAddr,
    /// SQLite journal; `None` keeps state in memory only.
    pub state_path: Option<PathBuf>,
    /// The shared frame cache as the coordinator sees it (frames already there are skipped).
    pub cache_dir: PathBuf,
    /// Token `JobService` callers must present; `None`: open.
    pub submit_token: Option<Secret>,
    /// Token `WorkerService` callers must present; `None`: open.
    pub worker_token: Option<Secret>,
    pub tls: Option<TlsPaths>,
    pub lease_ttl: Duration,
    /// Advised to workers; must be well below `lease_ttl`.
    pub heartbeat_interval: Duration,
    /// Prometheus `/metrics` (and `/healthz`) address; `None`: no metrics endpoint.
    pub metrics_listen: Option<SocketAddr>,
    /// The web dashboard's address (`crate::dashboard`); `None`: no dashboard.
    pub http_listen: Option<SocketAddr>,
    /// Failures after which a task, and its job, fail.
    pub max_attempts: u32,
    /// Failures of one task kind in one job after which a worker is blocklisted for them.
    pub blocklist_after: u32,
    /// Workers reporting less free cache space get no lease.
    pub min_cache_free_bytes: u64,
    /// Longest `LeaseTask` long poll honoured.
    pub max_lease_wait: Duration,
    /// Accept `mode = "noop"` jobs (`glimpse bench dispatch`, protocol tests).
    pub allow_noop_jobs: bool,
    /// Renders each job's `auto` exposure probe at submission, so the display is journalled
    /// with the job; `None` leaves it to the workers (the dashboard then shows no frames).
    pub exposure_probe: Option<Arc<dyn ExposureProbe>>,
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        let policy = Policy::default();
        CoordinatorConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            state_path: None,
            cache_dir: PathBuf::from("cache"),
            submit_token: None,
            worker_token: None,
            tls: None,
            lease_ttl: policy.lease_ttl,
            heartbeat_interval: policy.heartbeat_interval,
            metrics_listen: None,
            http_listen: None,
            max_attempts: policy.max_attempts,
            blocklist_after: policy.blocklist_after,
            min_cache_free_bytes: policy.min_cache_free_bytes,
            max_lease_wait: Duration::from_secs(30),
            allow_noop_jobs: policy.allow_noop_jobs,
            exposure_probe: None,
        }
    }
}

/// A started coordinator. Dropping it without [`RunningCoordinator::shutdown`] stops it too
/// (abruptly, as a crash would, though the journal is flushed by its thread).
pub struct RunningCoordinator {
    addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    http_addr: Option<SocketAddr>,
    tls: bool,
    cancel: CancellationToken,
    server: Option<tokio::task::JoinHandle<Result<(), tonic::transport::Error>>>,
    journal_thread: Option<std::thread::JoinHandle<()>>,
    /// `None` only during shutdown.
    scheduler: Option<Arc<Scheduler>>,
    cache_id: String,
}

impl RunningCoordinator {
    /// `http://ADDR` (or `https://` with TLS), for clients and workers.
    pub fn url(&self) -> String {
        format!(
            "{}://{}",
            if self.tls { "https" } else { "http" },
            self.addr
        )
    }
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_addr
    }
    /// The dashboard's bound address, when it was asked for.
    pub fn http_addr(&self) -> Option<SocketAddr> {
        self.http_addr
    }
    /// The scheduler itself (in-process inspection; tests).
    pub fn scheduler(&self) -> &Arc<Scheduler> {
        self.scheduler.as_ref().expect("running")
    }
    /// The id of the frame cache, which registering workers must present.
    pub fn cache_id(&self) -> &str {
        &self.cache_id
    }

    /// Resolves when the server stops (after its cancellation token is cancelled).
    async fn wait(&mut self) -> anyhow::Result<()> {
        if let Some(server) = self.server.take() {
            server.await.context("coordinator task")??;
        }
        Ok(())
    }

    /// Stops serving, ends watch streams and long polls, and flushes the journal.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        self.cancel.cancel();
        self.wait().await?;
        self.scheduler = None;
        if let Some(thread) = self.journal_thread.take() {
            // Ends when the last scheduler reference (held by in-flight handlers) is gone.
            let joined = tokio::time::timeout(
                Duration::from_secs(10),
                tokio::task::spawn_blocking(move || thread.join()),
            )
            .await;
            if joined.is_err() {
                tracing::warn!("journal writer still busy after 10 s; leaving it to finish");
            }
        }
        Ok(())
    }
}

impl Drop for RunningCoordinator {
    fn drop(&mut self) {
        self.cancel.cancel();
    }
}

/// Histogram buckets (seconds) for task durations and queue waits.
const DURATION_BUCKETS: [f64; 16] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
    120.0,
];

/// The process-wide Prometheus recorder (installed on first use; `metrics` has one global
/// recorder, so coordinators started in one process share it).
fn metrics_handle() -> &'static metrics_exporter_prometheus::PrometheusHandle {
    static HANDLE: OnceLock<metrics_exporter_prometheus::PrometheusHandle> = OnceLock::new();
    HANDLE.get_or_init(|| {
        let recorder = metrics_exporter_prometheus::PrometheusBuilder::new()
            .set_buckets(&DURATION_BUCKETS)
            .expect("non-empty buckets")
            .build_recorder();
        let handle = recorder.handle();
        if metrics::set_global_recorder(recorder).is_err() {
            tracing::warn!("another metrics recorder is installed; /metrics will be empty");
        }
        handle
    })
}

/// Starts a coordinator: opens (or creates) the journal, rebuilds state from it, binds the
/// gRPC (and metrics) listeners and serves in the background.
pub async fn start(config: CoordinatorConfig) -> anyhow::Result<RunningCoordinator> {
    anyhow::ensure!(
        config.heartbeat_interval < config.lease_ttl,
        "heartbeat interval ({:?}) must be shorter than the lease TTL ({:?})",
        config.heartbeat_interval,
        config.lease_ttl
    );
    // Install the recorder before the scheduler sets its first gauges.
    let handle = metrics_handle();
    if let Some(state) = &config.state_path
        && let Some(dir) = state.parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("state directory {}", dir.display()))?;
    }
    let (store, snapshot) = {
        let path = config.state_path.clone();
        tokio::task::spawn_blocking(move || {
            let mut store = crate::store::open(path.as_deref())?;
            let snapshot = store.load()?;
            anyhow::Ok((store, snapshot))
        })
        .await??
    };
    let cache_id = {
        let dir = config.cache_dir.clone();
        tokio::task::spawn_blocking(move || {
            glimpse_common::cache::FrameCache::open(dir)?.ensure_id()
        })
        .await?
        .with_context(|| format!("frame cache {}", config.cache_dir.display()))?
    };
    let (journal, journal_thread) = Journal::start(store);
    // Rebuilding re-parses every journalled job (every frame's camera): off the runtime.
    let policy = policy_of(&config);
    let scheduler = Arc::new(
        tokio::task::spawn_blocking(move || Scheduler::new(policy, journal, snapshot)).await??,
    );
    let cancel = CancellationToken::new();

    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("listen on {}", config.listen))?;
    let addr = listener.local_addr()?;
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));

    let metrics_addr = match config.metrics_listen {
        Some(at) => Some(serve_metrics(at, handle, cancel.clone()).await?),
        None => None,
    };

    let http_addr = match config.http_listen {
        Some(at) => Some(
            crate::dashboard::serve(
                at,
                scheduler.clone(),
                config.submit_token.clone(),
                cancel.clone(),
            )
            .await?,
        ),
        None => None,
    };

    let router = grpc_router(&config, &scheduler, &cancel, &cache_id).await?;
    let shutdown = cancel.clone();
    let server = tokio::spawn(async move {
        router
            .serve_with_incoming_shutdown(incoming, shutdown.cancelled_owned())
            .await
    });
    spawn_lease_reaper(scheduler.clone(), config.lease_ttl, cancel.clone());

    tracing::info!(
        %addr,
        tls = config.tls.is_some(),
        state = ?config.state_path,
        cache = %config.cache_dir.display(),
        lease_ttl_ms = config.lease_ttl.as_millis() as u64,
        auth = config.submit_token.is_some() || config.worker_token.is_some(),
        "coordinator serving"
    );
    Ok(RunningCoordinator {
        addr,
        metrics_addr,
        http_addr,
        tls: config.tls.is_some(),
        cancel,
        server: Some(server),
        journal_thread: Some(journal_thread),
        scheduler: Some(scheduler),
        cache_id,
    })
}

/// The scheduler's policy from the coordinator's configuration.
fn policy_of(config: &CoordinatorConfig) -> Policy {
    Policy {
        lease_ttl: config.lease_ttl,
        heartbeat_interval: config.heartbeat_interval,
        max_attempts: config.max_attempts.max(1),
        blocklist_after: config.blocklist_after.max(1),
        min_cache_free_bytes: config.min_cache_free_bytes,
        cache_dir: config.cache_dir.clone(),
        allow_noop_jobs: config.allow_noop_jobs,
        exposure_probe: config.exposure_probe.clone(),
    }
}

/// The gRPC services — health, reflection, the job API and the worker API, each behind its
/// token check — over TLS when configured.
async fn grpc_router(
    config: &CoordinatorConfig,
    scheduler: &Arc<Scheduler>,
    cancel: &CancellationToken,
    cache_id: &str,
) -> anyhow::Result<tonic::transport::server::Router> {
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    for name in ["", "glimpse.v1.JobService", "glimpse.v1.WorkerService"] {
        health_reporter
            .set_service_status(name, tonic_health::ServingStatus::Serving)
            .await;
    }
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("gRPC reflection service")?;
    let job_api = JobApi {
        sched: scheduler.clone(),
        cancel: cancel.clone(),
    };
    let worker_api = WorkerApi {
        sched: scheduler.clone(),
        cancel: cancel.clone(),
        max_wait: config.max_lease_wait,
        cache_id: cache_id.to_string(),
    };
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &config.tls {
        builder = builder
            .tls_config(server_tls(tls)?)
            .context("TLS configuration")?;
    }
    Ok(builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(JobServiceServer::with_interceptor(
            job_api,
            RequireToken::new(config.submit_token.clone(), "submit"),
        ))
        .add_service(WorkerServiceServer::with_interceptor(
            worker_api,
            RequireToken::new(config.worker_token.clone(), "worker"),
        )))
}

/// The server's TLS identity, and the CA its clients' certificates must chain to if set.
fn server_tls(tls: &TlsPaths) -> anyhow::Result<tonic::transport::ServerTlsConfig> {
    let cert = std::fs::read(&tls.cert)
        .with_context(|| format!("TLS certificate {}", tls.cert.display()))?;
    let key = std::fs::read(&tls.key).with_context(|| format!("TLS key {}", tls.key.display()))?;
    let mut tls_config = tonic::transport::ServerTlsConfig::new()
        .identity(tonic::transport::Identity::from_pem(cert, key));
    if let Some(ca) = &tls.client_ca {
        let ca = std::fs::read(ca).with_context(|| format!("client CA {}", ca.display()))?;
        tls_config = tls_config.client_ca_root(tonic::transport::Certificate::from_pem(ca));
    }
    Ok(tls_config)
}

/// The lease reaper: frequent enough that a dead worker's task is requeued well within one
/// second of its lease expiring.
fn spawn_lease_reaper(scheduler: Arc<Scheduler>, lease_ttl: Duration, cancel: CancellationToken) {
    let tick = (lease_ttl / 10).clamp(Duration::from_millis(10), Duration::from_millis(250));
    tokio::spawn(async move {
        let mut interval = tokio::time::interval(tick);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = cancel.cancelled() => break,
                _ = interval.tick() => { scheduler.expire_leases(); }
            }
        }
    });
}

/// Serves `GET /metrics` (Prometheus text) and `GET /healthz` over plain HTTP/1.1.
async fn serve_metrics(
    at: SocketAddr,
    handle: &'static metrics_exporter_prometheus::PrometheusHandle,
    cancel: CancellationToken,
) -> anyhow::Result<SocketAddr> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind(at)
        .await
        .with_context(|| format!("metrics listen on {at}"))?;
    let addr = listener.local_addr()?;
    tokio::spawn(async move {
        loop {
            let (mut conn, _) = tokio::select! {
                _ = cancel.cancelled() => break,
                r = listener.accept() => match r { Ok(c) => c, Err(_) => continue },
            };
            tokio::spawn(async move {
                let mut buf = vec![0u8; 4096];
                let n =
                    match tokio::time::timeout(Duration::from_secs(5), conn.read(&mut buf)).await {
                        Ok(Ok(n)) => n,
                        _ => return,
                    };
                let request = String::from_utf8_lossy(&buf[..n]);
                let path = request.split_whitespace().nth(1).unwrap_or("/");
                let (status, body) = match path {
                    "/metrics" => ("200 OK", handle.render()),
                    "/healthz" | "/readyz" => ("200 OK", "ok\n".to_string()),
                    _ => ("404 Not Found", "not found\n".to_string()),
                };
                let response = format!(
                    "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                    body.len()
                );
                let _ = conn.write_all(response.as_bytes()).await;
                let _ = conn.shutdown().await;
            });
        }
    });
    Ok(addr)
}

// -------------------------------------------------------------------------------------------
// JobService
// -------------------------------------------------------------------------------------------

struct JobApi {
    sched: Arc<Scheduler>,
    cancel: CancellationToken,
}

type EventStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

/// Largest `ExportChunk` payload (well under tonic's 4 MiB message limit).
const EXPORT_CHUNK_BYTES: usize = 1 << 20;

#[tonic::async_trait]
impl JobService for JobApi {
    async fn submit_job(
        &self,
        request: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobResponse>, Status> {
        let r = request.into_inner();
        let resp = self
            .sched
            .submit(SubmitRequest {
                job_toml: r.job_toml,
                base_dir: r.base_dir,
                job_file: r.job_file,
                idempotency_key: Some(r.idempotency_key).filter(|k| !k.is_empty()),
                name: r.name,
                priority: r.priority,
            })
            .await?;
        Ok(Response::new(pb::SubmitJobResponse {
            job_id: resp.job_id.into(),
            created: resp.created,
            warnings: resp.warnings,
        }))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::JobStatus>, Status> {
        let view = self.sched.get_job(&request.into_inner().job_id)?;
        Ok(Response::new(convert::job_status(&view)))
    }

    async fn get_job_report(
        &self,
        request: Request<pb::GetJobReportRequest>,
    ) -> Result<Response<pb::JobReport>, Status> {
        let job_id = request.into_inner().job_id;
        let (mode, report) = self.sched.job_report(&job_id)?;
        Ok(Response::new(pb::JobReport {
            job_id,
            mode,
            report_json: report.to_string(),
        }))
    }

    async fn list_jobs(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let r = request.into_inner();
        let mut states = Vec::new();
        for s in r.states {
            states.push(convert::job_state_from_pb(s).ok_or_else(|| {
                Status::invalid_argument(format!("field `states`: unknown job state {s}"))
            })?);
        }
        let jobs = self.sched.list_jobs(&states, r.limit as usize);
        Ok(Response::new(pb::ListJobsResponse {
            jobs: jobs.iter().map(convert::job_status).collect(),
        }))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::JobStatus>, Status> {
        let r = request.into_inner();
        let view = self.sched.cancel_job(&r.job_id, &r.reason).await?;
        Ok(Response::new(convert::job_status(&view)))
    }

    type WatchJobStream = EventStream;
    type ExportFramesStream =
        Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::ExportChunk, Status>> + Send>>;

    async fn export_frames(
        &self,
        request: Request<pb::ExportFramesRequest>,
    ) -> Result<Response<Self::ExportFramesStream>, Status> {
        let job_id = request.into_inner().job_id;
        let record = self.sched.get_job(&job_id)?.record;
        if record.state != crate::model::JobState::Succeeded {
            return Err(Status::failed_precondition(format!(
                "field `job_id`: job {job_id} is {:?}: only a succeeded job's frames can be exported",
                record.state
            )));
        }
        let (display, fps) = crate::delivered::job_display(&record)
            .map_err(|e| Status::failed_precondition(format!("field `job_id`: {e}")))?;
        let cache_dir = self.sched.policy().cache_dir.clone();
        let keys = record.frame_keys;
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let frames = keys.len() as u32;
            for (index, key) in keys.into_iter().enumerate() {
                let dir = cache_dir.clone();
                // Reading and encoding a frame is CPU and disk work: off the runtime.
                let png = tokio::task::spawn_blocking(move || {
                    let key = key.ok_or_else(|| {
                        Status::data_loss(format!("frame {index}: the job has no key for it"))
                    })?;
                    crate::delivered::frame_png(&dir, &key, &display)
                        .map_err(|e| Status::data_loss(format!("frame {index}: {e}")))
                })
                .await
                .unwrap_or_else(|e| Err(Status::internal(format!("frame {index}: {e}"))));
                let png = match png {
                    Ok(png) => png,
                    Err(status) => {
                        let _ = tx.send(Err(status)).await;
                        return;
                    }
                };
                let chunks: Vec<&[u8]> = png.chunks(EXPORT_CHUNK_BYTES).collect();
                for (c, data) in chunks.iter().enumerate() {
                    let chunk = pb::ExportChunk {
                        frame: index as u32,
                        data: data.to_vec(),
                        frame_end: c + 1 == chunks.len(),
                        frames,
                        fps,
                    };
                    if tx.send(Ok(chunk)).await.is_err() {
                        return; // the client left
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let r = request.into_inner();
        let watch = self.sched.watch(&r.job_id, r.backlog_lines as usize)?;
        let (tx, rx) = mpsc::channel(64);
        let sched = self.sched.clone();
        let cancel = self.cancel.clone();
        let job_id = r.job_id;
        tokio::spawn(async move {
            let mut last = watch.snapshot.sequence;
            let send = |e: &JobEvent| tx.send(Ok(convert::job_event(e)));
            if send(&watch.snapshot).await.is_err() {
                return;
            }
            for e in &watch.backlog {
                if send(e).await.is_err() {
                    return;
                }
            }
            let Some(mut live) = watch.live else {
                return;
            };
            loop {
                let next = tokio::select! {
                    _ = cancel.cancelled() => return,
                    _ = tx.closed() => return,
                    next = live.recv() => next,
                };
                match next {
                    Ok(e) => {
                        // Events already covered by the snapshot.
                        if e.sequence <= last && !matches!(e.kind, JobEventKind::Snapshot(_)) {
                            continue;
                        }
                        last = e.sequence;
                        if send(&e).await.is_err() {
                            return; // the client left
                        }
                    }
                    Err(broadcast::error::RecvError::Lagged(_)) => {
                        if let Some(snapshot) = sched.snapshot_event(&job_id) {
                            last = snapshot.sequence;
                            if send(&snapshot).await.is_err() {
                                return;
                            }
                        }
                    }
                    Err(broadcast::error::RecvError::Closed) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list_workers(
        &self,
        _request: Request<pb::ListWorkersRequest>,
    ) -> Result<Response<pb::ListWorkersResponse>, Status> {
        let workers = self.sched.list_workers();
        Ok(Response::new(pb::ListWorkersResponse {
            workers: workers.iter().map(convert::worker_info).collect(),
        }))
    }
}

// -------------------------------------------------------------------------------------------
// WorkerService
// -------------------------------------------------------------------------------------------

struct WorkerApi {
    sched: Arc<Scheduler>,
    cancel: CancellationToken,
    max_wait: Duration,
    /// The frame cache's id ([`glimpse_common::cache::CACHE_ID_FILE`]).
    cache_id: String,
}

impl WorkerApi {
    /// Every output a worker reports is read back and checked (present, checksum intact)
    /// before its task counts as done, off the async runtime.
    async fn verify_outputs(&self, keys: &[CacheKey]) -> Result<(), String> {
        if keys.is_empty() {
            return Ok(());
        }
        let dir = self.sched.policy().cache_dir.clone();
        let keys = keys.to_vec();
        tokio::task::spawn_blocking(move || {
            let cache = glimpse_common::cache::FrameCache::open(&dir).map_err(|e| e.to_string())?;
            for key in &keys {
                cache.verify(key)?;
            }
            Ok(())
        })
        .await
        .map_err(|e| format!("verification failed to run: {e}"))?
    }

    /// A worker must see the coordinator's frame cache: frames it writes elsewhere would be
    /// lost to the job.
    fn check_cache_id(&self, r: &pb::RegisterRequest) -> Result<(), Status> {
        if r.cache_id == self.cache_id {
            return Ok(());
        }
        let coordinator_cache = self.sched.policy().cache_dir.display().to_string();
        let seen = if r.cache_id.is_empty() {
            format!("has no `{}` file", glimpse_common::cache::CACHE_ID_FILE)
        } else {
            format!("holds cache id {}", r.cache_id)
        };
        Err(Status::failed_precondition(format!(
            "field `cache_id`: the worker's cache {:?} {seen}, but the coordinator's cache \
             ({coordinator_cache:?}) has id {}: the worker does not see the shared frame cache; \
             mount it and point --cache at it",
            r.cache_dir, self.cache_id
        )))
    }
}

#[tonic::async_trait]
impl WorkerService for WorkerApi {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        let address = request
            .remote_addr()
            .map(|a| a.ip().to_string())
            .unwrap_or_default();
        let r = request.into_inner();
        self.check_cache_id(&r)?;
        let mut capabilities = Vec::new();
        for k in r.capabilities {
            capabilities.push(convert::task_kind_from_pb(k).ok_or_else(|| {
                Status::invalid_argument(format!("field `capabilities`: unknown task kind {k}"))
            })?);
        }
        let held_leases = r
            .held_leases
            .into_iter()
            .map(|l| convert::lease_ref_from_pb(Some(l)))
            .collect::<Result<Vec<_>, _>>()?;
        let resp = self
            .sched
            .register(RegisterRequest {
                hostname: r.hostname,
                address,
                threads: r.threads,
                capabilities,
                previous_worker_id: convert::from_wire(r.previous_worker_id),
                held_leases,
            })
            .await?;
        let policy = self.sched.policy();
        Ok(Response::new(pb::RegisterResponse {
            worker_id: resp.worker_id.into(),
            epoch: resp.epoch,
            heartbeat_interval_ms: policy.heartbeat_interval.as_millis() as u32,
            lease_ttl_ms: policy.lease_ttl.as_millis() as u32,
        }))
    }

    async fn lease_task(
        &self,
        request: Request<pb::LeaseTaskRequest>,
    ) -> Result<Response<pb::LeaseTaskResponse>, Status> {
        let r = request.into_inner();
        let wait = Duration::from_millis(r.wait_ms as u64).min(self.max_wait);
        let leased = tokio::select! {
            _ = self.cancel.cancelled() => None,
            leased = self.sched.lease(&r.worker_id, r.epoch, wait, r.cache_free_bytes) => leased?,
        };
        Ok(Response::new(pb::LeaseTaskResponse {
            task: leased.map(convert::task_to_pb),
        }))
    }

    async fn heartbeat(
        &self,
        request: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let r = request.into_inner();
        let leases = r
            .leases
            .into_iter()
            .map(|l| convert::lease_ref_from_pb(Some(l)))
            .collect::<Result<Vec<_>, _>>()?;
        let (cancelled, reregister) =
            self.sched
                .heartbeat(&r.worker_id, r.epoch, &leases, r.cache_free_bytes);
        Ok(Response::new(pb::HeartbeatResponse {
            cancelled: cancelled.iter().map(convert::lease_ref_to_pb).collect(),
            reregister,
        }))
    }

    async fn complete_task(
        &self,
        request: Request<pb::CompleteTaskRequest>,
    ) -> Result<Response<pb::CompleteTaskResponse>, Status> {
        let r = request.into_inner();
        let metrics = r.metrics.unwrap_or_default();
        let lease = convert::lease_ref_from_pb(r.lease.clone())?;
        let verified = match convert::cache_keys(&r.output_keys) {
            Ok(keys) => self.verify_outputs(&keys).await.map(|()| keys),
            Err(why) => Err(why),
        };
        let output_keys = match verified {
            Ok(keys) => keys,
            Err(why) => {
                // The task runs again (elsewhere if it can); the damaged entry is quarantined.
                self.sched
                    .fail(FailRequest {
                        worker_id: r.worker_id.into(),
                        epoch: r.epoch,
                        lease,
                        error: format!("its output does not verify: {why}"),
                        worker_fault: true,
                        permanent: false,
                    })
                    .await?;
                return Ok(Response::new(pb::CompleteTaskResponse { accepted: false }));
            }
        };
        let accepted = self
            .sched
            .complete(CompleteRequest {
                worker_id: r.worker_id.into(),
                epoch: r.epoch,
                lease,
                output_keys,
                result_json: r.result_json,
                cpu_seconds: metrics.cpu_seconds,
                wall_seconds: metrics.wall_seconds,
            })
            .await?;
        Ok(Response::new(pb::CompleteTaskResponse { accepted }))
    }

    async fn fail_task(
        &self,
        request: Request<pb::FailTaskRequest>,
    ) -> Result<Response<pb::FailTaskResponse>, Status> {
        let r = request.into_inner();
        self.sched
            .fail(FailRequest {
                worker_id: r.worker_id.into(),
                epoch: r.epoch,
                lease: convert::lease_ref_from_pb(r.lease)?,
                error: r.error,
                worker_fault: r.worker_fault,
                permanent: r.permanent,
            })
            .await?;
        Ok(Response::new(pb::FailTaskResponse {}))
    }

    async fn release_task(
        &self,
        request: Request<pb::ReleaseTaskRequest>,
    ) -> Result<Response<pb::ReleaseTaskResponse>, Status> {
        let r = request.into_inner();
        let lease = convert::lease_ref_from_pb(r.lease)?;
        self.sched.release(&r.worker_id, r.epoch, &lease).await?;
        Ok(Response::new(pb::ReleaseTaskResponse {}))
    }

    async fn report_log(
        &self,
        request: Request<pb::ReportLogRequest>,
    ) -> Result<Response<pb::ReportLogResponse>, Status> {
        let r = request.into_inner();
        let lease = convert::lease_ref_from_pb(r.lease)?;
        let lines = r.lines.into_iter().map(convert::log_line_from_pb).collect();
        self.sched.report_log(&r.worker_id, r.epoch, &lease, lines);
        Ok(Response::new(pb::ReportLogResponse {}))
    }
}
