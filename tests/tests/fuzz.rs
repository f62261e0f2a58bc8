//! Fuzz targets, run on stable Rust as ordinary tests: each target takes seeds (the committed
//! corpus in `tests/fuzz/corpus/<target>/`, the repository's examples, and `../shared/scenes`
//! when it is there), mutates them (bit flips, byte and token edits, numbers swapped for
//! awkward ones, splices of two seeds) and feeds every input to the code under test, which
//! must answer with a value or an error and never panic, hang or abort.
//!
//! Targets: the glTF loader, the OBJ and MTL loaders, the job TOML parser and validator, the
//! EXR frame reader, and the gRPC boundary of a real in-process coordinator (protobuf
//! requests decoded from mutated bytes, sent to every worker and job RPC).
//!
//! `GLIMPSE_FUZZ_ITERATIONS` sets the inputs per target (default 5,000: CI's bounded run) and
//! `GLIMPSE_FUZZ_SEED` the mutation seed. A longer run is one command, documented in
//! docs/fuzzing.md:
//! `GLIMPSE_FUZZ_ITERATIONS=200000 cargo test --release -p glimpse-tests --test fuzz`.
//! An input that panics is written to `target/fuzz-findings/<target>/` and fails the test.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use glimpse_common::rng::Pcg32;
use glimpse_proto::pb;
use prost::Message;

fn iterations() -> usize {
    std::env::var("GLIMPSE_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5000)
}

fn seed() -> u64 {
    std::env::var("GLIMPSE_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x5eed)
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Seeds: the committed corpus of `target`, then `extra` files (missing ones skipped).
fn seeds(target: &str, extra: &[PathBuf]) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let dir = repo().join("tests/fuzz/corpus").join(target);
    if let Ok(entries) = std::fs::read_dir(&dir) {
        let mut paths: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        paths.sort();
        out.extend(paths.iter().filter_map(|p| std::fs::read(p).ok()));
    }
    out.extend(extra.iter().filter_map(|p| std::fs::read(p).ok()));
    assert!(!out.is_empty(), "no seeds for {target}");
    out
}

/// Files under `dir` (recursively) whose name ends with one of `exts`.
fn files(dir: &Path, exts: &[&str]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files(&p, exts));
        } else if exts
            .iter()
            .any(|x| p.to_string_lossy().to_ascii_lowercase().ends_with(x))
        {
            out.push(p);
        }
    }
    out.sort();
    out
}

fn shared_scenes() -> PathBuf {
    glimpse_common::shared_dir::shared_scenes_dir()
}

const AWKWARD_NUMBERS: &[&str] = &[
    "0",
    "-0",
    "-1",
    "1e309",
    "-1e309",
    "nan",
    "inf",
    "4294967295",
    "4294967296",
    "18446744073709551616",
    "1e-320",
    "3.4e38",
    "2147483648",
    "99999999",
    "0.5",
    "",
];

/// A deterministic mutator over a set of seeds.
struct Mutator {
    rng: Pcg32,
    seeds: Vec<Vec<u8>>,
}

