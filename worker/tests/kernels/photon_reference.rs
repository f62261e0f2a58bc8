//! The photon mesh solution converges to the right answer (docs/render-spec.md A4.3): on the
//! shared, all-diffuse Cornell box (`../shared/scenes/cornell-box-mcguire/CornellBox-Original.obj`)
//! the indirect irradiance the `Solve` task stores is compared with an independent estimate made
//! here — a path tracer with next-event estimation over the scene's own triangles, brute-force
//! intersection, no code shared with the photon tracer or the renderer.
//!
//! `cargo test -p glimpse-worker --release --test kernels photon_reference -- --nocapture` prints
//! every point.

use std::f64::consts::PI;
use std::sync::Arc;

use glam::DVec3;
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::rng::Pcg32;
use glimpse_common::scene::{LoadOptions, Scene, load};
use glimpse_common::shared_dir::shared_scenes_dir;
use glimpse_worker::dynamic;
use glimpse_worker::photon::reconstruct::VertexIrradiance;
use glimpse_worker::photon::*;
use glimpse_worker::render::environment::SharedEnvironment;
use rayon::prelude::*;

fn cornell() -> Arc<Scene> {
    let path = shared_scenes_dir().join("cornell-box-mcguire/CornellBox-Original.obj");
    Arc::new(
        load(
            &path,
            &LoadOptions {
                default_light: false,
                ..Default::default()
            },
        )
        .expect("the shared Cornell box loads"),
    )
}

/// The scene's triangles as the reference sees them, in the global order of the lighting mesh
/// (mesh by mesh).
struct Tri {
    p: [DVec3; 3],
    normal: DVec3,
    albedo: [f64; 3],
    emission: [f64; 3],
    double_sided: bool,
    area: f64,
}

struct Reference {
    tris: Vec<Tri>,
    /// A uniform environment's radiance (W·sr⁻¹·m⁻²), lighting what sees the sky.
    sky: Option<[f64; 3]>,
    /// Emissive triangles and their cumulative areas (uniform sampling by area).
    lights: Vec<usize>,
    light_cdf: Vec<f64>,
}

struct Hit {
    tri: usize,
    t: f64,
    b1: f64,
    b2: f64,
}

impl Reference {
    fn new(scene: &Scene) -> Self {
        let mut tris = Vec::new();
        for m in &scene.meshes {
            let mat = &scene.materials[m.material as usize];
            for t in &m.indices {
                let p = t.map(|i| m.positions[i as usize].as_dvec3());
                let c = (p[1] - p[0]).cross(p[2] - p[0]);
                tris.push(Tri {
                    p,
                    normal: c.normalize(),
                    area: 0.5 * c.length(),
                    albedo: mat.base_color.map(|x| x as f64),
                    emission: mat.emission.map(|x| x as f64),
                    double_sided: mat.double_sided,
                });
            }
        }
        let lights: Vec<usize> = (0..tris.len())
            .filter(|&i| tris[i].emission.iter().any(|&e| e > 0.0))
            .collect();
        let mut acc = 0.0;
        let light_cdf = lights
            .iter()
            .map(|&i| {
                acc += tris[i].area;
                acc
            })
            .collect();
        Reference {
            tris,
            sky: None,
            lights,
            light_cdf,
        }
    }

    /// Möller–Trumbore over every triangle.
    fn intersect(&self, o: DVec3, d: DVec3, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (i, tri) in self.tris.iter().enumerate() {
            let e1 = tri.p[1] - tri.p[0];
            let e2 = tri.p[2] - tri.p[0];
            let pv = d.cross(e2);
            let det = e1.dot(pv);
            if det.abs() < 1e-14 {
                continue;
            }
            let inv = 1.0 / det;
            let tv = o - tri.p[0];
            let b1 = tv.dot(pv) * inv;
            if !(0.0..=1.0).contains(&b1) {
                continue;
            }
            let qv = tv.cross(e1);
            let b2 = d.dot(qv) * inv;
            if b2 < 0.0 || b1 + b2 > 1.0 {
                continue;
            }
            let t = e2.dot(qv) * inv;
            if t > 1e-7 && t < t_max && best.as_ref().is_none_or(|b| t < b.t) {
                best = Some(Hit { tri: i, t, b1, b2 });
            }
        }
        best
    }

    fn point(&self, h: &Hit) -> DVec3 {
        let p = &self.tris[h.tri].p;
        p[0] + (p[1] - p[0]) * h.b1 + (p[2] - p[0]) * h.b2
    }

