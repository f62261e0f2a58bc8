//! The worker's conversation with the coordinator: register (again after a coordinator
//! restart or when told, passing the previous id and the leases still held), long-poll for a
//! lease, heartbeat on a timer (renewing held leases, abandoning those the answer cancels),
//! run the task on the executor, and report it — a completion is retried with backoff until
//! the coordinator answers; `accepted = false` means the lease is gone and the result is
//! dropped.
//!
//! Shutdown: the first SIGTERM/SIGINT stops leasing and lets the current task finish (it is
//! released instead if the drain timeout passes or a second signal comes); then exit 0. The
//! stop grace bounds the whole stop, as Kubernetes' termination grace period does: when it
//! runs out the process exits even if a report is still unacknowledged (the coordinator may
//! be gone; the outputs stay in the content-addressed cache, so the task's rerun finds them).
//! With `exit_with_stdin`, the end of standard input (the parent that holds the pipe died)
//! stops the worker at once.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use glimpse_proto::pb;
use glimpse_proto::pb::worker_service_client::WorkerServiceClient;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tonic::codegen::InterceptedService;
use tonic::transport::Channel;

use super::execute::{Executor, Outcome};
use glimpse_common::rpc::{AttachToken, Secret};

type Client = WorkerServiceClient<InterceptedService<Channel, AttachToken>>;

/// How long a completion is retried before it is given up (the coordinator will have
/// requeued the task long before).
const COMPLETION_RETRY_LIMIT: Duration = Duration::from_secs(600);
const RPC_TIMEOUT: Duration = Duration::from_secs(10);

/// What the daemon needs to run.
#[derive(Clone, Debug)]
pub(crate) struct WorkerConfig {
    pub(crate) coordinator: String,
    pub(super) cache_dir: PathBuf,
    pub(crate) threads: usize,
    pub(super) token: Option<Secret>,
    pub(super) tls: glimpse_common::rpc::ClientTls,
    pub(super) hostname: String,
    /// Long-poll wait of one LeaseTask call.
    pub(super) lease_wait: Duration,
    /// Do not lease while the cache has less free space than this.
    pub(super) min_free_bytes: u64,
    /// After SIGTERM, how long the current task may run before it is released.
    pub(super) drain_timeout: Duration,
    /// After SIGTERM, how long until the process exits whatever it is waiting for.
    pub(super) stop_grace: Duration,
    /// Stop at once when standard input reaches end of file (the parent died).
    pub(super) exit_with_stdin: bool,
    /// Fault injection (chaos tests): sleep this long before each traced band of rows.
    pub(super) band_delay: Duration,
}

/// Why the daemon stopped.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Exit {
    /// Asked to stop; the current lease was finished or released.
    Graceful,
    /// The coordinator refused our credentials.
    Unauthenticated(String),
    /// The coordinator refused to register us for a reason a retry cannot fix.
    Refused(String),
}

/// After the parent died, how long the worker waits for its kernel to stop before it exits.
const PARENT_GONE_GRACE: Duration = Duration::from_secs(1);

struct Session {
    worker_id: String,
    epoch: u64,
    heartbeat: Duration,
}

struct Held {
    lease: pb::LeaseRef,
    /// Raised to stop the running kernel (revocation or hard stop).
    cancel: Arc<AtomicBool>,
    /// The coordinator told us to abandon this lease: report nothing.
    revoked: Arc<AtomicBool>,
}

struct Daemon {
    client: Client,
    config: WorkerConfig,
    executor: Arc<Executor>,
    session: Mutex<Option<Session>>,
    stale: AtomicBool,
    register_lock: tokio::sync::Mutex<()>,
    held: Mutex<HashMap<String, Held>>,
    /// Stop leasing.
    shutdown: CancellationToken,
    /// Stop running work (drain timeout, second signal, fatal error).
    hard_stop: CancellationToken,
    fatal: Mutex<Option<Exit>>,
}

enum RpcClass {
    Retry,
    Stale,
    Fatal,
    Drop,
}

fn classify(status: &tonic::Status) -> RpcClass {
    match status.code() {
        Code::Unauthenticated | Code::PermissionDenied => RpcClass::Fatal,
        Code::FailedPrecondition | Code::NotFound | Code::Aborted => RpcClass::Stale,
        Code::InvalidArgument | Code::OutOfRange | Code::Unimplemented => RpcClass::Drop,
        _ => RpcClass::Retry,
    }
}

