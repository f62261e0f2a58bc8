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
//!   then the five bands' x^β in f32 and one f64 accumulator pass (`group_acc_row`).
//!   Classes run in batches whose tile sets fit the threads' L2 caches
//!   (`tile_budget_bytes`): a batch's column passes share one parallel region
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
//!   `POOL_MAX_LARGE_PIXELS` (1080p) is kept, larger ones (4K) are freed after use.
//!   Peak memory at 1080p is two spectra, three padded work maps, two padded velocity
//!   planes (and the stored class maps of the masked modes), five crop-size RadialOnly masks,
//!   a difference batch's extra tile sets (three at 1080p; touched only within each band's
//!   support) and the f64 accumulator, not the 31 band images.
//! * The front end fuses per-pixel passes: velocity sanitisation with the eye model, the
//!   display model with the nonlinearity and the chunk sums of the mean (when no downscale
//!   sits between them); the exposure's and p95's order statistics come from one histogram
//!   pass ([`display::OrderStats`]) instead of a sort. Sanitisation of a, b and the velocity
//!   share one parallel region, the display passes another; the P and JND maps, their sums
//!   and the over-1-JND count come from one vectorised pass (`probability_run`, f64 exp).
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
//!
//! Files, in the order a comparison uses them:
//! * this one — [`compare`], the chunking constants and [`chunk_sums`];
//! * [`padding`] — the §3.4 downscale factor and where the image sits in the FFT grid;
//! * [`channels`] — the channel loop's state and the 31 channels' order per masking mode;
//! * [`sensitivity`] — velocity classes and the per-pixel CSF of a channel;
//! * [`filters`] — the spectral filters and the kernels that apply them;
//! * [`masked_channels`] — channels with threshold-elevation maps (`PerChannel`,
//!   `RadialOnly`);
//! * [`difference_channels`] — channels of `F_a − F_b`, batched by velocity class;
//! * [`psychometric`] — `ln(1 − P_kl)` and its accumulation, shared by both kinds;
//! * [`workspace`] — the pooled work buffers and per-thread scratch rows;
//! * [`summary`] — P and JND maps and the summaries from the accumulator.
//!
//! [`Fft2d::inverse_row`]: super::fft::Fft2d::inverse_row
//! [`Fft2d::inverse_columns_many`]: super::fft::Fft2d::inverse_columns_many
//! [`csf::BandPowers`]: super::csf::BandPowers
//! [`group_sens_rows`]: sensitivity::group_sens_rows
//! [`FilterBank`]: super::cortex::FilterBank
//! [`fastmath`]: super::fastmath
//! [`display::OrderStats`]: super::display::OrderStats

mod channels;
mod difference_channels;
mod filters;
mod masked_channels;
mod padding;
mod psychometric;
mod sensitivity;
mod summary;
#[cfg(test)]
mod tests;
mod workspace;

use rayon::prelude::*;

use super::flow::{self, VelocityMap};
use super::front_end::{FrontEnd, Working, front_end, mean_response, validate};
use super::{AqmError, AqmReport, ImageRef};
use channels::Channels;
use glimpse_common::aqm_params::AqmParams;
use padding::{PadGeometry, downscale_factor};
use summary::summarize;

/// Pixels per parallel task in the element-wise loops.
pub(crate) const CHUNK: usize = 8192;

/// Rows per rayon task in the fused row loops.
const MIN_ROWS: usize = 4;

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
