//! Ray casting for the photon tracer, behind a small trait.
//!
//! A private obvhs CWBVH adapter for now: the shared ray-tracer accel (worker/src/render) was not
//! on `main` when this module was written. Swapping it in means implementing [`RayCast`] for it.
//! Dynamic scenes rebuild the BVH per frame from the posed triangles (refit is a later
//! optimisation).

use std::time::Duration;

use glam::{Vec3, Vec3A};
use obvhs::BvhBuildParams;
use obvhs::cwbvh::CwBvh;
use obvhs::ray::{Ray, RayHit};
use obvhs::triangle::Triangle;

/// Closest hit on a source triangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Global source-triangle index (scene order).
    pub tri: u32,
    pub t: f32,
    /// Barycentric weights of the triangle's second and third vertex.
    pub b1: f32,
    pub b2: f32,
}

/// What the photon tracer needs from an acceleration structure.
pub trait RayCast: Send + Sync {
    /// Closest hit along `origin + t·dir`, t ∈ (0, tmax].
    fn closest(&self, origin: Vec3, dir: Vec3, tmax: f32) -> Option<Hit>;
}

/// CWBVH (obvhs, medium build) over world-space triangles in scene order.
pub struct CwbvhCaster {
    bvh: Option<CwBvh>,
    tris: Vec<Triangle>,
}

impl CwbvhCaster {
    pub fn build(tris: Vec<Triangle>) -> Self {
        let bvh = if tris.is_empty() {
            None
        } else {
            Some(obvhs::cwbvh::builder::build_cwbvh_from_tris(
                &tris,
                BvhBuildParams::medium_build(),
                &mut Duration::default(),
            ))
        };
        CwbvhCaster { bvh, tris }
    }
}

/// Möller–Trumbore returning (t, b1, b2); the same arithmetic as the BVH's hit test is not needed,
/// only consistent barycentrics for the triangle already chosen.
fn barycentrics(tri: &Triangle, origin: Vec3A, dir: Vec3A) -> (f32, f32) {
    let e1 = tri.v1 - tri.v0;
    let e2 = tri.v2 - tri.v0;
    let p = dir.cross(e2);
    let det = e1.dot(p);
    if det == 0.0 || !det.is_finite() {
        return (0.0, 0.0);
    }
    let inv = 1.0 / det;
    let s = origin - tri.v0;
    let b1 = s.dot(p) * inv;
    let q = s.cross(e1);
    let b2 = dir.dot(q) * inv;
    (b1, b2)
}

impl RayCast for CwbvhCaster {
    fn closest(&self, origin: Vec3, dir: Vec3, tmax: f32) -> Option<Hit> {
        let bvh = self.bvh.as_ref()?;
        let o = Vec3A::from(origin);
        let d = Vec3A::from(dir);
        let ray = Ray::new(o, d, 0.0, tmax);
        let mut hit = RayHit::none();
        let tris = &self.tris;
        let idx = &bvh.primitive_indices;
        if bvh.ray_traverse(ray, &mut hit, |r, id| tris[idx[id] as usize].intersect(r)) {
            let tri = idx[hit.primitive_id as usize];
            let (b1, b2) = barycentrics(&tris[tri as usize], o, d);
            Some(Hit {
                tri,
                t: hit.t,
                b1,
                b2,
            })
        } else {
            None
        }
    }
}
