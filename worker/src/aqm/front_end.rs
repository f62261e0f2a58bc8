//! The pipeline's front end (docs/aqm-spec.md §3.2–3.5, §3.8): input checks, sanitisation, the
//! shared exposure and the display model, the optional downscale, the amplitude nonlinearity
//! and the common mean of R, and the velocity through the eye model. Per-pixel passes are
//! fused where no downscale sits between them (see [`super::pipeline`]).

use rayon::prelude::*;

use super::display;
use super::flow::{self, VelocityMap};
use super::nonlinearity;
use super::pipeline::{CHUNK, SUM_LANES, chunk_sums};
use super::{AqmError, ImageRef};
use glimpse_common::aqm_params::{AqmParams, DisplayModel, EyeModel};
use glimpse_common::display::DisplayTransform;

/// The parameters' and inputs' checks: sizes and lengths of the images, velocity and mask.
pub(crate) fn validate(
    a: &ImageRef<'_>,
    b: &ImageRef<'_>,
    velocity: Option<&VelocityMap>,
    mask: Option<&[bool]>,
    params: &AqmParams,
) -> Result<(), AqmError> {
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
    Ok(())
}

/// What the front end hands on, at the input resolution.
pub(super) struct FrontEnd {
    /// Displayed luminance of a and b; already the response R when no downscale follows.
    pub(crate) la: Vec<f32>,
    pub(super) lb: Vec<f32>,
    /// Sanitised velocity; already retinal when no downscale follows.
    pub(super) vel: Option<Vec<[f32; 2]>>,
    /// Non-finite values sanitised in a, b and the velocity.
    pub(crate) bad: [usize; 3],
    pub(crate) exposure: f64,
    /// Means of R of a and b (only when no downscale follows; 0 otherwise).
    pub(crate) means: (f64, f64),
}

/// §3.2–3.3 (and §3.5 when `downscale` is `None`): sanitisation, the shared exposure, the
/// display model and, fused, the amplitude nonlinearity with the chunk sums of its mean.
pub(super) fn front_end(
    a: &ImageRef<'_>,
    b: &ImageRef<'_>,
    velocity: Option<&VelocityMap>,
    downscale: Option<f64>,
    params: &AqmParams,
) -> Result<FrontEnd, AqmError> {
    let e = shared_exposure(a, b, params);
    let transform = DisplayTransform {
        exposure: e,
        tone_curve: params.tone_curve,
    };
    // §3.2 sanitisation with the §3.3 display transform (the delivered frame's luminance on
    // the display) of both images, and the velocity, as one parallel region (fewer fork/join
    // waits at small sizes).
    let image_luminance = |img: &ImageRef<'_>| match params.display {
        DisplayModel::Clipped => display::displayed_luminance(img.pixels, &transform, params),
        DisplayModel::Absolute => display::sanitized_luminance(img.pixels),
    };
    let (((mut la, bad_a), (mut lb, bad_b)), (vel, bad_v)) = rayon::join(
        || rayon::join(|| image_luminance(a), || image_luminance(b)),
        || sanitize_velocity(velocity, downscale, params),
    );

    if params.strict {
        for (what, count) in [("image a", bad_a), ("image b", bad_b), ("velocity", bad_v)] {
            if count > 0 {
                return Err(AqmError::NonFinite { what, count });
            }
        }
    }

    let max_fin = if params.display == DisplayModel::Absolute {
        display::max_finite(&la, &lb)
    } else {
        0.0 // unused by the clipped display
    };
    let fused = downscale.is_none();
    let means = rayon::join(
        || display_response(&mut la, fused, e, max_fin, params),
        || display_response(&mut lb, fused, e, max_fin, params),
    );
    Ok(FrontEnd {
        la,
        lb,
        vel,
        bad: [bad_a, bad_b, bad_v],
        exposure: e,
        means,
    })
}

