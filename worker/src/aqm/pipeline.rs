//! The AQM pipeline (spec §2–§3): display → (downscale) → nonlinearity → pad → FFT →
//! 31 cortex channels streamed one at a time → CSF-normalised contrast → masking →
//! psychometric function → probability summation → maps and summaries.
//!
//! Cost and memory: the two forward spectra stay resident; each channel is filtered, inverse
//! transformed and folded into one f64 accumulator of `Σ ln(1 − P_kl)` before the next one
//! starts, so no band images are held. The accumulator sums `−(|ΔCn|/Te)^β` directly (that
//! *is* `ln(1 − P_kl)`), which needs no exp/log1p per channel. FFT counts per comparison
//! (padded size n, real FFTs):
//! * `PerChannel`: 2 + 31·(2 inverse + 2 forward + 2 inverse masking) = 188;
//! * `RadialOnly`: 2 + 5·(2 + 2 + 2) + 6 (baseband) + 25 = 63 — the oriented *differences*
//!   use the linearity of the transform, `IFFT((F_a − F_b)·H)`, one inverse each;
//! * `None`: 2 + 31 = 33 (the same linearity).
//!
//! Channels run in a fixed order and every per-pixel loop is element-wise, so the result is
//! bit-identical for any thread count, and symmetric in (a, b).

use std::sync::Arc;

use rayon::prelude::*;

use super::cortex::{BANDS, FilterBank, ORIENTATIONS};
use super::csf::{self, BandCsf};
use super::display;
use super::fastmath;
use super::fft::{Complex, Fft2d};
use super::flow::{self, VelocityMap};
use super::masking::{self, MAX_NEG_LN_1MP};
use super::nonlinearity;
use super::{AqmError, AqmReport, ImageRef};
use glimpse_common::aqm_params::{AqmParams, Boundary, Masking};

