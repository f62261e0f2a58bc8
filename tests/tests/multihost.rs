//! Across machines for real: the compose deployment (`deploy/compose.yaml`) runs as separate
//! containers — a coordinator and several workers, each with its own address on the project's
//! private network — with the frame cache on a volume they share (the stand-in for NFS) and the
//! jobs submitted from the host. The image comes from `deploy/ci-image.sh` (no registry: the
//! built binaries and their libraries, imported). Each case compares the frames with a
//! single-host run of the same job, bit for bit:
//!
//! - a walkthrough job and a dynamic job complete across three workers;
//! - `docker kill` of a worker mid-job; the job completes on the others;
//! - a worker cut off by `docker network disconnect` past its lease: its task is requeued, its
//!   late completion is fenced off when it reconnects, every frame is committed once;
//! - the coordinator container killed and started again on its state volume;
//! - a worker added while the job runs (`--scale worker=3`) takes tasks;
//! - dispatch throughput from a client container across the network, against loopback in one
//!   process (`glimpse bench dispatch --coordinator`; printed, not a target).
//!
//! Skipped, saying so, when no Docker daemon answers or no Compose tool is installed. The cases
//! take turns: the deployment publishes fixed host ports (50051, 9100).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use glimpse_common::frame::Frame;
use glimpse_proto::pb;
use glimpse_tests::*;

const TIMEOUT: Duration = Duration::from_secs(180);
const LEASE_TTL_MS: u64 = 3000;
const IMAGE: &str = "glimpse:ci";

/// One deployment at a time (fixed host ports).
static TURN: Mutex<()> = Mutex::new(());

fn run(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"))
}

