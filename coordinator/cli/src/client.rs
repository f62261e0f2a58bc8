//! The client subcommands of `glimpse`: `submit`, `watch`, `status`, `cancel`, `workers`
//! (clients of the coordinator's `JobService`), and `run`, the embedded default: a coordinator
//! in this process with its SQLite journal in the output directory, N local `glimpse-worker`
//! processes over real gRPC on loopback, and the finished frames copied out of the cache as
//! `DIR/frames/NNNN.exr` + `.png` with a `DIR/report.json`.
//!
//! Progress goes to stderr (indicatif bars per stage plus the job's log stream); results
//! (job ids, tables, JSON) go to stdout. A refused RPC is printed with its gRPC code and the
//! server's message, and the command exits non-zero.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use glimpse_common::job::JobSpec;
use glimpse_common::rpc::{self as connect, AttachToken, Secret};
use glimpse_proto::pb;
use glimpse_proto::pb::job_service_client::JobServiceClient;
use glimpse_worker::render::exposure::RendererProbe;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tonic::codegen::InterceptedService;
use tonic::transport::Channel;

type JobClient = JobServiceClient<InterceptedService<Channel, AttachToken>>;

/// Where the coordinator is and how to authenticate.
#[derive(Debug, Clone, clap::Args)]
pub struct ConnectArgs {
    /// Coordinator gRPC URL.
    #[arg(
        long,
        env = "GLIMPSE_COORDINATOR",
        default_value = "http://127.0.0.1:50051"
    )]
    pub coordinator: String,
    /// Submit token (prefer --token-file or the environment over the command line).
    #[arg(long, env = "GLIMPSE_TOKEN", hide_env_values = true)]
    pub token: Option<Secret>,
    /// File holding the submit token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM CA certificate to verify the coordinator's TLS certificate.
    #[arg(long)]
    pub ca_cert: Option<PathBuf>,
    /// PEM client certificate for a coordinator that requires one (mutual TLS).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl ConnectArgs {
    pub(crate) fn client(&self) -> anyhow::Result<JobClient> {
        let token = connect::resolve_token(self.token.as_ref(), self.token_file.as_deref())?;
        let tls = connect::ClientTls::from_flags(
            self.ca_cert.clone(),
            self.tls_cert.clone(),
            self.tls_key.clone(),
        )?;
        let channel = connect::channel(&self.coordinator, &tls)?;
        Ok(JobServiceClient::with_interceptor(
            channel,
            AttachToken::new(token.as_ref())?,
        ))
    }
}

/// A refused or failed RPC, printed as `<what>: <gRPC code>: <server message>`.
pub(crate) fn rpc_error(what: &str, status: tonic::Status) -> anyhow::Error {
    let code = status.code();
    let hint = match code {
        tonic::Code::Unavailable => " (is the coordinator running at that address?)",
        tonic::Code::Unauthenticated => {
            " (pass the submit token with --token-file or GLIMPSE_TOKEN)"
        }
        _ => "",
    };
    anyhow::anyhow!("{what}: {code:?}: {}{hint}", status.message())
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

// ---------------------------------------------------------------------------------------------
// submit
// ---------------------------------------------------------------------------------------------

#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    /// The job file (TOML).
    pub job: PathBuf,
    /// Watch the job until it ends (exit code says how it ended).
    #[arg(long)]
    pub watch: bool,
    /// Idempotency key: submitting again with the same key returns the same job
    /// (default: a fresh key, so every submission is a new job).
    #[arg(long)]
    pub idempotency_key: Option<String>,
    /// Human-readable job name (default: the job file's stem).
    #[arg(long)]
    pub name: Option<String>,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// A submission read from a job file: its text and the absolute directory it lives in.
#[derive(Clone, Debug)]
pub struct JobFile {
    pub toml: String,
    /// Relative scene paths resolve against this directory.
    pub base_dir: PathBuf,
    /// The job's name (the file stem).
    pub name: String,
    /// The job file's name in `base_dir` (for messages).
    pub file_name: String,
}

impl JobFile {
    /// Where the job file is (or, for a bench's edited copy, the file it was made from).
    pub fn path(&self) -> PathBuf {
        self.base_dir.join(&self.file_name)
    }
    pub fn read(path: &Path) -> anyhow::Result<JobFile> {
        read_job_file(path)
    }
}

fn read_job_file(path: &Path) -> anyhow::Result<JobFile> {
    let toml = std::fs::read_to_string(path)
        .with_context(|| format!("reading job file {}", path.display()))?;
    let absolute = std::fs::canonicalize(path)
        .with_context(|| format!("resolving job file {}", path.display()))?;
    let base_dir = absolute
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("/"));
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let file_name = absolute
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(JobFile {
        toml,
        base_dir,
        name,
        file_name,
    })
}

/// A key unique to this invocation.
fn fresh_key() -> String {
    let mut h = blake3::Hasher::new();
    h.update(&std::process::id().to_le_bytes());
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    h.update(&now.as_nanos().to_le_bytes());
    let random = std::collections::hash_map::RandomState::new();
    h.update(&std::hash::BuildHasher::hash_one(&random, 0u8).to_le_bytes());
    h.finalize().to_hex()[..24].to_string()
}

async fn submit_job(
    client: &mut JobClient,
    job: &JobFile,
    name: Option<&str>,
    idempotency_key: Option<&str>,
) -> anyhow::Result<pb::SubmitJobResponse> {
    let request = pb::SubmitJobRequest {
        job_toml: job.toml.clone(),
        base_dir: job.base_dir.display().to_string(),
        idempotency_key: idempotency_key
            .map(str::to_string)
            .unwrap_or_else(fresh_key),
        name: name.unwrap_or(&job.name).to_string(),
        job_file: job.file_name.clone(),
        ..Default::default()
    };
    let response = client
        .submit_job(request)
        .await
        .map_err(|s| rpc_error("submit refused", s))?
        .into_inner();
    for warning in &response.warnings {
        eprintln!("warning: {warning}");
    }
    Ok(response)
}

