//! Ray casting for the photon tracer: a small trait over the shared render accel
//! (`crate::render::accel`, obvhs CWBVH or BVH2 with robust shared-edge hits and
//! deterministic tie-breaks), reporting hits as global source-triangle index + barycentrics.
//!
//! Dynamic scenes rebuild the BVH per frame from the posed triangles (refit is a later
//! optimisation).

use glam::{DVec3, Vec3};
use glimpse_common::scene::Scene;

use crate::render::accel::{Accel, Bvh2Accel, CwBvhAccel, SceneTriangles, make_ray};

/// Closest hit on a source triangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Hit {
    /// Global source-triangle index (scene order).
    pub(crate) tri: u32,
    pub(crate) t: f32,
    /// Barycentric weights of the triangle's second and third vertex.
    pub(crate) b1: f32,
    pub(crate) b2: f32,
}

/// What the photon tracer needs from an acceleration structure.
pub(super) trait RayCast: Send + Sync {
    /// Closest hit along `origin + t·dir`, t ∈ [0, tmax].
    fn closest(&self, origin: Vec3, dir: Vec3, tmax: f32) -> Option<Hit>;
}

/// Which BVH layout the photon tracer builds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AccelChoice {
    #[default]
    CwBvh,
    Bvh2,
}

/// The render accel over a (posed) scene, with the scene-order triangle numbering of the
/// lighting mesh.
pub(super) struct SharedAccelCaster {
    accel: Option<Box<dyn Accel>>,
    mesh_first_tri: Vec<u32>,
    /// World positions per global source triangle (f64), for barycentrics.
    tri_verts: Vec<[DVec3; 3]>,
}

impl SharedAccelCaster {
    /// `tri_verts` are the scene's triangles in scene order (as the lighting mesh numbers them).
    pub(crate) fn build(scene: &Scene, tri_verts: Vec<[DVec3; 3]>, choice: AccelChoice) -> Self {
        let input = SceneTriangles::collect(scene);
        let accel: Option<Box<dyn Accel>> = if input.triangles.is_empty() {
            None
        } else {
            Some(match choice {
                AccelChoice::CwBvh => Box::new(CwBvhAccel::build(&input)),
                AccelChoice::Bvh2 => Box::new(Bvh2Accel::build(&input)),
            })
        };
        let mut mesh_first_tri = Vec::with_capacity(scene.meshes.len());
        let mut n = 0u32;
        for m in &scene.meshes {
            mesh_first_tri.push(n);
            n += m.indices.len() as u32;
        }
        SharedAccelCaster {
            accel,
            mesh_first_tri,
            tri_verts,
        }
    }
}

/// Barycentrics (b1, b2) of the point where the ray meets the plane of `p` (f64).
fn barycentrics(p: &[DVec3; 3], origin: DVec3, dir: DVec3) -> (f32, f32) {
    let e1 = p[1] - p[0];
    let e2 = p[2] - p[0];
    let q = dir.cross(e2);
    let det = e1.dot(q);
    if det == 0.0 || !det.is_finite() {
        return (0.0, 0.0);
    }
    let inv = 1.0 / det;
    let s = origin - p[0];
    let b1 = s.dot(q) * inv;
    let r = s.cross(e1);
    let b2 = dir.dot(r) * inv;
    (b1 as f32, b2 as f32)
}

impl RayCast for SharedAccelCaster {
    fn closest(&self, origin: Vec3, dir: Vec3, tmax: f32) -> Option<Hit> {
        let accel = self.accel.as_ref()?;
        let hit = accel.closest_hit(&make_ray(origin, dir, 0.0, tmax))?;
        let src = accel.source(hit.prim);
        let tri = self.mesh_first_tri[src.mesh as usize] + src.triangle;
        let (b1, b2) = barycentrics(
            &self.tri_verts[tri as usize],
            origin.as_dvec3(),
            dir.as_dvec3(),
        );
        Some(Hit {
            tri,
            t: hit.t,
            b1,
            b2,
        })
    }
}
