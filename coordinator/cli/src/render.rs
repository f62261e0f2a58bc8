//! `glimpse render`: one fully ray-traced frame of a scene (or of a job's camera path) to EXR,
//! plus a tone-mapped PNG preview.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use glam::DVec3;
use glimpse_common::camera::{Camera, validate_size};
use glimpse_common::frame::PixelMask;
use glimpse_common::frame_io::{write_exr, write_png_preview};
use glimpse_common::job::JobSpec;
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{LoadOptions, Scene};
use glimpse_worker::render::{Renderer, frame_seed};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Scene file (.gltf, .glb or .obj). Not used with --job.
    #[arg(required_unless_present = "job", conflicts_with = "job")]
    pub scene: Option<PathBuf>,
    /// Render a frame of this job's camera path (scene, size, seed and settings from the job).
    #[arg(long, requires = "frame")]
    pub job: Option<PathBuf>,
    /// Frame of the job to render (0-based).
    #[arg(long, requires = "job")]
    pub frame: Option<u32>,
    /// A camera of the scene file, by name or index.
    #[arg(long, conflicts_with_all = ["from", "job"])]
    pub camera: Option<String>,
    /// Camera position `x,y,z` (metres); needs --at.
    #[arg(
        long,
        requires = "at",
        conflicts_with = "job",
        allow_hyphen_values = true
    )]
    pub from: Option<String>,
    /// Point the camera looks at, `x,y,z`.
    #[arg(long, requires = "from", allow_hyphen_values = true)]
    pub at: Option<String>,
    /// Vertical field of view, degrees (with --from; default 50).
    #[arg(long, requires = "from")]
    pub fov: Option<f64>,
    /// Image size `WxH` (default 640x480, or the job's size).
    #[arg(long)]
    pub size: Option<String>,
    /// Samples per pixel (default: the job's, else 4).
    #[arg(long)]
    pub spp: Option<u32>,
    /// Shadow samples per area light per pixel sample.
    #[arg(long)]
    pub light_samples: Option<u32>,
    /// Maximum chain of mirror / glass / glossy bounces.
    #[arg(long)]
    pub max_specular_depth: Option<u32>,
    /// Random seed (default: the job's, else 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Add a default light to scenes that have none, instead of refusing them.
    #[arg(long)]
    pub default_light: bool,
    /// Light the scene with an environment, which rays that miss also see: a uniform radiance
    /// `R,G,B` (W·sr⁻¹·m⁻²), an equirectangular `.hdr` or `.exr` file, or `sky` (built in).
    #[arg(long, value_parser = Environment::from_arg)]
    pub environment: Option<Environment>,
    /// Turn the environment about the up (+Y) axis, degrees (counter-clockwise from above).
    #[arg(long, allow_hyphen_values = true)]
    pub environment_rotation: Option<f32>,
    /// Scale the environment's radiance.
    #[arg(long, allow_hyphen_values = true)]
    pub environment_intensity: Option<f32>,
    /// Output EXR file; a PNG preview is written beside it (same name, `.png`).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Parse `x,y,z`.
fn parse_vec3(flag: &str, text: &str) -> anyhow::Result<DVec3> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        bail!("--{flag}: expected x,y,z, got {text:?}");
    }
    let mut v = [0.0f64; 3];
    for (slot, p) in v.iter_mut().zip(&parts) {
        *slot = p
            .parse()
            .map_err(|_| anyhow!("--{flag}: {p:?} is not a number (in {text:?})"))?;
        if !slot.is_finite() {
            bail!("--{flag}: {p:?} is not finite");
        }
    }
    Ok(DVec3::from(v))
}

