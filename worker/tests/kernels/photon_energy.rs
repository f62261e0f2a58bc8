//! Photon energy (docs/render-spec.md A11.3–7): conservation in a closed box, irradiance under
//! a point light and under an environment, variance ∝ 1/N, and the extremes.

use crate::photon_scenes::*;
use glam::Vec3;
use glimpse_common::environment::EnvironmentImage;
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{Material, Scene};
use glimpse_worker::photon::accum::{ElemAccum, FIXED_ONE, luminance};
use glimpse_worker::photon::reconstruct::VertexIrradiance;
use glimpse_worker::photon::*;
use glimpse_worker::render::environment::SharedEnvironment;

fn settings(seed: u64, direct: bool) -> PhotonSettings {
    PhotonSettings {
        job_seed: seed,
        batch_size: 1000,
        max_depth: 16,
        deposit_direct: direct,
    }
}

fn mean_sd(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / (n - 1.0);
    (m, v.sqrt())
}

#[test]
fn deposits_are_conserved_exactly_in_fixed_point() {
    let mut rng = glimpse_common::rng::Pcg32::new(3, 3);
    let mut acc = ElemAccum::default();
    let mut want = [0i64; 3];
    for _ in 0..10_000 {
        let beta = [
            rng.next_f64() * 13.0,
            rng.next_f64() * 2.0,
            rng.next_f64() * 5.0,
        ];
        let (a, b) = (rng.next_f64(), rng.next_f64());
        let (a, b) = if a + b > 1.0 {
            (1.0 - a, 1.0 - b)
        } else {
            (a, b)
        };
        acc.deposit(beta, [1.0 - a - b, a, b]);
        for ch in 0..3 {
            want[ch] += (beta[ch] * FIXED_ONE).round() as i64;
        }
    }
    assert_eq!(acc.total_fixed(), want);
    assert_eq!(acc.n, 10_000);
}

/// Run `batches` batches of frame 0 and merge them.
fn run(scene: &Scene, mesh: &LightingMesh, s: &PhotonSettings, batches: u32) -> Vec<BatchRecord> {
    let ps = PhotonScene::build(scene);
    trace_batches(&ps, mesh, s, 0, 0..batches)
}

#[test]
fn closed_diffuse_box_conserves_energy() {
    let rho = 0.5;
    let scene = closed_box(2.0, rho as f32, 5.0);
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 1500,
            ..Default::default()
        },
    );
    let s = settings(11, true);
    let recs = run(&scene, &mesh, &s, 60);
    // Per batch (β̃ units, luminance): emitted - absorbed - truncated - escaped, and the total
    // deposited (incident) weight.
    let mut balance = Vec::new();
    let mut incident = Vec::new();
    let mut indirect = Vec::new();
    let mut escaped = 0.0;
    for r in &recs {
        let t = &r.tallies;
        balance.push(
            luminance(t.emitted)
                - luminance(t.absorbed_expected)
                - luminance(t.truncated)
                - luminance(t.escaped),
        );
        incident.push(luminance(t.deposited_direct) + luminance(t.deposited_indirect));
        indirect.push(luminance(t.deposited_indirect));
        escaped += luminance(t.escaped);
        assert_eq!(luminance(t.lost), 0.0);
        assert!((luminance(t.emitted) - 1000.0).abs() < 1e-6);
    }
    let nb = recs.len() as f64;
    // A closed box: no photon leaves (allowing for a ray through an exact edge, 1e-4).
    assert!(escaped < 1e-4 * 1000.0 * nb, "escaped {escaped}");
    let (m, sd) = mean_sd(&balance);
    assert!(m.abs() <= 4.0 * sd / nb.sqrt() + 1e-9, "balance {m} ± {sd}");
    // Incident flux Φ/(1-ρ), indirect-only ρΦ/(1-ρ) (per 1000 photons).
    let (m, sd) = mean_sd(&incident);
    eprintln!("incident per 1000 photons: {m} ± {sd}; escaped {escaped}");
    let want = 1000.0 / (1.0 - rho);
    assert!(
        (m - want).abs() <= 4.0 * sd / nb.sqrt(),
        "incident {m} ± {sd} vs {want}"
    );
    let (m, sd) = mean_sd(&indirect);
    let want = 1000.0 * rho / (1.0 - rho);
    assert!(
        (m - want).abs() <= 4.0 * sd / nb.sqrt(),
        "indirect {m} ± {sd} vs {want}"
    );

    // Reconstruction holds exactly the deposited flux: Σ_v E_v A_v = Φ_Y·Σβ̃/N.
    let acc = FrameAccum::from_batches(0, mesh.element_count(), &recs.iter().collect::<Vec<_>>());
    let e_ind = VertexIrradiance::reconstruct(&mesh, &[acc.indirect_data()], 0, None);
    let e_dir = VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None);
    let phi_y = acc.phi_y;
    assert!((phi_y - 4.0 * std::f64::consts::PI * 5.0).abs() < 1e-9);
    let held = luminance(e_ind.total_flux(&mesh)) + luminance(e_dir.total_flux(&mesh));
    let dep = luminance(acc.tallies.deposited_indirect) + luminance(acc.tallies.deposited_direct);
    let want = phi_y * dep / acc.photons as f64;
    assert!((held - want).abs() <= 1e-9 * want, "{held} vs {want}");
}

