//! Threshold elevation (visual masking, docs/aqm-spec.md §3.11) and the psychometric function (§3.12).
//!
//! `Te(m; s) = (1 + (k1·(k2·|m|)^s)^4)^(1/4)` with Daly's k1 = 0.0153, k2 = 392.5 (W = 6,
//! Q = 0.7; the rounded values the spec's vectors use), and
//! `P = 1 − exp(−(|ΔCn|/Te)^β)`. The pipeline never forms P per channel: it sums
//! `ln(1 − P_kl) = −(|ΔCn|/Te)^β` directly (exact, no exp/log1p round trip).

use super::fastmath;

const K1: f64 = 0.0153;
const K2: f64 = 392.5;
/// `ln(1 − P_kl)` is clamped at this (P_kl ≤ 1 − 1e−15, docs/aqm-spec.md §3.13).
pub(super) const MAX_NEG_LN_1MP: f64 = 34.538_776_394_910_684;

/// Te(m; s) in f64 (reference).
#[cfg(test)]
fn threshold_elevation(m: f64, s: f64) -> f64 {
    let y = K1 * (K2 * m.abs()).powf(s);
    (1.0 + y.powi(4)).powf(0.25)
}

/// Te for the image loops (f32). Large arguments use Te ≈ y (exact to f32) so y⁴ cannot
/// overflow.
#[inline(always)]
pub(super) fn threshold_elevation_f32(m: f32, s: f32, unit_slope: bool) -> f32 {
    let a = (K2 as f32) * m.abs();
    let y = if unit_slope {
        (K1 as f32) * a
    } else {
        (K1 as f32) * fastmath::powf(a, s)
    };
    let y2 = y * y;
    let t = (1.0 + y2 * y2).sqrt().sqrt();
    if y > 1e4 { y } else { t }
}

/// The psychometric function P(x) = 1 − exp(−x^β), x = |ΔCn|/Te.
#[cfg(test)]
pub(super) fn psychometric(x: f64, beta: f64) -> f64 {
    -(-x.abs().powf(beta)).exp_m1()
}

/// x^β for the image loops; β = 3.5 (the default) is x³·√x.
#[inline(always)]
pub(super) fn pow_beta(x: f32, beta: f32, is_3_5: bool) -> f32 {
    if is_3_5 {
        x * x * x * x.sqrt()
    } else {
        fastmath::powf(x, beta)
    }
}

/// JND from probability: J = ln(1 − P)/ln(0.25), P clamped to ≤ 1 − 1e−12.
#[cfg(test)]
pub(crate) fn jnd(p: f64) -> f64 {
    let p = p.clamp(0.0, 1.0 - 1e-12);
    (-p).ln_1p() / 0.25f64.ln() + 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_elevation_table() {
        let m = [0.0, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 100.0];
        let rows = [
            (
                1.0,
                [
                    1.0, 1.031038, 3.011818, 6.006404, 12.010644, 30.026259, 60.052501, 600.525,
                ],
            ),
            (
                0.8,
                [
                    1.0, 1.001721, 1.216577, 1.858913, 3.174400, 6.591689, 11.475442, 72.404101,
                ],
            ),
            (
                0.7,
                [
                    1.0, 1.000397, 1.034225, 1.189727, 1.681202, 3.096321, 5.018230, 25.140822,
                ],
            ),
        ];
        for (s, want) in rows {
            for (mi, w) in m.iter().zip(want) {
                let got = threshold_elevation(*mi, s);
                assert!(((got - w) / w).abs() < 1e-5, "Te({mi}; {s}) = {got} vs {w}");
                let f = threshold_elevation_f32(*mi as f32, s as f32, s == 1.0) as f64;
                assert!(((f - w) / w).abs() < 2e-6, "fast Te({mi}; {s}) = {f}");
            }
        }
        // Huge masks stay finite.
        assert!(threshold_elevation_f32(1e30, 1.0, true).is_finite());
        assert!(threshold_elevation_f32(1e30, 0.7, false).is_finite());
    }

    #[test]
    fn psychometric_and_jnd() {
        for (x, p) in [
            (0.5, 0.084595),
            (1.0, 0.632121),
            (1.097817, 0.75),
            (1.5, 0.983974),
            (2.0, 0.999988),
        ] {
            assert!((psychometric(x, 3.5) - p).abs() < 2e-6, "{x}");
            let fast = 1.0 - (-(pow_beta(x as f32, 3.5, true) as f64)).exp();
            assert!((fast - p).abs() < 2e-6);
            let general = 1.0 - (-(pow_beta(x as f32, 3.5, false) as f64)).exp();
            assert!((general - p).abs() < 2e-6);
        }
        assert!((jnd(0.75) - 1.0).abs() < 1e-12);
        assert!((jnd(0.9375) - 2.0).abs() < 1e-12);
        assert!((jnd(0.5) - 0.5).abs() < 1e-12);
        assert!(jnd(1.0) < 19.94 && jnd(1.0) > 19.92);
        assert_eq!(jnd(0.0).to_bits(), 0.0f64.to_bits());
    }
}
