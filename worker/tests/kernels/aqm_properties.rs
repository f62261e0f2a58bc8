//! Qualitative properties of docs/aqm-spec.md §6.8: exact zero, symmetry, monotonicity in distortion,
//! velocity lowering high-frequency sensitivity, downscaling, determinism, the per-pixel CSF
//! path agreeing with the exact one.

use glimpse_worker::aqm::{
    self, AqmParams, AqmReport, DisplayModel, EyeModel, ImageRef, Masking, VelocityMap, csf,
};

const N: usize = 128;

/// Deterministic zero-mean noise in [−1, 1] (hash of the index).
fn noise(i: usize, seed: u64) -> f64 {
    let mut x = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

fn texture(n: usize) -> Vec<f32> {
    let mut v = vec![0f32; n * n];
    for y in 0..n {
        for x in 0..n {
            let s = (2.0 * std::f64::consts::PI * 10.0 * x as f64 / n as f64).sin()
                * (2.0 * std::f64::consts::PI * 7.0 * y as f64 / n as f64).sin();
            v[y * n + x] = (50.0 * (1.0 + 0.3 * s)) as f32;
        }
    }
    v
}

fn noisy(a: &[f32], sigma: f64, seed: u64) -> Vec<f32> {
    a.iter()
        .enumerate()
        .map(|(i, &v)| (v as f64 * (1.0 + sigma * noise(i, seed))) as f32)
        .collect()
}

fn params() -> AqmParams {
    AqmParams {
        ppd: Some(32.0),
        display: DisplayModel::Absolute,
        ..AqmParams::default()
    }
}

fn cmp(a: &[f32], b: &[f32], v: Option<&VelocityMap>, p: &AqmParams) -> AqmReport {
    let n = (a.len() as f64).sqrt() as usize;
    aqm::compare(
        &ImageRef::luminance(n, n, a),
        &ImageRef::luminance(n, n, b),
        v,
        None,
        p,
    )
    .unwrap()
}

/// A smooth, non-uniform velocity field (exercises the per-pixel CSF path).
fn swirl(n: usize, scale: f32) -> VelocityMap {
    let mut v = VelocityMap::zeros(n, n);
    for y in 0..n {
        for x in 0..n {
            let (dx, dy) = (x as f32 - n as f32 / 2.0, y as f32 - n as f32 / 2.0);
            v.data[y * n + x] = [scale * (3.0 - 0.05 * dy), scale * (1.0 + 0.05 * dx)];
        }
    }
    v
}

const MODES: [Masking; 3] = [Masking::PerChannel, Masking::RadialOnly, Masking::None];

#[test]
fn identical_frames_are_exactly_zero_for_any_velocity_and_after_sanitisation() {
    let mut a = texture(N);
    a[5] = f32::NAN;
    a[77] = f32::INFINITY;
    a[900] = -3.0;
    let vel = swirl(N, 1.0);
    for masking in MODES {
        let p = AqmParams {
            masking,
            ..params()
        };
        for v in [None, Some(&vel)] {
            let r = cmp(&a, &a, v, &p);
            assert!(r.p_map.iter().all(|x| x.to_bits() == 0), "{masking:?}");
            assert!(r.jnd_map.iter().all(|x| x.to_bits() == 0));
            assert_eq!(r.sanitized_pixels, [2, 2]);
            assert_eq!((r.pct_over_1jnd, r.mean_p, r.p95_jnd), (0.0, 0.0, 0.0));
        }
    }
}

#[test]
fn symmetric_in_a_and_b_bit_for_bit() {
    let a = texture(N);
    let b = noisy(&a, 0.04, 1);
    let vel = swirl(N, 1.0);
    for masking in MODES {
        let p = AqmParams {
            masking,
            ..params()
        };
        let ab = cmp(&a, &b, Some(&vel), &p);
        let ba = cmp(&b, &a, Some(&vel), &p);
        assert!(ab.mean_p > 0.0);
        assert!(
            ab.p_map
                .iter()
                .zip(&ba.p_map)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{masking:?}"
        );
    }
}

#[test]
fn monotone_in_noise_amplitude() {
    let a = texture(N);
    for masking in MODES {
        let p = AqmParams {
            masking,
            ..params()
        };
        let mut last = (0.0, 0.0, 0.0);
        let mut summaries = Vec::new();
        for sigma in [0.0, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16] {
            let r = cmp(&a, &noisy(&a, sigma, 7), None, &p);
            let now = (r.pct_over_1jnd, r.mean_p, r.mean_jnd);
            assert!(
                now.0 >= last.0 && now.1 >= last.1 && now.2 >= last.2,
                "{masking:?} σ = {sigma}: {now:?} < {last:?}"
            );
            last = now;
            summaries.push(now);
        }
        // The sweep spans invisible to plainly visible.
        assert_eq!(summaries[0], (0.0, 0.0, 0.0));
        assert!(
            summaries[1].0 == 0.0 && summaries[6].0 > 50.0,
            "{masking:?}: {summaries:?}"
        );
    }
}

#[test]
fn velocity_lowers_high_frequency_sensitivity() {
    // The CSF itself: strictly decreasing in v for ρ ≥ 8 cpd.
    for rho in [8.0, 12.0, 16.0, 24.0] {
        let mut last = f64::INFINITY;
        let mut v = 0.15;
        while v < 80.0 {
            let s = csf::sensitivity(rho, v, csf::DALY98);
            assert!(s < last, "S({rho}, {v})");
            last = s;
            v *= 1.1;
        }
    }
    assert!(
        (csf::sensitivity(16.0, 1.0, csf::DALY98) / csf::sensitivity(16.0, 0.15, csf::DALY98)
            - 0.0396)
            .abs()
            < 1e-3
    );
    // PF × 1, × 3, × 5 (fixed eye) on a high-frequency difference: d_AQM falls.
    let a = texture(N);
    let b = noisy(&a, 0.08, 3);
    let p = AqmParams {
        eye_model: EyeModel::Fixed,
        ..params()
    };
    let d: Vec<f64> = [1.0, 3.0, 5.0]
        .iter()
        .map(|&s| cmp(&a, &b, Some(&swirl(N, s)), &p).pct_over_1jnd)
        .collect();
    assert!(d[0] > d[1] && d[1] > d[2], "{d:?}");
}

#[test]
fn per_pixel_csf_path_matches_the_uniform_path() {
    let a = texture(N);
    let b = noisy(&a, 0.1, 5);
    let p = AqmParams {
        eye_model: EyeModel::Fixed,
        ..params()
    };
    let uniform = VelocityMap::uniform(N, N, [4.0, 1.0]);
    let mut nudged = uniform.clone();
    nudged.data[0] = [4.0, 1.0001]; // forces the per-pixel maps
    for masking in MODES {
        let p = AqmParams {
            masking,
            ..p.clone()
        };
        let u = cmp(&a, &b, Some(&uniform), &p);
        let m = cmp(&a, &b, Some(&nudged), &p);
        let worst = u
            .p_map
            .iter()
            .zip(&m.p_map)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst < 2e-4, "{masking:?}: {worst}");
        assert!(u.mean_p > 0.01);
    }
}

