//! Helpers for the end-to-end tests: build and locate the `glimpse` and `glimpse-worker`
//! binaries, start coordinators (`glimpse serve`) and workers as real processes on
//! 127.0.0.1, send them signals (`kill -9`, SIGSTOP/SIGCONT, SIGTERM), talk to the job API,
//! and write a tiny generated scene + job file into a temporary directory.
//!
//! Every wait here is bounded in time; every process is killed when its handle drops.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use glimpse_common::rpc::{AttachToken, Secret};
use glimpse_proto::pb;
use glimpse_proto::pb::job_service_client::JobServiceClient;
use tonic::codegen::InterceptedService;
use tonic::transport::Channel;

/// The built binaries the tests run.
pub struct Binaries {
    pub glimpse: PathBuf,
    pub worker: PathBuf,
}

/// `target/<profile>/`: the test executable lives in `target/<profile>/deps/`.
pub fn target_profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let deps = exe.parent().expect("deps dir");
    if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().expect("profile dir").to_path_buf()
    } else {
        deps.to_path_buf()
    }
}

/// Newest modification time of the sources the binaries are built from.
fn newest_source(root: &Path) -> std::time::SystemTime {
    fn walk(dir: &Path, newest: &mut std::time::SystemTime) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(&path, newest);
            } else if let Ok(m) = entry.metadata().and_then(|m| m.modified()) {
                *newest = (*newest).max(m);
            }
        }
    }
    let mut newest = std::time::UNIX_EPOCH;
    for dir in [
        "proto",
        "common/src",
        "worker/src",
        "coordinator/src",
        "coordinator/cli/src",
    ] {
        walk(&root.join(dir), &mut newest);
    }
    for file in [
        "Cargo.toml",
        "Cargo.lock",
        "proto/Cargo.toml",
        "common/Cargo.toml",
        "worker/Cargo.toml",
        "coordinator/Cargo.toml",
        "coordinator/cli/Cargo.toml",
    ] {
        if let Ok(m) = std::fs::metadata(root.join(file)).and_then(|m| m.modified()) {
            newest = newest.max(m);
        }
    }
    newest
}

/// `glimpse` and `glimpse-worker` from the tests' own target directory and profile, built
/// first (once per test process) when missing or older than their sources.
///
/// The build selects the same packages as `cargo test -p glimpse-tests` (which depends on
/// both crates), so both builds resolve the same dependency features and do not rebuild each
/// other's artifacts.
pub fn binaries() -> &'static Binaries {
    static BINARIES: OnceLock<Binaries> = OnceLock::new();
    BINARIES.get_or_init(|| {
        let dir = target_profile_dir();
        let b = Binaries {
            glimpse: dir.join("glimpse"),
            worker: dir.join("glimpse-worker"),
        };
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let built = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        let sources = newest_source(&root);
        let fresh = [&b.glimpse, &b.worker]
            .iter()
            .all(|p| built(p).is_some_and(|t| t >= sources));
        if !fresh {
            let profile = dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "debug".into());
            let target_dir = dir.parent().expect("target dir").to_path_buf();
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
            let mut cmd = Command::new(cargo);
            cmd.current_dir(&root)
                .args([
                    "build",
                    "--quiet",
                    "-p",
                    "glimpse-tests",
                    "-p",
                    "glimpse-cli",
                ])
                .args([
                    "-p",
                    "glimpse-worker",
                    "--bin",
                    "glimpse",
                    "--bin",
                    "glimpse-worker",
                ])
                .env("CARGO_TARGET_DIR", &target_dir);
            match profile.as_str() {
                "debug" => {}
                "release" => {
                    cmd.arg("--release");
                }
                other => {
                    cmd.args(["--profile", other]);
                }
            }
            let status = cmd.status().expect("running cargo build for the binaries");
            assert!(
                status.success(),
                "cargo build of glimpse and glimpse-worker failed"
            );
        }
        assert!(
            b.glimpse.is_file() && b.worker.is_file(),
            "binaries missing in {}",
            dir.display()
        );
        b
    })
}

