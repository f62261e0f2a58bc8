//! The AQM pipeline (docs/aqm-spec.md §2–§3): display → (downscale) → nonlinearity → pad → FFT →
//! 31 cortex channels streamed one at a time → CSF-normalised contrast → masking →
//! psychometric function → probability summation → maps and summaries.
//!
//! Cost and memory: the two forward spectra stay resident; each channel is filtered, inverse
//! transformed and folded into one f64 accumulator of `Σ ln(1 − P_kl)` before the next one
//! starts, so no band images are held. The accumulator sums `−(|ΔCn|/Te)^β` directly (that
//! *is* `ln(1 − P_kl)`), which needs no exp/log1p per channel. FFT counts per comparison
//! (padded size n, real FFTs):
//! * `PerChannel`: 2 + 31·(2 inverse + 2 forward + 2 inverse masking) = 188;
//! * `RadialOnly`: 2 + 5·(2 + 2 + 2) masks + 6 (masked baseband) + 30 = 68 — the oriented
//!   *differences* use the linearity of the transform, `IFFT((F_a − F_b)·H)`, one inverse
//!   each;
//! * `None`: 2 + 31 = 33 (the same linearity).
//!
//! Speed (measured with `glimpse bench aqm`, which compares against the same number of bare
//! FFTs):
//! * Fused row passes: the column pass of a band's inverse leaves tiles; the row pass is run
//!   row by row ([`Fft2d::inverse_row`]) inside the pipeline's own parallel row loop, and each
//!   real row goes straight into the per-pixel kernel (CSF, Te, |ΔCn|, psychometric
//!   function, accumulation) while it is in cache. No band image is written and re-read;
//!   difference channels and the last phase-uncertainty inverse transform only the crop rows.
//! * Difference groups: the difference channels of one velocity class (five bands of one
//!   orientation) run their column passes first, then share one pass over the crop rows, so
//!   the class's CSF inputs (projected speed, `v·k(v)`) are computed once per row from
//!   the padded velocity instead of stored per class and re-read per band, and the
//!   accumulator row stays in cache across the five bands. The per-pixel sums are the same,
//!   in the same order, as one channel at a time. The five bands' CSF rows come from one
//!   `exp` per pixel ([`csf::BandPowers`]: the bands' α are 12, 8, 4, 2, 1 × α_4, so the
//!   other exponentials are squarings and one product; outputs move by ≤ 1e-7 in P).
//!   With a velocity map and β = 3.5 (the default) a crop row takes two kernels: the class
//!   maps and the five CSF rows straight from the padded velocity ([`group_sens_rows`]),
//!   then the five bands' x^β in f32 and one f64 accumulator pass ([`group_acc_row`]).
//!   Classes run in batches whose tile sets fit the threads' L2 caches
//!   ([`tile_budget_bytes`]): a batch's column passes share one parallel region
//!   ([`Fft2d::inverse_columns_many`], block-major, so the bands of a class filter the same
//!   source block from cache) and its classes one row pass, which reads the tiles back from
//!   L2. Small frames batch several classes (a fork/join costs 10–50 µs on 2 cores); from
//!   256² up a batch is one class.
//! * Pruned column passes: every filter's support in spectrum rows is tabulated once per size
//!   ([`FilterBank`]); column FFTs of rows the filter zeroes are skipped. This is exact (the
//!   skipped FFTs would produce zeros) and roughly halves the cost of the low bands.
//! * Kernels: per-row element-wise functions compiled for the baseline target and for AVX2
//!   (picked at run time, no FMA): the rounding is the same in both, so results do not depend
//!   on the CPU. Transcendentals use [`fastmath`] (f32, ≤ 3e-7 relative).
//! * f32 everywhere except the means, the `Σ ln(1 − P)` accumulator and the summaries (f64):
//!   the transforms, band images, CSF and Te maps are f32. The FFT round-off (~1e-7 relative
//!   to the band energy) is four orders of magnitude below the spec's tightest end-to-end
//!   tolerance (±1 % on the §6.7 thresholds), which the tests check.
//! * Work buffers (spectra, padded maps, masks, the accumulator) come from a small pool keyed
//!   by size, so the walkthrough's and the dynamic planner's repeated comparisons of one size
//!   allocate (and page-fault) only their outputs; besides small ones, one workspace up to
//!   [`POOL_MAX_LARGE_PIXELS`] (1080p) is kept, larger ones (4K) are freed after use.
//!   Peak memory at 1080p is two spectra, three padded work maps, two padded velocity
//!   planes (and the stored class maps of the masked modes), five crop-size RadialOnly masks,
//!   a difference batch's extra tile sets (three at 1080p; touched only within each band's
//!   support) and the f64 accumulator, not the 31 band images.
//! * The front end fuses per-pixel passes: velocity sanitisation with the eye model, the
//!   display model with the nonlinearity and the chunk sums of the mean (when no downscale
//!   sits between them); the exposure's and p95's order statistics come from one histogram
//!   pass ([`display::OrderStats`]) instead of a sort. Sanitisation of a, b and the velocity
//!   share one parallel region, the display passes another; the P and JND maps, their sums
//!   and the over-1-JND count come from one vectorised pass ([`probability_run`], f64 exp).
//!
//! Channels run in a fixed order, every per-pixel loop is element-wise and every reduction
//! is over fixed chunks added in order, so the result is bit-identical for any thread count,
//! and symmetric in (a, b).
//!
//! ppd: a `ppd` parameter is used as given; otherwise the display geometry gives the
//! *centre-pixel* ppd (docs/aqm-spec.md §4.5), not the average over the width that docs/render-spec.md B2
//! writes. Reason: the centre pixel subtends the largest angle, so its ppd is the lowest on
//! the screen and maps every cy/px to the lowest cpd — the more sensitive, conservative side
//! of the CSF for the high bands — and it is the value cvvdp reports and FLIP's small-angle
//! formula approximates, so the §7.6 cross-checks share it. The difference is small (24"
//! FHD at 0.6 m: 37.84 vs 40.20). Pixel flow (`flow`) converts px/frame to deg/s with the
//! same value.

use std::cell::RefCell;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

use super::cache_size::l2_cache_bytes;
use super::cortex::{BANDS, FilterBank, ORIENTATIONS};
use super::csf::{self, BandCsf};
use super::display;
use super::fastmath;
use super::fft::{Complex, Fft2d};
use super::flow::{self, VelocityMap};
use super::front_end::{FrontEnd, Working, front_end, mean_response, validate};
use super::masking::{self, MAX_NEG_LN_1MP};
use super::{AqmError, AqmReport, ImageRef};
use glimpse_common::aqm_params::{AqmParams, Boundary, Masking};

/// Smallest side analysed: the baseband needs ≈ 1/σ ≈ 72 px (docs/aqm-spec.md §5).
const MIN_SIDE: usize = 64;
/// Pixels per parallel task in the element-wise loops.
pub(crate) const CHUNK: usize = 8192;

/// Compare two renderings of the same frame. `velocity` is the image-plane velocity of the
/// frame (deg/s, x right, y down; `None`: static), `mask` the pixels counted in the
/// summaries (`None`: all).
pub fn compare(
    a: &ImageRef<'_>,
    b: &ImageRef<'_>,
    velocity: Option<&VelocityMap>,
    mask: Option<&[bool]>,
    params: &AqmParams,
) -> Result<AqmReport, AqmError> {
    // Run on a rayon worker: the many short parallel loops then fork from inside the pool
    // instead of each one blocking an outside caller on a futex.
    if rayon::current_thread_index().is_none() {
        return rayon::scope(|_| compare_in_pool(a, b, velocity, mask, params));
    }
    compare_in_pool(a, b, velocity, mask, params)
}

