//! Shared helpers: an in-process coordinator on 127.0.0.1:0 and simulated workers (tonic
//! clients) that lease, heartbeat, complete and fail tasks like the real worker would.
#![allow(dead_code)]

use std::time::{Duration, Instant};

use glimpse_common::rpc::{AttachToken, Secret};
use glimpse_coordinator::server::{CoordinatorConfig, RunningCoordinator, start};
use glimpse_proto::pb;
use glimpse_proto::pb::job_service_client::JobServiceClient;
use glimpse_proto::pb::worker_service_client::WorkerServiceClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

pub type Jobs = JobServiceClient<InterceptedService<Channel, AttachToken>>;
pub type Workers = WorkerServiceClient<InterceptedService<Channel, AttachToken>>;

/// Upper bound on any wait in these tests (never reached when the code works).
pub const PATIENCE: Duration = Duration::from_secs(20);

pub fn config(dir: &std::path::Path) -> CoordinatorConfig {
    CoordinatorConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        state_path: Some(dir.join("state.db")),
        cache_dir: dir.join("cache"),
        lease_ttl: Duration::from_millis(1000),
        heartbeat_interval: Duration::from_millis(250),
        allow_noop_jobs: true,
        exposure_probe: Some(std::sync::Arc::new(
            glimpse_worker::render::exposure::RendererProbe,
        )),
        ..CoordinatorConfig::default()
    }
}

pub async fn boot(config: CoordinatorConfig) -> RunningCoordinator {
    start(config).await.expect("coordinator starts")
}

pub async fn channel(c: &RunningCoordinator) -> Channel {
    Channel::from_shared(c.url())
        .unwrap()
        .connect()
        .await
        .unwrap()
}

pub async fn jobs(c: &RunningCoordinator, token: Option<&str>) -> Jobs {
    JobServiceClient::with_interceptor(
        channel(c).await,
        AttachToken::new(token.map(Secret::new).as_ref()).unwrap(),
    )
}

pub async fn workers(c: &RunningCoordinator, token: Option<&str>) -> Workers {
    WorkerServiceClient::with_interceptor(
        channel(c).await,
        AttachToken::new(token.map(Secret::new).as_ref()).unwrap(),
    )
}

/// A small room with an area light (Wavefront OBJ), written once per test process.
fn box_scene() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let obj = "mtllib box.mtl\nv -1 0 -1\nv 1 0 -1\nv 1 0 1\nv -1 0 1\nv -1 2 -1\nv 1 2 -1\n\
                   v 1 2 1\nv -1 2 1\nv -0.3 1.98 -0.3\nv 0.3 1.98 -0.3\nv 0.3 1.98 0.3\nv -0.3 1.98 0.3\n\
                   o room\nusemtl white\nf 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nusemtl red\nf 1 5 8 4\n\
                   o light\nusemtl light\nf 9 10 11 12\n";
        let mtl = "newmtl white\nKd 0.7 0.7 0.7\nnewmtl red\nKd 0.7 0.1 0.1\nnewmtl light\nKd 0 0 0\nKe 12 12 12\n";
        std::fs::write(dir.path().join("box.obj"), obj).unwrap();
        std::fs::write(dir.path().join("box.mtl"), mtl).unwrap();
        dir
    })
    .path()
}

/// A `full` job of `frames` frames of the box scene (absolute scene path).
pub fn full_job(frames: u32) -> String {
    format!(
        "scene = {:?}\nmode = \"full\"\nframes = {frames}\nsize = [8, 8]\n\
         [camera]\nkeys = [ {{ t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 0.9, 0.0], fov_deg = 55 }},\n\
         {{ t = 1.0, from = [0.6, 1.1, 3.0], at = [0.0, 0.9, 0.0], fov_deg = 55 }} ]\n",
        box_scene().join("box.obj").display().to_string()
    )
}

pub fn noop_job(frames: u32) -> String {
    format!("mode = \"noop\"\nframes = {frames}\n")
}

pub async fn submit(jobs: &mut Jobs, toml: &str) -> String {
    jobs.submit_job(pb::SubmitJobRequest {
        job_toml: toml.to_string(),
        base_dir: "/work/jobs".into(),
        ..Default::default()
    })
    .await
    .expect("submit")
    .into_inner()
    .job_id
}

pub async fn job(jobs: &mut Jobs, id: &str) -> pb::JobStatus {
    jobs.get_job(pb::GetJobRequest { job_id: id.into() })
        .await
        .expect("get job")
        .into_inner()
}

