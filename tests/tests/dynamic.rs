//! Dynamic-mode jobs end to end (real `glimpse serve` / `glimpse-worker` processes on
//! 127.0.0.1) on a tiny animated room (`glimpse_common::example::write_room_dynamic`: 4 frames
//! at 48×36, 2,000 photons per frame, one doubling at most): the job succeeds through the
//! service with the photon-budget loop's decisions, and its frames are bit-identical with 1 and
//! 3 workers and after a worker is killed mid-job.

use std::path::{Path, PathBuf};
use std::time::Duration;

use glimpse_proto::pb;
use glimpse_tests::*;

const FRAMES: u32 = 4;
const TIMEOUT: Duration = Duration::from_secs(120);

fn job_toml(extra_photons: &str) -> String {
    format!(
        "scene = \"room-dynamic.gltf\"\nmode = \"dynamic\"\nframes = {FRAMES}\nfps = 2\n\
         size = [48, 36]\nseed = 5\n[render]\nspp = 1\n\
         [photons]\ninitial_per_frame = 2000\nbatch_size = 500\nmax_doublings = 1\n{extra_photons}"
    )
}

fn write_job(dir: &Path, toml: &str) -> PathBuf {
    glimpse_common::example::write_room_dynamic(dir).unwrap();
    let job = dir.join("job.toml");
    std::fs::write(&job, toml).unwrap();
    job
}

struct Run {
    status: pb::JobStatus,
    frames: Vec<glimpse_common::frame::Frame>,
    events: Vec<String>,
}

/// Collects the job's decisions (from the watch stream, opened right after submission) until
/// it ends.
fn collect_decisions(
    mut client: JobClient,
    job_id: String,
) -> tokio::task::JoinHandle<Vec<String>> {
    tokio::spawn(async move {
        let mut out = Vec::new();
        let Ok(resp) = client
            .watch_job(pb::WatchJobRequest {
                job_id,
                backlog_lines: 0,
            })
            .await
        else {
            return out;
        };
        let mut stream = resp.into_inner();
        while let Ok(Ok(Some(ev))) = tokio::time::timeout(TIMEOUT, stream.message()).await {
            match ev.event {
                Some(pb::job_event::Event::Decision(d)) => out.push(d.message),
                Some(pb::job_event::Event::Progress(s) | pb::job_event::Event::Snapshot(s))
                    if is_terminal(s.state) =>
                {
                    break;
                }
                _ => {}
            }
        }
        out
    })
}