fn compare_in_pool(
    a: &ImageRef<'_>,
    b: &ImageRef<'_>,
    velocity: Option<&VelocityMap>,
    mask: Option<&[bool]>,
    params: &AqmParams,
) -> Result<AqmReport, AqmError> {
    validate(a, b, velocity, mask, params)?;
    let (w, h) = (a.width, a.height);
    // §3.4 downscale factor (applied below), known now so the per-pixel passes can fuse.
    let downscale = downscale_factor(w, h, params);
    let FrontEnd {
        la,
        lb,
        vel,
        bad: [bad_a, bad_b, bad_v],
        exposure: e,
        means,
    } = front_end(a, b, velocity, downscale, params)?;
    let fused = downscale.is_none();

    // §3.4 optional downscale (area average of L, vectors, majority of the mask).
    let mut frame = Working {
        w,
        h,
        ppd: params.resolve_ppd(w),
        la,
        lb,
        vel,
        mask: mask.map(|m| m.to_vec()),
    };
    if let Some(s) = downscale {
        frame.downscale(s);
    }
    let Working {
        w,
        h,
        ppd,
        la: mut ra,
        lb: mut rb,
        vel,
        mask: mask_owned,
    } = frame;

    let mu = mean_response(&mut ra, &mut rb, fused.then_some(means));

    // Retinal velocity (eye model) at the working resolution, unless fused above.
    let retinal: Option<Vec<[f32; 2]>> = vel.map(|mut v| {
        if !fused {
            v.par_iter_mut()
                .for_each(|x| *x = flow::retinal_velocity(*x, params));
        }
        v
    });

    let valid_pixels = mask_owned
        .as_ref()
        .map_or(w * h, |m| m.iter().filter(|&&v| v).count());

    let mut report = AqmReport {
        width: w,
        height: h,
        // Filled below (written once, in parallel, rather than zeroed first).
        p_map: Vec::new(),
        jnd_map: Vec::new(),
        pct_over_1jnd: 0.0,
        mean_p: 0.0,
        mean_jnd: 0.0,
        p95_jnd: 0.0,
        effective_ppd: ppd,
        sanitized_pixels: [bad_a, bad_b],
        sanitized_velocities: bad_v,
        valid_pixels,
        exposure: e,
        black: false,
        padded: (h, w),
        ffts: 0,
        ffts_forward: 0,
        param_string: params.describe(ppd),
    };
    if mu.is_nan() || mu < 1e-6 {
        report.black = true;
        report.p_map = vec![0.0; w * h];
        report.jnd_map = vec![0.0; w * h];
        return Ok(report);
    }

    // §3.6–3.12 pad, forward transforms and the 31 channels streamed into Σ ln(1 − P_kl).
    let geometry = PadGeometry::new(h, w, params);
    report.padded = (geometry.hp, geometry.wp);
    let mut run = Channels::new(&geometry, &ra, &rb, retinal.as_deref(), mu, ppd, params);

    // Padded copies live in the workspace now; free the originals before the channel loop.
    drop((ra, rb, retinal));
    let acc = run.run();

    report.ffts = run.ffts;
    report.ffts_forward = run.ffts_forward;

    summarize(&mut report, &acc, mask_owned.as_deref());
    run.finish(acc);

    Ok(report)
}

/// §3.13–3.14 probability, JND and summaries from `acc` = Σ ln(1 − P_kl) per pixel, over
/// the `valid` pixels (`None`: all).
fn summarize(report: &mut AqmReport, acc: &[f64], valid: Option<&[bool]>) {
    let n = acc.len();
    report.p_map = vec![0.0; n];
    report.jnd_map = vec![0.0; n];
    let (sum_p, sum_j, over) = probability_maps(acc, valid, &mut report.p_map, &mut report.jnd_map);
    let valid_pixels = report.valid_pixels;
    if valid_pixels > 0 {
        report.mean_p = sum_p / valid_pixels as f64;
        report.mean_jnd = sum_j / valid_pixels as f64;
        report.pct_over_1jnd = 100.0 * over as f64 / valid_pixels as f64;
        // JND values are finite and ≥ 0, so the order statistics see every valid one.
        report.p95_jnd = match valid {
            None => display::OrderStats::new(&report.jnd_map, &[]).quantile(0.95),
            Some(v) => {
                let mut jv: Vec<f32> = report
                    .jnd_map
                    .iter()
                    .zip(v)
                    .filter(|(_, ok)| **ok)
                    .map(|(&j, _)| j)
                    .collect();
                display::percentile(&mut jv, 0.95)
            }
        };
    }
}

/// The P and JND maps from `acc` into `p_map`, `jnd_map`, and over the `valid` pixels
/// their sums and the over-1-JND count: maps in parallel, per-chunk partial sums added in
/// chunk order (deterministic for any thread count).
fn probability_maps(
    acc: &[f64],
    valid: Option<&[bool]>,
    p_map: &mut [f32],
    jnd_map: &mut [f32],
) -> (f64, f64, usize) {
    let parts: Vec<(f64, f64, usize)> = p_map
        .par_chunks_mut(SUM_LANES * CHUNK)
        .zip(jnd_map.par_chunks_mut(SUM_LANES * CHUNK))
        .zip(acc.par_chunks(SUM_LANES * CHUNK))
        .enumerate()
        .flat_map_iter(|(gi, ((ps, js), s))| {
            probability_run(s, ps, js);
            let base = gi * SUM_LANES * CHUNK;
            let sums: Vec<(f64, f64, usize)> = match valid {
                None => chunk_sums(ps)
                    .into_iter()
                    .zip(chunk_sums(js))
                    .zip(ps.chunks(CHUNK))
                    .map(|((sp, sj), c)| (sp, sj, over_count(c)))
                    .collect(),
                Some(v) => ps
                    .chunks(CHUNK)
                    .zip(js.chunks(CHUNK))
                    .enumerate()
                    .map(|(ci, (ps, js))| {
                        let (mut sp, mut sj, mut over) = (0f64, 0f64, 0usize);
                        let v = &v[base + ci * CHUNK..];
                        for ((&p, &j), &ok) in ps.iter().zip(js).zip(v) {
                            if ok {
                                sp += p as f64;
                                sj += j as f64;
                                over += (p > 0.75) as usize;
                            }
                        }
                        (sp, sj, over)
                    })
                    .collect(),
            };
            sums
        })
        .collect();
    parts.iter().fold((0f64, 0f64, 0usize), |t, p| {
        (t.0 + p.0, t.1 + p.1, t.2 + p.2)
    })
}

kernel! {
    /// §3.13–3.14 per pixel from `s` = Σ ln(1 − P_kl) ≤ 0: P = 1 − e^s (f64, written
    /// branch-free so it vectorises; −s·(1 + s/2 + s²/6) near 0, where 1 − e^s cancels) and
    /// JND = −s / ln 4 (capped at P = 1 − 1e−12), both rounded to f32.
    fn probability_run(s: &[f64], p: &mut [f32], jnd: &mut [f32]) {
        let n = s.len();
        let (p, jnd) = (&mut p[..n], &mut jnd[..n]);
        let cap = -(1e-12f64).ln();
        let inv_ln4 = 1.0 / 4f64.ln();
        for ((p, j), &s) in p.iter_mut().zip(jnd.iter_mut()).zip(s) {
            let near = -s * (1.0 + s * (0.5 + s * (1.0 / 6.0)));
            let far = 1.0 - fastmath::exp_f64(s);
            let q = if s > -1e-5 { near } else { far };
            *p = (q.clamp(0.0, 1.0) + 0.0) as f32;
            *j = ((-s).min(cap) * inv_ln4 + 0.0) as f32;
        }
    }
}

kernel! {
    /// Pixels of `p` above 0.75 (over 1 JND).
    fn over_count_run(p: &[f32], out: &mut usize) {
        *out = p.iter().map(|&p| (p > 0.75) as usize).sum();
    }
}

fn over_count(p: &[f32]) -> usize {
    let mut n = 0;
    over_count_run(p, &mut n);
    n
}

/// Chunks whose sums [`chunk_sums`] adds in lockstep.
pub(super) const SUM_LANES: usize = 4;

/// The f64 sum of every `CHUNK` of `x` (the last may be shorter), each added left to right
/// from the same start as `Iterator::sum`, so the same bits; [`SUM_LANES`] chunks advance in
/// lockstep, so their adds' latencies overlap instead of forming one chain.
pub(super) fn chunk_sums(x: &[f32]) -> Vec<f64> {
    let zero = std::iter::empty::<f64>().sum::<f64>();
    let mut out = Vec::with_capacity(x.len().div_ceil(CHUNK));
    for group in x.chunks(SUM_LANES * CHUNK) {
        let lanes = group.len().div_ceil(CHUNK);
        if lanes == SUM_LANES && group.len() == SUM_LANES * CHUNK {
            let (c0, rest) = group.split_at(CHUNK);
            let (c1, rest) = rest.split_at(CHUNK);
            let (c2, c3) = rest.split_at(CHUNK);
            let mut s = [zero; SUM_LANES];
            for i in 0..CHUNK {
                s[0] += c0[i] as f64;
                s[1] += c1[i] as f64;
                s[2] += c2[i] as f64;
                s[3] += c3[i] as f64;
            }
            out.extend(s);
        } else {
            out.extend(
                group
                    .chunks(CHUNK)
                    .map(|c| c.iter().map(|&v| v as f64).sum::<f64>()),
            );
        }
    }
    out
}

/// The §3.4 downscale factor (< 1), or `None` when the image is analysed at full size.
fn downscale_factor(w: usize, h: usize, params: &AqmParams) -> Option<f64> {
    if params.downscale == 0 {
        return None;
    }
    let n = params.downscale as usize;
    let mut s = n.max(1) as f64 / w.max(h) as f64;
    if (w.min(h) as f64 * s) < MIN_SIDE as f64 {
        s = MIN_SIDE as f64 / w.min(h) as f64;
    }
    (s < 1.0).then_some(s)
}