fn ok(cmd: &mut Command) -> String {
    let out = run(cmd);
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `docker compose` (v2) or `docker-compose` (v1), whichever is installed.
fn compose_tool() -> Option<Vec<String>> {
    let works = |args: &[&str]| {
        Command::new(args[0])
            .args(&args[1..])
            .arg("version")
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if works(&["docker", "compose"]) {
        Some(vec!["docker".into(), "compose".into()])
    } else if works(&["docker-compose"]) {
        Some(vec!["docker-compose".into()])
    } else {
        None
    }
}

/// The Compose tool, the Docker daemon and the image, or why the cases are skipped.
fn prerequisites() -> Result<Vec<String>, String> {
    static READY: std::sync::OnceLock<Result<Vec<String>, String>> = std::sync::OnceLock::new();
    READY
        .get_or_init(|| {
            let daemon = Command::new("docker")
                .arg("info")
                .output()
                .is_ok_and(|o| o.status.success());
            if !daemon {
                return Err("no Docker daemon answers (`docker info` failed)".into());
            }
            let tool = compose_tool().ok_or("neither `docker compose` nor `docker-compose`")?;
            let bin_dir = binaries().glimpse.parent().unwrap().to_path_buf();
            ok(Command::new(repo().join("deploy/ci-image.sh"))
                .arg(&bin_dir)
                .arg(IMAGE));
            Ok(tool)
        })
        .clone()
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs `case` with the Compose tool, or says why it is skipped.
fn with_docker(name: &str, case: impl FnOnce(Vec<String>)) {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    match prerequisites() {
        Ok(tool) => case(tool),
        Err(why) => eprintln!("multihost {name}: skipped: {why}"),
    }
}

/// A running deployment: `deploy/compose.yaml` plus an override that points it at the CI
/// image, this test's folders and a short lease.
struct Cluster {
    tool: Vec<String>,
    project: String,
    dir: tempfile::TempDir,
    submit_token: String,
}

impl Cluster {
    /// Starts the coordinator and `workers` workers; `worker_env` is added to the workers'.
    fn up(tool: Vec<String>, name: &str, workers: usize, worker_env: &[(&str, &str)]) -> Cluster {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("secrets")).unwrap();
        let submit_token = format!("submit-{name}-{}", std::process::id());
        std::fs::write(root.join("secrets/submit-token"), &submit_token).unwrap();
        std::fs::write(root.join("secrets/worker-token"), format!("worker-{name}")).unwrap();
        for d in ["cache", "job"] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        // The coordinator's command is the deployment's, with a short lease for the faults.
        let base: serde_json::Value = serde_saphyr::from_str(
            &std::fs::read_to_string(repo().join("deploy/compose.yaml")).unwrap(),
        )
        .expect("deploy/compose.yaml is YAML");
        let mut command: Vec<serde_json::Value> = base["services"]["coordinator"]["command"]
            .as_array()
            .unwrap()
            .clone();
        for flag in [
            // The dispatch benchmark's empty jobs.
            "--allow-noop-jobs".to_string(),
            "--lease-ttl-ms".to_string(),
            LEASE_TTL_MS.to_string(),
            "--heartbeat-ms".to_string(),
            (LEASE_TTL_MS / 6).to_string(),
        ] {
            command.push(flag.into());
        }
        let mounts = serde_json::json!([
            format!("{}:/cache", root.join("cache").display()),
            format!("{}:/job:ro", root.join("job").display()),
        ]);
        let mut env = serde_json::Map::new();
        env.insert("GLIMPSE_WORKER_THREADS".into(), "1".into());
        for (k, v) in worker_env {
            env.insert(k.to_string(), v.to_string().into());
        }
        let overlay = serde_json::json!({
            "version": "3.8",
            "services": {
                "coordinator": {"image": IMAGE, "command": command, "volumes": mounts},
                "worker": {"image": IMAGE, "volumes": mounts, "environment": env},
            }
        });
        // Written as JSON, which is YAML too.
        std::fs::write(
            root.join("ci-override.yaml"),
            serde_json::to_string_pretty(&overlay).unwrap(),
        )
        .unwrap();
        let cluster = Cluster {
            tool,
            project: format!("glimpse-ci-{name}-{}", std::process::id()),
            dir,
            submit_token,
        };
        cluster.compose(&["up", "-d", "--scale", &format!("worker={workers}")]);
        cluster
    }

    fn compose(&self, args: &[&str]) -> String {
        let mut cmd = Command::new(&self.tool[0]);
        cmd.args(&self.tool[1..])
            .arg("-f")
            .arg(repo().join("deploy/compose.yaml"))
            .arg("-f")
            .arg(self.dir.path().join("ci-override.yaml"))
            .arg("--project-directory")
            .arg(self.dir.path())
            .arg("-p")
            .arg(&self.project);
        ok(cmd.args(args))
    }

    fn job_dir(&self) -> PathBuf {
        self.dir.path().join("job")
    }

    fn cache(&self) -> PathBuf {
        self.dir.path().join("cache")
    }

    fn network(&self) -> String {
        format!("{}_default", self.project)
    }

    fn client(&self) -> JobClient {
        job_client("http://127.0.0.1:50051", Some(&self.submit_token))
    }

    /// Container ids of `service`, in creation order.
    fn containers(&self, service: &str) -> Vec<String> {
        self.compose(&["ps", "-q", service])
            .lines()
            .map(str::to_string)
            .filter(|l| !l.is_empty())
            .collect()
    }

    /// The container whose host name (its short id) a worker registered with.
    fn container_of(&self, hostname: &str) -> String {
        self.containers("worker")
            .into_iter()
            .find(|id| id.starts_with(hostname))
            .unwrap_or_else(|| panic!("no worker container for host {hostname}"))
    }

    fn logs(&self, container: &str) -> String {
        let out = run(Command::new("docker").args(["logs", container]));
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let mut cmd = Command::new(&self.tool[0]);
        cmd.args(&self.tool[1..])
            .arg("-f")
            .arg(repo().join("deploy/compose.yaml"))
            .arg("-f")
            .arg(self.dir.path().join("ci-override.yaml"))
            .arg("--project-directory")
            .arg(self.dir.path())
            .arg("-p")
            .arg(&self.project)
            .args(["down", "-v", "--remove-orphans", "-t", "2"]);
        let _ = cmd.output();
    }
}

/// The frames of `job_toml` rendered on this host by one local worker.
async fn single_host(job_toml: &str, write_scene: impl FnOnce(&Path)) -> Vec<Frame> {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    std::fs::create_dir_all(&job_dir).unwrap();
    write_scene(&job_dir);
    let options = CoordinatorOptions::in_dir(tmp.path());
    let coordinator = Coordinator::start(options.clone(), tmp.path(), "reference").unwrap();
    let _worker = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        tmp.path(),
        "reference-worker",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let id = client
        .submit_job(submit_request(job_toml, &job_dir, "reference"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &id, TIMEOUT).await.unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    read_frames(&options.cache, &status).unwrap()
}

/// Submits `job_toml` to the cluster (scene under `/job`, as the containers see it).
async fn submit_to(cluster: &Cluster, client: &mut JobClient, job_toml: &str, key: &str) -> String {
    let deadline = Instant::now() + TIMEOUT;
    loop {
        let request = pb::SubmitJobRequest {
            job_toml: job_toml.into(),
            base_dir: "/job".into(),
            idempotency_key: key.into(),
            name: key.into(),
            ..Default::default()
        };
        match client.submit_job(request).await {
            Ok(r) => return r.into_inner().job_id,
            // The coordinator container may still be starting.
            Err(status) if status.code() == tonic::Code::Unavailable => {
                assert!(Instant::now() < deadline, "{status:?}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(status) => panic!("submit to {}: {status:?}", cluster.project),
        }
    }
}

fn assert_identical(frames: &[Frame], reference: &[Frame], what: &str) {
    assert_eq!(frames.len(), reference.len(), "{what}");
    for (i, (a, b)) in frames.iter().zip(reference).enumerate() {
        assert!(
            frames_identical(a, b),
            "{what}: frame {i} differs from the single-host run"
        );
    }
}

/// Waits until the job's status satisfies `done`, then returns it.
async fn wait_until(
    client: &mut JobClient,
    id: &str,
    done: impl FnMut(&pb::JobStatus) -> bool,
) -> pb::JobStatus {
    wait_job_until(client, id, TIMEOUT, done).await.unwrap()
}

async fn finished(client: &mut JobClient, id: &str) -> pb::JobStatus {
    let status = wait_job_end(client, id, TIMEOUT).await.unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    status
}

fn box_job(frames: u32) -> String {
    full_job_toml(frames, 32, 24, 2)
}

fn walkthrough_job() -> String {
    "scene = \"box.obj\"\nmode = \"walkthrough\"\nframes = 9\nfps = 9\nsize = [48, 32]\n\
     seed = 7\n[camera]\nkeys = [\n  { t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 0.9, 0.0], \
     fov_deg = 55 },\n  { t = 1.0, from = [0.6, 1.1, 3.0], at = [0.0, 0.9, 0.0], fov_deg = 55 },\n]\n\
     [render]\nspp = 2\n[quality]\ninitial_segment = 5\nantialias = true\n"
        .to_string()
}

fn dynamic_job() -> String {
    "scene = \"room-dynamic.gltf\"\nmode = \"dynamic\"\nframes = 4\nfps = 2\nsize = [48, 36]\n\
     seed = 5\n[render]\nspp = 1\n[photons]\ninitial_per_frame = 2000\nbatch_size = 500\n\
     max_doublings = 1\n"
        .to_string()
}

fn write_box(dir: &Path) {
    write_box_job(dir, "");
}

fn write_room(dir: &Path) {
    glimpse_common::example::write_room_dynamic(dir).unwrap();
}

#[test]
fn walkthrough_and_dynamic_jobs_complete_across_three_worker_containers() {
    with_docker("modes", |tool| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let walk_ref = rt.block_on(single_host(&walkthrough_job(), write_box));
        let dyn_ref = rt.block_on(single_host(&dynamic_job(), write_room));
        let cluster = Cluster::up(tool, "modes", 3, &[]);
        write_box(&cluster.job_dir());
        write_room(&cluster.job_dir());
        rt.block_on(async {
            let mut client = cluster.client();
            let walk = submit_to(&cluster, &mut client, &walkthrough_job(), "walk").await;
            let status = finished(&mut client, &walk).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &walk_ref,
                "walkthrough",
            );
            let dynamic = submit_to(&cluster, &mut client, &dynamic_job(), "dyn").await;
            let status = finished(&mut client, &dynamic).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &dyn_ref,
                "dynamic",
            );
            // The work was shared: more than one container completed tasks.
            let ws = workers(&mut client).await.unwrap();
            let busy = ws.iter().filter(|w| w.tasks_completed > 0).count();
            assert!(
                busy >= 2,
                "only {busy} of {} workers worked: {ws:?}",
                ws.len()
            );
            assert_eq!(ws.len(), 3, "{ws:?}");
            // Each container has its own address on the project network.
            let addresses: std::collections::BTreeSet<&str> =
                ws.iter().map(|w| w.address.as_str()).collect();
            assert_eq!(addresses.len(), 3, "{ws:?}");
            assert!(
                ws.iter()
                    .all(|w| !w.address.is_empty() && w.address != "127.0.0.1"),
                "{ws:?}"
            );
        });
    });
}

#[test]
fn a_killed_worker_container_loses_nothing() {
    with_docker("kill", |tool| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let job = box_job(12);
        let reference = rt.block_on(single_host(&job, write_box));
        let cluster = Cluster::up(tool, "kill", 3, &[("GLIMPSE_FAULT_BAND_DELAY_MS", "200")]);
        write_box(&cluster.job_dir());
        rt.block_on(async {
            let mut client = cluster.client();
            wait_workers(&mut client, 3, TIMEOUT).await.unwrap();
            let id = submit_to(&cluster, &mut client, &job, "kill").await;
            // Strike a worker that holds a task.
            let (victim, task) = loop {
                let ws = workers(&mut client).await.unwrap();
                if let Some(w) = ws.iter().find(|w| !w.running_task_ids.is_empty()) {
                    break (w.hostname.clone(), w.running_task_ids[0].clone());
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            };
            ok(Command::new("docker").args(["kill", &cluster.container_of(&victim)]));
            let killed = Instant::now();
            // Its task runs elsewhere within about one lease.
            let moved = loop {
                let ws = workers(&mut client).await.unwrap();
                let elsewhere = ws
                    .iter()
                    .any(|w| w.hostname != victim && w.running_task_ids.contains(&task));
                let status = client
                    .get_job(pb::GetJobRequest { job_id: id.clone() })
                    .await
                    .unwrap()
                    .into_inner();
                if elsewhere || status.state == pb::JobState::Succeeded as i32 {
                    break killed.elapsed();
                }
                assert!(killed.elapsed() < TIMEOUT, "the task never moved");
                tokio::time::sleep(Duration::from_millis(20)).await;
            };
            eprintln!(
                "multihost kill: the dead worker's task ran elsewhere {:.2} s after the kill \
                 (lease TTL {:.1} s)",
                moved.as_secs_f64(),
                LEASE_TTL_MS as f64 / 1000.0
            );
            let status = finished(&mut client, &id).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &reference,
                "after a kill",
            );
        });
    });
}

#[test]
fn a_partitioned_worker_is_fenced_off_and_nothing_is_duplicated() {
    with_docker("partition", |tool| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let job = box_job(12);
        let reference = rt.block_on(single_host(&job, write_box));
        let cluster = Cluster::up(
            tool,
            "partition",
            3,
            &[("GLIMPSE_FAULT_BAND_DELAY_MS", "300")],
        );
        write_box(&cluster.job_dir());
        rt.block_on(async {
            let mut client = cluster.client();
            wait_workers(&mut client, 3, TIMEOUT).await.unwrap();
            let id = submit_to(&cluster, &mut client, &job, "partition").await;
            let cut = loop {
                let ws = workers(&mut client).await.unwrap();
                if let Some(w) = ws.iter().find(|w| !w.running_task_ids.is_empty()) {
                    break w.hostname.clone();
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            };
            let container = cluster.container_of(&cut);
            ok(Command::new("docker").args([
                "network",
                "disconnect",
                "-f",
                &cluster.network(),
                &container,
            ]));
            // Past its lease: the coordinator gives its task to another worker.
            tokio::time::sleep(Duration::from_millis(LEASE_TTL_MS * 2)).await;
            let ws = workers(&mut client).await.unwrap();
            let seen = ws.iter().find(|w| w.hostname == cut).unwrap();
            assert!(
                seen.running_task_ids.is_empty(),
                "the cut-off worker still holds {:?}",
                seen.running_task_ids
            );
            ok(Command::new("docker").args(["network", "connect", &cluster.network(), &container]));
            let status = finished(&mut client, &id).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &reference,
                "after a partition",
            );
            // Every frame committed once: the late completion was not counted.
            assert_eq!(total_completed(&mut client).await.unwrap(), 12);
            // The reconnected worker's late report is refused (or its lease revoked first).
            let fenced = |log: &str| {
                ["no longer ours", "lease unknown", "revoked", "abandoning"]
                    .iter()
                    .any(|m| log.contains(m))
            };
            let deadline = Instant::now() + Duration::from_secs(60);
            let mut log = cluster.logs(&container);
            while !fenced(&log) && Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(250)).await;
                log = cluster.logs(&container);
            }
            assert!(
                fenced(&log),
                "the reconnected worker's late work was not fenced off:\n{log}"
            );
        });
    });
}

