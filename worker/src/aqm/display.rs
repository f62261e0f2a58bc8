//! Sanitisation (docs/aqm-spec.md §3.2), luminance, shared exposure and the display model (§3.3), and the
//! area-average downscale (§3.4): radiance in, displayed luminance L (cd/m²) out.
//!
//! The `Clipped` display is the job's display transform: each pixel goes through
//! [`glimpse_common::display::DisplayTransform::encode`], the same function the delivered
//! previews are encoded with, so the metric sees the frames as the viewer does.

use glimpse_common::aqm_params::{AqmParams, DisplayModel};
use glimpse_common::display::DisplayTransform;
use std::sync::{Mutex, OnceLock};

use rayon::prelude::*;

pub use glimpse_common::display::luminance;

/// NaN and −∞ → 0, negatives → 0, +∞ kept (the display clips it). Returns the value and
/// whether it was non-finite. Branch-free (`max` returns the other operand for NaN), so the
/// loops calling it vectorise.
#[inline(always)]
fn sanitize(v: f32) -> (f32, bool) {
    (v.max(0.0), !v.is_finite())
}

kernel! {
    /// Sanitised luminance of a run of RGB pixels; returns the number with a non-finite value.
    fn sanitized_rgb_run(o: &mut [f32], c: &[[f32; 3]], bad: &mut usize) {
        let mut n = 0;
        for (o, c) in o.iter_mut().zip(c) {
            let (r, a) = sanitize(c[0]);
            let (g, b) = sanitize(c[1]);
            let (bl, d) = sanitize(c[2]);
            *o = luminance([r, g, bl]);
            n += (a | b | d) as usize;
        }
        *bad = n;
    }
}

kernel! {
    /// Sanitised values of a run of luminance pixels; returns the number non-finite.
    fn sanitized_run(o: &mut [f32], c: &[f32], bad: &mut usize) {
        let mut n = 0;
        for (o, &v) in o.iter_mut().zip(c) {
            let (x, a) = sanitize(v);
            *o = x;
            n += a as usize;
        }
        *bad = n;
    }
}

/// Sanitised luminance of one image and the number of pixels that had a non-finite value.
pub(super) fn sanitized_luminance(pixels: super::Pixels<'_>) -> (Vec<f32>, usize) {
    const CH: usize = 8192;
    let mut out = vec![0f32; pixels.len()];
    let bad = match pixels {
        super::Pixels::Rgb(p) => out
            .par_chunks_mut(CH)
            .zip(p.par_chunks(CH))
            .map(|(o, c)| {
                let mut bad = 0;
                sanitized_rgb_run(o, c, &mut bad);
                bad
            })
            .sum(),
        super::Pixels::Luminance(p) => out
            .par_chunks_mut(CH)
            .zip(p.par_chunks(CH))
            .map(|(o, c)| {
                let mut bad = 0;
                sanitized_run(o, c, &mut bad);
                bad
            })
            .sum(),
    };
    (out, bad)
}

/// Linear-interpolated percentile `q` ∈ [0, 1] of `v` (reordered in place).
pub(super) fn percentile(v: &mut [f32], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let pos = q * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let frac = pos - lo as f64;
    let (_, &mut a, rest) = v.select_nth_unstable_by(lo, |x, y| x.total_cmp(y));
    let b = if frac > 0.0 && !rest.is_empty() {
        rest.iter().copied().fold(f32::INFINITY, f32::min)
    } else {
        a
    };
    a as f64 + frac * (b as f64 - a as f64)
}

/// Histogram of the finite non-negative values of `a` ∪ `b` by the top 12 bits of their f32
/// bit patterns (monotone for x ≥ 0; −0 counts as 0), for exact order statistics: one
/// parallel pass here, then [`Self::kth_pair`] gathers and selects within only the one or two
/// buckets it needs. Counts are integers, so the histogram does not depend on how the values
/// were split between threads; the selection is exact, so neither do the results. The
/// counters (8 KB per thread: they stay in L1 while counting, and clearing, merging and
/// scanning them costs next to nothing; a bucket spans 1/8 octave, so the gather finds a few
/// percent of the values at most for natural images) are pooled.
pub(super) struct OrderStats<'a> {
    a: &'a [f32],
    b: &'a [f32],
    /// `parts` histograms side by side while counting; the first one holds the sum.
    hists: Vec<u32>,
    parts: usize,
    /// Number of finite non-negative values.
    pub(crate) count: usize,
}