/// Smallest 5-smooth number ≥ n (fast FFT sizes).
fn smooth_size(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// Symmetric extension index (period 2n, edge sample repeated).
fn reflect(i: isize, n: usize) -> usize {
    let n2 = 2 * n as isize;
    let j = i.rem_euclid(n2);
    if j >= n as isize {
        (n2 - 1 - j) as usize
    } else {
        j as usize
    }
}

/// Where the image sits in the padded FFT grid and how the border samples are filled.
struct PadGeometry {
    h: usize,
    w: usize,
    hp: usize,
    wp: usize,
    oy: usize,
    ox: usize,
    /// Source row / column of every padded row / column.
    map_y: Vec<usize>,
    map_x: Vec<usize>,
}

impl PadGeometry {
    fn new(h: usize, w: usize, params: &AqmParams) -> PadGeometry {
        let p = match params.pad_px {
            Some(p) => p as usize,
            None => 16usize.max((0.0625 * h.max(w) as f64).round() as usize),
        };
        let axis = |n: usize| -> (usize, usize, Vec<usize>) {
            let periodic = params.boundary == Boundary::Periodic;
            if periodic && n >= MIN_SIDE {
                return (n, 0, (0..n).collect());
            }
            let core = n.max(MIN_SIDE);
            let pad = if periodic { 0 } else { 2 * p };
            let len = smooth_size(core + pad);
            let off = (len - n) / 2;
            let map = (0..len)
                .map(|i| reflect(i as isize - off as isize, n))
                .collect();
            (len, off, map)
        };
        let (hp, oy, map_y) = axis(h);
        let (wp, ox, map_x) = axis(w);
        PadGeometry {
            h,
            w,
            hp,
            wp,
            oy,
            ox,
            map_y,
            map_x,
        }
    }

    /// Pad both images in one parallel pass: the crop part of every row is a copy, only the
    /// borders go through the reflection map.
    fn pad_pair(&self, a: &[f32], b: &[f32], out_a: &mut [f32], out_b: &mut [f32]) {
        let (w, ox) = (self.w, self.ox);
        out_a
            .par_chunks_mut(self.wp)
            .zip(out_b.par_chunks_mut(self.wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, (ra, rb))| {
                let sy = self.map_y[y] * w;
                for (src, row) in [(a, ra), (b, rb)] {
                    let src = &src[sy..sy + w];
                    row[ox..ox + w].copy_from_slice(src);
                    for x in (0..ox).chain(ox + w..row.len()) {
                        row[x] = src[self.map_x[x]];
                    }
                }
            });
    }

    /// Pad a vector field into its two component planes.
    fn pad_split(&self, src: &[[f32; 2]], xs: &mut [f32], ys: &mut [f32]) {
        xs.par_chunks_mut(self.wp)
            .zip(ys.par_chunks_mut(self.wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, (rx, ry))| {
                let (w, ox) = (self.w, self.ox);
                let src = &src[self.map_y[y] * w..][..w];
                for ((vx, vy), v) in rx[ox..ox + w].iter_mut().zip(&mut ry[ox..ox + w]).zip(src) {
                    *vx = v[0];
                    *vy = v[1];
                }
                for x in (0..ox).chain(ox + w..rx.len()) {
                    let v = src[self.map_x[x]];
                    rx[x] = v[0];
                    ry[x] = v[1];
                }
            });
    }
}

/// Per-pixel CSF of one channel: constant (uniform velocity) or `exp(ln_scale − α·v)·h`
/// over the current velocity class maps (h = v·k(v): one `exp` per pixel and band, no `ln`
/// beyond the one inside k(v) per pixel and class).
#[derive(Clone, Copy)]
enum Sens<'a> {
    Const(f32),
    Map {
        h: &'a [f32],
        v: &'a [f32],
        ln_scale: f32,
        alpha: f32,
    },
}

impl Sens<'_> {
    /// `out[j] = S(start + j) · mult`.
    #[inline(always)]
    fn fill(&self, start: usize, out: &mut [f32], mult: f32) {
        match *self {
            Sens::Const(s) => out.fill(s * mult),
            Sens::Map {
                h,
                v,
                ln_scale,
                alpha,
            } => {
                let n = out.len();
                let (h, v) = (&h[start..start + n], &v[start..start + n]);
                for ((o, &hh), &vv) in out.iter_mut().zip(h).zip(v) {
                    *o = fastmath::exp(ln_scale - alpha * vv) * hh * mult;
                }
            }
        }
    }
}

kernel! {
    /// Velocity-class maps of one run of pixels: `v` = the floored channel speed (projection
    /// on `dir`, or the speed when `None`), `h = v·k(v)` of the CSF (docs/aqm-spec.md §3.9–3.10).
    fn class_maps(
        xs: &[f32],
        ys: &[f32],
        dir: Option<(f32, f32)>,
        vmin: f32,
        ln_c: f32,
        hs: &mut [f32],
        vs: &mut [f32],
    ) {
        for (((h, v), &x), &y) in hs.iter_mut().zip(vs.iter_mut()).zip(xs).zip(ys) {
            let s = match dir {
                Some((c, sn)) => (x * c + y * sn).abs(),
                None => (x * x + y * y).sqrt(),
            };
            (*h, *v) = class_hv(s, vmin, ln_c);
        }
    }
}

/// A pixel's class maps from its channel speed `s`: `(v·k(v), v)` with v = max(s, vmin).
#[inline(always)]
fn class_hv(s: f32, vmin: f32, ln_c: f32) -> (f32, f32) {
    let sp = s.max(vmin);
    let l10 = (fastmath::ln(sp) + ln_c) * std::f32::consts::LOG10_E;
    let k = 6.1 + 7.3 * (l10 * l10 * l10).abs();
    (sp * k, sp)
}

/// Velocity class: orientation l = 0…5 (projection on θ_l) or 6 (speed, baseband and the
/// RadialOnly masks).
const NORM_CLASS: usize = ORIENTATIONS;

/// The velocity classes' CSF state: uniform velocity, or the current class maps.
struct ClassState {
    /// Padded retinal velocity (vx, vy), `None` when uniform (then `uniform_v`).
    vel: Option<(Vec<f32>, Vec<f32>)>,
    uniform_v: [f64; 2],
    /// Current velocity-class maps: h = v·k(v), v = floored channel speed.
    class_h: Vec<f32>,
    class_v: Vec<f32>,
    class: usize,
    band_csf: [BandCsf; 6],
    /// The radial bands' CSF as powers of one exponential, when the bands allow it.
    powers: Option<Powers>,
    ppd: f64,
}

impl ClassState {
    fn direction(class: usize) -> Option<(f32, f32)> {
        if class == NORM_CLASS {
            None
        } else {
            let t = (class as f64 * std::f64::consts::PI / ORIENTATIONS as f64) as f32;
            Some((t.cos(), t.sin()))
        }
    }

    /// Floored channel speed of a velocity vector for a class (docs/aqm-spec.md §3.9).
    fn class_speed(v: [f64; 2], class: usize, vmin: f64) -> f64 {
        let s = match Self::direction(class) {
            Some((c, s)) => (v[0] * c as f64 + v[1] * s as f64).abs(),
            None => (v[0] * v[0] + v[1] * v[1]).sqrt(),
        };
        s.max(vmin)
    }

    /// Make the velocity-class maps current (no-op for a uniform velocity).
    fn set_class(&mut self, class: usize, params: &AqmParams) {
        if self.class == class {
            return;
        }
        self.class = class;
        let Some((vx, vy)) = &self.vel else { return };
        self.class_h.resize(vx.len(), 0.0);
        self.class_v.resize(vx.len(), 0.0);
        let vmin = params.drift_velocity as f32;
        let ln_c = (params.csf_c[2] / 3.0).ln() as f32;
        let dir = Self::direction(class);
        self.class_h
            .par_chunks_mut(CHUNK)
            .zip(self.class_v.par_chunks_mut(CHUNK))
            .zip(vx.par_chunks(CHUNK).zip(vy.par_chunks(CHUNK)))
            .for_each(|((hs, vs), (xs, ys))| class_maps(xs, ys, dir, vmin, ln_c, hs, vs));
    }

    /// [`Powers`] for the five radial bands over class maps (`None` for a uniform velocity,
    /// which needs no per-pixel CSF, or when the bands' frequencies are not powers of two).
    fn powers(&self) -> Option<Powers> {
        self.vel.as_ref()?;
        self.powers
    }