#[test]
fn open_box_lets_light_escape_and_still_balances() {
    let rho = 0.5f32;
    let scene = Scene {
        meshes: box_walls(2.0, 0, Some(5)),
        materials: vec![grey(rho)],
        lights: vec![point_light(Vec3::splat(1.0), 5.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 500,
            ..Default::default()
        },
    );
    let recs = run(&scene, &mesh, &settings(5, false), 40);
    let mut balance = Vec::new();
    let mut escaped = 0.0;
    for r in &recs {
        let t = &r.tallies;
        balance.push(
            luminance(t.emitted)
                - luminance(t.absorbed_expected)
                - luminance(t.truncated)
                - luminance(t.escaped),
        );
        escaped += luminance(t.escaped);
    }
    assert!(escaped > 0.05 * 40_000.0, "escaped {escaped}");
    let (m, sd) = mean_sd(&balance);
    assert!(m.abs() <= 4.0 * sd / (recs.len() as f64).sqrt() + 1e-9);
}

/// Hat-weighted analytic average of E(x) = I·cosθ/r² over the elements around each vertex.
fn analytic_vertex_irradiance(mesh: &LightingMesh, light: Vec3, intensity: f64) -> Vec<f64> {
    let e_at = |x: glam::DVec3| {
        let d = light.as_dvec3() - x;
        let r2 = d.length_squared();
        intensity * (d.y / r2.sqrt()) / r2
    };
    let q = 12; // quadrature: q² sub-triangles' centroids per element
    let mut num = vec![0.0; mesh.vertex_count()];
    for (t, e) in mesh.elems.iter().enumerate() {
        let p = e.map(|v| {
            let v = mesh.verts[v as usize];
            glam::DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)
        });
        let area = mesh.elem_area[t];
        let cell = area / (q * q) as f64;
        for j in 0..q {
            for i in 0..(q - j) {
                for down in [false, true] {
                    if down && i + j + 1 >= q {
                        continue;
                    }
                    let (b1, b2) = if down {
                        (
                            (i as f64 + 2.0 / 3.0) / q as f64,
                            (j as f64 + 2.0 / 3.0) / q as f64,
                        )
                    } else {
                        (
                            (i as f64 + 1.0 / 3.0) / q as f64,
                            (j as f64 + 1.0 / 3.0) / q as f64,
                        )
                    };
                    let w = [1.0 - b1 - b2, b1, b2];
                    let x = p[0] + (p[1] - p[0]) * b1 + (p[2] - p[0]) * b2;
                    let ex = e_at(x);
                    for c in 0..3 {
                        num[e[c] as usize] += ex * w[c] * cell;
                    }
                }
            }
        }
    }
    num.iter()
        .zip(&mesh.vert_area)
        .map(|(n, a)| if *a > 0.0 { n / a } else { 0.0 })
        .collect()
}

#[test]
fn point_light_over_a_plane_matches_i_cos_over_r2() {
    let intensity = 10.0f32;
    let light = Vec3::new(0.3, 1.0, -0.2);
    let scene = Scene {
        meshes: vec![plane(1.5)],
        materials: vec![grey(0.0)], // black: direct deposits only, nothing bounces
        lights: vec![point_light(light, intensity)],
        ..Default::default()
    };
    let mut scene_d = scene.clone();
    scene_d.materials = vec![grey(0.5)];
    let diag = (2.0f64).sqrt() * 3.0;
    let mesh = LightingMesh::build(
        &scene_d,
        &MeshParams {
            element_size: Some(diag / 8.0),
            ..Default::default()
        },
    );
    // Albedo 0 would disable deposits (no diffuse part), so trace with ρ = 0.5 and use the
    // direct (first-hit) accumulators only.
    let recs = run(&scene_d, &mesh, &settings(21, true), 100);
    let n_elems = mesh.element_count();
    let want = analytic_vertex_irradiance(&mesh, light, intensity as f64);
    // Estimate per batch groups of 10 batches: 10 independent estimates per vertex.
    let groups: Vec<Vec<f64>> = recs
        .chunks(10)
        .map(|c| {
            let acc = FrameAccum::from_batches(0, n_elems, &c.iter().collect::<Vec<_>>());
            VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None)
                .e
                .iter()
                .map(|e| luminance(*e))
                .collect()
        })
        .collect();
    let acc = FrameAccum::from_batches(0, n_elems, &recs.iter().collect::<Vec<_>>());
    let full = VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None);
    let ng = groups.len() as f64;
    let mut chi2 = 0.0;
    let mut outliers = 0;
    for v in 0..mesh.vertex_count() {
        let xs: Vec<f64> = groups.iter().map(|g| g[v]).collect();
        let (_, sd) = mean_sd(&xs);
        let sigma = sd / ng.sqrt();
        let e = luminance(full.e[v]);
        let z = (e - want[v]) / sigma;
        chi2 += z * z;
        if z.abs() > 4.0 {
            outliers += 1;
        }
        // A bias check independent of the noise estimate: within 15 %.
        assert!(
            (e - want[v]).abs() < 0.15 * want[v] + 4.0 * sigma,
            "v{v}: {e} vs {}",
            want[v]
        );
    }
    let dof = mesh.vertex_count() as f64;
    eprintln!(
        "χ²/dof = {} over {dof} vertices, {outliers} beyond 4σ",
        chi2 / dof
    );
    // σ from 10 groups is itself noisy (χ² of a t-like statistic has mean ≈ 9/7).
    assert!(chi2 / dof < 1.29 * 1.3, "χ²/dof = {}", chi2 / dof);
    assert!(outliers <= mesh.vertex_count() / 50, "{outliers} outliers");
    // The vertex under the light: pointwise I/h² to within the hat-function average.
    let below = mesh
        .verts
        .iter()
        .enumerate()
        .min_by(|a, b| {
            let d = |v: &[f32; 3]| (v[0] - light.x).powi(2) + (v[2] - light.z).powi(2);
            d(a.1).total_cmp(&d(b.1))
        })
        .unwrap()
        .0;
    assert!(want[below] > 0.8 * intensity as f64 && want[below] <= intensity as f64);
}