/// Keys of finite non-negative f32 values are below 0x7F8 (0x7F8 is +∞); one more bucket
/// collects everything else (negative, ∞, NaN) so the counting loop needs no branch.
const BUCKETS: usize = 0x7F8;
type Hist = [u32; BUCKETS + 1];
/// Fewest values per parallel part of the histogram and gather passes.
const ORDER_CHUNK: usize = 1 << 14;

/// Bucket of a value: < [`BUCKETS`] exactly for the finite non-negative ones. `+ 0.0` maps
/// −0 to +0; negative values keep their sign bit and NaN/∞ their all-ones exponent, so all
/// of those land on keys ≥ `BUCKETS`.
#[inline(always)]
fn bucket(v: f32) -> usize {
    (((v + 0.0).to_bits() >> 20) as usize).min(BUCKETS)
}

kernel! {
    /// Count a run of values into `h`. Four interleaved streams: neighbouring pixels often
    /// share a bucket, and one stream would chain every increment through the same counter.
    fn count_run(h: &mut Hist, c: &[f32]) {
        let q = c.len() / 4;
        let (c0, rest) = c.split_at(q);
        let (c1, rest) = rest.split_at(q);
        let (c2, rest) = rest.split_at(q);
        let (c3, tail) = rest.split_at(q);
        for i in 0..q {
            h[bucket(c0[i])] += 1;
            h[bucket(c1[i])] += 1;
            h[bucket(c2[i])] += 1;
            h[bucket(c3[i])] += 1;
        }
        for &v in tail {
            h[bucket(v)] += 1;
        }
    }
}

kernel! {
    /// Append the values of `c` in buckets `lo` or `hi` (as +0 for −0) to `out`; blocks of
    /// 16 are tested at once (hits are rare).
    fn gather_run(c: &[f32], lo: usize, hi: usize, out: &mut Vec<f32>) {
        let mut blocks = c.chunks_exact(16);
        for blk in &mut blocks {
            let hit = blk.iter().fold(false, |h, &v| {
                let i = bucket(v);
                h | (i == lo) | (i == hi)
            });
            if hit {
                for &v in blk {
                    let i = bucket(v);
                    if (i == lo) | (i == hi) {
                        out.push(v + 0.0);
                    }
                }
            }
        }
        for &v in blocks.remainder() {
            let i = bucket(v);
            if (i == lo) | (i == hi) {
                out.push(v + 0.0);
            }
        }
    }
}

fn hist_pool() -> &'static Mutex<Vec<Vec<u32>>> {
    static POOL: OnceLock<Mutex<Vec<Vec<u32>>>> = OnceLock::new();
    POOL.get_or_init(|| Mutex::new(Vec::new()))
}

/// Part `i` of `parts` of `x` (contiguous, in order, covering `x`).
fn part(x: &[f32], i: usize, parts: usize) -> &[f32] {
    &x[x.len() * i / parts..x.len() * (i + 1) / parts]
}

impl Drop for OrderStats<'_> {
    fn drop(&mut self) {
        let mut pool = hist_pool().lock().unwrap_or_else(|e| e.into_inner());
        if pool.len() < 4 {
            pool.push(std::mem::take(&mut self.hists));
        }
    }
}

