//! Per-vertex tangents for normal mapping, generated with MikkTSpace (the algorithm glTF
//! prescribes when a file has no `TANGENT`, and the one Blender and the Khronos sample viewer
//! use), through `bevy_mikktspace` (Bevy's safe Rust port, byte-identical to the reference C
//! implementation).
//!
//! Texture coordinates are handed over with v flipped (glTF's v grows downwards, MikkTSpace's
//! upwards), so that the bitangent `w · normal × tangent` points towards the top of the image:
//! the +Y (green) direction of a glTF normal map.

use glam::{Vec2, Vec3, Vec4};

struct Geometry<'a> {
    positions: &'a [Vec3],
    normals: Option<&'a [Vec3]>,
    uvs: &'a [Vec2],
    indices: &'a [[u32; 3]],
    tangents: Vec<Vec4>,
}

impl Geometry<'_> {
    fn vertex(&self, face: usize, vert: usize) -> usize {
        self.indices[face][vert] as usize
    }
}

impl bevy_mikktspace::Geometry for Geometry<'_> {
    fn num_faces(&self) -> usize {
        self.indices.len()
    }

    fn num_vertices_of_face(&self, _face: usize) -> usize {
        3
    }

    fn position(&self, face: usize, vert: usize) -> [f32; 3] {
        self.positions[self.vertex(face, vert)].to_array()
    }

    fn normal(&self, face: usize, vert: usize) -> [f32; 3] {
        match self.normals {
            Some(n) => n[self.vertex(face, vert)].to_array(),
            None => {
                let [a, b, c] = self.indices[face].map(|i| self.positions[i as usize]);
                (b - a).cross(c - a).normalize_or(Vec3::Z).to_array()
            }
        }
    }

    fn tex_coord(&self, face: usize, vert: usize) -> [f32; 2] {
        let uv = self.uvs[self.vertex(face, vert)];
        [uv.x, 1.0 - uv.y]
    }

    fn set_tangent(
        &mut self,
        tangent: Option<bevy_mikktspace::TangentSpace>,
        face: usize,
        vert: usize,
    ) {
        if let Some(t) = tangent {
            let i = self.vertex(face, vert);
            self.tangents[i] = Vec4::from_array(t.tangent_encoded());
        }
    }
}

/// Tangents (xyz unit, w = ±1) of a triangle mesh, or `None` when an index is out of range or
/// the attributes' lengths differ. Vertices MikkTSpace leaves without a tangent (no usable
/// triangle around them) get one perpendicular to their normal.
pub fn generate(
    positions: &[Vec3],
    normals: Option<&[Vec3]>,
    uvs: &[Vec2],
    indices: &[[u32; 3]],
) -> Option<Vec<Vec4>> {
    let n = positions.len();
    if uvs.len() != n || normals.is_some_and(|ns| ns.len() != n) {
        return None;
    }
    if indices.iter().flatten().any(|&i| i as usize >= n) {
        return None;
    }
    let mut geometry = Geometry {
        positions,
        normals,
        uvs,
        indices,
        tangents: vec![Vec4::ZERO; n],
    };
    bevy_mikktspace::generate_tangents(&mut geometry).ok()?;
    let tangents: Vec<Vec4> = geometry
        .tangents
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            let v = t.truncate().normalize_or_zero();
            if v != Vec3::ZERO && v.is_finite() {
                v.extend(if t.w < 0.0 { -1.0 } else { 1.0 })
            } else {
                let normal = normals.map_or(Vec3::Z, |ns| ns[i]);
                normal.any_orthonormal_vector().extend(1.0)
            }
        })
        .collect();
    Some(tangents)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit quad in the xy plane facing +z, u along +x and glTF v along −y (the image's top
    /// at y = 1): the tangent is +x and the bitangent w·n×t points up the image, +y.
    #[test]
    fn a_quad_gets_the_tangent_along_u_and_the_bitangent_up_the_image() {
        let positions = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        let uvs = [
            Vec2::new(0.0, 1.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 0.0),
        ];
        let normals = [Vec3::Z; 4];
        let indices = [[0, 1, 2], [0, 2, 3]];
        let t = generate(&positions, Some(&normals), &uvs, &indices).unwrap();
        for t in t {
            assert!((t.truncate() - Vec3::X).length() < 1e-5, "{t}");
            let bitangent = t.w * Vec3::Z.cross(t.truncate());
            assert!((bitangent - Vec3::Y).length() < 1e-5, "{bitangent}");
        }
    }

    /// Mirrored texture coordinates (u decreasing along +x) flip the handedness.
    #[test]
    fn mirrored_coordinates_flip_the_handedness() {
        let positions = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
        ];
        let uvs = [
            Vec2::new(1.0, 1.0),
            Vec2::new(0.0, 1.0),
            Vec2::new(0.0, 0.0),
        ];
        let t = generate(&positions, None, &uvs, &[[0, 1, 2]]).unwrap();
        assert!((t[0].truncate() + Vec3::X).length() < 1e-5, "{}", t[0]);
        let bitangent = t[0].w * Vec3::Z.cross(t[0].truncate());
        assert!((bitangent - Vec3::Y).length() < 1e-5, "{bitangent}");
        assert_eq!(t[0].w, -1.0);
    }
}