#[test]
fn doubling_photons_halves_the_variance() {
    let scene = Scene {
        meshes: vec![plane(1.0)],
        materials: vec![grey(0.5)],
        lights: vec![point_light(Vec3::new(0.0, 0.8, 0.0), 3.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            element_size: Some(2.0 * 2f64.sqrt() / 4.0),
            ..Default::default()
        },
    );
    let ps = PhotonScene::build(&scene);
    let nv = mesh.vertex_count();
    let estimates = |batches: u32| -> Vec<Vec<f64>> {
        (0..64u64)
            .map(|seed| {
                let s = settings(1000 + seed, true);
                let recs = trace_batches(&ps, &mesh, &s, 0, 0..batches);
                let acc = FrameAccum::from_batches(
                    0,
                    mesh.element_count(),
                    &recs.iter().collect::<Vec<_>>(),
                );
                VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None)
                    .e
                    .iter()
                    .map(|e| luminance(*e))
                    .collect()
            })
            .collect()
    };
    let rel_var = |est: &[Vec<f64>]| {
        let mut sum = 0.0;
        let mut count = 0;
        for v in 0..nv {
            let xs: Vec<f64> = est.iter().map(|e| e[v]).collect();
            let (m, sd) = mean_sd(&xs);
            if m > 0.0 {
                sum += (sd / m).powi(2);
                count += 1;
            }
        }
        sum / count as f64
    };
    let v1 = rel_var(&estimates(2));
    let v2 = rel_var(&estimates(4));
    let ratio = v1 / v2;
    eprintln!("relative variance {v1} at N, {v2} at 2N: ratio {ratio}");
    assert!((1.8..=2.2).contains(&ratio), "variance ratio {ratio}");
}

#[test]
fn extremes_stay_finite() {
    let base = closed_box(2.0, 0.5, 5.0);
    let mesh = LightingMesh::build(
        &base,
        &MeshParams {
            target_elements: 300,
            ..Default::default()
        },
    );
    let ne = mesh.element_count();
    let finite = |acc: &FrameAccum| {
        let e = VertexIrradiance::reconstruct(&mesh, &[acc.indirect_data()], 0, None);
        assert!(e.e.iter().flatten().all(|x| x.is_finite() && *x >= 0.0));
        e
    };
    // One photon per frame.
    let one = PhotonSettings {
        batch_size: 1,
        ..settings(1, true)
    };
    let recs = run(&base, &mesh, &one, 1);
    assert_eq!(recs[0].photons, 1);
    finite(&FrameAccum::from_batches(0, ne, &[&recs[0]]));

    // A light of zero power: no photons are traced, Φ_Y = 0, the reconstruction is black.
    let mut dark = base.clone();
    dark.lights = vec![point_light(Vec3::ONE, 0.0)];
    let recs = run(&dark, &mesh, &settings(1, true), 2);
    let acc = FrameAccum::from_batches(0, ne, &recs.iter().collect::<Vec<_>>());
    assert_eq!(acc.phi_y, 0.0);
    assert_eq!(acc.photons, 2000);
    assert!(finite(&acc).e.iter().flatten().all(|&x| x == 0.0));
    // A light but no geometry: every photon escapes.
    let void = Scene {
        lights: vec![point_light(Vec3::ZERO, 1.0)],
        ..Default::default()
    };
    let void_mesh = LightingMesh::build(&void, &MeshParams::default());
    let recs = run(&void, &void_mesh, &settings(1, true), 1);
    assert!((luminance(recs[0].tallies.escaped) - 1000.0).abs() < 1e-6);
    // No lights at all: the same.
    dark.lights.clear();
    let recs = run(&dark, &mesh, &settings(1, true), 1);
    assert!(recs[0].indirect.is_empty() && recs[0].direct.is_empty());

    // No diffuse surfaces (a closed mirror box): nothing deposits, photons stop at d_max.
    let mut mirrors = base.clone();
    mirrors.materials = vec![Material {
        mirror: true,
        mirror_color: [0.9; 3],
        ..Default::default()
    }];
    let recs = run(&mirrors, &mesh, &settings(2, true), 2);
    for r in &recs {
        assert!(r.indirect.is_empty() && r.direct.is_empty());
        let t = &r.tallies;
        let sum = luminance(t.absorbed_expected) + luminance(t.truncated) + luminance(t.escaped);
        assert!(sum.is_finite() && sum > 0.0);
        assert!(luminance(t.truncated) > 0.0, "some photons reach d_max");
    }
    // Glass and glossy surfaces alongside diffuse ones: finite, and energy still balances.
    let mut mixed = base.clone();
    mixed.materials.push(Material {
        transmission: 1.0,
        roughness: 0.0,
        base_color: [1.0; 3],
        ..Default::default()
    });
    mixed.materials.push(Material {
        metallic: 1.0,
        roughness: 0.3,
        base_color: [0.9, 0.6, 0.3],
        ..Default::default()
    });
    mixed
        .meshes
        .push(cube("glass", 10, 1, Vec3::splat(0.3), Vec3::splat(0.8)));
    mixed.meshes.push(cube(
        "metal",
        11,
        2,
        Vec3::new(1.2, 0.2, 1.2),
        Vec3::splat(1.7),
    ));
    let mixed_mesh = LightingMesh::build(
        &mixed,
        &MeshParams {
            target_elements: 300,
            ..Default::default()
        },
    );
    let recs = run(&mixed, &mixed_mesh, &settings(3, true), 4);
    let acc = FrameAccum::from_batches(
        0,
        mixed_mesh.element_count(),
        &recs.iter().collect::<Vec<_>>(),
    );
    let e = VertexIrradiance::reconstruct(&mixed_mesh, &[acc.indirect_data()], 0, None);
    assert!(e.e.iter().flatten().all(|x| x.is_finite()));
    assert!(luminance(acc.tallies.deposited_indirect) > 0.0);

    // A huge emitter: β̃ is dimensionless, so the accumulators cannot overflow.
    let mut hot = base.clone();
    hot.lights = vec![point_light(Vec3::ONE, 1e30)];
    let recs = run(&hot, &mesh, &settings(4, true), 2);
    let acc = FrameAccum::from_batches(0, ne, &recs.iter().collect::<Vec<_>>());
    let e = finite(&acc);
    let peak = e.e.iter().map(|x| luminance(*x)).fold(0.0, f64::max);
    assert!(peak > 1e27 && peak.is_finite(), "{peak}");
}