impl<'a> OrderStats<'a> {
    pub(crate) fn new(a: &'a [f32], b: &'a [f32]) -> OrderStats<'a> {
        let parts = (a.len() + b.len())
            .div_ceil(ORDER_CHUNK)
            .clamp(1, rayon::current_num_threads().max(1));
        let n = BUCKETS + 1;
        let mut hists = hist_pool()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .pop()
            .unwrap_or_default();
        hists.resize(parts * n, 0);
        hists.par_chunks_mut(n).enumerate().for_each(|(i, h)| {
            let h: &mut Hist = h.try_into().expect("one histogram");
            h.fill(0);
            count_run(h, part(a, i, parts));
            count_run(h, part(b, i, parts));
        });
        let (first, rest) = hists.split_at_mut(n);
        for h in rest.chunks(n) {
            first.iter_mut().zip(h).for_each(|(p, q)| *p += q);
        }
        let count = first[..BUCKETS].iter().map(|&c| c as usize).sum();
        OrderStats {
            a,
            b,
            hists,
            parts,
            count,
        }
    }

    /// The `k`-th and `(k+1)`-th smallest values (0-based), exactly; the second is the first
    /// when there are only k + 1 values. `None` if there are ≤ k values.
    fn kth_pair(&self, k: usize) -> Option<(f32, f32)> {
        if self.count <= k {
            return None;
        }
        let (mut seen, mut below) = (0usize, 0usize);
        let (mut lo, mut hi) = (None, None);
        for (i, &c) in self.hists[..BUCKETS].iter().enumerate() {
            let c = c as usize;
            if lo.is_none() && seen + c > k {
                lo = Some(i);
                below = seen;
            }
            if seen + c > k + 1 {
                hi = Some(i);
                break;
            }
            seen += c;
        }
        let lo = lo?;
        let hi = hi.unwrap_or(lo);
        let (a, b, parts) = (self.a, self.b, self.parts);
        let found: Vec<Vec<f32>> = (0..parts)
            .into_par_iter()
            .map(|i| {
                let mut out = Vec::new();
                gather_run(part(a, i, parts), lo, hi, &mut out);
                gather_run(part(b, i, parts), lo, hi, &mut out);
                out
            })
            .collect();
        let mut vals = found.concat();
        // Exact selection (the same two values a full sort would put there).
        let (_, &mut first, rest) = vals.select_nth_unstable_by(k - below, |x, y| x.total_cmp(y));
        let second = rest.iter().copied().min_by(f32::total_cmp).unwrap_or(first);
        Some((first, second))
    }

    /// The `q` quantile (linear interpolation between order statistics, as [`percentile`]);
    /// 0 when there are no values.
    pub(super) fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let pos = q * (self.count - 1) as f64;
        let lo = pos.floor() as usize;
        let frac = pos - lo as f64;
        match self.kth_pair(lo) {
            None => 0.0,
            Some((a, b)) => {
                let b = if frac > 0.0 { b } else { a };
                a as f64 + frac * (b as f64 - a as f64)
            }
        }
    }
}

/// The exposure e shared by both images: the given one, or the job's `auto` rule
/// ([`glimpse_common::display::auto_exposure_of_luminance`]) on the finite positive values of
/// both images. The `Absolute` display uses 1 when not given.
pub(crate) fn exposure(ya: &[f32], yb: &[f32], params: &AqmParams) -> f64 {
    if let Some(e) = params.exposure {
        return e;
    }
    if params.display == DisplayModel::Absolute {
        return 1.0;
    }
    let candidates: Vec<f32> = ya.iter().chain(yb).copied().collect();
    glimpse_common::display::auto_exposure_of_luminance(candidates, Vec::new()).exposure
}

kernel! {
    /// Displayed luminance (cd/m²) of a run of RGB pixels through the display transform;
    /// returns the number with a non-finite channel.
    fn displayed_rgb_run(
        o: &mut [f32],
        c: &[[f32; 3]],
        t: &DisplayTransform,
        black: f32,
        range: f32,
        bad: &mut usize,
    ) {
        let mut n = 0;
        for (o, c) in o.iter_mut().zip(c) {
            n += c.iter().any(|v| !v.is_finite()) as usize;
            *o = black + range * luminance(t.encode(*c));
        }
        *bad = n;
    }
}