/// Smallest side analysed: the baseband needs ≈ 1/σ ≈ 72 px (spec §5).
const MIN_SIDE: usize = 64;
/// Pixels per parallel task in the element-wise loops.
const CHUNK: usize = 8192;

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
    params
        .validate()
        .map_err(|(field, message)| AqmError::Param { field, message })?;
    let (w, h) = (a.width, a.height);
    if w == 0 || h == 0 {
        return Err(AqmError::Empty {
            width: w,
            height: h,
        });
    }
    if b.width != w || b.height != h {
        return Err(AqmError::SizeMismatch {
            what: "image b",
            got_w: b.width,
            got_h: b.height,
            want_w: w,
            want_h: h,
        });
    }
    for (what, img) in [("image a", a), ("image b", b)] {
        if img.pixels.len() != w * h {
            return Err(AqmError::BadLength {
                what,
                got: img.pixels.len(),
                want: w * h,
                width: w,
                height: h,
            });
        }
    }
    if let Some(v) = velocity
        && (v.width != w || v.height != h || v.data.len() != w * h)
    {
        return Err(AqmError::SizeMismatch {
            what: "velocity",
            got_w: v.width,
            got_h: v.height,
            want_w: w,
            want_h: h,
        });
    }
    if let Some(m) = mask
        && m.len() != w * h
    {
        return Err(AqmError::BadLength {
            what: "mask",
            got: m.len(),
            want: w * h,
            width: w,
            height: h,
        });
    }

    // §3.2 sanitisation and luminance.
    let (mut la, bad_a) = display::sanitized_luminance(a.pixels);
    let (mut lb, bad_b) = display::sanitized_luminance(b.pixels);
    let mut bad_v = 0;
    let mut vel: Option<Vec<[f32; 2]>> = velocity.map(|v| {
        v.data
            .iter()
            .map(|x| {
                if x[0].is_finite() && x[1].is_finite() {
                    *x
                } else {
                    bad_v += 1;
                    [0.0, 0.0]
                }
            })
            .collect()
    });
    if params.strict {
        for (what, count) in [("image a", bad_a), ("image b", bad_b), ("velocity", bad_v)] {
            if count > 0 {
                return Err(AqmError::NonFinite { what, count });
            }
        }
    }

    // §3.3 display model with one exposure for both images.
    let e = display::exposure(&la, &lb, params);
    let max_fin = display::max_finite(&la, &lb);
    display::apply_display(&mut la, e, max_fin, params);
    display::apply_display(&mut lb, e, max_fin, params);

    // §3.4 optional downscale (area average of L, vectors, majority of the mask).
    let mut ppd = params.resolve_ppd(w);
    let (mut w, mut h) = (w, h);
    let mut mask_owned: Option<Vec<bool>> = mask.map(|m| m.to_vec());
    if params.downscale > 0 {
        let n = params.downscale as usize;
        let mut s = n.max(1) as f64 / w.max(h) as f64;
        if (w.min(h) as f64 * s) < MIN_SIDE as f64 {
            s = MIN_SIDE as f64 / w.min(h) as f64;
        }
        if s < 1.0 {
            let wo = ((w as f64 * s).round() as usize).max(1);
            let ho = ((h as f64 * s).round() as usize).max(1);
            let ra: Vec<[f32; 1]> = la.iter().map(|&v| [v]).collect();
            la = display::box_resample(&ra, h, w, ho, wo)
                .into_iter()
                .map(|v| v[0])
                .collect();
            let rb: Vec<[f32; 1]> = lb.iter().map(|&v| [v]).collect();
            lb = display::box_resample(&rb, h, w, ho, wo)
                .into_iter()
                .map(|v| v[0])
                .collect();
            if let Some(v) = vel.take() {
                vel = Some(display::box_resample(&v, h, w, ho, wo));
            }
            if let Some(m) = mask_owned.take() {
                let mf: Vec<[f32; 1]> = m.iter().map(|&b| [b as u8 as f32]).collect();
                mask_owned = Some(
                    display::box_resample(&mf, h, w, ho, wo)
                        .into_iter()
                        .map(|v| v[0] >= 0.5)
                        .collect(),
                );
            }
            ppd = super::geometry::downscaled_ppd(ppd, s);
            w = wo;
            h = ho;
        }
    }

    // §3.5 amplitude nonlinearity.
    la.par_iter_mut()
        .for_each(|v| *v = nonlinearity::response_f32(*v));
    lb.par_iter_mut()
        .for_each(|v| *v = nonlinearity::response_f32(*v));
    let (ra, rb) = (la, lb);

    // §3.8 common mean of R over the unpadded images (deterministic chunked sum).
    let mean = |r: &[f32]| -> f64 {
        let parts: Vec<f64> = r
            .par_chunks(CHUNK)
            .map(|c| c.iter().map(|&x| x as f64).sum::<f64>())
            .collect();
        parts.iter().sum::<f64>() / r.len() as f64
    };
    let mu = 0.5 * (mean(&ra) + mean(&rb));

    // Retinal velocity (eye model) at the working resolution.
    let retinal: Option<Vec<[f32; 2]>> = vel.map(|v| {
        v.par_iter()
            .map(|&x| flow::retinal_velocity(x, params))
            .collect()
    });

    let valid: Vec<bool> = mask_owned.unwrap_or_else(|| vec![true; w * h]);
    let valid_pixels = valid.iter().filter(|&&v| v).count();

    let mut report = AqmReport {
        width: w,
        height: h,
        p_map: vec![0.0; w * h],
        jnd_map: vec![0.0; w * h],
        pct_over_1jnd: 0.0,
        mean_p: 0.0,
        mean_jnd: 0.0,
        p95_jnd: 0.0,
        effective_ppd: ppd,
        sanitized_pixels: [bad_a, bad_b],
        sanitized_velocities: bad_v,
        valid_pixels,
        exposure: e,
        mean_response: mu,
        black: false,
        padded: (h, w),
        ffts: 0,
        ffts_forward: 0,
        param_string: params.describe(ppd),
    };
    if mu.is_nan() || mu < 1e-6 {
        report.black = true;
        return Ok(report);
    }

    let geometry = PadGeometry::new(h, w, params);
    report.padded = (geometry.hp, geometry.wp);
    let mut run = Channels::new(&geometry, &ra, &rb, retinal.as_deref(), mu, ppd, params);
    let acc = run.run();
    report.ffts = run.ffts;
    report.ffts_forward = run.ffts_forward;

    // §3.13–3.14 probability, JND and summaries.
    let pj: Vec<(f32, f32)> = acc
        .par_iter()
        .map(|&s| {
            let p = (-s.exp_m1()).clamp(0.0, 1.0) + 0.0;
            let j = (-s).min(-(1e-12f64).ln()) / 4f64.ln() + 0.0;
            (p as f32, j as f32)
        })
        .collect();
    let mut jv: Vec<f32> = Vec::with_capacity(valid_pixels);
    let (mut sum_p, mut sum_j, mut over) = (0f64, 0f64, 0usize);
    for (i, &(p, j)) in pj.iter().enumerate() {
        report.p_map[i] = p;
        report.jnd_map[i] = j;
        if valid[i] {
            sum_p += p as f64;
            sum_j += j as f64;
            over += (p > 0.75) as usize;
            jv.push(j);
        }
    }
    if valid_pixels > 0 {
        report.mean_p = sum_p / valid_pixels as f64;
        report.mean_jnd = sum_j / valid_pixels as f64;
        report.pct_over_1jnd = 100.0 * over as f64 / valid_pixels as f64;
        report.p95_jnd = display::percentile(&mut jv, 0.95);
    }
    Ok(report)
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

    fn pad<T: Copy + Send + Sync>(&self, src: &[T], out: &mut [T]) {
        out.par_chunks_mut(self.wp)
            .enumerate()
            .for_each(|(y, row)| {
                let sy = self.map_y[y] * self.w;
                for (x, v) in row.iter_mut().enumerate() {
                    *v = src[sy + self.map_x[x]];
                }
            });
    }

    /// Padded index of crop row `y`, column 0.
    fn crop_row(&self, y: usize) -> usize {
        (y + self.oy) * self.wp + self.ox
    }
}

