//! The cortex transform (docs/aqm-spec.md §3.7): 5 difference-of-mesa radial bands × 6 fan orientation
//! filters plus a Gaussian baseband, 31 channels, all on the normalised frequency plane
//! (cy/px, independent of ppd).
//!
//! [`FilterBank`] tabulates the radial and fan profiles once per padded size on the
//! transposed half-spectrum grid of [`super::fft::Fft2d`]; the pipeline multiplies a spectrum
//! by `dom_k · fan_l` on the fly, so 12 tables serve 31 channels plus the phase-uncertainty
//! low-pass filters (the upper mesa of each band, which is `Σ_{i ≥ k} dom_i + base`).

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

/// Radial DOM bands (k = 1…5) and orientations (l = 1…6).
pub(super) const BANDS: usize = 5;
pub(super) const ORIENTATIONS: usize = 6;

/// Mesa filter with half-amplitude frequency `rho_h`, transition width (2/3)·rho_h.
pub(super) fn mesa(rho: f64, rho_h: f64) -> f64 {
    let t = 2.0 / 3.0 * rho_h;
    if rho <= rho_h - t / 2.0 {
        1.0
    } else if rho >= rho_h + t / 2.0 {
        0.0
    } else {
        0.5 * (1.0 + (PI * (rho - rho_h + t / 2.0) / t).cos())
    }
}

/// Upper edge of the last mesa, the baseband cut-off: (4/3)·2^−5 cy/px.
const BASE_EDGE: f64 = 4.0 / 3.0 / 32.0;
/// Baseband Gaussian σ = edge / 3.
const BASE_SIGMA: f64 = BASE_EDGE / 3.0;

/// The baseband: a Gaussian truncated at the upper edge of the last mesa.
pub(crate) fn base(rho: f64) -> f64 {
    if rho < BASE_EDGE {
        (-rho * rho / (2.0 * BASE_SIGMA * BASE_SIGMA)).exp()
    } else {
        0.0
    }
}

/// DOM band k = 1…5 (clamped at 0 against round-off).
fn dom(k: usize, rho: f64) -> f64 {
    assert!((1..=BANDS).contains(&k));
    let hi = mesa(rho, 2f64.powi(-(k as i32 - 1)));
    let lo = if k < BANDS {
        mesa(rho, 2f64.powi(-(k as i32)))
    } else {
        base(rho)
    };
    (hi - lo).max(0.0)
}

/// Fan filter l = 1…6 for a frequency vector at angle `theta` (radians).
fn fan(l: usize, theta: f64) -> f64 {
    assert!((1..=ORIENTATIONS).contains(&l));
    let centre = (l - 1) as f64 * PI / ORIENTATIONS as f64;
    let width = PI / ORIENTATIONS as f64;
    let d = (theta - centre).rem_euclid(PI);
    let d = d.min(PI - d);
    if d <= width {
        0.5 * (1.0 + (PI * d / width).cos())
    } else {
        0.0
    }
}

/// Signed frequency (cycles per sample) of FFT index `i` of an `n`-point transform.
fn freq(i: usize, n: usize) -> f64 {
    if i < n.div_ceil(2) {
        i as f64 / n as f64
    } else {
        (i as f64 - n as f64) / n as f64
    }
}

type BankCache = HashMap<(usize, usize), Arc<FilterBank>>;
/// One spectrum row's radial and fan values.
type ProfileRow = (Vec<[f32; 6]>, Vec<[f32; 6]>);

/// Radial and fan profiles tabulated on one padded size's half-spectrum grid (f32).
pub(super) struct FilterBank {
    /// `radial[k-1]` = dom_k for k = 1…5, `radial[5]` = base.
    pub(crate) radial: [Vec<f32>; 6],
    /// `fans[l-1]` = fan_l.
    pub(super) fans: [Vec<f32>; 6],
    /// `lowpass[k-1]` = mesa(ρ; 2^−(k−1)) = Σ_{i ≥ k} dom_i + base, k = 1…5: the
    /// phase-uncertainty filter of band k.
    pub(super) lowpass: [Vec<f32>; 5],
    /// Support of each table in spectrum rows: row `u ≥ limit` is all zero (the FFTs skip
    /// those columns). `radial_limit[k]`, `lowpass_limit[k]`, and `channel_limit[k][l]` for
    /// the product dom_k · fan_l.
    pub(super) radial_limit: [usize; 6],
    pub(super) lowpass_limit: [usize; 5],
    pub(super) channel_limit: [[usize; 6]; 5],
}