    /// Direct irradiance at `x` (normal `n`, facing the side the light may come from) from
    /// the emitters and the sky, one sample of each.
    fn direct_irradiance(&self, x: DVec3, n: DVec3, rng: &mut Pcg32) -> [f64; 3] {
        let mut e = self.emitter_irradiance(x, n, rng);
        if let Some(sky) = self.sky {
            // Cosine-weighted: E = π·L where the direction escapes.
            let d = cosine_dir(n, rng);
            if self.intersect(x + n * 1e-6, d, f64::INFINITY).is_none() {
                for ch in 0..3 {
                    e[ch] += PI * sky[ch];
                }
            }
        }
        e
    }

    fn emitter_irradiance(&self, x: DVec3, n: DVec3, rng: &mut Pcg32) -> [f64; 3] {
        let Some(&total) = self.light_cdf.last() else {
            return [0.0; 3];
        };
        let u = rng.next_f64() * total;
        let k = self
            .light_cdf
            .partition_point(|&c| c <= u)
            .min(self.lights.len() - 1);
        let light = &self.tris[self.lights[k]];
        let (r1, r2) = (rng.next_f64().sqrt(), rng.next_f64());
        let y = light.p[0] * (1.0 - r1) + light.p[1] * (r1 * (1.0 - r2)) + light.p[2] * (r1 * r2);
        let to = y - x;
        let d2 = to.length_squared();
        let d = d2.sqrt();
        let w = to / d;
        let cos_x = n.dot(w);
        let cos_l = -light.normal.dot(w);
        let cos_l = if light.double_sided {
            cos_l.abs()
        } else {
            cos_l
        };
        if cos_x <= 0.0 || cos_l <= 0.0 {
            return [0.0; 3];
        }
        if self
            .intersect(x + n * 1e-6, w, d * (1.0 - 1e-6))
            .is_some_and(|h| h.tri != self.lights[k])
        {
            return [0.0; 3];
        }
        let g = cos_x * cos_l / d2 * total;
        light.emission.map(|l| l * g)
    }

    /// One path's estimate of the indirect irradiance at `x` (normal `n`): E = π·L, L the
    /// radiance reflected towards `x` by the surfaces it sees (their emission excluded).
    fn indirect_sample(&self, x: DVec3, n: DVec3, rng: &mut Pcg32) -> [f64; 3] {
        let mut out = [0.0; 3];
        let mut throughput = [PI; 3];
        let (mut origin, mut normal) = (x, n);
        for depth in 0..64 {
            let dir = cosine_dir(normal, rng);
            let Some(hit) = self.intersect(origin + normal * 1e-6, dir, f64::INFINITY) else {
                break;
            };
            let tri = &self.tris[hit.tri];
            let y = self.point(&hit);
            let ny = if tri.normal.dot(dir) < 0.0 {
                tri.normal
            } else if tri.double_sided {
                -tri.normal
            } else {
                break;
            };
            let e = self.direct_irradiance(y, ny, rng);
            for ch in 0..3 {
                throughput[ch] *= tri.albedo[ch];
                out[ch] += throughput[ch] / PI * e[ch];
            }
            // Russian roulette after the first bounces.
            if depth >= 3 {
                let q = (throughput.iter().fold(0.0f64, |a, &b| a.max(b)) / PI).min(0.95);
                if rng.next_f64() >= q {
                    break;
                }
                throughput = throughput.map(|t| t / q);
            }
            origin = y;
            normal = ny;
        }
        out
    }

    fn indirect_irradiance(&self, x: DVec3, n: DVec3, paths: u32, seed: u64) -> [f64; 3] {
        let chunks = 64u32;
        let sums: Vec<[f64; 3]> = (0..chunks)
            .into_par_iter()
            .map(|c| {
                let mut rng = Pcg32::new(seed, c as u64);
                let mut s = [0.0; 3];
                for _ in 0..paths / chunks {
                    let v = self.indirect_sample(x, n, &mut rng);
                    for ch in 0..3 {
                        s[ch] += v[ch];
                    }
                }
                s
            })
            .collect();
        let mut s = [0.0; 3];
        for c in sums {
            for ch in 0..3 {
                s[ch] += c[ch];
            }
        }
        s.map(|x| x / (paths / chunks * chunks) as f64)
    }
}

fn cosine_dir(n: DVec3, rng: &mut Pcg32) -> DVec3 {
    let (u1, u2) = (rng.next_f64(), rng.next_f64());
    let r = u1.sqrt();
    let phi = 2.0 * PI * u2;
    let (t, b) = n.any_orthonormal_pair();
    (t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt()).normalize()
}

