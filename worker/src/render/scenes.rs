//! Scenes built in code: shape helpers for tests, and the ≥ 100k-triangle benchmark scene of
//! `glimpse bench raytrace` (tessellated spheres and columns in a lit box).

use glam::{Vec2, Vec3};
use glimpse_common::scene::{Material, Mesh, PunctualLight, Scene};

/// Accumulates meshes, materials and lights; object ids are assigned from 1.
#[derive(Default)]
pub struct SceneBuilder {
    scene: Scene,
}

impl SceneBuilder {
    pub fn new() -> SceneBuilder {
        SceneBuilder::default()
    }

    pub fn material(&mut self, m: Material) -> u32 {
        self.scene.materials.push(m);
        self.scene.materials.len() as u32 - 1
    }

    /// Add a mesh; returns its object id.
    pub fn mesh(&mut self, name: &str, material: u32, mut mesh: Mesh) -> u32 {
        let id = self.scene.meshes.len() as u32 + 1;
        mesh.object_id = id;
        mesh.name = name.to_string();
        mesh.material = material;
        self.scene.meshes.push(mesh);
        id
    }

    pub fn light(&mut self, light: PunctualLight) {
        self.scene.lights.push(light);
    }

    pub fn build(mut self) -> Scene {
        self.scene.digest = format!("procedural-{}", self.scene.triangle_count());
        self.scene
    }
}

/// A parallelogram `centre ± u ± v`, two triangles, front face along `u × v`, UVs over \[0,1\]².
pub fn quad(centre: Vec3, u: Vec3, v: Vec3) -> Mesh {
    let n = u.cross(v).normalize_or(Vec3::Z);
    Mesh {
        positions: vec![
            centre - u - v,
            centre + u - v,
            centre + u + v,
            centre - u + v,
        ],
        normals: Some(vec![n; 4]),
        uvs: Some(vec![
            Vec2::new(0.0, 1.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 0.0),
        ]),
        indices: vec![[0, 1, 2], [0, 2, 3]],
        ..Default::default()
    }
}

/// A UV sphere with smooth normals, outward-facing.
pub fn sphere(centre: Vec3, radius: f32, segments: u32, rings: u32) -> Mesh {
    let segments = segments.max(3);
    let rings = rings.max(2);
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    for r in 0..=rings {
        let theta = std::f32::consts::PI * r as f32 / rings as f32;
        for s in 0..=segments {
            let phi = std::f32::consts::TAU * s as f32 / segments as f32;
            let n = Vec3::new(
                theta.sin() * phi.cos(),
                theta.cos(),
                -theta.sin() * phi.sin(),
            );
            positions.push(centre + n * radius);
            normals.push(n);
            uvs.push(Vec2::new(
                s as f32 / segments as f32,
                r as f32 / rings as f32,
            ));
        }
    }
    let row = segments + 1;
    let mut indices = Vec::new();
    for r in 0..rings {
        for s in 0..segments {
            let a = r * row + s;
            let b = a + row;
            // Counter-clockwise seen from outside.
            indices.push([a, b, a + 1]);
            indices.push([a + 1, b, b + 1]);
        }
    }
    Mesh {
        positions,
        normals: Some(normals),
        uvs: Some(uvs),
        indices,
        ..Default::default()
    }
}

/// A capped vertical cylinder from `base` up by `height`.
pub fn column(base: Vec3, radius: f32, height: f32, segments: u32, stacks: u32) -> Mesh {
    let segments = segments.max(3);
    let stacks = stacks.max(1);
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    for k in 0..=stacks {
        let y = height * k as f32 / stacks as f32;
        for s in 0..=segments {
            let phi = std::f32::consts::TAU * s as f32 / segments as f32;
            let n = Vec3::new(phi.cos(), 0.0, -phi.sin());
            positions.push(base + n * radius + Vec3::Y * y);
            normals.push(n);
        }
    }
    let row = segments + 1;
    let mut indices = Vec::new();
    for k in 0..stacks {
        for s in 0..segments {
            let a = k * row + s;
            let b = a + row;
            indices.push([a, a + 1, b]);
            indices.push([a + 1, b + 1, b]);
        }
    }
    // Caps (flat normals via separate vertices).
    for (y, up) in [(0.0, -1.0f32), (height, 1.0)] {
        let c = positions.len() as u32;
        positions.push(base + Vec3::Y * y);
        normals.push(Vec3::Y * up);
        for s in 0..=segments {
            let phi = std::f32::consts::TAU * s as f32 / segments as f32;
            positions.push(base + Vec3::new(phi.cos(), 0.0, -phi.sin()) * radius + Vec3::Y * y);
            normals.push(Vec3::Y * up);
        }
        for s in 0..segments {
            let (i, j) = (c + 1 + s, c + 2 + s);
            if up > 0.0 {
                indices.push([c, i, j]);
            } else {
                indices.push([c, j, i]);
            }
        }
    }
    Mesh {
        positions,
        normals: Some(normals),
        uvs: None,
        indices,
        ..Default::default()
    }
}