#[test]
fn lambertian_disk_over_a_plane() {
    // A11.6: a disk of radius R at height h facing down, radiance L_e: below its centre
    // E = π·L_e·R²/(h² + R²). The vertex estimate is compared with the hat-weighted average
    // of E(x), E(x) by quadrature over the disk.
    let (r, h, le) = (0.5f64, 1.0f64, 2.0f32);
    let segments = 96;
    let mut positions = vec![Vec3::new(0.0, h as f32, 0.0)];
    for i in 0..segments {
        let a = 2.0 * std::f64::consts::PI * i as f64 / segments as f64;
        positions.push(Vec3::new(
            (r * a.cos()) as f32,
            h as f32,
            (r * a.sin()) as f32,
        ));
    }
    // Winding so the face normal points down (-y).
    let indices: Vec<[u32; 3]> = (0..segments as u32)
        .map(|i| [0, 1 + i, 1 + (i + 1) % segments as u32])
        .collect();
    let disk = glimpse_common::scene::Mesh {
        object_id: 2,
        name: "disk".into(),
        material: 1,
        positions,
        normals: None,
        uvs: None,
        indices,
        tangents: None,
        uvs1: None,
    };
    let scene = Scene {
        meshes: vec![plane(2.0), disk],
        materials: vec![
            grey(0.5),
            Material {
                base_color: [0.0; 3],
                emission: [le; 3],
                double_sided: false,
                ..Default::default()
            },
        ],
        ..Default::default()
    };
    let ps = PhotonScene::build(&scene);
    let e = &ps.emitters.emitters[0];
    let n = (e.kind_normal()).expect("area emitter");
    assert!(n.y < -0.99, "the disk faces down: {n}");
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            element_size: Some(4.0 * 2f64.sqrt() / 16.0),
            ..Default::default()
        },
    );
    let s = settings(77, true);
    let recs = trace_batches(&ps, &mesh, &s, 0, 0..120);
    let centre = mesh
        .verts
        .iter()
        .position(|v| v[1] == 0.0 && v[0].abs() < 1e-6 && v[2].abs() < 1e-6)
        .expect("a vertex under the centre");
    let estimate = |c: &[BatchRecord]| {
        let acc = FrameAccum::from_batches(0, mesh.element_count(), &c.iter().collect::<Vec<_>>());
        luminance(VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None).e[centre])
    };
    let groups: Vec<f64> = recs.chunks(12).map(estimate).collect();
    let (_, sd) = mean_sd(&groups);
    let sigma = sd / (groups.len() as f64).sqrt();
    let got = estimate(&recs);
    // E(x) at a point of the plane by polar quadrature over the disk.
    let e_at = |x: f64, z: f64| {
        let (nr, na) = (80, 160);
        let mut sum = 0.0;
        for i in 0..nr {
            let rr = r * (i as f64 + 0.5) / nr as f64;
            for j in 0..na {
                let a = 2.0 * std::f64::consts::PI * (j as f64 + 0.5) / na as f64;
                let (dx, dz) = (rr * a.cos() - x, rr * a.sin() - z);
                let d2 = dx * dx + dz * dz + h * h;
                let da = rr * (r / nr as f64) * (2.0 * std::f64::consts::PI / na as f64);
                sum += le as f64 * h * h / (d2 * d2) * da;
            }
        }
        sum
    };
    let on_axis = e_at(0.0, 0.0);
    let exact = std::f64::consts::PI * le as f64 * r * r / (h * h + r * r);
    assert!(
        (on_axis - exact).abs() < 1e-3 * exact,
        "quadrature {on_axis} vs {exact}"
    );
    // Hat-weighted average around the centre vertex.
    let (mut num, mut den) = (0.0, 0.0);
    for &(t, c) in mesh.incidence(centre) {
        let vs = mesh.elems[t as usize].map(|v| mesh.verts[v as usize]);
        let q = 8;
        for j in 0..q {
            for i in 0..q - j {
                let (b1, b2) = (
                    (i as f64 + 1.0 / 3.0) / q as f64,
                    (j as f64 + 1.0 / 3.0) / q as f64,
                );
                let w = [1.0 - b1 - b2, b1, b2];
                let x = vs[0][0] as f64 * w[0] + vs[1][0] as f64 * w[1] + vs[2][0] as f64 * w[2];
                let z = vs[0][2] as f64 * w[0] + vs[1][2] as f64 * w[1] + vs[2][2] as f64 * w[2];
                num += e_at(x, z) * w[c as usize];
                den += w[c as usize];
            }
        }
    }
    let want = num / den;
    eprintln!(
        "disk: E = {got:.4} ± {sigma:.4}, hat-averaged analytic {want:.4}, on-axis {exact:.4}"
    );
    assert!(
        (got - want).abs() <= 4.0 * sigma + 0.005 * want,
        "{got} vs {want}"
    );
}

