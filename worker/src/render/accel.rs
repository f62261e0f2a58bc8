//! Ray–scene acceleration: an obvhs BVH over every triangle of the scene, built once and shared
//! (read-only) by all render threads.
//!
//! Two queries sit behind the [`Accel`] trait: the closest hit (camera and specular rays) and
//! occlusion (shadow rays, early exit through obvhs `ray_traverse_miss`). The triangles are copied
//! into BVH order once, so the traversal closures index them directly, and every slot remembers
//! its source `(mesh, triangle)`. Closest-hit ties (a ray through a shared edge) are broken by the
//! source order, not by the BVH layout, so results do not depend on how the builder split the
//! work between threads.

use std::time::{Duration, Instant};

use glam::{Vec3, Vec3A};
use glimpse_common::scene::Scene;
use obvhs::{
    BvhBuildParams,
    bvh2::Bvh2,
    cwbvh::CwBvh,
    ray::{Ray, RayHit},
    rt_triangle::RtTriangle,
    triangle::Triangle,
};

/// Where a BVH triangle came from: `scene.meshes[mesh].indices[triangle]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TriangleSource {
    pub mesh: u32,
    pub triangle: u32,
}

/// A closest hit: the BVH slot of the triangle and the ray parameter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub prim: u32,
    pub t: f32,
}

/// The two queries a renderer needs.
pub trait Accel: Send + Sync {
    /// The nearest triangle with `ray.tmin ≤ t ≤ ray.tmax`.
    fn closest_hit(&self, ray: &Ray) -> Option<Hit>;
    /// Is anything hit with `ray.tmin ≤ t < ray.tmax`?
    fn occluded(&self, ray: &Ray) -> bool;
    /// The source of BVH slot `prim`.
    fn source(&self, prim: u32) -> TriangleSource;
    fn triangle_count(&self) -> usize;
}

/// Which BVH layout to build.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AccelKind {
    /// 8-wide compressed BVH (obvhs CWBVH, SIMD traversal): the default.
    #[default]
    CwBvh,
    /// Binary BVH.
    Bvh2,
}

/// The scene's usable triangles in scene order, with non-finite and zero-area ones dropped.
pub struct SceneTriangles {
    pub triangles: Vec<Triangle>,
    pub sources: Vec<TriangleSource>,
}

impl SceneTriangles {
    pub fn collect(scene: &Scene) -> SceneTriangles {
        let mut triangles = Vec::with_capacity(scene.triangle_count());
        let mut sources = Vec::with_capacity(scene.triangle_count());
        for (mi, mesh) in scene.meshes.iter().enumerate() {
            for (ti, idx) in mesh.indices.iter().enumerate() {
                let Some(p) = triangle_positions(&mesh.positions, idx) else {
                    continue;
                };
                if !is_usable_triangle(p) {
                    continue;
                }
                triangles.push(Triangle {
                    v0: p[0].into(),
                    v1: p[1].into(),
                    v2: p[2].into(),
                });
                sources.push(TriangleSource {
                    mesh: mi as u32,
                    triangle: ti as u32,
                });
            }
        }
        SceneTriangles { triangles, sources }
    }
}

/// The three positions of an index triple, `None` if an index is out of range.
pub fn triangle_positions(positions: &[Vec3], idx: &[u32; 3]) -> Option<[Vec3; 3]> {
    Some([
        *positions.get(idx[0] as usize)?,
        *positions.get(idx[1] as usize)?,
        *positions.get(idx[2] as usize)?,
    ])
}

/// Finite vertices and a non-degenerate (normalisable) face normal.
pub fn is_usable_triangle(p: [Vec3; 3]) -> bool {
    if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
        return false;
    }
    let n = (p[1] - p[0]).cross(p[2] - p[0]);
    let len2 = n.length_squared();
    len2.is_finite() && len2 > 0.0 && n.normalize_or_zero() != Vec3::ZERO
}

/// A BVH with its triangles in BVH order.
pub struct BvhAccel<B> {
    bvh: B,
    tris: Vec<RtTriangle>,
    sources: Vec<TriangleSource>,
    /// Scene-order index of each slot: the closest-hit tie-break.
    order: Vec<u32>,
    /// Wall time of the BVH build (excluding triangle collection).
    pub build_time: Duration,
}

pub type CwBvhAccel = BvhAccel<CwBvh>;
pub type Bvh2Accel = BvhAccel<Bvh2>;

