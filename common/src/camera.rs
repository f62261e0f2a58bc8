//! The pinhole camera, with the glTF convention: right-handed, looks down −z, +y up.
//!
//! Pixel (x, y) has its centre at (x + ½, y + ½) with y pointing down the image. Depth is the
//! *view depth*: distance along the camera's viewing axis (not along the ray), +∞ for
//! background. Everything that reprojects pixels (3D warping, pixel flow) goes through
//! [`Camera::unproject`] and [`Camera::project`], in f64, so a frame warped to its own camera
//! lands exactly on its own pixel centres.

use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Largest image side we accept: bigger frames are refused with a clear limit.
pub(crate) const MAX_IMAGE_SIDE: u32 = 16_384;
/// Largest pixel count we accept (about 8K × 8K).
pub(crate) const MAX_IMAGE_PIXELS: u64 = 67_108_864;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Camera position in world space, metres.
    pub position: DVec3,
    /// Camera-to-world rotation (camera looks down its local −z, +y up).
    pub rotation: DQuat,
    /// Vertical field of view, degrees, in (0, 180).
    pub yfov_deg: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// A projected point: continuous pixel coordinates (x right, y down; pixel centres at
/// integer + ½) and view depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projected {
    pub x: f64,
    pub y: f64,
    pub depth: f64,
}

impl Camera {
    /// A camera at `from` looking at `at`, with `up` as the approximate up direction.
    pub fn look_at(
        from: DVec3,
        at: DVec3,
        up: DVec3,
        yfov_deg: f64,
        width: u32,
        height: u32,
    ) -> Result<Camera> {
        let forward = at - from;
        if !forward.is_finite() || forward.length_squared() < 1e-24 {
            return Err(Error::invalid(
                "camera",
                "`from` and `at` must be finite and distinct",
            ));
        }
        let forward = forward.normalize();
        let mut right = forward.cross(up);
        if right.length_squared() < 1e-12 {
            // Looking straight along `up`: pick any perpendicular.
            right = forward.cross(if forward.x.abs() < 0.9 {
                DVec3::X
            } else {
                DVec3::Z
            });
        }
        let right = right.normalize();
        let true_up = right.cross(forward);
        // Columns of the camera-to-world matrix: right (+x), up (+y), back (+z).
        let basis = glam::DMat3::from_cols(right, true_up, -forward);
        let camera = Camera {
            position: from,
            rotation: DQuat::from_mat3(&basis).normalize(),
            yfov_deg,
            width,
            height,
        };
        camera.validate()?;
        Ok(camera)
    }

    /// Checks the fields: finite, fov in (0, 180), size within limits.
    pub fn validate(&self) -> Result<()> {
        if !self.position.is_finite() || !self.rotation.is_finite() {
            return Err(Error::invalid(
                "camera",
                "position and rotation must be finite",
            ));
        }
        if !(self.yfov_deg.is_finite() && self.yfov_deg > 0.0 && self.yfov_deg < 180.0) {
            return Err(Error::invalid(
                "camera.fov_deg",
                format!(
                    "vertical field of view must be in (0, 180) degrees, got {}",
                    self.yfov_deg
                ),
            ));
        }
        validate_size(self.width, self.height)
    }

    pub fn forward(&self) -> DVec3 {
        self.rotation * DVec3::NEG_Z
    }
    #[cfg(test)]
    fn up(&self) -> DVec3 {
        self.rotation * DVec3::Y
    }
    pub fn right(&self) -> DVec3 {
        self.rotation * DVec3::X
    }

    /// Focal length in pixels (square pixels: f_x = f_y).
    pub fn focal_px(&self) -> f64 {
        0.5 * self.height as f64 / (0.5 * self.yfov_deg.to_radians()).tan()
    }

    /// Principal point (image centre) in pixels.
    pub fn principal_point(&self) -> (f64, f64) {
        (0.5 * self.width as f64, 0.5 * self.height as f64)
    }

    /// The direction through continuous pixel position (x, y), scaled so that its component
    /// along the viewing axis is 1 (so `position + depth · dir` is the point at view depth
    /// `depth`).
    pub fn ray_through(&self, x: f64, y: f64) -> DVec3 {
        let f = self.focal_px();
        let (cx, cy) = self.principal_point();
        let local = DVec3::new((x - cx) / f, -(y - cy) / f, -1.0);
        self.rotation * local
    }