impl Mutator {
    fn new(seeds: Vec<Vec<u8>>, stream: u64) -> Mutator {
        Mutator {
            rng: Pcg32::new(seed(), stream),
            seeds,
        }
    }

    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.rng.next_u32() as usize) % n
        }
    }

    /// The next input: a seed (the first rounds: each seed as it is) with 1–8 mutations.
    fn next(&mut self, round: usize) -> Vec<u8> {
        let n = self.seeds.len();
        if round < n {
            return self.seeds[round].clone();
        }
        let pick = self.below(n);
        let mut data = self.seeds[pick].clone();
        let edits = 1 + self.below(8);
        for _ in 0..edits {
            self.mutate(&mut data);
        }
        data
    }

    fn mutate(&mut self, data: &mut Vec<u8>) {
        let len = data.len();
        match self.below(9) {
            // Flip a bit.
            0 if len > 0 => {
                let i = self.below(len);
                data[i] ^= 1 << self.below(8);
            }
            // Set a byte to an edge value.
            1 if len > 0 => {
                let i = self.below(len);
                data[i] = [0u8, 0xff, 0x7f, 0x80, b'"', b'\n', b'[', b'{'][self.below(8)];
            }
            // Delete a range.
            2 if len > 0 => {
                let a = self.below(len);
                let b = (a + 1 + self.below(64)).min(len);
                data.drain(a..b);
            }
            // Duplicate a range.
            3 if len > 0 => {
                let a = self.below(len);
                let b = (a + 1 + self.below(64)).min(len);
                let chunk = data[a..b].to_vec();
                let at = self.below(len + 1);
                data.splice(at..at, chunk);
            }
            // Replace a number (an ASCII digit run) with an awkward one.
            4 | 5 => {
                let digits: Vec<usize> = (0..len).filter(|&i| data[i].is_ascii_digit()).collect();
                if digits.is_empty() {
                    return;
                }
                let start = digits[self.below(digits.len())];
                let mut end = start;
                while end < len && (data[end].is_ascii_digit() || b".-eE+".contains(&data[end])) {
                    end += 1;
                }
                let with = AWKWARD_NUMBERS[self.below(AWKWARD_NUMBERS.len())];
                data.splice(start..end, with.bytes());
            }
            // Drop a whole line (a field, a statement).
            6 => {
                let lines: Vec<usize> = (0..len).filter(|&i| data[i] == b'\n').collect();
                if lines.len() < 2 {
                    return;
                }
                let k = self.below(lines.len() - 1);
                data.drain(lines[k]..lines[k + 1]);
            }
            // Splice in a piece of another seed.
            7 => {
                let pick = self.below(self.seeds.len());
                let other = self.seeds[pick].clone();
                if other.is_empty() {
                    return;
                }
                let a = self.below(other.len());
                let b = (a + 1 + self.below(256)).min(other.len());
                let at = self.below(len + 1);
                data.splice(at..at, other[a..b].iter().copied());
            }
            // Truncate.
            _ if len > 0 => data.truncate(self.below(len)),
            _ => {}
        }
    }
}

/// The text a panic was raised with.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default()
}

/// Runs `target` on `iterations()` mutated inputs; a panic saves the input and fails.
fn fuzz(name: &str, seeds: Vec<Vec<u8>>, stream: u64, mut target: impl FnMut(&[u8])) {
    let mut mutator = Mutator::new(seeds, stream);
    let n = iterations();
    for round in 0..n {
        let input = mutator.next(round);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(&input)));
        if let Err(panic) = outcome {
            let why = panic_message(panic.as_ref());
            let dir = repo().join("target/fuzz-findings").join(name);
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join(format!("{}", blake3::hash(&input).to_hex()));
            std::fs::write(&path, &input).unwrap();
            panic!(
                "{name}: input {round} panicked ({why}); saved as {}",
                path.display()
            );
        }
    }
    eprintln!("{name}: {n} inputs, no panic");
}

/// The panic hook is process-wide: the targets take turns, each with its own hook.
static HOOK: Mutex<()> = Mutex::new(());

/// Runs `f` with a silent panic hook: panics the loaders catch themselves (and turn into
/// errors) would otherwise print for every such input.
fn quietly(f: impl FnOnce()) {
    let _turn = HOOK.lock().unwrap_or_else(|e| e.into_inner());
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    if let Err(panic) = outcome {
        // The silent hook swallowed the finding's own message: show it.
        eprintln!("{}", panic_message(panic.as_ref()));
        std::panic::resume_unwind(panic);
    }
}

#[test]
fn fuzz_gltf_loader() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // The example scenes' buffers sit beside the input, so their seeds resolve.
    for bin in files(&repo().join("examples/scenes"), &[".bin"]) {
        std::fs::copy(&bin, dir.join(bin.file_name().unwrap())).unwrap();
    }
    let mut extra = files(&repo().join("examples/scenes"), &[".gltf"]);
    extra.extend(files(&shared_scenes(), &[".gltf", ".glb"]));
    let scene = dir.join("scene.gltf");
    let glb = dir.join("scene.glb");
    quietly(|| {
        fuzz("gltf", seeds("gltf", &extra), 1, |input| {
            let path = if input.starts_with(b"glTF") {
                &glb
            } else {
                &scene
            };
            std::fs::write(path, input).unwrap();
            let options = glimpse_common::scene::LoadOptions {
                default_light: true,
                ..Default::default()
            };
            let _ = glimpse_common::gltf_loader::load_with_animation(path, &options);
        })
    });
}