fn reorder(
    input: &SceneTriangles,
    primitive_indices: &[u32],
) -> (Vec<RtTriangle>, Vec<TriangleSource>, Vec<u32>) {
    let tris = primitive_indices
        .iter()
        .map(|&i| RtTriangle::from(&input.triangles[i as usize]))
        .collect();
    let sources = primitive_indices
        .iter()
        .map(|&i| input.sources[i as usize])
        .collect();
    (tris, sources, primitive_indices.to_vec())
}

impl CwBvhAccel {
    /// Build a CWBVH (obvhs "medium" preset). `input` must not be empty.
    pub fn build(input: &SceneTriangles) -> CwBvhAccel {
        let start = Instant::now();
        let bvh = obvhs::cwbvh::builder::build_cwbvh_from_tris(
            &input.triangles,
            BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let build_time = start.elapsed();
        let (tris, sources, order) = reorder(input, &bvh.primitive_indices);
        BvhAccel {
            bvh,
            tris,
            sources,
            order,
            build_time,
        }
    }

    /// The BVH itself, for benchmarks against bare obvhs traversal.
    pub fn bvh(&self) -> &CwBvh {
        &self.bvh
    }
}

impl Bvh2Accel {
    /// Build a binary BVH (obvhs "medium" preset). `input` must not be empty.
    pub fn build(input: &SceneTriangles) -> Bvh2Accel {
        let start = Instant::now();
        let bvh = obvhs::bvh2::builder::build_bvh2_from_tris(
            &input.triangles,
            BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let build_time = start.elapsed();
        let (tris, sources, order) = reorder(input, &bvh.primitive_indices);
        BvhAccel {
            bvh,
            tris,
            sources,
            order,
            build_time,
        }
    }

    pub fn bvh(&self) -> &Bvh2 {
        &self.bvh
    }
}

/// Barycentric slack: triangles are widened by this fraction so that a ray exactly through a
/// shared edge (common in procedural scenes: pixel centres on a quad's diagonal) hits at least
/// one of the two triangles. obvhs's own test rejects −0.0 weights and can miss both.
const BARY_SLACK: f32 = 1e-6;

/// Möller–Trumbore on obvhs's precomputed layout, with inclusive, slightly widened edges.
/// Returns `t`, or ∞ for a miss.
#[inline(always)]
pub fn intersect_triangle(tri: &RtTriangle, ray: &Ray) -> f32 {
    let c = tri.v0 - ray.origin;
    let r = ray.direction.cross(c);
    let det = tri.ng.dot(ray.direction);
    let inv_det = 1.0 / det;
    let u = r.dot(tri.e2) * inv_det;
    let v = r.dot(tri.e1) * inv_det;
    let w = 1.0 - u - v;
    if det != 0.0 && u >= -BARY_SLACK && v >= -BARY_SLACK && w >= -BARY_SLACK {
        let t = tri.ng.dot(c) * inv_det;
        if t >= ray.tmin && t <= ray.tmax {
            return t;
        }
    }
    f32::INFINITY
}

/// Closest hit over a BVH's `ray_traverse`: keeps the nearest hit, ties to the earlier
/// scene-order triangle.
macro_rules! closest_hit_impl {
    ($self:ident, $ray:ident) => {{
        let tris = &$self.tris;
        let order = &$self.order;
        let mut best_t = f32::INFINITY;
        let mut best_prim = u32::MAX;
        let mut hit = RayHit::none();
        $self
            .bvh
            .ray_traverse(*$ray, &mut hit, |r: &Ray, id: usize| {
                let t = intersect_triangle(&tris[id], r);
                if t < best_t {
                    best_t = t;
                    best_prim = id as u32;
                } else if t == best_t && t < f32::INFINITY && order[id] < order[best_prim as usize]
                {
                    best_prim = id as u32;
                } else {
                    return t;
                }
                // Shrink the traversal ray only to just past `t`, so that nodes and triangles at
                // exactly `t` are still visited and the tie-break above sees them.
                t.next_up()
            });
        (best_prim != u32::MAX).then_some(Hit {
            prim: best_prim,
            t: best_t,
        })
    }};
}

impl Accel for CwBvhAccel {
    #[inline]
    fn closest_hit(&self, ray: &Ray) -> Option<Hit> {
        closest_hit_impl!(self, ray)
    }

    #[inline]
    fn occluded(&self, ray: &Ray) -> bool {
        let tris = &self.tris;
        !self
            .bvh
            .ray_traverse_miss(*ray, |r, id| intersect_triangle(&tris[id], r))
    }

    fn source(&self, prim: u32) -> TriangleSource {
        self.sources[prim as usize]
    }

