//! The surface interaction at a ray hit: exact position from barycentrics, geometric and shading
//! normals facing the incoming ray, texture coordinates, and which source triangle was hit (the
//! photon tracer's point location needs mesh, triangle and barycentrics).

use glam::{Vec2, Vec3, Vec4};
use glimpse_common::scene::Scene;

use super::accel::{TriangleSource, triangle_positions};

/// Everything shading needs to know about a hit point.
#[derive(Clone, Copy, Debug)]
pub struct SurfaceHit {
    /// World position, metres.
    pub position: Vec3,
    /// Unit face normal, flipped to the side the ray came from.
    pub geometric_normal: Vec3,
    /// Unit interpolated shading normal, in the same hemisphere as `geometric_normal`.
    pub shading_normal: Vec3,
    /// The ray hit the side the triangle's winding faces (counter-clockwise front).
    pub front_face: bool,
    /// Interpolated `TEXCOORD_0` (zero when the mesh has none).
    pub uv: Vec2,
    /// Interpolated `TEXCOORD_1` (zero when the mesh has none).
    pub uv1: Vec2,
    /// Interpolated tangent (xyz, not normalised) and handedness (w), for meshes with
    /// tangents (normal-mapped materials).
    pub tangent: Option<Vec4>,
    /// Index into `scene.meshes`.
    pub mesh: u32,
    /// Index into that mesh's `indices`.
    pub triangle: u32,
    /// Barycentric weights of the triangle's vertices 1 and 2 (vertex 0 has 1 − b1 − b2).
    pub barycentric: Vec2,
    /// Item-buffer id of the object.
    pub object_id: u32,
    /// Index into `scene.materials` (already range-checked).
    pub material: u32,
    /// Distance along the (unit) ray direction.
    pub t: f32,
}

impl SurfaceHit {
    /// Build the interaction for a hit of the unit-direction ray (`origin`, `dir`) at `t` on
    /// `source`. `material` is the mesh's range-checked material index.
    pub(crate) fn new(
        scene: &Scene,
        source: TriangleSource,
        material: u32,
        origin: Vec3,
        dir: Vec3,
        t: f32,
    ) -> SurfaceHit {
        let mesh = &scene.meshes[source.mesh as usize];
        let idx = mesh.indices[source.triangle as usize];
        // The accel only holds triangles whose indices are in range.
        let p = triangle_positions(&mesh.positions, &idx).unwrap_or([Vec3::ZERO; 3]);
        let e1 = p[1] - p[0];
        let e2 = p[2] - p[0];
        // Möller–Trumbore barycentrics on the source triangle.
        let pvec = dir.cross(e2);
        let det = e1.dot(pvec);
        let (mut b1, mut b2) = if det != 0.0 && det.is_finite() {
            let inv = 1.0 / det;
            let tvec = origin - p[0];
            let qvec = tvec.cross(e1);
            (tvec.dot(pvec) * inv, dir.dot(qvec) * inv)
        } else {
            (1.0 / 3.0, 1.0 / 3.0)
        };
        if !(b1.is_finite() && b2.is_finite()) {
            b1 = 1.0 / 3.0;
            b2 = 1.0 / 3.0;
        }
        b1 = b1.clamp(0.0, 1.0);
        b2 = b2.clamp(0.0, 1.0);
        let s = b1 + b2;
        if s > 1.0 {
            b1 /= s;
            b2 /= s;
        }
        let b0 = 1.0 - b1 - b2;
        let position = p[0] + e1 * b1 + e2 * b2;

        let face = e1.cross(e2).normalize_or(Vec3::Z);
        let front_face = dir.dot(face) < 0.0;
        let geometric_normal = if front_face { face } else { -face };

        let mut shading_normal = geometric_normal;
        if let Some(normals) = &mesh.normals
            && let (Some(n0), Some(n1), Some(n2)) = (
                normals.get(idx[0] as usize),
                normals.get(idx[1] as usize),
                normals.get(idx[2] as usize),
            )
        {
            let n = (*n0 * b0 + *n1 * b1 + *n2 * b2).normalize_or_zero();
            if n.is_finite() && n != Vec3::ZERO {
                let n = if front_face { n } else { -n };
                if n.dot(geometric_normal) > 0.0 {
                    shading_normal = n;
                }
            }
        }

        let interpolate = |set: &Option<Vec<Vec2>>| -> Vec2 {
            if let Some(uvs) = set
                && let (Some(t0), Some(t1), Some(t2)) = (
                    uvs.get(idx[0] as usize),
                    uvs.get(idx[1] as usize),
                    uvs.get(idx[2] as usize),
                )
            {
                let v = *t0 * b0 + *t1 * b1 + *t2 * b2;
                if v.is_finite() {
                    return v;
                }
            }
            Vec2::ZERO
        };
        let uv = interpolate(&mesh.uvs);
        let uv1 = interpolate(&mesh.uvs1);
        let tangent = mesh.tangents.as_ref().and_then(|ts| {
            let (t0, t1, t2) = (
                ts.get(idx[0] as usize)?,
                ts.get(idx[1] as usize)?,
                ts.get(idx[2] as usize)?,
            );
            let t = (t0.truncate() * b0 + t1.truncate() * b1 + t2.truncate() * b2)
                .extend(if t0.w < 0.0 { -1.0 } else { 1.0 });
            t.is_finite().then_some(t)
        });

        SurfaceHit {
            position,
            geometric_normal,
            shading_normal,
            front_face,
            uv,
            uv1,
            tangent,
            mesh: source.mesh,
            triangle: source.triangle,
            barycentric: Vec2::new(b1, b2),
            object_id: mesh.object_id,
            material,
            t,
        }
    }
}