/// Velocity: non-finite vectors → 0 (counted), then the eye model; one pass unless the
/// downscale has to average the image velocities first.
fn sanitize_velocity(
    velocity: Option<&VelocityMap>,
    downscale: Option<f64>,
    params: &AqmParams,
) -> (Option<Vec<[f32; 2]>>, usize) {
    let Some(v) = velocity else {
        return (None, 0);
    };
    let mut out = vec![[0f32; 2]; v.data.len()];
    let bad = out
        .par_chunks_mut(CHUNK)
        .zip(v.data.par_chunks(CHUNK))
        .map(|(o, c)| {
            let mut bad = 0;
            match downscale {
                None => retinal_run(o, c, params.eye_model, params, &mut bad),
                Some(_) => {
                    for (o, x) in o.iter_mut().zip(c) {
                        let ok = x[0].is_finite() && x[1].is_finite();
                        bad += !ok as usize;
                        *o = if ok { *x } else { [0.0, 0.0] };
                    }
                }
            }
            bad
        })
        .sum();
    (Some(out), bad)
}

/// §3.3 one exposure for both images: the job's, or (a standalone comparison) the job rule
/// on both images' sanitised luminance, which costs one more pass.
fn shared_exposure(a: &ImageRef<'_>, b: &ImageRef<'_>, params: &AqmParams) -> f64 {
    match (params.exposure, params.display) {
        (Some(e), _) => e,
        (None, DisplayModel::Absolute) => 1.0,
        (None, DisplayModel::Clipped) => {
            let ((ya, _), (yb, _)) = rayon::join(
                || display::sanitized_luminance(a.pixels),
                || display::sanitized_luminance(b.pixels),
            );
            display::exposure(&ya, &yb, params)
        }
    }
}

/// The absolute display, then (with `response`: no downscale in between) the amplitude
/// nonlinearity and the chunk sums of R for its mean, in one pass; returns that mean (0
/// without `response`).
fn display_response(
    l: &mut [f32],
    response: bool,
    e: f64,
    max_fin: f32,
    params: &AqmParams,
) -> f64 {
    let absolute = params.display == DisplayModel::Absolute;
    let parts: Vec<f64> = l
        .par_chunks_mut(SUM_LANES * CHUNK)
        .flat_map_iter(|c| {
            if absolute {
                display::apply_absolute_display(c, e, max_fin, params);
            }
            if response {
                response_row(c);
                chunk_sums(c)
            } else {
                vec![0.0; c.len().div_ceil(CHUNK)]
            }
        })
        .collect();
    parts.iter().sum::<f64>() / l.len() as f64
}

/// The images, velocity and mask at the working resolution, with its ppd.
pub(super) struct Working {
    pub(crate) w: usize,
    pub(crate) h: usize,
    pub(crate) ppd: f64,
    pub(crate) la: Vec<f32>,
    pub(super) lb: Vec<f32>,
    pub(super) vel: Option<Vec<[f32; 2]>>,
    pub(crate) mask: Option<Vec<bool>>,
}

impl Working {
    /// §3.4 downscale by `s` < 1: area average of L and the vectors, majority of the mask.
    pub(super) fn downscale(&mut self, s: f64) {
        let (w, h) = (self.w, self.h);
        let wo = ((w as f64 * s).round() as usize).max(1);
        let ho = ((h as f64 * s).round() as usize).max(1);
        let ra: Vec<[f32; 1]> = self.la.iter().map(|&v| [v]).collect();
        self.la = display::box_resample(&ra, h, w, ho, wo)
            .into_iter()
            .map(|v| v[0])
            .collect();
        let rb: Vec<[f32; 1]> = self.lb.iter().map(|&v| [v]).collect();
        self.lb = display::box_resample(&rb, h, w, ho, wo)
            .into_iter()
            .map(|v| v[0])
            .collect();
        if let Some(v) = self.vel.take() {
            self.vel = Some(display::box_resample(&v, h, w, ho, wo));
        }
        if let Some(m) = self.mask.take() {
            let mf: Vec<[f32; 1]> = m.iter().map(|&b| [b as u8 as f32]).collect();
            self.mask = Some(
                display::box_resample(&mf, h, w, ho, wo)
                    .into_iter()
                    .map(|v| v[0] >= 0.5)
                    .collect(),
            );
        }
        self.ppd = super::geometry::downscaled_ppd(self.ppd, s);
        self.w = wo;
        self.h = ho;
    }
}