/// Parse `WxH` (also `W×H`) and check it against the image-size limits.
pub fn parse_size(text: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = text
        .split_once(['x', 'X', '×'])
        .ok_or_else(|| anyhow!("--size: expected WxH, e.g. 640x480, got {text:?}"))?;
    let w: u32 = w
        .trim()
        .parse()
        .map_err(|_| anyhow!("--size: width {w:?} is not a whole number"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|_| anyhow!("--size: height {h:?} is not a whole number"))?;
    validate_size(w, h).map_err(|e| anyhow!("--{e}"))?;
    Ok((w, h))
}

pub(crate) fn load_scene(path: &Path, options: LoadOptions) -> anyhow::Result<Scene> {
    let scene = glimpse_common::scene::load(path, &options)?;
    Ok(scene)
}

/// The camera for a one-off render: --camera, --from/--at, the scene's first camera, or the
/// automatic camera that frames the scene.
fn choose_camera(args: &RenderArgs, scene: &Scene, w: u32, h: u32) -> anyhow::Result<Camera> {
    if let Some(sel) = &args.camera {
        let found = scene
            .cameras
            .iter()
            .find(|c| &c.name == sel)
            .or_else(|| sel.parse::<usize>().ok().and_then(|i| scene.cameras.get(i)));
        let Some(cam) = found else {
            let names: Vec<String> = scene
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| format!("{i}: {:?}", c.name))
                .collect();
            bail!(
                "--camera: the scene has no camera {sel:?} (cameras: {})",
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            );
        };
        let camera = cam.to_camera(w, h);
        camera
            .validate()
            .map_err(|e| anyhow!("--camera {sel:?}: {e}"))?;
        return Ok(camera);
    }
    if let (Some(from), Some(at)) = (&args.from, &args.at) {
        let from = parse_vec3("from", from)?;
        let at = parse_vec3("at", at)?;
        let fov = args.fov.unwrap_or(50.0);
        if !(fov.is_finite() && fov > 0.0 && fov < 180.0) {
            bail!("--fov: vertical field of view must be in (0, 180) degrees, got {fov}");
        }
        return Camera::look_at(from, at, DVec3::Y, fov, w, h)
            .map_err(|e| anyhow!("--from/--at: {e}"));
    }
    match scene.cameras.first() {
        Some(cam) => {
            let camera = cam.to_camera(w, h);
            camera.validate()?;
            Ok(camera)
        }
        None => Ok(scene.auto_camera(w, h)),
    }
}

fn apply_overrides(args: &RenderArgs, mut s: RenderSettings) -> RenderSettings {
    if let Some(v) = args.spp {
        s.spp = v;
    }
    if let Some(v) = args.light_samples {
        s.light_samples = v;
    }
    if let Some(v) = args.max_specular_depth {
        s.max_specular_depth = v;
    }
    if let Some(e) = &args.environment {
        s.environment = Some(e.clone());
    }
    if let Some(v) = args.environment_rotation {
        s.environment_rotation_deg = v;
    }
    if let Some(v) = args.environment_intensity {
        s.environment_intensity = v;
    }
    s
}

pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let exr_path = args.output.clone();
    if exr_path.extension().and_then(|e| e.to_str()) != Some("exr") {
        bail!(
            "-o {}: the output must be an .exr file (a .png preview is written beside it)",
            exr_path.display()
        );
    }
    let png_path = exr_path.with_extension("png");

    let (scene_path, scene, camera, settings, seed, job) = if let Some(job_path) = &args.job {
        let frame = args.frame.unwrap_or(0);
        let job = JobSpec::load(job_path)?;
        let mut options = job.load_options();
        options.default_light |= args.default_light;
        if args.environment.is_some() {
            options.environment = args.environment.clone();
        }
        let scene = load_scene(&job.scene, options)?;
        job.validate_for_scene(&scene)?;
        for warning in job.warnings_for_scene(&scene) {
            tracing::warn!(job = %job_path.display(), "{warning}");
        }
        let mut camera = job
            .camera_at_frame(&scene, frame)
            .with_context(|| format!("{}: --frame {frame}", job_path.display()))?;
        if let Some(size) = &args.size {
            let (w, h) = parse_size(size)?;
            camera = camera.with_size(w, h);
        }
        let settings = apply_overrides(&args, job.render.clone());
        let seed = frame_seed(args.seed.unwrap_or(job.seed), frame);
        (job.scene.clone(), scene, camera, settings, seed, Some(job))
    } else {
        let path = args
            .scene
            .clone()
            .ok_or_else(|| anyhow!("a scene file (or --job) is required"))?;
        let (w, h) = parse_size(args.size.as_deref().unwrap_or("640x480"))?;
        let scene = load_scene(
            &path,
            LoadOptions {
                default_light: args.default_light,
                environment: args.environment.clone(),
            },
        )?;
        let camera = choose_camera(&args, &scene, w, h)?;
        let settings = apply_overrides(&args, RenderSettings::default());
        let seed = frame_seed(args.seed.unwrap_or(1), 0);
        (path, scene, camera, settings, seed, None)
    };
    glimpse_worker::render::validate_settings(&settings)?;
    settings
        .validate_environment()
        .map_err(|(field, message)| {
            let flag = match field {
                "environment_rotation_deg" => "environment-rotation",
                f => &f.replace('_', "-"),
            };
            anyhow!("--{flag}: {message}")
        })?;

    let start = Instant::now();
    let triangles = scene.triangle_count();
    let renderer =
        Renderer::new(Arc::new(scene)).with_context(|| format!("{}", scene_path.display()))?;
    tracing::info!(
        scene = %scene_path.display(),
        triangles,
        bvh_build_ms = renderer.build_time().as_secs_f64() * 1e3,
        "scene ready"
    );

    let pixels = camera.width as u64 * camera.height as u64;
    let bar = progress_bar(pixels);
    let mut frame = glimpse_common::frame::Frame::new(camera);
    let mask = PixelMask::full(camera.width, camera.height);
    let render_start = Instant::now();
    let stats = renderer.render_masked_with_progress(
        &camera,
        &settings,
        seed,
        &mask,
        &mut frame,
        &|n| bar.inc(n as u64),
    )?;
    bar.finish_and_clear();
    let render_s = render_start.elapsed().as_secs_f64();

    if let Some(dir) = exr_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("-o {}: cannot create its directory", exr_path.display()))?;
    }
    write_exr(&exr_path, &frame)?;
    write_png_preview(
        &png_path,
        &frame,
        &preview_display(job.as_ref(), &renderer, &camera, &settings)?,
    )?;
    let rays = stats.rays.total();
    tracing::info!(
        width = camera.width,
        height = camera.height,
        spp = settings.spp,
        rays,
        primary = stats.rays.primary,
        shadow = stats.rays.shadow,
        secondary = stats.rays.secondary,
        render_s,
        mrays_per_s = rays as f64 / render_s.max(1e-9) / 1e6,
        total_s = start.elapsed().as_secs_f64(),
        "rendered"
    );
    println!(
        "wrote {} and {} ({}×{}, {} spp, {:.2} s, {:.2} Mrays/s)",
        exr_path.display(),
        png_path.display(),
        camera.width,
        camera.height,
        settings.spp,
        render_s,
        rays as f64 / render_s.max(1e-9) / 1e6
    );
    Ok(())
}

/// A progress bar on a terminal; hidden otherwise.
fn progress_bar(len: u64) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template(
        "{spinner} rendering [{bar:40}] {percent:>3}% {pos}/{len} px, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// The preview's display transform: the job's (its fixed exposure, or the `auto` probe of its
/// frame 0, as its coordinator resolves it; docs/display.md), or without a job the default
/// `[display]` with the `auto` probe of this view under `settings` (an `--environment` lights
/// the probe too).
fn preview_display(
    job: Option<&JobSpec>,
    renderer: &Renderer,
    camera: &glimpse_common::camera::Camera,
    settings: &RenderSettings,
) -> anyhow::Result<glimpse_common::display::DisplayTransform> {
    let display = job.map(|j| j.display.clone()).unwrap_or_default();
    if let Some(e) = display.fixed_exposure() {
        return Ok(display.transform(e));
    }
    let first = match job {
        Some(job) => job.camera_at_frame(renderer.scene(), 0)?,
        None => *camera,
    };
    let settings = match job {
        Some(j) => RenderSettings {
            environment: settings.environment.clone(),
            environment_rotation_deg: settings.environment_rotation_deg,
            environment_intensity: settings.environment_intensity,
            ..j.render.clone()
        },
        None => settings.clone(),
    };
    let auto = glimpse_worker::render::exposure::probe_exposure(renderer, &first, &settings)?;
    if let Some(warning) = &auto.warning {
        tracing::warn!(exposure = auto.exposure, "auto exposure: {warning}");
    }
    Ok(display.transform(auto.exposure))
}