/// A free TCP port on 127.0.0.1 (bound and released; the caller binds it next).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// A child process that is killed (SIGKILL) when dropped. Its stderr goes to `log`.
pub struct Process {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

/// Send `sig` to process `pid` (one of ours, or a child of one of ours).
#[allow(unsafe_code)]
pub fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill(2) on a pid we spawned has no memory effects.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

impl Process {
    pub fn spawn(name: &str, mut cmd: Command, log: PathBuf) -> anyhow::Result<Process> {
        let file =
            std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .with_context(|| format!("spawning {name}"))?;
        Ok(Process {
            name: name.to_string(),
            child,
            log,
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// `kill -9`, and reap it.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn sigstop(&self) {
        signal(self.pid(), libc::SIGSTOP);
    }

    pub fn sigcont(&self) {
        signal(self.pid(), libc::SIGCONT);
    }

    pub fn sigterm(&self) {
        signal(self.pid(), libc::SIGTERM);
    }

    /// Wait for exit at most `timeout`; `None` if still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// The stderr log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Wait (bounded) until the log contains `needle`.
    pub fn wait_for_log(&self, needle: &str, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.log_text().contains(needle) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        false
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // A stopped child is continued so that it dies at once.
            signal(self.pid(), libc::SIGCONT);
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// How to start a coordinator.
#[derive(Clone, Debug)]
pub struct CoordinatorOptions {
    pub port: u16,
    pub state: PathBuf,
    pub cache: PathBuf,
    pub submit_token: Option<String>,
    pub worker_token: Option<String>,
    pub lease_ttl_ms: u64,
    pub heartbeat_ms: u64,
    pub extra: Vec<String>,
}

impl CoordinatorOptions {
    /// State and cache inside `dir`, a fresh port, a 3 s lease with 500 ms heartbeats.
    pub fn in_dir(dir: &Path) -> CoordinatorOptions {
        CoordinatorOptions {
            port: free_port(),
            state: dir.join("state.db"),
            cache: dir.join("cache"),
            submit_token: None,
            worker_token: None,
            lease_ttl_ms: 3000,
            heartbeat_ms: 500,
            // The protocol tests submit empty ("noop") jobs.
            extra: vec!["--allow-noop-jobs".into()],
        }
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }
}

/// A `glimpse serve` process.
pub struct Coordinator {
    pub options: CoordinatorOptions,
    pub process: Process,
}

impl Coordinator {
    /// Start and wait (bounded) until it accepts connections.
    pub fn start(
        options: CoordinatorOptions,
        log_dir: &Path,
        name: &str,
    ) -> anyhow::Result<Coordinator> {
        let mut cmd = Command::new(&binaries().glimpse);
        cmd.arg("--log-format")
            .arg("json")
            .arg("serve")
            .arg("--listen")
            .arg(format!("127.0.0.1:{}", options.port))
            .arg("--state")
            .arg(&options.state)
            .arg("--cache")
            .arg(&options.cache)
            .arg("--lease-ttl-ms")
            .arg(options.lease_ttl_ms.to_string())
            .arg("--heartbeat-ms")
            .arg(options.heartbeat_ms.to_string())
            .args(&options.extra)
            .env_remove("GLIMPSE_SUBMIT_TOKEN")
            .env_remove("GLIMPSE_WORKER_TOKEN");
        if let Some(t) = &options.submit_token {
            cmd.env("GLIMPSE_SUBMIT_TOKEN", t);
        }
        if let Some(t) = &options.worker_token {
            cmd.env("GLIMPSE_WORKER_TOKEN", t);
        }
        let mut process = Process::spawn(name, cmd, log_dir.join(format!("{name}.log")))?;
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if std::net::TcpStream::connect(("127.0.0.1", options.port)).is_ok() {
                break;
            }
            if !process.is_running() {
                bail!("coordinator exited at start:\n{}", process.log_text());
            }
            if Instant::now() > deadline {
                bail!(
                    "coordinator did not listen within 30 s:\n{}",
                    process.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        Ok(Coordinator { options, process })
    }

    pub fn url(&self) -> String {
        self.options.url()
    }
}

/// How to start a worker.
#[derive(Clone, Debug)]
pub struct WorkerOptions {
    pub cache: PathBuf,
    pub threads: usize,
    pub token: Option<String>,
    /// Sleep before each band of rows (fault-injection flag), so a task is reliably running.
    pub band_delay_ms: u64,
    pub extra: Vec<String>,
}

impl WorkerOptions {
    pub fn new(cache: &Path) -> WorkerOptions {
        WorkerOptions {
            cache: cache.to_path_buf(),
            threads: 1,
            token: None,
            band_delay_ms: 0,
            extra: Vec::new(),
        }
    }
}

/// Start a `glimpse-worker` process against `url`.
pub fn start_worker(
    url: &str,
    options: &WorkerOptions,
    log_dir: &Path,
    name: &str,
) -> anyhow::Result<Process> {
    let mut cmd = Command::new(&binaries().worker);
    cmd.arg("--coordinator")
        .arg(url)
        .arg("--cache")
        .arg(&options.cache)
        .arg("--threads")
        .arg(options.threads.to_string())
        .arg("--name")
        .arg(name)
        .arg("--lease-wait-ms")
        .arg("500")
        .arg("--log-format")
        .arg("json")
        .arg("--fault-band-delay-ms")
        .arg(options.band_delay_ms.to_string())
        .args(&options.extra)
        .env_remove("GLIMPSE_WORKER_TOKEN");
    if let Some(t) = &options.token {
        cmd.env("GLIMPSE_WORKER_TOKEN", t);
    }
    Process::spawn(name, cmd, log_dir.join(format!("{name}.log")))
}

pub type JobClient = JobServiceClient<InterceptedService<Channel, AttachToken>>;

/// A job-API client (connects lazily).
pub fn job_client(url: &str, token: Option<&str>) -> JobClient {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .expect("url")
        .connect_timeout(Duration::from_secs(5))
        .connect_lazy();
    let token = token.map(Secret::new);
    JobServiceClient::with_interceptor(
        channel,
        AttachToken::new(token.as_ref()).expect("header-safe token"),
    )
}

pub fn submit_request(job_toml: &str, base_dir: &Path, key: &str) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest {
        job_toml: job_toml.to_string(),
        base_dir: base_dir.display().to_string(),
        idempotency_key: key.to_string(),
        name: key.to_string(),
        ..Default::default()
    }
}

pub fn is_terminal(state: i32) -> bool {
    matches!(
        pb::JobState::try_from(state),
        Ok(pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled)
    )
}

/// Poll `GetJob` until `done(status)` or `timeout` (then an error with the last status).
pub async fn wait_job_until(
    client: &mut JobClient,
    job_id: &str,
    timeout: Duration,
    mut done: impl FnMut(&pb::JobStatus) -> bool,
) -> anyhow::Result<pb::JobStatus> {
    let deadline = Instant::now() + timeout;
    let mut last = None;
    while Instant::now() < deadline {
        match client
            .get_job(pb::GetJobRequest {
                job_id: job_id.to_string(),
            })
            .await
        {
            Ok(r) => {
                let s = r.into_inner();
                if done(&s) {
                    return Ok(s);
                }
                last = Some(s);
            }
            Err(status) if status.code() == tonic::Code::Unavailable => {}
            Err(status) => bail!("GetJob {job_id}: {status}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    bail!("job {job_id} did not reach the expected state within {timeout:?}; last: {last:?}")
}

/// Wait until the job ends (any terminal state).
pub async fn wait_job_end(
    client: &mut JobClient,
    job_id: &str,
    timeout: Duration,
) -> anyhow::Result<pb::JobStatus> {
    wait_job_until(client, job_id, timeout, |s| is_terminal(s.state)).await
}

pub async fn workers(client: &mut JobClient) -> anyhow::Result<Vec<pb::WorkerInfo>> {
    Ok(client
        .list_workers(pb::ListWorkersRequest {})
        .await?
        .into_inner()
        .workers)
}

/// Wait (bounded) until `count` workers are alive.
pub async fn wait_workers(
    client: &mut JobClient,
    count: usize,
    timeout: Duration,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(w) = workers(client).await
            && w.iter().filter(|w| w.alive).count() >= count
        {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    bail!("fewer than {count} workers registered within {timeout:?}")
}

/// Wait (bounded) until the worker named `name` runs a task; returns its task id.
pub async fn wait_running(
    client: &mut JobClient,
    name: &str,
    timeout: Duration,
) -> anyhow::Result<String> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(ws) = workers(client).await
            && let Some(w) = ws.iter().find(|w| w.hostname == name && w.alive)
            && let Some(t) = w.running_task_ids.first()
        {
            return Ok(t.clone());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    bail!("worker {name} ran no task within {timeout:?}")
}

// ---------------------------------------------------------------------------------------------
// A tiny generated scene
// ---------------------------------------------------------------------------------------------

/// An OBJ box room (floor, ceiling, three walls) with a block inside and an emissive quad
/// under the ceiling, written in code (no third-party asset).
pub const BOX_OBJ: &str = "\
mtllib box.mtl
v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
v -1 2 -1
v 1 2 -1
v 1 2 1
v -1 2 1
v -0.3 1.98 -0.3
v 0.3 1.98 -0.3
v 0.3 1.98 0.3
v -0.3 1.98 0.3
v -0.4 0 -0.4
v 0.1 0 -0.4
v 0.1 0 0.1
v -0.4 0 0.1
v -0.4 0.6 -0.4
v 0.1 0.6 -0.4
v 0.1 0.6 0.1
v -0.4 0.6 0.1
o room
usemtl white
f 1 4 3 2
f 5 6 7 8
f 1 2 6 5
usemtl red
f 1 5 8 4
usemtl green
f 2 3 7 6
o light
usemtl light
f 9 10 11 12
o block
usemtl white
f 17 20 19 18
f 13 14 18 17
f 14 15 19 18
f 15 16 20 19
f 16 13 17 20
";

pub const BOX_MTL: &str = "\
newmtl white
Kd 0.7 0.7 0.7
newmtl red
Kd 0.7 0.1 0.1
newmtl green
Kd 0.1 0.7 0.1
newmtl light
Kd 0 0 0
Ke 12 12 12
";

/// A `full` job of `frames` frames of `width × height` at `spp` samples per pixel.
pub fn full_job_toml(frames: u32, width: u32, height: u32, spp: u32) -> String {
    format!(
        "scene = \"box.obj\"\nmode = \"full\"\nframes = {frames}\nfps = {frames}\nsize = [{width}, {height}]\nseed = 7\n\
         [camera]\nkeys = [\n  {{ t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 0.9, 0.0], fov_deg = 55 }},\n  \
         {{ t = 1.0, from = [0.6, 1.1, 3.0], at = [0.0, 0.9, 0.0], fov_deg = 55 }},\n]\n\
         [render]\nspp = {spp}\n"
    )
}

/// Write the box scene and a job file into `dir`; returns the job file's path.
pub fn write_box_job(dir: &Path, job_toml: &str) -> PathBuf {
    std::fs::create_dir_all(dir).expect("scene dir");
    std::fs::write(dir.join("box.obj"), BOX_OBJ).expect("write obj");
    std::fs::write(dir.join("box.mtl"), BOX_MTL).expect("write mtl");
    let job = dir.join("job.toml");
    std::fs::write(&job, job_toml).expect("write job");
    job
}

/// The frames a finished job names, read from the cache.
pub fn read_frames(
    cache: &Path,
    status: &pb::JobStatus,
) -> anyhow::Result<Vec<glimpse_common::frame::Frame>> {
    let cache = glimpse_common::cache::FrameCache::open(cache)?;
    status
        .frame_keys
        .iter()
        .map(|k| {
            let key = glimpse_common::cache::CacheKey::parse(k)?;
            cache
                .get_frame(&key)?
                .with_context(|| format!("frame {k} missing from the cache"))
        })
        .collect()
}

/// Bit-for-bit equality of every buffer of two frames.
pub fn frames_identical(
    a: &glimpse_common::frame::Frame,
    b: &glimpse_common::frame::Frame,
) -> bool {
    let bits = |f: &glimpse_common::frame::Frame| -> Vec<u32> {
        f.radiance
            .iter()
            .flat_map(|p| p.iter().map(|c| c.to_bits()))
            .chain(f.depth.iter().map(|d| d.to_bits()))
            .chain(f.object_id.iter().copied())
            .chain(f.material_class.iter().map(|m| *m as u32))
            .collect()
    };
    a.width() == b.width() && a.height() == b.height() && bits(a) == bits(b)
}

/// Path of a frame's file in the cache (for inode/mtime checks).
pub fn frame_path(cache: &Path, key: &str) -> PathBuf {
    let cache = glimpse_common::cache::FrameCache::open(cache).expect("cache");
    cache.path_of(&glimpse_common::cache::CacheKey::parse(key).expect("key"))
}

/// (inode, mtime ns) of a file: changes when the file is replaced or rewritten.
pub fn file_identity(path: &Path) -> (u64, i128) {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).expect("metadata");
    (
        m.ino(),
        m.mtime() as i128 * 1_000_000_000 + m.mtime_nsec() as i128,
    )
}

/// Sum of `tasks_completed` over all workers: equals the task count when no completion was
/// committed twice.
pub async fn total_completed(client: &mut JobClient) -> anyhow::Result<u64> {
    Ok(workers(client)
        .await?
        .iter()
        .map(|w| w.tasks_completed)
        .sum())
}

/// A job run to its end by [`run_job`].
pub struct FinishedJob {
    pub status: pb::JobStatus,
    /// The job's frames from the cache (empty unless it succeeded).
    pub frames: Vec<glimpse_common::frame::Frame>,
    /// The plan's `report.json` section (`GetJobReport`).
    pub report: serde_json::Value,
}

/// Run `job_toml` (relative paths resolve in `job_dir`) on a fresh coordinator in `dir` with
/// `workers` workers, until it ends or `timeout` passes.
pub async fn run_job(
    dir: &Path,
    job_dir: &Path,
    job_toml: &str,
    workers: usize,
    timeout: Duration,
) -> anyhow::Result<FinishedJob> {
    std::fs::create_dir_all(dir)?;
    let options = CoordinatorOptions::in_dir(dir);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator")?;
    let mut procs = Vec::new();
    for i in 0..workers {
        procs.push(start_worker(
            &coordinator.url(),
            &WorkerOptions::new(&options.cache),
            dir,
            &format!("worker-{i}"),
        )?);
    }
    let mut client = job_client(&coordinator.url(), None);
    wait_workers(&mut client, workers, Duration::from_secs(30)).await?;
    let job_id = client
        .submit_job(submit_request(job_toml, job_dir, "run-job"))
        .await?
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, timeout).await?;
    let frames = if status.state == pb::JobState::Succeeded as i32 {
        read_frames(&options.cache, &status)?
    } else {
        Vec::new()
    };
    let report = client
        .get_job_report(pb::GetJobReportRequest { job_id })
        .await?
        .into_inner();
    Ok(FinishedJob {
        status,
        frames,
        report: serde_json::from_str(&report.report_json)?,
    })
}

/// `GET path` on 127.0.0.1:`port`, the body (read up to its Content-Length, as servers such
/// as Chromium's DevTools keep connections open); `None` when nothing answers.
pub fn http_get(port: u16, path: &str) -> Option<String> {
    let mut conn = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    conn.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let request = format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n");
    std::io::Write::write_all(&mut conn, request.as_bytes()).ok()?;
    let mut raw = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        let n = std::io::Read::read(&mut conn, &mut buf).ok()?;
        if n == 0 {
            break;
        }
        raw.extend_from_slice(&buf[..n]);
        let text = String::from_utf8_lossy(&raw);
        if let Some((head, body)) = text.split_once("\r\n\r\n") {
            let length = head
                .lines()
                .find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse::<usize>().ok())?
                })
                .unwrap_or(usize::MAX);
            if body.len() >= length {
                return Some(body[..length].to_string());
            }
        }
    }
    let text = String::from_utf8_lossy(&raw).into_owned();
    text.split_once("\r\n\r\n").map(|(_, b)| b.to_string())
}