fn with_timeout<T>(message: T, timeout: Duration) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    request.set_timeout(timeout);
    request
}

/// Run the worker until a signal stops it (or the coordinator refuses our credentials).
pub(crate) async fn run(config: WorkerConfig) -> anyhow::Result<Exit> {
    let channel = glimpse_common::rpc::channel(&config.coordinator, &config.tls)?;
    let auth = AttachToken::new(config.token.as_ref())?;
    let client = WorkerServiceClient::with_interceptor(channel, auth);
    let executor = Arc::new(Executor::new(
        config.threads,
        &config.cache_dir,
        config.band_delay,
    )?);
    tracing::info!(
        coordinator = %config.coordinator,
        cache = %config.cache_dir.display(),
        threads = executor.threads(),
        "worker starting"
    );
    let daemon = Arc::new(Daemon {
        client,
        config,
        executor,
        session: Mutex::new(None),
        stale: AtomicBool::new(true),
        register_lock: tokio::sync::Mutex::new(()),
        held: Mutex::new(HashMap::new()),
        shutdown: CancellationToken::new(),
        hard_stop: CancellationToken::new(),
        fatal: Mutex::new(None),
    });
    spawn_signal_handler(daemon.clone())?;
    let heartbeat = tokio::spawn(daemon.clone().heartbeat_loop());
    daemon.clone().lease_loop().await;
    // Nothing is held any more: heartbeats (and any registration they retry) can stop.
    heartbeat.abort();
    let _ = heartbeat.await;
    let fatal = daemon.fatal.lock().expect("fatal lock").take();
    Ok(match fatal {
        Some(exit) => exit,
        None => {
            tracing::info!("worker stopped");
            Exit::Graceful
        }
    })
}

/// A token cancelled when standard input reaches end of file or fails.
fn watch_stdin() -> CancellationToken {
    let gone = CancellationToken::new();
    let token = gone.clone();
    std::thread::Builder::new()
        .name("glimpse-worker-stdin".into())
        .spawn(move || {
            use std::io::Read;
            let mut buf = [0u8; 256];
            let mut stdin = std::io::stdin().lock();
            while let Ok(n) = stdin.read(&mut buf) {
                if n == 0 {
                    break;
                }
            }
            token.cancel();
        })
        .expect("spawn the stdin watcher");
    gone
}

/// Exit the process after `after`, if it is still running then.
fn exit_after(after: Duration, why: &'static str) {
    tokio::spawn(async move {
        tokio::time::sleep(after).await;
        tracing::error!(
            after_s = after.as_secs_f64(),
            "{why}: exiting with reports unacknowledged; finished outputs stay in the cache"
        );
        std::process::exit(i32::from(super::EXIT_STOP_GRACE));
    });
}

fn spawn_signal_handler(daemon: Arc<Daemon>) -> anyhow::Result<()> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    let parent_gone = if daemon.config.exit_with_stdin {
        watch_stdin()
    } else {
        CancellationToken::new()
    };
    let stop_now = |daemon: &Daemon| {
        tracing::warn!("standard input closed (the parent process is gone): stopping now");
        daemon.shutdown.cancel();
        daemon.hard_stop.cancel();
        exit_after(PARENT_GONE_GRACE, "parent gone");
    };
    tokio::spawn(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
            _ = parent_gone.cancelled() => return stop_now(&daemon),
        }
        tracing::info!(
            drain_timeout_s = daemon.config.drain_timeout.as_secs_f64(),
            stop_grace_s = daemon.config.stop_grace.as_secs_f64(),
            "stop requested: no more leases; finishing the current task"
        );
        daemon.shutdown.cancel();
        exit_after(daemon.config.stop_grace, "stop grace passed");
        let timeout = daemon.config.drain_timeout;
        tokio::select! {
            _ = term.recv() => tracing::warn!("second stop signal: releasing the current task"),
            _ = int.recv() => tracing::warn!("second stop signal: releasing the current task"),
            _ = tokio::time::sleep(timeout) => tracing::warn!("drain timeout: releasing the current task"),
            _ = parent_gone.cancelled() => return stop_now(&daemon),
        }
        daemon.hard_stop.cancel();
    });
    Ok(())
}

impl Daemon {
    fn current(&self) -> Option<(String, u64)> {
        self.session
            .lock()
            .expect("session lock")
            .as_ref()
            .map(|s| (s.worker_id.clone(), s.epoch))
    }

