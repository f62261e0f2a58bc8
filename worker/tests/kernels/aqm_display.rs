//! The AQM sees the frames as they are delivered (docs/display.md): one display transform per
//! job, computed once from a probe of its first view, shared by the previews and the metric.
//!
//! The Cornell cases compare frames of the shared Cornell box
//! (`../shared/scenes/cornell-box-mcguire/CornellBox-Original.obj`, its light in view) through
//! the job's display: a photon solution with too few photons, and direct light alone, must both
//! differ visibly from a well-converged solution — they did not when the AQM exposed for the
//! emitter.
//!
//! `cargo test -p glimpse-worker --test kernels aqm_display -- --nocapture` prints the figures.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::display::{DisplayTransform, ToneCurve, srgb_eotf};
use glimpse_common::frame::Frame;
use glimpse_common::job::JobSpec;
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{LoadOptions, Scene, load};
use glimpse_common::shared_dir::shared_scenes_dir;
use glimpse_worker::aqm::{self, ImageRef, Pixels};
use glimpse_worker::photon::reconstruct::{MeshIndirect, VertexIrradiance};
use glimpse_worker::photon::*;
use glimpse_worker::render::Renderer;
use glimpse_worker::render::exposure::{job_display, probe_exposure};

fn cornell_path() -> PathBuf {
    shared_scenes_dir().join("cornell-box-mcguire/CornellBox-Original.obj")
}

fn cornell() -> Arc<Scene> {
    Arc::new(
        load(
            &cornell_path(),
            &LoadOptions {
                default_light: false,
                ..Default::default()
            },
        )
        .expect("the shared Cornell box loads"),
    )
}

/// The view of the measurements: the whole box, its ceiling light in view.
fn camera(size: u32) -> Camera {
    Camera::look_at(
        DVec3::new(0.0, 1.0, 3.9),
        DVec3::new(0.0, 1.0, 0.0),
        DVec3::Y,
        39.3,
        size,
        size,
    )
    .unwrap()
}

/// A mesh solution of the box from `n` photons (batches of 1000) with seed `seed`: the
/// delivered one (the `Solve` task's density estimate) or, with `histogram`, each vertex's own
/// deposits (visibly noisy at low counts).
fn solution(
    scene: &Scene,
    mesh: &Arc<LightingMesh>,
    seed: u64,
    n: u32,
    histogram: bool,
) -> Arc<MeshIndirect> {
    let ps = PhotonScene::build(scene);
    let settings = PhotonSettings {
        job_seed: seed,
        batch_size: 1000,
        ..Default::default()
    };
    let records = trace_batches(&ps, mesh, &settings, 0, 0..n / 1000);
    let irradiance = if histogram {
        let acc =
            FrameAccum::from_batches(0, mesh.element_count(), &records.iter().collect::<Vec<_>>());
        VertexIrradiance::reconstruct(mesh, &[acc.indirect_data()], 0, None)
    } else {
        glimpse_worker::dynamic::solve(mesh, records)
    };
    Arc::new(MeshIndirect {
        mesh: mesh.clone(),
        irradiance,
    })
}

/// Percentage of pixels over 1 JND between two frames seen through `display`, with the
/// viewing conditions of a default job.
fn pct_visible(a: &Frame, b: &Frame, display: &DisplayTransform) -> f64 {
    let spec = JobSpec::parse(
        &format!(
            "scene = {:?}\nmode = \"full\"\nframes = 1\n",
            cornell_path()
        ),
        Path::new("job.toml"),
    )
    .unwrap();
    let params = spec.aqm_params(display);
    let (w, h) = (a.width() as usize, a.height() as usize);
    aqm::compare(
        &ImageRef::rgb(w, h, &a.radiance),
        &ImageRef::rgb(w, h, &b.radiance),
        None,
        None,
        &params,
    )
    .unwrap()
    .pct_over_1jnd
}

