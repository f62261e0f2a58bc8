//! `glimpse bench dispatch`: no-op tasks through the real gRPC path with simulated workers —
//! dispatch throughput, lease latency and the coordinator's own CPU per task.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use glimpse_proto::pb;
use glimpse_proto::pb::job_service_client::JobServiceClient;
use glimpse_proto::pb::worker_service_client::WorkerServiceClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use glimpse_common::rpc::{AttachToken, Secret};
use glimpse_coordinator::server::{CoordinatorConfig, RunningCoordinator, start};

#[derive(Debug, clap::Args)]
pub struct BenchDispatchArgs {
    /// Print one JSON array: one object per worker count.
    #[arg(long)]
    pub json: bool,
    /// Simulated worker counts.
    #[arg(long, value_delimiter = ',', default_value = "10,100,1000")]
    pub workers: Vec<usize>,
    /// No-op tasks per worker count.
    #[arg(long, default_value_t = 20_000)]
    pub tasks: u32,
    /// Lease TTL for the requeue-after-death measurement.
    #[arg(long, default_value_t = 2_000)]
    pub lease_ttl_ms: u64,
    /// Keep coordinator state in memory (default: a SQLite journal in a temporary directory).
    #[arg(long)]
    pub in_memory: bool,
    /// Measure against this running coordinator instead of one started in this process (for
    /// dispatch across a network; it must run with `--allow-noop-jobs`). Its CPU and memory
    /// are its own, so they are not reported, nor is the requeue time (it needs its own TTL).
    #[arg(long)]
    pub coordinator: Option<String>,
    /// With --coordinator: the file holding its submit token.
    #[arg(long, requires = "coordinator")]
    pub submit_token_file: Option<PathBuf>,
    /// With --coordinator: the file holding its worker token.
    #[arg(long, requires = "coordinator")]
    pub worker_token_file: Option<PathBuf>,
    /// With --coordinator: its frame cache as this process sees it (the simulated workers
    /// present its id when they register).
    #[arg(long, requires = "coordinator")]
    pub cache: Option<PathBuf>,
    /// Offered load (tasks/s over all workers) at which lease latency is measured: each
    /// simulated worker "renders" each no-op task for workers/rate seconds. Throughput is
    /// measured separately with workers that never pause (saturation).
    #[arg(long, default_value_t = 5000.0)]
    pub paced_rate: f64,
}

#[derive(Debug, serde::Serialize)]
struct DispatchFigures {
    workers: usize,
    tasks: u32,
    /// Saturated throughput (workers never pause).
    tasks_per_s: f64,
    /// Lease latency at the paced load.
    p50_ms: f64,
    p99_ms: f64,
    paced_rate: f64,
    paced_tasks_per_s: f64,
    complete_p50_ms: f64,
    complete_p99_ms: f64,
    saturated_p50_ms: f64,
    saturated_p99_ms: f64,
    coordinator_cpu_s: f64,
    coordinator_cpu_us_per_task: f64,
    /// Saturated throughput per coordinator CPU second (independent of other load).
    tasks_per_coordinator_cpu_s: f64,
    process_rss_mb: f64,
    journal: &'static str,
    requeue_after_death_ms: f64,
    lease_ttl_ms: u64,
}

/// CPU seconds used so far by this process's threads whose name starts with one of
/// `prefixes` (the coordinator's runtime and journal threads, not the simulated workers).
#[allow(unsafe_code)]
fn named_threads_cpu_seconds(prefixes: &[&str]) -> f64 {
    // SAFETY: sysconf only reads a system constant.
    let ticks = match unsafe { libc::sysconf(libc::_SC_CLK_TCK) } {
        t if t > 0 => t as f64,
        _ => 100.0, // Linux's USER_HZ
    };
    let mut total = 0.0;
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    for entry in dir.flatten() {
        let comm = std::fs::read_to_string(entry.path().join("comm")).unwrap_or_default();
        if !prefixes.iter().any(|p| comm.trim().starts_with(p)) {
            continue;
        }
        let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
        // Fields after the parenthesised name: state is field 3; utime 14, stime 15.
        if let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) {
            let f: Vec<&str> = rest.split_whitespace().collect();
            if f.len() > 12 {
                let ut: f64 = f[11].parse().unwrap_or(0.0);
                let st: f64 = f[12].parse().unwrap_or(0.0);
                total += (ut + st) / ticks;
            }
        }
    }
    total
}