fn luminance(c: [f64; 3]) -> f64 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

/// A surface point seen from inside the box, looking at `target`.
struct Probe {
    name: String,
    x: DVec3,
    n: DVec3,
    tri: usize,
    b1: f64,
    b2: f64,
}

fn probe(reference: &Reference, name: &str, target: DVec3) -> Probe {
    let eye = DVec3::new(0.0, 1.0, 0.9);
    let d = (target - eye).normalize();
    let hit = reference
        .intersect(eye, d, f64::INFINITY)
        .unwrap_or_else(|| panic!("the probe towards {name} hits the box"));
    let normal = reference.tris[hit.tri].normal;
    Probe {
        name: name.to_string(),
        x: reference.point(&hit),
        n: if normal.dot(d) < 0.0 { normal } else { -normal },
        tri: hit.tri,
        b1: hit.b1,
        b2: hit.b2,
    }
}

/// The production photon solution of the box (the static scene's `Solve` task) from
/// `photons` photons, lit also by `environment`.
fn solution(
    scene: &Scene,
    environment: Option<&SharedEnvironment>,
    mesh: &LightingMesh,
    photons: u32,
    seed: u64,
) -> VertexIrradiance {
    let shared = PhotonShared {
        environment: environment.cloned(),
        ..Default::default()
    };
    let ps = PhotonScene::build_lit(scene, &shared);
    let settings = PhotonSettings {
        job_seed: seed,
        batch_size: 1000,
        ..Default::default()
    };
    dynamic::solve(
        mesh,
        trace_batches(&ps, mesh, &settings, 0, 0..photons / 1000),
    )
}

#[test]
fn the_cornell_mesh_solution_matches_a_path_traced_reference() {
    let scene = cornell();
    let reference = Reference::new(&scene);
    let mesh = LightingMesh::build(&scene, &MeshParams::default());
    let targets = [
        ("back wall", DVec3::new(0.5, 1.0, -1.04)),
        ("back wall high", DVec3::new(0.0, 1.6, -1.04)),
        ("left wall", DVec3::new(-1.01, 1.0, 0.4)),
        ("right wall", DVec3::new(1.0, 1.3, -0.3)),
        ("floor front left", DVec3::new(-0.5, 0.0, 0.6)),
        ("floor back right", DVec3::new(0.6, 0.0, -0.6)),
        ("ceiling front", DVec3::new(0.0, 1.99, 0.6)),
        ("ceiling back left", DVec3::new(-0.6, 1.99, -0.6)),
        ("short box top", DVec3::new(0.33, 0.6, 0.38)),
        ("tall box top", DVec3::new(-0.34, 1.2, -0.29)),
        ("short box front", DVec3::new(0.24, 0.3, 0.66)),
    ];
    compare_at_probes(
        &scene,
        &reference,
        &mesh,
        None,
        &targets,
        2_000_000,
        (0.03, 0.10),
    );
}

/// The open Cornell box with its lamp off, lit only by a uniform white sky through its open
/// front: the environment's photons must give the indirect light the reference's paths
/// (cosine-weighted towards the sky) give.
#[test]
fn the_cornell_box_under_a_sky_matches_a_path_traced_reference() {
    let mut dark = (*cornell()).clone();
    for m in &mut dark.materials {
        m.emission = [0.0; 3];
    }
    let sky = [1.0f32; 3];
    let mut reference = Reference::new(&dark);
    reference.sky = Some(sky.map(f64::from));
    let settings = RenderSettings {
        environment: Some(Environment::Uniform(sky)),
        ..Default::default()
    };
    let environment = SharedEnvironment::new(None, &settings).expect("a uniform sky");
    let mesh = LightingMesh::build(&dark, &MeshParams::default());
    let targets = [
        ("back wall", DVec3::new(0.5, 1.0, -1.04)),
        ("left wall", DVec3::new(-1.01, 1.0, 0.4)),
        ("right wall", DVec3::new(1.0, 1.3, -0.3)),
        ("floor back right", DVec3::new(0.6, 0.0, -0.6)),
        ("ceiling back left", DVec3::new(-0.6, 1.99, -0.6)),
        ("ceiling front", DVec3::new(0.0, 1.99, 0.6)),
        ("short box top", DVec3::new(0.33, 0.6, 0.38)),
        ("tall box top", DVec3::new(-0.34, 1.2, -0.29)),
    ];
    compare_at_probes(
        &dark,
        &reference,
        &mesh,
        Some(&environment),
        &targets,
        4_000_000,
        (0.04, 0.12),
    );
}