#[test]
fn fuzz_obj_and_mtl_loaders() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut objs = files(&shared_scenes(), &[".obj"]);
    objs.truncate(4);
    let mtls = files(&shared_scenes(), &[".mtl"]);
    let obj = dir.join("scene.obj");
    let mtl = dir.join("scene.mtl");
    let options = glimpse_common::scene::LoadOptions {
        default_light: true,
        ..Default::default()
    };
    quietly(|| {
        // The OBJ mutated, its MTL fixed…
        std::fs::copy(repo().join("tests/fuzz/corpus/mtl/lights.mtl"), &mtl).unwrap();
        fuzz("obj", seeds("obj", &objs), 2, |input| {
            let mut text = b"mtllib scene.mtl\n".to_vec();
            text.extend_from_slice(input);
            std::fs::write(&obj, &text).unwrap();
            let _ = glimpse_common::obj_loader::load(&obj, &options);
        });
        // …and the MTL mutated under a fixed OBJ.
        std::fs::copy(repo().join("tests/fuzz/corpus/obj/quad.obj"), &obj).unwrap();
        fuzz("mtl", seeds("mtl", &mtls), 3, |input| {
            std::fs::write(&mtl, input).unwrap();
            let _ = glimpse_common::obj_loader::load(&obj, &options);
        });
    });
}

#[test]
fn fuzz_job_parser_and_validator() {
    let mut extra = files(&repo().join("examples"), &[".toml"]);
    extra.sort();
    let path = repo().join("examples/fuzz-job.toml");
    quietly(|| {
        fuzz("job", seeds("job", &extra), 4, |input| {
            let text = String::from_utf8_lossy(input);
            // The coordinator's check is the job model's parser (JobSpec::parse) and more.
            let _ = glimpse_coordinator::jobspec::validate(&text, &path);
        })
    });
}

#[test]
fn fuzz_exr_frame_reader() {
    let tmp = tempfile::tempdir().unwrap();
    let frame_path = tmp.path().join("frame.exr");
    let camera = glimpse_common::camera::Camera::look_at(
        glam::DVec3::new(0.0, 1.0, 3.0),
        glam::DVec3::ZERO,
        glam::DVec3::Y,
        40.0,
        7,
        5,
    )
    .unwrap();
    let mut frame = glimpse_common::frame::Frame::new(camera);
    for (i, px) in frame.radiance.iter_mut().enumerate() {
        *px = [i as f32 * 0.1, f32::MAX, -0.0];
    }
    glimpse_common::frame_io::write_exr(&frame_path, &frame).unwrap();
    let rgb_path = tmp.path().join("rgb.exr");
    exr::prelude::write_rgb_file(&rgb_path, 6, 4, |x, y| (x as f32, y as f32, 0.5f32)).unwrap();
    let input_path = tmp.path().join("input.exr");
    quietly(|| {
        fuzz(
            "exr",
            seeds("exr", &[frame_path.clone(), rgb_path.clone()]),
            5,
            |input| {
                let _ = glimpse_common::frame_io::decode_exr(&input_path, input);
                std::fs::write(&input_path, input).unwrap();
                let _ = glimpse_common::frame_io::read_exr_rgb(&input_path);
            },
        )
    });
}

/// Protobuf encodings of well-formed requests, the seeds of the RPC target.
fn request_seeds(job_toml: &str) -> Vec<Vec<u8>> {
    let lease = pb::LeaseRef {
        lease_id: "l-1".into(),
        task_id: "t-000001".into(),
        attempt: 1,
    };
    vec![
        pb::SubmitJobRequest {
            job_toml: job_toml.into(),
            base_dir: "/tmp".into(),
            idempotency_key: "k".into(),
            name: "n".into(),
            priority: 3,
            job_file: "walk.toml".into(),
        }
        .encode_to_vec(),
        pb::RegisterRequest {
            hostname: "h".into(),
            threads: 2,
            capabilities: vec![1, 2, 3],
            cache_dir: "/c".into(),
            version: "0".into(),
            previous_worker_id: "w-1".into(),
            held_leases: vec![lease.clone()],
            cache_id: "0123456789abcdef0123456789abcdef".into(),
        }
        .encode_to_vec(),
        pb::CompleteTaskRequest {
            worker_id: "w-1".into(),
            epoch: 1,
            lease: Some(lease.clone()),
            output_keys: vec!["ab".repeat(32)],
            result_json: r#"{"outputs":[],"pixels_traced":1,"measures":{"d_aqm":0.5}}"#.into(),
            metrics: Some(pb::TaskMetrics::default()),
        }
        .encode_to_vec(),
        pb::HeartbeatRequest {
            worker_id: "w-1".into(),
            epoch: 1,
            leases: vec![lease],
            cache_free_bytes: 1 << 40,
        }
        .encode_to_vec(),
    ]
}