    fn heartbeat_interval(&self) -> Duration {
        self.session
            .lock()
            .expect("session lock")
            .as_ref()
            .map(|s| s.heartbeat)
            .unwrap_or(Duration::from_secs(1))
    }

    fn mark_stale(&self) {
        self.stale.store(true, Ordering::SeqCst);
    }

    fn set_fatal(&self, what: &str, status: &tonic::Status) {
        let message = format!(
            "{what}: coordinator refused our credentials: {}",
            status.message()
        );
        tracing::error!(code = ?status.code(), "{message}");
        self.stop_with(Exit::Unauthenticated(message));
    }

    fn stop_with(&self, exit: Exit) {
        self.fatal.lock().expect("fatal lock").get_or_insert(exit);
        self.shutdown.cancel();
        self.hard_stop.cancel();
    }

    fn held_leases(&self) -> Vec<pb::LeaseRef> {
        self.held
            .lock()
            .expect("held lock")
            .values()
            .map(|h| h.lease.clone())
            .collect()
    }

    /// A current session: registers (again) when there is none or it went stale. `None` when
    /// the worker is stopping hard before it could register.
    async fn ensure_session(&self) -> Option<(String, u64)> {
        let mut delays = retry_delays();
        let mut failures = 0u32;
        loop {
            if !self.stale.load(Ordering::SeqCst)
                && let Some(s) = self.current()
            {
                return Some(s);
            }
            let _guard = self.register_lock.lock().await;
            if !self.stale.load(Ordering::SeqCst)
                && let Some(s) = self.current()
            {
                return Some(s);
            }
            if self.hard_stop.is_cancelled() {
                return None;
            }
            let previous = self.current().map(|(id, _)| id).unwrap_or_default();
            let request = pb::RegisterRequest {
                hostname: self.config.hostname.clone(),
                threads: self.executor.threads() as u32,
                // The kinds `Executor::run` dispatches (walkthrough evaluation is an AQM task,
                // assembly and antialiasing are composite tasks; dynamic mode: photon batches,
                // segmentation as reconstruct, noise tests as AQM, frames as ray trace).
                capabilities: vec![
                    pb::TaskKind::RayTrace as i32,
                    pb::TaskKind::Aqm as i32,
                    pb::TaskKind::Composite as i32,
                    pb::TaskKind::Photon as i32,
                    pb::TaskKind::Reconstruct as i32,
                    pb::TaskKind::Noop as i32,
                ],
                cache_dir: self.config.cache_dir.display().to_string(),
                // Read at every registration: the coordinator may have created it meanwhile.
                cache_id: match glimpse_common::cache::read_cache_id(&self.config.cache_dir) {
                    Ok(id) => id.unwrap_or_default(),
                    Err(err) => {
                        tracing::warn!(error = %err, "cannot read the cache id");
                        String::new()
                    }
                },
                version: env!("CARGO_PKG_VERSION").to_string(),
                previous_worker_id: previous.clone(),
                held_leases: self.held_leases(),
            };
            match self
                .client
                .clone()
                .register(with_timeout(request, RPC_TIMEOUT))
                .await
            {
                Ok(response) => {
                    let r = response.into_inner();
                    tracing::info!(
                        worker_id = %r.worker_id,
                        epoch = r.epoch,
                        previous = %previous,
                        heartbeat_ms = r.heartbeat_interval_ms,
                        lease_ttl_ms = r.lease_ttl_ms,
                        "registered"
                    );
                    let heartbeat = match r.heartbeat_interval_ms {
                        0 => Duration::from_secs(2),
                        ms => Duration::from_millis(ms as u64),
                    };
                    *self.session.lock().expect("session lock") = Some(Session {
                        worker_id: r.worker_id.clone(),
                        epoch: r.epoch,
                        heartbeat,
                    });
                    self.stale.store(false, Ordering::SeqCst);
                    return Some((r.worker_id, r.epoch));
                }
                Err(status) => {
                    if let RpcClass::Fatal = classify(&status) {
                        self.set_fatal("register", &status);
                        return None;
                    }
                    if status.code() == Code::FailedPrecondition {
                        // Registration has no session to be stale: the coordinator refuses
                        // this worker as it is set up (its cache), and a retry cannot help.
                        let message = format!("register refused: {}", status.message());
                        tracing::error!("{message}");
                        self.stop_with(Exit::Refused(message));
                        return None;
                    }
                    failures += 1;
                    if failures == 1 || failures.is_power_of_two() {
                        tracing::warn!(code = ?status.code(), error = %status.message(), failures, "register failed; retrying");
                    }
                }
            }
            drop(_guard);
            tokio::select! {
                _ = tokio::time::sleep(next_delay(&mut delays)) => {}
                _ = self.hard_stop.cancelled() => return None,
            }
        }
    }