    /// CSF of radial band `k` (0…4, 5 = baseband) for the current class.
    fn sens(&self, k: usize, params: &AqmParams) -> Sens<'_> {
        self.sens_over(self.class, k, params, &self.class_h, &self.class_v)
    }

    /// CSF of band `k` for `class`, over the class maps `h`, `v` (any run of pixels; unused
    /// for a uniform velocity).
    fn sens_over<'s>(
        &self,
        class: usize,
        k: usize,
        params: &AqmParams,
        h: &'s [f32],
        v: &'s [f32],
    ) -> Sens<'s> {
        match &self.vel {
            None => {
                let v = Self::class_speed(self.uniform_v, class, params.drift_velocity);
                let s = csf::sensitivity(params.band_rho[k] * self.ppd, v, params.csf_c);
                Sens::Const(s as f32)
            }
            Some(_) => Sens::Map {
                h,
                v,
                ln_scale: self.band_csf[k].ln_scale as f32,
                alpha: self.band_csf[k].alpha as f32,
            },
        }
    }

    /// The class maps of `class` for the crop pixels `start .. start + h.len()` of the padded
    /// grid into `h`, `v` (the same values [`Self::set_class`] stores; no-op when uniform).
    fn class_row(
        &self,
        class: usize,
        params: &AqmParams,
        start: usize,
        h: &mut [f32],
        v: &mut [f32],
    ) {
        let Some((vx, vy)) = &self.vel else { return };
        let n = h.len();
        let vmin = params.drift_velocity as f32;
        let ln_c = (params.csf_c[2] / 3.0).ln() as f32;
        class_maps(
            &vx[start..start + n],
            &vy[start..start + n],
            Self::direction(class),
            vmin,
            ln_c,
            h,
            v,
        );
    }
}

/// A spectral filter: the product of one or two tabulated profiles, zero in spectrum rows
/// `u ≥ limit`.
#[derive(Clone, Copy)]
struct Filt<'a> {
    t1: &'a [f32],
    t2: Option<&'a [f32]>,
    limit: usize,
}

impl<'a> Filt<'a> {
    /// Channel (k, l): k = 0…4 oriented, k = 5 the baseband (no orientation).
    fn channel(bank: &'a FilterBank, k: usize, l: usize) -> Filt<'a> {
        if k < BANDS {
            Filt {
                t1: &bank.radial[k],
                t2: Some(&bank.fans[l][..]),
                limit: bank.channel_limit[k][l],
            }
        } else {
            Filt::radial(bank, k)
        }
    }
    /// Un-oriented radial band k (0…4 DOM, 5 base).
    fn radial(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        Filt {
            t1: &bank.radial[k],
            t2: None,
            limit: bank.radial_limit[k],
        }
    }
    /// Phase-uncertainty low-pass of band k (its upper mesa; the baseband itself for k = 5).
    fn lowpass(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        if k < BANDS {
            Filt {
                t1: &bank.lowpass[k],
                t2: None,
                limit: bank.lowpass_limit[k],
            }
        } else {
            Filt::radial(bank, BANDS)
        }
    }
}

kernel! {
    /// `block = src · filter / n` for the spectrum bins `base .. base + block.len()`.
    fn fill_block(block: &mut [Complex], base: usize, src: &[Complex], f: Filt<'_>, inv_n: f32) {
        let r = base..base + block.len();
        let s = &src[r.clone()];
        let a = &f.t1[r.clone()];
        match f.t2 {
            None => {
                for ((o, x), &g) in block.iter_mut().zip(s).zip(a) {
                    *o = x * (g * inv_n);
                }
            }
            Some(t2) => {
                let b = &t2[r];
                for (((o, x), &g), &h) in block.iter_mut().zip(s).zip(a).zip(b) {
                    *o = x * (g * h * inv_n);
                }
            }
        }
    }
}

kernel! {
    /// `block *= filter / n` for the bins `base ..`.
    fn scale_block(block: &mut [Complex], base: usize, f: Filt<'_>, inv_n: f32) {
        let a = &f.t1[base..base + block.len()];
        for (o, &g) in block.iter_mut().zip(a) {
            *o *= g * inv_n;
        }
    }
}

/// The psychometric step's constants: `ln(1 − P_kl) = −min(x^β, clamp)`.
#[derive(Clone, Copy)]
struct Psy {
    beta: f32,
    b35: bool,
    clamp: f32,
}

impl Psy {
    fn new(params: &AqmParams) -> Psy {
        Psy {
            beta: params.beta as f32,
            b35: params.beta == 3.5,
            clamp: MAX_NEG_LN_1MP as f32,
        }
    }
}

/// `−ln(1 − P)` of x = |ΔCn|/Te with β = 3.5: x³·√x, clamped; x below 1e-8 contributes
/// < 1e-28 and is flushed so x^β never goes subnormal.
#[inline(always)]
fn neg_ln_1mp_35(x: f32, clamp: f32) -> f32 {
    let c = x.max(1e-8);
    let t = (c * c * c * c.sqrt()).min(clamp);
    if x < 1e-8 { 0.0 } else { t }
}

/// `−ln(1 − P)` for any β.
#[inline(always)]
fn neg_ln_1mp(x: f32, beta: f32, clamp: f32) -> f32 {
    let t = masking::pow_beta(x.max(1e-8), beta, false).min(clamp);
    if x < 1e-8 { 0.0 } else { t }
}

kernel! {
    /// `out[j] = S(start + j) · mult`.
    fn sens_row(sens: Sens<'_>, start: usize, out: &mut [f32], mult: f32) {
        sens.fill(start, out, mult)
    }
}

/// f32 constants of [`csf::BandPowers`] for the image loop.
#[derive(Clone, Copy)]
struct Powers {
    alpha4: f32,
    scale: [f32; BANDS],
}

/// Powers below this are flushed to 0 before they are squared or multiplied, so the chain
/// stays in the f32 normal range (no subnormal stalls). A flushed band has
/// S < 1e−19·scale·v·k(v), which the psychometric step's own 1e−8 flush of x removes.
const POWER_FLUSH: f32 = 1.0842022e-19; // 2^−63

kernel! {
    /// The CSF rows of the radial bands 0…4 over one run of class maps with one `exp` per
    /// pixel ([`csf::BandPowers`]): `out[k·n + j] = scale_k · e_k(v_j) · h_j · mult`,
    /// n = `h.len()`.
    fn powers_rows(p: Powers, h: &[f32], v: &[f32], mult: f32, out: &mut [f32]) {
        let n = h.len();
        let v = &v[..n];
        let (o0, rest) = out[..BANDS * n].split_at_mut(n);
        let (o1, rest) = rest.split_at_mut(n);
        let (o2, rest) = rest.split_at_mut(n);
        let (o3, o4) = rest.split_at_mut(n);
        let s = p.scale.map(|s| s * mult);
        for j in 0..n {
            let o = band_powers(p.alpha4, s, v[j], h[j]);
            (o0[j], o1[j], o2[j], o3[j], o4[j]) = (o[0], o[1], o[2], o[3], o[4]);
        }
    }
}

/// The five radial bands' CSF at one pixel (floored speed `v`, `h = v·k(v)`): `s_k·h·e_k`
/// with `e_4 = exp(−α_4·v)` and the other `e_k` its squarings and one product.
#[inline(always)]
fn band_powers(alpha4: f32, s: [f32; BANDS], v: f32, h: f32) -> [f32; BANDS] {
    let flush = |e: f32| if e < POWER_FLUSH { 0.0 } else { e };
    let e4 = flush(fastmath::exp(-alpha4 * v));
    let e3 = flush(e4 * e4);
    let e2 = flush(e3 * e3);
    let e1 = flush(e2 * e2);
    let e0 = e1 * e2;
    [
        s[0] * h * e0,
        s[1] * h * e1,
        s[2] * h * e2,
        s[3] * h * e3,
        s[4] * h * e4,
    ]
}

kernel! {
    /// `acc −= x^β` with `x = ratio[j]` (already |ΔCn|/Te); `ratio` is overwritten by
    /// `x^β` (computed in f32 at full vector width, then summed in f64).
    fn acc_ratio_row(ratio: &mut [f32], acc: &mut [f64], psy: Psy) {
        let ratio = &mut ratio[..acc.len()];
        if psy.b35 {
            for x in ratio.iter_mut() {
                *x = neg_ln_1mp_35(*x, psy.clamp);
            }
        } else {
            for x in ratio.iter_mut() {
                *x = neg_ln_1mp(*x, psy.beta, psy.clamp);
            }
        }
        for (a, &t) in acc.iter_mut().zip(&*ratio) {
            *a -= t as f64;
        }
    }
}

kernel! {
    /// A difference channel's crop row: `x = |band|·S/Te` (Te ≡ 1 when `te` is empty) into
    /// `work`, then `acc −= x^β`.
    fn diff_row(band: &[f32], sens: &[f32], te: &[f32], work: &mut [f32], acc: &mut [f64], psy: Psy) {
        let n = acc.len();
        let (band, sens, work) = (&band[..n], &sens[..n], &mut work[..n]);
        if te.is_empty() {
            for ((x, &b), &f) in work.iter_mut().zip(band).zip(sens) {
                *x = b.abs() * f;
            }
        } else {
            let te = &te[..n];
            for (((x, &b), &f), &t) in work.iter_mut().zip(band).zip(sens).zip(te) {
                *x = b.abs() * f / t;
            }
        }
        acc_ratio_row(work, acc, psy)
    }
}

/// What [`group_row`] needs besides the rows: the class's velocity projection and CSF
/// constants and the psychometric clamp.
#[derive(Clone, Copy)]
struct GroupConsts {
    powers: Powers,
    dir: Option<(f32, f32)>,
    vmin: f32,
    ln_c: f32,
    inv_mu: f32,
    clamp: f32,
}

kernel! {
    /// The CSF rows of the five radial bands of a difference group over one crop row straight
    /// from the padded velocity: [`class_maps`] then [`powers_rows`] per pixel (the same
    /// operations, so the same bits) without writing the class maps. `out` holds `BANDS`
    /// rows of `xs.len()`.
    fn group_sens_rows(g: GroupConsts, xs: &[f32], ys: &[f32], out: &mut [f32]) {
        match g.dir {
            Some((c, sn)) => group_sens_loop(g, xs, ys, out, |x, y| (x * c + y * sn).abs()),
            None => group_sens_loop(g, xs, ys, out, |x, y| (x * x + y * y).sqrt()),
        }
    }
}

/// The loop of [`group_sens_rows`] for one velocity projection `speed`.
#[inline(always)]
fn group_sens_loop(
    g: GroupConsts,
    xs: &[f32],
    ys: &[f32],
    out: &mut [f32],
    speed: impl Fn(f32, f32) -> f32,
) {
    let n = xs.len();
    let ys = &ys[..n];
    let (o0, rest) = out[..BANDS * n].split_at_mut(n);
    let (o1, rest) = rest.split_at_mut(n);
    let (o2, rest) = rest.split_at_mut(n);
    let (o3, o4) = rest.split_at_mut(n);
    let s = g.powers.scale.map(|s| s * g.inv_mu);
    for j in 0..n {
        let (hh, sp) = class_hv(speed(xs[j], ys[j]), g.vmin, g.ln_c);
        let o = band_powers(g.powers.alpha4, s, sp, hh);
        (o0[j], o1[j], o2[j], o3[j], o4[j]) = (o[0], o[1], o[2], o[3], o[4]);
    }
}

kernel! {
    /// The five bands of a difference group over one crop row (β = 3.5): `x = |band|·S/Te`
    /// (Te ≡ 1 when `te` is `None`) and `acc −= x^β` band after band per pixel — the sums
    /// of [`diff_row`] one band at a time, in the same order, so the same bits, with one
    /// pass over the accumulator. The f32 part runs first over each band (full-width
    /// vectors, in place over the CSF rows `sens`), then the f64 accumulation.
    fn group_acc_row(
        bands: [&[f32]; BANDS],
        sens: &mut [f32],
        te: Option<[&[f32]; BANDS]>,
        acc: &mut [f64],
        clamp: f32,
    ) {
        let n = acc.len();
        for (k, xs) in sens[..BANDS * n].chunks_exact_mut(n).enumerate() {
            let b = &bands[k][..n];
            match te {
                None => {
                    for (x, &v) in xs.iter_mut().zip(b) {
                        *x = neg_ln_1mp_35(v.abs() * *x, clamp);
                    }
                }
                Some(te) => {
                    let t = &te[k][..n];
                    for ((x, &v), &t) in xs.iter_mut().zip(b).zip(t) {
                        *x = neg_ln_1mp_35(v.abs() * *x / t, clamp);
                    }
                }
            }
        }
        let t: [&[f32]; BANDS] = std::array::from_fn(|k| &sens[k * n..(k + 1) * n]);
        for j in 0..n {
            let mut a = acc[j];
            for tk in &t {
                a -= tk[j] as f64;
            }
            acc[j] = a;
        }
    }
}

kernel! {
    /// A masked channel's crop row: `x = d / max(1, min(Te_a, Te_b))` into `work`, then
    /// `acc −= x^β`.
    fn masked_row(d: &[f32], ta: &[f32], tb: &[f32], work: &mut [f32], acc: &mut [f64], psy: Psy) {
        let n = acc.len();
        let (d, ta, tb, work) = (&d[..n], &ta[..n], &tb[..n], &mut work[..n]);
        for (((x, &dd), &a), &b) in work.iter_mut().zip(d).zip(ta).zip(tb) {
            *x = dd / a.min(b).max(1.0);
        }
        acc_ratio_row(work, acc, psy)
    }
}

kernel! {
    /// `out = Te((band − sub)·S)` (masking slope `s`; `unit`: s = 1).
    fn te_row(band: &[f32], sens: &[f32], sub: f32, s: f32, unit: bool, out: &mut [f32]) {
        let n = out.len();
        let (band, sens) = (&band[..n], &sens[..n]);
        if unit {
            for ((o, &b), &f) in out.iter_mut().zip(band).zip(sens) {
                *o = masking::threshold_elevation_f32((b - sub) * f, 1.0, true);
            }
        } else {
            for ((o, &b), &f) in out.iter_mut().zip(band).zip(sens) {
                *o = masking::threshold_elevation_f32((b - sub) * f, s, false);
            }
        }
    }
}

kernel! {
    /// `a_then_d = |(a − sub)·S − (b − sub)·S|` = |Cn_a − Cn_b|, in place over a's band.
    fn cn_diff_row(a_then_d: &mut [f32], b: &[f32], sens: &[f32], sub: f32) {
        let n = a_then_d.len();
        let (b, sens) = (&b[..n], &sens[..n]);
        for ((x, &bb), &f) in a_then_d.iter_mut().zip(b).zip(sens) {
            *x = ((*x - sub) * f - (bb - sub) * f).abs();
        }
    }
}

kernel! {
    /// `out = max(1, min(a, b))`: mutual masking.
    fn mutual_row(a: &[f32], b: &[f32], out: &mut [f32]) {
        let n = out.len();
        let (a, b) = (&a[..n], &b[..n]);
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o = x.min(y).max(1.0);
        }
    }
}