/// Run the job on a fresh coordinator with `workers` workers (`victim`: one slow worker first,
/// killed with SIGKILL while it runs a task, then the others start).
async fn run(dir: &Path, job_dir: &Path, toml: &str, workers: usize, victim: bool) -> Run {
    std::fs::create_dir_all(dir).unwrap();
    let options = CoordinatorOptions::in_dir(dir);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let mut victim_proc = None;
    if victim {
        let mut o = WorkerOptions::new(&options.cache);
        o.band_delay_ms = 400;
        victim_proc = Some(start_worker(&coordinator.url(), &o, dir, "victim").unwrap());
    }
    let job_id = client
        .submit_job(submit_request(toml, job_dir, "dynamic"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let watcher = collect_decisions(client.clone(), job_id.clone());
    if let Some(mut v) = victim_proc.take() {
        wait_running(&mut client, "victim", Duration::from_secs(30))
            .await
            .unwrap();
        v.kill9();
    }
    let mut procs = Vec::new();
    for i in 0..workers {
        procs.push(
            start_worker(
                &coordinator.url(),
                &WorkerOptions::new(&options.cache),
                dir,
                &format!("worker-{i}"),
            )
            .unwrap(),
        );
    }
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    let events = watcher.await.unwrap();
    let frames = if status.state == pb::JobState::Succeeded as i32 {
        read_frames(&options.cache, &status).unwrap()
    } else {
        Vec::new()
    };
    Run {
        status,
        frames,
        events,
    }
}

fn assert_succeeded(r: &Run) {
    assert_eq!(
        r.status.state,
        pb::JobState::Succeeded as i32,
        "{:?}\n{:#?}",
        r.status,
        r.events
    );
    assert_eq!(r.status.frames_done, FRAMES);
    assert_eq!(r.frames.len(), FRAMES as usize);
}

fn assert_same(a: &Run, b: &Run, what: &str) {
    assert_eq!(a.status.frame_keys, b.status.frame_keys, "{what}");
    for (i, (x, y)) in a.frames.iter().zip(&b.frames).enumerate() {
        assert!(frames_identical(x, y), "frame {i} differs: {what}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dynamic_job_runs_through_the_service_with_the_photon_budget_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let toml = job_toml("");
    let job_dir = tmp.path().join("job");
    write_job(&job_dir, &toml);
    let r = run(&tmp.path().join("one"), &job_dir, &toml, 1, false).await;
    assert_succeeded(&r);
    let all = r.events.join("\n");
    // The plan's decisions: segmentation, at least one noise test, the frame total.
    assert!(all.contains("segment(s)"), "{all}");
    assert!(all.contains("N_frame 2000"), "{all}");
    assert!(all.contains("photons traced"), "{all}");
    for (i, f) in r.frames.iter().enumerate() {
        assert!(
            f.radiance.iter().flatten().all(|v| v.is_finite()),
            "frame {i} has a non-finite value"
        );
        let lit = f
            .radiance
            .iter()
            .filter(|p| p[0] + p[1] + p[2] > 0.0)
            .count();
        assert!(
            lit > f.radiance.len() / 2,
            "frame {i}: only {lit} lit pixels"
        );
    }
    // The ball moves: the first and last frames differ.
    assert!(!frames_identical(
        &r.frames[0],
        &r.frames[FRAMES as usize - 1]
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dynamic_frames_are_bit_identical_with_1_and_3_workers_and_after_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let toml = job_toml("");
    let job_dir = tmp.path().join("job");
    write_job(&job_dir, &toml);
    let one = run(&tmp.path().join("one"), &job_dir, &toml, 1, false).await;
    assert_succeeded(&one);
    let three = run(&tmp.path().join("three"), &job_dir, &toml, 3, false).await;
    assert_succeeded(&three);
    assert_same(&one, &three, "1 vs 3 workers");
    let killed = run(&tmp.path().join("killed"), &job_dir, &toml, 2, true).await;
    assert_succeeded(&killed);
    assert_same(&one, &killed, "after a worker was killed mid-job");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn extremes_finish_without_nan_and_stop_at_the_cap_with_a_reason() {
    let tmp = tempfile::tempdir().unwrap();
    // One photon per frame (rounded up to two batches of one): the loop ends, at its cap or
    // accepted, with a reported reason, and every value is finite.
    let toml = job_toml("").replace("initial_per_frame = 2000", "initial_per_frame = 1");
    let job_dir = tmp.path().join("job");
    write_job(&job_dir, &toml);
    let r = run(&tmp.path().join("one-photon"), &job_dir, &toml, 1, false).await;
    assert_succeeded(&r);
    let all = r.events.join("\n");
    assert!(
        all.contains("cap reached (noise_floor_not_reached)") || all.contains("accepted"),
        "{all}"
    );
    for f in &r.frames {
        assert!(f.radiance.iter().flatten().all(|v| v.is_finite()));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_static_scene_traces_one_photon_set_for_all_frames_deterministically() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    glimpse_common::example::write_room(&job_dir).unwrap();
    let toml = job_toml("").replace("room-dynamic.gltf", "room.gltf");
    std::fs::write(job_dir.join("job.toml"), &toml).unwrap();
    let r = run(&tmp.path().join("static"), &job_dir, &toml, 1, false).await;
    assert_succeeded(&r);
    let all = r.events.join("\n");
    assert!(all.contains("segment 1 (frames 0–3)"), "one segment: {all}");
    // One photon set of 2,000 (or 4,000 after the one doubling allowed), not one per frame.
    assert!(
        all.contains("4 frames rendered from one mesh solution; 2000 photons traced once")
            || all.contains("4 frames rendered from one mesh solution; 4000 photons traced once"),
        "{all}"
    );
    for f in &r.frames {
        assert!(f.radiance.iter().flatten().all(|v| v.is_finite()));
    }
    let three = run(&tmp.path().join("three"), &job_dir, &toml, 3, false).await;
    assert_succeeded(&three);
    assert_same(&r, &three, "static scene, 1 vs 3 workers");
}

/// A skinned figure that walks, lit only by the procedural sky (the shared CesiumMan, no light
/// of its own): the job succeeds with the environment's photons, the figure moves from frame
/// to frame, and the frames are bit-identical with 1 and 3 workers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_walking_skin_under_the_sky_renders_the_same_on_any_number_of_workers() {
    let scene =
        glimpse_common::shared_dir::shared_scenes_dir().join("CesiumMan/glTF/CesiumMan.gltf");
    if !scene.exists() {
        eprintln!("skipping: {} not found", scene.display());
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    std::fs::create_dir_all(&job_dir).unwrap();
    let toml = job_toml("")
        .replace(
            "scene = \"room-dynamic.gltf\"",
            &format!("scene = {:?}", scene.display().to_string()),
        )
        .replace(
            "[render]\nspp = 1\n",
            "[render]\nspp = 1\nenvironment = \"sky\"\n",
        )
        + "[camera]\nkeys = [{ t = 0.0, from = [1.6, 1.0, 2.6], at = [0.0, 0.7, 0.0], \
           fov_deg = 35.0 }]\n";
    std::fs::write(job_dir.join("job.toml"), &toml).unwrap();
    let one = run(&tmp.path().join("one"), &job_dir, &toml, 1, false).await;
    assert_succeeded(&one);
    let all = one.events.join("\n");
    assert!(all.contains("photons traced"), "{all}");
    assert!(!frames_identical(
        &one.frames[0],
        &one.frames[FRAMES as usize - 1]
    ));
    let three = run(&tmp.path().join("three"), &job_dir, &toml, 3, false).await;
    assert_succeeded(&three);
    assert_same(&one, &three, "walking skin, 1 vs 3 workers");
}
