//! Photon-tracing throughput, measured once in release (not a timed test: it asserts nothing
//! about speed). Run:
//! `cargo test --release -p glimpse-worker --test kernels photon_bench -- --ignored --nocapture`
//!
//! Reports photons per CPU-second of one thread (from /proc/thread-self/schedstat, so a busy
//! machine does not distort it) on a ~57k-triangle room, bucketing into the lighting mesh.

use crate::photon_scenes::*;
use glam::Vec3;
use glimpse_common::scene::{Mesh, Scene};
use glimpse_worker::photon::*;

fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// A wall quad tessellated into an n×n grid of quads.
fn grid(name: &str, id: u32, p: [Vec3; 4], n: u32) -> Mesh {
    let mut positions = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
            let a = p[0] + (p[1] - p[0]) * u;
            let b = p[3] + (p[2] - p[3]) * u;
            positions.push(a + (b - a) * v);
        }
    }
    let mut indices = Vec::new();
    let at = |i: u32, j: u32| j * (n + 1) + i;
    for j in 0..n {
        for i in 0..n {
            indices.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            indices.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    Mesh {
        object_id: id,
        name: name.into(),
        material: 0,
        positions,
        normals: None,
        uvs: None,
        indices,
        tangents: None,
        uvs1: None,
    }
}

#[test]
#[ignore]
fn photons_per_cpu_second() {
    let walls = box_walls(4.0, 0, None);
    let mut meshes: Vec<Mesh> = walls
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let p = [
                w.positions[0],
                w.positions[3],
                w.positions[2],
                w.positions[1],
            ];
            grid(&w.name, i as u32 + 1, p, 68)
        })
        .collect();
    for k in 0..8 {
        let x = 0.4 + 0.45 * k as f32;
        meshes.push(cube(
            &format!("c{k}"),
            10 + k,
            0,
            Vec3::new(x, 0.0, 1.0 + 0.2 * k as f32),
            Vec3::new(x + 0.3, 0.3 + 0.1 * k as f32, 1.3 + 0.2 * k as f32),
        ));
    }
    let scene = Scene {
        meshes,
        materials: vec![grey(0.6)],
        lights: vec![point_light(Vec3::new(2.0, 3.5, 2.0), 20.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(&scene, &MeshParams::default());
    // `PHOTON_BENCH_OBJ=path/to/kitchen.obj` (e.g. obvhs's assets/kitchen.obj.zst, unpacked
    // outside the repo): the scene crates-notes §3.2 measured, with a point light at the centre.
    if let Some(path) = std::env::var_os("PHOTON_BENCH_OBJ") {
        let mut scene = glimpse_common::scene::load(
            std::path::Path::new(&path),
            &glimpse_common::scene::LoadOptions::default(),
        )
        .or_else(|_| {
            glimpse_common::scene::load(
                std::path::Path::new(&path),
                &glimpse_common::scene::LoadOptions {
                    default_light: true,
                    ..Default::default()
                },
            )
        })
        .expect("load the OBJ");
        let b = scene.bounds().unwrap();
        scene.lights = vec![point_light((b.min + b.max) * 0.5, 20.0)];
        for m in &mut scene.materials {
            m.emission = [0.0; 3];
            m.base_color = [0.6; 3];
            m.mirror = false;
            m.transmission = 0.0;
            m.metallic = 0.0;
            m.roughness = 1.0;
        }
        let mesh = LightingMesh::build(&scene, &MeshParams::default());
        measure(&scene, &mesh, accel::AccelChoice::CwBvh);
        return;
    }
    if std::env::var_os("ROTATE").is_some() {
        let mut scene = scene.clone();
        let q = glam::Quat::from_euler(glam::EulerRot::XYZ, 0.3, 0.5, 0.7);
        for m in &mut scene.meshes {
            for p in &mut m.positions {
                *p = q * *p;
            }
        }
        scene.lights = vec![point_light(q * Vec3::new(2.0, 3.5, 2.0), 20.0)];
        measure(&scene, &mesh, accel::AccelChoice::CwBvh);
        return;
    }
    for accel in [accel::AccelChoice::CwBvh, accel::AccelChoice::Bvh2] {
        measure(&scene, &mesh, accel);
    }
}

fn measure(scene: &Scene, mesh: &LightingMesh, accel: accel::AccelChoice) {
    let t0 = std::time::Instant::now();
    let ps = PhotonScene::build_with(scene, &PhotonShared::default(), accel);
    let build_s = t0.elapsed().as_secs_f64();
    let s = PhotonSettings {
        job_seed: 1,
        batch_size: 1000,
        ..Default::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let batches = 100u32;
    let (cpu_ns, wall, segments) = pool.install(|| {
        let c0 = thread_cpu_ns().unwrap_or(0);
        let w0 = std::time::Instant::now();
        let mut deposits = 0u64;
        for b in 0..batches {
            let r = trace_batch(&ps, mesh, &s, 0, b);
            deposits += r.indirect.iter().map(|(_, a)| a.n as u64).sum::<u64>();
        }
        (
            thread_cpu_ns().unwrap_or(0).saturating_sub(c0),
            w0.elapsed().as_secs_f64(),
            deposits,
        )
    });
    let photons = batches as f64 * 1000.0;
    let cpu_s = cpu_ns as f64 * 1e-9;
    println!(
        "{accel:?}: {} source triangles, {} elements, {} vertices; BVH build {:.3} s",
        scene.triangle_count(),
        mesh.element_count(),
        mesh.vertex_count(),
        build_s
    );
    println!(
        "{photons} photons: {:.3} M photons per CPU-second ({:.2} CPU s, {:.2} wall s); {:.2} indirect deposits per photon",
        photons / cpu_s.max(1e-9) / 1e6,
        cpu_s,
        wall,
        segments as f64 / photons
    );
}

#[test]
#[ignore]
fn traversal_cost_probe() {
    use obvhs::ray::{Ray, RayHit};
    let walls = box_walls(4.0, 0, None);
    for n in [1u32, 8, 68] {
        let meshes: Vec<Mesh> = walls
            .iter()
            .enumerate()
            .map(|(i, w)| {
                let p = [
                    w.positions[0],
                    w.positions[3],
                    w.positions[2],
                    w.positions[1],
                ];
                grid(&w.name, i as u32 + 1, p, n)
            })
            .collect();
        let tris: Vec<obvhs::triangle::Triangle> = meshes
            .iter()
            .flat_map(|m| {
                m.indices.iter().map(|t| obvhs::triangle::Triangle {
                    v0: m.positions[t[0] as usize].into(),
                    v1: m.positions[t[1] as usize].into(),
                    v2: m.positions[t[2] as usize].into(),
                })
            })
            .collect();
        let bvh = obvhs::cwbvh::builder::build_cwbvh_from_tris(
            &tris,
            obvhs::BvhBuildParams::medium_build(),
            &mut std::time::Duration::default(),
        );
        let mut rng = glimpse_common::rng::Pcg32::new(1, 1);
        let mut calls = 0u64;
        let rays = 100_000;
        let c0 = thread_cpu_ns().unwrap_or(0);
        for _ in 0..rays {
            let o = Vec3::new(
                0.5 + 3.0 * rng.next_f32(),
                0.5 + 3.0 * rng.next_f32(),
                0.5 + 3.0 * rng.next_f32(),
            );
            let z = 1.0 - 2.0 * rng.next_f32();
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = 6.2831855 * rng.next_f32();
            let d = Vec3::new(r * phi.cos(), r * phi.sin(), z);
            let ray = Ray::new(o.into(), d.into(), 0.0, f32::INFINITY);
            let mut hit = RayHit::none();
            bvh.ray_traverse(ray, &mut hit, |r, id| {
                calls += 1;
                tris[bvh.primitive_indices[id] as usize].intersect(r)
            });
        }
        let cpu = (thread_cpu_ns().unwrap_or(0) - c0) as f64 * 1e-9;
        println!(
            "grid {n}: {} tris, {:.1} triangle tests per ray, {:.2} M rays per CPU-second",
            tris.len(),
            calls as f64 / rays as f64,
            rays as f64 / cpu / 1e6
        );
    }
}