kernel! {
    /// [`displayed_rgb_run`] for luminance pixels (a grey pixel: the curve of `e·Y`).
    fn displayed_luminance_run(
        o: &mut [f32],
        c: &[f32],
        t: &DisplayTransform,
        black: f32,
        range: f32,
        bad: &mut usize,
    ) {
        let mut n = 0;
        for (o, &v) in o.iter_mut().zip(c) {
            n += !v.is_finite() as usize;
            *o = black + range * t.encode([v; 3])[0];
        }
        *bad = n;
    }
}

/// The `Clipped` display (docs/aqm-spec.md §3.3, as revised for Glimpse): displayed luminance
/// `L = L_black + (L_peak − L_black)·Y(encode(RGB)) + L_ambient` of every pixel, through the
/// display transform `t` (exposure and tone curve), and the number of pixels with a
/// non-finite value (sanitised: NaN and −∞ → 0, +∞ → the curve's white).
pub fn displayed_luminance(
    pixels: super::Pixels<'_>,
    t: &DisplayTransform,
    params: &AqmParams,
) -> (Vec<f32>, usize) {
    const CH: usize = 8192;
    let black = (params.black_luminance + params.ambient_luminance) as f32;
    let range = (params.peak_luminance - params.black_luminance) as f32;
    let mut out = vec![0f32; pixels.len()];
    let bad = match pixels {
        super::Pixels::Rgb(p) => out
            .par_chunks_mut(CH)
            .zip(p.par_chunks(CH))
            .map(|(o, c)| {
                let mut bad = 0;
                displayed_rgb_run(o, c, t, black, range, &mut bad);
                bad
            })
            .sum(),
        super::Pixels::Luminance(p) => out
            .par_chunks_mut(CH)
            .zip(p.par_chunks(CH))
            .map(|(o, c)| {
                let mut bad = 0;
                displayed_luminance_run(o, c, t, black, range, &mut bad);
                bad
            })
            .sum(),
    };
    (out, bad)
}

/// The `Absolute` display (the spec's §6.7 test configuration): inputs already are
/// luminance in cd/m², times `e`, plus ambient; +∞ maps to the largest finite input value.
pub(super) fn apply_absolute_display(y: &mut [f32], e: f64, max_finite: f32, params: &AqmParams) {
    let e32 = e as f32;
    let amb = params.ambient_luminance as f32;
    y.iter_mut().for_each(|v| {
        let x = if *v == f32::INFINITY { max_finite } else { *v };
        let l = x * e32;
        *v = if l.is_finite() { l } else { f32::MAX } + amb;
    });
}

/// Largest finite value of two images (0 if none).
pub(super) fn max_finite(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .chain(b)
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f32::max)
}

/// Area-average (box-integration) resampling weights from `n_in` to `n_out` samples:
/// for each output sample, the (input index, weight) pairs, weights summing to 1.
fn box_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let x0 = o as f64 * scale;
            let x1 = (o + 1) as f64 * scale;
            let mut w = Vec::new();
            let mut i = x0.floor() as usize;
            while (i as f64) < x1 && i < n_in {
                let lo = x0.max(i as f64);
                let hi = x1.min(i as f64 + 1.0);
                if hi > lo {
                    w.push((i, ((hi - lo) / scale) as f32));
                }
                i += 1;
            }
            w
        })
        .collect()
}