thread_local! {
    /// Per-thread rows for the fused row loops (real row, CSF row, work row).
    static ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Three zeroed-on-first-use work rows of `len` from this thread's buffer. `f` must not
/// start rayon work (a stolen task on this thread would find the buffer borrowed).
fn with_rows<R>(len: usize, f: impl FnOnce(&mut [f32], &mut [f32], &mut [f32]) -> R) -> R {
    ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < 3 * len {
            b.resize(3 * len, 0.0);
        }
        let (r0, rest) = b.split_at_mut(len);
        let (r1, r2) = rest.split_at_mut(len);
        f(r0, r1, &mut r2[..len])
    })
}

thread_local! {
    /// Per-thread velocity-class rows (h, v) of the difference groups.
    static CLASS_ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Two work rows of `len` and `BANDS` CSF rows of `len` (one slice) from this thread's
/// class-row buffer (same rule as [`with_rows`]).
fn with_class_rows<R>(len: usize, f: impl FnOnce(&mut [f32], &mut [f32], &mut [f32]) -> R) -> R {
    CLASS_ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < (2 + BANDS) * len {
            b.resize((2 + BANDS) * len, 0.0);
        }
        let (r0, rest) = b.split_at_mut(len);
        let (r1, r2) = rest.split_at_mut(len);
        f(r0, r1, &mut r2[..BANDS * len])
    })
}

thread_local! {
    /// Per-thread padded rows of the five bands of a difference group.
    static BAND_ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `BANDS` rows of `len` (one slice) from this thread's band-row buffer (same rule as
/// [`with_rows`]).
fn with_band_rows<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    BAND_ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < BANDS * len {
            b.resize(BANDS * len, 0.0);
        }
        f(&mut b[..BANDS * len])
    })
}

/// Column-pass tile sets of one batch of difference groups stay within the threads' L2
/// caches (full-size sets; only each band's support becomes resident), so the row pass
/// reads them back from L2: on 2 cores with 1 MiB each, 128² frames run the 31 difference
/// channels in two batches, 256² ones one velocity class per batch (13 % less CPU than all
/// 31 in one batch, whose 10 MB of tiles the row pass read from L3), 1080p one class per
/// batch. The batch size does not change a bit of the result.
fn tile_budget_bytes() -> usize {
    #[cfg(test)]
    if let Some(b) = tests::TILE_BUDGET.get() {
        return b;
    }
    static L2_BYTES: OnceLock<usize> = OnceLock::new();
    let l2 = *L2_BYTES.get_or_init(|| l2_cache_bytes().unwrap_or(1 << 20));
    l2 * rayon::current_num_threads()
}

/// Rows per rayon task in the fused row loops.
const MIN_ROWS: usize = 4;

/// Reusable buffers of one padded size, kept between comparisons (the walkthrough and the
/// dynamic planner compare many frames of one size).
struct Workspace {
    key: (usize, usize, usize, usize),
    fa: Vec<Complex>,
    fb: Vec<Complex>,
    spec: Vec<Complex>,
    tmp: Vec<Complex>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    band: Vec<f32>,
    class_h: Vec<f32>,
    class_v: Vec<f32>,
    vx: Vec<f32>,
    vy: Vec<f32>,
    te: Vec<Vec<f32>>,
    /// Column-pass tiles of the bands of a difference group beyond `tmp` and `spec`.
    tiles: Vec<Vec<Complex>>,
    /// Σ ln(1 − P) per crop pixel.
    acc: Vec<f64>,
}

