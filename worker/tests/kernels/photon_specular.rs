//! Specular photon paths (docs/render-spec.md A2.2): a mirror and a glass slab deliver the flux that
//! geometry and Fresnel (Schlick) predict, as indirect (depth ≥ 1) deposits.

use crate::photon_scenes::*;
use glam::Vec3;
use glimpse_common::scene::{Material, Scene};
use glimpse_worker::photon::accum::luminance;
use glimpse_worker::photon::*;

fn settings(seed: u64) -> PhotonSettings {
    PhotonSettings {
        job_seed: seed,
        batch_size: 1000,
        max_depth: 16,
        deposit_direct: true,
    }
}

/// A quad [-h, h]² at height y, facing down.
fn ceiling(h: f32, y: f32, material: u32) -> glimpse_common::scene::Mesh {
    quad(
        "ceiling",
        3,
        material,
        [
            Vec3::new(-h, y, -h),
            Vec3::new(h, y, -h),
            Vec3::new(h, y, h),
            Vec3::new(-h, y, h),
        ],
    )
}

/// Mean and standard error of a per-batch tally.
fn tally_mean(recs: &[BatchRecord], f: impl Fn(&Tallies) -> f64) -> (f64, f64) {
    let x: Vec<f64> = recs
        .iter()
        .map(|r| f(&r.tallies) / r.photons as f64)
        .collect();
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (v / n).sqrt())
}

#[test]
fn a_mirror_floor_reflects_the_light_onto_the_ceiling() {
    // Light 1 m above a mirror (ρ_s = 0.9); a near-black diffuse ceiling (ρ = 0.001: deposits,
    // but no further bounces to speak of) at 2 m. The reflected photons reach the ceiling as
    // from the image light at y = -1: solid angle of a 6×6 square at 3 m = 2π/3, so the
    // indirect deposits per photon are 0.9·(2π/3)/(4π) = 0.15.
    let mut floor = plane(3.0);
    floor.material = 1;
    let scene = Scene {
        meshes: vec![floor, ceiling(3.0, 2.0, 0)],
        materials: vec![
            grey(0.001),
            Material {
                mirror: true,
                mirror_color: [0.9; 3],
                ..Default::default()
            },
        ],
        lights: vec![point_light(Vec3::new(0.0, 1.0, 0.0), 4.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            element_size: Some(6.0 * 2f64.sqrt() / 8.0),
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let recs = trace_batches(&ps, &mesh, &settings(8), 0, 0..100);
    let (m, se) = tally_mean(&recs, |t| luminance(t.deposited_indirect));
    eprintln!("mirror: indirect deposits per photon {m:.5} ± {se:.5} (expected 0.15)");
    assert!((m - 0.15).abs() <= 4.0 * se + 0.002, "{m} ± {se}");
    // The mirror itself takes no deposits (no diffuse part).
    let floor_elems = mesh.src_tri[0].first_elem..mesh.src_tri[2].first_elem;
    for r in &recs {
        assert!(
            r.indirect
                .iter()
                .chain(&r.direct)
                .all(|(e, _)| !floor_elems.contains(e))
        );
    }
    // Direct deposits on the ceiling: the solid angle of the square at 1 m, 4·asin(9/10).
    let (m, se) = tally_mean(&recs, |t| luminance(t.deposited_direct));
    let want = 4.0 * (0.9f64).asin() / (4.0 * std::f64::consts::PI);
    assert!((m - want).abs() <= 4.0 * se + 0.002, "direct {m} vs {want}");
}

#[test]
fn a_glass_slab_transmits_what_fresnel_allows() {
    // Light at 1.5 m, a 1 cm glass slab (ior 1.5) at 0.5 m, a near-black floor. Every floor
    // point is reached only through the slab; a parallel slab keeps directions, and with
    // multiple internal reflections it transmits (1-F)/(1+F), F Schlick at the outside angle.
    let glass = Material {
        base_color: [1.0; 3],
        transmission: 1.0,
        roughness: 0.0,
        ior: 1.5,
        ..Default::default()
    };
    let mut slab = cube(
        "slab",
        5,
        1,
        Vec3::new(-3.0, 0.5, -3.0),
        Vec3::new(3.0, 0.51, 3.0),
    );
    slab.material = 1;
    let scene = Scene {
        meshes: vec![plane(3.0), slab],
        materials: vec![grey(0.001), glass],
        lights: vec![point_light(Vec3::new(0.0, 1.5, 0.0), 4.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            element_size: Some(1.0),
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let recs = trace_batches(&ps, &mesh, &settings(9), 0, 0..100);
    let (m, se) = tally_mean(&recs, |t| luminance(t.deposited_indirect));
    // Expected: (1/4π) ∫_floor T(cosθ) cosθ / r² dA, light at height d = 1.5.
    let (d, h, q) = (1.5f64, 3.0f64, 600);
    let f0 = 0.04f64;
    let mut sum = 0.0;
    let cell = (2.0 * h / q as f64).powi(2);
    for i in 0..q {
        for j in 0..q {
            let x = -h + (i as f64 + 0.5) * 2.0 * h / q as f64;
            let z = -h + (j as f64 + 0.5) * 2.0 * h / q as f64;
            let r2 = x * x + z * z + d * d;
            let c = d / r2.sqrt();
            let f = f0 + (1.0 - f0) * (1.0 - c).powi(5);
            sum += (1.0 - f) / (1.0 + f) * c / r2 * cell;
        }
    }
    let want = sum / (4.0 * std::f64::consts::PI);
    eprintln!("glass: indirect deposits per photon {m:.5} ± {se:.5} (expected {want:.5})");
    assert!((m - want).abs() <= 4.0 * se + 0.003, "{m} ± {se} vs {want}");
    // Nothing reaches the floor directly.
    let (direct_floor, _) = tally_mean(&recs, |t| luminance(t.deposited_direct));
    assert!(direct_floor < 0.01, "direct {direct_floor}");
}

#[test]
fn glossy_metal_reflects_less_than_its_albedo_and_stays_finite() {
    // A rough metal floor (GGX) under a light, near-black ceiling: the reflected flux is
    // positive, at most the metal's albedo (shadowing-masking loses some), finite.
    let mut floor = plane(3.0);
    floor.material = 1;
    let scene = Scene {
        meshes: vec![floor, ceiling(3.0, 2.0, 0)],
        materials: vec![
            grey(0.001),
            Material {
                base_color: [0.9; 3],
                metallic: 1.0,
                roughness: 0.4,
                ..Default::default()
            },
        ],
        lights: vec![point_light(Vec3::new(0.0, 1.0, 0.0), 4.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(&scene, &MeshParams::default());
    let ps = PhotonScene::build(&scene);
    let recs = trace_batches(&ps, &mesh, &settings(10), 0, 0..40);
    let (m, se) = tally_mean(&recs, |t| luminance(t.deposited_indirect));
    eprintln!("glossy: indirect deposits per photon {m:.5} ± {se:.5} (mirror-like bound 0.15)");
    assert!(m.is_finite() && m > 0.05 && m < 0.15 + 4.0 * se, "{m}");
}
