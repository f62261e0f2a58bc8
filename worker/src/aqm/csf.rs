//! The spatiovelocity contrast sensitivity function (Kelly 1979 / Daly 1998, the seed's eq. 2;
//! docs/aqm-spec.md §3.10), the reference static VDP CSF of Daly 1993, and the per-band factorisation the
//! pipeline evaluates per pixel.
//!
//! `S(ρ, v) = c0·c2·v·k(v)·(2π c1 ρ)²·exp(−4π c1 ρ (c2 v + 2)/45.9)`,
//! `k(v) = 6.1 + 7.3·|log10(c2 v/3)|³`, ρ in cycles per degree, v in deg/s.

use std::f64::consts::PI;

/// Spatiovelocity CSF constants (c0, c1, c2) of Daly 1998 for the VDP scale.
pub const DALY98: [f64; 3] = [1.14, 0.67, 1.7];

/// S(ρ \[cpd\], v \[deg/s\]). For v ≤ 0 the limit 0 (v·|log v|³ → 0); ρ = 0 gives 0.
pub fn sensitivity(rho_cpd: f64, v: f64, c: [f64; 3]) -> f64 {
    let [c0, c1, c2] = c;
    if v.is_nan() || v <= 0.0 || rho_cpd.is_nan() || rho_cpd <= 0.0 {
        return 0.0;
    }
    let k = 6.1 + 7.3 * (c2 * v / 3.0).log10().abs().powi(3);
    let a = 2.0 * PI * c1 * rho_cpd;
    c0 * c2 * v * k * a * a * (-4.0 * PI * c1 * rho_cpd * (c2 * v + 2.0) / 45.9).exp()
}

/// Frequency of peak sensitivity at velocity v, cpd: 45.9 / (2π c1 (c2 v + 2)).
#[cfg(test)]
fn peak_frequency(v: f64, c: [f64; 3]) -> f64 {
    45.9 / (2.0 * PI * c[1] * (c[2] * v + 2.0))
}

/// Peak sensitivity at velocity v: e^−2 · c0 · c2 · v · k(v) · ρ_max(v)².
#[cfg(test)]
fn peak_sensitivity(v: f64, c: [f64; 3]) -> f64 {
    let [c0, _, c2] = c;
    let k = 6.1 + 7.3 * (c2 * v / 3.0).log10().abs().powi(3);
    let rho_max = 45.9 / (c2 * v + 2.0);
    (-2.0f64).exp() * c0 * c2 * v * k * rho_max * rho_max
}

/// The CSF of one band split into a velocity-free part and a velocity part, so a per-pixel
/// evaluation is one `exp`: `S = exp(ln_scale − alpha·v) · v·k(v)`, i.e.
/// `ln S = ln_scale + ln(v·k(v)) − alpha·v`.
#[derive(Clone, Copy, Debug)]
pub(super) struct BandCsf {
    pub(super) ln_scale: f64,
    pub(crate) alpha: f64,
}

impl BandCsf {
    pub(crate) fn new(rho_cpd: f64, c: [f64; 3]) -> BandCsf {
        let [c0, c1, c2] = c;
        let a = 2.0 * PI * c1 * rho_cpd;
        BandCsf {
            ln_scale: (c0 * c2 * a * a).ln() - 8.0 * PI * c1 * rho_cpd / 45.9,
            alpha: 4.0 * PI * c1 * rho_cpd * c2 / 45.9,
        }
    }
}

/// The velocity exponentials `exp(−α_k v)` of the five radial bands as powers of one.
///
/// With the spec's nominal frequencies (ρ_k halving from band 1 on, ρ_0 = 1.5·ρ_1) the
/// α_k are 12, 8, 4, 2, 1 times α_4, so `e_4 = exp(−α_4 v)`, `e_{k−1} = e_k²` (k = 4…2) and
/// `e_0 = e_1·e_2`: one `exp` per pixel for all five bands instead of five. Then
/// `S_k = scale_k · e_k · v·k(v)` with `scale_k = exp(ln_scale_k)`.
#[derive(Clone, Copy, Debug)]
pub(super) struct BandPowers {
    pub(super) alpha4: f64,
    pub(crate) scale: [f64; 5],
}