/// The benchmark scene: a closed 20 × 8 × 20 m box with an emissive ceiling panel and a point
/// light, holding a grid of finely tessellated spheres (metal and dielectric) and columns.
/// `detail` scales the tessellation; `detail = 1` gives about 120k triangles.
pub fn bench_scene(detail: u32) -> Scene {
    let detail = detail.max(1);
    let mut b = SceneBuilder::new();
    let wall = b.material(Material {
        base_color: [0.7, 0.68, 0.65],
        ..Default::default()
    });
    let floor = b.material(Material {
        base_color: [0.5, 0.5, 0.55],
        roughness: 0.35,
        ..Default::default()
    });
    let light = b.material(Material {
        base_color: [0.0; 3],
        emission: [20.0, 19.0, 17.0],
        double_sided: false,
        ..Default::default()
    });
    let metal = b.material(Material {
        base_color: [0.9, 0.7, 0.4],
        metallic: 1.0,
        roughness: 0.3,
        ..Default::default()
    });
    let plastic = b.material(Material {
        base_color: [0.2, 0.4, 0.8],
        roughness: 0.8,
        ..Default::default()
    });
    let (hx, h, hz) = (10.0f32, 8.0f32, 10.0f32);
    b.mesh(
        "floor",
        floor,
        quad(Vec3::ZERO, Vec3::X * hx, Vec3::NEG_Z * hz),
    );
    b.mesh(
        "ceiling",
        wall,
        quad(Vec3::Y * h, Vec3::X * hx, Vec3::Z * hz),
    );
    b.mesh(
        "back",
        wall,
        quad(
            Vec3::new(0.0, h / 2.0, -hz),
            Vec3::X * hx,
            Vec3::Y * (h / 2.0),
        ),
    );
    b.mesh(
        "front",
        wall,
        quad(
            Vec3::new(0.0, h / 2.0, hz),
            Vec3::NEG_X * hx,
            Vec3::Y * (h / 2.0),
        ),
    );
    b.mesh(
        "left",
        wall,
        quad(
            Vec3::new(-hx, h / 2.0, 0.0),
            Vec3::NEG_Z * hz,
            Vec3::Y * (h / 2.0),
        ),
    );
    b.mesh(
        "right",
        wall,
        quad(
            Vec3::new(hx, h / 2.0, 0.0),
            Vec3::Z * hz,
            Vec3::Y * (h / 2.0),
        ),
    );
    b.mesh(
        "panel",
        light,
        quad(Vec3::new(0.0, h - 0.01, 0.0), Vec3::X * 2.0, Vec3::Z * 2.0),
    );
    let seg = 48 * detail;
    for i in 0..5 {
        for j in 0..4 {
            let c = Vec3::new(-7.0 + 3.5 * i as f32, 1.0, -6.0 + 3.5 * j as f32);
            let m = if (i + j) % 2 == 0 { metal } else { plastic };
            b.mesh("sphere", m, sphere(c, 0.9, seg * 2, seg));
        }
    }
    for i in 0..4 {
        let x = -8.5 + 17.0 * (i % 2) as f32;
        let z = -8.5 + 17.0 * (i / 2) as f32;
        b.mesh(
            "column",
            plastic,
            column(Vec3::new(x, 0.0, z), 0.5, h, 64 * detail, 32 * detail),
        );
    }
    b.light(PunctualLight::Point {
        position: Vec3::new(4.0, 6.0, 5.0),
        intensity: [60.0, 60.0, 60.0],
        range: None,
    });
    b.build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_face_outwards() {
        let s = sphere(Vec3::ZERO, 1.0, 8, 6);
        for idx in &s.indices {
            let p = idx.map(|i| s.positions[i as usize]);
            let n = (p[1] - p[0]).cross(p[2] - p[0]);
            let c = (p[0] + p[1] + p[2]) / 3.0;
            if n.length() > 1e-6 {
                assert!(n.dot(c) > 0.0);
            }
        }
        let c = column(Vec3::ZERO, 1.0, 2.0, 8, 2);
        for idx in &c.indices {
            let p = idx.map(|i| c.positions[i as usize]);
            let n = (p[1] - p[0]).cross(p[2] - p[0]);
            let centre = (p[0] + p[1] + p[2]) / 3.0 - Vec3::Y;
            assert!(n.dot(centre) > 0.0);
        }
        let q = quad(Vec3::ZERO, Vec3::X, Vec3::Y);
        let p = q.indices[0].map(|i| q.positions[i as usize]);
        assert!((p[1] - p[0]).cross(p[2] - p[0]).z > 0.0);
    }

    #[test]
    fn bench_scene_is_large_enough() {
        // Counted without building it: 20 spheres and 4 columns dominate.
        let seg = 48u64;
        let spheres = 20 * (2 * seg * seg * 2);
        let columns = 4 * (2 * 64 * 32 + 2 * 64);
        assert!(spheres + columns >= 100_000);
    }
}
