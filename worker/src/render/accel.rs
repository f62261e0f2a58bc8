//! Ray–scene acceleration: an obvhs BVH over every triangle of the scene, built once and shared
//! (read-only) by all render threads.
//!
//! Two queries sit behind the [`Accel`] trait: the closest hit (camera and specular rays) and
//! occlusion (shadow rays, early exit through obvhs `ray_traverse_miss`). The triangles are copied
//! into BVH order once, so the traversal closures index them directly, and every slot remembers
//! its source `(mesh, triangle)`. Closest-hit ties (a ray through a shared edge) are broken by the
//! source order, not by the BVH layout, so results do not depend on how the builder split the
//! work between threads.
//!
//! Triangles of `MASK` and `BLEND` materials (glTF alpha modes) pass an any-hit test in both
//! queries, so primary, secondary and shadow rays all see through their uncovered parts
//! ([`AlphaTest`]). Scenes without them skip the test.

use std::time::Duration;

use glam::{Vec2, Vec3, Vec3A};
use glimpse_common::scene::{AlphaMode, Scene, TextureRef, TextureWrap};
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
pub(crate) struct TriangleSource {
    pub(crate) mesh: u32,
    pub(crate) triangle: u32,
}

/// A closest hit: the BVH slot of the triangle and the ray parameter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Hit {
    pub(crate) prim: u32,
    pub(crate) t: f32,
}

/// The two queries a renderer needs.
pub(crate) trait Accel: Send + Sync {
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
pub(crate) struct SceneTriangles {
    pub(crate) triangles: Vec<Triangle>,
    pub(crate) sources: Vec<TriangleSource>,
    /// The coverage test of alpha-tested triangles, `None` when the scene has none.
    pub(crate) alpha: Option<AlphaTest>,
}

/// Coverage of one alpha-tested triangle.
#[derive(Clone, Copy, Debug)]
struct CoveredTriangle {
    p0: Vec3,
    e1: Vec3,
    e2: Vec3,
    /// Texture coordinates of the corners in the coverage texture's set.
    uv: [Vec2; 3],
    /// The base-colour texture, when it has an alpha channel.
    texture: Option<TextureRef>,
    /// The material's coverage factor.
    alpha: f32,
    mode: AlphaMode,
}

/// One texture's alpha channel, full size.
#[derive(Clone, Debug)]
struct AlphaMap {
    width: usize,
    height: usize,
    alpha: Vec<f32>,
}

impl AlphaMap {
    /// Bilinear lookup under the sampler's wrap modes (the texture's level 0: a cut-out's
    /// edge stays sharp however far away it is).
    fn bilinear(&self, tref: &TextureRef, uv: Vec2) -> f32 {
        let m = tref.uv_transform;
        let u = m[0][0] * uv.x + m[0][1] * uv.y + m[0][2];
        let v = m[1][0] * uv.x + m[1][1] * uv.y + m[1][2];
        if !(u.is_finite() && v.is_finite()) {
            return 1.0;
        }
        let (w, h) = (self.width as i64, self.height as i64);
        let x = u * w as f32 - 0.5;
        let y = v * h as f32 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let wrap = |i: i64, n: i64, mode: TextureWrap| -> usize {
            match mode {
                TextureWrap::Repeat => i.rem_euclid(n) as usize,
                TextureWrap::ClampToEdge => i.clamp(0, n - 1) as usize,
                TextureWrap::MirroredRepeat => {
                    let p = i.rem_euclid(2 * n);
                    (if p < n { p } else { 2 * n - 1 - p }) as usize
                }
            }
        };
        let at = |xi: i64, yi: i64| {
            self.alpha[wrap(yi, h, tref.wrap[1]) * self.width + wrap(xi, w, tref.wrap[0])]
        };
        let (xi, yi) = (x0 as i64, y0 as i64);
        let (x1, y1) = (xi.saturating_add(1), yi.saturating_add(1));
        let top = at(xi, yi) + (at(x1, yi) - at(xi, yi)) * fx;
        let bottom = at(xi, y1) + (at(x1, y1) - at(xi, y1)) * fx;
        top + (bottom - top) * fy
    }
}

/// The any-hit test of `MASK` and `BLEND` triangles. Coverage at a hit is the material's
/// factor times the base-colour texture's alpha there. `MASK`: the surface is there where
/// coverage ≥ `cutoff`. `BLEND`: a ray stops with probability = coverage (stochastic
/// transparency), decided by a hash of the ray and the triangle, so the same ray always
/// gets the same answer and frames stay bit-identical across runs and workers.
#[derive(Clone, Debug)]
pub(crate) struct AlphaTest {
    /// Per triangle (scene order as collected, BVH order once built): index into `covered`,
    /// or `u32::MAX` for an opaque triangle.
    slot: Vec<u32>,
    covered: Vec<CoveredTriangle>,
    /// Per scene texture: its alpha channel, if it has one.
    maps: Vec<Option<AlphaMap>>,
}

impl AlphaTest {
    /// Does the ray `ray` hitting triangle slot `id` at `t` stop there?
    #[inline]
    fn stops(&self, id: usize, ray: &Ray, t: f32) -> bool {
        let Some(tri) = self.covered.get(self.slot[id] as usize) else {
            return true;
        };
        let mut coverage = tri.alpha;
        if let Some(tref) = tri.texture
            && let Some(Some(map)) = self.maps.get(tref.texture as usize)
        {
            let p = Vec3::from(ray.origin) + Vec3::from(ray.direction) * t;
            let (b1, b2) = barycentrics(tri.p0, tri.e1, tri.e2, p);
            let uv = tri.uv[0] + (tri.uv[1] - tri.uv[0]) * b1 + (tri.uv[2] - tri.uv[0]) * b2;
            coverage *= map.bilinear(&tref, uv);
        }
        match tri.mode {
            AlphaMode::Opaque => true,
            AlphaMode::Mask { cutoff } => coverage >= cutoff,
            AlphaMode::Blend => ray_hash(ray, self.slot[id]) < coverage,
        }
    }

