//! Determinism (docs/render-spec.md A9, A11.8–9): bit-identical accumulators for any thread count, batch
//! order and batch-to-worker assignment; incremental = direct; even + odd = full.

use crate::photon_scenes::*;
use glam::Vec3;
use glimpse_common::rng::Pcg32;
use glimpse_common::scene::Material;
use glimpse_worker::photon::*;

fn room() -> glimpse_common::scene::Scene {
    let mut s = closed_box(3.0, 0.6, 8.0);
    s.materials.push(Material {
        base_color: [0.8, 0.2, 0.1],
        ..Default::default()
    });
    s.materials.push(Material {
        transmission: 1.0,
        roughness: 0.0,
        ..Default::default()
    });
    s.meshes[2].material = 1; // a red wall: colour bleeding
    s.meshes
        .push(cube("glass", 20, 2, Vec3::splat(0.5), Vec3::splat(1.2)));
    s
}

fn pool(n: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
}

#[test]
fn accumulators_are_bit_identical_across_threads_workers_and_order() {
    let scene = room();
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 2000,
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let s = PhotonSettings {
        job_seed: 99,
        batch_size: 500,
        ..Default::default()
    };
    let ne = mesh.element_count();
    let nb = 12u32;
    let one = pool(1).install(|| trace_batches(&ps, &mesh, &s, 3, 0..nb));
    let two = pool(2).install(|| trace_batches(&ps, &mesh, &s, 3, 0..nb));
    assert_eq!(one, two, "batch records differ between 1 and 2 threads");
    let reference = FrameAccum::from_batches(3, ne, &one.iter().collect::<Vec<_>>());
    assert!(reference.indirect.iter().any(|a| a.n > 0));

    // Three "workers" take random batches, each in its own pool, and finish in a shuffled order.
    let mut rng = Pcg32::new(5, 0);
    let mut assignment: Vec<Vec<u32>> = vec![Vec::new(); 3];
    for b in 0..nb {
        assignment[(rng.next_u32() % 3) as usize].push(b);
    }
    let mut records: Vec<BatchRecord> = Vec::new();
    for (w, batches) in assignment.iter().enumerate().rev() {
        let p = pool(1 + w % 2);
        for &b in batches.iter().rev() {
            records.push(p.install(|| trace_batch(&ps, &mesh, &s, 3, b)));
        }
    }
    let merged = FrameAccum::from_batches(3, ne, &records.iter().collect::<Vec<_>>());
    assert_eq!(merged, reference);

    // Incremental: first half, then the rest, equals all at once.
    let mut inc = FrameAccum::new(3, ne);
    for r in trace_batches(&ps, &mesh, &s, 3, 0..nb / 2) {
        inc.add_batch(&r);
    }
    for r in trace_batches(&ps, &mesh, &s, 3, nb / 2..nb) {
        inc.add_batch(&r);
    }
    assert_eq!(inc, reference);

    // Even + odd = full, exactly (integer parts; tallies are f64 sums in another order).
    let even: Vec<&BatchRecord> = one.iter().filter(|r| r.batch % 2 == 0).collect();
    let odd: Vec<&BatchRecord> = one.iter().filter(|r| r.batch % 2 == 1).collect();
    let mut full = FrameAccum::from_batches(3, ne, &even);
    let odd = FrameAccum::from_batches(3, ne, &odd);
    assert_ne!(full.indirect, odd.indirect);
    full.merge(&odd);
    assert_eq!(full.indirect, reference.indirect);
    assert_eq!(full.direct, reference.direct);
    assert_eq!(full.photons, reference.photons);

    // The seed depends on the frame and on the job seed.
    let other_frame = trace_batch(&ps, &mesh, &s, 4, 0);
    assert_ne!(other_frame.indirect, one[0].indirect);
    let other_seed = trace_batch(
        &ps,
        &mesh,
        &PhotonSettings {
            job_seed: 100,
            ..s.clone()
        },
        3,
        0,
    );
    assert_ne!(other_seed.indirect, one[0].indirect);
}

#[test]
fn even_and_odd_halves_are_uncorrelated() {
    // A11.8: over seeds, the deviations of the even and the odd reconstruction from their mean
    // are uncorrelated across vertices.
    let scene = closed_box(2.0, 0.5, 5.0);
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 300,
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let ne = mesh.element_count();
    let y = |e: &[f64; 3]| glimpse_worker::photon::accum::luminance(*e);
    let mut halves: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
    for seed in 0..32u64 {
        let s = PhotonSettings {
            job_seed: seed,
            batch_size: 500,
            ..Default::default()
        };
        let recs = trace_batches(&ps, &mesh, &s, 0, 0..4);
        let rec = |p: u32| {
            let sel: Vec<&BatchRecord> = recs.iter().filter(|r| r.batch % 2 == p).collect();
            let acc = FrameAccum::from_batches(0, ne, &sel);
            reconstruct::VertexIrradiance::reconstruct(&mesh, &[acc.indirect_data()], 0, None)
                .e
                .iter()
                .map(y)
                .collect::<Vec<f64>>()
        };
        halves.push((rec(0), rec(1)));
    }
    let nv = mesh.vertex_count();
    let mean: Vec<f64> = (0..nv)
        .map(|v| halves.iter().map(|(a, b)| a[v] + b[v]).sum::<f64>() / (2.0 * halves.len() as f64))
        .collect();
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (a, b) in &halves {
        for v in 0..nv {
            let (da, db) = (a[v] - mean[v], b[v] - mean[v]);
            sab += da * db;
            saa += da * da;
            sbb += db * db;
        }
    }
    let corr = sab / (saa * sbb).sqrt();
    assert!(corr.abs() < 0.05, "correlation {corr}");
}

#[test]
fn batch_records_round_trip_through_bytes() {
    let scene = room();
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 500,
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let s = PhotonSettings {
        job_seed: 7,
        batch_size: 300,
        deposit_direct: true,
        ..Default::default()
    };
    let rec = trace_batch(&ps, &mesh, &s, 2, 5);
    assert!(!rec.indirect.is_empty() && !rec.direct.is_empty());
    let bytes = rec.to_bytes();
    let back = BatchRecord::from_bytes(&bytes, mesh.element_count()).unwrap();
    assert_eq!(back, rec);
    assert_eq!(back.to_bytes(), bytes);
    // Damaged input is an error, never a panic.
    for cut in [0, 7, 8, 30, bytes.len() / 2, bytes.len() - 1] {
        assert!(BatchRecord::from_bytes(&bytes[..cut], mesh.element_count()).is_err());
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(BatchRecord::from_bytes(&longer, mesh.element_count()).is_err());
    let mut bad = bytes.clone();
    bad[0] ^= 1;
    assert!(BatchRecord::from_bytes(&bad, mesh.element_count()).is_err());
    // Element ids beyond a smaller mesh are refused.
    assert!(BatchRecord::from_bytes(&bytes, 3).is_err());
}
