//! The job's `auto` exposure (docs/display.md): a small direct-light probe render of the
//! first frame's view, whose lit, non-emissive surface pixels give the log-average that
//! `glimpse_common::display::auto_exposure` maps to middle grey.
//!
//! The probe depends only on the scene, the first camera and the `[render]` settings that
//! shape direct light (specular depth, background) — never on the job's size, samples,
//! seed, mode or indirect light — so every mode, preset, worker count and bench
//! configuration of a job sees one exposure.

use std::sync::Arc;

use glimpse_common::Result;
use glimpse_common::animation::SceneAnimation;
use glimpse_common::camera::Camera;
use glimpse_common::display::{self, AutoExposure, ExposureProbe, JobDisplay};
use glimpse_common::job::{JobSpec, Mode};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{Scene, load};
use rayon::prelude::*;

use super::integrator::{Lobes, RayCounts};
use super::texture::TexCoords;
use super::{CameraRays, Renderer};

/// The `auto` exposure of a job whose first frame is seen by `first_camera` (any size: the
/// probe has its own, [`display::probe_size`]). Runs on the calling rayon pool.
pub fn probe_exposure(
    renderer: &Renderer,
    first_camera: &Camera,
    settings: &RenderSettings,
) -> Result<AutoExposure> {
    let (w, h) = display::probe_size(first_camera.width, first_camera.height);
    let camera = first_camera.with_size(w, h);
    camera.validate()?;
    let settings = RenderSettings {
        spp: display::PROBE_SPP,
        light_samples: 1,
        ..settings.clone()
    };
    renderer.validate(&settings)?;
    let mut tracer = renderer.tracer(&settings);
    // Direct light only: the photon solution is not known yet, and the exposure must not
    // depend on whether the job has one.
    tracer.indirect = None;
    let rays = CameraRays::new(&camera);
    let n = w as usize * h as usize;
    let pixels: Vec<([f32; 3], bool)> = (0..n)
        .into_par_iter()
        .with_min_len(64)
        .map_init(Vec::new, |offsets, i| {
            let mut counts = RayCounts::default();
            let out = renderer.render_pixel(
                &tracer,
                &rays,
                &settings,
                display::PROBE_SEED,
                i,
                Lobes::All,
                offsets,
                &mut counts,
            );
            let r = rays.ray((i % w as usize) as f64 + 0.5, (i / w as usize) as f64 + 0.5);
            let surface = tracer
                .intersect(r.origin, r.direction, 0.0)
                .is_some_and(|hit| {
                    // An emitter where it emits: an emissive texture's dark texels are surface.
                    let m = &renderer.materials[hit.material as usize];
                    let coords = TexCoords::sharp([hit.uv, hit.uv1]);
                    m.emission_at(&coords, &renderer.mips).max_element() <= 0.0
                });
            (out.radiance, surface)
        })
        .collect();
    let (radiance, surface): (Vec<[f32; 3]>, Vec<bool>) = pixels.into_iter().unzip();
    Ok(display::auto_exposure(&radiance, Some(&surface)))
}

/// The display transform of `spec`, as every worker of the job computes it (the probe of
/// the scene posed at frame 0), for the callers that deliver frames outside a task: export,
/// `glimpse render`, the benches. Loads the scene and builds a BVH when the exposure is
/// `auto`.
pub fn job_display(spec: &JobSpec) -> Result<JobDisplay> {
    if spec.display.fixed_exposure().is_some() {
        return display_for_scene(spec, &Scene::default(), None);
    }
    if spec.mode == Mode::Dynamic {
        let (scene, animation) = spec.load_animated_scene()?;
        display_for_scene(spec, &scene, Some(&animation))
    } else {
        display_for_scene(spec, &load(&spec.scene, &spec.load_options())?, None)
    }
}

/// [`job_display`] on the job's loaded scene (what the coordinator resolves once at submission
/// and journalled): the probe sees frame 0 as the job renders it — a dynamic job's scene posed
/// by `animation` at frame 0, any other mode's scene as loaded.
fn display_for_scene(
    spec: &JobSpec,
    scene: &Scene,
    animation: Option<&SceneAnimation>,
) -> Result<JobDisplay> {
    if let Some(e) = spec.display.fixed_exposure() {
        return Ok(JobDisplay {
            transform: spec.display.transform(e),
            auto: None,
        });
    }
    let scene = match animation {
        Some(a) if !a.is_static() => a.pose_scene(scene, spec.frame_time(0) as f32),
        _ => scene.clone(),
    };
    let renderer = Renderer::new(Arc::new(scene))?;
    let camera = spec.camera_at_frame(renderer.scene(), 0)?;
    let auto = probe_exposure(&renderer, &camera, &spec.render)?;
    Ok(JobDisplay {
        transform: spec.display.transform(auto.exposure),
        auto: Some(auto),
    })
}

/// The coordinator's [`ExposureProbe`]: this renderer's `display_for_scene`.
#[derive(Clone, Copy, Debug, Default)]
pub struct RendererProbe;

impl ExposureProbe for RendererProbe {
    fn display_for_scene(
        &self,
        spec: &JobSpec,
        scene: &Scene,
        animation: Option<&SceneAnimation>,
    ) -> Result<JobDisplay> {
        display_for_scene(spec, scene, animation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::scenes;

    #[test]
    fn probe_ignores_size_seed_and_samples() {
        let scene = scenes::bench_scene(1);
        let camera = Camera::look_at(
            glam::DVec3::new(0.0, 4.0, 9.5),
            glam::DVec3::new(0.0, 3.0, 0.0),
            glam::DVec3::Y,
            60.0,
            64,
            48,
        )
        .unwrap();
        let renderer = Renderer::new(std::sync::Arc::new(scene)).unwrap();
        let settings = RenderSettings::default();
        let a = probe_exposure(&renderer, &camera, &settings).unwrap();
        let b = probe_exposure(
            &renderer,
            &camera.with_size(640, 480),
            &RenderSettings {
                spp: 64,
                light_samples: 8,
                ..settings.clone()
            },
        )
        .unwrap();
        assert_eq!(a, b);
        assert!(a.exposure.is_finite() && a.exposure > 0.0 && a.warning.is_none());
        assert!(a.pixels_used > 1000, "{a:?}");
    }
}