fn rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

const NOOP_JOB: &str = "mode = \"noop\"\n";

type Jobs = JobServiceClient<InterceptedService<Channel, AttachToken>>;
type Workers = WorkerServiceClient<InterceptedService<Channel, AttachToken>>;

async fn connect(url: &str) -> anyhow::Result<Channel> {
    Ok(Channel::from_shared(url.to_string())?
        .tcp_nodelay(true)
        .connect()
        .await?)
}

/// A coordinator the simulated workers and the client talk to.
#[derive(Clone)]
struct Target {
    url: String,
    submit_token: Option<Secret>,
    worker_token: Option<Secret>,
    cache_id: String,
}

impl Target {
    /// A coordinator the bench started itself (no tokens).
    fn own(running: &RunningCoordinator) -> Target {
        Target {
            url: running.url(),
            submit_token: None,
            worker_token: None,
            cache_id: running.cache_id().to_string(),
        }
    }

    async fn jobs(&self) -> anyhow::Result<Jobs> {
        Ok(JobServiceClient::with_interceptor(
            connect(&self.url).await?,
            AttachToken::new(self.submit_token.as_ref())?,
        ))
    }
    async fn workers(&self) -> anyhow::Result<Workers> {
        Ok(WorkerServiceClient::with_interceptor(
            connect(&self.url).await?,
            AttachToken::new(self.worker_token.as_ref())?,
        ))
    }
}

/// The bench's own coordinator, on a free loopback port with its files in `dir`, accepting
/// its no-op jobs; `durable`: journalled in SQLite, else in memory.
fn own_config(dir: &Path, durable: bool) -> anyhow::Result<CoordinatorConfig> {
    Ok(CoordinatorConfig {
        listen: "127.0.0.1:0".parse()?,
        state_path: durable.then(|| dir.join("state.db")),
        cache_dir: dir.join("cache"),
        allow_noop_jobs: true,
        ..CoordinatorConfig::default()
    })
}

/// Where the bench runs: a coordinator of its own in this process, or a remote one.
enum Place<'a> {
    InProcess {
        coord: &'a tokio::runtime::Handle,
        in_memory: bool,
    },
    Remote(&'a Target),
}

async fn register(
    client: &mut Workers,
    name: String,
    cache_id: &str,
) -> anyhow::Result<(String, u64)> {
    let r = client
        .register(pb::RegisterRequest {
            hostname: name,
            threads: 1,
            capabilities: vec![pb::TaskKind::Noop as i32],
            cache_id: cache_id.to_string(),
            ..Default::default()
        })
        .await?
        .into_inner();
    Ok((r.worker_id, r.epoch))
}

struct RunFigures {
    tasks_per_s: f64,
    lease_ms: Vec<f64>,
    complete_ms: Vec<f64>,
    cpu_s: f64,
    rss_mb: f64,
}