#[test]
fn the_coordinator_container_restarts_on_its_state_volume() {
    with_docker("restart", |tool| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let job = box_job(12);
        let reference = rt.block_on(single_host(&job, write_box));
        let cluster = Cluster::up(
            tool,
            "restart",
            3,
            &[("GLIMPSE_FAULT_BAND_DELAY_MS", "100")],
        );
        write_box(&cluster.job_dir());
        rt.block_on(async {
            let mut client = cluster.client();
            let id = submit_to(&cluster, &mut client, &job, "restart").await;
            wait_until(&mut client, &id, |s| s.frames_done >= 3).await;
            let coordinator = cluster.containers("coordinator").remove(0);
            ok(Command::new("docker").args(["kill", &coordinator]));
            cluster.compose(&["up", "-d", "--no-recreate", "coordinator"]);
            let mut client = cluster.client();
            let status = finished(&mut client, &id).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &reference,
                "after a coordinator restart",
            );
            // The job may have finished before the kill landed: the workers reconnect on
            // their own schedule (backoff), so wait for them rather than sample once.
            let deadline = std::time::Instant::now() + TIMEOUT;
            let ws = loop {
                let ws = workers(&mut client).await.unwrap();
                if ws.iter().filter(|w| w.alive).count() == 3
                    || std::time::Instant::now() > deadline
                {
                    break ws;
                }
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            };
            assert_eq!(
                ws.iter().filter(|w| w.alive).count(),
                3,
                "not every worker came back: {ws:?}"
            );
        });
    });
}

