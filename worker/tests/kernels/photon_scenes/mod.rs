//! Test scenes built in code: a box room from quads, a plane, a cube, lights.
#![allow(dead_code)]

use glam::Vec3;
use glimpse_common::scene::{Material, Mesh, PunctualLight, Scene};

pub fn grey(rho: f32) -> Material {
    Material {
        name: format!("grey{rho}"),
        base_color: [rho; 3],
        ..Default::default()
    }
}

/// A quad p0, p1, p2, p3 (counter-clockwise seen from the side the normal points to).
pub fn quad(name: &str, id: u32, material: u32, p: [Vec3; 4]) -> Mesh {
    let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize();
    Mesh {
        object_id: id,
        name: name.into(),
        material,
        positions: p.to_vec(),
        normals: Some(vec![n; 4]),
        uvs: None,
        indices: vec![[0, 1, 2], [0, 2, 3]],
        tangents: None,
        uvs1: None,
    }
}

/// The walls of an axis-aligned box [0, s]³ with normals facing inwards, one mesh per wall.
/// `skip` leaves out one wall (0..6: floor, ceiling, -x, +x, -z, +z).
pub fn box_walls(s: f32, material: u32, skip: Option<usize>) -> Vec<Mesh> {
    let v = |x: f32, y: f32, z: f32| Vec3::new(x * s, y * s, z * s);
    let walls = [
        (
            "floor",
            [v(0., 0., 0.), v(0., 0., 1.), v(1., 0., 1.), v(1., 0., 0.)],
        ),
        (
            "ceiling",
            [v(0., 1., 0.), v(1., 1., 0.), v(1., 1., 1.), v(0., 1., 1.)],
        ),
        (
            "wall_nx",
            [v(0., 0., 0.), v(0., 1., 0.), v(0., 1., 1.), v(0., 0., 1.)],
        ),
        (
            "wall_px",
            [v(1., 0., 0.), v(1., 0., 1.), v(1., 1., 1.), v(1., 1., 0.)],
        ),
        (
            "wall_nz",
            [v(0., 0., 0.), v(1., 0., 0.), v(1., 1., 0.), v(0., 1., 0.)],
        ),
        (
            "wall_pz",
            [v(0., 0., 1.), v(0., 1., 1.), v(1., 1., 1.), v(1., 0., 1.)],
        ),
    ];
    walls
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != skip)
        .map(|(i, (name, p))| quad(name, i as u32 + 1, material, *p))
        .collect()
}

/// An axis-aligned cube (one mesh, 8 shared vertices, outward normals).
pub fn cube(name: &str, id: u32, material: u32, lo: Vec3, hi: Vec3) -> Mesh {
    let c = |x: usize, y: usize, z: usize| {
        Vec3::new(
            if x == 1 { hi.x } else { lo.x },
            if y == 1 { hi.y } else { lo.y },
            if z == 1 { hi.z } else { lo.z },
        )
    };
    let positions: Vec<Vec3> = (0..8)
        .map(|i| c(i & 1, (i >> 1) & 1, (i >> 2) & 1))
        .collect();
    let id_of = |x: u32, y: u32, z: u32| x | (y << 1) | (z << 2);
    // Each face: 4 corners counter-clockwise seen from outside.
    let faces = [
        [
            id_of(0, 0, 0),
            id_of(0, 0, 1),
            id_of(0, 1, 1),
            id_of(0, 1, 0),
        ], // -x
        [
            id_of(1, 0, 0),
            id_of(1, 1, 0),
            id_of(1, 1, 1),
            id_of(1, 0, 1),
        ], // +x
        [
            id_of(0, 0, 0),
            id_of(1, 0, 0),
            id_of(1, 0, 1),
            id_of(0, 0, 1),
        ], // -y
        [
            id_of(0, 1, 0),
            id_of(0, 1, 1),
            id_of(1, 1, 1),
            id_of(1, 1, 0),
        ], // +y
        [
            id_of(0, 0, 0),
            id_of(0, 1, 0),
            id_of(1, 1, 0),
            id_of(1, 0, 0),
        ], // -z
        [
            id_of(0, 0, 1),
            id_of(1, 0, 1),
            id_of(1, 1, 1),
            id_of(0, 1, 1),
        ], // +z
    ];
    let mut indices = Vec::new();
    for f in faces {
        indices.push([f[0], f[1], f[2]]);
        indices.push([f[0], f[2], f[3]]);
    }
    Mesh {
        object_id: id,
        name: name.into(),
        material,
        positions,
        normals: None,
        uvs: None,
        indices,
        tangents: None,
        uvs1: None,
    }
}

pub fn point_light(p: Vec3, intensity: f32) -> PunctualLight {
    PunctualLight::Point {
        position: p,
        intensity: [intensity; 3],
        range: None,
    }
}

/// A closed grey box room of side `s` with a point light in the middle.
pub fn closed_box(s: f32, rho: f32, intensity: f32) -> Scene {
    Scene {
        meshes: box_walls(s, 0, None),
        materials: vec![grey(rho)],
        lights: vec![point_light(Vec3::splat(s * 0.5), intensity)],
        ..Default::default()
    }
}

/// A square plane [-h, h]² at y = 0 facing up.
pub fn plane(h: f32) -> Mesh {
    quad(
        "plane",
        1,
        0,
        [
            Vec3::new(-h, 0.0, -h),
            Vec3::new(-h, 0.0, h),
            Vec3::new(h, 0.0, h),
            Vec3::new(h, 0.0, -h),
        ],
    )
}