impl BandPowers {
    /// `None` unless the bands' α are those ratios (relative 1e−9; other `band_rho` keep one
    /// `exp` per band) and every `scale_k` is comfortably inside the f32 normal range.
    pub(crate) fn new(bands: &[BandCsf]) -> Option<BandPowers> {
        let a4 = bands.get(4)?.alpha;
        let ratios = [12.0, 8.0, 4.0, 2.0, 1.0];
        let mut scale = [0.0; 5];
        for (k, (s, r)) in scale.iter_mut().zip(ratios).enumerate() {
            if !(a4 > 0.0 && (bands[k].alpha / a4 - r).abs() < 1e-9 * r) {
                return None;
            }
            *s = bands[k].ln_scale.exp();
            if !(1e-30..1e30).contains(s) {
                return None;
            }
        }
        Some(BandPowers { alpha4: a4, scale })
    }

    /// `exp(−α_k v)` for k = 0…4 by the powers (the reference for the f32 image loop).
    #[cfg(test)]
    fn exps(&self, v: f64) -> [f64; 5] {
        let e4 = (-self.alpha4 * v).exp();
        let e3 = e4 * e4;
        let e2 = e3 * e3;
        let e1 = e2 * e2;
        [e1 * e2, e1, e2, e3, e4]
    }
}

/// `ln(v·k(v))`, the velocity factor shared by all bands (v > 0).
#[cfg(test)]
fn ln_velocity_factor(v: f64, c2: f64) -> f64 {
    let k = 6.1 + 7.3 * (c2 * v / 3.0).log10().abs().powi(3);
    (v * k).ln()
}