async fn bench_one(
    place: &Place<'_>,
    workers: usize,
    tasks: u32,
    paced_rate: f64,
) -> anyhow::Result<DispatchFigures> {
    let sat = bench_run(place, workers, tasks, Duration::ZERO).await?;
    let think = Duration::from_secs_f64(workers as f64 / paced_rate);
    let paced = bench_run(place, workers, tasks, think).await?;
    let journal = match place {
        Place::InProcess {
            in_memory: true, ..
        } => "memory",
        Place::InProcess { .. } => "sqlite",
        Place::Remote(_) => "remote",
    };
    Ok(DispatchFigures {
        workers,
        tasks,
        tasks_per_s: sat.tasks_per_s,
        p50_ms: percentile(&paced.lease_ms, 0.5),
        p99_ms: percentile(&paced.lease_ms, 0.99),
        paced_rate,
        paced_tasks_per_s: paced.tasks_per_s,
        complete_p50_ms: percentile(&paced.complete_ms, 0.5),
        complete_p99_ms: percentile(&paced.complete_ms, 0.99),
        saturated_p50_ms: percentile(&sat.lease_ms, 0.5),
        saturated_p99_ms: percentile(&sat.lease_ms, 0.99),
        coordinator_cpu_s: sat.cpu_s,
        coordinator_cpu_us_per_task: sat.cpu_s / tasks as f64 * 1e6,
        tasks_per_coordinator_cpu_s: tasks as f64 / sat.cpu_s,
        process_rss_mb: sat.rss_mb.max(paced.rss_mb),
        journal,
        requeue_after_death_ms: f64::NAN,
        lease_ttl_ms: 0,
    })
}

async fn bench_run(
    place: &Place<'_>,
    workers: usize,
    tasks: u32,
    think: Duration,
) -> anyhow::Result<RunFigures> {
    match place {
        Place::Remote(target) => {
            let (tasks_per_s, lease_ms, complete_ms) =
                saturate(target, workers, tasks, think).await?;
            Ok(RunFigures {
                tasks_per_s,
                lease_ms,
                complete_ms,
                cpu_s: f64::NAN,
                rss_mb: f64::NAN,
            })
        }
        Place::InProcess { coord, in_memory } => {
            let dir = tempfile::tempdir()?;
            let config = own_config(dir.path(), !in_memory)?;
            let running = coord.spawn(start(config)).await??;
            let target = Target::own(&running);
            let cpu0 = named_threads_cpu_seconds(&["glimpse-coord", "glimpse-journal"]);
            let (tasks_per_s, lease_ms, complete_ms) =
                saturate(&target, workers, tasks, think).await?;
            let cpu = named_threads_cpu_seconds(&["glimpse-coord", "glimpse-journal"]) - cpu0;
            let rss = rss_mb();
            running.shutdown().await?;
            Ok(RunFigures {
                tasks_per_s,
                lease_ms,
                complete_ms,
                cpu_s: cpu,
                rss_mb: rss,
            })
        }
    }
}

