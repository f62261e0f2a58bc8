//! Lighting mesh (docs/render-spec.md A3, A11.1–2): point location, welding, areas.

use crate::photon_scenes::*;
use glam::Vec3;
use glimpse_common::rng::Pcg32;
use glimpse_common::scene::{Mesh, Scene};
use glimpse_worker::photon::{LightingMesh, MeshParams};

fn tri_mesh(p: [Vec3; 3]) -> Mesh {
    Mesh {
        object_id: 1,
        name: "tri".into(),
        material: 0,
        positions: p.to_vec(),
        normals: None,
        uvs: None,
        indices: vec![[0, 1, 2]],
        tangents: None,
        uvs1: None,
    }
}

fn scene_of(meshes: Vec<Mesh>) -> Scene {
    Scene {
        meshes,
        materials: vec![grey(0.5)],
        ..Default::default()
    }
}

fn params(h: f64) -> MeshParams {
    MeshParams {
        element_size: Some(h),
        ..Default::default()
    }
}

#[test]
fn point_location_recovers_the_source_point() {
    let p = [
        Vec3::new(0.3, -1.0, 2.0),
        Vec3::new(2.5, 0.5, 1.0),
        Vec3::new(-0.7, 1.9, 0.2),
    ];
    let max_edge = (p[1] - p[0])
        .length()
        .max((p[2] - p[1]).length())
        .max((p[0] - p[2]).length()) as f64;
    let scene = scene_of(vec![tri_mesh(p)]);
    let mut rng = Pcg32::new(7, 1);
    let pd = p.map(|v| v.as_dvec3());
    for level in 0..=8u32 {
        let mesh = LightingMesh::build(&scene, &params(max_edge / (1u64 << level) as f64));
        assert_eq!(mesh.src_tri[0].level as u32, level);
        assert_eq!(mesh.element_count(), 1 << (2 * level));
        let mut samples: Vec<(f32, f32)> = (0..100_000 / 9)
            .map(|_| {
                let (a, b) = (rng.next_f32(), rng.next_f32());
                if a + b > 1.0 {
                    (1.0 - a, 1.0 - b)
                } else {
                    (a, b)
                }
            })
            .collect();
        // Boundaries: b1 + b2 = 1, b1 = 0, b2 = 0, and the corners.
        for i in 0..=64 {
            let x = i as f32 / 64.0;
            samples.extend([(x, 1.0 - x), (0.0, x), (x, 0.0)]);
        }
        for (b1, b2) in samples {
            let (elem, w) = mesh.locate(0, b1, b2);
            assert!(w.iter().all(|&x| x >= 0.0), "{w:?}");
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let vs = mesh.elems[elem as usize];
            let mut x = glam::DVec3::ZERO;
            for c in 0..3 {
                let v = mesh.verts[vs[c] as usize];
                x += glam::DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64) * w[c];
            }
            let want = pd[0] + (pd[1] - pd[0]) * b1 as f64 + (pd[2] - pd[0]) * b2 as f64;
            assert!(
                (x - want).length() <= 1e-6 * max_edge + 1e-6,
                "level {level} ({b1}, {b2}): {x} vs {want}"
            );
        }
    }
}

#[test]
fn quad_welds_to_a_grid() {
    let s = 2.0f32;
    let q = quad(
        "q",
        1,
        0,
        [
            Vec3::ZERO,
            Vec3::new(s, 0.0, 0.0),
            Vec3::new(s, s, 0.0),
            Vec3::new(0.0, s, 0.0),
        ],
    );
    let diag = (2.0f64).sqrt() * s as f64;
    let scene = scene_of(vec![q]);
    for level in 0..=5u32 {
        let n = 1usize << level;
        let mesh = LightingMesh::build(&scene, &params(diag / n as f64));
        assert_eq!(mesh.vertex_count(), (n + 1) * (n + 1), "level {level}");
        let total: f64 = mesh.vert_area.iter().sum();
        assert!((total - (s * s) as f64).abs() < 1e-9);
        // Every vertex's incidence list is sorted and consistent with the elements.
        for v in 0..mesh.vertex_count() {
            let inc = mesh.incidence(v);
            assert!(inc.windows(2).all(|w| w[0] < w[1]));
            for &(e, c) in inc {
                assert_eq!(mesh.elems[e as usize][c as usize] as usize, v);
            }
        }
    }
}