/// Workspaces of at most this many padded pixels are pooled freely (≈ 35 MB each at the
/// limit).
const POOL_MAX_PIXELS: usize = 1 << 19;
/// Up to this many padded pixels (1080p pads to 2.9 M; ≈ 64 B each) one more workspace is
/// kept, so a run of full-HD comparisons does not page-fault ~200 MB of fresh buffers each
/// time; larger ones (4K) are freed after use.
const POOL_MAX_LARGE_PIXELS: usize = 1 << 22;
/// At most this many pooled workspaces (concurrent comparisons of small frames).
const POOL_MAX: usize = 4;

fn pool() -> &'static Mutex<Vec<Workspace>> {
    static POOL: OnceLock<Mutex<Vec<Workspace>>> = OnceLock::new();
    POOL.get_or_init(|| Mutex::new(Vec::new()))
}

impl Workspace {
    fn take(g: &PadGeometry, spectrum_len: usize) -> Workspace {
        let key = (g.hp, g.wp, g.h, g.w);
        {
            let mut p = pool().lock().unwrap_or_else(|e| e.into_inner());
            if let Some(i) = p.iter().position(|w| w.key == key) {
                return p.swap_remove(i);
            }
        }
        let n = g.hp * g.wp;
        let zc = || vec![Complex::new(0.0, 0.0); spectrum_len];
        let zf = || vec![0f32; n];
        Workspace {
            key,
            fa: zc(),
            fb: zc(),
            spec: zc(),
            tmp: zc(),
            buf_a: zf(),
            buf_b: zf(),
            band: zf(),
            class_h: Vec::new(),
            class_v: Vec::new(),
            vx: Vec::new(),
            vy: Vec::new(),
            te: Vec::new(),
            tiles: Vec::new(),
            acc: Vec::new(),
        }
    }

    fn give_back(self) {
        let pixels = |w: &Workspace| w.key.0 * w.key.1;
        let n = pixels(&self);
        if n > POOL_MAX_LARGE_PIXELS {
            return;
        }
        let mut p = pool().lock().unwrap_or_else(|e| e.into_inner());
        if n > POOL_MAX_PIXELS {
            // One large workspace at a time: the newest replaces any older one.
            p.retain(|w| pixels(w) <= POOL_MAX_PIXELS);
        }
        if p.len() >= POOL_MAX {
            p.remove(0);
        }
        p.push(self);
    }
}

/// One velocity class of a difference batch, as its row pass needs it.
struct ClassPass<'a> {
    class: usize,
    /// Radial bands (5 = the baseband).
    bands: std::ops::Range<usize>,
    filts: &'a [Filt<'a>],
    tiles: &'a [Vec<Complex>],
    /// The bands' CSF rows from one exp per pixel, when all five radial bands run.
    powers: Option<Powers>,
    /// The fused kernels' constants and the padded velocity (vx, vy), with a
    /// velocity-dependent CSF and β = 3.5.
    fused: Option<(GroupConsts, &'a VelocityPlanes)>,
}

/// Padded retinal velocity planes (vx, vy).
type VelocityPlanes = (Vec<f32>, Vec<f32>);

/// Each class's filters and tile sets (`sets`, band after band), and its fused-kernel
/// constants: all five radial bands of a class take their CSF rows from one exp per pixel
/// and, with a velocity-dependent CSF and β = 3.5, run in one kernel per row.
fn class_passes<'a>(
    groups: &[(usize, std::ops::Range<usize>)],
    filts: &'a [Vec<Filt<'a>>],
    sets: &'a [Vec<Complex>],
    cls: &'a ClassState,
    params: &AqmParams,
    psy: Psy,
    inv_mu: f32,
) -> Vec<ClassPass<'a>> {
    let mut first = 0;
    groups
        .iter()
        .zip(filts)
        .map(|((class, bands), f)| {
            let tiles = &sets[first..first + f.len()];
            first += f.len();
            let powers = if *bands == (0..BANDS) {
                cls.powers()
            } else {
                None
            };
            let fused = match (powers, &cls.vel) {
                (Some(p), Some(vel)) if psy.b35 => Some((
                    GroupConsts {
                        powers: p,
                        dir: ClassState::direction(*class),
                        vmin: params.drift_velocity as f32,
                        ln_c: (params.csf_c[2] / 3.0).ln() as f32,
                        inv_mu,
                        clamp: psy.clamp,
                    },
                    vel,
                )),
                _ => None,
            };
            ClassPass {
                class: *class,
                bands: bands.clone(),
                filts: &f[..],
                tiles,
                powers,
                fused,
            }
        })
        .collect()
}

struct Channels<'p> {
    g: &'p PadGeometry,
    params: &'p AqmParams,
    plan: Arc<Fft2d>,
    bank: Arc<FilterBank>,
    ws: Workspace,
    cls: ClassState,
    mu: f64,
    inv_n: f32,
    psy: Psy,
    ffts: usize,
    ffts_forward: usize,
    acc: Vec<f64>,
}

impl<'p> Channels<'p> {
    fn new(
        g: &'p PadGeometry,
        ra: &[f32],
        rb: &[f32],
        retinal: Option<&[[f32; 2]]>,
        mu: f64,
        ppd: f64,
        params: &'p AqmParams,
    ) -> Channels<'p> {
        let plan = Fft2d::get(g.hp, g.wp);
        let bank = FilterBank::get(g.hp, g.wp);
        let n = g.hp * g.wp;
        let mut ws = Workspace::take(g, plan.spectrum_len());
        g.pad_pair(ra, rb, &mut ws.buf_a, &mut ws.buf_b);
        plan.forward(&mut ws.buf_a, &mut ws.fa, &mut ws.tmp);
        plan.forward(&mut ws.buf_b, &mut ws.fb, &mut ws.tmp);