/// Separable box resampling of a `h × w` map of `C`-vectors to `ho × wo`.
pub fn box_resample<const C: usize>(
    src: &[[f32; C]],
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
) -> Vec<[f32; C]> {
    let wx = box_weights(w, wo);
    let wy = box_weights(h, ho);
    // Horizontal pass: h × wo.
    let mut tmp = vec![[0f32; C]; h * wo];
    tmp.par_chunks_mut(wo).enumerate().for_each(|(y, row)| {
        for (o, ws) in wx.iter().enumerate() {
            let mut acc = [0f32; C];
            for &(i, wt) in ws {
                for c in 0..C {
                    acc[c] += wt * src[y * w + i][c];
                }
            }
            row[o] = acc;
        }
    });
    let mut out = vec![[0f32; C]; ho * wo];
    out.par_chunks_mut(wo).enumerate().for_each(|(o, row)| {
        for &(i, wt) in &wy[o] {
            for (x, v) in row.iter_mut().enumerate() {
                for c in 0..C {
                    v[c] += wt * tmp[i * wo + x][c];
                }
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glimpse_common::aqm_params::AqmParams;

    #[test]
    fn order_stats_match_a_sort() {
        // Duplicates, −0, values spanning many buckets and several in one bucket, plus
        // values the statistics must skip (NaN, ±∞, negatives).
        let mut x = 0x9e37_79b9u32;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        let a: Vec<f32> = (0..70_000)
            .map(|i| match i % 7 {
                0 => 1.0 + (rnd() % 50) as f32 * 1e-6, // one bucket, many ties
                1 => -0.0,
                2 => f32::INFINITY,
                3 => f32::NAN,
                4 => -2.5,
                _ => (rnd() % 1_000_000) as f32 * 0.37,
            })
            .collect();
        let b: Vec<f32> = (0..3_001).map(|i| (i % 17) as f32 * 1e3).collect();
        let mut want: Vec<f32> = a
            .iter()
            .chain(&b)
            .copied()
            .filter(|v| v.is_finite() && *v >= 0.0)
            .map(|v| v + 0.0)
            .collect();
        want.sort_by(f32::total_cmp);
        let stats = OrderStats::new(&a, &b);
        assert_eq!(stats.count, want.len());
        for k in [0, 1, 9_999, 10_000, 33_333, want.len() - 2, want.len() - 1] {
            let (first, second) = stats.kth_pair(k).unwrap();
            assert_eq!(first + 0.0, want[k], "k = {k}");
            assert_eq!(
                second + 0.0,
                want[(k + 1).min(want.len() - 1)],
                "k + 1 = {}",
                k + 1
            );
        }
        assert!(stats.kth_pair(want.len()).is_none());
        for q in [0.0, 0.5, 0.95, 0.995, 1.0] {
            let mut v = want.clone();
            assert_eq!(stats.quantile(q), percentile(&mut v, q), "q = {q}");
        }
        assert_eq!(OrderStats::new(&[], &[f32::NAN]).quantile(0.95), 0.0);
    }

    #[test]
    fn box_weights_sum_to_one_and_average() {
        for (n, m) in [(10, 3), (1024, 256), (7, 7), (5, 2)] {
            for ws in box_weights(n, m) {
                let s: f32 = ws.iter().map(|w| w.1).sum();
                assert!((s - 1.0).abs() < 1e-5);
            }
        }
        let src: Vec<[f32; 1]> = (0..16).map(|i| [i as f32]).collect();
        let out = box_resample(&src, 4, 4, 2, 2);
        assert_eq!(out, vec![[2.5], [4.5], [10.5], [12.5]]);
    }

    #[test]
    fn sanitize_and_percentile() {
        assert_eq!(sanitize(f32::NAN), (0.0, true));
        assert_eq!(sanitize(f32::NEG_INFINITY), (0.0, true));
        assert_eq!(sanitize(-3.0), (0.0, false));
        assert_eq!(sanitize(f32::INFINITY), (f32::INFINITY, true));
        let mut v: Vec<f32> = (0..=200).map(|i| i as f32).collect();
        assert!((percentile(&mut v, 0.995) - 199.0).abs() < 1e-9);
        let mut v = vec![0.0, 10.0];
        assert!((percentile(&mut v, 0.5) - 5.0).abs() < 1e-9);
        // The standalone exposure is the job rule on both images together, Inf and 0
        // excluded: here a geometric mean of 1 over the kept values.
        let a: Vec<f32> = vec![0.5; 3000];
        let mut b: Vec<f32> = vec![2.0; 3000];
        b[7] = f32::INFINITY;
        b[8] = 0.0;
        let p = AqmParams::default();
        let e = exposure(&a, &b, &p);
        assert!((e - glimpse_common::display::AUTO_KEY).abs() < 1e-3, "{e}");
        assert_eq!(exposure(&[0.0; 4], &[0.0; 4], &p), 1.0);
    }
}
