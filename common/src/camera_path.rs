//! Camera paths: timed keys (`from`, `at`, vertical fov, `up`) interpolated into one
//! [`Camera`] per instant, so every frame of a job (and every warp between frames) sees the
//! same smooth motion.
//!
//! Interpolation is a **Catmull-Rom spline parametrised by time**: the knots are the key times
//! themselves (the non-uniform Barry–Goldman form), which is the uniform Catmull-Rom when keys
//! are evenly spaced in time — neither centripetal nor chordal, because the parameter must be
//! time for velocities (and so pixel flow) to be what the key times say. Positions, targets,
//! `up` and fov are interpolated independently; the curve passes through every key and its
//! velocity is continuous across keys. Tangents: at key i,
//! `m_i = a/h0 − (a+b)/(h0+h1) + b/h1` with `a = p_i − p_{i−1}`, `b = p_{i+1} − p_i`,
//! `h0`, `h1` the neighbouring time steps; at the first and last keys the one-sided difference
//! (a phantom key mirrored through the end key), so two keys give constant-speed linear motion.
//! The fov is clamped between the two keys around t, so it cannot overshoot out of (0°, 180°).
//! Outside `[t_first, t_last]` the path **holds** its end key.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::error::{Error, Result};

/// One key of a camera path.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraKey {
    /// Time, seconds.
    pub(crate) t: f64,
    /// Camera position, metres.
    pub(crate) from: DVec3,
    /// The point looked at, metres.
    pub(crate) at: DVec3,
    /// Vertical field of view, degrees, in (0, 180).
    pub(crate) fov_deg: f64,
    /// Approximate up direction (default +y).
    pub(crate) up: DVec3,
}

/// The camera pose at one instant, before it gets an image size.
#[derive(Clone, Copy, Debug, PartialEq)]
struct CameraPose {
    from: DVec3,
    at: DVec3,
    up: DVec3,
    fov_deg: f64,
}

impl CameraPose {
    fn camera(&self, width: u32, height: u32) -> Result<Camera> {
        Camera::look_at(self.from, self.at, self.up, self.fov_deg, width, height)
    }
}

/// A validated, time-sorted list of keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraPath {
    keys: Vec<CameraKey>,
}

impl CameraPath {
    /// Validates the keys: at least one; finite values; times strictly increasing; fov in
    /// (0, 180); `from` ≠ `at`; `up` non-zero and not parallel to the view direction.
    /// Errors are [`Error::Invalid`] naming the key (`camera.keys[2].fov_deg`).
    pub(crate) fn new(keys: Vec<CameraKey>) -> Result<CameraPath> {
        if keys.is_empty() {
            return Err(Error::invalid(
                "camera.keys",
                "a camera path needs at least one key",
            ));
        }
        for (i, k) in keys.iter().enumerate() {
            let field = |name: &str| format!("camera.keys[{i}].{name}");
            if !k.t.is_finite() {
                return Err(Error::invalid(
                    field("t"),
                    format!("time must be finite, got {}", k.t),
                ));
            }
            for (name, v) in [("from", k.from), ("at", k.at), ("up", k.up)] {
                if !v.is_finite() {
                    return Err(Error::invalid(
                        field(name),
                        format!("must be finite, got [{}, {}, {}]", v.x, v.y, v.z),
                    ));
                }
            }
            if !(k.fov_deg.is_finite() && k.fov_deg > 0.0 && k.fov_deg < 180.0) {
                return Err(Error::invalid(
                    field("fov_deg"),
                    format!(
                        "vertical field of view must be in (0, 180) degrees, got {}",
                        k.fov_deg
                    ),
                ));
            }
            let view = k.at - k.from;
            if view.length_squared() < 1e-18 {
                return Err(Error::invalid(
                    field("at"),
                    "`at` must differ from `from` (the camera needs a view direction)",
                ));
            }
            if k.up.length_squared() < 1e-18 {
                return Err(Error::invalid(field("up"), "`up` must be non-zero"));
            }
            if view.normalize().cross(k.up.normalize()).length() < 1e-6 {
                return Err(Error::invalid(
                    field("up"),
                    "`up` (default [0, 1, 0]) is parallel to the view direction; give another `up`",
                ));
            }
            if i > 0 && k.t <= keys[i - 1].t {
                return Err(Error::invalid(
                    field("t"),
                    format!(
                        "key times must increase strictly: {} does not come after keys[{}].t = {}",
                        k.t,
                        i - 1,
                        keys[i - 1].t
                    ),
                ));
            }
        }
        Ok(CameraPath { keys })
    }