    async fn heartbeat_loop(self: Arc<Self>) {
        let mut failures = 0u32;
        loop {
            tokio::time::sleep(self.heartbeat_interval()).await;
            let Some((worker_id, epoch)) = self.ensure_session().await else {
                continue;
            };
            let request = pb::HeartbeatRequest {
                worker_id,
                epoch,
                leases: self.held_leases(),
                cache_free_bytes: self.executor.cache_free_bytes(),
            };
            match self
                .client
                .clone()
                .heartbeat(with_timeout(request, RPC_TIMEOUT))
                .await
            {
                Ok(response) => {
                    failures = 0;
                    let r = response.into_inner();
                    for lease in &r.cancelled {
                        self.revoke(lease);
                    }
                    if r.reregister {
                        tracing::info!("coordinator asks us to register again");
                        self.mark_stale();
                        self.ensure_session().await;
                    }
                }
                Err(status) => match classify(&status) {
                    RpcClass::Fatal => self.set_fatal("heartbeat", &status),
                    RpcClass::Stale => {
                        self.mark_stale();
                        self.ensure_session().await;
                    }
                    _ => {
                        failures += 1;
                        if failures == 1 || failures.is_power_of_two() {
                            tracing::warn!(code = ?status.code(), error = %status.message(), failures, "heartbeat failed");
                        }
                    }
                },
            }
        }
    }

    fn revoke(&self, lease: &pb::LeaseRef) {
        let held = self.held.lock().expect("held lock");
        if let Some(h) = held.get(&lease.lease_id) {
            tracing::info!(task = %lease.task_id, lease = %lease.lease_id, "lease cancelled by the coordinator: abandoning the task");
            h.revoked.store(true, Ordering::SeqCst);
            h.cancel.store(true, Ordering::SeqCst);
        }
    }

    async fn lease_loop(self: Arc<Self>) {
        let mut failures = 0u32;
        let mut delays = retry_delays();
        let mut low_space_logged = false;
        while !self.shutdown.is_cancelled() {
            let session = tokio::select! {
                s = self.ensure_session() => s,
                _ = self.shutdown.cancelled() => return,
            };
            let Some((worker_id, epoch)) = session else {
                return;
            };
            let free = self.executor.cache_free_bytes();
            if free < self.config.min_free_bytes {
                if !low_space_logged {
                    tracing::warn!(
                        free_bytes = free,
                        min_free_bytes = self.config.min_free_bytes,
                        "cache nearly full: not leasing until space is freed"
                    );
                    low_space_logged = true;
                }
                // Heartbeats keep reporting the free space meanwhile.
                tokio::select! {
                    _ = tokio::time::sleep(self.heartbeat_interval()) => {}
                    _ = self.shutdown.cancelled() => return,
                }
                continue;
            }
            if low_space_logged {
                tracing::info!(free_bytes = free, "cache has space again: leasing");
                low_space_logged = false;
            }
            let wait = self.config.lease_wait;
            let request = pb::LeaseTaskRequest {
                worker_id,
                epoch,
                wait_ms: wait.as_millis() as u32,
                cache_free_bytes: free,
            };
            let mut client = self.client.clone();
            let call = client.lease_task(with_timeout(request, wait + RPC_TIMEOUT));
            tokio::pin!(call);
            let result = tokio::select! {
                r = &mut call => r,
                _ = self.shutdown.cancelled() => {
                    // The coordinator may be handing us a task right now: take it and give it back.
                    if let Ok(Ok(response)) = tokio::time::timeout(wait + Duration::from_secs(2), call).await
                        && let Some(task) = response.into_inner().task
                    {
                        self.release(&task).await;
                    }
                    return;
                }
            };
            match result {
                Ok(response) => {
                    failures = 0;
                    delays = retry_delays();
                    if let Some(task) = response.into_inner().task {
                        self.run_task(task).await;
                    }
                }
                Err(status) => {
                    match classify(&status) {
                        RpcClass::Fatal => {
                            self.set_fatal("lease", &status);
                            return;
                        }
                        RpcClass::Stale => self.mark_stale(),
                        _ => {}
                    }
                    failures += 1;
                    if failures == 1 || failures.is_power_of_two() {
                        tracing::warn!(code = ?status.code(), error = %status.message(), failures, "lease request failed");
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(next_delay(&mut delays)) => {}
                        _ = self.shutdown.cancelled() => return,
                    }
                }
            }
        }
    }