/// The photon solution against the reference's indirect irradiance at probes towards
/// `targets`: the geometric mean ratio within `tolerance.0` of 1 and every point within
/// `tolerance.1`.
fn compare_at_probes(
    scene: &Scene,
    reference: &Reference,
    mesh: &LightingMesh,
    environment: Option<&SharedEnvironment>,
    targets: &[(&str, DVec3)],
    photons: u32,
    tolerance: (f64, f64),
) {
    let probes: Vec<Probe> = targets
        .iter()
        .map(|(name, t)| probe(reference, name, *t))
        .collect();
    let truth: Vec<[f64; 3]> = probes
        .iter()
        .enumerate()
        .map(|(i, p)| reference.indirect_irradiance(p.x, p.n, 64_000, 0xc0ffee + i as u64))
        .collect();
    let e = solution(scene, environment, mesh, photons, 7);
    let at = |p: &Probe| {
        e.at(mesh, p.tri as u32, p.b1 as f32, p.b2 as f32)
            .map(f64::from)
    };

    let mut log_ratio_sum = 0.0;
    let mut worst = 0.0f64;
    for (p, t) in probes.iter().zip(&truth) {
        let m = at(p);
        let ratio = luminance(m) / luminance(*t);
        eprintln!(
            "{:<18} at ({:+.2} {:+.2} {:+.2}): mesh {:.4} path-traced {:.4} W/m², ratio {ratio:.3}",
            p.name,
            p.x.x,
            p.x.y,
            p.x.z,
            luminance(m),
            luminance(*t)
        );
        log_ratio_sum += ratio.ln();
        worst = worst.max((ratio - 1.0).abs());
    }
    let mean_ratio = (log_ratio_sum / probes.len() as f64).exp();
    eprintln!(
        "geometric mean ratio {mean_ratio:.4}, worst point {:.1} %",
        100.0 * worst
    );
    assert!(
        (mean_ratio - 1.0).abs() < tolerance.0,
        "the mesh solution is biased: {mean_ratio:.4} × the path-traced irradiance"
    );
    assert!(
        worst < tolerance.1,
        "a point is {:.1} % off the path-traced irradiance",
        100.0 * worst
    );
}

/// Mottling: on a grid over the back wall (lit smoothly, nothing in front of it) the solution
/// must follow the path-traced irradiance point by point, not only on average. Element-wise
/// counts (the histogram estimate) at the same photon count are several times further off.
#[test]
fn the_cornell_mesh_solution_is_smooth_where_the_light_is() {
    let scene = cornell();
    let reference = Reference::new(&scene);
    let mesh = LightingMesh::build(&scene, &MeshParams::default());
    let ps = PhotonScene::build(&scene);
    let settings = PhotonSettings {
        job_seed: 11,
        batch_size: 1000,
        ..Default::default()
    };
    let records = trace_batches(&ps, &mesh, &settings, 0, 0..2000);
    let acc =
        FrameAccum::from_batches(0, mesh.element_count(), &records.iter().collect::<Vec<_>>());
    let histogram = VertexIrradiance::reconstruct(&mesh, &[acc.indirect_data()], 0, None);
    let estimate = dynamic::solve(&mesh, records);
    let mut errors = (Vec::new(), Vec::new());
    for i in 0..6 {
        for j in 0..6 {
            let target = DVec3::new(0.2 + 0.14 * i as f64, 0.3 + 0.28 * j as f64, -1.04);
            let p = probe(&reference, "back wall", target);
            let truth = luminance(reference.indirect_irradiance(p.x, p.n, 16_000, 100 + i * 6 + j));
            let at = |e: &VertexIrradiance| {
                luminance(
                    e.at(&mesh, p.tri as u32, p.b1 as f32, p.b2 as f32)
                        .map(f64::from),
                )
            };
            errors.0.push(at(&estimate) / truth - 1.0);
            errors.1.push(at(&histogram) / truth - 1.0);
        }
    }
    let rms = |e: &[f64]| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
    let (smooth, raw) = (rms(&errors.0), rms(&errors.1));
    eprintln!(
        "back wall, 36 points: RMS error {:.2} % (element histogram {:.2} %)",
        100.0 * smooth,
        100.0 * raw
    );
    assert!(
        smooth < 0.035,
        "the solution is mottled: {:.2} % RMS",
        100.0 * smooth
    );
}