    fn reorder(&self, order: &[u32]) -> AlphaTest {
        AlphaTest {
            slot: order.iter().map(|&i| self.slot[i as usize]).collect(),
            covered: self.covered.clone(),
            maps: self.maps.clone(),
        }
    }
}

/// Barycentric weights of vertices 1 and 2 of the triangle (p0, p0 + e1, p0 + e2) at its
/// point `p` (least squares, so a point slightly off the plane is projected).
#[inline]
fn barycentrics(p0: Vec3, e1: Vec3, e2: Vec3, p: Vec3) -> (f32, f32) {
    let d = p - p0;
    let (d11, d12, d22) = (e1.dot(e1), e1.dot(e2), e2.dot(e2));
    let (d1, d2) = (d.dot(e1), d.dot(e2));
    let det = d11 * d22 - d12 * d12;
    if det.abs().is_nan() || det.abs() <= 0.0 {
        return (1.0 / 3.0, 1.0 / 3.0);
    }
    ((d22 * d1 - d12 * d2) / det, (d11 * d2 - d12 * d1) / det)
}

/// A uniform number in [0, 1) from the ray's exact bits and a triangle number (SplitMix64
/// finaliser over the mixed words).
#[inline]
fn ray_hash(ray: &Ray, triangle: u32) -> f32 {
    let o = Vec3::from(ray.origin);
    let d = Vec3::from(ray.direction);
    let mut h = 0x9e37_79b9_7f4a_7c15u64 ^ triangle as u64;
    for v in [o.x, o.y, o.z, d.x, d.y, d.z] {
        h = (h ^ v.to_bits() as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h ^= h >> 31;
    }
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^= h >> 31;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

impl SceneTriangles {
    pub(crate) fn collect(scene: &Scene) -> SceneTriangles {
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
        let alpha = AlphaTest::collect(scene, &sources);
        SceneTriangles {
            triangles,
            sources,
            alpha,
        }
    }
}

impl AlphaTest {
    /// The test for the triangles `sources` (scene order) of `scene`; `None` when no material
    /// of theirs is `MASK` or `BLEND`.
    fn collect(scene: &Scene, sources: &[TriangleSource]) -> Option<AlphaTest> {
        let tested = |m: &glimpse_common::scene::Material| m.alpha_mode != AlphaMode::Opaque;
        if !scene.materials.iter().any(tested) {
            return None;
        }
        let maps: Vec<Option<AlphaMap>> = scene
            .textures
            .iter()
            .map(|t| {
                let n = t.width as usize * t.height as usize;
                (n > 0 && t.alpha.len() == n).then(|| AlphaMap {
                    width: t.width as usize,
                    height: t.height as usize,
                    alpha: t
                        .alpha
                        .iter()
                        .map(|a| {
                            if a.is_finite() {
                                a.clamp(0.0, 1.0)
                            } else {
                                1.0
                            }
                        })
                        .collect(),
                })
            })
            .collect();
        let mut slot = Vec::with_capacity(sources.len());
        let mut covered = Vec::new();
        for src in sources {
            let mesh = &scene.meshes[src.mesh as usize];
            let material = scene.materials.get(mesh.material as usize);
            let Some(m) = material.filter(|m| tested(m)) else {
                slot.push(u32::MAX);
                continue;
            };
            let idx = mesh.indices[src.triangle as usize];
            let Some(p) = triangle_positions(&mesh.positions, &idx) else {
                slot.push(u32::MAX);
                continue;
            };
            let texture = m.base_color_texture.filter(|t| {
                maps.get(t.texture as usize).is_some_and(Option::is_some)
                    && t.uv_transform.iter().flatten().all(|v| v.is_finite())
            });
            let set = match texture {
                Some(t) if t.tex_coord == 1 => mesh.uvs1.as_ref(),
                _ => mesh.uvs.as_ref(),
            };
            let corner = |k: usize| {
                set.and_then(|uvs| uvs.get(idx[k] as usize).copied())
                    .filter(|uv| uv.is_finite())
            };
            let uv = match (corner(0), corner(1), corner(2)) {
                (Some(a), Some(b), Some(c)) => [a, b, c],
                _ => [Vec2::ZERO; 3],
            };
            slot.push(covered.len() as u32);
            covered.push(CoveredTriangle {
                p0: p[0],
                e1: p[1] - p[0],
                e2: p[2] - p[0],
                uv,
                texture,
                alpha: if m.alpha.is_finite() {
                    m.alpha.clamp(0.0, 1.0)
                } else {
                    1.0
                },
                mode: match m.alpha_mode {
                    AlphaMode::Mask { cutoff } if !cutoff.is_finite() => {
                        AlphaMode::Mask { cutoff: 0.5 }
                    }
                    mode => mode,
                },
            });
        }
        Some(AlphaTest {
            slot,
            covered,
            maps,
        })
    }
}

/// The three positions of an index triple, `None` if an index is out of range.
pub(super) fn triangle_positions(positions: &[Vec3], idx: &[u32; 3]) -> Option<[Vec3; 3]> {
    Some([
        *positions.get(idx[0] as usize)?,
        *positions.get(idx[1] as usize)?,
        *positions.get(idx[2] as usize)?,
    ])
}

/// Finite vertices and a non-degenerate (normalisable) face normal.
pub(super) fn is_usable_triangle(p: [Vec3; 3]) -> bool {
    if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
        return false;
    }
    let n = (p[1] - p[0]).cross(p[2] - p[0]);
    let len2 = n.length_squared();
    len2.is_finite() && len2 > 0.0 && n.normalize_or_zero() != Vec3::ZERO
}

/// A BVH with its triangles in BVH order.
pub(crate) struct BvhAccel<B> {
    bvh: B,
    tris: Vec<RtTriangle>,
    sources: Vec<TriangleSource>,
    /// Scene-order index of each slot: the closest-hit tie-break.
    order: Vec<u32>,
    /// The any-hit test of alpha-tested slots.
    alpha: Option<AlphaTest>,
}

pub(crate) type CwBvhAccel = BvhAccel<CwBvh>;
pub(crate) type Bvh2Accel = BvhAccel<Bvh2>;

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
    pub(crate) fn build(input: &SceneTriangles) -> CwBvhAccel {
        let bvh = obvhs::cwbvh::builder::build_cwbvh_from_tris(
            &input.triangles,
            BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let (tris, sources, order) = reorder(input, &bvh.primitive_indices);
        BvhAccel {
            alpha: input.alpha.as_ref().map(|a| a.reorder(&order)),
            bvh,
            tris,
            sources,
            order,
        }
    }

    /// The BVH itself, for benchmarks against bare obvhs traversal.
    pub(super) fn bvh(&self) -> &CwBvh {
        &self.bvh
    }
}

impl Bvh2Accel {
    /// Build a binary BVH (obvhs "medium" preset). `input` must not be empty.
    pub(crate) fn build(input: &SceneTriangles) -> Bvh2Accel {
        let bvh = obvhs::bvh2::builder::build_bvh2_from_tris(
            &input.triangles,
            BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let (tris, sources, order) = reorder(input, &bvh.primitive_indices);
        BvhAccel {
            alpha: input.alpha.as_ref().map(|a| a.reorder(&order)),
            bvh,
            tris,
            sources,
            order,
        }
    }
}

/// Barycentric slack: triangles are widened by this fraction so that a ray exactly through a
/// shared edge (common in procedural scenes: pixel centres on a quad's diagonal) hits at least
/// one of the two triangles. obvhs's own test rejects −0.0 weights and can miss both.
const BARY_SLACK: f32 = 1e-6;

/// Möller–Trumbore on obvhs's precomputed layout, with inclusive, slightly widened edges.
/// Returns `t`, or ∞ for a miss.
#[inline(always)]
fn intersect_triangle(tri: &RtTriangle, ray: &Ray) -> f32 {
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
        let alpha = $self.alpha.as_ref();
        let mut best_t = f32::INFINITY;
        let mut best_prim = u32::MAX;
        let mut hit = RayHit::none();
        $self
            .bvh
            .ray_traverse(*$ray, &mut hit, |r: &Ray, id: usize| {
                let mut t = intersect_triangle(&tris[id], r);
                if let Some(alpha) = alpha
                    && t < f32::INFINITY
                    && !alpha.stops(id, r, t)
                {
                    t = f32::INFINITY;
                }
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
        let alpha = self.alpha.as_ref();
        !self.bvh.ray_traverse_miss(*ray, |r, id| {
            let t = intersect_triangle(&tris[id], r);
            match alpha {
                Some(a) if t < f32::INFINITY && !a.stops(id, r, t) => f32::INFINITY,
                _ => t,
            }
        })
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
        let alpha = self.alpha.as_ref();
        !self.bvh.ray_traverse_miss(*ray, |r, id| {
            let t = intersect_triangle(&tris[id], r);
            match alpha {
                Some(a) if t < f32::INFINITY && !a.stops(id, r, t) => f32::INFINITY,
                _ => t,
            }
        })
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
pub(crate) fn make_ray(origin: Vec3, direction: Vec3, tmin: f32, tmax: f32) -> Ray {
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
            tangents: None,
            uvs1: None,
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
