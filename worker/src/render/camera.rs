//! Camera rays: the pinhole camera of `glimpse_common::camera` turned into unit-direction f32
//! rays, keeping the factor that converts ray distance into view depth.

use glam::Vec3;
use glimpse_common::camera::Camera;

/// A camera ray: origin, unit direction, and `depth_per_t` — view depth per unit of ray
/// distance (the cosine between the ray and the viewing axis).
#[derive(Clone, Copy, Debug)]
pub(super) struct CameraRay {
    pub(crate) origin: Vec3,
    pub(crate) direction: Vec3,
    pub(super) depth_per_t: f32,
}

/// Generates rays for one camera.
#[derive(Clone, Copy, Debug)]
pub(super) struct CameraRays {
    camera: Camera,
    origin: Vec3,
}

impl CameraRays {
    pub(crate) fn new(camera: &Camera) -> CameraRays {
        CameraRays {
            camera: *camera,
            origin: camera.position.as_vec3(),
        }
    }

    pub(crate) fn width(&self) -> u32 {
        self.camera.width
    }

    /// The ray through continuous pixel position (x, y) (pixel centres at integer + ½).
    #[inline]
    /// The angle one pixel subtends at the image centre, radians: the spread of a pixel's
    /// ray cone (texture filtering).
    pub(super) fn pixel_spread(&self) -> f32 {
        (2.0 * (0.5 * self.camera.yfov_deg.to_radians()).tan() / self.camera.height.max(1) as f64)
            as f32
    }

    pub(crate) fn ray(&self, x: f64, y: f64) -> CameraRay {
        // `ray_through` has unit component along the viewing axis, so 1/|d| is the cosine.
        let d = self.camera.ray_through(x, y);
        let len = d.length();
        CameraRay {
            origin: self.origin,
            direction: (d / len).as_vec3(),
            depth_per_t: (1.0 / len) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn depth_along_axis_matches_unproject() {
        let cam = Camera::look_at(
            DVec3::new(0.0, 1.0, 5.0),
            DVec3::ZERO,
            DVec3::Y,
            60.0,
            32,
            24,
        )
        .unwrap();
        let rays = CameraRays::new(&cam);
        let r = rays.ray(3.5, 20.5);
        let t = 7.0f32;
        let p = r.origin + r.direction * t;
        let q = cam.project(p.as_dvec3(), 1e-9).unwrap();
        assert!((q.depth as f32 - t * r.depth_per_t).abs() < 1e-4);
        assert!((q.x - 3.5).abs() < 1e-3 && (q.y - 20.5).abs() < 1e-3);
    }
}
