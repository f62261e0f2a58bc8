//! `glimpse bench raytrace`: the ray tracer's throughput per core against bare obvhs traversal
//! of the same BVH (primary and shadow rays), on a loaded scene or a generated one.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::bail;
use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::scene::LoadOptions;

use crate::render::{load_scene, parse_size};

#[derive(Debug, clap::Args)]
pub struct BenchRaytraceArgs {
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Benchmark on this scene (default: a generated scene of ~120k triangles).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Image size `WxH`.
    #[arg(long, default_value = "640x480")]
    pub size: String,
    /// Threads to run on (rates are divided by it: Mrays/s per core).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Timed repetitions of each measurement (the best is kept).
    #[arg(long, default_value_t = 3)]
    pub repeats: u32,
    /// Tessellation of the generated scene (1 ≈ 120k triangles, 2 ≈ 480k).
    #[arg(long, default_value_t = 1)]
    pub detail: u32,
}

pub fn run(args: BenchRaytraceArgs) -> anyhow::Result<()> {
    let (w, h) = parse_size(&args.size)?;
    if args.threads == 0 {
        bail!("--threads: must be at least 1");
    }
    let (scene, name, camera) = match &args.scene {
        Some(path) => {
            let scene = load_scene(
                path,
                LoadOptions {
                    default_light: true,
                    ..Default::default()
                },
            )?;
            let camera = match scene.cameras.first() {
                Some(c) => c.to_camera(w, h),
                None => scene.auto_camera(w, h),
            };
            (scene, path.display().to_string(), camera)
        }
        None => {
            let scene = glimpse_worker::render::scenes::bench_scene(args.detail.clamp(1, 8));
            let camera = Camera::look_at(
                DVec3::new(0.0, 3.0, 9.5),
                DVec3::new(0.0, 1.0, -2.0),
                DVec3::Y,
                60.0,
                w,
                h,
            )?;
            (scene, format!("generated (detail {})", args.detail), camera)
        }
    };
    camera.validate()?;
    let report = glimpse_worker::render::bench::run(
        Arc::new(scene),
        &name,
        &camera,
        args.threads,
        args.repeats,
    )?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let r = &report;
    println!(
        "scene {} — {} triangles, {}×{}, {} thread(s), best of {}",
        r.scene, r.triangles, r.width, r.height, r.threads, r.repeats
    );
    println!("BVH build (CWBVH, medium)      {:>8.3} s", r.bvh_build_s);
    println!(
        "primary  bare obvhs            {:>8.2} Mrays/s/core  ({} rays, {} hits)",
        r.bare_primary_mrays_per_core, r.primary_rays, r.primary_hits
    );
    println!(
        "primary  ours (closest hit)    {:>8.2} Mrays/s/core  ({} hits)",
        r.ours_primary_traverse_mrays_per_core, r.ours_primary_hits
    );
    println!(
        "primary  ours (trace + shade)  {:>8.2} Mrays/s/core  ratio {:.2} (target ≥ 0.80)",
        r.ours_primary_shade_mrays_per_core, r.primary_ratio
    );
    println!(
        "shadow   bare obvhs            {:>8.2} Mrays/s/core  ({} rays, {} occluded)",
        r.bare_shadow_mrays_per_core, r.shadow_rays, r.shadow_occluded
    );
    println!(
        "shadow   ours                  {:>8.2} Mrays/s/core  ratio {:.2}",
        r.ours_shadow_mrays_per_core, r.shadow_ratio
    );
    println!(
        "full 1-spp render              {:>8.2} Mrays/s/core  ({:.3} s)",
        r.full_render_mrays_per_core, r.full_render_s
    );
    println!(
        "BVH2 (for comparison)          build {:.3} s, primary {:.2}, shadow {:.2} Mrays/s/core",
        r.bvh2_build_s, r.bvh2_primary_mrays_per_core, r.bvh2_shadow_mrays_per_core
    );
    if r.shadow_disagreements > 0 {
        println!(
            "note: {} shadow rays answered differently (edge slack of our intersector)",
            r.shadow_disagreements
        );
    }
    Ok(())
}