/// Polls until the job is in `state` (bounded by [`PATIENCE`]).
pub async fn wait_state(jobs: &mut Jobs, id: &str, state: pb::JobState) -> pb::JobStatus {
    let deadline = Instant::now() + PATIENCE;
    loop {
        let s = job(jobs, id).await;
        if s.state == state as i32 {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "job {id} never reached {state:?}: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub struct SimWorker {
    pub client: Workers,
    pub id: String,
    pub epoch: u64,
    /// The coordinator's frame cache, where the simulated outputs are written.
    pub cache: std::path::PathBuf,
}

pub fn lease_ref(t: &pb::Task) -> pb::LeaseRef {
    pb::LeaseRef {
        lease_id: t.lease_id.clone(),
        task_id: t.task_id.clone(),
        attempt: t.attempt,
    }
}

impl SimWorker {
    pub async fn register(c: &RunningCoordinator, token: Option<&str>) -> SimWorker {
        SimWorker::register_named(c, token, "sim").await
    }

    pub async fn register_named(
        c: &RunningCoordinator,
        token: Option<&str>,
        hostname: &str,
    ) -> SimWorker {
        let mut client = workers(c, token).await;
        let r = client
            .register(pb::RegisterRequest {
                hostname: hostname.into(),
                threads: 1,
                capabilities: vec![pb::TaskKind::RayTrace as i32, pb::TaskKind::Noop as i32],
                cache_id: c.cache_id().to_string(),
                ..Default::default()
            })
            .await
            .expect("register")
            .into_inner();
        SimWorker {
            client,
            id: r.worker_id,
            epoch: r.epoch,
            cache: c.scheduler().policy().cache_dir.clone(),
        }
    }

    pub async fn try_lease(&mut self, wait_ms: u32) -> Option<pb::Task> {
        self.client
            .lease_task(pb::LeaseTaskRequest {
                worker_id: self.id.clone(),
                epoch: self.epoch,
                wait_ms,
                cache_free_bytes: u64::MAX,
            })
            .await
            .expect("lease")
            .into_inner()
            .task
    }

    /// Leases a task, waiting up to [`PATIENCE`].
    pub async fn lease(&mut self) -> pb::Task {
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(t) = self.try_lease(500).await {
                return t;
            }
            assert!(Instant::now() < deadline, "no task became available");
        }
    }

    pub async fn complete(&mut self, t: &pb::Task) -> bool {
        self.complete_as(t, self.epoch).await
    }

    pub async fn complete_as(&mut self, t: &pb::Task, epoch: u64) -> bool {
        self.write_outputs(t);
        self.complete_unwritten(t, epoch).await
    }

    /// What a worker does before it reports: a (tiny, black) frame under every output key.
    pub fn write_outputs(&self, t: &pb::Task) {
        use glimpse_common::cache::{CacheKey, FrameCache};
        let cache = FrameCache::open(&self.cache).unwrap();
        let camera = glimpse_common::camera::Camera::look_at(
            glam::DVec3::new(0.0, 0.0, 1.0),
            glam::DVec3::ZERO,
            glam::DVec3::Y,
            45.0,
            8,
            8,
        )
        .unwrap();
        for key in &t.output_keys {
            let key = CacheKey::parse(key).unwrap();
            if !cache.contains(&key) {
                cache
                    .put_frame(&key, &glimpse_common::frame::Frame::new(camera))
                    .unwrap();
            }
        }
    }

    /// A completion report without writing the outputs first (a worker that lies).
    pub async fn complete_unwritten(&mut self, t: &pb::Task, epoch: u64) -> bool {
        self.client
            .complete_task(pb::CompleteTaskRequest {
                worker_id: self.id.clone(),
                epoch,
                lease: Some(lease_ref(t)),
                output_keys: t.output_keys.clone(),
                result_json: format!(
                    r#"{{"outputs":{:?},"pixels_traced":64,"measures":{{}}}}"#,
                    t.output_keys
                ),
                metrics: Some(pb::TaskMetrics {
                    cpu_seconds: 0.01,
                    wall_seconds: 0.01,
                    ..Default::default()
                }),
            })
            .await
            .expect("complete")
            .into_inner()
            .accepted
    }

    pub async fn fail(&mut self, t: &pb::Task, worker_fault: bool) {
        self.client
            .fail_task(pb::FailTaskRequest {
                worker_id: self.id.clone(),
                epoch: self.epoch,
                lease: Some(lease_ref(t)),
                error: "simulated failure".into(),
                worker_fault,
                permanent: false,
            })
            .await
            .expect("fail");
    }

    pub async fn heartbeat(&mut self, leases: &[&pb::Task]) -> pb::HeartbeatResponse {
        self.client
            .heartbeat(pb::HeartbeatRequest {
                worker_id: self.id.clone(),
                epoch: self.epoch,
                leases: leases.iter().map(|t| lease_ref(t)).collect(),
                cache_free_bytes: u64::MAX,
            })
            .await
            .expect("heartbeat")
            .into_inner()
    }
}