#[test]
fn a_worker_container_added_mid_job_takes_tasks() {
    with_docker("scale", |tool| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let job = box_job(24);
        let reference = rt.block_on(single_host(&job, write_box));
        let cluster = Cluster::up(tool, "scale", 2, &[("GLIMPSE_FAULT_BAND_DELAY_MS", "200")]);
        write_box(&cluster.job_dir());
        rt.block_on(async {
            let mut client = cluster.client();
            let id = submit_to(&cluster, &mut client, &job, "scale").await;
            wait_until(&mut client, &id, |s| s.frames_done >= 2).await;
            let before: Vec<String> = workers(&mut client)
                .await
                .unwrap()
                .into_iter()
                .map(|w| w.hostname)
                .collect();
            cluster.compose(&["up", "-d", "--no-recreate", "--scale", "worker=3"]);
            let status = finished(&mut client, &id).await;
            assert_identical(
                &read_frames(&cluster.cache(), &status).unwrap(),
                &reference,
                "with a worker added",
            );
            let ws = workers(&mut client).await.unwrap();
            let newcomer = ws
                .iter()
                .find(|w| !before.contains(&w.hostname))
                .unwrap_or_else(|| panic!("no new worker registered: {ws:?}"));
            assert!(
                newcomer.tasks_completed > 0,
                "the added worker took no task: {newcomer:?}"
            );
        });
    });
}

