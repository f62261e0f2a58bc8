//! The ray-tracer benchmark behind `glimpse bench raytrace`: throughput of our renderer against
//! bare obvhs traversal of the very same rays, measured in one run.
//!
//! * **Primary**: one ray through every pixel centre. Bare: obvhs `ray_traverse` with obvhs's
//!   own `Triangle::intersect` through `primitive_indices` (the crate's documented usage). Ours:
//!   the renderer's closest-hit query, the surface interaction (barycentrics, normals, UVs),
//!   the material lookup (textures filtered at the pixel cone's footprint, as in a render) and
//!   a BRDF evaluation towards a light ("primary + shade").
//! * **Shadow**: one occlusion ray from every primary hit to a light sample. Bare: obvhs
//!   `ray_traverse_miss`; ours: the renderer's occlusion query.
//! * **Full render**: a complete 1-spp frame through [`Renderer::render`], all ray kinds.
//! * **BVH2**: the same closest-hit and occlusion queries on obvhs's binary BVH, for choosing
//!   the layout per workload.
//!
//! Rates are per core: the work runs on a rayon pool of `threads` threads and the rate is
//! divided by the thread count.

use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::Vec3;
use glimpse_common::camera::Camera;
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::Scene;
use obvhs::cwbvh::CwBvh;
use obvhs::ray::{Ray, RayHit};
use obvhs::triangle::Triangle;
use rayon::prelude::*;
use serde::Serialize;

use super::accel::{Accel, Bvh2Accel, CwBvhAccel, SceneTriangles, make_ray};
use super::camera::CameraRays;
use super::integrator::Tracer;
use super::{Renderer, Result};

/// What the benchmark measured. Rates are Mrays/s per core.
#[derive(Clone, Debug, Serialize)]
pub struct RaytraceBenchReport {
    pub scene: String,
    pub triangles: usize,
    pub width: u32,
    pub height: u32,
    pub threads: usize,
    pub repeats: u32,
    /// CWBVH build (obvhs medium preset) on the pool, seconds.
    pub bvh_build_s: f64,
    pub primary_rays: u64,
    pub primary_hits: u64,
    pub bare_primary_mrays_per_core: f64,
    /// Our closest-hit query alone (no surface interaction or shading).
    pub ours_primary_traverse_mrays_per_core: f64,
    pub ours_primary_hits: u64,
    pub ours_primary_shade_mrays_per_core: f64,
    /// ours / bare (target ≥ 0.8).
    pub primary_ratio: f64,
    pub shadow_rays: u64,
    pub shadow_occluded: u64,
    /// Rays whose occlusion answer differs between the two (edge slack of our intersector).
    pub shadow_disagreements: u64,
    pub bare_shadow_mrays_per_core: f64,
    pub ours_shadow_mrays_per_core: f64,
    pub shadow_ratio: f64,
    /// A full 1-spp render: all rays it traced per second per core.
    pub full_render_mrays_per_core: f64,
    /// The same closest-hit and occlusion queries on a binary BVH (obvhs BVH2, medium).
    pub bvh2_build_s: f64,
    pub bvh2_primary_mrays_per_core: f64,
    pub bvh2_shadow_mrays_per_core: f64,
    pub full_render_s: f64,
}

/// Run the benchmark on `scene` seen by `camera`.
pub fn run(
    scene: Arc<Scene>,
    scene_name: &str,
    camera: &Camera,
    threads: usize,
    repeats: u32,
) -> Result<RaytraceBenchReport> {
    let threads = threads.max(1);
    let repeats = repeats.max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| glimpse_common::Error::invalid("threads", e.to_string()))?;
    pool.install(|| run_in_pool(scene, scene_name, camera, threads, repeats))
}

fn per_core(rays: u64, time: Duration, threads: usize) -> f64 {
    rays as f64 / time.as_secs_f64().max(1e-9) / 1e6 / threads as f64
}

/// Best of `repeats` timings (least disturbed by other load on the machine).
fn best_of<T>(repeats: u32, mut f: impl FnMut() -> T) -> (T, Duration) {
    let mut best = Duration::MAX;
    let mut out = None;
    for _ in 0..repeats {
        let start = Instant::now();
        let v = f();
        best = best.min(start.elapsed());
        out = Some(v);
    }
    (out.expect("at least one repeat"), best)
}