    fn lease_of(task: &pb::Task) -> pb::LeaseRef {
        pb::LeaseRef {
            lease_id: task.lease_id.clone(),
            task_id: task.task_id.clone(),
            attempt: task.attempt,
        }
    }

    async fn run_task(&self, task: pb::Task) {
        let lease = Self::lease_of(&task);
        let cancel = Arc::new(AtomicBool::new(false));
        let revoked = Arc::new(AtomicBool::new(false));
        self.held.lock().expect("held lock").insert(
            lease.lease_id.clone(),
            Held {
                lease: lease.clone(),
                cancel: cancel.clone(),
                revoked: revoked.clone(),
            },
        );
        let kind = pb::TaskKind::try_from(task.kind)
            .map(|k| k.as_str_name())
            .unwrap_or("UNKNOWN");
        tracing::info!(job = %task.job_id, task = %task.task_id, attempt = task.attempt, kind, "task leased");
        let task = Arc::new(task);
        let mut handle = {
            let executor = self.executor.clone();
            let task = task.clone();
            let cancel = cancel.clone();
            tokio::task::spawn_blocking(move || executor.run(&task, &cancel))
        };
        let joined = tokio::select! {
            r = &mut handle => r,
            _ = self.hard_stop.cancelled() => {
                cancel.store(true, Ordering::SeqCst);
                handle.await
            }
        };
        let outcome = joined.unwrap_or_else(|e| Outcome::Failed {
            error: super::kernels::KernelError::task(format!("task thread failed: {e}")),
            metrics: pb::TaskMetrics::default(),
        });
        if revoked.load(Ordering::SeqCst) {
            tracing::info!(task = %task.task_id, "lease revoked: result dropped");
        } else {
            match outcome {
                Outcome::Done {
                    output_keys,
                    result_json,
                    metrics,
                } => {
                    tracing::info!(
                        task = %task.task_id,
                        cpu_s = metrics.cpu_seconds,
                        wall_s = metrics.wall_seconds,
                        "task done; outputs in the cache"
                    );
                    self.complete(&lease, &revoked, output_keys, result_json, metrics)
                        .await;
                }
                Outcome::Failed { error, metrics } => {
                    tracing::warn!(
                        task = %task.task_id,
                        worker_fault = error.worker_fault,
                        permanent = error.permanent,
                        error = %error,
                        "task failed"
                    );
                    let _ = metrics;
                    self.fail(&lease, &revoked, &error).await;
                }
                Outcome::Cancelled => self.release(&task).await,
            }
        }
        self.held.lock().expect("held lock").remove(&lease.lease_id);
    }

    /// Send a report until the coordinator answers it. `send` returns `Ok(())` when
    /// answered (whatever the answer).
    async fn until_answered<F, Fut>(&self, what: &str, revoked: &AtomicBool, mut send: F)
    where
        F: FnMut(String, u64) -> Fut,
        Fut: std::future::Future<Output = Result<(), tonic::Status>>,
    {
        let start = Instant::now();
        let mut delays = retry_delays();
        let mut stale_answers = 0u32;
        let mut failures = 0u32;
        loop {
            if revoked.load(Ordering::SeqCst) {
                tracing::info!("{what}: lease revoked meanwhile; dropped");
                return;
            }
            let Some((worker_id, epoch)) = self.ensure_session().await else {
                tracing::warn!("{what}: stopping before the coordinator answered");
                return;
            };
            let status = match send(worker_id, epoch).await {
                Ok(()) => return,
                Err(status) => status,
            };
            match classify(&status) {
                RpcClass::Fatal => {
                    self.set_fatal(what, &status);
                    return;
                }
                RpcClass::Drop => {
                    tracing::error!(code = ?status.code(), error = %status.message(), "{what} refused; dropped");
                    return;
                }
                RpcClass::Stale => {
                    stale_answers += 1;
                    if stale_answers > 3 {
                        tracing::warn!(error = %status.message(), "{what}: lease unknown to the coordinator; dropped");
                        return;
                    }
                    self.mark_stale();
                }
                RpcClass::Retry => {}
            }
            failures += 1;
            if failures == 1 || failures.is_power_of_two() {
                tracing::warn!(code = ?status.code(), error = %status.message(), failures, "{what} not acknowledged; retrying");
            }
            let give_up = start.elapsed() > COMPLETION_RETRY_LIMIT
                || (self.hard_stop.is_cancelled() && failures >= 5);
            if give_up {
                tracing::error!("{what}: giving up after {failures} attempts");
                return;
            }
            tokio::time::sleep(next_delay(&mut delays)).await;
        }
    }

