//! Micro-benchmark of the 3D warp (not a timed test): a wall with a column, warped after a
//! sideways camera step. Run it in release, on one core, with
//! `cargo test --release -p glimpse-worker --test kernels warp_bench -- --ignored --nocapture`.
//!
//! Measured 2026-12-12 on the shared 2-vCPU development VM (Xeon, load average ≈ 15 from other
//! builds, so wall time is 3–4× the CPU time and caches are cold at every time slice):
//! **≈ 420–490 ms of thread CPU per 1920×1080 warp on one core** (10 runs), i.e. ≈ 200 ns per
//! pixel, about 8× the 50 ms goal. The profile is flat: building the projected samples and
//! mesh connectivity ≈ 20 %, rasterising ≈ 40 %, point splats ≈ 8 %, resolving the winners
//! ≈ 25 %, page faults on the ≈ 130 MB of fresh buffers ≈ 7 %. Not measured on an idle machine.

use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::frame::Frame;

use super::reproject::{WarpParams, warp_frame};
use super::synthetic::{Quad, SyntheticScene, constant};

/// A textured wall at z = −10 with a column at z = −4, and a camera at the origin.
pub fn wall_and_column(width: u32, height: u32) -> (SyntheticScene, Camera) {
    let wall_tex = Arc::new(|p: DVec3| {
        let c = 0.5 + 0.25 * (p.x * 3.0).sin() * (p.y * 2.0).cos();
        [c as f32, 0.4, 0.3]
    });
    let scene = SyntheticScene {
        quads: vec![
            Quad::rect_z(1, -10.0, [-40.0, 40.0], [-30.0, 30.0], wall_tex),
            Quad::rect_z(2, -4.0, [-0.4, 0.4], [-5.0, 5.0], constant([0.8, 0.1, 0.1])),
        ],
        background: [0.1, 0.2, 0.4],
    };
    let camera = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 50.0, width, height)
        .expect("valid camera");
    (scene, camera)
}

/// What one benchmark run measured.
#[derive(Clone, Debug)]
pub struct WarpBench {
    pub width: u32,
    pub height: u32,
    pub runs: u32,
    /// Fastest of the runs (least disturbed by other processes).
    pub best: Duration,
    pub mean: Duration,
    /// CPU time of the calling thread per run (meaningful on a one-thread rayon pool, where
    /// all the work runs on it; wall time on a loaded machine is not); `None` if unavailable.
    pub cpu_per_run: Option<Duration>,
    pub holes: usize,
}

/// Warp a `width × height` keyframe to a camera moved 0.1 m sideways, `runs` times, on the
/// current rayon pool.
pub fn bench_warp(width: u32, height: u32, runs: u32) -> WarpBench {
    let (scene, camera) = wall_and_column(width, height);
    let key: Frame = scene.render(&camera, 1);
    let target = Camera {
        position: camera.position + DVec3::new(0.1, 0.0, 0.0),
        ..camera
    };
    let params = WarpParams::default();
    let runs = runs.max(1);
    let mut best = Duration::MAX;
    let mut total = Duration::ZERO;
    let mut holes = 0;
    let cpu0 = thread_cpu_time();
    for _ in 0..runs {
        let t = Instant::now();
        let w = warp_frame(&key, &target, &params);
        let dt = t.elapsed();
        holes = w.holes.count();
        best = best.min(dt);
        total += dt;
    }
    let cpu_per_run = cpu0
        .zip(thread_cpu_time())
        .map(|(a, b)| b.saturating_sub(a) / runs);
    WarpBench {
        width,
        height,
        runs,
        best,
        mean: total / runs,
        cpu_per_run,
        holes,
    }
}

/// CPU time of the calling thread (user + system), from `/proc/thread-self/stat`; `None` where
/// that is unavailable. Resolution: one clock tick (10 ms); sum over several runs.
fn thread_cpu_time() -> Option<Duration> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(Duration::from_millis(ticks * 10))
}