    pub fn keys(&self) -> &[CameraKey] {
        &self.keys
    }

    /// Time of the first and the last key, seconds.
    pub(crate) fn time_range(&self) -> (f64, f64) {
        (self.keys[0].t, self.keys[self.keys.len() - 1].t)
    }

    /// The pose at time `t` (seconds); holds the end keys outside the keyed range.
    fn pose_at(&self, t: f64) -> CameraPose {
        let keys = &self.keys;
        let n = keys.len();
        let pose = |k: &CameraKey| CameraPose {
            from: k.from,
            at: k.at,
            up: k.up.normalize(),
            fov_deg: k.fov_deg,
        };
        if n == 1 || t.is_nan() || t <= keys[0].t {
            return pose(&keys[0]);
        }
        if t >= keys[n - 1].t {
            return pose(&keys[n - 1]);
        }
        // keys[i].t <= t < keys[i + 1].t
        let i = keys.partition_point(|k| k.t <= t) - 1;
        let (k0, k1) = (&keys[i], &keys[i + 1]);
        let h = k1.t - k0.t;
        let s = (t - k0.t) / h;
        let hermite = |get: &dyn Fn(&CameraKey) -> DVec3| -> DVec3 {
            let p0 = get(k0);
            let p1 = get(k1);
            let m0 = tangent(keys, i, get);
            let m1 = tangent(keys, i + 1, get);
            let (s2, s3) = (s * s, s * s * s);
            p0 * (2.0 * s3 - 3.0 * s2 + 1.0)
                + m0 * (h * (s3 - 2.0 * s2 + s))
                + p1 * (-2.0 * s3 + 3.0 * s2)
                + m1 * (h * (s3 - s2))
        };
        let from = hermite(&|k| k.from);
        let at = hermite(&|k| k.at);
        let up = hermite(&|k| k.up.normalize());
        let up = if up.length_squared() > 1e-18 {
            up.normalize()
        } else {
            k0.up.normalize()
        };
        let fov = hermite(&|k| DVec3::splat(k.fov_deg)).x;
        let fov = fov.clamp(k0.fov_deg.min(k1.fov_deg), k0.fov_deg.max(k1.fov_deg));
        CameraPose {
            from,
            at,
            up,
            fov_deg: fov,
        }
    }

    /// The camera at time `t` for an image of `width` × `height`.
    pub fn camera_at(&self, t: f64, width: u32, height: u32) -> Result<Camera> {
        self.pose_at(t).camera(width, height)
    }
}