/// 1 + the last spectrum row (of `height` bins each) where `f(i)` is nonzero; 0 if none.
fn row_limit(n: usize, height: usize, f: impl Fn(usize) -> bool) -> usize {
    (0..n / height)
        .rev()
        .find(|&u| (u * height..(u + 1) * height).any(&f))
        .map_or(0, |u| u + 1)
}

impl FilterBank {
    /// The cached bank for a padded `height × width` grid.
    pub(crate) fn get(height: usize, width: usize) -> Arc<FilterBank> {
        static CACHE: OnceLock<Mutex<BankCache>> = OnceLock::new();
        let cache = CACHE.get_or_init(|| Mutex::new(HashMap::new()));
        if let Some(b) = cache
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&(height, width))
        {
            return b.clone();
        }
        let bank = Arc::new(FilterBank::build(height, width));
        let mut c = cache.lock().unwrap_or_else(|e| e.into_inner());
        if c.len() >= 4 {
            c.clear();
        }
        c.insert((height, width), bank.clone());
        bank
    }

    fn build(height: usize, width: usize) -> FilterBank {
        let half = width / 2 + 1;
        let n = half * height;
        let mut radial: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; n]);
        let mut fans: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; n]);
        // Fill per u-row (transposed layout: bin (u, w) at u·height + w).
        let rows: Vec<ProfileRow> = (0..half)
            .into_par_iter()
            .map(|u| {
                let fx = freq(u, width);
                let mut r = Vec::with_capacity(height);
                let mut f = Vec::with_capacity(height);
                for w in 0..height {
                    let fy = freq(w, height);
                    let rho = (fx * fx + fy * fy).sqrt();
                    let theta = fy.atan2(fx);
                    let mut rr = [0f32; 6];
                    for (k, v) in rr.iter_mut().enumerate().take(BANDS) {
                        *v = if rho == 0.0 {
                            0.0
                        } else {
                            dom(k + 1, rho) as f32
                        };
                    }
                    rr[5] = base(rho) as f32;
                    let mut ff = [0f32; 6];
                    for (l, v) in ff.iter_mut().enumerate() {
                        *v = fan(l + 1, theta) as f32;
                    }
                    r.push(rr);
                    f.push(ff);
                }
                (r, f)
            })
            .collect();
        for (u, (r, f)) in rows.into_iter().enumerate() {
            for w in 0..height {
                let i = u * height + w;
                for c in 0..6 {
                    radial[c][i] = r[w][c];
                    fans[c][i] = f[w][c];
                }
            }
        }
        let lowpass: [Vec<f32>; 5] = std::array::from_fn(|k| {
            (0..n)
                .map(|i| radial[k..].iter().map(|r| r[i]).sum::<f32>().min(1.0))
                .collect()
        });
        let radial_limit = std::array::from_fn(|k| row_limit(n, height, |i| radial[k][i] != 0.0));
        let lowpass_limit: [usize; 5] =
            std::array::from_fn(|k| row_limit(n, height, |i| lowpass[k][i] != 0.0));
        let channel_limit = std::array::from_fn(|k| {
            std::array::from_fn(|l| row_limit(n, height, |i| radial[k][i] * fans[l][i] != 0.0))
        });
        FilterBank {
            radial,
            fans,
            lowpass,
            radial_limit,
            lowpass_limit,
            channel_limit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::approx_constant)] // 0.70710 is the spec table's corner row, verbatim
    fn filter_values_of_spec_6_3() {
        #[rustfmt::skip]
        let table: [(f64, [f64; 6]); 11] = [
            (0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            (0.02, [0.354588, 0.0, 0.0, 0.0, 0.0, 0.645412]),
            (0.0625, [0.0, 0.0, 0.0, 0.0, 0.5, 0.5]),
            (0.1, [0.0, 0.0, 0.0, 0.095492, 0.904508, 0.0]),
            (0.125, [0.0, 0.0, 0.0, 0.5, 0.5, 0.0]),
            (1.0 / 6.0, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]),
            (0.25, [0.0, 0.0, 0.5, 0.5, 0.0, 0.0]),
            (0.4, [0.0, 0.095492, 0.904508, 0.0, 0.0, 0.0]),
            (0.5, [0.0, 0.5, 0.5, 0.0, 0.0, 0.0]),
            (0.6, [0.0, 0.904508, 0.095492, 0.0, 0.0, 0.0]),
            (0.70710, [0.0, 0.990951, 0.0, 0.0, 0.0, 0.0]),
        ];
        for (rho, want) in table {
            let got = [
                base(rho),
                dom(1, rho),
                dom(2, rho),
                dom(3, rho),
                dom(4, rho),
                dom(5, rho),
            ];
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 2e-6, "rho {rho}: {got:?} vs {want:?}");
            }
        }
        assert!((mesa(0.25, 0.25) - 0.5).abs() < 1e-12);
        for k in 1..=5 {
            let peak = 4.0 / 3.0 * 2f64.powi(-(k as i32));
            assert!((dom(k, peak) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn fan_values_of_spec_6_3() {
        let d = |x: f64| x.to_radians();
        let near = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(near(fan(1, 0.0), 1.0));
        assert!(near(fan(1, d(10.0)), 0.75) && near(fan(2, d(10.0)), 0.25));
        assert!(near(fan(1, d(15.0)), 0.5) && near(fan(2, d(15.0)), 0.5));
        assert!(near(fan(2, d(45.0)), 0.5) && near(fan(3, d(45.0)), 0.5));
        assert!(near(fan(4, d(90.0)), 1.0));
        for t in [170.0, -10.0] {
            assert!(near(fan(1, d(t)), 0.75) && near(fan(6, d(t)), 0.25), "{t}");
        }
        assert!(near(fan(1, d(180.0)), 1.0));
        for i in 0..720 {
            let t = d(i as f64 * 0.5 - 180.0);
            let s: f64 = (1..=6).map(|l| fan(l, t)).sum();
            assert!(near(s, 1.0));
        }
    }

    #[test]
    fn row_limits_bound_the_support() {
        let bank = FilterBank::build(96, 80);
        let h = 96;
        let check = |t: &[f32], lim: usize| {
            assert!(t[lim * h..].iter().all(|&v| v == 0.0));
            assert!(lim == 0 || t[(lim - 1) * h..lim * h].iter().any(|&v| v != 0.0));
        };
        for k in 0..6 {
            check(&bank.radial[k], bank.radial_limit[k]);
        }
        for k in 0..5 {
            check(&bank.lowpass[k], bank.lowpass_limit[k]);
            for l in 0..6 {
                let p: Vec<f32> = bank.radial[k]
                    .iter()
                    .zip(&bank.fans[l])
                    .map(|(a, b)| a * b)
                    .collect();
                check(&p, bank.channel_limit[k][l]);
            }
        }
        // Low bands are band-limited: the baseband uses < 1/10 of the 41 spectrum rows.
        assert!(bank.radial_limit[5] <= 4 && bank.radial_limit[0] == 41);
        assert!(bank.channel_limit[0][3] < 41);
    }

    #[test]
    fn channels_sum_to_one_on_a_256_grid() {
        let bank = FilterBank::build(256, 256);
        let n = bank.radial[0].len();
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for i in 1..n {
            let mut s = bank.radial[5][i] as f64;
            for k in 0..5 {
                for l in 0..6 {
                    s += (bank.radial[k][i] * bank.fans[l][i]) as f64;
                }
            }
            lo = lo.min(s);
            hi = hi.max(s);
        }
        assert!((lo - 0.99095).abs() < 1e-4, "min {lo}");
        assert!((hi - 1.0).abs() < 1e-5, "max {hi}");
    }
}
