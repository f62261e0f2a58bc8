//! The per-pixel contrast sensitivity of a channel (docs/aqm-spec.md §3.9–3.10). The
//! retinal velocity enters the CSF through velocity classes ([`ClassState`]): each
//! orientation projects the velocity on its direction, the baseband takes the speed, and a
//! class's maps hold the floored speed `v` and `h = v·k(v)`. [`Sens`] is one channel's CSF
//! over them (a constant for a uniform velocity); [`Powers`] gives the five radial bands'
//! CSF rows from one `exp` per pixel, and [`group_sens_rows`] does so straight from the
//! padded velocity for a difference group.

use rayon::prelude::*;

use super::CHUNK;
use crate::aqm::cortex::{BANDS, ORIENTATIONS};
use crate::aqm::csf::{self, BandCsf};
use crate::aqm::fastmath;
use glimpse_common::aqm_params::AqmParams;

/// Per-pixel CSF of one channel: constant (uniform velocity) or `exp(ln_scale − α·v)·h`
/// over the current velocity class maps (h = v·k(v): one `exp` per pixel and band, no `ln`
/// beyond the one inside k(v) per pixel and class).
#[derive(Clone, Copy)]
pub(super) enum Sens<'a> {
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
pub(super) const NORM_CLASS: usize = ORIENTATIONS;

/// The velocity classes' CSF state: uniform velocity, or the current class maps.
pub(super) struct ClassState {
    /// Padded retinal velocity (vx, vy), `None` when uniform (then `uniform_v`).
    pub(super) vel: Option<(Vec<f32>, Vec<f32>)>,
    pub(super) uniform_v: [f64; 2],
    /// Current velocity-class maps: h = v·k(v), v = floored channel speed.
    pub(super) class_h: Vec<f32>,
    pub(super) class_v: Vec<f32>,
    pub(super) class: usize,
    pub(super) band_csf: [BandCsf; 6],
    /// The radial bands' CSF as powers of one exponential, when the bands allow it.
    pub(super) powers: Option<Powers>,
    pub(super) ppd: f64,
}

impl ClassState {
    pub(super) fn direction(class: usize) -> Option<(f32, f32)> {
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
    pub(super) fn set_class(&mut self, class: usize, params: &AqmParams) {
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
    pub(super) fn powers(&self) -> Option<Powers> {
        self.vel.as_ref()?;
        self.powers
    }

    /// CSF of radial band `k` (0…4, 5 = baseband) for the current class.
    pub(super) fn sens(&self, k: usize, params: &AqmParams) -> Sens<'_> {
        self.sens_over(self.class, k, params, &self.class_h, &self.class_v)
    }

    /// CSF of band `k` for `class`, over the class maps `h`, `v` (any run of pixels; unused
    /// for a uniform velocity).
    pub(super) fn sens_over<'s>(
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
    pub(super) fn class_row(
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

kernel! {
    /// `out[j] = S(start + j) · mult`.
    pub(super) fn sens_row(sens: Sens<'_>, start: usize, out: &mut [f32], mult: f32) {
        sens.fill(start, out, mult)
    }
}

/// f32 constants of [`csf::BandPowers`] for the image loop.
#[derive(Clone, Copy)]
pub(super) struct Powers {
    pub(super) alpha4: f32,
    pub(super) scale: [f32; BANDS],
}

/// Powers below this are flushed to 0 before they are squared or multiplied, so the chain
/// stays in the f32 normal range (no subnormal stalls). A flushed band has
/// S < 1e−19·scale·v·k(v), which the psychometric step's own 1e−8 flush of x removes.
const POWER_FLUSH: f32 = 1.0842022e-19; // 2^−63

kernel! {
    /// The CSF rows of the radial bands 0…4 over one run of class maps with one `exp` per
    /// pixel ([`csf::BandPowers`]): `out[k·n + j] = scale_k · e_k(v_j) · h_j · mult`,
    /// n = `h.len()`.
    pub(super) fn powers_rows(p: Powers, h: &[f32], v: &[f32], mult: f32, out: &mut [f32]) {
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

/// What the fused row kernels of a difference group ([`group_sens_rows`], then
/// `group_acc_row`) need besides the rows: the class's velocity projection and CSF
/// constants and the psychometric clamp.
#[derive(Clone, Copy)]
pub(super) struct GroupConsts {
    pub(super) powers: Powers,
    pub(super) dir: Option<(f32, f32)>,
    pub(super) vmin: f32,
    pub(super) ln_c: f32,
    pub(super) inv_mu: f32,
    pub(super) clamp: f32,
}

kernel! {
    /// The CSF rows of the five radial bands of a difference group over one crop row straight
    /// from the padded velocity: [`class_maps`] then [`powers_rows`] per pixel (the same
    /// operations, so the same bits) without writing the class maps. `out` holds `BANDS`
    /// rows of `xs.len()`.
    pub(super) fn group_sens_rows(g: GroupConsts, xs: &[f32], ys: &[f32], out: &mut [f32]) {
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