/// At 256×256 (5 pixels per degree on the default screen) this prints 0.0 % for two converged
/// solutions, 50 % for 40,000 photons counted per vertex (the blotchy frame of the original
/// measurement) and 13 % for direct light alone. The density estimate of the same 40,000
/// photons shows 0.0 %. At 128×128 the frame is spread over the screen at 2.5 pixels per
/// degree, below the frequencies the eye is most sensitive to, and direct light alone drops
/// to 8 % (edges only); through the old emitter-keyed exposure the measurement was 4.3 % and
/// 2.3 %.
#[test]
fn cornell_noise_and_missing_indirect_light_are_visible_through_the_job_display() {
    let scene = cornell();
    let cam = camera(256);
    let settings = RenderSettings {
        spp: 16,
        ..RenderSettings::default()
    };
    let direct = Renderer::new(scene.clone()).unwrap();
    let display = DisplayTransform {
        exposure: probe_exposure(&direct, &cam, &settings).unwrap().exposure,
        tone_curve: ToneCurve::Filmic,
    };
    let mesh = Arc::new(LightingMesh::build(&scene, &MeshParams::default()));
    let frame = |indirect: Option<Arc<MeshIndirect>>| {
        let r = match indirect {
            Some(i) => Renderer::new(scene.clone()).unwrap().with_indirect(i),
            None => Renderer::new(scene.clone()).unwrap(),
        };
        r.render(&cam, &settings, 3).unwrap()
    };
    let converged = frame(Some(solution(&scene, &mesh, 1, 1_000_000, false)));
    let converged_again = frame(Some(solution(&scene, &mesh, 2, 1_000_000, false)));
    let noisy = frame(Some(solution(&scene, &mesh, 3, 40_000, true)));
    let estimate_40k = frame(Some(solution(&scene, &mesh, 3, 40_000, false)));
    let direct_only = frame(None);

    let floor = pct_visible(&converged, &converged_again, &display);
    let noise = pct_visible(&noisy, &converged, &display);
    let missing = pct_visible(&direct_only, &converged, &display);
    eprintln!(
        "exposure {:.3}: two converged solutions {floor:.1} %, 40k photons counted per \
         vertex {noise:.1} % (density estimate {:.1} %), direct only {missing:.1} % of pixels \
         over 1 JND",
        display.exposure,
        pct_visible(&estimate_40k, &converged, &display)
    );
    assert!(noise > 20.0, "40,000 photons look converged: {noise:.1} %");
    assert!(
        missing > 10.0,
        "no indirect light looks converged: {missing:.1} %"
    );
    assert!(
        floor < noise / 2.0,
        "two converged solutions differ as much as a noisy one: {floor:.1} % vs {noise:.1} %"
    );
}

