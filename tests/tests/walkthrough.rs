//! `walkthrough` jobs end to end: real `glimpse serve` and `glimpse-worker` processes on
//! 127.0.0.1, the box scene at 48×32 and 9 frames (keyframes ray traced, in-betweens warped,
//! the AQM deciding splits, antialiasing on).
//!
//! * The recursion is deterministic: 1 worker, 3 workers, and a run whose worker is killed
//!   mid-job give the same frame keys and bit-identical frames. Every key is a content key of
//!   its task's inputs, and an in-between's key names its segment's keyframes, so equal final
//!   keys mean the same split tree.
//! * Every output frame is complete: finite, non-negative radiance, and the item buffer of a
//!   `full` render of the same job (an unfilled hole would show the background id there).
//! * A camera that teleports between two frames finishes with complete frames.

use std::path::Path;
use std::time::Duration;

use glimpse_common::frame::Frame;
use glimpse_proto::pb;
use glimpse_tests::*;

const FRAMES: u32 = 9;
const TIMEOUT: Duration = Duration::from_secs(120);

/// The camera of `full_job_toml`: a small move sideways and up over the second.
const MOVING: &str = "[\n  { t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 0.9, 0.0], fov_deg = 55 },\n  \
                      { t = 1.0, from = [0.6, 1.1, 3.0], at = [0.0, 0.9, 0.0], fov_deg = 55 },\n]";

/// The box scene, 9 frames of 48×32 at 9 fps, initial segments of 5 frames (keyframes 0, 4, 8
/// before any split), antialiasing on.
fn job(mode: &str, camera_keys: &str) -> String {
    format!(
        "scene = \"box.obj\"\nmode = \"{mode}\"\nframes = {FRAMES}\nfps = {FRAMES}\n\
         size = [48, 32]\nseed = 7\n[camera]\nkeys = {camera_keys}\n[render]\nspp = 2\n\
         [quality]\ninitial_segment = 5\nantialias = true\n"
    )
}

/// Run `job_toml` on a fresh coordinator with `workers` workers; the final status and frames.
async fn render_with(
    dir: &Path,
    job_dir: &Path,
    job_toml: &str,
    workers: usize,
) -> (pb::JobStatus, Vec<Frame>) {
    std::fs::create_dir_all(dir).unwrap();
    let options = CoordinatorOptions::in_dir(dir);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator").unwrap();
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
    let mut client = job_client(&coordinator.url(), None);
    wait_workers(&mut client, workers, Duration::from_secs(30))
        .await
        .unwrap();
    let job_id = client
        .submit_job(submit_request(job_toml, job_dir, "walk"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    let frames = read_frames(&options.cache, &status).unwrap();
    (status, frames)
}

fn assert_complete(frames: &[Frame], full: &[Frame]) {
    assert_eq!(frames.len(), FRAMES as usize);
    for (f, (frame, reference)) in frames.iter().zip(full).enumerate() {
        assert!(
            frame
                .radiance
                .iter()
                .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0)),
            "frame {f} has a NaN, infinite or negative pixel"
        );
        assert!(
            frame.radiance.iter().any(|c| c[0] > 0.0),
            "frame {f} is black"
        );
        assert_eq!(
            frame.object_id, reference.object_id,
            "frame {f}: ids differ from the full render's item buffer (an unfilled hole?)"
        );
    }
}

fn assert_same(a: &[Frame], b: &[Frame], what: &str) {
    assert_eq!(a.len(), b.len());
    for (f, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(frames_identical(x, y), "frame {f} differs {what}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_and_three_workers_give_the_same_tree_and_bit_identical_complete_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    let walk = job("walkthrough", MOVING);
    write_box_job(&job_dir, &walk);
    let (one, frames_one) = render_with(&tmp.path().join("one"), &job_dir, &walk, 1).await;
    let (three, frames_three) = render_with(&tmp.path().join("three"), &job_dir, &walk, 3).await;
    assert_eq!(one.mode, "walkthrough");
    assert_eq!(one.frame_keys, three.frame_keys, "same tree, same keys");
    assert_same(&frames_one, &frames_three, "between 1 and 3 workers");

    let full = job("full", MOVING);
    let (full_status, frames_full) =
        render_with(&tmp.path().join("full"), &job_dir, &full, 1).await;
    assert_ne!(
        full_status.frame_keys, one.frame_keys,
        "walkthrough frames are not the full frames"
    );
    assert_complete(&frames_one, &frames_full);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_a_worker_mid_job_gives_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    let walk = job("walkthrough", MOVING);
    write_box_job(&job_dir, &walk);
    let (reference, reference_frames) =
        render_with(&tmp.path().join("reference"), &job_dir, &walk, 1).await;

    let dir = tmp.path().join("chaos");
    std::fs::create_dir_all(&dir).unwrap();
    let options = CoordinatorOptions::in_dir(&dir);
    let coordinator = Coordinator::start(options.clone(), &dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    // The victim alone first (slowed down per band of rows), so it certainly holds a task.
    let mut victim_opts = WorkerOptions::new(&options.cache);
    victim_opts.band_delay_ms = 400;
    let mut victim = start_worker(&coordinator.url(), &victim_opts, &dir, "victim").unwrap();
    let job_id = client
        .submit_job(submit_request(&walk, &job_dir, "walk-chaos"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    wait_running(&mut client, "victim", Duration::from_secs(30))
        .await
        .unwrap();
    victim.kill9();
    let _a = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &dir,
        "a",
    )
    .unwrap();
    let _b = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &dir,
        "b",
    )
    .unwrap();
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    assert_eq!(status.frame_keys, reference.frame_keys);
    let frames = read_frames(&options.cache, &status).unwrap();
    assert_same(&frames, &reference_frames, "after a worker was killed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_teleporting_camera_finishes_with_complete_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    // Frames are at t = f/9 s; between frames 4 (t = 0.444) and 5 (t = 0.556) the camera jumps
    // 1.3 m into the room and turns to the block (still in front of the open side, so the
    // spline's overshoot stays in the room).
    let keys = "[\n  { t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 0.9, 0.0], fov_deg = 55 },\n  \
                { t = 0.45, from = [0.05, 1.0, 3.2], at = [0.0, 0.9, 0.0], fov_deg = 55 },\n  \
                { t = 0.55, from = [0.4, 1.3, 1.9], at = [-0.3, 0.4, -0.3], fov_deg = 55 },\n  \
                { t = 1.0, from = [0.45, 1.3, 1.9], at = [-0.3, 0.4, -0.3], fov_deg = 55 },\n]";
    let walk = job("walkthrough", keys);
    write_box_job(&job_dir, &walk);
    let (_, frames) = render_with(&tmp.path().join("walk"), &job_dir, &walk, 1).await;
    let full = job("full", keys);
    let (_, frames_full) = render_with(&tmp.path().join("full"), &job_dir, &full, 1).await;
    assert_complete(&frames, &frames_full);
}
