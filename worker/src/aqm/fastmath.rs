//! Branch-free f32 `exp2`/`exp`/`ln` for the per-pixel loops of the pipeline.
//!
//! The CSF, masking and psychometric steps evaluate a few transcendental functions per pixel
//! and channel (31 channels); libm's scalar calls would cost more than the FFTs. These
//! polynomial versions have a relative error below 3e-7 (about 2 ulp of f32) and are written
//! without branches (and without `mul_add`, which is a libm call without FMA) so LLVM vectorises the loops that call them. The reference formulas
//! (`csf`, `masking`) stay in f64; only the image loops use these.

/// 2^x for x in f32, relative error < 2e-7; x is clamped to [−126, 127].
///
/// Rounding uses the 1.5·2²³ magic constant instead of `f32::round` (a libm call without
/// SSE4.1), and the integer part is read from the same bits, so the body is plain SSE2.
#[inline(always)]
pub(super) fn exp2(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2^23
    let x = x.clamp(-126.0, 127.0);
    let t = x + MAGIC;
    let xi = t - MAGIC; // round to nearest
    let i = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let f = (x - xi) * std::f32::consts::LN_2; // |f| ≤ ln2/2
    // Taylor series of e^f to degree 7: truncation < 6e-9 on |f| ≤ 0.347.
    let p = 1.0 / 5040.0_f32;
    let p = p * f + 1.0 / 720.0;
    let p = p * f + 1.0 / 120.0;
    let p = p * f + 1.0 / 24.0;
    let p = p * f + 1.0 / 6.0;
    let p = p * f + 0.5;
    let p = p * f + 1.0;
    let p = p * f + 1.0;
    let bits = ((i + 127) as u32) << 23;
    p * f32::from_bits(bits)
}

/// e^x, relative error < 2e-7·(1 + |x|) (f32 range reduction); underflows to ~1e-38 for x < −87 (callers treat that as 0).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    exp2(x * std::f32::consts::LOG2_E)
}

/// ln x for finite x > 0 (normal range), absolute error < 2e-7 near 1, relative elsewhere.
#[inline(always)]
pub(crate) fn ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // [1, 2)
    // Map m to [sqrt(1/2), sqrt(2)) for a symmetric range.
    let big = m > std::f32::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = if big { e + 1 } else { e };
    // ln(m) = 2 atanh(t), t = (m − 1)/(m + 1), |t| < 0.1716.
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let p = 0.111_111_11_f32; // 1/9
    let p = p * t2 + 0.142_857_15; // 1/7
    let p = p * t2 + 0.2;
    let p = p * t2 + 0.333_333_34;
    let p = p * t2 + 1.0;
    2.0 * t * p + e as f32 * std::f32::consts::LN_2
}

/// e^x in f64 for x ≤ 0, relative error < 4e-16, branch-free (vectorises); 0 below −700
/// (callers need e^x only against 1).
#[inline(always)]
pub(super) fn exp_f64(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5·2^52
    const LN2_HI: f64 = 0.693_147_180_369_123_8;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    let x = x.clamp(-700.0, 0.0);
    let t = x * std::f64::consts::LOG2_E + MAGIC;
    let k = t - MAGIC; // round to nearest
    let i = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i64;
    let r = (x - k * LN2_HI) - k * LN2_LO; // |r| ≤ ln2/2
    // Taylor series of e^r to degree 12: truncation < 2e-17 on |r| ≤ 0.347.
    let mut p = 1.0 / 479_001_600.0;
    for c in [
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    let bits = ((i + 1023) as u64) << 52;
    p * f64::from_bits(bits)
}

/// x^y for x ≥ 0 (0^y = 0 for y > 0).
#[inline(always)]
pub(crate) fn powf(x: f32, y: f32) -> f32 {
    let r = exp2(y * ln(x.max(1e-37)) * std::f32::consts::LOG2_E);
    if x > 0.0 { r } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_ln_match_libm() {
        let mut worst_exp = 0.0f64;
        let mut worst_ln = 0.0f64;
        let mut x = -80.0f64;
        while x < 80.0 {
            let xf = x as f32;
            let e = exp(xf) as f64;
            // f32 range reduction costs ~6e−8·|x·log2 e| relative on top of the polynomial.
            let err = (e / (xf as f64).exp() - 1.0).abs() / (1.0 + x.abs());
            worst_exp = worst_exp.max(err);
            x += 0.0137;
        }
        let mut y = 1e-30f64;
        while y < 1e30 {
            let l = ln(y as f32) as f64;
            let r = (y as f32 as f64).ln();
            worst_ln = worst_ln.max((l - r).abs() / r.abs().max(1.0));
            y *= 1.0137;
        }
        assert!(worst_exp < 5e-7, "exp rel error {worst_exp}");
        assert!(worst_ln < 5e-7, "ln error {worst_ln}");
        assert_eq!(powf(0.0, 3.5), 0.0);
        assert!((powf(2.0, 0.7) as f64 / 2f64.powf(0.7) - 1.0).abs() < 1e-6);
        assert!(exp(-200.0) < 1e-37);
        let mut worst = 0.0f64;
        let mut x = -745.0f64;
        while x <= 0.0 {
            let rel = (exp_f64(x) / x.exp() - 1.0).abs();
            if x >= -700.0 {
                worst = worst.max(rel);
            }
            x += 0.00731;
        }
        assert!(worst < 4e-16, "exp_f64 rel error {worst}");
        assert_eq!(exp_f64(0.0), 1.0);
        assert!(exp_f64(-745.0) < 1e-300);
        assert!(exp(200.0).is_finite());
    }
}
