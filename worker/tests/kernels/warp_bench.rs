//! Micro-benchmark of the 3D warp, not a timed test (it asserts nothing about time). Run in
//! release: `cargo test --release -p glimpse-worker --test kernels warp_bench -- --ignored --nocapture`.

#![allow(clippy::needless_range_loop)]

use glimpse_worker::warp::bench::bench_warp;

#[test]
#[ignore = "benchmark: run in release with --ignored --nocapture"]
fn warp_1080p_on_one_core() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = pool.install(|| bench_warp(1920, 1080, 10));
    println!(
        "3D warp {}×{} on 1 core: CPU {:.1} ms per frame; wall best {:.1} ms, mean {:.1} ms over {} runs ({} holes)",
        b.width,
        b.height,
        b.cpu_per_run.map_or(f64::NAN, |d| d.as_secs_f64() * 1e3),
        b.best.as_secs_f64() * 1e3,
        b.mean.as_secs_f64() * 1e3,
        b.runs,
        b.holes
    );
    let all = rayon::ThreadPoolBuilder::new().build().unwrap();
    let b = all.install(|| bench_warp(1920, 1080, 5));
    println!(
        "3D warp {}×{} on {} threads: best {:.1} ms, mean {:.1} ms",
        b.width,
        b.height,
        all.current_num_threads(),
        b.best.as_secs_f64() * 1e3,
        b.mean.as_secs_f64() * 1e3
    );
    assert!(b.holes > 0 && b.holes < 1920 * 1080 / 4);
}

#[test]
fn bench_runs_on_a_small_frame() {
    let b = bench_warp(64, 36, 1);
    assert!(b.holes > 0 && b.holes < 64 * 36 / 4);
}
