//! Analytic scenes of flat parallelograms, ray cast exactly: ground truth for the warp tests and
//! input for [`super::bench`]. Radiance is a function of the world point, so a warp can be
//! checked against what a ray tracer would see from the target camera.

use std::sync::Arc;

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::frame::{BACKGROUND_ID, Frame, MaterialClass};
use rayon::prelude::*;

/// Radiance of a surface at a world point.
pub type Texture = Arc<dyn Fn(DVec3) -> [f32; 3] + Send + Sync>;

/// A flat parallelogram {origin + s·u + t·v : s, t ∈ [0, 1]}, seen from both sides.
#[derive(Clone)]
pub struct Quad {
    pub id: u32,
    pub(crate) origin: DVec3,
    pub(crate) u: DVec3,
    pub(crate) v: DVec3,
    pub material: MaterialClass,
    pub(crate) texture: Texture,
}

impl Quad {
    /// A rectangle in the plane z = `z` facing +z, spanning [x0, x1] × [y0, y1].
    pub fn rect_z(id: u32, z: f64, x: [f64; 2], y: [f64; 2], texture: Texture) -> Quad {
        Quad {
            id,
            origin: DVec3::new(x[0], y[0], z),
            u: DVec3::new(x[1] - x[0], 0.0, 0.0),
            v: DVec3::new(0.0, y[1] - y[0], 0.0),
            material: MaterialClass::Diffuse,
            texture,
        }
    }

    /// Ray parameter of the hit along `dir` from `from`, if any.
    fn hit(&self, from: DVec3, dir: DVec3) -> Option<f64> {
        let n = self.u.cross(self.v);
        let denom = n.dot(dir);
        if denom.abs() < 1e-300 {
            return None;
        }
        let t = n.dot(self.origin - from) / denom;
        if t.is_nan() || t <= 0.0 {
            return None;
        }
        let w = from + t * dir - self.origin;
        let nn = n.length_squared();
        let s = w.cross(self.v).dot(n) / nn;
        let r = self.u.cross(w).dot(n) / nn;
        ((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&r)).then_some(t)
    }
}

/// Constant radiance.
pub fn constant(rgb: [f32; 3]) -> Texture {
    Arc::new(move |_| rgb)
}

/// A set of quads with a background radiance.
#[derive(Clone)]
pub struct SyntheticScene {
    pub quads: Vec<Quad>,
    pub background: [f32; 3],
}

impl SyntheticScene {
    /// The nearest hit along `dir` (with unit component along the viewing axis, so the ray
    /// parameter is the view depth): (view depth, quad index).
    pub fn trace(&self, from: DVec3, dir: DVec3) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for (k, q) in self.quads.iter().enumerate() {
            if let Some(t) = q.hit(from, dir)
                && best.is_none_or(|(bt, _)| t < bt)
            {
                best = Some((t, k));
            }
        }
        best
    }

    fn radiance(&self, from: DVec3, dir: DVec3) -> [f32; 3] {
        match self.trace(from, dir) {
            Some((t, k)) => (self.quads[k].texture)(from + t * dir),
            None => self.background,
        }
    }

    /// Render a frame: depth, id and material from the pixel-centre ray; radiance averaged over
    /// an `spp_side`² grid in the pixel (1: the centre only).
    pub fn render(&self, camera: &Camera, spp_side: u32) -> Frame {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let spp = spp_side.max(1);
        let mut frame = Frame::new(*camera);
        let px: Vec<(f32, u32, MaterialClass, [f32; 3])> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let dir = camera.ray_through(x + 0.5, y + 0.5);
                let (depth, id, class) = match self.trace(camera.position, dir) {
                    Some((t, k)) => (t as f32, self.quads[k].id, self.quads[k].material),
                    None => (f32::INFINITY, BACKGROUND_ID, MaterialClass::Diffuse),
                };
                let rgb = if spp == 1 {
                    self.radiance(camera.position, dir)
                } else {
                    let mut acc = [0.0f64; 3];
                    for sy in 0..spp {
                        for sx in 0..spp {
                            let ox = (sx as f64 + 0.5) / spp as f64;
                            let oy = (sy as f64 + 0.5) / spp as f64;
                            let c =
                                self.radiance(camera.position, camera.ray_through(x + ox, y + oy));
                            for k in 0..3 {
                                acc[k] += c[k] as f64;
                            }
                        }
                    }
                    let n = (spp * spp) as f64;
                    [
                        (acc[0] / n) as f32,
                        (acc[1] / n) as f32,
                        (acc[2] / n) as f32,
                    ]
                };
                (depth, id, class, rgb)
            })
            .collect();
        for (i, (d, id, class, rgb)) in px.into_iter().enumerate() {
            frame.depth[i] = d;
            frame.object_id[i] = id;
            frame.material_class[i] = class;
            frame.radiance[i] = rgb;
        }
        frame
    }
}