    /// The world point seen at continuous pixel position (x, y) with view depth `depth`.
    pub fn unproject(&self, x: f64, y: f64, depth: f64) -> DVec3 {
        self.position + depth * self.ray_through(x, y)
    }

    /// Project a world point. `None` when it is behind the camera (view depth ≤ `near`).
    pub fn project(&self, point: DVec3, near: f64) -> Option<Projected> {
        let local = self.rotation.inverse() * (point - self.position);
        let depth = -local.z;
        // NaN depth (degenerate input) is behind the camera too.
        if depth.is_nan() || depth <= near {
            return None;
        }
        let f = self.focal_px();
        let (cx, cy) = self.principal_point();
        Some(Projected {
            x: cx + f * local.x / depth,
            y: cy - f * local.y / depth,
            depth,
        })
    }

    /// Project a direction (a point at infinity, e.g. background): rotation only.
    pub fn project_direction(&self, dir: DVec3) -> Option<Projected> {
        let local = self.rotation.inverse() * dir;
        let depth = -local.z;
        if depth.is_nan() || depth <= 1e-12 {
            return None;
        }
        let f = self.focal_px();
        let (cx, cy) = self.principal_point();
        Some(Projected {
            x: cx + f * local.x / depth,
            y: cy - f * local.y / depth,
            depth: f64::INFINITY,
        })
    }

    /// The same camera with another image size (same vertical field of view).
    pub fn with_size(&self, width: u32, height: u32) -> Camera {
        Camera {
            width,
            height,
            ..*self
        }
    }
}

/// Refuse zero and absurd image sizes with a message that names the limit.
pub fn validate_size(width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::invalid(
            "size",
            format!("image size must be at least 1×1, got {width}×{height}"),
        ));
    }
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || (width as u64) * (height as u64) > MAX_IMAGE_PIXELS
    {
        return Err(Error::invalid(
            "size",
            format!(
                "image size {width}×{height} exceeds the limit of {MAX_IMAGE_SIDE} pixels per side \
                 and {MAX_IMAGE_PIXELS} pixels in all"
            ),
        ));
    }
    Ok(())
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
    fn unproject_then_project_is_identity() {
        let c = cam();
        for &(x, y, d) in &[(0.5, 0.5, 1.0), (63.5, 47.5, 10.0), (32.0, 24.0, 3.3)] {
            let p = c.unproject(x, y, d);
            let q = c.project(p, 1e-9).unwrap();
            assert!((q.x - x).abs() < 1e-9 && (q.y - y).abs() < 1e-9);
            assert!((q.depth - d).abs() < 1e-9);
        }
    }

    #[test]
    fn look_at_axes_are_orthonormal_and_centre_maps_to_target() {
        let c = cam();
        assert!((c.forward().dot(c.up())).abs() < 1e-12);
        assert!((c.forward().dot(c.right())).abs() < 1e-12);
        let q = c.project(DVec3::new(0.0, 1.0, -2.0), 1e-9).unwrap();
        assert!((q.x - 32.0).abs() < 1e-9 && (q.y - 24.0).abs() < 1e-9);
        // +y world is up in the image (smaller row index).
        let above = c.project(DVec3::new(0.0, 1.5, -2.0), 1e-9).unwrap();
        assert!(above.y < 24.0);
    }

    #[test]
    fn bad_cameras_are_refused() {
        let from = DVec3::ZERO;
        let at = DVec3::NEG_Z;
        assert!(Camera::look_at(from, at, DVec3::Y, 0.0, 8, 8).is_err());
        assert!(Camera::look_at(from, at, DVec3::Y, 180.0, 8, 8).is_err());
        assert!(Camera::look_at(from, at, DVec3::Y, f64::NAN, 8, 8).is_err());
        assert!(Camera::look_at(from, from, DVec3::Y, 50.0, 8, 8).is_err());
        assert!(Camera::look_at(from, at, DVec3::Y, 50.0, 0, 8).is_err());
        let err = Camera::look_at(from, at, DVec3::Y, 50.0, 100_000, 100_000).unwrap_err();
        assert!(err.to_string().contains("limit"));
    }
}