fn run_in_pool(
    scene: Arc<Scene>,
    scene_name: &str,
    camera: &Camera,
    threads: usize,
    repeats: u32,
) -> Result<RaytraceBenchReport> {
    let renderer = Renderer::new(scene.clone())?;
    let bvh_build_s = renderer.build_time().as_secs_f64();
    let triangles = SceneTriangles::collect(&scene);
    // The bare baseline: obvhs's own BVH and triangles, used as its docs show.
    let bare = CwBvhAccel::build(&triangles);
    let bvh2_start = Instant::now();
    let bvh2 = Bvh2Accel::build(&triangles);
    let bvh2_build_s = bvh2_start.elapsed().as_secs_f64();

    let cam_rays = CameraRays::new(camera);
    let pixel_spread = cam_rays.pixel_spread();
    let primary = primary_rays(camera, &cam_rays);
    let n = primary.len();
    let settings = RenderSettings {
        spp: 1,
        light_samples: 1,
        ..Default::default()
    };
    let phases = Phases {
        primary: &primary,
        bare_bvh: bare.bvh(),
        bare_tris: &triangles.triangles,
        accel: renderer.accel(),
        bvh2: &bvh2,
        shading: Shading {
            renderer: &renderer,
            scene: &scene,
            tracer: renderer.tracer(&settings),
            light_pos: bench_light_position(&renderer, &scene),
            pixel_spread,
        },
    };
    let PhaseResults {
        best,
        bare_hits,
        ours_hits,
        shadow,
        bare_occ,
        ours_occ,
    } = phases.run_interleaved(repeats);
    let [
        bare_primary_t,
        ours_traverse_t,
        ours_primary_t,
        bare_shadow_t,
        ours_shadow_t,
        bvh2_primary_t,
        bvh2_shadow_t,
    ] = best;
    let disagreements = bare_occ
        .iter()
        .zip(&ours_occ)
        .filter(|(a, b)| a != b)
        .count() as u64;

    let before = renderer.counters();
    let (frame, full_t) = best_of(1, || renderer.render(camera, &settings, 1));
    frame?;
    let after = renderer.counters();
    let full_rays = after.rays.total() - before.rays.total();

    let bare_primary = per_core(n as u64, bare_primary_t, threads);
    let ours_primary = per_core(n as u64, ours_primary_t, threads);
    let bare_shadow = per_core(shadow.len() as u64, bare_shadow_t, threads);
    let ours_shadow = per_core(shadow.len() as u64, ours_shadow_t, threads);
    Ok(RaytraceBenchReport {
        scene: scene_name.to_string(),
        triangles: renderer.triangle_count(),
        width: camera.width,
        height: camera.height,
        threads,
        repeats,
        bvh_build_s,
        primary_rays: n as u64,
        primary_hits: bare_hits,
        bare_primary_mrays_per_core: bare_primary,
        ours_primary_traverse_mrays_per_core: per_core(n as u64, ours_traverse_t, threads),
        ours_primary_hits: ours_hits,
        ours_primary_shade_mrays_per_core: ours_primary,
        primary_ratio: ours_primary / bare_primary.max(1e-12),
        shadow_rays: shadow.len() as u64,
        shadow_occluded: ours_occ.iter().filter(|&&o| o).count() as u64,
        shadow_disagreements: disagreements,
        bare_shadow_mrays_per_core: bare_shadow,
        ours_shadow_mrays_per_core: ours_shadow,
        shadow_ratio: ours_shadow / bare_shadow.max(1e-12),
        full_render_mrays_per_core: per_core(full_rays, full_t, threads),
        full_render_s: full_t.as_secs_f64(),
        bvh2_build_s,
        bvh2_primary_mrays_per_core: per_core(n as u64, bvh2_primary_t, threads),
        bvh2_shadow_mrays_per_core: per_core(shadow.len() as u64, bvh2_shadow_t, threads),
    })
}