/// Per-pixel CSF of one channel: constant (uniform velocity) or `exp(ln_scale + h − α·v)`
/// over the current velocity class maps.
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
    #[inline]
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
                    *o = fastmath::exp(ln_scale + hh - alpha * vv) * mult;
                }
            }
        }
    }
}

/// Velocity class: orientation l = 0…5 (projection on θ_l) or 6 (speed, baseband and the
/// RadialOnly masks).
const NORM_CLASS: usize = ORIENTATIONS;

/// The velocity classes' CSF state: uniform velocity, or the current class maps.
struct ClassState {
    /// Padded retinal velocity (vx, vy), `None` when uniform (then `uniform_v`).
    vel: Option<(Vec<f32>, Vec<f32>)>,
    uniform_v: [f64; 2],
    /// Current velocity-class maps: h = ln(v·k(v)), v = floored channel speed.
    class_h: Vec<f32>,
    class_v: Vec<f32>,
    class: usize,
    band_csf: [BandCsf; 6],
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

    /// Floored channel speed of a velocity vector for a class (spec §3.9).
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
        let vmin = params.drift_velocity as f32;
        let ln_c = (params.csf_c[2] / 3.0).ln() as f32;
        let inv_ln10 = std::f32::consts::LOG10_E;
        let dir = Self::direction(class);
        self.class_h
            .par_chunks_mut(CHUNK)
            .zip(self.class_v.par_chunks_mut(CHUNK))
            .zip(vx.par_chunks(CHUNK).zip(vy.par_chunks(CHUNK)))
            .for_each(|((hs, vs), (xs, ys))| {
                for (((h, v), &x), &y) in hs.iter_mut().zip(vs.iter_mut()).zip(xs).zip(ys) {
                    let s = match dir {
                        Some((c, sn)) => (x * c + y * sn).abs(),
                        None => (x * x + y * y).sqrt(),
                    };
                    let sp = s.max(vmin);
                    let lv = fastmath::ln(sp);
                    let l10 = (lv + ln_c) * inv_ln10;
                    let k = 6.1 + 7.3 * (l10 * l10 * l10).abs();
                    *h = lv + fastmath::ln(k);
                    *v = sp;
                }
            });
    }

    /// CSF of radial band `k` (0…4, 5 = baseband) for the current class.
    fn sens(&self, k: usize, params: &AqmParams) -> Sens<'_> {
        match &self.vel {
            None => {
                let v = Self::class_speed(self.uniform_v, self.class, params.drift_velocity);
                let s = csf::sensitivity(params.band_rho[k] * self.ppd, v, params.csf_c);
                Sens::Const(s as f32)
            }
            Some(_) => Sens::Map {
                h: &self.class_h,
                v: &self.class_v,
                ln_scale: self.band_csf[k].ln_scale as f32,
                alpha: self.band_csf[k].alpha as f32,
            },
        }
    }
}

