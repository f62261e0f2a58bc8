//! The steps a walkthrough task runs on a segment (k0 … kN), built from the kernels: predicting
//! an in-between from the two ray-traced keyframes (paper §4.1 step 5c: always from the
//! keyframes, never from warped frames), and the AQM inputs of the middle frame (steps 2–3).

use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, PixelMask};

use super::composite::{CompositeParams, Composited, composite, fill_holes_for_aqm, time_weight_b};
use super::reproject::{WarpParams, WarpedFrame, warp_frame};

/// Warp both keyframes into `target`, in parallel: (k′ from `k0`, k″ from `kn`).
pub(crate) fn warp_both(
    k0: &Frame,
    kn: &Frame,
    target: &Camera,
    params: &WarpParams,
) -> (WarpedFrame, WarpedFrame) {
    rayon::join(
        || warp_frame(k0, target, params),
        || warp_frame(kn, target, params),
    )
}

/// In-between `j` of segment (0..`n`) with camera `target`: both keyframes warped and
/// composited (B4), validated against the frame's item buffer when given (B3.5). The
/// composite's holes and validation failures go to mask (c).
#[allow(clippy::too_many_arguments)]
pub fn predict_inbetween(
    k0: &Frame,
    kn: &Frame,
    target: &Camera,
    j: u32,
    n: u32,
    item_buffer: Option<&Frame>,
    warp: &WarpParams,
    params: &CompositeParams,
) -> Composited {
    let (a, b) = warp_both(k0, kn, target, warp);
    composite(&a, &b, time_weight_b(j, n), item_buffer, params)
}

/// What the AQM compares at a segment's middle frame (B6): the two warped predictions with
/// their holes filled identically, and the pixels neither keyframe covers (for mask c).
#[derive(Clone, Debug, PartialEq)]
pub struct AqmInputs {
    /// k′[N/2], linear RGB, row-major.
    pub from_start: Vec<[f32; 3]>,
    /// k″[N/2].
    pub from_end: Vec<[f32; 3]>,
    /// Pixels neither warp covers.
    pub holes: PixelMask,
}

/// The AQM inputs of the middle frame with camera `middle`.
pub fn aqm_inputs(k0: &Frame, kn: &Frame, middle: &Camera, warp: &WarpParams) -> AqmInputs {
    let (a, b) = warp_both(k0, kn, middle, warp);
    let (from_start, from_end) = fill_holes_for_aqm(&a, &b);
    let mut holes = PixelMask::empty(middle.width, middle.height);
    if b.holes.len_pixels() == a.holes.len_pixels() {
        for i in a.holes.indices() {
            if b.holes.get(i) {
                holes.set(i, true);
            }
        }
    } else {
        holes = a.holes.clone();
    }
    AqmInputs {
        from_start,
        from_end,
        holes,
    }
}