#[test]
fn interpolated_irradiance_at_a_hit() {
    let scene = closed_box(2.0, 0.5, 5.0);
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 500,
            ..Default::default()
        },
    );
    // Constant vertex irradiance interpolates to that constant everywhere.
    let constant = VertexIrradiance {
        e: vec![[2.0, 1.0, 0.5]; mesh.vertex_count()],
    };
    let mut rng = glimpse_common::rng::Pcg32::new(1, 2);
    for _ in 0..1000 {
        let mi = (rng.next_u32() % 6) as usize;
        let ti = (rng.next_u32() % 2) as usize;
        let (a, b) = (rng.next_f32(), rng.next_f32());
        let (a, b) = if a + b > 1.0 {
            (1.0 - a, 1.0 - b)
        } else {
            (a, b)
        };
        let e = constant.at_mesh_tri(&mesh, mi, ti, a, b);
        for (x, y) in e.iter().zip([2.0, 1.0, 0.5]) {
            assert!((x - y).abs() < 1e-6);
        }
    }
    // At a source vertex the interpolation returns that lighting-mesh vertex's value, and
    // linear data is reproduced inside elements.
    let linear = VertexIrradiance {
        e: mesh
            .verts
            .iter()
            .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
            .collect(),
    };
    for _ in 0..1000 {
        let mi = (rng.next_u32() % 6) as usize;
        let ti = (rng.next_u32() % 2) as usize;
        let (a, b) = (rng.next_f32(), rng.next_f32());
        let (a, b) = if a + b > 1.0 {
            (1.0 - a, 1.0 - b)
        } else {
            (a, b)
        };
        let m = &scene.meshes[mi];
        let p = m.indices[ti].map(|i| m.positions[i as usize]);
        let x = p[0] + (p[1] - p[0]) * a + (p[2] - p[0]) * b;
        let e = linear.at_mesh_tri(&mesh, mi, ti, a, b);
        assert!((Vec3::from(e) - x).length() < 1e-5, "{e:?} vs {x}");
    }
    // Out-of-range triangles give black, not a panic.
    assert_eq!(constant.at(&mesh, 1_000_000, 0.2, 0.2), [0.0; 3]);
}

#[test]
fn mesh_irradiance_feeds_the_renderers_indirect_hook() {
    use glimpse_worker::render::IndirectDiffuse;
    let scene = closed_box(2.0, 0.5, 5.0);
    let mesh = std::sync::Arc::new(LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 200,
            ..Default::default()
        },
    ));
    let e: Vec<[f64; 3]> = (0..mesh.vertex_count())
        .map(|v| [v as f64, 1.0, 2.0])
        .collect();
    let hook = reconstruct::MeshIndirect {
        mesh: mesh.clone(),
        irradiance: VertexIrradiance { e: e.clone() },
    };
    // A hit at corner 0 of triangle 1 of wall 3 returns that vertex's value.
    let m = 3usize;
    let hit = glimpse_worker::render::SurfaceHit {
        position: scene.meshes[m].positions[0],
        geometric_normal: Vec3::Y,
        shading_normal: Vec3::Y,
        front_face: true,
        uv: glam::Vec2::ZERO,
        mesh: m as u32,
        triangle: 1,
        barycentric: glam::Vec2::ZERO,
        object_id: 4,
        material: 0,
        t: 1.0,
        tangent: Default::default(),
        uv1: Default::default(),
    };
    let got = hook.irradiance(&hit);
    let (elem, _) = mesh.locate(mesh.global_tri(m, 1), 0.0, 0.0);
    let v = mesh.elems[elem as usize][0] as usize;
    assert_eq!(got, [v as f32, 1.0, 2.0]);
    // An unknown mesh is black.
    let far = glimpse_worker::render::SurfaceHit { mesh: 99, ..hit };
    assert_eq!(hook.irradiance(&far), [0.0; 3]);
}

