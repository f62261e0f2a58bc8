//! End-to-end test vectors of docs/aqm-spec.md §6.7 (252², ppd 32, display bypassed, periodic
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

fn run(a: &[f32], b: &[f32], vel: Option<[f32; 2]>, params: &AqmParams) -> aqm::AqmReport {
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

/// Contrast at which max P crosses 0.75: fixed-point iteration on the psychometric
/// function's inverse (x = (−ln(1 − P))^(1/β) is ≈ linear in c in the near-linear regime),
/// converged to < 0.05 %.
fn threshold(period: f64, vel: Option<[f32; 2]>, params: &AqmParams) -> f64 {
    let flat = vec![50f32; N * N];
    let x_star = 4f64.ln().powf(1.0 / params.beta);
    let mut c = 0.02f64;
    for _ in 0..8 {
        let r = run(&flat, &grating(c, period), vel, params);
        let p = max_p(&r).clamp(1e-9, 1.0 - 1e-7);
        let x = (-(-p).ln_1p()).powf(1.0 / params.beta);
        let next = c * x_star / x;
        let done = ((next - c) / c).abs() < 5e-4;
        c = next;
        if done {
            return c;
        }
    }
    panic!("threshold search did not converge (c = {c})");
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

/// P of the samples at phases 15°, 75°, 135° (columns 0, 1, 2 of row 0).
fn samples(r: &aqm::AqmReport) -> [f64; 3] {
    [r.p_map[0] as f64, r.p_map[1] as f64, r.p_map[2] as f64]
}

#[test]
fn e3_multiples_of_the_threshold() {
    let p = spec_params(EyeModel::Tracked);
    let flat = vec![50f32; N * N];
    let c_star = 0.01691;
    let rows = [
        (0.25, 0.0108, 0.0),
        (0.5, 0.1153, 0.0),
        (2.0, 1.0, 66.67),
        (4.0, 1.0, 100.0),
        (10.0, 1.0, 100.0),
    ];
    for (m, want_max, want_pct) in rows {
        let r = run(&flat, &grating(m * c_star, 6.0), None, &p);
        assert_rel(max_p(&r), want_max, 0.03, &format!("E3 max P at m = {m}"));
        assert!(
            (r.pct_over_1jnd - want_pct).abs() < 0.05,
            "E3 m = {m}: {}",
            r.pct_over_1jnd
        );
    }
    let per_sample = [
        (1.0, [0.01371, 0.75, 0.37206]),
        (2.0, [0.14460, 1.0, 0.99483]),
        (4.0, [0.82916, 1.0, 1.0]),
    ];
    for (m, want) in per_sample {
        let r = run(&flat, &grating(m * c_star, 6.0), None, &p);
        let got = samples(&r);
        for (g, w) in got.iter().zip(want) {
            assert_rel(*g, w, 0.03, &format!("E3 per-sample P at m = {m}"));
        }
    }
}

#[test]
fn e4_e5_fixed_eye_across_and_along_the_bars() {
    let p = spec_params(EyeModel::Fixed);
    let across = threshold(6.0, Some([1.0, 0.0]), &p);
    assert_rel(across, 0.02528, 0.01, "E4");
    assert_rel(across / 0.01691, 1.495, 0.015, "E4 ratio");
    for v in [[0.0, 4.0], [0.0, 16.0]] {
        assert_rel(threshold(6.0, Some(v), &p), 0.01691, 0.01, "E5");
    }
}

#[test]
fn e6_daly_pursuit() {
    let p = spec_params(EyeModel::DalyPursuit);
    assert_rel(threshold(6.0, Some([4.0, 0.0]), &p), 0.01934, 0.01, "E6");
    let c = threshold(6.0, Some([16.0, 0.0]), &p);
    assert_rel(c, 0.16507, 0.02, "E6b");
    assert_rel(c / 0.01691, 9.76, 0.02, "E6b ratio");
}

#[test]
fn e7_motion_helps_a_low_frequency_grating() {
    let tracked = spec_params(EyeModel::Tracked);
    let fixed = spec_params(EyeModel::Fixed);
    let c0 = threshold(12.0, None, &tracked);
    assert_rel(c0, 0.02244, 0.01, "E7 static");
    for (v, want, ratio) in [
        (1.0, 0.01655, 0.738),
        (2.0, 0.01934, 0.862),
        (4.0, 0.04841, 2.157),
    ] {
        let c = threshold(12.0, Some([v, 0.0]), &fixed);
        assert_rel(c, want, 0.01, &format!("E7 v = {v}"));
        assert_rel(c / c0, ratio, 0.015, &format!("E7 ratio v = {v}"));
    }
}

#[test]
fn e8_uniform_luminance_steps() {
    let p = spec_params(EyeModel::Tracked);
    let a = vec![50f32; N * N];
    for (lb, want_p, want_pct) in [
        (51.0, 0.00111f64, 0.0),
        (52.5, 0.02547, 0.0),
        (55.0, 0.22680, 0.0),
        (60.0, 0.86835, 100.0),
    ] {
        let b = vec![lb as f32; N * N];
        let r = run(&a, &b, None, &p);
        let (lo, hi) = r
            .p_map
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(
            (hi - lo) as f64 <= 1e-4 * want_p.max(1e-3),
            "E8 P not uniform: {lo}..{hi}"
        );
        assert_rel(hi as f64, want_p, 0.03, &format!("E8 L_b = {lb}"));
        assert_eq!(r.pct_over_1jnd, want_pct);
    }
}

#[test]
fn e10_y_axis_sign_convention() {
    let p = spec_params(EyeModel::Fixed);
    let a = vec![50f32; N * N];
    let mut b = vec![0f32; N * N];
    for y in 0..N {
        for x in 0..N {
            let ph =
                2.0 * std::f64::consts::PI * (36.0 * x as f64 + 21.0 * y as f64) / N as f64 + 0.3;
            b[y * N + x] = (50.0 * (1.0 + 0.03 * ph.sin())) as f32;
        }
    }
    let down = run(&a, &b, Some([2.0, 1.0]), &p);
    let up = run(&a, &b, Some([2.0, -1.0]), &p);
    assert_rel(max_p(&down), 0.03367, 0.03, "E10 v = (2, 1)");
    assert_rel(max_p(&up), 0.76776, 0.03, "E10 v = (2, −1)");
}