/// `workers` simulated workers lease and complete the `tasks` no-op tasks of one job, each
/// "rendering" for `think`: (tasks per second, lease latencies, completion latencies in ms).
async fn saturate(
    target: &Target,
    workers: usize,
    tasks: u32,
    think: Duration,
) -> anyhow::Result<(f64, Vec<f64>, Vec<f64>)> {
    let mut jobs = target.jobs().await?;
    let mut clients = Vec::with_capacity(workers);
    for i in 0..workers {
        let mut c = target.workers().await?;
        let (id, epoch) = register(&mut c, format!("sim-{i}"), &target.cache_id).await?;
        clients.push((c, id, epoch));
    }
    let job_id = jobs
        .submit_job(pb::SubmitJobRequest {
            job_toml: format!("{NOOP_JOB}frames = {tasks}\n"),
            ..Default::default()
        })
        .await?
        .into_inner()
        .job_id;

    let done = Arc::new(AtomicU64::new(0));
    let finished = Arc::new(AtomicBool::new(false));
    let t0 = Instant::now();
    let mut handles = Vec::with_capacity(workers);
    for (mut c, worker_id, epoch) in clients {
        let done = done.clone();
        let finished = finished.clone();
        handles.push(tokio::spawn(async move {
            let mut lease_ms = Vec::new();
            let mut complete_ms = Vec::new();
            while !finished.load(Ordering::Relaxed) {
                let t = Instant::now();
                let r = c
                    .lease_task(pb::LeaseTaskRequest {
                        worker_id: worker_id.clone(),
                        epoch,
                        wait_ms: 200,
                        cache_free_bytes: u64::MAX,
                    })
                    .await?
                    .into_inner();
                let Some(task) = r.task else { continue };
                lease_ms.push(t.elapsed().as_secs_f64() * 1e3);
                if !think.is_zero() {
                    tokio::time::sleep(think).await;
                }
                let t = Instant::now();
                let accepted = c
                    .complete_task(pb::CompleteTaskRequest {
                        worker_id: worker_id.clone(),
                        epoch,
                        lease: Some(pb::LeaseRef {
                            lease_id: task.lease_id,
                            task_id: task.task_id,
                            attempt: task.attempt,
                        }),
                        ..Default::default()
                    })
                    .await?
                    .into_inner()
                    .accepted;
                complete_ms.push(t.elapsed().as_secs_f64() * 1e3);
                anyhow::ensure!(accepted, "a no-op completion was rejected");
                if done.fetch_add(1, Ordering::Relaxed) + 1 >= tasks as u64 {
                    finished.store(true, Ordering::Relaxed);
                }
            }
            anyhow::Ok((lease_ms, complete_ms))
        }));
    }
    let mut lease_ms = Vec::new();
    let mut complete_ms = Vec::new();
    let mut wall = None;
    for h in handles {
        let (l, c) = h.await??;
        if wall.is_none() && finished.load(Ordering::Relaxed) {
            wall = Some(t0.elapsed());
        }
        lease_ms.extend(l);
        complete_ms.extend(c);
    }
    let wall = wall.unwrap_or_else(|| t0.elapsed()).as_secs_f64();
    let status = jobs
        .get_job(pb::GetJobRequest { job_id })
        .await?
        .into_inner();
    anyhow::ensure!(
        status.state == pb::JobState::Succeeded as i32,
        "the no-op job did not succeed: {status:?}"
    );
    lease_ms.sort_by(f64::total_cmp);
    complete_ms.sort_by(f64::total_cmp);
    Ok((tasks as f64 / wall, lease_ms, complete_ms))
}

/// Time from a worker's last sign of life (it leased a task, then died: no heartbeat, no
/// completion) until another worker holds that task.
async fn requeue_after_death(
    coord: &tokio::runtime::Handle,
    ttl: Duration,
) -> anyhow::Result<Duration> {
    let dir = tempfile::tempdir()?;
    let config = CoordinatorConfig {
        lease_ttl: ttl,
        heartbeat_interval: ttl / 3,
        ..own_config(dir.path(), true)?
    };
    let running = coord.spawn(start(config)).await??;
    let target = Target::own(&running);
    let mut jobs = target.jobs().await?;
    let mut dying = target.workers().await?;
    let mut survivor = target.workers().await?;
    let (dying_id, dying_epoch) = register(&mut dying, "dying".into(), running.cache_id()).await?;
    let (surv_id, surv_epoch) =
        register(&mut survivor, "survivor".into(), running.cache_id()).await?;
    jobs.submit_job(pb::SubmitJobRequest {
        job_toml: format!("{NOOP_JOB}frames = 1\n"),
        ..Default::default()
    })
    .await?;
    let task = dying
        .lease_task(pb::LeaseTaskRequest {
            worker_id: dying_id,
            epoch: dying_epoch,
            wait_ms: 1000,
            cache_free_bytes: u64::MAX,
        })
        .await?
        .into_inner()
        .task
        .context("the dying worker got no task")?;
    let died = Instant::now();
    drop(dying);
    let deadline = died + ttl * 3 + Duration::from_secs(5);
    let requeued = loop {
        anyhow::ensure!(Instant::now() < deadline, "the task was never requeued");
        let r = survivor
            .lease_task(pb::LeaseTaskRequest {
                worker_id: surv_id.clone(),
                epoch: surv_epoch,
                wait_ms: 1000,
                cache_free_bytes: u64::MAX,
            })
            .await?
            .into_inner();
        if let Some(t) = r.task {
            anyhow::ensure!(t.task_id == task.task_id, "an unexpected task was leased");
            break died.elapsed();
        }
    };
    drop(jobs);
    drop(survivor);
    running.shutdown().await?;
    Ok(requeued)
}

