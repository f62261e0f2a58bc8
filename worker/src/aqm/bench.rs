//! The AQM benchmark behind `glimpse bench aqm`: time per pair against the FFT bound.
//!
//! For each size and masking mode it times [`super::compare`] on a textured pair with a
//! non-uniform velocity map (all cores, median of `reps` runs after one warm-up), and, in the
//! same run and right after each timed pair, the same number of bare forward and inverse 2D
//! FFTs of the same padded size with the same plans and threads (the *FFT bound*). The ratio
//! of the two is what the issue's `≤ 1.5×` target is about. Peak RSS is the process's VmHWM
//! after trimming malloc's free lists and resetting it before the mode's first run (Linux;
//! 0 elsewhere); it includes the benchmark's own input frames (at 1080p two RGB f32 frames
//! and a velocity map, ≈ 66 MB).
//!
//! `glimpse bench aqm --size 256|1080|WxH --masking MODE` (both repeatable) runs a subset;
//! the ignored `profile_pairs` test runs only the pipeline (no bound) for `perf`.
//!
//! The pipeline's transforms skip the column FFTs of spectrum rows its band filters zero
//! (exact), so one of its "FFTs" can cost less than one bare FFT; the count is still one.

use std::time::Instant;

use super::fft::Fft2d;
use super::{AqmError, ImageRef, VelocityMap, compare};
use glimpse_common::aqm_params::{AqmParams, Masking, ppd_centre};

/// One line of the benchmark.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    pub width: usize,
    pub height: usize,
    pub masking: &'static str,
    /// Median time per pair.
    pub millis: f64,
    /// 2D FFTs one pair runs.
    pub ffts: usize,
    /// Median time of that many bare FFTs of the padded size.
    pub fft_bound_millis: f64,
    pub ratio: f64,
    pub peak_rss_mb: f64,
    pub(crate) padded: [usize; 2],
    pub(crate) threads: usize,
    pub(super) reps: usize,
}

impl BenchRow {
    /// The target for this row.
    pub fn target(&self) -> &'static str {
        match (self.masking, self.width, self.height) {
            ("radial-only", 256, 256) => "≤ 10 ms, ≤ 1.5× bound",
            ("radial-only", 1920, 1080) => "≤ 500 ms, ≤ 1.5× bound",
            _ => "≤ 1.5× bound",
        }
    }
}

/// A textured frame with a mild vignette (radiance ≈ 0…1), the same with 6 % noise, and a
/// camera-pan velocity map (non-uniform, 0…12 deg/s).
fn bench_pair(w: usize, h: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, VelocityMap) {
    let mut a = vec![[0f32; 3]; w * h];
    let mut b = vec![[0f32; 3]; w * h];
    let mut v = VelocityMap::zeros(w, h);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            let tex = 0.5
                + 0.25 * (40.0 * fx).sin() * (27.0 * fy).cos()
                + 0.1 * ((x / 16 + y / 16) % 2) as f32;
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let n = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
            let i = y * w + x;
            a[i] = [tex * 0.9, tex, tex * 1.1];
            let t = tex * (1.0 + 0.06 * n);
            b[i] = [t * 0.9, t, t * 1.1];
            v.data[i] = [6.0 + 4.0 * (fy - 0.5), 2.0 * (fx - 0.5)];
        }
    }
    (a, b, v)
}