#[test]
fn fuzz_rpc_boundary() {
    let tmp = tempfile::tempdir().unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let config = glimpse_coordinator::server::CoordinatorConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        state_path: Some(tmp.path().join("state.db")),
        cache_dir: tmp.path().join("cache"),
        exposure_probe: Some(std::sync::Arc::new(
            glimpse_worker::render::exposure::RendererProbe,
        )),
        ..Default::default()
    };
    let coordinator = runtime
        .block_on(glimpse_coordinator::server::start(config))
        .unwrap();
    let url = coordinator.url();
    let cache_id = coordinator.cache_id().to_string();
    let job_dir = tmp.path().join("job");
    let job_toml = glimpse_tests::full_job_toml(2, 8, 8, 1);
    glimpse_tests::write_box_job(&job_dir, &job_toml);
    // Panics anywhere in the process (the server's handler tasks included) are recorded.
    let _turn = HOOK.lock().unwrap_or_else(|e| e.into_inner());
    let panics = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counter = panics.clone();
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        eprintln!("panic: {info}");
    }));
    runtime.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(url)
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut jobs = pb::job_service_client::JobServiceClient::new(channel.clone());
        let mut workers = pb::worker_service_client::WorkerServiceClient::new(channel);
        // A registered worker, so that some requests pass the session checks.
        let me = workers
            .register(pb::RegisterRequest {
                hostname: "fuzz".into(),
                threads: 1,
                cache_id: cache_id.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let mut mutator = Mutator::new(request_seeds(&job_toml), 6);
        let n = iterations();
        for round in 0..n {
            let bytes = mutator.next(round);
            let wait = |mut r: pb::LeaseTaskRequest| {
                r.wait_ms = r.wait_ms.min(5);
                r
            };
            // Every request type from the same bytes; identities sometimes made valid.
            let known = round % 3 == 0;
            let fix_worker = |id: &mut String, epoch: &mut u64| {
                if known {
                    *id = me.worker_id.clone();
                    *epoch = me.epoch;
                }
            };
            if let Ok(mut r) = pb::SubmitJobRequest::decode(bytes.as_slice()) {
                if known {
                    r.base_dir = job_dir.display().to_string();
                }
                let _ = jobs.submit_job(r).await;
            }
            if let Ok(mut r) = pb::RegisterRequest::decode(bytes.as_slice()) {
                if known {
                    r.cache_id = cache_id.clone();
                }
                let _ = workers.register(r).await;
            }
            if let Ok(mut r) = pb::CompleteTaskRequest::decode(bytes.as_slice()) {
                fix_worker(&mut r.worker_id, &mut r.epoch);
                let _ = workers.complete_task(r).await;
            }
            if let Ok(mut r) = pb::FailTaskRequest::decode(bytes.as_slice()) {
                fix_worker(&mut r.worker_id, &mut r.epoch);
                let _ = workers.fail_task(r).await;
            }
            if let Ok(mut r) = pb::HeartbeatRequest::decode(bytes.as_slice()) {
                fix_worker(&mut r.worker_id, &mut r.epoch);
                let _ = workers.heartbeat(r).await;
            }
            if let Ok(mut r) = pb::LeaseTaskRequest::decode(bytes.as_slice()) {
                fix_worker(&mut r.worker_id, &mut r.epoch);
                let _ = workers.lease_task(wait(r)).await;
            }
            if let Ok(r) = pb::GetJobRequest::decode(bytes.as_slice()) {
                let _ = jobs.get_job(r).await;
            }
            if let Ok(r) = pb::CancelJobRequest::decode(bytes.as_slice()) {
                let _ = jobs.cancel_job(r).await;
            }
            if let Ok(r) = pb::ListJobsRequest::decode(bytes.as_slice()) {
                let _ = jobs.list_jobs(r).await;
            }
        }
        // Still serving.
        jobs.list_jobs(pb::ListJobsRequest::default())
            .await
            .expect("the coordinator still answers after the fuzzing");
        eprintln!("rpc: {n} inputs");
    });
    std::panic::set_hook(hook);
    runtime.block_on(coordinator.shutdown()).unwrap();
    assert_eq!(
        panics.load(std::sync::atomic::Ordering::SeqCst),
        0,
        "the coordinator panicked on a request"
    );
}
