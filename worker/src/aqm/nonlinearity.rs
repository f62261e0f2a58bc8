//! The amplitude nonlinearity (docs/aqm-spec.md §3.5): each pixel's luminance L (cd/m²) compressed to
//! "CRT units" R ∈ [0, 100), `R = 100 / (1 + 12.6·L^−0.37)` (Daly 1993 with the pixel adapted
//! to itself, renormalised as in HDR-VDP-1). The bands of the cortex transform live in R.

/// R(L) in f64 (reference). L = 0 gives 0 exactly (0^−0.37 = ∞).
#[cfg(test)]
pub(crate) fn response(l: f64) -> f64 {
    if l.is_nan() || l <= 0.0 {
        return 0.0;
    }
    100.0 / (1.0 + 12.6 * l.powf(-0.37))
}

/// Local log-slope g(L) = d ln R / d ln L = 0.37·(1 − R/100).
#[cfg(test)]
fn log_slope(l: f64) -> f64 {
    0.37 * (1.0 - response(l) / 100.0)
}

/// R(L) for the image loops (f32 result, f32 fast power; relative error < 1e-6). Branch-free
/// (a select) so the loops calling it vectorise; L ≤ 0 or NaN gives 0.
#[inline(always)]
pub(super) fn response_f32(l: f32) -> f32 {
    let x = l.max(f32::MIN_POSITIVE);
    let p = super::fastmath::exp2(-0.37 * super::fastmath::ln(x) * std::f32::consts::LOG2_E);
    let r = 100.0 / (1.0 + 12.6 * p);
    if l > 0.0 { r } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_of_spec_6_4() {
        let t = [
            (0.0, 0.0),
            (0.01, 1.423647),
            (0.5, 5.785816),
            (1.0, 7.352941),
            (10.0, 15.686516),
            (50.0, 25.232541),
            (100.0, 30.369078),
            (1000.0, 50.554293),
            (1e6, 92.943497),
        ];
        for (l, r) in t {
            let got = response(l);
            assert!((got - r).abs() <= 1e-5 * r.max(1e-300), "R({l}) = {got}");
            let fast = response_f32(l as f32) as f64;
            assert!(
                (fast - r).abs() <= 2e-6 * r.max(1e-300),
                "fast R({l}) = {fast}"
            );
        }
        assert!((log_slope(50.0) - 0.27664).abs() < 1e-5);
        assert_eq!(response(f64::NAN), 0.0);
        assert!(response(f64::INFINITY) == 100.0);
        // R(1e30) = 100·(1 − 1e−10): 100 in f32, still finite and in range.
        assert!(response_f32(1e30) <= 100.0 && response_f32(1e30) > 99.0);
    }
}
