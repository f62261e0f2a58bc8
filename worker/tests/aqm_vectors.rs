//! End-to-end test vectors of aqm-spec §6.7 (252², ppd 32, display bypassed, periodic
//! boundary, per-channel masking with phase uncertainty, L0 = 50 cd/m²).

use glimpse_worker::aqm::{
    self, AqmParams, Boundary, DisplayModel, EyeModel, ImageRef, Masking, VelocityMap,
};

const N: usize = 252;

fn spec_params(eye: EyeModel) -> AqmParams {
    AqmParams {
        ppd: Some(32.0),
        display: DisplayModel::Absolute,
        boundary: Boundary::Periodic,
        masking: Masking::PerChannel,
        eye_model: eye,
        ..AqmParams::default()
    }
}

/// 50·(1 + c·sin(2π·x/period + π/12)), x = column.
fn grating(c: f64, period: f64) -> Vec<f32> {
    let mut v = vec![0f32; N * N];
    for y in 0..N {
        for x in 0..N {
            let ph = 2.0 * std::f64::consts::PI * x as f64 / period + std::f64::consts::PI / 12.0;
            v[y * N + x] = (50.0 * (1.0 + c * ph.sin())) as f32;
        }
    }
    v
}

fn run(
    a: &[f32],
    b: &[f32],
    vel: Option<[f32; 2]>,
    params: &AqmParams,
) -> aqm::AqmReport {
    let v = vel.map(|v| VelocityMap::uniform(N, N, v));
    aqm::compare(
        &ImageRef::luminance(N, N, a),
        &ImageRef::luminance(N, N, b),
        v.as_ref(),
        None,
        params,
    )
    .unwrap()
}

fn max_p(r: &aqm::AqmReport) -> f64 {
    r.p_map.iter().fold(0f32, |m, &p| m.max(p)) as f64
}

/// Contrast at which max P crosses 0.75 (bisection in log c).
fn threshold(period: f64, vel: Option<[f32; 2]>, params: &AqmParams) -> f64 {
    let flat = vec![50f32; N * N];
    let (mut lo, mut hi) = (0.003f64, 0.4f64);
    for _ in 0..16 {
        let mid = (lo * hi).sqrt();
        let r = run(&flat, &grating(mid, period), vel, params);
        if max_p(&r) > 0.75 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    (lo * hi).sqrt()
}

fn assert_rel(got: f64, want: f64, tol: f64, what: &str) {
    assert!(
        ((got - want) / want).abs() <= tol,
        "{what}: got {got}, want {want} (±{}%)",
        tol * 100.0
    );
}

#[test]
fn e1_identical_inputs_give_exactly_zero() {
    let p = spec_params(EyeModel::Fixed);
    let g = grating(0.2, 6.0);
    for vel in [None, Some([3.0, -7.0])] {
        let r = run(&g, &g, vel, &p);
        assert!(r.p_map.iter().all(|&x| x.to_bits() == 0));
        assert_eq!(r.pct_over_1jnd, 0.0);
        assert_eq!(r.mean_jnd, 0.0);
    }
}

#[test]
fn e2_e9_static_threshold() {
    let p = spec_params(EyeModel::Tracked);
    assert_rel(threshold(6.0, None, &p), 0.01691, 0.01, "E2");
    let radial = AqmParams {
        masking: Masking::RadialOnly,
        ..p.clone()
    };
    assert_rel(threshold(6.0, None, &radial), 0.01691, 0.01, "E9");
}
