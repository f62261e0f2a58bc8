//! Pixel flow and retinal velocity (docs/aqm-spec.md §4, docs/render-spec.md B2).
//!
//! [`pixel_flow`] reprojects frame t's depth buffer into the cameras of t−1 and t+1 (either may
//! be missing at a sequence end) and turns the two displacements into an image-plane
//! velocity in deg/s: speed = mean of the two displacement lengths, direction = the central
//! difference `d₊ − d₋`, converted with the animation's frame rate and the *display's* ppd.
//! Background pixels (depth +∞) reproject as directions (rotation-only flow). Pixels of
//! animated objects can be forced to 0 (the seed: smooth pursuit tracks them).
//!
//! `retinal_velocity` applies the eye model: `Tracked` (0), `Fixed` (v_I) or Daly's smooth
//! pursuit (gain 0.82, drift 0.15 deg/s, 80 deg/s cap).
//! Axes: x right (columns), y down (rows), as the FFT frequency axes.

use glam::DVec3;
use glimpse_common::aqm_params::{AqmParams, EyeModel};
use glimpse_common::camera::Camera;
use rayon::prelude::*;

/// Per-pixel image-plane velocity, deg/s, x right, y down; row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct VelocityMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[f32; 2]>,
}

impl VelocityMap {
    pub fn zeros(width: usize, height: usize) -> VelocityMap {
        VelocityMap {
            width,
            height,
            data: vec![[0.0; 2]; width * height],
        }
    }

    /// The same velocity everywhere.
    pub fn uniform(width: usize, height: usize, v: [f32; 2]) -> VelocityMap {
        VelocityMap {
            width,
            height,
            data: vec![v; width * height],
        }
    }

    /// Largest speed, deg/s.
    pub fn max_speed(&self) -> f32 {
        self.data
            .iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1]).sqrt())
            .fold(0.0, f32::max)
    }
}

/// Displacement (px, x right / y down) of the pixel whose centre is (px, py) at view depth
/// `depth` in `cam`, reprojected into `other`; `None` when it leaves the image or falls
/// behind the camera.
pub fn displacement(
    cam: &Camera,
    other: &Camera,
    px: f64,
    py: f64,
    depth: f64,
) -> Option<[f64; 2]> {
    let q = if depth.is_finite() && depth > 0.0 {
        other.project(cam.unproject(px, py, depth), 1e-9 * depth)?
    } else {
        let dir: DVec3 = cam.ray_through(px, py);
        other.project_direction(dir)?
    };
    let (w, h) = (other.width as f64, other.height as f64);
    if !(q.x >= 0.0 && q.x <= w && q.y >= 0.0 && q.y <= h) {
        return None;
    }
    Some([q.x - px, q.y - py])
}

/// Combine the displacements into t+1 (`next`) and t−1 (`prev`) to px per frame (§4.2).
pub(crate) fn combine(next: Option<[f64; 2]>, prev: Option<[f64; 2]>) -> [f64; 2] {
    let norm = |v: [f64; 2]| (v[0] * v[0] + v[1] * v[1]).sqrt();
    match (next, prev) {
        (Some(p), Some(m)) => {
            let speed = 0.5 * (norm(p) + norm(m));
            let c = [p[0] - m[0], p[1] - m[1]];
            let dir = if norm(c) > 1e-12 * speed.max(1e-300) {
                c
            } else {
                p
            };
            let n = norm(dir);
            if n > 0.0 {
                [speed * dir[0] / n, speed * dir[1] / n]
            } else {
                [0.0, 0.0]
            }
        }
        (Some(p), None) => p,
        (None, Some(m)) => [-m[0], -m[1]],
        (None, None) => [0.0, 0.0],
    }
}

/// Image-plane velocity (deg/s) of every pixel of frame t from its view depth (`+∞` for
/// background) and camera, and the cameras of t−1 / t+1. `tracked` marks pixels of animated
/// objects (velocity 0). `fps` is the display frame rate, `ppd` the display's.
pub fn pixel_flow(
    depth: &[f32],
    camera: &Camera,
    prev: Option<&Camera>,
    next: Option<&Camera>,
    tracked: Option<&[bool]>,
    fps: f64,
    ppd: f64,
) -> VelocityMap {
    let (w, h) = (camera.width as usize, camera.height as usize);
    assert_eq!(depth.len(), w * h, "depth buffer size");
    let scale = fps / ppd;
    let mut data = vec![[0f32; 2]; w * h];
    data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, v) in row.iter_mut().enumerate() {
            let i = y * w + x;
            if tracked.is_some_and(|t| t[i]) {
                continue;
            }
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let d = depth[i] as f64;
            let dn = next.and_then(|c| displacement(camera, c, px, py, d));
            let dp = prev.and_then(|c| displacement(camera, c, px, py, d));
            let px_per_frame = combine(dn, dp);
            *v = [
                (px_per_frame[0] * scale) as f32,
                (px_per_frame[1] * scale) as f32,
            ];
        }
    });
    VelocityMap {
        width: w,
        height: h,
        data,
    }
}