/// A spectral filter: the product of one or two tabulated profiles.
#[derive(Clone, Copy)]
struct Filt<'a> {
    t1: &'a [f32],
    t2: Option<&'a [f32]>,
}

impl<'a> Filt<'a> {
    /// Channel (k, l): k = 0…4 oriented, k = 5 the baseband (no orientation).
    fn channel(bank: &'a FilterBank, k: usize, l: usize) -> Filt<'a> {
        Filt {
            t1: &bank.radial[k],
            t2: (k < BANDS).then(|| &bank.fans[l][..]),
        }
    }
    /// Un-oriented radial band k (0…4 DOM, 5 base).
    fn radial(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        Filt {
            t1: &bank.radial[k],
            t2: None,
        }
    }
    /// Phase-uncertainty low-pass of band k (its upper mesa; the baseband itself for k = 5).
    fn lowpass(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        Filt {
            t1: if k < BANDS {
                &bank.lowpass[k]
            } else {
                &bank.radial[BANDS]
            },
            t2: None,
        }
    }
}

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

/// `block *= filter / n` for the bins `base ..`.
fn scale_block(block: &mut [Complex], base: usize, f: Filt<'_>, inv_n: f32) {
    let a = &f.t1[base..base + block.len()];
    for (o, &g) in block.iter_mut().zip(a) {
        *o *= g * inv_n;
    }
}

/// acc −= min(x^β, clamp) over the crop; `ratio(row, p0, c0, out)` writes the row's
/// x = |ΔCn|/Te values, `p0`/`c0` being the row start in the padded / cropped grid.
fn accumulate(
    acc: &mut [f64],
    g: &PadGeometry,
    params: &AqmParams,
    ratio: impl Fn(usize, usize, &mut [f32], &mut [f32]) + Sync,
) {
    let beta = params.beta as f32;
    let b35 = params.beta == 3.5;
    let clamp = MAX_NEG_LN_1MP as f32;
    let w = g.w;
    acc.par_chunks_mut(w).enumerate().for_each_init(
        || (vec![0f32; w], vec![0f32; w]),
        |(xs, work), (y, row)| {
            ratio(g.crop_row(y), y * w, xs, work);
            // Separate f32 and f64 loops (both vectorise); x below 1e-8 contributes < 1e-28
            // and is flushed so x^β never goes subnormal.
            if b35 {
                for x in xs.iter_mut() {
                    let c = x.max(1e-8);
                    let t = (c * c * c * c.sqrt()).min(clamp);
                    *x = if *x < 1e-8 { 0.0 } else { t };
                }
            } else {
                for x in xs.iter_mut() {
                    let t = masking::pow_beta(x.max(1e-8), beta, false).min(clamp);
                    *x = if *x < 1e-8 { 0.0 } else { t };
                }
            }
            for (a, &t) in row.iter_mut().zip(xs.iter()) {
                *a -= t as f64;
            }
        },
    );
}

struct Channels<'p> {
    g: &'p PadGeometry,
    params: &'p AqmParams,
    plan: Arc<Fft2d>,
    bank: Arc<FilterBank>,
    fa: Vec<Complex>,
    fb: Vec<Complex>,
    cls: ClassState,
    mu: f64,
    inv_n: f32,
    ffts: usize,
    ffts_forward: usize,
    // Work buffers.
    spec: Vec<Complex>,
    tmp: Vec<Complex>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    diff: Vec<f32>,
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
        let mut buf_a = vec![0f32; n];
        let mut buf_b = vec![0f32; n];
        g.pad(ra, &mut buf_a);
        g.pad(rb, &mut buf_b);
        let mut fa = plan.new_spectrum();
        let mut fb = plan.new_spectrum();
        let mut tmp = plan.new_spectrum();
        plan.forward(&mut buf_a, &mut fa, &mut tmp);
        plan.forward(&mut buf_b, &mut fb, &mut tmp);

