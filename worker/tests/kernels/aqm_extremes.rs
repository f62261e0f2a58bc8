//! Numerical stability at the extremes (docs/aqm-spec.md §5): black and constant frames, tiny and huge
//! images, values up to 1e30, NaN/Inf (sanitised and counted, or an error in strict mode),
//! zero and 1e6 deg/s velocity, ppd 1…300, bad sizes.

use glimpse_worker::aqm::{
    self, AqmError, AqmParams, AqmReport, DisplayModel, EyeModel, ImageRef, Masking, VelocityMap,
};

const MODES: [Masking; 3] = [Masking::PerChannel, Masking::RadialOnly, Masking::None];

fn finite(r: &AqmReport) {
    assert!(
        r.p_map
            .iter()
            .all(|p| p.is_finite() && (0.0..=1.0).contains(p))
    );
    assert!(
        r.jnd_map
            .iter()
            .all(|j| j.is_finite() && (0.0..=19.94).contains(j))
    );
    for v in [
        r.pct_over_1jnd,
        r.mean_p,
        r.mean_jnd,
        r.p95_jnd,
        r.effective_ppd,
    ] {
        assert!(v.is_finite());
    }
}

fn rgb(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> Vec<[f32; 3]> {
    (0..w * h).map(|i| [f(i % w, i / w); 3]).collect()
}

fn cmp(
    w: usize,
    h: usize,
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    v: Option<&VelocityMap>,
    p: &AqmParams,
) -> AqmReport {
    let r = aqm::compare(&ImageRef::rgb(w, h, a), &ImageRef::rgb(w, h, b), v, None, p).unwrap();
    finite(&r);
    r
}

#[test]
fn black_and_constant_frames() {
    for masking in MODES {
        let p = AqmParams {
            masking,
            ppd: Some(32.0),
            ..AqmParams::default()
        };
        let black = rgb(64, 64, |_, _| 0.0);
        let r = cmp(64, 64, &black, &black, None, &p);
        assert_eq!(r.mean_p, 0.0);
        let grey = rgb(64, 64, |_, _| 0.5);
        assert_eq!(cmp(64, 64, &grey, &grey, None, &p).mean_p, 0.0);
        // Different constants: only the baseband differs → P uniform.
        let brighter = rgb(64, 64, |_, _| 0.7);
        let r = cmp(64, 64, &grey, &brighter, None, &p);
        let (lo, hi) = r
            .p_map
            .iter()
            .fold((1f32, 0f32), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(hi > 0.5 && hi - lo < 1e-3 * hi, "{masking:?}: {lo}..{hi}");
        // Absolute display with L_black = 0 and black frames: μ = 0 → zeros, flagged.
        let abs = AqmParams {
            display: DisplayModel::Absolute,
            masking,
            ..AqmParams::default()
        };
        let r = cmp(64, 64, &black, &black, None, &abs);
        assert!(r.black && r.mean_p == 0.0);
    }
}

#[test]
fn tiny_images() {
    for (w, h) in [(1, 1), (7, 5), (1, 40), (3, 2)] {
        for masking in MODES {
            let p = AqmParams {
                masking,
                ..AqmParams::default()
            };
            let a = rgb(w, h, |x, y| 0.2 + 0.1 * ((x + y) % 2) as f32);
            let b = rgb(w, h, |x, y| 0.2 + 0.3 * ((x * y) % 3) as f32);
            let r = cmp(w, h, &a, &b, None, &p);
            assert_eq!(r.p_map.len(), w * h);
            assert_eq!(cmp(w, h, &a, &a, None, &p).mean_p, 0.0);
        }
    }
}

#[test]
fn large_image_4096_downscaled() {
    let n = 4096;
    let a = rgb(n, n, |x, y| 0.3 + 0.2 * (((x / 64) + (y / 64)) % 2) as f32);
    let b = rgb(n, n, |x, y| {
        0.3 + 0.2 * (((x / 64) + (y / 64)) % 2) as f32
            + if x > 2048 && (x / 64) % 2 == 0 {
                0.05
            } else {
                0.0
            }
    });
    // ppd 512 at 4096 px → 32 after the 16× downscale.
    let p = AqmParams {
        downscale: 256,
        masking: Masking::RadialOnly,
        ppd: Some(512.0),
        ..AqmParams::default()
    };
    let r = cmp(n, n, &a, &b, None, &p);
    assert_eq!((r.width, r.height), (256, 256));
    assert!((r.effective_ppd - 32.0).abs() < 1e-9);
    // The brighter right half is where the differences are.
    let left: f32 = (0..256 * 256)
        .filter(|i| i % 256 < 100)
        .map(|i| r.p_map[i])
        .sum();
    let right: f32 = (0..256 * 256)
        .filter(|i| i % 256 > 156)
        .map(|i| r.p_map[i])
        .sum();
    assert!(right > 2.0 * left + 1.0, "{left} {right}");
}

#[test]
fn huge_values_and_non_finite_pixels() {
    let (w, h) = (96, 80);
    for display in [DisplayModel::Clipped, DisplayModel::Absolute] {
        for masking in MODES {
            let p = AqmParams {
                display,
                masking,
                ..AqmParams::default()
            };
            let a = rgb(w, h, |x, y| if (x + y) % 13 == 0 { 1e30 } else { 0.5 });
            let mut b = a.clone();
            b[10] = [f32::NAN, 0.0, 0.0];
            b[20] = [f32::INFINITY; 3];
            b[30] = [0.0, f32::NEG_INFINITY, 0.0];
            b[40] = [1e30; 3];
            let r = cmp(w, h, &a, &b, None, &p);
            assert_eq!(r.sanitized_pixels, [0, 3]);
            let strict = AqmParams {
                strict: true,
                ..p.clone()
            };
            let e = aqm::compare(
                &ImageRef::rgb(w, h, &a),
                &ImageRef::rgb(w, h, &b),
                None,
                None,
                &strict,
            )
            .unwrap_err();
            assert_eq!(
                e,
                AqmError::NonFinite {
                    what: "image b",
                    count: 3
                }
            );
        }
    }
    // Non-finite velocities are sanitised and counted.
    let a = rgb(w, h, |x, _| 0.3 + 0.01 * x as f32);
    let mut v = VelocityMap::uniform(w, h, [2.0, 0.0]);
    v.data[3] = [f32::NAN, 1.0];
    v.data[4] = [f32::INFINITY, 1.0];
    let r = cmp(w, h, &a, &a, Some(&v), &AqmParams::default());
    assert_eq!(r.sanitized_velocities, 2);
}

#[test]
fn zero_and_extreme_velocity_and_ppd_range() {
    let (w, h) = (96, 96);
    let a = rgb(w, h, |x, y| 0.3 + 0.1 * ((x / 3 + y / 5) % 2) as f32);
    let b = rgb(w, h, |x, y| 0.3 + 0.12 * ((x / 3 + y / 5) % 2) as f32);
    for eye in [EyeModel::Fixed, EyeModel::DalyPursuit, EyeModel::Tracked] {
        let p = AqmParams {
            eye_model: eye,
            ppd: Some(30.0),
            ..AqmParams::default()
        };
        let still = cmp(w, h, &a, &b, Some(&VelocityMap::zeros(w, h)), &p);
        let none = cmp(w, h, &a, &b, None, &p);
        assert_eq!(still.mean_p.to_bits(), none.mean_p.to_bits());
        let fast = VelocityMap::uniform(w, h, [1e6, -1e6]);
        let r = cmp(w, h, &a, &b, Some(&fast), &p);
        if eye != EyeModel::Tracked {
            assert!(r.mean_p < still.mean_p, "{eye:?}");
        }
        let mut varied = fast.clone();
        varied.data[0] = [0.0, 0.0];
        cmp(w, h, &a, &b, Some(&varied), &p);
    }
    for ppd in [1.0, 3.0, 30.0, 100.0, 300.0] {
        for masking in MODES {
            let p = AqmParams {
                ppd: Some(ppd),
                masking,
                ..AqmParams::default()
            };
            cmp(w, h, &a, &b, None, &p);
        }
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let a = vec![[0.5f32; 3]; 16];
    let b = vec![[0.5f32; 3]; 12];
    let p = AqmParams::default();
    let e = aqm::compare(
        &ImageRef::rgb(4, 4, &a),
        &ImageRef::rgb(4, 3, &b),
        None,
        None,
        &p,
    )
    .unwrap_err();
    assert!(matches!(
        e,
        AqmError::SizeMismatch {
            what: "image b",
            ..
        }
    ));
    let e = aqm::compare(
        &ImageRef::rgb(0, 4, &[]),
        &ImageRef::rgb(0, 4, &[]),
        None,
        None,
        &p,
    )
    .unwrap_err();
    assert!(matches!(e, AqmError::Empty { .. }));
    let e = aqm::compare(
        &ImageRef::rgb(4, 4, &a),
        &ImageRef::rgb(4, 4, &a[..15]),
        None,
        None,
        &p,
    )
    .unwrap_err();
    assert!(matches!(e, AqmError::BadLength { .. }));
    let v = VelocityMap::zeros(3, 3);
    let e = aqm::compare(
        &ImageRef::rgb(4, 4, &a),
        &ImageRef::rgb(4, 4, &a),
        Some(&v),
        None,
        &p,
    )
    .unwrap_err();
    assert!(matches!(
        e,
        AqmError::SizeMismatch {
            what: "velocity",
            ..
        }
    ));
    let bad = AqmParams {
        ppd: Some(0.0),
        ..AqmParams::default()
    };
    let e = aqm::compare(
        &ImageRef::rgb(4, 4, &a),
        &ImageRef::rgb(4, 4, &a),
        None,
        None,
        &bad,
    )
    .unwrap_err();
    assert!(e.to_string().contains("ppd"));
}
