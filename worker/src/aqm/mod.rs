//! The Animation Quality Metric (AQM): Daly's Visible Differences Predictor with the static CSF
//! replaced by Kelly/Daly's spatiovelocity CSF, as specified in
//! `shared/reference/aqm-spec.md`.
//!
//! [`compare`] takes two linear renderings of the same frame, an optional image-plane velocity
//! map (deg/s; from [`flow::pixel_flow`] or renderer motion vectors) and an optional
//! valid-pixel mask, and returns the probability-of-detection map, the JND map and their
//! summaries (d_AQM = % of valid pixels above 1 JND, mean P, mean JND, 95th percentile JND).
//!
//! Module map, in pipeline order:
//! * [`display`] — sanitisation, luminance, shared exposure, display model, downscale;
//! * `nonlinearity` — amplitude nonlinearity L → R;
//! * `fft` — cached f32 real 2D FFT plans with per-thread scratch;
//! * `cortex` — the 31-channel cortex transform filters;
//! * [`csf`] — spatiovelocity CSF (and Daly's static CSF for reference);
//! * `masking` — threshold elevation and the psychometric function;
//! * [`flow`] — pixel flow and the retinal-velocity eye models; `geometry` — ppd;
//! * `pipeline` — the streaming channel loop that ties them together ([`compare`]), after its
//!   front end (`front_end`: checks, display, downscale, response, eye model); `cache_size`
//!   gives the L2 size that sizes its batches.

/// Compile a per-row kernel twice, for the baseline target and for AVX2, and pick at run
/// time. Kernels are element-wise f32/f64 arithmetic without FMA (Rust never contracts), so
/// both builds round identically: a job's numbers do not depend on the worker's CPU; AVX2
/// only widens the vectors. A visibility before `fn` (`pub(super) fn …`) is the dispatching
/// function's.
macro_rules! kernel {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 (checked just above); the only unsafety of
                    // a target-feature call is running it on a CPU without the feature.
                    #[allow(unsafe_code)]
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

pub mod bench;
mod cache_size;
pub(crate) mod cortex;
pub mod csf;
pub mod display;
pub(crate) mod fastmath;
pub(crate) mod fft;
pub mod flow;
mod front_end;
pub(crate) mod geometry;
pub(crate) mod masking;
pub(crate) mod nonlinearity;
pub(crate) mod pipeline;

pub use flow::{VelocityMap, pixel_flow};
pub use glimpse_common::aqm_params::{AqmParams, Boundary, DisplayModel, EyeModel, Masking};
pub use pipeline::compare;

/// Pixel data of one input image (linear, row-major, row 0 at the top).
#[derive(Clone, Copy, Debug)]
pub enum Pixels<'a> {
    /// Linear RGB (Rec.709 primaries); luminance is taken per pixel.
    Rgb(&'a [[f32; 3]]),
    /// Linear luminance.
    Luminance(&'a [f32]),
}

impl Pixels<'_> {
    pub(crate) fn len(&self) -> usize {
        match self {
            Pixels::Rgb(p) => p.len(),
            Pixels::Luminance(p) => p.len(),
        }
    }
}

/// One input image.
#[derive(Clone, Copy, Debug)]
pub struct ImageRef<'a> {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) pixels: Pixels<'a>,
}

impl<'a> ImageRef<'a> {
    pub fn rgb(width: usize, height: usize, pixels: &'a [[f32; 3]]) -> ImageRef<'a> {
        ImageRef {
            width,
            height,
            pixels: Pixels::Rgb(pixels),
        }
    }
    pub fn luminance(width: usize, height: usize, pixels: &'a [f32]) -> ImageRef<'a> {
        ImageRef {
            width,
            height,
            pixels: Pixels::Luminance(pixels),
        }
    }
}

/// What went wrong; every variant names the input or field.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AqmError {
    #[error("{what}: size {got_w}×{got_h} does not match the images' {want_w}×{want_h}")]
    SizeMismatch {
        what: &'static str,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("{what}: image has {got} pixels, but {width}×{height} needs {want}")]
    BadLength {
        what: &'static str,
        got: usize,
        want: usize,
        width: usize,
        height: usize,
    },
    #[error("images must be at least 1×1, got {width}×{height}")]
    Empty { width: usize, height: usize },
    #[error("{what}: {count} non-finite values (strict mode)")]
    NonFinite { what: &'static str, count: usize },
    #[error("aqm parameter `{field}`: {message}")]
    Param {
        field: &'static str,
        message: String,
    },
}

/// The result of one comparison. Maps are at the working resolution (the downscaled one when
/// `downscale` applied), row-major.
#[derive(Clone, Debug)]
pub struct AqmReport {
    pub width: usize,
    pub height: usize,
    /// Probability of detection per pixel, [0, 1].
    pub p_map: Vec<f32>,
    /// JND per pixel: ln(1 − P)/ln(0.25), ≤ 19.93.
    pub jnd_map: Vec<f32>,
    /// d_AQM: percentage of valid pixels with P > 0.75.
    pub pct_over_1jnd: f64,
    pub mean_p: f64,
    pub mean_jnd: f64,
    /// 95th percentile of the JND map over valid pixels.
    pub p95_jnd: f64,
    /// ppd the CSF saw (after downscaling).
    pub effective_ppd: f64,
    /// Pixels of a and b with a non-finite value, sanitised.
    pub sanitized_pixels: [usize; 2],
    /// Velocity vectors with a non-finite component, set to 0.
    pub sanitized_velocities: usize,
    pub valid_pixels: usize,
    /// Exposure applied to both images.
    pub exposure: f64,
    /// Both frames black (μ ≈ 0): P ≡ 0 by definition.
    pub black: bool,
    /// Padded FFT size (height, width).
    pub(crate) padded: (usize, usize),
    /// 2D FFTs run (forward + inverse).
    pub ffts: usize,
    /// Of which forward.
    pub(crate) ffts_forward: usize,
    /// One line with every parameter that shaped the result.
    pub param_string: String,
}