/// Photons from a point light at the centre of an absorbing glass ball (radius 1 m,
/// σ = 1 m⁻¹): each pass loses exp(−σ·d) where it leaves the solid, so the escaping share is
/// τ(1 − F) / (1 − F·τ²) with τ = exp(−σ·r) and F = 0.04 at normal incidence; the rest is
/// absorbed, and the tallies balance.
#[test]
fn an_absorbing_ball_lets_out_what_beer_lambert_says() {
    let scene = Scene {
        meshes: vec![glimpse_worker::render::scenes::sphere(
            Vec3::ZERO,
            1.0,
            96,
            48,
        )],
        materials: vec![Material {
            transmission: 1.0,
            roughness: 0.0,
            base_color: [1.0; 3],
            attenuation: [1.0; 3],
            ..Default::default()
        }],
        lights: vec![point_light(Vec3::ZERO, 1.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 300,
            ..Default::default()
        },
    );
    let recs = run(&scene, &mesh, &settings(7, false), 20);
    let (mut emitted, mut escaped, mut balance) = (0.0, 0.0, Vec::new());
    for r in &recs {
        let t = &r.tallies;
        emitted += luminance(t.emitted);
        escaped += luminance(t.escaped);
        balance.push(
            luminance(t.emitted)
                - luminance(t.absorbed_expected)
                - luminance(t.truncated)
                - luminance(t.escaped),
        );
    }
    let (tau, f) = ((-1.0f64).exp(), 0.04);
    let expected = tau * (1.0 - f) / (1.0 - f * tau * tau);
    let share = escaped / emitted;
    eprintln!("escaped {share:.4}, Beer–Lambert {expected:.4}");
    assert!(
        (share - expected).abs() < 0.01,
        "escaped {share:.4} of the light, Beer–Lambert says {expected:.4}"
    );
    let (m, sd) = mean_sd(&balance);
    assert!(m.abs() <= 4.0 * sd / (recs.len() as f64).sqrt() + 1e-9);
}

/// Rough glass (glTF transmission of roughness 0.5) around a point light, thin-walled and
/// solid: the photons leave through microfacets, and a lossless dielectric lets out all its
/// light but what single-scattering GGX loses: head-on, each crossing keeps the lobe's albedo
/// E = 0.916 (the quadrature in `render_analytic.rs`), so E(1 − F)/(1 − E·F) ≈ 0.913 leaves
/// with F = 0.04 (the reflected part crosses again); a smooth ball lets out everything.
#[test]
fn rough_glass_around_a_light_lets_nearly_all_of_it_out() {
    for thin_walled in [true, false] {
        let scene = Scene {
            meshes: vec![glimpse_worker::render::scenes::sphere(
                Vec3::ZERO,
                1.0,
                96,
                48,
            )],
            materials: vec![Material {
                transmission: 1.0,
                roughness: 0.5,
                gltf_brdf: true,
                thin_walled,
                base_color: [1.0; 3],
                ..Default::default()
            }],
            lights: vec![point_light(Vec3::ZERO, 1.0)],
            ..Default::default()
        };
        let mesh = LightingMesh::build(
            &scene,
            &MeshParams {
                target_elements: 300,
                ..Default::default()
            },
        );
        let recs = run(&scene, &mesh, &settings(3, false), 10);
        let (emitted, escaped) = recs.iter().fold((0.0, 0.0), |(e, x), r| {
            (
                e + luminance(r.tallies.emitted),
                x + luminance(r.tallies.escaped),
            )
        });
        let share = escaped / emitted;
        eprintln!("rough glass (thin {thin_walled}): {share:.4} escaped");
        assert!(
            (share - 0.913).abs() < 0.015,
            "thin {thin_walled}: {share:.4} of the light escaped"
        );
    }
}

/// `image` as the photon tracer's environment (the settings name an image file; the scene
/// carries its pixels, as a loaded scene would).
fn image_environment(image: &EnvironmentImage, rotation_deg: f32) -> SharedEnvironment {
    let settings = RenderSettings {
        environment: Some(Environment::Image("env.exr".into())),
        environment_rotation_deg: rotation_deg,
        ..Default::default()
    };
    SharedEnvironment::new(Some(image), &settings).expect("an image environment")
}

/// The direct (first-hit) luminance power the photons bring to `scene`'s surfaces, W, and its
/// standard error over batches.
fn direct_power(scene: &Scene, environment: &SharedEnvironment, batches: u32) -> (f64, f64) {
    let mesh = LightingMesh::build(
        scene,
        &MeshParams {
            target_elements: 200,
            ..Default::default()
        },
    );
    let shared = PhotonShared {
        environment: Some(environment.clone()),
        ..Default::default()
    };
    let ps = PhotonScene::build_lit(scene, &shared);
    let recs = trace_batches(&ps, &mesh, &settings(77, true), 0, 0..batches);
    let per_batch: Vec<f64> = recs
        .iter()
        .map(|r| luminance(r.tallies.deposited_direct) * r.phi_y / r.photons as f64)
        .collect();
    let (m, sd) = mean_sd(&per_batch);
    (m, sd / (per_batch.len() as f64).sqrt())
}

/// A one-sided plane under an environment that is 2 above the horizon and 0.5 below receives
/// E = π·L of the half it faces (luminance: the image is grey), whichever way it faces and
/// however the image is turned: the environment's photons arrive from where its light is.
#[test]
fn a_plane_under_a_two_tone_environment_gets_pi_l_of_the_half_it_faces() {
    let (w, h) = (64u32, 32u32);
    let image = EnvironmentImage {
        width: w,
        height: h,
        texels: (0..w * h)
            .map(|i| if i / w < h / 2 { [2.0; 3] } else { [0.5; 3] })
            .collect(),
    };
    let half = 0.5f32;
    for (rotation, facing_up) in [(0.0, true), (0.0, false), (70.0, true)] {
        let mut plane = plane(half);
        if !facing_up {
            for t in &mut plane.indices {
                t.swap(1, 2);
            }
            plane.normals = Some(vec![Vec3::NEG_Y; 4]);
        }
        let scene = Scene {
            meshes: vec![plane],
            materials: vec![Material {
                double_sided: false,
                ..grey(0.5)
            }],
            environment: Some(image.clone()),
            ..Default::default()
        };
        let (power, err) = direct_power(&scene, &image_environment(&image, rotation), 200);
        let area = (2.0 * half as f64).powi(2);
        let want = std::f64::consts::PI * if facing_up { 2.0 } else { 0.5 } * area;
        eprintln!(
            "facing up {facing_up}, turned {rotation}°: {power:.4} ± {err:.4} W, π·L·A = {want:.4}"
        );
        // The bilinear horizon blurs ±½ texel (≈0.3 % of the cosine-weighted light).
        assert!(
            (power - want).abs() < 4.0 * err + 0.01 * want,
            "{power:.4} ± {err:.4} W on the plane, π·L·A = {want:.4}"
        );
    }
}

/// A convex body in any environment intercepts (A/4)·∫L dω (Cauchy: its mean projected
/// area is a quarter of its surface): a ball under the procedural sky, whose sun holds most
/// of the light, and under a uniform environment.
#[test]
fn a_ball_intercepts_a_quarter_of_its_area_times_the_environments_integral() {
    let ball = glimpse_worker::render::scenes::sphere(Vec3::new(0.3, 1.0, -0.2), 0.5, 48, 24);
    let area: f64 = ball
        .indices
        .iter()
        .map(|t| {
            let p = t.map(|i| ball.positions[i as usize].as_dvec3());
            0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length()
        })
        .sum();
    let sky = glimpse_common::environment::sky(256, 128);
    // ∫L dω by quadrature of the image's own bilinear radiance, on a grid finer than its texels.
    let light = image_environment(&sky, 0.0);
    let (qw, qh) = (1024, 512);
    let mut integral = 0.0f64;
    for y in 0..qh {
        for x in 0..qw {
            let uv = glam::Vec2::new((x as f32 + 0.5) / qw as f32, (y as f32 + 0.5) / qh as f32);
            let d = glimpse_common::environment::direction_of(uv);
            let solid = std::f64::consts::TAU / qw as f64 * std::f64::consts::PI / qh as f64
                * (1.0 - (d.y * d.y) as f64).max(0.0).sqrt();
            let l = light.light().expect("a light").radiance(d);
            integral += luminance(l.to_array().map(f64::from)) * solid;
        }
    }
    let uniform = SharedEnvironment::new(
        None,
        &RenderSettings {
            environment: Some(Environment::Uniform([0.2, 0.4, 0.6])),
            ..Default::default()
        },
    )
    .expect("a uniform environment");
    let uniform_integral = 4.0 * std::f64::consts::PI * luminance([0.2, 0.4, 0.6]);
    for (environment, integral, what) in [
        (&light, integral, "sky"),
        (&uniform, uniform_integral, "uniform"),
    ] {
        let scene = Scene {
            meshes: vec![ball.clone()],
            materials: vec![grey(0.5)],
            environment: Some(sky.clone()),
            ..Default::default()
        };
        let (power, err) = direct_power(&scene, environment, 200);
        let want = area / 4.0 * integral;
        eprintln!("{what}: {power:.4} ± {err:.4} W on the ball, A/4·∫L dω = {want:.4}");
        assert!(
            (power - want).abs() < 4.0 * err + 0.005 * want,
            "{what}: {power:.4} ± {err:.4} W on the ball, A/4·∫L dω = {want:.4}"
        );
    }
}

/// A grid plane [−1, 1]² facing up, `n`×`n` quads.
fn grid_plane(n: u32) -> glimpse_common::scene::Mesh {
    let mut positions = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let (x, z) = (i as f32 / n as f32, j as f32 / n as f32);
            positions.push(Vec3::new(2.0 * x - 1.0, 0.0, 2.0 * z - 1.0));
        }
    }
    let mut indices = Vec::new();
    let at = |i: u32, j: u32| j * (n + 1) + i;
    for j in 0..n {
        for i in 0..n {
            indices.push([at(i, j), at(i, j + 1), at(i + 1, j + 1)]);
            indices.push([at(i, j), at(i + 1, j + 1), at(i + 1, j)]);
        }
    }
    glimpse_common::scene::Mesh {
        object_id: 1,
        name: "grid".into(),
        material: 0,
        normals: Some(vec![Vec3::Y; positions.len()]),
        positions,
        uvs: None,
        uvs1: None,
        tangents: None,
        indices,
    }
}