#[test]
fn cube_creases_keep_faces_apart() {
    let c = cube("c", 1, 0, Vec3::ZERO, Vec3::ONE);
    let scene = scene_of(vec![c]);
    let diag = 2f64.sqrt();
    for level in 0..=4u32 {
        let n = 1usize << level;
        let mesh = LightingMesh::build(&scene, &params(diag / n as f64));
        assert_eq!(mesh.vertex_count(), 6 * (n + 1) * (n + 1), "level {level}");
    }
    // With a crease angle above 90° the whole cube is one smoothing group: a closed grid of
    // 6·n² quads has 6n² + 2 vertices (Euler: V - E + F = 2).
    let n = 4usize;
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            element_size: Some(diag / n as f64),
            crease_angle_deg: 100.0,
            ..Default::default()
        },
    );
    assert_eq!(mesh.vertex_count(), 6 * n * n + 2);
    assert!(
        mesh.vert_normal
            .iter()
            .all(|n| (Vec3::from(*n).length() - 1.0).abs() < 1e-5)
    );
}

#[test]
fn neighbours_at_different_levels_share_their_common_edge_points() {
    // A: level L (max edge √2). B shares A's edge (0,0)-(1,0) and has max edge ≈ 2.06: level L+1.
    let a = [
        Vec3::ZERO,
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(0.0, 1.0, 0.0),
    ];
    let b = [
        Vec3::ZERO,
        Vec3::new(0.5, -2.0, 0.0),
        Vec3::new(1.0, 0.0, 0.0),
    ];
    let m = Mesh {
        object_id: 1,
        name: "ab".into(),
        material: 0,
        positions: vec![a[0], a[1], a[2], b[1]],
        normals: None,
        uvs: None,
        indices: vec![[0, 1, 2], [0, 3, 1]],
        tangents: None,
        uvs1: None,
    };
    let scene = scene_of(vec![m]);
    for level in 1..=5u32 {
        let n = 1usize << level;
        let mesh = LightingMesh::build(&scene, &params(2f64.sqrt() / n as f64));
        assert_eq!(mesh.src_tri[0].level as u32, level);
        assert_eq!(mesh.src_tri[1].level as u32, level + 1);
        let va = (n + 1) * (n + 2) / 2;
        let vb = (2 * n + 1) * (2 * n + 2) / 2;
        assert_eq!(va + vb - mesh.vertex_count(), n + 1, "level {level}");
    }
}

#[test]
fn default_element_size_follows_the_target_count() {
    let scene = closed_box(4.0, 0.5, 1.0);
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 2000,
            ..Default::default()
        },
    );
    // Dyadic levels round the count up by at most 4× per source triangle, and h is measured
    // against the longest edge (a right triangle's hypotenuse): at most 8× here.
    let n = mesh.element_count();
    assert!((2000..=16_000).contains(&n), "{n} elements");
    assert!(
        mesh.elem_mesh
            .iter()
            .all(|&m| (m as usize) < scene.meshes.len())
    );
    let area: f64 = mesh.elem_area.iter().sum();
    assert!((area - 6.0 * 16.0).abs() < 1e-6);
    // The cap wins over the target.
    let capped = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 1_000_000,
            max_elements: 3000,
            ..Default::default()
        },
    );
    assert!(capped.element_count() <= 3000);
    // An empty scene gives an empty mesh, no panic.
    let empty = LightingMesh::build(&Scene::default(), &MeshParams::default());
    assert_eq!(empty.element_count(), 0);
}