pub fn submit(args: SubmitArgs) -> anyhow::Result<()> {
    let job = read_job_file(&args.job)?;
    runtime()?.block_on(async {
        let mut client = args.connect.client()?;
        let response = submit_job(
            &mut client,
            &job,
            args.name.as_deref(),
            args.idempotency_key.as_deref(),
        )
        .await?;
        println!("{}", response.job_id);
        if !response.created {
            eprintln!("(an existing job: the idempotency key was used before)");
        }
        if args.watch {
            let status = watch_job(&mut client, &response.job_id, 0, false).await?;
            ensure_succeeded(&status)?;
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// watch
// ---------------------------------------------------------------------------------------------

#[derive(Debug, clap::Args)]
pub struct WatchArgs {
    /// Job id.
    pub job: String,
    /// Replay this many past log lines first (0: the coordinator's default).
    #[arg(long, default_value_t = 0)]
    pub backlog: u32,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

pub fn watch(args: WatchArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let mut client = args.connect.client()?;
        let status = watch_job(&mut client, &args.job, args.backlog, false).await?;
        ensure_succeeded(&status)
    })
}

fn ensure_succeeded(status: &pb::JobStatus) -> anyhow::Result<()> {
    match pb::JobState::try_from(status.state) {
        Ok(pb::JobState::Succeeded) => Ok(()),
        _ => bail!(
            "job {} {}{}",
            status.job_id,
            state_name(status.state),
            if status.reason.is_empty() {
                String::new()
            } else {
                format!(": {}", status.reason)
            }
        ),
    }
}

fn state_name(state: i32) -> &'static str {
    match pb::JobState::try_from(state) {
        Ok(pb::JobState::Queued) => "queued",
        Ok(pb::JobState::Running) => "running",
        Ok(pb::JobState::Succeeded) => "succeeded",
        Ok(pb::JobState::Failed) => "failed",
        Ok(pb::JobState::Cancelled) => "cancelled",
        _ => "unknown",
    }
}

fn is_terminal_state(state: i32) -> bool {
    matches!(
        pb::JobState::try_from(state),
        Ok(pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled)
    )
}

/// Progress bars per stage plus the log stream, on stderr.
struct ProgressView {
    /// Neither bars nor lines (a benchmark runs many jobs).
    quiet: bool,
    multi: MultiProgress,
    bars: HashMap<String, ProgressBar>,
    style: ProgressStyle,
}

impl ProgressView {
    fn new(quiet: bool) -> ProgressView {
        let style = ProgressStyle::with_template(
            "{prefix:>12} [{bar:32}] {pos}/{len} {msg} ({elapsed}, ETA {eta})",
        )
        .expect("valid template")
        .progress_chars("=> ");
        let multi = MultiProgress::new();
        if quiet {
            multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        ProgressView {
            quiet,
            multi,
            bars: HashMap::new(),
            style,
        }
    }

    fn line(&self, text: &str) {
        if self.quiet {
            return;
        }
        if self.multi.is_hidden() {
            eprintln!("{text}");
        } else {
            let _ = self.multi.println(text);
        }
    }

    fn update(&mut self, status: &pb::JobStatus) {
        let mut stages = status.stages.clone();
        if stages.is_empty() {
            stages.push(pb::StageProgress {
                stage: "frames".into(),
                done: status.frames_done as u64,
                total: status.frames as u64,
                ..Default::default()
            });
        }
        for stage in stages {
            let bar = self.bars.entry(stage.stage.clone()).or_insert_with(|| {
                let bar = self.multi.add(ProgressBar::new(stage.total));
                bar.set_style(self.style.clone());
                bar.set_prefix(stage.stage.clone());
                bar
            });
            bar.set_length(stage.total);
            bar.set_position(stage.done);
            let mut msg = String::new();
            if stage.running > 0 {
                msg.push_str(&format!("{} running", stage.running));
            }
            if stage.failed > 0 {
                if !msg.is_empty() {
                    msg.push_str(", ");
                }
                msg.push_str(&format!("{} failed", stage.failed));
            }
            bar.set_message(msg);
        }
    }

    fn finish(&self) {
        for bar in self.bars.values() {
            bar.abandon();
        }
    }
}

fn format_log(line: &pb::LogLine) -> String {
    let level = match pb::LogLevel::try_from(line.level) {
        Ok(pb::LogLevel::Debug) => "debug",
        Ok(pb::LogLevel::Warn) => "warn",
        Ok(pb::LogLevel::Error) => "error",
        _ => "info",
    };
    let mut who = String::new();
    if !line.worker_id.is_empty() {
        who.push_str(&format!(" worker={}", line.worker_id));
    }
    if !line.task_id.is_empty() {
        who.push_str(&format!(" task={}", line.task_id));
    }
    format!("{level:>5}{who} {}", line.message)
}

/// Follow a job's events until it ends; returns its final status. Reconnects (bounded) when
/// the coordinator goes away and comes back.
async fn watch_job(
    client: &mut JobClient,
    job_id: &str,
    backlog: u32,
    quiet: bool,
) -> anyhow::Result<pb::JobStatus> {
    let mut view = ProgressView::new(quiet);
    let mut last_sequence = 0u64;
    let mut reconnects = 0u32;
    let mut last: Option<pb::JobStatus> = None;
    loop {
        let request = pb::WatchJobRequest {
            job_id: job_id.to_string(),
            backlog_lines: backlog,
        };
        let mut stream = match client.watch_job(request).await {
            Ok(response) => response.into_inner(),
            Err(status) if status.code() == tonic::Code::Unavailable && reconnects < 30 => {
                reconnects += 1;
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
            Err(status) => {
                view.finish();
                return Err(rpc_error("watch refused", status));
            }
        };
        let ended = loop {
            match stream.message().await {
                Ok(Some(event)) => {
                    let replay = event.sequence != 0 && event.sequence <= last_sequence;
                    last_sequence = last_sequence.max(event.sequence);
                    match event.event {
                        Some(pb::job_event::Event::Snapshot(s))
                        | Some(pb::job_event::Event::Progress(s)) => {
                            view.update(&s);
                            last = Some(s);
                        }
                        Some(pb::job_event::Event::Decision(d)) if !replay => {
                            view.line(&format!("{:>12}: {}", d.stage, d.message))
                        }
                        Some(pb::job_event::Event::Log(l)) if !replay => view.line(&format_log(&l)),
                        _ => {}
                    }
                }
                Ok(None) => break true,
                Err(status) if status.code() == tonic::Code::Unavailable && reconnects < 30 => {
                    reconnects += 1;
                    view.line("coordinator connection lost; reconnecting");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                    break false;
                }
                Err(status) => {
                    view.finish();
                    return Err(rpc_error("watch stream failed", status));
                }
            }
        };
        if ended {
            // The stream closes when the job ends; confirm with the final state.
            let status = client
                .get_job(pb::GetJobRequest {
                    job_id: job_id.to_string(),
                })
                .await
                .map_err(|s| rpc_error("get job", s))?
                .into_inner();
            if is_terminal_state(status.state) {
                view.update(&status);
                view.finish();
                view.line(&format!(
                    "job {} {}{}",
                    status.job_id,
                    state_name(status.state),
                    if status.reason.is_empty() {
                        String::new()
                    } else {
                        format!(": {}", status.reason)
                    }
                ));
                return Ok(status);
            }
            let _ = last.take();
            // Closed early (coordinator shutting down): reconnect.
            reconnects += 1;
            if reconnects > 30 {
                view.finish();
                bail!("watch of job {job_id} kept closing before the job ended");
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// status, cancel, workers
// ---------------------------------------------------------------------------------------------

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// Job id (default: list every job).
    pub job: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

fn status_json(s: &pb::JobStatus) -> serde_json::Value {
    serde_json::json!({
        "job_id": s.job_id,
        "name": s.name,
        "state": state_name(s.state),
        "mode": s.mode,
        "frames": s.frames,
        "frames_done": s.frames_done,
        "reason": s.reason,
        "waiting": s.waiting,
        "submitted_unix_ms": s.submitted_unix_ms,
        "finished_unix_ms": s.finished_unix_ms,
        "idempotency_key": s.idempotency_key,
        "frame_keys": s.frame_keys,
        "stages": s.stages.iter().map(|st| serde_json::json!({
            "stage": st.stage, "done": st.done, "total": st.total,
            "running": st.running, "failed": st.failed,
        })).collect::<Vec<_>>(),
    })
}

fn print_status_table(jobs: &[pb::JobStatus]) {
    println!(
        "{:<26} {:<10} {:<12} {:>13}  {:<20} REASON",
        "JOB", "STATE", "MODE", "FRAMES", "NAME"
    );
    for s in jobs {
        println!(
            "{:<26} {:<10} {:<12} {:>13}  {:<20} {}",
            s.job_id,
            state_name(s.state),
            s.mode,
            format!("{}/{}", s.frames_done, s.frames),
            s.name,
            if s.reason.is_empty() {
                &s.waiting
            } else {
                &s.reason
            }
        );
    }
}

pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let mut client = args.connect.client()?;
        let jobs = match &args.job {
            Some(id) => vec![
                client
                    .get_job(pb::GetJobRequest { job_id: id.clone() })
                    .await
                    .map_err(|s| rpc_error("status refused", s))?
                    .into_inner(),
            ],
            None => {
                client
                    .list_jobs(pb::ListJobsRequest::default())
                    .await
                    .map_err(|s| rpc_error("list jobs refused", s))?
                    .into_inner()
                    .jobs
            }
        };
        if args.json {
            let value = match &args.job {
                Some(_) => status_json(&jobs[0]),
                None => serde_json::Value::Array(jobs.iter().map(status_json).collect()),
            };
            println!("{}", serde_json::to_string_pretty(&value)?);
        } else {
            print_status_table(&jobs);
            if args.job.is_some() {
                for st in &jobs[0].stages {
                    println!(
                        "  stage {:<12} {}/{} done, {} running, {} failed",
                        st.stage, st.done, st.total, st.running, st.failed
                    );
                }
            }
        }
        Ok(())
    })
}

#[derive(Debug, clap::Args)]
pub struct CancelArgs {
    /// Job id.
    pub job: String,
    /// Why (recorded with the job).
    #[arg(long, default_value = "cancelled by the user")]
    pub reason: String,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

pub fn cancel(args: CancelArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let mut client = args.connect.client()?;
        let status = client
            .cancel_job(pb::CancelJobRequest {
                job_id: args.job.clone(),
                reason: args.reason.clone(),
            })
            .await
            .map_err(|s| rpc_error("cancel refused", s))?
            .into_inner();
        println!("{} {}", status.job_id, state_name(status.state));
        Ok(())
    })
}

#[derive(Debug, clap::Args)]
pub struct WorkersArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

pub fn workers(args: WorkersArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let mut client = args.connect.client()?;
        let workers = client
            .list_workers(pb::ListWorkersRequest {})
            .await
            .map_err(|s| rpc_error("list workers refused", s))?
            .into_inner()
            .workers;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as i64)
            .unwrap_or(0);
        if args.json {
            let value: Vec<_> = workers
                .iter()
                .map(|w| {
                    serde_json::json!({
                        "worker_id": w.worker_id, "hostname": w.hostname, "address": w.address,
                        "threads": w.threads,
                        "alive": w.alive, "last_heartbeat_unix_ms": w.last_heartbeat_unix_ms,
                        "running_task_ids": w.running_task_ids,
                        "tasks_completed": w.tasks_completed, "tasks_failed": w.tasks_failed,
                    })
                })
                .collect();
            println!("{}", serde_json::to_string_pretty(&value)?);
            return Ok(());
        }
        println!(
            "{:<26} {:<20} {:<16} {:>7} {:<6} {:>9} {:>9} {:>7} RUNNING",
            "WORKER", "HOST", "ADDRESS", "THREADS", "ALIVE", "SEEN", "COMPLETED", "FAILED"
        );
        for w in &workers {
            let seen = if w.last_heartbeat_unix_ms > 0 {
                format!(
                    "{:.1}s ago",
                    (now - w.last_heartbeat_unix_ms).max(0) as f64 / 1000.0
                )
            } else {
                "-".into()
            };
            println!(
                "{:<26} {:<20} {:<16} {:>7} {:<6} {:>9} {:>9} {:>7} {}",
                w.worker_id,
                w.hostname,
                w.address,
                w.threads,
                if w.alive { "yes" } else { "no" },
                seen,
                w.tasks_completed,
                w.tasks_failed,
                w.running_task_ids.join(",")
            );
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// run: the embedded default
// ---------------------------------------------------------------------------------------------

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The job file (TOML).
    pub job: PathBuf,
    /// Local worker processes (default: 1 worker using every core — one scene load and one BVH
    /// in memory, parallel inside each frame, no oversubscription).
    #[arg(long, value_parser = at_least_one)]
    pub workers: Option<usize>,
    /// Ray-tracing threads per worker (default: cores / workers, at least 1).
    #[arg(long, value_parser = at_least_one)]
    pub threads_per_worker: Option<usize>,
    /// Output directory: frames/, report.json, the journal (state.db) and, by default, the
    /// cache (default: `glimpse-out/<job file stem>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Frame cache directory (default: OUT/cache). Re-running a job reuses the frames there.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// After the job, keep the dashboard serving (its page, the frames, the animation) until
    /// Ctrl-C; without it the dashboard ends with the run.
    #[arg(long)]
    pub keep_serving: bool,
}

/// A count that must be at least 1 (`--workers 0` is an error, not one worker).
fn at_least_one(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// How the local farm is laid out: workers × threads covering the cores once.
fn local_layout(workers: Option<usize>, threads: Option<usize>, cores: usize) -> (usize, usize) {
    let cores = cores.max(1);
    let workers = workers.unwrap_or(1).max(1);
    let threads = threads.unwrap_or((cores / workers).max(1)).max(1);
    (workers, threads)
}

/// The worker command: `glimpse-worker` next to the running executable, else this executable's
/// hidden `worker` subcommand (so `cargo run --bin glimpse -- run …` needs no second binary).
fn worker_command() -> (PathBuf, Vec<&'static str>) {
    let binary = worker_binary();
    if binary.is_file() {
        return (binary, Vec::new());
    }
    match std::env::current_exe() {
        Ok(exe) if exe.file_stem().is_some_and(|s| s == "glimpse") => (exe, vec!["worker"]),
        _ => (binary, Vec::new()),
    }
}

/// `glimpse-worker` next to the running executable, else from `PATH`.
fn worker_binary() -> PathBuf {
    if let Ok(exe) = std::env::current_exe()
        && let Some(dir) = exe.parent()
    {
        let candidate = dir.join("glimpse-worker");
        if candidate.is_file() {
            return candidate;
        }
        // Test executables live in target/<profile>/deps/.
        if let Some(up) = dir.parent() {
            let candidate = up.join("glimpse-worker");
            if candidate.is_file() {
                return candidate;
            }
        }
    }
    PathBuf::from("glimpse-worker")
}

struct LocalWorker {
    child: tokio::process::Child,
    /// The write end of the worker's stdin, held open for the worker's life (taken out of
    /// `child`, whose `wait` would close it).
    _lifeline: Option<tokio::process::ChildStdin>,
    index: usize,
    started: Instant,
    /// Deaths in a row within [`STARTUP_GRACE`] of a start.
    quick_deaths: u32,
}

/// A local worker that dies this soon after its start died at start-up (a bad binary, a
/// refused token …) rather than at work.
const STARTUP_GRACE: Duration = Duration::from_secs(10);
/// Start-up deaths in a row after which `glimpse run` gives up on a worker.
const MAX_STARTUP_DEATHS: u32 = 5;
/// Restart back-off: doubles per start-up death from the first, capped (Kubernetes'
/// CrashLoopBackOff policy, shorter: a local run has no other work to wait for).
const RESTART_BACKOFF: Duration = Duration::from_millis(500);
const RESTART_BACKOFF_MAX: Duration = Duration::from_secs(8);

/// How `glimpse run` starts its local workers, kept to restart one that dies.
struct WorkerLauncher {
    binary: PathBuf,
    prefix: Vec<&'static str>,
    threads: usize,
    url: String,
    cache: PathBuf,
    logs: PathBuf,
    token: Secret,
}

impl WorkerLauncher {
    /// The name local worker `index` registers with.
    fn name(&self, index: usize) -> String {
        format!("local-{index}")
    }

    fn log_path(&self, index: usize) -> PathBuf {
        self.logs.join(format!("worker-{index}.log"))
    }

    /// Start worker `index`; a restart appends to its log.
    fn spawn(&self, index: usize, quick_deaths: u32) -> anyhow::Result<LocalWorker> {
        let log_path = self.log_path(index);
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let mut child = tokio::process::Command::new(&self.binary)
            .args(&self.prefix)
            .arg("--coordinator")
            .arg(&self.url)
            .arg("--cache")
            .arg(&self.cache)
            .arg("--threads")
            .arg(self.threads.to_string())
            .arg("--name")
            .arg(self.name(index))
            .arg("--lease-wait-ms")
            .arg("1000")
            .arg("--log-format")
            .arg("json")
            // The worker exits when this pipe closes: it dies with this process, even when
            // this process is killed with SIGKILL (the pipe is never written).
            .arg("--exit-with-stdin")
            .env("GLIMPSE_WORKER_TOKEN", self.token.expose())
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| {
                format!(
                    "starting {} (build it with `cargo build --bin glimpse-worker`, or put it on PATH)",
                    self.binary.display()
                )
            })?;
        Ok(LocalWorker {
            _lifeline: child.stdin.take(),
            child,
            index,
            started: Instant::now(),
            quick_deaths,
        })
    }
}

fn spawn_workers(count: usize, launcher: &WorkerLauncher) -> anyhow::Result<Vec<LocalWorker>> {
    std::fs::create_dir_all(&launcher.logs)
        .with_context(|| format!("creating {}", launcher.logs.display()))?;
    (0..count)
        .map(|index| {
            // A fresh log per run; restarts append to it.
            let _ = std::fs::remove_file(launcher.log_path(index));
            launcher.spawn(index, 0)
        })
        .collect()
}

#[allow(unsafe_code)]
fn send_sigterm(pid: u32) {
    // SAFETY: kill(2) with a pid we spawned and a valid signal number has no memory effects.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGTERM);
    }
}

/// SIGTERM every worker (they finish or release their lease and exit 0); kill the ones still
/// running after `grace`.
async fn stop_workers(workers: &mut [LocalWorker], grace: Duration) {
    for w in workers.iter() {
        if let Some(pid) = w.child.id() {
            send_sigterm(pid);
        }
    }
    let deadline = Instant::now() + grace;
    for w in workers.iter_mut() {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, w.child.wait()).await {
            Ok(Ok(status)) if !status.success() => {
                tracing::warn!(worker = w.index, %status, "local worker exited with an error")
            }
            Ok(_) => {}
            Err(_) => {
                tracing::warn!(
                    worker = w.index,
                    "local worker did not stop in time; killing it"
                );
                let _ = w.child.kill().await;
            }
        }
    }
}

pub fn run_local(args: RunArgs) -> anyhow::Result<()> {
    let job = JobFile::read(&args.job)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("glimpse-out").join(if job.name.is_empty() {
            "job"
        } else {
            &job.name
        })
    });
    let run = run_job_locally(
        &job,
        &LocalRunOptions {
            out,
            cache: args.cache.clone(),
            workers: args.workers,
            threads_per_worker: args.threads_per_worker,
            quiet: false,
            keep_serving: args.keep_serving,
        },
    )?;
    eprintln!(
        "{} frames in {}; report {}{}",
        run.frame_exrs.len(),
        run.report_path.with_file_name("frames").display(),
        run.report_path.display(),
        if args.keep_serving {
            ""
        } else {
            " (the dashboard ended with the run: --keep-serving keeps it up)"
        }
    );
    Ok(())
}