/// A plane that deforms (stretched along x by 0.75 at one edge to 1.75 at the other, as a skin
/// or a scale animation would) under a light straight above it keeps irradiance E₀ = the
/// light's everywhere: the flux its stretched triangles catch spreads over their posed areas,
/// not their rest areas (which would make the stretched edge 1.75× too bright).
#[test]
fn a_deformed_plane_keeps_the_irradiance_of_its_posed_area() {
    let rest = Scene {
        meshes: vec![grid_plane(8)],
        materials: vec![grey(0.5)],
        lights: vec![glimpse_common::scene::PunctualLight::Directional {
            direction: Vec3::NEG_Y,
            irradiance: [1.0; 3],
        }],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &rest,
        &MeshParams {
            target_elements: 2000,
            ..Default::default()
        },
    );
    let mut posed = rest.clone();
    for p in &mut posed.meshes[0].positions {
        p.x *= 1.25 + 0.5 * p.z;
    }
    let areas = mesh
        .posed_vertex_areas(&posed)
        .expect("the stretched plane has other areas");
    let total: f64 = areas.iter().sum();
    let rest_total: f64 = mesh.vert_area.iter().sum();
    assert!(
        (total / rest_total - 1.25).abs() < 1e-6,
        "{total} / {rest_total}"
    );
    assert!(
        mesh.posed_vertex_areas(&rest).is_none(),
        "at rest: unchanged"
    );

    let ps = PhotonScene::build(&posed);
    let recs = trace_batches(&ps, &mesh, &settings(9, true), 0, 0..400);
    let acc = FrameAccum::from_batches(0, mesh.element_count(), &recs.iter().collect::<Vec<_>>());
    let e = VertexIrradiance::reconstruct(&mesh, &[acc.direct_data()], 0, None)
        .on_posed_areas(&mesh, &areas);
    // Interior vertices (boundary ones have half a hat), by the stretch at their rest place.
    let (mut narrow, mut wide) = (Vec::new(), Vec::new());
    for (v, p) in mesh.verts.iter().enumerate() {
        if p[0].abs() > 0.95 || p[2].abs() > 0.95 {
            continue;
        }
        let y = luminance(e.e[v]);
        if p[2] < -0.5 {
            narrow.push(y);
        } else if p[2] > 0.5 {
            wide.push(y);
        }
    }
    let (n, sn) = mean_sd(&narrow);
    let (w, sw) = mean_sd(&wide);
    eprintln!("E on the narrowed edge {n:.4} ± {sn:.4}, on the widened edge {w:.4} ± {sw:.4}");
    for (m, what) in [(n, "narrowed"), (w, "widened")] {
        assert!(
            (m - 1.0).abs() < 0.03,
            "{what} edge: E = {m:.4}, the light gives 1"
        );
    }
}

/// The closed box with a checkered base-colour texture (albedo 0.2 and 0.8 in squares a
/// quarter of a wall wide, the factor 1): photons scatter by the texel they land on, so the
/// box holds Φ/(1 − ρ̄) with ρ̄ = 0.5, the texture's mean — not the factor's 1, which would
/// keep every photon until it is truncated.
#[test]
fn a_textured_box_scatters_by_its_texels() {
    let size = 16u32;
    let checker = glimpse_common::scene::Texture {
        name: "checker".into(),
        width: size,
        height: size,
        texels: (0..size * size)
            .map(|i| {
                let (x, y) = (i % size / 2, i / size / 2);
                if (x + y) % 2 == 0 { [0.2; 3] } else { [0.8; 3] }
            })
            .collect(),
        alpha: Vec::new(),
    };
    let mut scene = closed_box(2.0, 1.0, 5.0);
    scene.textures = vec![checker];
    scene.materials[0].base_color_texture = Some(glimpse_common::scene::TextureRef::plain(0));
    for wall in &mut scene.meshes {
        wall.uvs = Some(vec![
            glam::Vec2::new(0.0, 0.0),
            glam::Vec2::new(1.0, 0.0),
            glam::Vec2::new(1.0, 1.0),
            glam::Vec2::new(0.0, 1.0),
        ]);
    }
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 1500,
            ..Default::default()
        },
    );
    let recs = run(&scene, &mesh, &settings(13, true), 60);
    let incident: Vec<f64> = recs
        .iter()
        .map(|r| luminance(r.tallies.deposited_direct) + luminance(r.tallies.deposited_indirect))
        .collect();
    let (m, sd) = mean_sd(&incident);
    let err = sd / (incident.len() as f64).sqrt();
    let want = 1000.0 / (1.0 - 0.5);
    eprintln!("incident per 1000 photons: {m:.1} ± {err:.1}, Φ/(1 − ρ̄) = {want}");
    assert!(
        (m - want).abs() < 4.0 * err + 0.02 * want,
        "incident {m:.1} ± {err:.1} per 1000 photons, Φ/(1 − ρ̄) = {want}"
    );
}