    fn triangle_count(&self) -> usize {
        self.tris.len()
    }
}

impl Accel for Bvh2Accel {
    #[inline]
    fn closest_hit(&self, ray: &Ray) -> Option<Hit> {
        closest_hit_impl!(self, ray)
    }

    #[inline]
    fn occluded(&self, ray: &Ray) -> bool {
        let tris = &self.tris;
        !self
            .bvh
            .ray_traverse_miss(*ray, |r, id| intersect_triangle(&tris[id], r))
    }

    fn source(&self, prim: u32) -> TriangleSource {
        self.sources[prim as usize]
    }

    fn triangle_count(&self) -> usize {
        self.tris.len()
    }
}

/// A ray from `origin` along `direction` over `[tmin, tmax]`, with a safe inverse direction
/// (obvhs needs finite components).
#[inline]
pub fn make_ray(origin: Vec3, direction: Vec3, tmin: f32, tmax: f32) -> Ray {
    Ray::new(Vec3A::from(origin), Vec3A::from(direction), tmin, tmax)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glimpse_common::scene::Mesh;

    fn quad_scene() -> Scene {
        // Two triangles sharing the diagonal, in z = 0, plus a far one at z = -5.
        let mesh = Mesh {
            object_id: 1,
            name: "quad".into(),
            material: 0,
            positions: vec![
                Vec3::new(-1.0, -1.0, 0.0),
                Vec3::new(1.0, -1.0, 0.0),
                Vec3::new(1.0, 1.0, 0.0),
                Vec3::new(-1.0, 1.0, 0.0),
                Vec3::new(-9.0, -9.0, -5.0),
                Vec3::new(9.0, -9.0, -5.0),
                Vec3::new(0.0, 9.0, -5.0),
                // A degenerate triangle (collinear) and a NaN one: both must be dropped.
                Vec3::new(f32::NAN, 0.0, 0.0),
            ],
            normals: None,
            uvs: None,
            // The last one duplicates triangle 0 exactly: a closest-hit tie.
            indices: vec![
                [0, 1, 2],
                [0, 2, 3],
                [4, 5, 6],
                [0, 1, 1],
                [7, 0, 1],
                [0, 1, 99],
                [0, 1, 2],
            ],
        };
        Scene {
            meshes: vec![mesh],
            materials: vec![Default::default()],
            ..Default::default()
        }
    }

    #[test]
    fn degenerate_triangles_are_dropped() {
        let tris = SceneTriangles::collect(&quad_scene());
        assert_eq!(
            tris.sources.iter().map(|s| s.triangle).collect::<Vec<_>>(),
            vec![0, 1, 2, 6]
        );
    }

    fn check_queries(accel: &dyn Accel) {
        let down = |x: f32, y: f32| make_ray(Vec3::new(x, y, 3.0), Vec3::NEG_Z, 0.0, f32::INFINITY);
        let hit = accel.closest_hit(&down(0.5, -0.5)).unwrap();
        assert!((hit.t - 3.0).abs() < 1e-6);
        assert_eq!(accel.source(hit.prim).triangle, 0);
        let hit = accel.closest_hit(&down(-0.5, 0.5)).unwrap();
        assert_eq!(accel.source(hit.prim).triangle, 1);
        // Triangle 6 duplicates triangle 0: the earlier one wins, whatever the layout.
        for (x, y) in [(0.9, -0.9), (0.2, -0.7), (0.6, 0.1)] {
            let hit = accel.closest_hit(&down(x, y)).unwrap();
            assert_eq!(accel.source(hit.prim).triangle, 0);
        }
        // Outside the quad: the far triangle.
        let hit = accel.closest_hit(&down(3.0, 0.0)).unwrap();
        assert_eq!(accel.source(hit.prim).triangle, 2);
        assert!((hit.t - 8.0).abs() < 1e-5);
        assert!(accel.closest_hit(&down(50.0, 0.0)).is_none());
        // Occlusion honours tmax.
        let short = make_ray(Vec3::new(0.5, 0.0, 3.0), Vec3::NEG_Z, 0.0, 2.9);
        assert!(!accel.occluded(&short));
        let long = make_ray(Vec3::new(0.5, 0.0, 3.0), Vec3::NEG_Z, 0.0, 3.1);
        assert!(accel.occluded(&long));
    }

    #[test]
    fn cwbvh_and_bvh2_answer_the_same() {
        let tris = SceneTriangles::collect(&quad_scene());
        check_queries(&CwBvhAccel::build(&tris));
        check_queries(&Bvh2Accel::build(&tris));
    }
}