pub fn run(args: BenchDispatchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.tasks > 0, "--tasks must be positive");
    anyhow::ensure!(args.paced_rate > 0.0, "--paced-rate must be positive");
    // The coordinator gets its own runtime (and named threads, so its CPU is measured apart
    // from the simulated workers'), both on this machine's cores.
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let coord_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .thread_name("glimpse-coord")
        .enable_all()
        .build()?;
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .thread_name("bench-client")
        .enable_all()
        .build()?;
    let coord = coord_rt.handle().clone();
    let ttl = Duration::from_millis(args.lease_ttl_ms);
    let remote = match &args.coordinator {
        None => None,
        Some(url) => {
            let token = |file: &Option<PathBuf>| file.as_deref().map(Secret::from_file).transpose();
            let cache_id = match &args.cache {
                Some(dir) => glimpse_common::cache::read_cache_id(dir)
                    .map_err(|e| anyhow::anyhow!("--cache: {e}"))?
                    .with_context(|| format!("--cache {}: no cache id in it", dir.display()))?,
                None => String::new(),
            };
            Some(Target {
                url: glimpse_common::rpc::normalize_url(url),
                submit_token: token(&args.submit_token_file)?,
                worker_token: token(&args.worker_token_file)?,
                cache_id,
            })
        }
    };
    let place = match &remote {
        Some(target) => Place::Remote(target),
        None => Place::InProcess {
            coord: &coord,
            in_memory: args.in_memory,
        },
    };
    let mut figures = client_rt.block_on(async {
        let mut all = Vec::new();
        for &w in &args.workers {
            anyhow::ensure!(w > 0, "--workers must be positive");
            let f = bench_one(&place, w, args.tasks, args.paced_rate).await?;
            if !args.json {
                println!(
                    "{:>5} workers: saturated {:>6.0} tasks/s (lease p50 {:.2} ms, p99 {:.2} ms; coordinator CPU {:.0} µs/task = {:.0} tasks per CPU-s)   at {:.0} tasks/s offered: {:.0} tasks/s, lease p50 {:.2} ms, p99 {:.2} ms, complete p50 {:.2} ms, p99 {:.2} ms   RSS {:.0} MB",
                    f.workers, f.tasks_per_s, f.saturated_p50_ms, f.saturated_p99_ms,
                    f.coordinator_cpu_us_per_task, f.tasks_per_coordinator_cpu_s, f.paced_rate,
                    f.paced_tasks_per_s, f.p50_ms, f.p99_ms, f.complete_p50_ms,
                    f.complete_p99_ms, f.process_rss_mb
                );
            }
            all.push(f);
        }
        anyhow::Ok(all)
    })?;
    // Against a remote coordinator the lease TTL is its own: not measured there.
    let requeue = match remote {
        Some(_) => None,
        None => Some(client_rt.block_on(requeue_after_death(&coord, ttl))?),
    };
    for f in &mut figures {
        f.requeue_after_death_ms = requeue.map_or(f64::NAN, |r| r.as_secs_f64() * 1e3);
        f.lease_ttl_ms = args.lease_ttl_ms;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&figures)?);
    } else {
        if let Some(requeue) = requeue {
            println!(
                "requeue after worker death: {:.0} ms with a {} ms lease TTL (target ≤ TTL + 1 s = {} ms)",
                requeue.as_secs_f64() * 1e3,
                args.lease_ttl_ms,
                args.lease_ttl_ms + 1000
            );
        }
        if let Some(f) = figures.iter().find(|f| f.workers == 100) {
            println!(
                "targets at 100 workers: ≥ 5000 tasks/s ({}), p99 < 5 ms ({})",
                if f.tasks_per_s >= 5000.0 {
                    "met"
                } else {
                    "missed"
                },
                if f.p99_ms < 5.0 { "met" } else { "missed" }
            );
        }
    }
    drop(client_rt);
    drop(coord_rt);
    Ok(())
}