/// Daly's static VDP CSF (reference only; the AQM replaces it), HDR-VDP-1 constants:
/// `rho` cpd, `theta` radians, `lum` adaptation cd/m², `area` i² in deg², `distance_m`,
/// `eccentricity` deg.
#[cfg(test)]
fn daly_static(
    rho: f64,
    theta: f64,
    lum: f64,
    area: f64,
    distance_m: f64,
    eccentricity: f64,
) -> f64 {
    const P: f64 = 250.0;
    const EPS: f64 = 0.9;
    let s1 = |rho: f64| -> f64 {
        if rho <= 0.0 {
            return 0.0;
        }
        let a_l = 0.801 * (1.0 + 0.7 / lum).powf(-0.2);
        let b_l = 0.3 * (1.0 + 100.0 / lum).powf(0.15);
        let be = b_l * EPS * rho;
        if be > 50.0 {
            return 0.0;
        }
        ((3.23 * (rho * rho * area).powf(-0.3)).powi(5) + 1.0).powf(-0.2)
            * a_l
            * EPS
            * rho
            * (-be).exp()
            * (1.0 + 0.06 * be.exp()).sqrt()
    };
    let r_a = 0.856 * distance_m.powf(0.14);
    let r_e = 1.0 / (1.0 + 0.24 * eccentricity);
    let r_theta = 0.11 * (4.0 * theta).cos() + 0.89;
    P * s1(rho / (r_a * r_e * r_theta)).min(s1(rho))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn csf_grid_of_spec_6_1() {
        let v = [0.15, 1.0, 4.0, 16.0, 64.0];
        #[rustfmt::skip]
        let grid: [(f64, [f64; 5]); 6] = [
            (0.5, [15.7697, 37.9742, 98.4917, 118.033, 0.716826]),
            (1.0, [51.2937, 108.186, 175.769, 32.4329, 1.10700e-4]),
            (2.0, [135.670, 219.522, 139.949, 0.612192, 6.60016e-13]),
            (4.0, [237.282, 225.961, 22.1800, 5.45296e-5, 5.86555e-30]),
            (8.0, [181.453, 59.8524, 0.139279, 1.08159e-13, 1.15813e-64]),
            (16.0, [26.5281, 1.04983, 1.37302e-6, 1.06380e-31, 1.12874e-134]),
        ];
        for (rho, row) in grid {
            for (vi, want) in v.iter().zip(row) {
                let got = sensitivity(rho, *vi, DALY98);
                assert!(rel(got, want) < 1e-5, "S({rho}, {vi}) = {got}, want {want}");
                // The factorised per-band form agrees.
                let b = BandCsf::new(rho, DALY98);
                let f = (b.ln_scale + ln_velocity_factor(*vi, 1.7) - b.alpha * vi).exp();
                assert!(rel(f, got) < 1e-9);
            }
        }
        assert_eq!(sensitivity(4.0, 0.0, DALY98), 0.0);
        assert_eq!(sensitivity(0.0, 1.0, DALY98), 0.0);
        assert_eq!(sensitivity(4.0, -1.0, DALY98), 0.0);
        // k(v) is smooth through v = 3/c2 (log term 0).
        assert!(sensitivity(4.0, 3.0 / 1.7, DALY98).is_finite());
    }

    #[test]
    fn band_powers_match_the_per_band_exponentials() {
        let rho = glimpse_common::aqm_params::AqmParams::default().band_rho;
        for ppd in [1.0, 40.0, 300.0] {
            let bands: Vec<BandCsf> = rho.iter().map(|r| BandCsf::new(r * ppd, DALY98)).collect();
            let p = BandPowers::new(&bands).expect("default bands are powers");
            for v in [0.15, 1.0, 12.0, 80.0] {
                let e = p.exps(v);
                for k in 0..5 {
                    let want = (bands[k].ln_scale - bands[k].alpha * v).exp();
                    let got = p.scale[k] * e[k];
                    assert!(rel(got, want) < 1e-9 || want < 1e-280, "{ppd} {v} {k}");
                }
            }
        }
        // Other nominal frequencies keep one exp per band.
        let mut odd = rho;
        odd[2] = 0.2;
        let bands: Vec<BandCsf> = odd.iter().map(|r| BandCsf::new(r * 40.0, DALY98)).collect();
        assert!(BandPowers::new(&bands).is_none());
    }

    #[test]
    fn peaks_of_spec_6_2() {
        let rows = [
            (0.15, 4.83517, 245.436),
            (0.5, 3.82572, 248.288),
            (1.0, 2.94684, 250.639),
            (1.7647, 2.18066, 237.932),
            (2.0, 2.01913, 231.231),
            (4.0, 1.23901, 183.459),
            (8.0, 0.69893, 148.311),
            (16.0, 0.37340, 129.689),
            (32.0, 0.19332, 114.789),
            (64.0, 0.09841, 97.3303),
            (80.0, 0.07901, 91.1709),
        ];
        for (v, rho, s) in rows {
            // ρ_peak is printed to 5 decimals.
            assert!((peak_frequency(v, DALY98) - rho).abs() < 5.1e-6, "{v}");
            // S_peak(1.7647) sits on the log-term zero, where 4 printed digits of v matter.
            let tol = if v == 1.7647 { 1e-4 } else { 1e-5 };
            assert!(rel(peak_sensitivity(v, DALY98), s) < tol, "{v}");
            assert!(rel(sensitivity(rho, v, DALY98), s) < 1e-4, "{v}");
        }
        // The global maximum ≈ 250.75 near v = 0.926, ρ = 3.05.
        let m = sensitivity(peak_frequency(0.926, DALY98), 0.926, DALY98);
        assert!((m - 250.75).abs() < 0.01, "{m}");
        // Best velocity at fixed frequency (§6.2).
        for (rho, v_best) in [(1.0, 3.706), (2.0, 1.599), (4.0, 0.448)] {
            let mut best = (0.0, 0.0);
            let mut v = 0.15f64;
            while v < 80.0 {
                let s = sensitivity(rho, v, DALY98);
                if s > best.0 {
                    best = (s, v);
                }
                v *= 1.0005;
            }
            assert!(rel(best.1, v_best) < 2e-3, "{rho}: {}", best.1);
        }
    }

    #[test]
    fn daly_static_values() {
        let rhos = [0.5, 1.0, 2.0, 4.0, 8.0, 16.0];
        let l50 = [16.1941, 42.0828, 93.7336, 152.507, 106.190, 34.2953];
        let l100 = [16.3645, 42.9098, 97.2741, 163.581, 121.865, 41.9001];
        let big = [54.5400, 122.503, 197.370, 205.326, 112.272, 34.5664];
        for i in 0..6 {
            let r = rhos[i];
            assert!(
                rel(daly_static(r, 0.0, 50.0, 1.0, 0.5, 0.0), l50[i]) < 1e-5,
                "{r}"
            );
            assert!(rel(daly_static(r, 0.0, 100.0, 1.0, 0.5, 0.0), l100[i]) < 1e-5);
            assert!(rel(daly_static(r, 0.0, 50.0, 64.0, 0.5, 0.0), big[i]) < 1e-5);
        }
        let t = 45f64.to_radians();
        assert!(rel(daly_static(4.0, t, 50.0, 1.0, 0.5, 0.0), 150.956) < 1e-5);
        assert!(rel(daly_static(8.0, t, 50.0, 1.0, 0.5, 0.0), 77.1874) < 1e-5);
        assert!(rel(daly_static(16.0, t, 50.0, 1.0, 0.5, 0.0), 17.3397) < 1e-5);
    }
}