    async fn complete(
        &self,
        lease: &pb::LeaseRef,
        revoked: &AtomicBool,
        output_keys: Vec<String>,
        result_json: String,
        metrics: pb::TaskMetrics,
    ) {
        let task_id = lease.task_id.clone();
        self.until_answered("completion", revoked, |worker_id, epoch| {
            let request = pb::CompleteTaskRequest {
                worker_id,
                epoch,
                lease: Some(lease.clone()),
                output_keys: output_keys.clone(),
                result_json: result_json.clone(),
                metrics: Some(metrics),
            };
            let mut client = self.client.clone();
            let task_id = task_id.clone();
            let attempt = lease.attempt;
            async move {
                let response = client
                    .complete_task(with_timeout(request, RPC_TIMEOUT))
                    .await?;
                if response.into_inner().accepted {
                    tracing::info!(task = %task_id, attempt, "completion acknowledged");
                } else {
                    tracing::warn!(task = %task_id, attempt, "completion rejected: the lease is no longer ours; result dropped");
                }
                Ok(())
            }
        })
        .await;
    }

    async fn fail(
        &self,
        lease: &pb::LeaseRef,
        revoked: &AtomicBool,
        error: &super::kernels::KernelError,
    ) {
        self.until_answered("failure report", revoked, |worker_id, epoch| {
            let request = pb::FailTaskRequest {
                worker_id,
                epoch,
                lease: Some(lease.clone()),
                error: error.message.clone(),
                worker_fault: error.worker_fault,
                permanent: error.permanent,
            };
            let mut client = self.client.clone();
            async move {
                client.fail_task(with_timeout(request, RPC_TIMEOUT)).await?;
                Ok(())
            }
        })
        .await;
    }

    /// Give a lease back without penalty (we are stopping). Best effort: if it is lost, the
    /// lease expires after its TTL.
    async fn release(&self, task: &pb::Task) {
        let Some((worker_id, epoch)) = self.current() else {
            return;
        };
        let request = pb::ReleaseTaskRequest {
            worker_id,
            epoch,
            lease: Some(Self::lease_of(task)),
        };
        match self
            .client
            .clone()
            .release_task(with_timeout(request, RPC_TIMEOUT))
            .await
        {
            Ok(_) => tracing::info!(task = %task.task_id, "lease released"),
            Err(status) => {
                tracing::warn!(task = %task.task_id, code = ?status.code(), error = %status.message(), "release failed; the lease will expire")
            }
        }
    }
}

/// The daemon's one retry policy for calls the coordinator did not answer: exponential from
/// 100 ms, capped at 3 s, each delay with jitter (up to its own length again), so a farm's
/// workers do not retry in step after a coordinator restart; endless (callers decide when to
/// give up).
fn retry_delays() -> backon::ExponentialBackoff {
    use backon::BackoffBuilder;
    backon::ExponentialBuilder::new()
        .with_min_delay(Duration::from_millis(100))
        .with_max_delay(RETRY_CAP)
        .with_jitter()
        .without_max_times()
        .build()
}

/// The longest wait between two attempts of [`retry_delays`] before jitter.
const RETRY_CAP: Duration = Duration::from_secs(3);

/// The next delay of `delays` (endless, so never exhausted; the cap if it were).
fn next_delay(delays: &mut backon::ExponentialBackoff) -> Duration {
    delays.next().unwrap_or(RETRY_CAP)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_delays_grow_to_the_cap_with_jitter_and_never_end() {
        let delays: Vec<Duration> = retry_delays().take(40).collect();
        assert_eq!(delays.len(), 40, "the policy gave up");
        // Each delay is its step (100 ms doubling to the cap) plus jitter below the step.
        for (k, d) in delays.iter().enumerate() {
            let step = Duration::from_millis(100)
                .saturating_mul(1 << k.min(20))
                .min(RETRY_CAP);
            assert!(
                *d >= step && *d <= step * 2,
                "delay {k}: {d:?} for a step of {step:?}"
            );
        }
        // Jittered: two workers' sequences are not in step.
        let other: Vec<Duration> = retry_delays().take(40).collect();
        assert_ne!(delays, other);
    }
}