/// How [`run_job_locally`] lays out its farm and output.
#[derive(Clone, Debug)]
pub struct LocalRunOptions {
    /// Output directory: frames/, report.json, plots, the journal (state.db), logs/.
    pub out: PathBuf,
    /// Frame cache (default: OUT/cache).
    pub cache: Option<PathBuf>,
    pub workers: Option<usize>,
    pub threads_per_worker: Option<usize>,
    /// No progress on stderr (benchmarks running many configurations).
    pub quiet: bool,
    /// After the job, keep the dashboard serving until Ctrl-C (`glimpse run --keep-serving`).
    pub keep_serving: bool,
}

/// A finished local run.
#[derive(Clone, Debug)]
pub struct LocalRun {
    /// `report.json` as written.
    pub report: serde_json::Value,
    pub report_path: PathBuf,
    /// The exported frames, in frame order.
    pub frame_exrs: Vec<PathBuf>,
    pub wall_seconds: f64,
    /// Σ worker CPU seconds over the job's tasks.
    pub cpu_seconds: f64,
    /// The same CPU by pipeline stage (`report.json`'s `cpu_by_stage`, `docs/report.md`).
    pub cpu_by_stage: std::collections::BTreeMap<String, f64>,
}

/// Run one job on this machine: an embedded coordinator, local worker processes, the frames
/// exported to `OUT/frames`, `OUT/report.json` (with the plan's own section under `"plan"`)
/// and the mode's plots. Used by `glimpse run` and the trade-off benchmarks.
pub fn run_job_locally(job: &JobFile, opts: &LocalRunOptions) -> anyhow::Result<LocalRun> {
    let wall = Instant::now();
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let out = std::fs::canonicalize(out)?;
    let cache = opts.cache.clone().unwrap_or_else(|| out.join("cache"));
    std::fs::create_dir_all(&cache).with_context(|| format!("creating {}", cache.display()))?;
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let (worker_count, threads) = local_layout(opts.workers, opts.threads_per_worker, cores);
    // Frames the cache already holds (a re-run), decided before submission.
    let provenance = embedded::frames_already_cached(job, &cache)?;

    runtime()?.block_on(async {
        let worker_token = Secret::new(fresh_key() + &fresh_key());
        let coordinator =
            embedded::start(&out.join("state.db"), &cache, worker_token.clone()).await?;
        let url = coordinator.url();
        if !opts.quiet {
            eprintln!(
                "coordinator at {url}; {worker_count} local worker(s) × {threads} thread(s); output in {}",
                out.display()
            );
            if let Some(dashboard) = embedded::dashboard_url(&coordinator) {
                eprintln!("dashboard at {dashboard}");
            }
        }
        let (binary, prefix) = worker_command();
        let launcher = WorkerLauncher {
            binary,
            prefix,
            threads,
            url: url.clone(),
            cache: cache.clone(),
            logs: out.join("logs"),
            token: worker_token.clone(),
        };
        let mut workers = spawn_workers(worker_count, &launcher)?;
        let result = async {
            let channel = connect::channel(&url, &connect::ClientTls::default())?;
            let mut client = JobServiceClient::with_interceptor(channel, AttachToken::new(None)?);
            // A job left unfinished by an interrupted earlier run in this directory would
            // compete with this one; its finished frames are in the cache and are reused.
            let leftovers = client
                .list_jobs(pb::ListJobsRequest {
                    states: vec![pb::JobState::Queued as i32, pb::JobState::Running as i32],
                    limit: 0,
                })
                .await
                .map_err(|s| rpc_error("list jobs", s))?
                .into_inner()
                .jobs;
            for old in leftovers {
                client
                    .cancel_job(pb::CancelJobRequest {
                        job_id: old.job_id.clone(),
                        reason: "superseded by a new `glimpse run`".into(),
                    })
                    .await
                    .map_err(|s| rpc_error("cancel leftover job", s))?;
            }
            // A new job every run: frames already in the cache are not traced again. A frame
            // damaged in the cache after the job succeeded (it fails verification here, and is
            // quarantined) is rendered again by one more submission.
            let mut attempt = 0;
            let (job_id, status) = loop {
                attempt += 1;
                let submitted = submit_job(&mut client, job, None, None).await?;
                let job_id = submitted.job_id.clone();
                let status = tokio::select! {
                    s = watch_job(&mut client, &job_id, 0, opts.quiet) => s?,
                    dead = supervise_workers(&mut workers, &launcher, &coordinator) => bail!(dead),
                };
                let damaged = damaged_frames(&cache, &status).await;
                if damaged.is_empty() || attempt == 2 {
                    break (job_id, status);
                }
                tracing::warn!(
                    frames = ?damaged,
                    "frames failed verification after the job (quarantined): rendering them again"
                );
            };
            let plan_report = client
                .get_job_report(pb::GetJobReportRequest {
                    job_id: job_id.clone(),
                })
                .await
                .map_err(|s| rpc_error("get job report", s))?
                .into_inner();
            anyhow::Ok((status, plan_report))
        }
        .await;
        stop_workers(&mut workers, Duration::from_secs(15)).await;
        let (status, plan_report) = match result {
            Ok(done) => done,
            Err(err) => {
                let _ = coordinator.shutdown().await;
                return Err(err);
            }
        };
        let tasks = embedded::task_summaries(&coordinator, &status.job_id);
        let delivered = deliver(
            job,
            &out,
            &cache,
            Finished {
                status: &status,
                plan_report: &plan_report,
                tasks: &tasks,
                cached_before: &provenance,
                workers: worker_count,
                threads,
                started: wall,
            },
        );
        // The run's dashboard stays up for the user to look at the job, until Ctrl-C.
        if opts.keep_serving
            && let Some(dashboard) = embedded::dashboard_url(&coordinator)
        {
            // Listening before saying so: a Ctrl-C right after the message is not lost.
            let mut interrupt =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
            if let Err(e) = &delivered {
                eprintln!("{e:#}");
            }
            eprintln!(
                "output in {}; the dashboard keeps serving the job at {dashboard}jobs/{} \
                 (Ctrl-C stops it)",
                out.display(),
                status.job_id
            );
            interrupt.recv().await;
        }
        coordinator.shutdown().await?;
        delivered
    })
}