/// One ray through every pixel centre of `camera`, row-major.
fn primary_rays(camera: &Camera, cam_rays: &CameraRays) -> Vec<Ray> {
    let w = camera.width as usize;
    let n = w * camera.height as usize;
    (0..n)
        .map(|i| {
            let r = cam_rays.ray((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            make_ray(r.origin, r.direction, 0.0, f32::INFINITY)
        })
        .collect()
}

/// A shadow-ray slot a primary miss leaves: `tmax` 0, so it is not a shadow ray.
fn empty_ray() -> Ray {
    make_ray(Vec3::ZERO, Vec3::Z, 0.0, 0.0)
}

/// The timed phases of the benchmark: the same rays through the bare obvhs BVH, our
/// renderer's queries, and the binary BVH.
struct Phases<'a> {
    primary: &'a [Ray],
    bare_bvh: &'a CwBvh,
    bare_tris: &'a [Triangle],
    accel: &'a dyn Accel,
    bvh2: &'a Bvh2Accel,
    shading: Shading<'a>,
}

/// What the timed phases found, with each phase's best time (in the order of
/// [`Phases::run_interleaved`]).
struct PhaseResults {
    best: [Duration; 7],
    bare_hits: u64,
    ours_hits: u64,
    shadow: Vec<Ray>,
    bare_occ: Vec<bool>,
    ours_occ: Vec<bool>,
}

impl Phases<'_> {
    /// Interleave the phases and keep each one's best time: load on a shared machine drifts,
    /// and interleaving exposes bare and ours to the same drift.
    fn run_interleaved(&self, repeats: u32) -> PhaseResults {
        let mut best = [Duration::MAX; 7];
        let mut keep = |slot: usize, start: Instant| best[slot] = best[slot].min(start.elapsed());
        let (mut bare_hits, mut ours_hits) = (0, 0);
        let mut shadow = Vec::new();
        // Shadow rays land in preallocated slots (a miss leaves an empty ray), so the timing
        // holds no allocation.
        let mut slots = vec![empty_ray(); self.primary.len()];
        let (mut bare_occ, mut ours_occ) = (Vec::new(), Vec::new());
        for _ in 0..repeats {
            let t = Instant::now();
            bare_hits = self.bare_primary();
            keep(0, t);
            let t = Instant::now();
            ours_hits = self.ours_traverse();
            keep(1, t);
            let t = Instant::now();
            let shade_sum = self.shading.shade(self.primary, &mut slots);
            keep(2, t);
            std::hint::black_box(shade_sum);
            if shadow.is_empty() {
                shadow = slots.iter().filter(|r| r.tmax > 0.0).copied().collect();
            }
            let t = Instant::now();
            bare_occ = self.bare_shadow(&shadow);
            keep(3, t);
            let t = Instant::now();
            ours_occ = self.ours_shadow(&shadow);
            keep(4, t);
            let t = Instant::now();
            std::hint::black_box(self.bvh2_primary());
            keep(5, t);
            let t = Instant::now();
            std::hint::black_box(self.bvh2_shadow(&shadow));
            keep(6, t);
        }
        PhaseResults {
            best,
            bare_hits,
            ours_hits,
            shadow,
            bare_occ,
            ours_occ,
        }
    }

    /// Bare primary: obvhs `ray_traverse` with its own triangle intersection.
    fn bare_primary(&self) -> u64 {
        let (bare_bvh, bare_tris) = (self.bare_bvh, self.bare_tris);
        self.primary
            .par_chunks(256)
            .map(|chunk| {
                let mut hits = 0u64;
                for ray in chunk {
                    let mut hit = RayHit::none();
                    if bare_bvh.ray_traverse(*ray, &mut hit, |r, id| {
                        bare_tris[bare_bvh.primitive_indices[id] as usize].intersect(r)
                    }) {
                        hits += 1;
                    }
                }
                hits
            })
            .sum::<u64>()
    }

    /// Our closest-hit query alone.
    fn ours_traverse(&self) -> u64 {
        let accel = self.accel;
        self.primary
            .par_chunks(256)
            .map(|chunk| {
                chunk
                    .iter()
                    .filter(|ray| accel.closest_hit(ray).is_some())
                    .count() as u64
            })
            .sum::<u64>()
    }

    /// Bare shadow: obvhs `ray_traverse_miss`.
    fn bare_shadow(&self, shadow: &[Ray]) -> Vec<bool> {
        let (bare_bvh, bare_tris) = (self.bare_bvh, self.bare_tris);
        shadow
            .par_chunks(256)
            .map(|chunk| {
                chunk
                    .iter()
                    .map(|ray| {
                        !bare_bvh.ray_traverse_miss(*ray, |r, id| {
                            bare_tris[bare_bvh.primitive_indices[id] as usize].intersect(r)
                        })
                    })
                    .collect::<Vec<bool>>()
            })
            .flatten()
            .collect::<Vec<bool>>()
    }

    /// Our occlusion query.
    fn ours_shadow(&self, shadow: &[Ray]) -> Vec<bool> {
        let accel = self.accel;
        shadow
            .par_chunks(256)
            .map(|chunk| {
                chunk
                    .iter()
                    .map(|ray| accel.occluded(ray))
                    .collect::<Vec<_>>()
            })
            .flatten()
            .collect::<Vec<bool>>()
    }

    fn bvh2_primary(&self) -> usize {
        let bvh2 = self.bvh2;
        self.primary
            .par_chunks(256)
            .map(|chunk| {
                chunk
                    .iter()
                    .filter(|ray| bvh2.closest_hit(ray).is_some())
                    .count()
            })
            .sum::<usize>()
    }

    fn bvh2_shadow(&self, shadow: &[Ray]) -> usize {
        let bvh2 = self.bvh2;
        shadow
            .par_chunks(256)
            .map(|chunk| chunk.iter().filter(|ray| bvh2.occluded(ray)).count())
            .sum::<usize>()
    }
}