/// The share of a point light's photons that a black glTF plane 1 m below it sends back up
/// through its layers, against the quadrature over the plane of each layer's glTF reflectance
/// (`f(cos)`: per channel) times the solid angle it covers, plus the half that leaves upwards.
fn layered_plane_escape(material: Material, reflectance: impl Fn(f64) -> [f64; 3]) {
    let h = 3.0f32;
    let scene = Scene {
        meshes: vec![plane(h)],
        materials: vec![material],
        lights: vec![point_light(Vec3::new(0.0, 1.0, 0.0), 1.0)],
        ..Default::default()
    };
    let mesh = LightingMesh::build(
        &scene,
        &MeshParams {
            target_elements: 200,
            ..Default::default()
        },
    );
    let batches = 300;
    let recs = run(&scene, &mesh, &settings(31, false), batches);
    let (mut emitted, mut escaped) = ([0.0; 3], [0.0; 3]);
    for r in &recs {
        for ch in 0..3 {
            emitted[ch] += r.tallies.emitted[ch];
            escaped[ch] += r.tallies.escaped[ch];
        }
    }
    // The plane's solid angle seen from the light, cell by cell.
    let n = 600;
    let cell = 2.0 * h as f64 / n as f64;
    let (mut hit, mut back) = (0.0, [0.0; 3]);
    for i in 0..n {
        for j in 0..n {
            let (x, z) = (
                -(h as f64) + (i as f64 + 0.5) * cell,
                -(h as f64) + (j as f64 + 0.5) * cell,
            );
            let r2 = x * x + z * z + 1.0;
            let cos = 1.0 / r2.sqrt();
            let share = cos / r2 * cell * cell / (4.0 * std::f64::consts::PI);
            hit += share;
            let f = reflectance(cos);
            for ch in 0..3 {
                back[ch] += share * f[ch];
            }
        }
    }
    let photons = (batches * 1000) as f64;
    for ch in 0..3 {
        let got = escaped[ch] / emitted[ch];
        let want = 1.0 - hit + back[ch];
        // Each photon escapes or not: binomial noise.
        let sd = (want * (1.0 - want) / photons).sqrt();
        eprintln!(
            "channel {ch}: {got:.5} escaped, quadrature {want:.5} (reflected {:.5})",
            back[ch]
        );
        assert!(
            (got - want).abs() < 4.0 * sd,
            "channel {ch}: {got:.5} of the light escaped, the layers say {want:.5}"
        );
    }
}

/// glTF's Schlick Fresnel F0 + (f90 − F0)(1 − cos)⁵.
fn schlick(f0: f64, f90: f64, cos: f64) -> f64 {
    f0 + (f90 - f0) * (1.0 - cos).powi(5)
}

/// A black glTF base reflects only its dielectric layer, as `KHR_materials_specular` sets it
/// (here a red specular colour: F0 = 0.04 in red only, f90 = 1 in every channel); with the
/// specular factor 0 it reflects nothing at all.
#[test]
fn a_black_plane_reflects_its_specular_layer() {
    layered_plane_escape(
        Material {
            specular: 1.0,
            specular_color: [1.0, 0.0, 0.0],
            ..unreflecting_black()
        },
        |c| {
            [
                schlick(0.04, 1.0, c),
                schlick(0.0, 1.0, c),
                schlick(0.0, 1.0, c),
            ]
        },
    );
    layered_plane_escape(unreflecting_black(), |_| [0.0; 3]);
}

/// A black glTF base whose own dielectric layer reflects nothing (specular factor 0).
fn unreflecting_black() -> Material {
    Material {
        base_color: [0.0; 3],
        roughness: 0.0,
        specular: 0.0,
        gltf_brdf: true,
        ..Default::default()
    }
}

/// A smooth clear coat (`KHR_materials_clearcoat`, F0 = 0.04) over a black base whose own
/// layer reflects nothing: the coat's Fresnel, weighted by its factor, is all that comes back.
#[test]
fn a_clear_coat_reflects_its_fresnel_over_a_black_base() {
    let weight = 0.75;
    layered_plane_escape(
        Material {
            clearcoat: weight as f32,
            clearcoat_roughness: 0.0,
            ..unreflecting_black()
        },
        |c| [weight * schlick(0.04, 1.0, c); 3],
    );
}

/// A white sheen (`KHR_materials_sheen`) on a black base returns the sheen lobe's directional
/// albedo at each incidence (the renderer's table).
#[test]
fn a_sheen_returns_its_directional_albedo() {
    let roughness = 0.5f32;
    layered_plane_escape(
        Material {
            sheen_color: [1.0; 3],
            sheen_roughness: roughness,
            ..unreflecting_black()
        },
        |c| [glimpse_worker::render::sheen::albedo(c as f32, roughness * roughness) as f64; 3],
    );
}