/// `glimpse bench dispatch --json` output: tasks per second of its first configuration.
fn saturated_tasks_per_s(json: &str) -> f64 {
    let v: serde_json::Value = serde_json::from_str(json)
        .unwrap_or_else(|e| panic!("bench dispatch printed no JSON ({e}):\n{json}"));
    v[0]["tasks_per_s"].as_f64().unwrap()
}

#[test]
fn dispatch_across_the_container_network_against_loopback() {
    with_docker("dispatch", |tool| {
        let cluster = Cluster::up(tool, "dispatch", 0, &[]);
        let args = ["--workers", "10", "--tasks", "2000", "--json"];
        // The simulated workers in a container of their own on the project network.
        let root = cluster.dir.path();
        let remote = ok(Command::new("docker")
            .args([
                "run",
                "--rm",
                "--network",
                &cluster.network(),
                "-v",
                &format!("{}:/cache:ro", root.join("cache").display()),
                "-v",
                &format!("{}:/secrets:ro", root.join("secrets").display()),
                IMAGE,
                "bench",
                "dispatch",
                "--coordinator",
                "http://coordinator:50051",
                "--submit-token-file",
                "/secrets/submit-token",
                "--worker-token-file",
                "/secrets/worker-token",
                "--cache",
                "/cache",
            ])
            .args(args));
        let local = ok(Command::new(&binaries().glimpse)
            .args(["bench", "dispatch"])
            .args(args));
        let (across, loopback) = (
            saturated_tasks_per_s(&remote),
            saturated_tasks_per_s(&local),
        );
        assert!(across > 0.0 && loopback > 0.0);
        eprintln!(
            "multihost dispatch: 10 workers, saturated: {across:.0} tasks/s across the container \
             network, {loopback:.0} tasks/s on loopback in one process ({:.2}×)",
            across / loopback
        );
    });
}