        let (vel, uniform_v) = match retinal {
            None => (None, [0.0, 0.0]),
            Some(r) if r.iter().all(|v| v == &r[0]) => (None, [r[0][0] as f64, r[0][1] as f64]),
            Some(r) => {
                let mut padded = vec![[0f32; 2]; n];
                g.pad(r, &mut padded);
                let vx = padded.iter().map(|v| v[0]).collect();
                let vy = padded.iter().map(|v| v[1]).collect();
                (Some((vx, vy)), [0.0, 0.0])
            }
        };
        let band_csf =
            std::array::from_fn(|k| BandCsf::new(params.band_rho[k] * ppd, params.csf_c));
        let has_maps = vel.is_some();
        let spec = plan.new_spectrum();
        Channels {
            g,
            params,
            plan,
            bank,
            fa,
            fb,
            cls: ClassState {
                vel,
                uniform_v,
                class_h: if has_maps { vec![0.0; n] } else { Vec::new() },
                class_v: if has_maps { vec![0.0; n] } else { Vec::new() },
                class: usize::MAX,
                band_csf,
                ppd,
            },
            mu,
            inv_n: 1.0 / n as f32,
            ffts: 2,
            ffts_forward: 2,
            spec,
            tmp,
            buf_a,
            buf_b,
            diff: Vec::new(),
            acc: vec![0.0; g.h * g.w],
        }
    }

    /// Band image of a or b through channel (k, l) (or the radial band k) into buf_a / buf_b.
    fn band_into(&mut self, which: Out, k: usize, l: Option<usize>) {
        let f = match l {
            Some(l) => Filt::channel(&self.bank, k, l),
            None => Filt::radial(&self.bank, k),
        };
        let (src, dst) = match which {
            Out::A => (&self.fa, &mut self.buf_a),
            Out::B => (&self.fb, &mut self.buf_b),
        };
        let inv_n = self.inv_n;
        self.plan.inverse_with(
            |u0, blk| fill_block(blk, u0 * self.g.hp, src, f, inv_n),
            dst,
            &mut self.tmp,
        );
        self.ffts += 1;
    }

    /// Phase-uncertainty filtering of a Te map in place (forward, low-pass, inverse).
    fn smooth(&mut self, which: Out, k: usize) {
        let buf = match which {
            Out::A => &mut self.buf_a,
            Out::B => &mut self.buf_b,
        };
        let f = Filt::lowpass(&self.bank, k);
        let (inv_n, hp) = (self.inv_n, self.g.hp);
        self.plan
            .filter_real(buf, &mut self.tmp, &mut self.spec, |u0, blk| {
                scale_block(blk, u0 * hp, f, inv_n)
            });
        self.ffts += 2;
        self.ffts_forward += 1;
    }

    /// Turn buf_a / buf_b (band images) into Te maps of their CSF-normalised contrasts in
    /// place, writing |Cn_a − Cn_b| into `diff` when asked.
    fn threshold_elevation_maps(&mut self, k: usize, with_diff: bool) {
        let sens = self.cls.sens(k, self.params);
        let inv_mu = (1.0 / self.mu) as f32;
        let sub = if k == BANDS { self.mu as f32 } else { 0.0 };
        let s = self.params.masking_slope[k] as f32;
        let unit = s == 1.0;
        let n = self.buf_a.len();
        if self.diff.len() != n {
            self.diff = vec![0.0; n];
        }
        let diff_chunks = self.diff.par_chunks_mut(CHUNK);
        self.buf_a
            .par_chunks_mut(CHUNK)
            .zip(self.buf_b.par_chunks_mut(CHUNK))
            .zip(diff_chunks)
            .enumerate()
            .for_each_init(
                || vec![0f32; CHUNK],
                |sc, (ci, ((ba, bb), d))| {
                    let sc = &mut sc[..ba.len()];
                    sens.fill(ci * CHUNK, sc, inv_mu);
                    if with_diff {
                        for ((o, &a), (&b, &f)) in
                            d.iter_mut().zip(ba.iter()).zip(bb.iter().zip(sc.iter()))
                        {
                            *o = ((a - sub) * f - (b - sub) * f).abs();
                        }
                    }
                    for (x, &f) in ba.iter_mut().zip(sc.iter()) {
                        *x = masking::threshold_elevation_f32((*x - sub) * f, s, unit);
                    }
                    for (x, &f) in bb.iter_mut().zip(sc.iter()) {
                        *x = masking::threshold_elevation_f32((*x - sub) * f, s, unit);
                    }
                },
            );
    }

    /// A full channel with per-channel masking: band images of a and b, Te of each
    /// (phase-uncertainty filtered), mutual masking, psychometric function.
    fn masked_channel(&mut self, k: usize, l: usize) {
        self.band_into(Out::A, k, Some(l));
        self.band_into(Out::B, k, Some(l));
        self.threshold_elevation_maps(k, true);
        if self.params.phase_uncertainty {
            self.smooth(Out::A, k);
            self.smooth(Out::B, k);
        }
        let (ta, tb, d) = (&self.buf_a, &self.buf_b, &self.diff);
        let w = self.g.w;
        accumulate(&mut self.acc, self.g, self.params, |p0, _, xs, _| {
            let r = p0..p0 + w;
            for ((x, &dd), (&a, &b)) in xs
                .iter_mut()
                .zip(&d[r.clone()])
                .zip(ta[r.clone()].iter().zip(&tb[r]))
            {
                *x = dd / a.min(b).max(1.0);
            }
        });
    }

    /// A difference-only channel: `IFFT((F_a − F_b)·H)` (Te from `te_crop`, or 1). Needs
    /// [`Self::use_difference_spectrum`] first.
    fn difference_channel(&mut self, k: usize, l: usize, te_crop: Option<&[f32]>) {
        let f = Filt::channel(&self.bank, k, l);
        let (d, inv_n, hp) = (&self.fa, self.inv_n, self.g.hp);
        self.plan.inverse_with(
            |u0, blk| fill_block(blk, u0 * hp, d, f, inv_n),
            &mut self.buf_a,
            &mut self.tmp,
        );
        self.ffts += 1;
        let sens = self.cls.sens(k, self.params);
        let inv_mu = (1.0 / self.mu) as f32;
        let band = &self.buf_a;
        let w = self.g.w;
        accumulate(&mut self.acc, self.g, self.params, |p0, c0, xs, sc| {
            sens.fill(p0, sc, inv_mu);
            let bnd = &band[p0..p0 + w];
            match te_crop {
                Some(te) => {
                    for (((x, &b), &f), &t) in
                        xs.iter_mut().zip(bnd).zip(sc.iter()).zip(&te[c0..c0 + w])
                    {
                        *x = b.abs() * f / t;
                    }
                }
                None => {
                    for ((x, &b), &f) in xs.iter_mut().zip(bnd).zip(sc.iter()) {
                        *x = b.abs() * f;
                    }
                }
            }
        });
    }

    /// Threshold elevation of radial band k from the un-oriented band (RadialOnly), cropped.
    fn radial_mask(&mut self, k: usize) -> Vec<f32> {
        self.band_into(Out::A, k, None);
        self.band_into(Out::B, k, None);
        self.threshold_elevation_maps(k, false);
        if self.params.phase_uncertainty {
            self.smooth(Out::A, k);
            self.smooth(Out::B, k);
        }
        let g = self.g;
        let mut te = vec![0f32; g.h * g.w];
        let (ta, tb) = (&self.buf_a, &self.buf_b);
        te.par_chunks_mut(g.w).enumerate().for_each(|(y, row)| {
            let p0 = g.crop_row(y);
            for ((t, &a), &b) in row.iter_mut().zip(&ta[p0..p0 + g.w]).zip(&tb[p0..p0 + g.w]) {
                *t = a.min(b).max(1.0);
            }
        });
        te
    }

    /// Replace F_a by F_a − F_b and drop F_b: the difference channels are linear in it.
    fn use_difference_spectrum(&mut self) {
        let fb = std::mem::take(&mut self.fb);
        self.fa
            .par_chunks_mut(CHUNK)
            .zip(fb.par_chunks(CHUNK))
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
                let te: Vec<Vec<f32>> = (0..BANDS).map(|k| self.radial_mask(k)).collect();
                self.masked_channel(BANDS, 0);
                self.use_difference_spectrum();
                for l in 0..ORIENTATIONS {
                    self.cls.set_class(l, self.params);
                    for (k, t) in te.iter().enumerate() {
                        self.difference_channel(k, l, Some(t));
                    }
                }
            }
            Masking::None => {
                self.use_difference_spectrum();
                for l in 0..ORIENTATIONS {
                    self.cls.set_class(l, self.params);
                    for k in 0..BANDS {
                        self.difference_channel(k, l, None);
                    }
                }
                self.cls.set_class(NORM_CLASS, self.params);
                self.difference_channel(BANDS, 0, None);
            }
        }
        std::mem::take(&mut self.acc)
    }
}

#[derive(Clone, Copy)]
enum Out {
    A,
    B,
}

#[cfg(test)]
mod tests {
    use super::*;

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