        let (vel, uniform_v) = match retinal {
            None => (None, [0.0, 0.0]),
            Some(r) if r.iter().all(|v| v == &r[0]) => (None, [r[0][0] as f64, r[0][1] as f64]),
            Some(r) => {
                let mut vx = std::mem::take(&mut ws.vx);
                let mut vy = std::mem::take(&mut ws.vy);
                vx.resize(n, 0.0);
                vy.resize(n, 0.0);
                g.pad_split(r, &mut vx, &mut vy);
                (Some((vx, vy)), [0.0, 0.0])
            }
        };
        let band_csf =
            std::array::from_fn(|k| BandCsf::new(params.band_rho[k] * ppd, params.csf_c));
        let mut acc = std::mem::take(&mut ws.acc);
        acc.clear();
        acc.resize(g.h * g.w, 0.0);
        // Sized on first use (the difference groups do not need stored maps).
        let (class_h, class_v) = if vel.is_some() {
            (
                std::mem::take(&mut ws.class_h),
                std::mem::take(&mut ws.class_v),
            )
        } else {
            (Vec::new(), Vec::new())
        };
        Channels {
            g,
            params,
            plan,
            bank,
            ws,
            cls: ClassState {
                vel,
                uniform_v,
                class_h,
                class_v,
                class: usize::MAX,
                band_csf,
                powers: csf::BandPowers::new(&band_csf).map(|p| Powers {
                    alpha4: p.alpha4 as f32,
                    scale: p.scale.map(|s| s as f32),
                }),
                ppd,
            },
            mu,
            inv_n: 1.0 / n as f32,
            psy: Psy::new(params),
            ffts: 2,
            ffts_forward: 2,
            acc,
        }
    }

    /// Return the buffers (and the accumulator [`Self::run`] returned) to the pool.
    fn finish(mut self, acc: Vec<f64>) {
        self.ws.acc = acc;
        if let Some((vx, vy)) = self.cls.vel.take() {
            self.ws.vx = vx;
            self.ws.vy = vy;
            self.ws.class_h = std::mem::take(&mut self.cls.class_h);
            self.ws.class_v = std::mem::take(&mut self.cls.class_v);
        }
        self.ws.give_back();
    }

    /// Te maps of both images through filter `f` (band k) over the whole padded grid, into
    /// buf_a / buf_b: both column passes, then one row pass computing each CSF row once for
    /// both images, fused with the bands' inverse rows. With `diff`, `band` gets
    /// |Cn_a − Cn_b| on the crop rows.
    fn te_maps(&mut self, k: usize, f: Filt<'_>, diff: bool) {
        let (g, plan, params) = (self.g, &*self.plan, self.params);
        let (wp, hp, inv_n) = (g.wp, g.hp, self.inv_n);
        let srcs = [&self.ws.fa, &self.ws.fb];
        plan.inverse_columns_many(
            |i, u0, blk| fill_block(blk, u0 * hp, srcs[i], f, inv_n),
            &[f.limit; 2],
            vec![&mut self.ws.tmp[..], &mut self.ws.spec[..]],
        );
        self.ffts += 2;

        let sens = self.cls.sens(k, params);
        let inv_mu = (1.0 / self.mu) as f32;
        let sub = if k == BANDS { self.mu as f32 } else { 0.0 };
        let s = params.masking_slope[k] as f32;
        let unit = s == 1.0;
        let (tiles_a, tiles_b) = (&self.ws.tmp, &self.ws.spec);
        let crop = g.oy..g.oy + g.h;
        let c = g.ox..g.ox + g.w;
        self.ws
            .buf_a
            .par_chunks_mut(wp)
            .zip(self.ws.buf_b.par_chunks_mut(wp))
            .zip(self.ws.band.par_chunks_mut(wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(r, ((te_a, te_b), raw))| {
                with_rows(wp, |row, sc, _| {
                    sens_row(sens, r * wp, sc, inv_mu);
                    if diff && crop.contains(&r) {
                        plan.inverse_row(tiles_a, f.limit, r, raw);
                        te_row(raw, sc, sub, s, unit, te_a);
                        plan.inverse_row(tiles_b, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_b);
                        cn_diff_row(&mut raw[c.clone()], &row[c.clone()], &sc[c.clone()], sub);
                    } else {
                        plan.inverse_row(tiles_a, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_a);
                        plan.inverse_row(tiles_b, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_b);
                    }
                })
            });
    }

    /// The last step of a masked band: Te_a and Te_b (phase-uncertainty low-passed when on:
    /// both forward transforms and column passes, then one pass over the crop rows), handed
    /// row by row over the crop with `band` and a work row to
    /// `op(te_a, te_b, band, work, out_row)` for output rows of `w` values.
    fn finish_masks<T: Send>(
        &mut self,
        k: usize,
        out: &mut [T],
        op: impl Fn(&[f32], &[f32], &[f32], &mut [f32], &mut [T]) + Sync,
    ) {
        let pu = self.params.phase_uncertainty;
        let (g, plan) = (self.g, &*self.plan);
        let (wp, w, ox, oy, hp, inv_n) = (g.wp, g.w, g.ox, g.oy, g.hp, self.inv_n);
        let bank = self.bank.clone();
        let f = Filt::lowpass(&bank, k);
        if self.ws.tiles.is_empty() {
            self.ws
                .tiles
                .push(vec![Complex::new(0.0, 0.0); self.ws.tmp.len()]);
        }
        if pu {
            for (te, tiles) in [
                (&mut self.ws.buf_a, &mut self.ws.tmp),
                (&mut self.ws.buf_b, &mut self.ws.tiles[0]),
            ] {
                plan.filter_columns(te, &mut self.ws.spec, tiles, f.limit, |u0, blk| {
                    scale_block(blk, u0 * hp, f, inv_n)
                });
            }
            self.ffts += 4;
            self.ffts_forward += 2;
        }

        let (tiles_a, tiles_b) = (&self.ws.tmp, &self.ws.tiles[0]);
        let (ta, tb, band) = (&self.ws.buf_a, &self.ws.buf_b, &self.ws.band);
        out.par_chunks_mut(w)
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, o)| {
                let r = oy + y;
                let c = r * wp + ox..r * wp + ox + w;
                with_rows(wp, |row_a, row_b, work| {
                    let (a, b) = if pu {
                        plan.inverse_row(tiles_a, f.limit, r, row_a);
                        plan.inverse_row(tiles_b, f.limit, r, row_b);
                        (&row_a[ox..ox + w], &row_b[ox..ox + w])
                    } else {
                        (&ta[c.clone()], &tb[c.clone()])
                    };
                    op(a, b, &band[c], work, o)
                })
            });
    }

    /// A full channel with per-channel masking: Te of a and b (phase-uncertainty filtered),
    /// mutual masking, psychometric function, accumulated.
    fn masked_channel(&mut self, k: usize, l: usize) {
        let bank = self.bank.clone();
        let f = Filt::channel(&bank, k, l);
        self.te_maps(k, f, true);
        let psy = self.psy;
        let mut acc = std::mem::take(&mut self.acc);
        self.finish_masks(k, &mut acc, |ta, tb, d, work, acc_row| {
            masked_row(d, ta, tb, work, acc_row, psy)
        });
        self.acc = acc;
    }

    /// Threshold elevation of radial band k from the un-oriented band (RadialOnly), cropped,
    /// into `te[k]`.
    fn radial_mask(&mut self, k: usize) {
        let bank = self.bank.clone();
        let f = Filt::radial(&bank, k);
        self.te_maps(k, f, false);
        let mut te = std::mem::take(&mut self.ws.te);
        te.resize_with(BANDS, Vec::new);
        te[k].resize(self.g.h * self.g.w, 0.0);
        self.finish_masks(k, &mut te[k], |ta, tb, _, _, o| mutual_row(ta, tb, o));
        self.ws.te = te;
    }

    /// The difference channels `IFFT((F_a − F_b)·H_kl)` of a batch of velocity classes, each
    /// `(class, bands)` (radial bands, 5 = the baseband): all the batch's column passes in
    /// one parallel region (a tile set per band), then one pass over the crop rows that, per
    /// row and class in order, computes the class's CSF inputs once, runs each band's inverse
    /// row, |ΔCn|·S/Te and the accumulation in band order — the same per-pixel sums as one
    /// channel at a time, in the same order, read from the same maps, so the batch size does
    /// not change a bit. Needs [`Self::use_difference_spectrum`] first; Te from `te[k]` when
    /// `masked`.
    fn difference_groups(&mut self, groups: &[(usize, std::ops::Range<usize>)], masked: bool) {
        let bank = self.bank.clone();
        let filts: Vec<Vec<Filt<'_>>> = groups
            .iter()
            .map(|(class, bands)| {
                let orient = if *class == NORM_CLASS { 0 } else { *class };
                bands
                    .clone()
                    .map(|k| Filt::channel(&bank, k, orient))
                    .collect()
            })
            .collect();
        let n_bands: usize = filts.iter().map(Vec::len).sum();
        let sets = self.difference_columns(&filts, n_bands);
        self.difference_rows(groups, &filts, &sets, masked);

        let mut sets = sets.into_iter();
        self.ws.tmp = sets.next().unwrap_or_default();
        if n_bands > 1 {
            self.ws.spec = sets.next().unwrap_or_default();
        }
        self.ws.tiles.extend(sets);
    }

    /// The column passes of a batch's `n_bands` difference channels (`filts`, per class) in
    /// one parallel region; returns their tile sets, band after band: tmp, spec, then pooled
    /// extras (zeroed pages stay unresident beyond each band's support).
    fn difference_columns(&mut self, filts: &[Vec<Filt<'_>>], n_bands: usize) -> Vec<Vec<Complex>> {
        let (g, plan) = (self.g, &*self.plan);
        let (inv_n, hp) = (self.inv_n, g.hp);
        let spectrum_len = self.ws.tmp.len();
        let extra = n_bands.saturating_sub(2);
        while self.ws.tiles.len() < extra {
            self.ws
                .tiles
                .push(vec![Complex::new(0.0, 0.0); spectrum_len]);
        }
        let mut sets: Vec<Vec<Complex>> = Vec::with_capacity(n_bands);
        sets.push(std::mem::take(&mut self.ws.tmp));
        if n_bands > 1 {
            sets.push(std::mem::take(&mut self.ws.spec));
        }
        sets.extend(self.ws.tiles.drain(..extra));
        let d = &self.ws.fa;
        let flat: Vec<Filt<'_>> = filts.iter().flatten().copied().collect();
        let limits: Vec<usize> = flat.iter().map(|f| f.limit).collect();
        plan.inverse_columns_many(
            |i, u0, blk| fill_block(blk, u0 * hp, d, flat[i], inv_n),
            &limits,
            sets.iter_mut().map(|t| &mut t[..]).collect(),
        );
        self.ffts += n_bands;
        sets
    }

    /// The row pass of a difference batch over the crop rows: per row and class in order,
    /// the class's CSF inputs once, then each band's inverse row, |ΔCn|·S/Te and the
    /// accumulation in band order (Te from `te[k]` when `masked`).
    fn difference_rows(
        &mut self,
        groups: &[(usize, std::ops::Range<usize>)],
        filts: &[Vec<Filt<'_>>],
        sets: &[Vec<Complex>],
        masked: bool,
    ) {
        let (g, plan, params, cls) = (self.g, &*self.plan, self.params, &self.cls);
        let inv_mu = (1.0 / self.mu) as f32;
        let (w, ox, oy, wp, psy) = (g.w, g.ox, g.oy, g.wp, self.psy);
        let te: &[Vec<f32>] = if masked { &self.ws.te } else { &[] };
        let per_class = class_passes(groups, filts, sets, cls, params, psy, inv_mu);
        self.acc
            .par_chunks_mut(w)
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, acc_row)| {
                let r = oy + y;
                for c in &per_class {
                    if let Some((gc, (vx, vy))) = &c.fused {
                        with_band_rows(wp, |rows| {
                            for ((f, tiles), row) in
                                c.filts.iter().zip(c.tiles).zip(rows.chunks_mut(wp))
                            {
                                plan.inverse_row(tiles, f.limit, r, row);
                            }
                            let rows = &*rows;
                            let b: [&[f32]; BANDS] =
                                std::array::from_fn(|k| &rows[k * wp + ox..k * wp + ox + w]);
                            let t = (!te.is_empty())
                                .then(|| std::array::from_fn(|k| &te[k][y * w..(y + 1) * w]));
                            let start = r * wp + ox;
                            with_class_rows(w, |_, _, sens| {
                                group_sens_rows(
                                    *gc,
                                    &vx[start..start + w],
                                    &vy[start..start + w],
                                    sens,
                                );
                                group_acc_row(b, sens, t, acc_row, gc.clamp);
                            })
                        });
                        continue;
                    }
                    with_rows(wp, |row, sc, work| {
                        with_class_rows(w, |hs, vs, rows| {
                            cls.class_row(c.class, params, r * wp + ox, hs, vs);
                            if let Some(p) = c.powers {
                                powers_rows(p, hs, vs, inv_mu, rows);
                            }
                            for ((k, f), tiles) in c.bands.clone().zip(c.filts).zip(c.tiles) {
                                plan.inverse_row(tiles, f.limit, r, row);
                                let sc: &[f32] = if c.powers.is_some() {
                                    &rows[k * w..(k + 1) * w]
                                } else {
                                    let sens = cls.sens_over(c.class, k, params, hs, vs);
                                    sens_row(sens, 0, &mut sc[..w], inv_mu);
                                    &sc[..w]
                                };
                                let te_row: &[f32] = if te.is_empty() {
                                    &[]
                                } else {
                                    &te[k][y * w..(y + 1) * w]
                                };
                                diff_row(&row[ox..ox + w], sc, te_row, work, acc_row, psy);
                            }
                        })
                    })
                }
            });
    }

    /// Run the difference channels of `groups` in batches whose tile sets fit
    /// [`tile_budget_bytes`] (at least one class per batch): small frames take several classes
    /// in one column region and one row region, large ones stream one class at a time.
    fn difference_batches(&mut self, groups: &[(usize, std::ops::Range<usize>)], masked: bool) {
        let set_bytes = self.ws.tmp.len() * std::mem::size_of::<Complex>();
        let budget = tile_budget_bytes();
        let mut batch_start = 0;
        let mut bands = 0;
        for (i, (_, b)) in groups.iter().enumerate() {
            if i > batch_start && (bands + b.len()) * set_bytes > budget {
                self.difference_groups(&groups[batch_start..i], masked);
                batch_start = i;
                bands = 0;
            }
            bands += b.len();
        }
        self.difference_groups(&groups[batch_start..], masked);
    }

    /// Replace F_a by F_a − F_b: the difference channels are linear in it.
    fn use_difference_spectrum(&mut self) {
        self.ws
            .fa
            .par_chunks_mut(CHUNK)
            .zip(self.ws.fb.par_chunks(CHUNK))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(x, y)| *x -= y));
    }

    /// All 31 channels in a fixed order; returns Σ ln(1 − P_kl) per crop pixel.
    fn run(&mut self) -> Vec<f64> {
        match self.params.masking {
            Masking::PerChannel => {
                for l in 0..ORIENTATIONS {
                    self.cls.set_class(l, self.params);
                    for k in 0..BANDS {
                        self.masked_channel(k, l);
                    }
                }
                self.cls.set_class(NORM_CLASS, self.params);
                self.masked_channel(BANDS, 0);
            }
            Masking::RadialOnly => {
                self.cls.set_class(NORM_CLASS, self.params);
                for k in 0..BANDS {
                    self.radial_mask(k);
                }
                self.masked_channel(BANDS, 0);
                self.use_difference_spectrum();
                let groups: Vec<_> = (0..ORIENTATIONS).map(|l| (l, 0..BANDS)).collect();
                self.difference_batches(&groups, true);
            }
            Masking::None => {
                self.use_difference_spectrum();
                let mut groups: Vec<_> = (0..ORIENTATIONS).map(|l| (l, 0..BANDS)).collect();
                groups.push((NORM_CLASS, BANDS..BANDS + 1));
                self.difference_batches(&groups, false);
            }
        }

        std::mem::take(&mut self.acc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use glimpse_common::aqm_params::DisplayModel;

    fn pair(w: usize, h: usize, seed: u32) -> (Vec<f32>, Vec<f32>, VelocityMap) {
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32 - 0.5
        };
        let a: Vec<f32> = (0..w * h)
            .map(|i| {
                50.0 * (1.0 + 0.3 * ((i % w) as f32 * 0.4).sin() * ((i / w) as f32 * 0.23).cos())
            })
            .collect();
        let b: Vec<f32> = a.iter().map(|&x| x * (1.0 + 0.15 * rnd())).collect();
        let mut v = VelocityMap::zeros(w, h);
        for (i, d) in v.data.iter_mut().enumerate() {
            *d = [3.0 + 0.05 * (i % w) as f32, -1.0 + 0.03 * (i / w) as f32];
        }
        (a, b, v)
    }

    fn run(a: &[f32], b: &[f32], v: &VelocityMap, masking: Masking) -> AqmReport {
        let (w, h) = (v.width, v.height);
        let p = AqmParams {
            ppd: Some(30.0),
            display: DisplayModel::Absolute,
            masking,
            ..AqmParams::default()
        };
        compare(
            &ImageRef::luminance(w, h, a),
            &ImageRef::luminance(w, h, b),
            Some(v),
            None,
            &p,
        )
        .unwrap()
    }

    fn same(x: &AqmReport, y: &AqmReport) -> bool {
        x.p_map
            .iter()
            .zip(&y.p_map)
            .all(|(a, b)| a.to_bits() == b.to_bits())
            && x.mean_jnd.to_bits() == y.mean_jnd.to_bits()
            && x.p95_jnd.to_bits() == y.p95_jnd.to_bits()
    }

    const MODES: [Masking; 3] = [Masking::PerChannel, Masking::RadialOnly, Masking::None];

    #[test]
    fn every_mode_is_deterministic_across_thread_counts_and_symmetric() {
        let (a, b, v) = pair(83, 70, 3);
        for m in MODES {
            let many = run(&a, &b, &v, m);
            assert!(many.mean_p > 0.01, "{m:?}: {}", many.mean_p);
            let one = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap()
                .install(|| run(&a, &b, &v, m));
            assert!(same(&many, &one), "{m:?}: thread count changed the result");
            assert!(same(&many, &run(&b, &a, &v, m)), "{m:?}: not symmetric");
        }
    }

    thread_local! {
        /// Overrides [`tile_budget_bytes`] on this thread (the batching is decided on the
        /// calling thread).
        pub(super) static TILE_BUDGET: std::cell::Cell<Option<usize>> =
            const { std::cell::Cell::new(None) };
    }

    #[test]
    fn batch_size_does_not_change_a_bit() {
        let (a, b, v) = pair(200, 150, 7);
        for m in MODES {
            let with_budget = |budget| {
                TILE_BUDGET.set(Some(budget));
                let r = run(&a, &b, &v, m);
                TILE_BUDGET.set(None);
                r
            };
            let one_class_per_batch = with_budget(0);
            assert!(one_class_per_batch.mean_p > 0.01, "{m:?}");
            assert!(
                same(&one_class_per_batch, &with_budget(usize::MAX)),
                "{m:?}: batching changed the result"
            );
        }
    }

    #[test]
    fn pooled_workspaces_carry_no_state_between_comparisons() {
        let (a, b, v) = pair(90, 66, 5);
        let (c, d, _) = pair(90, 66, 11);
        let still = VelocityMap::zeros(90, 66);
        for m in MODES {
            let first = run(&a, &b, &v, m);
            // Same size, other content and a uniform velocity (no class maps), then again.
            let other = run(&c, &d, &still, m);
            assert!(!same(&first, &other));
            assert!(same(&first, &run(&a, &b, &v, m)), "{m:?}");
        }
    }

    #[test]
    fn padding_geometry() {
        let p = AqmParams::default();
        let g = PadGeometry::new(256, 256, &p);
        assert_eq!((g.hp, g.wp, g.oy, g.ox), (288, 288, 16, 16));
        let g = PadGeometry::new(5, 7, &p);
        assert!(g.hp >= 64 + 32 && g.wp >= 64 + 32);
        assert!(g.map_y.iter().all(|&y| y < 5) && g.map_x.iter().all(|&x| x < 7));
        let per = AqmParams {
            boundary: Boundary::Periodic,
            ..p
        };
        let g = PadGeometry::new(252, 252, &per);
        assert_eq!((g.hp, g.wp, g.oy, g.ox), (252, 252, 0, 0));
        assert_eq!(smooth_size(1320), 1350);
        assert_eq!(reflect(-1, 4), 0);
        assert_eq!(reflect(4, 4), 3);
        assert_eq!(reflect(-3, 1), 0);
    }
}