/// §3.5 amplitude nonlinearity (already applied when `fused` holds the front end's means)
/// and §3.8 the common mean of R over the unpadded images (deterministic chunked sums).
pub(super) fn mean_response(la: &mut [f32], lb: &mut [f32], fused: Option<(f64, f64)>) -> f64 {
    let mean = |r: &[f32]| -> f64 {
        let parts: Vec<f64> = r
            .par_chunks(CHUNK)
            .map(|c| c.iter().map(|&x| x as f64).sum::<f64>())
            .collect();
        parts.iter().sum::<f64>() / r.len() as f64
    };
    match fused {
        Some((mean_a, mean_b)) => 0.5 * (mean_a + mean_b),
        None => {
            la.par_chunks_mut(CHUNK).for_each(response_row);
            lb.par_chunks_mut(CHUNK).for_each(response_row);
            0.5 * (mean(la) + mean(lb))
        }
    }
}

kernel! {
    /// Non-finite vectors → 0 (counted into `bad`), then [`flow::retinal_velocity`]: the
    /// same f64 operations, written branch-free per eye model so the loop vectorises
    /// (libm-free; the same bits).
    fn retinal_run(
        o: &mut [[f32; 2]],
        c: &[[f32; 2]],
        eye: EyeModel,
        params: &AqmParams,
        bad: &mut usize,
    ) {
        let (g, d, vmax) = (
            params.pursuit_gain,
            params.drift_velocity,
            params.max_pursuit_velocity,
        );
        *bad = match eye {
            EyeModel::Tracked => retinal_loop(o, c, |_| 0.0),
            EyeModel::Fixed => retinal_loop(o, c, |s| s),
            // s > 0 here: s − pursuit_speed(s).
            EyeModel::DalyPursuit => retinal_loop(o, c, |s| s - (g * s + d).min(vmax)),
        };
    }
}

/// The loop of [`retinal_run`] for one eye model's signed retinal speed; returns the number
/// of non-finite vectors.
#[inline(always)]
fn retinal_loop(o: &mut [[f32; 2]], c: &[[f32; 2]], speed: impl Fn(f64) -> f64) -> usize {
    let cap = flow::MAX_RETINAL_SPEED;
    let mut n = 0;
    for (o, x) in o.iter_mut().zip(c) {
        let ok = x[0].is_finite() & x[1].is_finite();
        n += !ok as usize;
        let (vx, vy) = (x[0] as f64, x[1] as f64);
        let s = (vx * vx + vy * vy).sqrt();
        let valid = ok & (s > 0.0) & s.is_finite();
        let s = if valid { s } else { 1.0 };
        let r = speed(s).clamp(-cap, cap);
        let v = [(vx / s * r) as f32, (vy / s * r) as f32];
        *o = if valid { v } else { [0.0, 0.0] };
    }
    n
}

kernel! {
    /// The amplitude nonlinearity in place.
    fn response_row(l: &mut [f32]) {
        for v in l.iter_mut() {
            *v = nonlinearity::response_f32(*v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retinal_run_equals_retinal_velocity() {
        let vals = [
            0.0,
            -0.0,
            1e-30,
            0.3,
            -2.5,
            17.0,
            1e6,
            -1e30,
            f32::NAN,
            f32::INFINITY,
        ];
        let c: Vec<[f32; 2]> = vals
            .iter()
            .flat_map(|&x| vals.iter().map(move |&y| [x, y]))
            .collect();
        for eye in [EyeModel::Tracked, EyeModel::Fixed, EyeModel::DalyPursuit] {
            let p = AqmParams {
                eye_model: eye,
                ..AqmParams::default()
            };
            let mut o = vec![[9f32; 2]; c.len()];
            let mut bad = 0;
            retinal_run(&mut o, &c, eye, &p, &mut bad);
            let want_bad = c
                .iter()
                .filter(|v| !(v[0].is_finite() && v[1].is_finite()))
                .count();
            assert_eq!(bad, want_bad);
            for (got, x) in o.iter().zip(&c) {
                let want = flow::retinal_velocity(*x, &p);
                assert_eq!(
                    got.map(f32::to_bits),
                    want.map(f32::to_bits),
                    "{eye:?} {x:?}"
                );
            }
        }
    }
}