/// Cap on |v_R| that only keeps numbers finite (S underflows to 0 long before).
pub(super) const MAX_RETINAL_SPEED: f64 = 1000.0;

/// Daly's smooth-pursuit eye speed for image speed `s` (deg/s).
pub(super) fn pursuit_speed(s: f64, params: &AqmParams) -> f64 {
    (params.pursuit_gain * s + params.drift_velocity).min(params.max_pursuit_velocity)
}

/// Signed retinal speed along the image motion, `speed_I − speed_E` (docs/aqm-spec.md §6.5's v_R row).
fn retinal_speed_signed(s: f64, params: &AqmParams) -> f64 {
    match params.eye_model {
        EyeModel::Tracked => 0.0,
        EyeModel::Fixed => s,
        EyeModel::DalyPursuit => {
            if s > 0.0 {
                s - pursuit_speed(s, params)
            } else {
                0.0
            }
        }
    }
}

/// Retinal velocity vector from image velocity (deg/s); non-finite input → (0, 0). The
/// per-channel drift floor is applied later, after projection on each orientation.
pub(super) fn retinal_velocity(v: [f32; 2], params: &AqmParams) -> [f32; 2] {
    let (vx, vy) = (v[0] as f64, v[1] as f64);
    if !(vx.is_finite() && vy.is_finite()) {
        return [0.0, 0.0];
    }
    let s = (vx * vx + vy * vy).sqrt();
    if s.is_nan() || s <= 0.0 || !s.is_finite() {
        return [0.0, 0.0];
    }
    let r = retinal_speed_signed(s, params);
    let r = r.clamp(-MAX_RETINAL_SPEED, MAX_RETINAL_SPEED);
    [(vx / s * r) as f32, (vy / s * r) as f32]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retinal_velocity_table_of_spec_6_5() {
        let p = AqmParams::default();
        let rows = [
            (0.0, 0.15, 0.0, 0.15),
            (0.5, 0.56, -0.06, 0.15),
            (0.8333, 0.8333, 0.0, 0.15),
            (1.0, 0.97, 0.03, 0.15),
            (2.0, 1.79, 0.21, 0.21),
            (4.0, 3.43, 0.57, 0.57),
            (10.0, 8.35, 1.65, 1.65),
            (30.0, 24.75, 5.25, 5.25),
            (100.0, 80.0, 20.0, 20.0),
            (200.0, 80.0, 120.0, 120.0),
        ];
        for (vi, se, vr, floored) in rows {
            assert!((pursuit_speed(vi, &p) - se).abs() < 1e-4, "{vi}");
            assert!((retinal_speed_signed(vi, &p) - vr).abs() < 1e-4, "{vi}");
            let v = retinal_velocity([vi as f32, 0.0], &p);
            let f = (v[0].abs() as f64).max(p.drift_velocity);
            assert!((f - floored).abs() < 1e-4, "{vi}: {f}");
        }
        let fixed = AqmParams {
            eye_model: EyeModel::Fixed,
            ..p.clone()
        };
        assert_eq!(retinal_velocity([3.0, -4.0], &fixed), [3.0, -4.0]);
        let tracked = AqmParams {
            eye_model: EyeModel::Tracked,
            ..p.clone()
        };
        assert_eq!(retinal_velocity([3.0, -4.0], &tracked), [0.0, 0.0]);
        assert_eq!(retinal_velocity([f32::NAN, 1.0], &fixed), [0.0, 0.0]);
        assert_eq!(retinal_velocity([1e30, 0.0], &fixed), [1000.0, 0.0]);
    }

    #[test]
    fn combine_rules() {
        assert_eq!(combine(Some([2.0, 0.0]), Some([-2.0, 0.0])), [2.0, 0.0]);
        assert_eq!(combine(Some([2.0, 0.0]), None), [2.0, 0.0]);
        assert_eq!(combine(None, Some([-2.0, 1.0])), [2.0, -1.0]);
        assert_eq!(combine(None, None), [0.0, 0.0]);
        // Unequal magnitudes: speed is the mean length, direction the central difference.
        let v = combine(Some([3.0, 0.0]), Some([-1.0, 0.0]));
        assert!((v[0] - 2.0).abs() < 1e-12 && v[1] == 0.0);
    }
}