#[test]
fn downscaling_keeps_low_frequency_and_loses_high_frequency_differences() {
    let n = 512;
    let a = vec![50f32; n * n];
    // Low frequency: 32-px period at ppd 32 = 1 cpd (< ppd'/4 = 2 cpd after 512 → 128).
    let low: Vec<f32> = (0..n * n)
        .map(|i| {
            (50.0 * (1.0 + 0.15 * (2.0 * std::f64::consts::PI * (i % n) as f64 / 32.0 + 0.3).sin()))
                as f32
        })
        .collect();
    // High frequency: 4-px period (8 cpd at full res; the 4-px box average removes it).
    let high: Vec<f32> = (0..n * n)
        .map(|i| {
            (50.0 * (1.0 + 0.1 * (2.0 * std::f64::consts::PI * (i % n) as f64 / 4.0 + 0.3).sin()))
                as f32
        })
        .collect();
    let p = AqmParams {
        masking: Masking::None,
        ..params()
    };
    let ds = AqmParams {
        downscale: 128,
        ..p.clone()
    };
    let full_low = cmp(&a, &low, None, &p);
    let small_low = cmp(&a, &low, None, &ds);
    assert_eq!(small_low.width, 128);
    assert!((small_low.effective_ppd - 8.0).abs() < 1e-9);
    assert!(
        full_low.pct_over_1jnd > 50.0 && small_low.pct_over_1jnd > 50.0,
        "{} {}",
        full_low.pct_over_1jnd,
        small_low.pct_over_1jnd
    );
    let full_high = cmp(&a, &high, None, &p);
    let small_high = cmp(&a, &high, None, &ds);
    assert!(
        full_high.pct_over_1jnd > 50.0,
        "{}",
        full_high.pct_over_1jnd
    );
    assert!(
        small_high.pct_over_1jnd < full_high.pct_over_1jnd / 2.0,
        "{}",
        small_high.pct_over_1jnd
    );
}

#[test]
fn deterministic_across_thread_counts() {
    let a = texture(N);
    let b = noisy(&a, 0.03, 9);
    let vel = swirl(N, 1.0);
    let p = params();
    let many = cmp(&a, &b, Some(&vel), &p);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| cmp(&a, &b, Some(&vel), &p));
    assert!(
        many.p_map
            .iter()
            .zip(&one.p_map)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );
    assert_eq!(many.mean_jnd.to_bits(), one.mean_jnd.to_bits());
}

#[test]
fn valid_mask_restricts_the_summaries() {
    let a = texture(N);
    let mut b = a.clone();
    // A strong difference in the left half only.
    for y in 0..N {
        for x in 0..N / 2 {
            b[y * N + x] *= 1.0 + 0.3 * noise(y * N + x, 2) as f32;
        }
    }
    let right: Vec<bool> = (0..N * N).map(|i| i % N >= N / 2 + 16).collect();
    let p = params();
    let all = cmp(&a, &b, None, &p);
    let r = aqm::compare(
        &ImageRef::luminance(N, N, &a),
        &ImageRef::luminance(N, N, &b),
        None,
        Some(&right),
        &p,
    )
    .unwrap();
    assert_eq!(r.valid_pixels, right.iter().filter(|&&x| x).count());
    assert!(
        all.pct_over_1jnd > 30.0 && r.pct_over_1jnd < all.pct_over_1jnd / 3.0,
        "{} {}",
        all.pct_over_1jnd,
        r.pct_over_1jnd
    );
}
