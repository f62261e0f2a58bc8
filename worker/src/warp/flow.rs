//! Pixel-flow geometry for warping (docs/render-spec.md B2): where a pixel of one camera lands in
//! another, given its view depth.
//!
//! [`CameraXform`] is [`Camera::unproject`] / [`Camera::project`] with the per-camera constants
//! (rotation matrices, focal length) computed once: the kernels reproject millions of pixels and
//! the quaternion inverse and `tan` per call would dominate. The formulas are the camera's own
//! (a test pins them to it).
//!
//! The pixel-flow *velocity* in deg/s (B2's |PF|, for mask (a) and the AQM) is
//! [`crate::aqm::flow::pixel_flow`]: one implementation of that formula.

use glam::{DMat3, DVec3};
use glimpse_common::camera::Camera;
use rayon::prelude::*;

/// A camera with its projection constants precomputed.
#[derive(Clone, Copy, Debug)]
pub(super) struct CameraXform {
    pub(crate) position: DVec3,
    to_world: DMat3,
    to_local: DMat3,
    focal: f64,
    cx: f64,
    cy: f64,
}

/// A point projected into a camera: continuous pixel position and view depth (+∞ for
/// directions).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct ScreenPoint {
    pub(crate) x: f64,
    pub(crate) y: f64,
    pub(crate) depth: f64,
}

impl CameraXform {
    pub(crate) fn new(camera: &Camera) -> CameraXform {
        let to_world = DMat3::from_quat(camera.rotation);
        let (cx, cy) = camera.principal_point();
        CameraXform {
            position: camera.position,
            to_world,
            to_local: to_world.transpose(),
            focal: camera.focal_px(),
            cx,
            cy,
        }
    }

    /// Focal length in pixels; `1 / focal` is the angular size of a centre pixel in radians.
    pub(super) fn focal_px(&self) -> f64 {
        self.focal
    }

    /// Direction through pixel position (x, y), with unit component along the viewing axis.
    pub(crate) fn ray_through(&self, x: f64, y: f64) -> DVec3 {
        self.to_world
            * DVec3::new(
                (x - self.cx) / self.focal,
                -(y - self.cy) / self.focal,
                -1.0,
            )
    }

    /// The world point at pixel position (x, y) and view depth `depth` (finite).
    pub(crate) fn unproject(&self, x: f64, y: f64, depth: f64) -> DVec3 {
        self.position + depth * self.ray_through(x, y)
    }

    /// Project a world point; `None` if its view depth is not above `near`.
    pub(crate) fn project(&self, point: DVec3, near: f64) -> Option<ScreenPoint> {
        let local = self.to_local * (point - self.position);
        let depth = -local.z;
        if depth.is_nan() || depth <= near || !depth.is_finite() {
            return None;
        }
        Some(ScreenPoint {
            x: self.cx + self.focal * local.x / depth,
            y: self.cy - self.focal * local.y / depth,
            depth,
        })
    }

    /// Project a direction (a point at infinity): rotation only; depth +∞.
    pub(crate) fn project_direction(&self, dir: DVec3) -> Option<ScreenPoint> {
        let local = self.to_local * dir;
        let depth = -local.z;
        if depth.is_nan() || depth <= 1e-12 || !depth.is_finite() {
            return None;
        }
        Some(ScreenPoint {
            x: self.cx + self.focal * local.x / depth,
            y: self.cy - self.focal * local.y / depth,
            depth: f64::INFINITY,
        })
    }

    /// View depth of a world point in this camera (may be ≤ 0 behind it).
    pub(super) fn view_depth(&self, point: DVec3) -> f64 {
        -(self.to_local * (point - self.position)).z
    }

    /// Reproject pixel centre (px, py) of this camera at view depth `depth` (+∞: background)
    /// into `other`. `near` as in [`CameraXform::project`].
    #[cfg(test)]
    fn reproject_pixel(
        &self,
        px: u32,
        py: u32,
        depth: f32,
        other: &CameraXform,
        near: f64,
    ) -> Option<ScreenPoint> {
        let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
        if depth == f32::INFINITY {
            other.project_direction(self.ray_through(x, y))
        } else if depth.is_finite() && depth > 0.0 {
            other.project(self.unproject(x, y, depth as f64), near)
        } else {
            None
        }
    }
}