fn reset_peak_rss() {
    // Hand freed heap back to the OS first, so the peak is this mode's own use rather than
    // what an earlier mode left in malloc's free lists.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory; it has no preconditions.
    #[allow(unsafe_code)]
    unsafe {
        libc::malloc_trim(0);
    }
    // "5" resets the peak RSS counter (VmHWM) of this process (Linux ≥ 4.0).
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident set size of this process in MiB (VmHWM; 0 when unavailable).
fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Time in ms of `forward` + `inverse` bare 2D FFTs of `hp × wp`, same plans and threads as
/// the pipeline. The forward transform destroys its input, so each one starts from a fresh
/// copy; the copies are timed separately and subtracted.
fn fft_bound_millis(hp: usize, wp: usize, forward: usize, inverse: usize) -> f64 {
    // On a pool thread, like `compare`.
    rayon::scope(|_| fft_bound_in_pool(hp, wp, forward, inverse))
}

fn fft_bound_in_pool(hp: usize, wp: usize, forward: usize, inverse: usize) -> f64 {
    let plan = Fft2d::get(hp, wp);
    let pristine: Vec<f32> = (0..hp * wp).map(|i| (i % 251) as f32 * 0.01).collect();
    let mut real = pristine.clone();
    let mut spec = plan.new_spectrum();
    let mut tmp = plan.new_spectrum();
    let start = Instant::now();
    for _ in 0..forward {
        real.copy_from_slice(&pristine);
        plan.forward(&mut real, &mut spec, &mut tmp);
    }
    for _ in 0..inverse {
        plan.inverse(&spec, &mut real, &mut tmp);
    }
    let total = start.elapsed().as_secs_f64();
    let start = Instant::now();
    for _ in 0..forward {
        real.copy_from_slice(&pristine);
        std::hint::black_box(&real);
    }
    let copies = start.elapsed().as_secs_f64();
    (total - copies).max(0.0) * 1e3
}

/// Run the benchmark for `sizes` (width, height) and the masking `modes`; `reps` timed pairs
/// at ≤ 100k pixels, a fifth of it (≥ 3) above. Rows are handed to `row` as they finish.
pub fn run(
    sizes: &[(usize, usize)],
    modes: &[Masking],
    reps: usize,
    mut row: impl FnMut(&BenchRow),
) -> Result<(), AqmError> {
    let threads = rayon::current_num_threads();
    for &(w, h) in sizes {
        let (a, b, v) = bench_pair(w, h);
        let reps = if w * h > 100_000 {
            (reps / 5).max(3)
        } else {
            reps.max(3)
        };
        for &masking in modes {
            let params = AqmParams {
                masking,
                ppd: Some(ppd_centre(w as f64, 0.5313, 0.6)),
                ..AqmParams::default()
            };
            let pair = || {
                compare(
                    &ImageRef::rgb(w, h, &a),
                    &ImageRef::rgb(w, h, &b),
                    Some(&v),
                    None,
                    &params,
                )
            };
            reset_peak_rss();
            let first = pair()?; // warm-up: plans, filter bank, workspaces
            let rss = peak_rss_mb();
            let mut times = Vec::with_capacity(reps);
            let mut bounds = Vec::with_capacity(reps);
            for _ in 0..reps {
                let t = Instant::now();
                let r = pair()?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
                std::hint::black_box(&r);
                bounds.push(fft_bound_millis(
                    first.padded.0,
                    first.padded.1,
                    first.ffts_forward,
                    first.ffts - first.ffts_forward,
                ));
            }
            let (millis, bound) = (median(&mut times), median(&mut bounds));
            row(&BenchRow {
                width: w,
                height: h,
                masking: masking.name(),
                millis,
                ffts: first.ffts,
                fft_bound_millis: bound,
                ratio: millis / bound,
                peak_rss_mb: rss,
                padded: [first.padded.0, first.padded.1],
                threads,
                reps,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Timing table for development: `cargo test --release -p glimpse-worker --lib
    /// aqm::bench -- --ignored --nocapture` (not a pass/fail test: machines are noisy).
    #[test]
    #[ignore]
    fn print_bench_table() {
        let big = std::env::var("AQM_BENCH_BIG").is_ok();
        let sizes: &[(usize, usize)] = if big {
            &[(256, 256), (1920, 1080)]
        } else {
            &[(256, 256)]
        };
        let modes = [Masking::PerChannel, Masking::RadialOnly, Masking::None];
        run(sizes, &modes, 10, |r| {
            println!(
                "{}×{} {:>12} {:>9.2} ms  ffts {:>4}  bound {:>8.2}  ratio {:>5.2}  rss {:>5.0}",
                r.width,
                r.height,
                r.masking,
                r.millis,
                r.ffts,
                r.fft_bound_millis,
                r.ratio,
                r.peak_rss_mb
            )
        })
        .unwrap();
    }

    /// A profiling driver: `AQM_PROFILE=WxH,mode,reps` (mode per-channel, radial-only or
    /// none) runs only the pipeline, no FFT bound, e.g. under `perf record`.
    #[test]
    #[ignore]
    fn profile_pairs() {
        let spec =
            std::env::var("AQM_PROFILE").unwrap_or_else(|_| "256x256,radial-only,200".into());
        let f: Vec<&str> = spec.split(',').collect();
        let (w, h) = f[0].split_once('x').unwrap();
        let (w, h): (usize, usize) = (w.parse().unwrap(), h.parse().unwrap());
        let masking = [Masking::PerChannel, Masking::RadialOnly, Masking::None]
            .into_iter()
            .find(|m| m.name() == f[1])
            .unwrap();
        let reps: usize = f[2].parse().unwrap();
        let (a, b, v) = bench_pair(w, h);
        let params = AqmParams {
            masking,
            ppd: Some(ppd_centre(w as f64, 0.5313, 0.6)),
            ..AqmParams::default()
        };
        let run = || {
            compare(
                &ImageRef::rgb(w, h, &a),
                &ImageRef::rgb(w, h, &b),
                Some(&v),
                None,
                &params,
            )
            .unwrap()
        };
        let mut times = Vec::new();
        let mut sum = 0u64;
        for _ in 0..reps {
            let t = Instant::now();
            let r = run();
            times.push(t.elapsed().as_secs_f64() * 1e3);
            sum = r
                .p_map
                .iter()
                .fold(0u64, |s, p| s.rotate_left(5) ^ p.to_bits() as u64);
        }
        let min = times.iter().copied().fold(f64::MAX, f64::min);
        println!(
            "{w}x{h} {}: median {:.3} ms min {min:.3}",
            f[1],
            median(&mut times)
        );
        let r = run();
        println!(
            "p_map hash {sum:016x} pct_over_1jnd {} mean_p {} mean_jnd {} p95 {}",
            r.pct_over_1jnd, r.mean_p, r.mean_jnd, r.p95_jnd
        );
    }

    #[test]
    fn bench_pair_is_deterministic_and_differs() {
        let (a, b, v) = bench_pair(9, 7);
        let (a2, _, _) = bench_pair(9, 7);
        assert_eq!(a, a2);
        assert_ne!(a, b);
        assert_eq!(v.data.len(), 63);
    }
}