#[test]
fn the_preview_and_the_aqm_encode_a_frame_through_one_transform() {
    let (w, h) = (64usize, 64usize);
    let mut frame = Frame::new(camera(64));
    for (i, p) in frame.radiance.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        // A ramp over five decades, hot pixels and garbage.
        let v = 1e-3 * 10f32.powf(5.0 * x / w as f32);
        *p = [v, v * (0.5 + y / h as f32), v * 0.25];
    }
    frame.radiance[5] = [f32::NAN, -1.0, f32::INFINITY];
    frame.radiance[6] = [1e30, 1e30, 1e30];
    let display = DisplayTransform {
        exposure: 3.0,
        tone_curve: ToneCurve::Filmic,
    };
    let dir = std::env::temp_dir().join(format!("glimpse-aqm-display-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("preview.png");
    glimpse_common::frame_io::write_png_preview(&png, &frame, &display).unwrap();
    let decoded = image::open(&png).unwrap().to_rgb8();
    std::fs::remove_dir_all(&dir).ok();

    let params = aqm::AqmParams::default();
    let (shown, bad) =
        aqm::display::displayed_luminance(Pixels::Rgb(&frame.radiance), &display, &params);
    assert_eq!(bad, 1, "the NaN/∞ pixel is counted");
    let (black, range) = (
        (params.black_luminance + params.ambient_luminance) as f32,
        (params.peak_luminance - params.black_luminance) as f32,
    );
    let mut worst = 0f32;
    for (i, px) in decoded.pixels().enumerate() {
        // The viewer's luminance: the PNG's sRGB code values decoded, on the AQM's display.
        let lin = px.0.map(|c| srgb_eotf(c as f32 / 255.0));
        let viewer = black + range * glimpse_common::display::luminance(lin);
        // 8-bit quantisation: half a code value where the sRGB decoding is steepest (slope
        // 2.3 at white).
        let tol = range * 1.2 / 255.0 + 1e-3 * viewer;
        worst = worst.max((viewer - shown[i]).abs() / tol);
    }
    assert!(
        worst <= 1.0,
        "the AQM's display luminance is not the delivered frame's ({worst:.2}× tolerance)"
    );
}

/// A job on the Cornell box with extra TOML lines.
fn cornell_job(extra: &str) -> JobSpec {
    JobSpec::parse(
        &format!(
            "scene = {:?}\n{extra}\n[camera]\nkeys = [{{ t = 0.0, from = [0.0, 1.0, 3.9], \
             at = [0.0, 1.0, 0.0], fov_deg = 39.3 }}]\n",
            cornell_path()
        ),
        Path::new("job.toml"),
    )
    .unwrap()
}

#[test]
fn one_exposure_per_job_whatever_its_mode_size_samples_and_seed() {
    let base = job_display(&cornell_job(
        "mode = \"full\"\nframes = 4\nsize = [160, 120]",
    ))
    .unwrap();
    let auto = base.auto.clone().expect("auto exposure");
    assert!(auto.warning.is_none(), "{auto:?}");
    assert!(auto.exposure.is_finite() && auto.exposure > 0.0);
    for extra in [
        "mode = \"walkthrough\"\nframes = 4\nsize = [160, 120]",
        "mode = \"full\"\nframes = 4\nsize = [80, 60]\nseed = 99",
        "mode = \"full\"\nframes = 4\nsize = [160, 120]\n[render]\nspp = 64\nlight_samples = 4",
        "mode = \"walkthrough\"\nframes = 4\nsize = [160, 120]\n[quality]\npreset = \"draft\"",
    ] {
        let other = job_display(&cornell_job(extra)).unwrap();
        assert_eq!(other.transform, base.transform, "{extra}");
    }
    let fixed = job_display(&cornell_job(
        "mode = \"full\"\nframes = 1\n[display]\nexposure_ev = 2.0",
    ))
    .unwrap();
    assert_eq!(fixed.transform.exposure, 4.0);
    assert!(fixed.auto.is_none());
}

#[test]
fn the_auto_exposure_ignores_the_light_and_survives_views_without_surfaces() {
    let scene = cornell();
    let settings = RenderSettings::default();
    let renderer = Renderer::new(scene.clone()).unwrap();
    let boxed = probe_exposure(&renderer, &camera(64), &settings).unwrap();
    assert!(boxed.warning.is_none(), "{boxed:?}");

    // The same box with its light 10⁶ times brighter: every lit wall is 10⁶ times brighter,
    // so the exposure is 10⁻⁶ times — the emitter itself plays no part.
    let mut sun = (*scene).clone();
    for m in &mut sun.materials {
        m.emission = m.emission.map(|e| e * 1e6);
    }
    let sun = Renderer::new(Arc::new(sun)).unwrap();
    let bright = probe_exposure(&sun, &camera(64), &settings).unwrap();
    let ratio = bright.exposure * 1e6 / boxed.exposure;
    assert!((ratio - 1.0).abs() < 1e-3, "{ratio} {bright:?}");

    // Looking out of the open front of the box: nothing but background.
    let away = Camera::look_at(
        DVec3::new(0.0, 1.0, 3.9),
        DVec3::new(0.0, 1.0, 10.0),
        DVec3::Y,
        39.3,
        64,
        64,
    )
    .unwrap();
    let void = probe_exposure(&renderer, &away, &settings).unwrap();
    assert_eq!(void.exposure, 1.0);
    assert!(void.warning.is_some(), "{void:?}");

    // Only the emitter in view: from just below the light, looking up at it.
    let lamp = Camera::look_at(
        DVec3::new(0.0, 1.9, 0.0),
        DVec3::new(0.0, 2.5, 0.0),
        DVec3::Z,
        10.0,
        64,
        64,
    )
    .unwrap();
    let only_light = probe_exposure(&renderer, &lamp, &settings).unwrap();
    assert!(only_light.exposure.is_finite() && only_light.exposure > 0.0);
    assert!(only_light.warning.is_some(), "{only_light:?}");
}