/// The Catmull-Rom tangent (per second) at key `i`, with time knots.
fn tangent(keys: &[CameraKey], i: usize, get: &dyn Fn(&CameraKey) -> DVec3) -> DVec3 {
    let n = keys.len();
    if i == 0 {
        return (get(&keys[1]) - get(&keys[0])) / (keys[1].t - keys[0].t);
    }
    if i == n - 1 {
        return (get(&keys[n - 1]) - get(&keys[n - 2])) / (keys[n - 1].t - keys[n - 2].t);
    }
    let (p_prev, p, p_next) = (get(&keys[i - 1]), get(&keys[i]), get(&keys[i + 1]));
    let h0 = keys[i].t - keys[i - 1].t;
    let h1 = keys[i + 1].t - keys[i].t;
    let a = p - p_prev;
    let b = p_next - p;
    a / h0 - (a + b) / (h0 + h1) + b / h1
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(t: f64, from: [f64; 3], fov: f64) -> CameraKey {
        CameraKey {
            t,
            from: DVec3::from(from),
            at: DVec3::from(from) + DVec3::NEG_Z,
            fov_deg: fov,
            up: DVec3::Y,
        }
    }

    #[test]
    fn passes_through_keys_and_holds_at_the_ends() {
        let path = CameraPath::new(vec![
            key(0.0, [0.0, 0.0, 0.0], 40.0),
            key(1.0, [1.0, 2.0, 0.0], 50.0),
            key(3.0, [4.0, 0.0, 1.0], 60.0),
        ])
        .unwrap();
        for k in path.keys() {
            let p = path.pose_at(k.t);
            assert!((p.from - k.from).length() < 1e-12);
            assert!((p.fov_deg - k.fov_deg).abs() < 1e-12);
        }
        assert_eq!(path.pose_at(-5.0).from, DVec3::ZERO);
        assert_eq!(path.pose_at(10.0).from, DVec3::new(4.0, 0.0, 1.0));
    }

    #[test]
    fn two_keys_move_linearly_and_evenly_spaced_keys_are_uniform_catmull_rom() {
        let path = CameraPath::new(vec![
            key(0.0, [0.0; 3], 40.0),
            key(2.0, [2.0, 0.0, 0.0], 40.0),
        ])
        .unwrap();
        for &t in &[0.25, 0.5, 1.0, 1.7] {
            assert!((path.pose_at(t).from.x - t).abs() < 1e-12);
        }
        // Uniform Catmull-Rom midpoint of p1..p2 is (-p0 + 9 p1 + 9 p2 - p3) / 16.
        let ys = [0.0, 1.0, 3.0, 2.0];
        let path = CameraPath::new(
            ys.iter()
                .enumerate()
                .map(|(i, &y)| key(i as f64, [0.0, y, 0.0], 45.0))
                .collect(),
        )
        .unwrap();
        let expected = (-ys[0] + 9.0 * ys[1] + 9.0 * ys[2] - ys[3]) / 16.0;
        assert!((path.pose_at(1.5).from.y - expected).abs() < 1e-12);
    }

    #[test]
    fn velocity_is_continuous_across_an_interior_key() {
        let path = CameraPath::new(vec![
            key(0.0, [0.0; 3], 40.0),
            key(0.5, [1.0, 1.0, 0.0], 40.0),
            key(2.0, [3.0, 0.0, 0.0], 40.0),
        ])
        .unwrap();
        let eps = 1e-6;
        let before = (path.pose_at(0.5).from - path.pose_at(0.5 - eps).from) / eps;
        let after = (path.pose_at(0.5 + eps).from - path.pose_at(0.5).from) / eps;
        assert!((before - after).length() < 1e-4, "{before} vs {after}");
    }

    #[test]
    fn bad_keys_are_named() {
        let err = |keys: Vec<CameraKey>| match CameraPath::new(keys).unwrap_err() {
            Error::Invalid { field, .. } => field,
            other => panic!("{other}"),
        };
        assert_eq!(err(vec![]), "camera.keys");
        assert_eq!(
            err(vec![key(0.0, [0.0; 3], 40.0), key(1.0, [0.0; 3], 180.0)]),
            "camera.keys[1].fov_deg"
        );
        assert_eq!(
            err(vec![key(0.0, [f64::NAN, 0.0, 0.0], 40.0)]),
            "camera.keys[0].from"
        );
        assert_eq!(
            err(vec![key(1.0, [0.0; 3], 40.0), key(1.0, [1.0; 3], 40.0)]),
            "camera.keys[1].t"
        );
        let mut straight_down = key(0.0, [0.0; 3], 40.0);
        straight_down.at = DVec3::new(0.0, -1.0, 0.0);
        assert_eq!(err(vec![straight_down]), "camera.keys[0].up");
    }
}