/// The "primary + shade" phase: our closest hit, surface interaction, material lookup and a
/// BRDF evaluation towards the bench light, as a render shades a primary hit.
struct Shading<'a> {
    renderer: &'a Renderer,
    scene: &'a Scene,
    tracer: Tracer<'a>,
    light_pos: Vec3,
    /// The pixel cone's spread per unit distance (texture footprints).
    pixel_spread: f32,
}

impl Shading<'_> {
    /// Shade every primary hit, producing the shadow rays as a by-product: `slots[i]` gets
    /// the shadow ray of `primary[i]` (an empty ray for a miss). Returns a sum that keeps the
    /// shading from being optimised away.
    fn shade(&self, primary: &[Ray], slots: &mut [Ray]) -> f32 {
        let (renderer, scene, tracer) = (self.renderer, self.scene, &self.tracer);
        let (light_pos, pixel_spread) = (self.light_pos, self.pixel_spread);
        let empty = empty_ray();
        primary
            .par_chunks(256)
            .zip(slots.par_chunks_mut(256))
            .map(|(chunk, out)| {
                let mut sum = 0.0f32;
                for (ray, slot) in chunk.iter().zip(out.iter_mut()) {
                    let o = Vec3::from(ray.origin);
                    let d = Vec3::from(ray.direction);
                    let Some(hit) = tracer.intersect(o, d, 0.0) else {
                        *slot = empty;
                        continue;
                    };
                    let mat = &renderer.materials[hit.material as usize];
                    // Textures read at the footprint of the pixel's cone, as a render does.
                    let coords = mat.is_textured().then(|| {
                        crate::render::texture::TexCoords::at(
                            &scene.meshes[hit.mesh as usize],
                            hit.triangle as usize,
                            [hit.uv, hit.uv1],
                            pixel_spread * hit.t,
                            d.dot(hit.geometric_normal),
                        )
                    });
                    let bsdf = mat.bsdf(coords.as_ref(), &renderer.mips);
                    let to_light = light_pos - hit.position;
                    let dist = to_light.length();
                    let wi = to_light / dist.max(1e-12);
                    let f = bsdf.eval(hit.shading_normal, -d, wi);
                    sum += f.x * hit.shading_normal.dot(wi).max(0.0);
                    let eps = renderer.ray_epsilon(hit.position);
                    let origin = hit.position + hit.geometric_normal * eps;
                    let tmax = (dist * (1.0 - 1e-4) - 2.0 * eps).max(0.0);
                    *slot = make_ray(origin, wi, 0.0, tmax);
                }
                sum
            })
            .sum()
    }
}

/// A light position for the shadow rays: the first punctual light with a position, else the
/// centre of the first area light, else above the scene.
fn bench_light_position(renderer: &Renderer, scene: &Scene) -> Vec3 {
    use super::light::Punctual;
    if let Some(l) = renderer.lights.punctual.first() {
        match *l {
            Punctual::Point { position, .. } | Punctual::Spot { position, .. } => return position,
            Punctual::Directional { to_light, .. } => {
                let b = scene.bounds();
                let (c, r) = b
                    .map(|b| ((b.min + b.max) * 0.5, (b.max - b.min).length()))
                    .unwrap_or((Vec3::ZERO, 1.0));
                return c + to_light * r * 2.0;
            }
        }
    }
    if let Some(t) = renderer
        .lights
        .area_groups
        .first()
        .and_then(|g| g.triangles.first())
    {
        return t.p0 + (t.e1 + t.e2) / 3.0 + t.normal * 1e-3;
    }
    let b = scene.bounds();
    b.map(|b| {
        Vec3::new(
            (b.min.x + b.max.x) * 0.5,
            b.max.y * 2.0 - b.min.y,
            (b.min.z + b.max.z) * 0.5,
        )
    })
    .unwrap_or(Vec3::Y * 10.0)
}