/// Displacement in pixels (x right, y down) of every pixel of `camera` (with view depths
/// `depth`, row-major) when seen from `other`: Δ(p) = project(p) − centre(p); `None` where the
/// point is behind `other` or the depth is invalid.
#[cfg(test)]
fn displacement_field(
    camera: &Camera,
    depth: &[f32],
    other: &Camera,
    near: f64,
) -> Vec<Option<[f32; 2]>> {
    let from = CameraXform::new(camera);
    let to = CameraXform::new(other);
    let w = camera.width as usize;
    (0..depth.len())
        .into_par_iter()
        .map(|i| {
            let (px, py) = ((i % w) as u32, (i / w) as u32);
            from.reproject_pixel(px, py, depth[i], &to, near).map(|q| {
                [
                    (q.x - (px as f64 + 0.5)) as f32,
                    (q.y - (py as f64 + 0.5)) as f32,
                ]
            })
        })
        .collect()
}

/// Near-plane distance for reprojecting a frame: `near_rel` × the largest finite depth in it
/// (a stand-in for the scene diagonal of B2), never below 1e-9 m.
pub(super) fn near_plane(depth: &[f32], near_rel: f64) -> f64 {
    let max_depth = depth
        .par_iter()
        .copied()
        .filter(|d| d.is_finite() && *d > 0.0)
        .reduce(|| 0.0f32, f32::max);
    (near_rel * max_depth as f64).max(1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::look_at(
            DVec3::new(1.0, 2.0, 3.0),
            DVec3::new(0.0, 1.0, -2.0),
            DVec3::Y,
            50.0,
            64,
            48,
        )
        .unwrap()
    }

    #[test]
    fn xform_matches_camera_formulas() {
        let c = cam();
        let x = CameraXform::new(&c);
        for &(px, py, d) in &[(0.5, 0.5, 1.0), (63.5, 47.5, 10.0), (32.0, 24.0, 3.3)] {
            let a = c.unproject(px, py, d);
            let b = x.unproject(px, py, d);
            assert!((a - b).length() < 1e-12);
            let pa = c.project(a, 1e-9).unwrap();
            let pb = x.project(a, 1e-9).unwrap();
            assert!((pa.x - pb.x).abs() < 1e-9 && (pa.y - pb.y).abs() < 1e-9);
            assert!((pa.depth - pb.depth).abs() < 1e-12);
            let dir = c.ray_through(px, py);
            let da = c.project_direction(dir).unwrap();
            let db = x.project_direction(dir).unwrap();
            assert!((da.x - db.x).abs() < 1e-9 && (da.y - db.y).abs() < 1e-9);
        }
        assert!(x.project(c.position - 5.0 * c.forward(), 1e-9).is_none());
    }

    #[test]
    fn sideways_shift_before_a_fronto_parallel_plane_is_fb_over_d() {
        let c = cam();
        let depth = vec![4.0f32; 64 * 48];
        let b = 0.05;
        let moved = Camera {
            position: c.position + b * c.right(),
            ..c
        };
        let d = displacement_field(&c, &depth, &moved, 1e-6);
        let expected = -(c.focal_px() * b / 4.0);
        for v in &d {
            let v = v.unwrap();
            assert!((v[0] as f64 - expected).abs() < 1e-4, "{v:?} vs {expected}");
            assert!(v[1].abs() < 1e-4);
        }
    }

    #[test]
    fn pure_rotation_flow_is_the_homography_and_independent_of_depth() {
        let c = cam();
        let turned = Camera {
            rotation: c.rotation * glam::DQuat::from_euler(glam::EulerRot::YXZ, 0.03, -0.02, 0.01),
            ..c
        };
        let near = vec![1.5f32; 64 * 48];
        let far = vec![400.0f32; 64 * 48];
        let sky = vec![f32::INFINITY; 64 * 48];
        let (a, b, s) = (
            displacement_field(&c, &near, &turned, 1e-6),
            displacement_field(&c, &far, &turned, 1e-6),
            displacement_field(&c, &sky, &turned, 1e-6),
        );
        // Homography K R K⁻¹ with R = R_target⁻¹ R_source, applied to the pixel centre.
        let f = c.focal_px();
        let (cx, cy) = c.principal_point();
        let r = glam::DMat3::from_quat(turned.rotation.inverse() * c.rotation);
        for i in 0..64 * 48 {
            let (x, y) = ((i % 64) as f64 + 0.5, (i / 64) as f64 + 0.5);
            let v = r * DVec3::new((x - cx) / f, -(y - cy) / f, -1.0);
            let (hx, hy) = (cx + f * v.x / -v.z, cy - f * v.y / -v.z);
            let want = [(hx - x) as f32, (hy - y) as f32];
            for field in [&a, &b, &s] {
                let got = field[i].unwrap();
                assert!((got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4);
            }
        }
    }
}