/// A finished job of [`run_job_locally`], as [`deliver`] needs it.
struct Finished<'a> {
    status: &'a pb::JobStatus,
    plan_report: &'a pb::JobReport,
    tasks: &'a [TaskSummary],
    /// Per frame: the cache held it before the job was submitted.
    cached_before: &'a [bool],
    workers: usize,
    threads: usize,
    started: Instant,
}

/// A succeeded job's outputs in `out` (frames, previews, plots, `report.json`); an error for a
/// job that did not succeed.
fn deliver(job: &JobFile, out: &Path, cache: &Path, run: Finished<'_>) -> anyhow::Result<LocalRun> {
    let Finished {
        status,
        plan_report,
        tasks,
        cached_before,
        workers,
        threads,
        started,
    } = run;
    ensure_succeeded(status)?;
    let display = job_display(job, status)?;
    let fps = JobSpec::parse(&job.toml, &job.path())
        .map(|spec| spec.fps)
        .map_err(|e| anyhow::anyhow!("{}: {e}", job.path().display()))?;
    let frames = export_frames(status, cache, out, &display.transform, fps)?;
    let mp4 = export_mp4(out, fps);
    let plan: serde_json::Value = serde_json::from_str(&plan_report.report_json)
        .context("the coordinator's job report is not JSON")?;
    let plots = crate::report::write_plots(&plan_report.mode, &plan, out)?;
    let mut report = build_report(ReportInput {
        job_file: &job.path(),
        status,
        frames: &frames,
        cached_before,
        plan: &plan,
        tasks,
        workers,
        threads,
        wall_seconds: started.elapsed().as_secs_f64(),
    });
    report["plan"] = plan;
    report["display"] = serde_json::json!({
        "exposure": display.transform.exposure,
        "tone_curve": display.transform.tone_curve.name(),
        "exposure_rule": if job_is_auto_exposed(job) { "auto" } else { "fixed" },
        "resolved": if status.display_exposure.is_some() {
            "at submission, journalled with the job"
        } else {
            "probed by the client"
        },
        "auto_pixels_used": display.auto.as_ref().map(|a| a.pixels_used),
        "warning": display.auto.as_ref().and_then(|a| a.warning.clone()),
    });
    report["preview"] = serde_json::json!({
        "apng": PREVIEW_APNG,
        "mp4": mp4.as_ref().map(|_| PREVIEW_MP4),
        "fps": fps,
    });
    report["plots"] = plots
        .iter()
        .map(|p| {
            p.strip_prefix(out)
                .unwrap_or(p)
                .display()
                .to_string()
                .into()
        })
        .collect::<Vec<serde_json::Value>>()
        .into();
    let report_path = out.join("report.json");
    std::fs::write(&report_path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", report_path.display()))?;
    Ok(LocalRun {
        cpu_seconds: tasks.iter().map(|t| t.cpu_seconds).sum(),
        cpu_by_stage: cpu_by_stage(tasks),
        report,
        report_path,
        frame_exrs: frames.into_iter().map(|f| f.exr).collect(),
        wall_seconds: started.elapsed().as_secs_f64(),
    })
}

/// Keep the local workers running while the job runs: one that dies is started again (its
/// leased task goes back to the queue when the lease expires or the coordinator sees it gone,
/// and frames do not depend on which worker traced them). Returns, with the reason, only when
/// a worker keeps dying at start-up ([`MAX_STARTUP_DEATHS`] in a row) or cannot be started.
async fn supervise_workers(
    workers: &mut [LocalWorker],
    launcher: &WorkerLauncher,
    coordinator: &embedded::Embedded,
) -> String {
    loop {
        for w in workers.iter_mut() {
            let Ok(Some(status)) = w.child.try_wait() else {
                continue;
            };
            // Its tasks need not wait for their leases to expire.
            let released = coordinator.worker_exited(&launcher.name(w.index));
            if released > 0 {
                tracing::info!(
                    worker = w.index,
                    tasks = released,
                    "the dead worker's tasks requeued"
                );
            }
            let quick = w.started.elapsed() < STARTUP_GRACE;
            let deaths = if quick { w.quick_deaths + 1 } else { 0 };
            let log = launcher.log_path(w.index);
            if deaths >= MAX_STARTUP_DEATHS {
                return format!(
                    "local worker {} exited ({status}) {deaths} times within {} s of starting; see {}",
                    w.index,
                    STARTUP_GRACE.as_secs(),
                    log.display()
                );
            }
            let backoff = if deaths == 0 {
                Duration::ZERO
            } else {
                (RESTART_BACKOFF * 2u32.pow(deaths - 1)).min(RESTART_BACKOFF_MAX)
            };
            tracing::warn!(
                worker = w.index,
                %status,
                restart_in_ms = backoff.as_millis() as u64,
                log = %log.display(),
                "local worker exited; restarting it"
            );
            tokio::time::sleep(backoff).await;
            match launcher.spawn(w.index, deaths) {
                Ok(restarted) => *w = restarted,
                Err(err) => return format!("restarting local worker {}: {err:#}", w.index),
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// The frames of a succeeded job whose cache entries fail verification (each quarantined).
async fn damaged_frames(cache_dir: &Path, status: &pb::JobStatus) -> Vec<usize> {
    if status.state != pb::JobState::Succeeded as i32 {
        return Vec::new();
    }
    let (dir, keys) = (cache_dir.to_path_buf(), status.frame_keys.clone());
    tokio::task::spawn_blocking(move || {
        let Ok(cache) = glimpse_common::cache::FrameCache::open(&dir) else {
            return Vec::new();
        };
        keys.iter()
            .enumerate()
            .filter(|(_, key)| {
                glimpse_common::cache::CacheKey::parse(key)
                    .map_or(true, |key| cache.verify(&key).is_err())
            })
            .map(|(frame, _)| frame)
            .collect()
    })
    .await
    .unwrap_or_default()
}

/// One exported frame.
struct ExportedFrame {
    frame: u32,
    key: String,
    exr: PathBuf,
    png: PathBuf,
}

/// The animated preview of a job's frames (`OUT/preview.png`, an APNG).
pub(crate) const PREVIEW_APNG: &str = "preview.png";
/// … and its video, when an `ffmpeg` executable is on the PATH.
const PREVIEW_MP4: &str = "preview.mp4";

/// Copy every finished frame out of the cache: `OUT/frames/NNNN.exr` + `NNNN.png`, every PNG
/// through the job's one display transform (docs/display.md), the one the AQM judged them by,
/// and all of them as one animated PNG at the job's `fps` (`OUT/preview.png`).
fn export_frames(
    status: &pb::JobStatus,
    cache_dir: &Path,
    out: &Path,
    display: &glimpse_common::display::DisplayTransform,
    fps: f64,
) -> anyhow::Result<Vec<ExportedFrame>> {
    use glimpse_common::frame_io;
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("creating {}", frames_dir.display()))?;
    let cache = glimpse_worker::daemon::kernels::Cache::open(cache_dir)
        .map_err(|e| anyhow::anyhow!("opening cache {}: {e}", cache_dir.display()))?;
    let mut preview: Option<frame_io::AnimatedPreview> = None;
    let mut exported = Vec::new();
    for (index, key) in status.frame_keys.iter().enumerate() {
        anyhow::ensure!(
            !key.is_empty(),
            "frame {index} has no cache key although the job succeeded"
        );
        let frame = cache
            .get_frame(key)
            .map_err(|e| anyhow::anyhow!("frame {index} ({key}): {e}"))?;
        let exr = frames_dir.join(format!("{index:04}.exr"));
        glimpse_worker::daemon::kernels::write_exr(&exr, &frame)
            .map_err(|e| anyhow::anyhow!("{}: {e}", exr.display()))?;
        let png = frames_dir.join(format!("{index:04}.png"));
        frame_io::write_png_preview(&png, &frame, display)
            .map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?;
        let animated = match preview.as_mut() {
            Some(p) => p,
            None => preview.insert(
                frame_io::AnimatedPreview::create(
                    &out.join(PREVIEW_APNG),
                    frame.camera.width,
                    frame.camera.height,
                    status.frame_keys.len() as u32,
                    fps,
                )
                .map_err(|e| anyhow::anyhow!("{e}"))?,
            ),
        };
        animated
            .push(&frame, display)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        exported.push(ExportedFrame {
            frame: index as u32,
            key: key.clone(),
            exr,
            png,
        });
    }
    if let Some(p) = preview {
        p.finish().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(exported)
}

/// `OUT/preview.mp4` from the exported PNG frames by an `ffmpeg` on the PATH (H.264, yuv420p,
/// even-sized as the codec needs); `None`, saying why in the log, when there is no ffmpeg or
/// it fails (the APNG is the preview that is always there).
pub(crate) fn export_mp4(out: &Path, fps: f64) -> Option<PathBuf> {
    let target = out.join(PREVIEW_MP4);
    let result = std::process::Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-framerate"])
        .arg(format!("{fps}"))
        .arg("-i")
        .arg(out.join("frames").join("%04d.png"))
        .args([
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-c:v",
            "libx264",
            "-pix_fmt",
            "yuv420p",
        ])
        .arg(&target)
        .output();
    match result {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            tracing::info!("no ffmpeg on the PATH: {PREVIEW_MP4} not written ({PREVIEW_APNG} is)");
            None
        }
        Err(e) => {
            tracing::warn!("ffmpeg could not run ({e}): {PREVIEW_MP4} not written");
            None
        }
        Ok(o) if !o.status.success() => {
            tracing::warn!(
                stderr = %String::from_utf8_lossy(&o.stderr).trim(),
                "ffmpeg failed: {PREVIEW_MP4} not written"
            );
            let _ = std::fs::remove_file(&target);
            None
        }
        Ok(_) => Some(target),
    }
}

/// The job's display transform: the exposure the coordinator resolved at submission and
/// journalled (`JobStatus.display_exposure`), or — for a coordinator that did not send one —
/// the same deterministic probe made here.
fn job_display(
    job: &JobFile,
    status: &pb::JobStatus,
) -> anyhow::Result<glimpse_common::display::JobDisplay> {
    let path = job.path();
    let spec =
        JobSpec::parse(&job.toml, &path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    if let Some(exposure) = status.display_exposure {
        return Ok(glimpse_common::display::JobDisplay {
            transform: spec.display.transform(exposure),
            auto: None,
        });
    }
    let shown = glimpse_worker::render::exposure::job_display(&spec)
        .map_err(|e| anyhow::anyhow!("{}: display exposure: {e}", path.display()))?;
    if let Some(warning) = shown.auto.as_ref().and_then(|a| a.warning.as_ref()) {
        let exposure = shown.transform.exposure;
        tracing::warn!(job = %path.display(), exposure, "auto exposure: {warning}");
    }
    Ok(shown)
}

/// `[display] exposure = "auto"` (the default).
fn job_is_auto_exposed(job: &JobFile) -> bool {
    JobSpec::parse(&job.toml, &job.path()).is_ok_and(|s| s.display.fixed_exposure().is_none())
}

/// One task as the report counts it.
#[derive(Clone, Debug)]
pub struct TaskSummary {
    pub kind: String,
    pub state: String,
    pub frame: Option<u32>,
    pub cpu_seconds: f64,
    pub wall_seconds: f64,
    pub attempts: u32,
    /// The worker of its latest attempt (`None`: never leased).
    pub worker_id: Option<String>,
    /// The worker found the output already in the cache.
    pub reused_output: bool,
    /// Worker CPU seconds by pipeline stage (`docs/report.md`); empty when not reported.
    pub stage_cpu_seconds: std::collections::BTreeMap<String, f64>,
}

struct ReportInput<'a> {
    job_file: &'a Path,
    status: &'a pb::JobStatus,
    frames: &'a [ExportedFrame],
    cached_before: &'a [bool],
    /// The plan's section of the report (Null when none): names how each frame was produced.
    plan: &'a serde_json::Value,
    tasks: &'a [TaskSummary],
    workers: usize,
    threads: usize,
    wall_seconds: f64,
}

fn build_report(input: ReportInput<'_>) -> serde_json::Value {
    use serde_json::json;
    let mut by_kind: std::collections::BTreeMap<String, (u64, f64, f64)> = Default::default();
    for t in input.tasks {
        let entry = by_kind.entry(t.kind.clone()).or_default();
        entry.0 += 1;
        entry.1 += t.cpu_seconds;
        entry.2 += t.wall_seconds;
    }
    let frame_task: HashMap<u32, &TaskSummary> = input
        .tasks
        .iter()
        .filter(|t| t.state == "succeeded")
        .filter_map(|t| t.frame.map(|f| (f, t)))
        .collect();
    let walkthrough = crate::report::walkthrough::parse(input.plan);
    let mut traced = 0u64;
    let mut from_cache = 0u64;
    let frames: Vec<_> = input
        .frames
        .iter()
        .map(|f| {
            let cached = input
                .cached_before
                .get(f.frame as usize)
                .copied()
                .unwrap_or(false)
                || frame_task.get(&f.frame).is_some_and(|t| t.reused_output);
            let produced =
                crate::report::walkthrough::produced(walkthrough.as_ref(), f.frame, cached)
                    .unwrap_or_else(|| if cached { "from cache" } else { "ray traced" }.into());
            if cached {
                from_cache += 1;
            } else {
                traced += 1;
            }
            let task = frame_task.get(&f.frame);
            json!({
                "frame": f.frame,
                "produced": produced,
                "cache_key": f.key,
                "exr": f.exr.file_name().map(|n| format!("frames/{}", n.to_string_lossy())),
                "png": f.png.file_name().map(|n| format!("frames/{}", n.to_string_lossy())),
                "cpu_seconds": task.map(|t| t.cpu_seconds),
                "worker_id": task.and_then(|t| t.worker_id.clone()),
                "attempts": task.map(|t| t.attempts),
            })
        })
        .collect();
    let tasks: serde_json::Map<String, serde_json::Value> = by_kind
        .iter()
        .map(|(kind, (count, cpu, wall))| {
            (
                kind.clone(),
                json!({ "count": count, "cpu_seconds": cpu, "wall_seconds": wall }),
            )
        })
        .collect();
    let cpu_total = input.tasks.iter().fold(0.0, |sum, t| sum + t.cpu_seconds);
    json!({
        "cpu_by_stage": cpu_by_stage(input.tasks),
        "job_file": input.job_file.display().to_string(),
        "job_id": input.status.job_id,
        "mode": input.status.mode,
        "state": state_name(input.status.state),
        "workers": input.workers,
        "threads_per_worker": input.threads,
        "tasks": tasks,
        "frames": frames,
        "totals": {
            "frames": input.frames.len(),
            "frames_ray_traced": traced,
            "frames_from_cache": from_cache,
            "tasks": input.tasks.len(),
            "cpu_seconds": cpu_total,
            "wall_seconds": input.wall_seconds,
        },
    })
}

/// Worker CPU seconds by pipeline stage over `tasks` (`docs/report.md`). A task's CPU its
/// stages do not account for (a failed attempt, one from a worker that does not split it) is
/// `other`, so the stages sum to the tasks' CPU.
fn cpu_by_stage(tasks: &[TaskSummary]) -> std::collections::BTreeMap<String, f64> {
    let mut by_stage = std::collections::BTreeMap::<String, f64>::new();
    for t in tasks {
        let split: f64 = t.stage_cpu_seconds.values().sum();
        // The stages are read on the pool, the task's CPU around it: never let them exceed it.
        let scale = if split > t.cpu_seconds && split > 0.0 {
            t.cpu_seconds.max(0.0) / split
        } else {
            1.0
        };
        for (stage, seconds) in &t.stage_cpu_seconds {
            *by_stage.entry(stage.clone()).or_default() += seconds * scale;
        }
        let unsplit = t.cpu_seconds - split;
        if unsplit > 0.0 {
            *by_stage.entry("other".into()).or_default() += unsplit;
        }
    }
    by_stage
}

/// The coordinator pieces `run` uses in-process (its library API).
mod embedded {
    use super::*;
    use glimpse_coordinator::server::{CoordinatorConfig, RunningCoordinator};

    pub struct Embedded(RunningCoordinator);

    impl Embedded {
        pub fn url(&self) -> String {
            self.0.url()
        }
        /// The local worker named `hostname` died: give its tasks to the others now.
        pub fn worker_exited(&self, hostname: &str) -> usize {
            self.0.scheduler().worker_exited(hostname)
        }
        pub async fn shutdown(self) -> anyhow::Result<()> {
            self.0.shutdown().await
        }
    }

    /// A coordinator on a free loopback port, journal in `state`, open to local clients,
    /// workers must present `worker_token`.
    pub async fn start(
        state: &Path,
        cache: &Path,
        worker_token: Secret,
    ) -> anyhow::Result<Embedded> {
        let config = CoordinatorConfig {
            listen: std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
            state_path: Some(state.to_path_buf()),
            cache_dir: cache.to_path_buf(),
            worker_token: Some(worker_token),
            http_listen: Some(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
            exposure_probe: Some(std::sync::Arc::new(RendererProbe)),
            ..CoordinatorConfig::default()
        };
        Ok(Embedded(glimpse_coordinator::server::start(config).await?))
    }

    /// `http://ADDR/`, the read-only dashboard of the run.
    pub fn dashboard_url(coordinator: &Embedded) -> Option<String> {
        coordinator.0.http_addr().map(|a| format!("http://{a}/"))
    }

    /// Per frame: already in the cache before this run (so the plan will not trace it).
    pub fn frames_already_cached(job: &JobFile, cache: &Path) -> anyhow::Result<Vec<bool>> {
        let summary = glimpse_coordinator::jobspec::prepare(
            &job.toml,
            &job.base_dir,
            &job.file_name,
            Some(&RendererProbe),
        )
        .map_err(|e| anyhow::anyhow!("job file: {e}"))?;
        if summary.mode() == glimpse_common::job::Mode::Noop {
            return Ok(vec![false; summary.frames() as usize]);
        }
        Ok(summary
            .frame_keys
            .iter()
            .map(|key| glimpse_coordinator::plan::frame_in_cache(cache, key))
            .collect())
    }

    pub fn task_summaries(coordinator: &Embedded, job_id: &str) -> Vec<TaskSummary> {
        coordinator
            .0
            .scheduler()
            .job_tasks(job_id)
            .into_iter()
            .map(|t| {
                let params =
                    serde_json::from_str::<glimpse_common::task::TaskParams>(&t.params_json);
                let frame = match params.as_ref().map(|p| p.base()) {
                    Ok(glimpse_common::task::TaskParams::RayTrace { frame, .. }) => Some(*frame),
                    _ => None,
                };
                let outcome =
                    serde_json::from_str::<glimpse_common::task::TaskOutcome>(&t.result_json).ok();
                let reused_output = outcome
                    .as_ref()
                    .is_some_and(|o| o.measures.get("reused_cached_output").copied() == Some(1.0));
                TaskSummary {
                    kind: t.kind.as_str().to_string(),
                    state: t.state.as_str().to_string(),
                    frame,
                    cpu_seconds: t.cpu_seconds,
                    wall_seconds: t.wall_seconds,
                    attempts: t.attempt,
                    worker_id: t.worker_id.map(String::from),
                    reused_output,
                    stage_cpu_seconds: outcome.map(|o| o.stage_cpu_seconds).unwrap_or_default(),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_uses_every_core_once() {
        assert_eq!(local_layout(None, None, 8), (1, 8));
        assert_eq!(local_layout(Some(2), None, 8), (2, 4));
        assert_eq!(local_layout(Some(3), None, 2), (3, 1));
        assert_eq!(local_layout(Some(2), Some(3), 2), (2, 3));
        assert_eq!(local_layout(Some(0), None, 0), (1, 1));
    }

    #[test]
    fn zero_workers_or_threads_is_an_error_not_one() {
        assert_eq!(at_least_one("3"), Ok(3));
        assert!(at_least_one("0").unwrap_err().contains("at least 1"));
        assert!(at_least_one("-1").is_err());
    }

    #[test]
    fn rpc_errors_name_code_and_message() {
        let e = rpc_error(
            "submit refused",
            tonic::Status::invalid_argument("field `frames`: bad"),
        );
        let text = e.to_string();
        assert!(
            text.contains("InvalidArgument") && text.contains("field `frames`"),
            "{text}"
        );
    }

    #[test]
    fn fresh_keys_differ() {
        assert_ne!(fresh_key(), fresh_key());
    }

    #[test]
    fn report_counts_kinds_and_provenance() {
        let status = pb::JobStatus {
            job_id: "j".into(),
            state: pb::JobState::Succeeded as i32,
            mode: "full".into(),
            ..Default::default()
        };
        let frames: Vec<ExportedFrame> = (0..3)
            .map(|i| ExportedFrame {
                frame: i,
                key: format!("k{i}"),
                exr: PathBuf::from(format!("/o/frames/{i:04}.exr")),
                png: PathBuf::from(format!("/o/frames/{i:04}.png")),
            })
            .collect();
        let task = |frame, cpu| TaskSummary {
            kind: "ray_trace".into(),
            state: "succeeded".into(),
            frame: Some(frame),
            cpu_seconds: cpu,
            wall_seconds: 0.5,
            attempts: 1,
            worker_id: Some("w".into()),
            reused_output: false,
            stage_cpu_seconds: [("frame_trace".to_string(), 1.0)].into_iter().collect(),
        };
        // A task whose stages claim more than its CPU, and a failed one with no split.
        let mut over = task(3, 0.5);
        over.stage_cpu_seconds = [("aqm".to_string(), 0.75), ("warp".to_string(), 0.25)]
            .into_iter()
            .collect();
        let mut failed = task(0, 0.25);
        failed.state = "failed".into();
        failed.stage_cpu_seconds.clear();
        let tasks = vec![task(1, 1.5), task(2, 2.0), over, failed];
        let report = build_report(ReportInput {
            job_file: Path::new("job.toml"),
            status: &status,
            frames: &frames,
            cached_before: &[true, false, false],
            plan: &serde_json::Value::Null,
            tasks: &tasks,
            workers: 2,
            threads: 1,
            wall_seconds: 3.0,
        });
        assert_eq!(report["tasks"]["ray_trace"]["count"], 4);
        assert_eq!(report["tasks"]["ray_trace"]["cpu_seconds"], 4.25);
        let stages = &report["cpu_by_stage"];
        assert_eq!(stages["frame_trace"], 2.0);
        assert_eq!(stages["aqm"], 0.375);
        assert_eq!(stages["warp"], 0.125);
        // 0.5 + 1.0 unsplit of the two traced frames, 0.25 of the failed attempt.
        assert_eq!(stages["other"], 1.75);
        let sum: f64 = stages
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_f64().unwrap())
            .sum();
        assert_eq!(sum, report["totals"]["cpu_seconds"].as_f64().unwrap());
        assert_eq!(report["frames"][0]["produced"], "from cache");
        assert_eq!(report["frames"][1]["produced"], "ray traced");
        assert_eq!(report["totals"]["frames_from_cache"], 1);
        assert_eq!(report["frames"][2]["exr"], "frames/0002.exr");
    }
}
