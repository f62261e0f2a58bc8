//! The job specification: a TOML file that names a scene and says what to render, validated up
//! front so a bad job fails before any work is scheduled.
//!
//! ```toml
//! scene = "scenes/atrium.gltf"      # relative to the job file
//! mode = "walkthrough"              # "dynamic", or "full" (every frame fully ray traced)
//! frames = 200
//! fps = 25
//! size = [640, 480]
//! seed = 1
//! default_light = false             # true: light a scene without lights with a headlight
//! indirect = "none"                 # walkthrough/full: "photons" adds global illumination from
//!                                   # one photon mesh solution ([photons] budget), default "none"
//! [camera]                          # optional if the scene has a camera
//! keys = [ { t = 0.0, from = [0, 1.6, 8], at = [0, 1.6, 0], fov_deg = 50 }, ... ]
//! [display]                         # viewing conditions of the AQM
//! screen_width_m = 0.5
//! viewing_distance_m = 0.6
//! peak_luminance = 100.0
//! [quality]
//! preset = "balanced"               # draft | balanced | final
//! [quality.aqm]                     # glimpse_common::aqm_params::AqmParams
//! [render]                          # glimpse_common::render_settings::RenderSettings
//! environment = [1.0, 1.0, 1.0]     # a uniform sky lighting every surface (W·sr⁻¹·m⁻²),
//!                                   # or "studio.hdr" / "studio.exr" (equirectangular, relative
//!                                   # to the job file), or "sky" (the built-in procedural sky)
//! environment_rotation_deg = 0.0    # about +Y, counter-clockwise seen from above
//! environment_intensity = 1.0       # factor on the environment's radiance
//! [photons]                         # dynamic mode and indirect = "photons": PhotonSettings
//! [[motion]]                        # dynamic mode: move a named object by keys
//! object = "ball"                   # glimpse_common::animation::KeyedMotion
//! keys = [ { t = 0.0 }, { t = 2.0, translation = [1, 0, 0], rotation_deg = [0, 90, 0] } ]
//! ```
//!
//! Only `scene` and `frames` are required (and `[camera]` when the scene has no camera: that
//! is checked against the loaded scene by [`JobSpec::validate_for_scene`]). Every table
//! refuses unknown keys, so typos are errors that name the key. Errors are
//! [`Error::JobField`] with the dotted field (`camera.keys[2].fov_deg`) and the line, or
//! [`Error::JobSyntax`] with the line for TOML syntax errors. Fields the scene cannot use are
//! reported by [`JobSpec::warnings_for_scene`], never silently ignored.
//!
//! Adding a field: put it (with `#[serde(default)]` semantics) into the table's struct, a check
//! into `JobSpec::validate` if it has a range, and a rule into `UNUSED_FIELD_RULES` if some
//! scenes or modes cannot use it.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::aqm_params::AqmParams;
use crate::camera::{Camera, validate_size};
use crate::camera_path::{CameraKey, CameraPath};
use crate::error::{Error, Result};
use crate::render_settings::{Environment, RenderSettings};
use crate::scene::{LoadOptions, Scene};

/// Most frames a job may have.
const MAX_FRAMES: u32 = 1_000_000;
/// Highest frame rate accepted, frames per second.
const MAX_FPS: f64 = 1000.0;

/// How a job renders its frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Static scene, moving camera: keyframes ray traced, in-betweens 3D-warped (paper §4).
    #[default]
    Walkthrough,
    /// Moving objects: photon-traced indirect lighting collected across frames (paper §5).
    Dynamic,
    /// Every frame fully ray traced (the reference).
    Full,
    /// No rendering: `frames` empty tasks. The dispatch benchmark's and the protocol tests'
    /// job, which a coordinator accepts only when told to (`glimpse serve --allow-noop-jobs`).
    Noop,
}

impl Mode {
    /// Every mode, in the order error messages list them.
    const ALL: [Mode; 4] = [Mode::Full, Mode::Walkthrough, Mode::Dynamic, Mode::Noop];

    /// The mode's name in a job file (`mode = "…"`), in the journal and on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Walkthrough => "walkthrough",
            Mode::Dynamic => "dynamic",
            Mode::Full => "full",
            Mode::Noop => "noop",
        }
    }

    /// The mode named `name` (exactly as [`Mode::as_str`] writes it).
    pub fn from_name(name: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.as_str() == name)
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `indirect`: where a walkthrough or full job's indirect diffuse light comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Indirect {
    /// Direct light and specular paths only (the ray tracer alone).
    #[default]
    None,
    /// Global illumination from one photon-traced mesh solution of the static scene (its
    /// budget chosen by the AQM as in dynamic mode, `[photons]` settings), computed once and
    /// read by every ray trace of the job.
    Photons,
}

/// `[quality] preset`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QualityPreset {
    Draft,
    #[default]
    Balanced,
    Final,
}

/// One `[camera] keys` entry as written in the file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraKeySpec {
    /// Time, seconds.
    t: f64,
    pub from: [f64; 3],
    at: [f64; 3],
    /// Vertical field of view, degrees.
    fov_deg: f64,
    /// Up direction; default [0, 1, 0].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub up: Option<[f64; 3]>,
}

/// `[camera]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub keys: Vec<CameraKeySpec>,
}

/// `[display]`: how the frames are shown and to whom — the display transform of every
/// delivered frame and preview and of every AQM call of the job (docs/display.md), and the
/// viewing geometry the perceptual metric assumes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisplaySpec {
    /// Physical width of the image on the screen, metres.
    pub screen_width_m: f64,
    /// Distance from the eye to the screen, metres.
    pub viewing_distance_m: f64,
    /// Luminance of display white, cd/m².
    pub peak_luminance: f64,
    /// Luminance of display black, cd/m².
    black_luminance: f64,
    /// Reflected ambient light added to every pixel, cd/m².
    ambient_luminance: f64,
    /// `"auto"` (one exposure per job from a probe of the first frame's view) or a multiplier.
    pub exposure: crate::display::ExposureSpec,
    /// The exposure in stops (2^ev); exclusive with a numeric `exposure`.
    #[serde(skip_serializing_if = "Option::is_none")]
    exposure_ev: Option<f64>,
    pub tone_curve: crate::display::ToneCurve,
}

impl Default for DisplaySpec {
    fn default() -> Self {
        let aqm = crate::aqm_params::AqmParams::default();
        DisplaySpec {
            screen_width_m: 0.5,
            viewing_distance_m: 0.6,
            peak_luminance: aqm.peak_luminance,
            black_luminance: aqm.black_luminance,
            ambient_luminance: aqm.ambient_luminance,
            exposure: crate::display::ExposureSpec::Auto,
            exposure_ev: None,
            tone_curve: crate::display::ToneCurve::Filmic,
        }
    }
}

impl DisplaySpec {
    /// The fixed exposure, if the job sets one (`exposure` or `exposure_ev`); `None`: auto.
    pub fn fixed_exposure(&self) -> Option<f64> {
        match (self.exposure, self.exposure_ev) {
            (crate::display::ExposureSpec::Fixed(e), _) => Some(e),
            (crate::display::ExposureSpec::Auto, Some(ev)) => Some(ev.exp2()),
            (crate::display::ExposureSpec::Auto, None) => None,
        }
    }

    /// The job's display transform once its exposure is known.
    pub fn transform(&self, exposure: f64) -> crate::display::DisplayTransform {
        crate::display::DisplayTransform {
            exposure,
            tone_curve: self.tone_curve,
        }
    }

    /// Pixels per degree of visual angle at the screen centre for an image `width_px` wide
    /// (docs/aqm-spec.md §4.5; the lowest ppd on the screen, so the conservative choice — the AQM's own
    /// display model uses the same, see `worker::aqm::pipeline`).
    pub fn pixels_per_degree(&self, width_px: u32) -> f64 {
        crate::aqm_params::ppd_centre(
            width_px as f64,
            self.screen_width_m,
            self.viewing_distance_m,
        )
    }
}

/// `[quality]`: the preset and the walkthrough thresholds (paper §4, docs/render-spec.md B1–B8). Each
/// threshold is an `Option` that overrides the preset's value; [`QualitySpec::walkthrough`]
/// resolves them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QualitySpec {
    pub preset: QualityPreset,
    /// Frames per initial walkthrough segment at most, N+1 (keyframes included; ≥ 2); the
    /// frames are shared evenly among as few segments as that allows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub initial_segment: Option<u32>,
    /// Split a segment when the AQM global measure at its middle frame exceeds this, percent.
    #[serde(skip_serializing_if = "Option::is_none")]
    split_threshold_pct: Option<f64>,
    /// Mask (a): pixels whose flow is slower than this are ray traced, deg/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    slow_flow_deg_s: Option<f64>,
    /// Mask (b) rule (i): a connected group of a specular object over this many JND selects it.
    #[serde(skip_serializing_if = "Option::is_none")]
    specular_jnd: Option<f64>,
    /// Mask (b) rule (ii): more than this share (0..1) of its pixels over 1 JND selects it.
    #[serde(skip_serializing_if = "Option::is_none")]
    specular_fraction: Option<f64>,
    /// Mask (b) rule (i): the smallest 8-connected group of pixels over `specular_jnd` that
    /// selects an object, pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    specular_min_group_px: Option<u32>,
    /// Mask (b) per pixel: in each in-between, a selected specular object is ray traced only
    /// where the view-dependent parts of the two keyframes' warped predictions differ by more
    /// than this local contrast (|Δ| / adaptation luminance, over a 5×5 window, dilated by
    /// 1 px), and where only one keyframe sees it from more than 2° away from the frame's view;
    /// elsewhere the warped blend is kept. 0: the whole object (the paper's rule).
    #[serde(skip_serializing_if = "Option::is_none")]
    specular_pixel_contrast: Option<f64>,
    /// Motion-compensated spatiotemporal antialiasing as the last step (B8).
    #[serde(skip_serializing_if = "Option::is_none")]
    antialias: Option<bool>,
    /// `[quality.aqm]`.
    pub aqm: AqmParams,
}

/// The walkthrough thresholds after the preset and the overrides are applied.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WalkthroughQuality {
    pub initial_segment: u32,
    pub split_threshold_pct: f64,
    pub slow_flow_deg_s: f64,
    pub specular_jnd: f64,
    pub specular_fraction: f64,
    /// Smallest group for rule (i), pixels (older serialised values lack it: 0 reads as 1).
    #[serde(default)]
    pub specular_min_group_px: u32,
    /// Per-pixel refinement of mask (b), local contrast (0: whole objects; older serialised
    /// values lack it).
    #[serde(default)]
    pub specular_pixel_contrast: f64,
    pub antialias: bool,
}

/// `balanced`'s [`WalkthroughQuality::specular_pixel_contrast`] (measured with
/// `glimpse bench walkthrough`; `draft` uses twice it, `final` 0).
const BALANCED_SPECULAR_PIXEL_CONTRAST: f64 = 0.2;

impl QualityPreset {
    /// The preset's walkthrough thresholds. `balanced` is the seed's (25 frames, 10 %,
    /// 0.5 deg/s, 2 JND, 25 %, antialiased) with selected specular objects ray traced per
    /// pixel, where their two predictions disagree; `draft` warps more and checks less;
    /// `final` splits earlier, ray traces more and keeps the paper's whole-object rule.
    pub fn walkthrough(self) -> WalkthroughQuality {
        match self {
            QualityPreset::Draft => WalkthroughQuality {
                initial_segment: 33,
                split_threshold_pct: 15.0,
                slow_flow_deg_s: 0.3,
                specular_jnd: 3.0,
                specular_fraction: 0.4,
                specular_min_group_px: 8,
                specular_pixel_contrast: BALANCED_SPECULAR_PIXEL_CONTRAST * 2.0,
                antialias: false,
            },
            QualityPreset::Balanced => WalkthroughQuality {
                initial_segment: 25,
                split_threshold_pct: 10.0,
                slow_flow_deg_s: 0.5,
                specular_jnd: 2.0,
                specular_fraction: 0.25,
                specular_min_group_px: 1,
                specular_pixel_contrast: BALANCED_SPECULAR_PIXEL_CONTRAST,
                antialias: true,
            },
            QualityPreset::Final => WalkthroughQuality {
                initial_segment: 17,
                split_threshold_pct: 5.0,
                slow_flow_deg_s: 0.8,
                specular_jnd: 1.5,
                specular_fraction: 0.15,
                specular_min_group_px: 1,
                specular_pixel_contrast: 0.0,
                antialias: true,
            },
        }
    }
}

impl QualitySpec {
    /// The preset's walkthrough thresholds with every field set in the file overriding it.
    pub fn walkthrough(&self) -> WalkthroughQuality {
        let p = self.preset.walkthrough();
        WalkthroughQuality {
            initial_segment: self.initial_segment.unwrap_or(p.initial_segment),
            split_threshold_pct: self.split_threshold_pct.unwrap_or(p.split_threshold_pct),
            slow_flow_deg_s: self.slow_flow_deg_s.unwrap_or(p.slow_flow_deg_s),
            specular_jnd: self.specular_jnd.unwrap_or(p.specular_jnd),
            specular_fraction: self.specular_fraction.unwrap_or(p.specular_fraction),
            specular_min_group_px: self
                .specular_min_group_px
                .unwrap_or(p.specular_min_group_px),
            specular_pixel_contrast: self
                .specular_pixel_contrast
                .unwrap_or(p.specular_pixel_contrast),
            antialias: self.antialias.unwrap_or(p.antialias),
        }
    }

    /// Range checks of the walkthrough fields and of `[quality.aqm]`, naming the field
    /// (`quality.split_threshold_pct`, `quality.aqm.beta`): a value a worker would refuse must
    /// fail at submission, not on every worker that leases its task.
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, message: String| Err(Error::invalid(field, message));
        self.aqm
            .validate()
            .map_err(|(field, message)| Error::invalid(format!("quality.aqm.{field}"), message))?;
        if let Some(n) = self.initial_segment
            && !(2..=MAX_FRAMES).contains(&n)
        {
            return bad(
                "quality.initial_segment",
                format!("must be in 2..={MAX_FRAMES} frames (keyframes included), got {n}"),
            );
        }
        if let Some(v) = self.split_threshold_pct
            && !(v.is_finite() && v > 0.0 && v <= 100.0)
        {
            return bad(
                "quality.split_threshold_pct",
                format!("must be a percentage in (0, 100], got {v}"),
            );
        }
        if let Some(v) = self.slow_flow_deg_s
            && !(v.is_finite() && v >= 0.0)
        {
            return bad(
                "quality.slow_flow_deg_s",
                format!("must be a finite speed >= 0 deg/s, got {v}"),
            );
        }
        if let Some(v) = self.specular_jnd
            && !(v.is_finite() && v > 0.0 && v <= 19.0)
        {
            return bad(
                "quality.specular_jnd",
                format!("must be in (0, 19] JND, got {v}"),
            );
        }
        if let Some(v) = self.specular_fraction
            && !(v.is_finite() && (0.0..=1.0).contains(&v))
        {
            return bad(
                "quality.specular_fraction",
                format!("must be a share in [0, 1], got {v}"),
            );
        }
        if let Some(v) = self.specular_pixel_contrast
            && !(v.is_finite() && (0.0..=100.0).contains(&v))
        {
            return bad(
                "quality.specular_pixel_contrast",
                format!("must be a contrast in [0, 100] (0: whole objects), got {v}"),
            );
        }
        if let Some(g) = self.specular_min_group_px
            && !(1..=1_000_000).contains(&g)
        {
            return bad(
                "quality.specular_min_group_px",
                format!("must be in 1..=1000000 pixels, got {g}"),
            );
        }
        Ok(())
    }
}

/// `[photons]`: the dynamic mode's photon settings, exactly
/// [`crate::photon_settings::PhotonSettings`] (its fields, defaults and ranges);
/// [`JobSpec::photon_settings`] is the one place a job's settings are resolved.
type PhotonSpec = crate::photon_settings::PhotonSettings;

/// A validated job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// The scene file, resolved against the job file's directory (required in every mode but
    /// `noop`, whose jobs render nothing).
    #[serde(default)]
    pub scene: PathBuf,
    #[serde(default)]
    pub mode: Mode,
    /// Number of frames (≥ 1); frame k is at time k / fps.
    pub frames: u32,
    /// Frames per second.
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Image width and height, pixels.
    #[serde(default = "default_size")]
    pub size: [u32; 2],
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Light a scene that has no light of its own with the loader's default headlight
    /// ([`crate::scene::LoadOptions::default_light`]) instead of refusing it.
    #[serde(default)]
    pub default_light: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraSpec>,
    #[serde(default)]
    pub display: DisplaySpec,
    #[serde(default)]
    pub quality: QualitySpec,
    #[serde(default)]
    pub render: RenderSettings,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub photons: Option<PhotonSpec>,
    /// `indirect = "photons" | "none"` (walkthrough and full jobs; default none). Dynamic
    /// jobs always take their indirect light from photons.
    #[serde(default, skip_serializing_if = "is_indirect_none")]
    pub indirect: Indirect,
    /// `[[motion]]`: objects moved by keys in the job file (dynamic mode), on top of the
    /// scene's own glTF animation.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub motion: Vec<crate::animation::KeyedMotion>,

    /// The job file this came from (for messages).
    #[serde(skip)]
    pub source: PathBuf,
    /// Dotted keys present in the file (`render.spp`, `quality`, …), to tell "set by the user"
    /// from "defaulted" when warning about unused fields.
    #[serde(skip)]
    explicit: BTreeSet<String>,
}

fn is_indirect_none(i: &Indirect) -> bool {
    *i == Indirect::None
}

fn default_fps() -> f64 {
    25.0
}
fn default_size() -> [u32; 2] {
    [640, 480]
}
fn default_seed() -> u64 {
    1
}

/// A field some scenes or modes cannot use: when the user set `field` (or anything under it)
/// and `unused` holds, [`JobSpec::warnings_for_scene`] says so.
struct UnusedFieldRule {
    field: &'static str,
    unused: fn(&JobSpec, &Scene) -> bool,
    why: &'static str,
}

fn has_reflective_or_refractive(scene: &Scene) -> bool {
    scene
        .materials
        .iter()
        .any(|m| m.mirror || m.transmission > 0.0)
}

fn has_emissive_triangles(scene: &Scene) -> bool {
    scene.meshes.iter().any(|m| {
        !m.indices.is_empty()
            && scene
                .materials
                .get(m.material as usize)
                .is_some_and(|mat| mat.is_emissive())
    })
}

/// Fields that only some scenes or modes use.
const UNUSED_FIELD_RULES: &[UnusedFieldRule] = &[
    UnusedFieldRule {
        field: "render.max_specular_depth",
        unused: |_, scene| !has_reflective_or_refractive(scene),
        why: "the scene has no mirror or transmissive material",
    },
    UnusedFieldRule {
        field: "render.light_samples",
        unused: |_, scene| !has_emissive_triangles(scene),
        why: "the scene has no emissive (area-light) triangles",
    },
    UnusedFieldRule {
        field: "quality",
        unused: |job, _| job.mode == Mode::Full,
        why: "mode \"full\" ray traces every frame and never runs the perceptual metric",
    },
    UnusedFieldRule {
        field: "motion",
        unused: |job, _| job.mode != Mode::Dynamic,
        why: "only mode \"dynamic\" moves objects (walkthroughs are of static scenes)",
    },
    UnusedFieldRule {
        field: "photons",
        unused: |job, _| job.mode != Mode::Dynamic && job.indirect != Indirect::Photons,
        why: "only mode \"dynamic\" and jobs with `indirect = \"photons\"` trace photons",
    },
];

impl JobSpec {
    /// The AQM parameters every AQM run of this job uses: `[quality.aqm]`, with the viewing
    /// geometry, the display range and the display transform of `[display]` (one description
    /// of the viewer per job; an explicit `[quality.aqm] ppd` still wins). `display` is the
    /// job's transform with its exposure resolved (`glimpse_worker` computes `auto`).
    pub fn aqm_params(
        &self,
        display: &crate::display::DisplayTransform,
    ) -> crate::aqm_params::AqmParams {
        crate::aqm_params::AqmParams {
            screen_width_m: self.display.screen_width_m,
            viewing_distance_m: self.display.viewing_distance_m,
            peak_luminance: self.display.peak_luminance,
            black_luminance: self.display.black_luminance,
            ambient_luminance: self.display.ambient_luminance,
            exposure: Some(display.exposure),
            tone_curve: display.tone_curve,
            ..self.quality.aqm.clone()
        }
    }

    /// Read and validate a job file.
    pub fn load(path: &Path) -> Result<JobSpec> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        JobSpec::parse(&text, path)
    }

    /// Parse and validate job text. `job_path` names the file in messages, and its directory
    /// is where a relative `scene` is resolved.
    pub fn parse(text: &str, job_path: &Path) -> Result<JobSpec> {
        let doc = toml::de::DeTable::parse(text).map_err(|e| Error::JobSyntax {
            path: job_path.to_path_buf(),
            line: e.span().map(|s| line_of(text, s.start)).unwrap_or(1),
            message: e.message().trim().to_string(),
        })?;
        let doc = doc.into_inner();
        let mut spec: JobSpec =
            toml::from_str(text).map_err(|e| serde_error(job_path, text, &doc, &e))?;
        spec.source = job_path.to_path_buf();
        let mut explicit = BTreeSet::new();
        collect_keys(&doc, "", &mut explicit);
        spec.explicit = explicit;
        let base = job_path.parent().unwrap_or(Path::new(""));
        if spec.scene.is_relative() && !spec.scene.as_os_str().is_empty() {
            spec.scene = base.join(&spec.scene);
        }
        if let Some(Environment::Image(file)) = &mut spec.render.environment
            && file.is_relative()
            && file.as_os_str() != Environment::SKY
        {
            *file = base.join(&*file);
        }
        spec.validate().map_err(|e| match e {
            Error::Invalid { field, message } => {
                let message = match span_of(&doc, &field) {
                    Some(pos) => format!("{message} (line {})", line_of(text, pos)),
                    None => message,
                };
                Error::JobField {
                    path: job_path.to_path_buf(),
                    field,
                    message,
                }
            }
            other => other,
        })?;
        Ok(spec)
    }

    /// Range checks; errors are [`Error::Invalid`] naming the field (`parse` adds file and
    /// line). Also builds the camera path.
    fn validate(&mut self) -> Result<()> {
        self.validate_scene_file()?;
        self.validate_timing()?;
        validate_size(self.size[0], self.size[1])?;
        self.validate_display()?;
        self.validate_no_display_in_quality()?;
        self.quality.validate()?;
        self.validate_indirect()?;
        self.validate_render()?;
        self.validate_camera_path()
    }

    /// `scene`: present (but in `noop` jobs), with a file extension the loaders know.
    fn validate_scene_file(&self) -> Result<()> {
        if self.mode == Mode::Noop {
            return Ok(());
        }
        if self.scene.as_os_str().is_empty() {
            return invalid("scene", "must name a scene file".into());
        }
        let ext = self
            .scene
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("gltf" | "glb" | "obj")) {
            return invalid(
                "scene",
                format!(
                    "`{}`: unknown scene format, expected a .gltf, .glb or .obj file",
                    self.scene.display()
                ),
            );
        }
        Ok(())
    }

    /// `frames` and `fps`.
    fn validate_timing(&self) -> Result<()> {
        if self.frames == 0 || self.frames > MAX_FRAMES {
            return invalid(
                "frames",
                format!("must be in 1..={MAX_FRAMES}, got {}", self.frames),
            );
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= MAX_FPS) {
            return invalid(
                "fps",
                format!(
                    "must be in (0, {MAX_FPS}] frames per second, got {}",
                    self.fps
                ),
            );
        }
        Ok(())
    }

    /// `[display]`: the viewing geometry, the luminances and the exposure.
    fn validate_display(&self) -> Result<()> {
        for (field, v) in [
            ("display.screen_width_m", self.display.screen_width_m),
            (
                "display.viewing_distance_m",
                self.display.viewing_distance_m,
            ),
            ("display.peak_luminance", self.display.peak_luminance),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return invalid(field, format!("must be a positive number, got {v}"));
            }
        }
        let d = &self.display;
        if !(d.black_luminance.is_finite()
            && d.black_luminance >= 1e-3
            && d.black_luminance < d.peak_luminance)
        {
            return invalid(
                "display.black_luminance",
                format!(
                    "must be in [0.001, peak_luminance = {}), got {}",
                    d.peak_luminance, d.black_luminance
                ),
            );
        }
        if !(d.ambient_luminance.is_finite() && d.ambient_luminance >= 0.0) {
            return invalid(
                "display.ambient_luminance",
                format!("must be finite and ≥ 0, got {}", d.ambient_luminance),
            );
        }
        match (d.exposure, d.exposure_ev) {
            (crate::display::ExposureSpec::Fixed(_), Some(_)) => invalid(
                "display.exposure_ev",
                "set either a numeric `exposure` or `exposure_ev`, not both".into(),
            ),
            (crate::display::ExposureSpec::Fixed(e), None) if !(e.is_finite() && e > 0.0) => {
                invalid(
                    "display.exposure",
                    format!("must be \"auto\" or a positive number, got {e}"),
                )
            }
            (_, Some(ev)) if !(ev.is_finite() && ev.abs() <= 64.0) => invalid(
                "display.exposure_ev",
                format!("must be a number of stops in [-64, 64], got {ev}"),
            ),
            _ => Ok(()),
        }
    }

    /// The display belongs to `[display]` alone: one description of what the viewer sees, so
    /// its fields may not be written under `[quality.aqm]`.
    fn validate_no_display_in_quality(&self) -> Result<()> {
        for field in [
            "exposure",
            "tone_curve",
            "peak_luminance",
            "black_luminance",
            "ambient_luminance",
            "screen_width_m",
            "viewing_distance_m",
        ] {
            let key = format!("quality.aqm.{field}");
            if self.explicit.contains(&key) {
                return invalid(
                    &key,
                    format!("the display is set in `[display]`: write `display.{field}` instead"),
                );
            }
        }
        Ok(())
    }

    /// `indirect` against the mode, and the `[photons]` settings.
    fn validate_indirect(&self) -> Result<()> {
        if self.mode == Mode::Dynamic && self.indirect == Indirect::None && self.explicit_indirect()
        {
            return invalid(
                "indirect",
                "mode \"dynamic\" always takes its indirect light from photons; \
                 `indirect = \"none\"` is for walkthrough and full jobs"
                    .into(),
            );
        }
        if let Some(p) = &self.photons {
            p.validate()
                .map_err(|e| Error::invalid(&e.field, e.message))?;
        }
        Ok(())
    }

    /// `[render]`: sample counts, depth, background and environment.
    fn validate_render(&self) -> Result<()> {
        let r = &self.render;
        if r.spp == 0 || r.spp > 65_536 {
            return invalid("render.spp", format!("must be in 1..=65536, got {}", r.spp));
        }
        if r.light_samples == 0 || r.light_samples > 4096 {
            return invalid(
                "render.light_samples",
                format!("must be in 1..=4096, got {}", r.light_samples),
            );
        }
        if r.max_specular_depth > 64 {
            return invalid(
                "render.max_specular_depth",
                format!("must be at most 64, got {}", r.max_specular_depth),
            );
        }
        if r.background.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return invalid(
                "render.background",
                format!("must be finite and non-negative, got {:?}", r.background),
            );
        }
        if let Some(env) = &r.environment {
            if let Err((field, message)) = r.validate_environment() {
                return invalid(&format!("render.{field}"), message);
            }
            if r.background != [0.0; 3] && *env != Environment::Uniform(r.background) {
                return invalid(
                    "render.environment",
                    "rays that miss see the environment: leave `render.background` unset".into(),
                );
            }
        }
        Ok(())
    }

    /// `[camera]`: the path builds, and every frame's camera exists (interpolated `from` and
    /// `at` could meet).
    fn validate_camera_path(&self) -> Result<()> {
        if let Some(path) = self.camera_path()? {
            for frame in 0..self.frames {
                let t = self.frame_time(frame);
                if path.camera_at(t, self.size[0], self.size[1]).is_err() {
                    return invalid(
                        "camera.keys",
                        format!(
                            "at frame {frame} (t = {t} s) the interpolated `from` and `at` \
                             coincide: the path has no view direction there"
                        ),
                    );
                }
            }
        }
        Ok(())
    }

    /// A spec from its [`JobSpec::canonical_json`] (e.g. sent to a worker), validated again.
    /// It knows no job file: `source` is empty and no field counts as explicitly set.
    pub fn from_canonical_json(json: &str) -> Result<JobSpec> {
        let mut spec: JobSpec = serde_json::from_str(json)
            .map_err(|e| Error::invalid("job", format!("not a canonical job spec: {e}")))?;
        spec.validate()?;
        Ok(spec)
    }

    /// Whether the job's indirect diffuse light comes from a photon mesh solution (always in
    /// dynamic mode; with `indirect = "photons"` in walkthrough and full jobs).
    pub fn photon_indirect(&self) -> bool {
        self.mode == Mode::Dynamic || self.indirect == Indirect::Photons
    }

    fn explicit_indirect(&self) -> bool {
        self.explicit.contains("indirect")
    }

    /// The dynamic mode's photon settings: `[photons]` with every field not written defaulted.
    pub fn photon_settings(&self) -> crate::photon_settings::PhotonSettings {
        self.photons.clone().unwrap_or_default()
    }

    /// How to load this job's scene.
    /// The scene with everything that moves it: its own (glTF) animation and the job's
    /// `[[motion]]` keys. Dynamic mode loads scenes this way on the coordinator and on workers,
    /// so both see the same poses.
    pub fn load_animated_scene(&self) -> Result<(Scene, crate::animation::SceneAnimation)> {
        let (scene, mut animation) =
            crate::animation::load_animated(&self.scene, &self.load_options())?;
        for (i, motion) in self.motion.iter().enumerate() {
            animation
                .add_keyed_motion(&scene, motion)
                .map_err(|e| Error::invalid(format!("motion[{i}]"), e.to_string()))?;
        }
        Ok((scene, animation))
    }

    pub fn load_options(&self) -> LoadOptions {
        LoadOptions {
            default_light: self.default_light,
            environment: self.render.environment.clone(),
        }
    }

    /// Time of frame `frame`, seconds: `frame / fps`.
    pub fn frame_time(&self, frame: u32) -> f64 {
        frame as f64 / self.fps
    }

    /// The job's camera path, if it has a `[camera]` (errors name the bad key; a parsed spec
    /// has none).
    pub fn camera_path(&self) -> Result<Option<CameraPath>> {
        let Some(spec) = &self.camera else {
            return Ok(None);
        };
        let keys = spec
            .keys
            .iter()
            .map(|k| CameraKey {
                t: k.t,
                from: DVec3::from(k.from),
                at: DVec3::from(k.at),
                fov_deg: k.fov_deg,
                up: DVec3::from(k.up.unwrap_or([0.0, 1.0, 0.0])),
            })
            .collect();
        CameraPath::new(keys).map(Some)
    }

    fn job_error(&self, field: &str, message: String) -> Error {
        Error::JobField {
            path: self.source.clone(),
            field: field.to_string(),
            message,
        }
    }

    /// Checks that need the loaded scene: a camera must come from somewhere.
    pub fn validate_for_scene(&self, scene: &Scene) -> Result<()> {
        if self.camera.is_none() && scene.cameras.is_empty() {
            return Err(self.job_error(
                "camera",
                format!(
                    "the scene {} has no camera, so the job needs a `[camera]` table with `keys`",
                    self.scene.display()
                ),
            ));
        }
        Ok(())
    }

    /// The camera of frame `frame`: the job's path at t = frame / fps, or, without a
    /// `[camera]`, the scene's first camera, static.
    pub fn camera_at_frame(&self, scene: &Scene, frame: u32) -> Result<Camera> {
        if frame >= self.frames {
            return Err(Error::invalid(
                "frame",
                format!(
                    "frame {frame} is out of range: the job has {} frames (0..={})",
                    self.frames,
                    self.frames.saturating_sub(1)
                ),
            ));
        }
        let [width, height] = self.size;
        match self.camera_path()? {
            Some(path) => path.camera_at(self.frame_time(frame), width, height),
            None => {
                self.validate_for_scene(scene)?;
                let camera = scene.cameras[0].to_camera(width, height);
                camera.validate()?;
                Ok(camera)
            }
        }
    }

    /// Everything the job sets that this scene (or the job's mode) cannot use, and other
    /// surprises, one sentence each.
    pub fn warnings_for_scene(&self, scene: &Scene) -> Vec<String> {
        let mut warnings = Vec::new();
        for rule in UNUSED_FIELD_RULES {
            let prefix = format!("{}.", rule.field);
            let set = self
                .explicit
                .iter()
                .any(|k| k == rule.field || k.starts_with(&prefix));
            if set && (rule.unused)(self, scene) {
                warnings.push(format!(
                    "{}: `{}` is ignored: {}",
                    self.source.display(),
                    rule.field,
                    rule.why
                ));
            }
        }
        let [width, height] = self.size;
        match self.camera_path().ok().flatten() {
            None => {
                if let Some(cam) = scene.cameras.first()
                    && let Some(aspect) = cam.aspect_ratio
                {
                    let ours = width as f64 / height as f64;
                    if (ours / aspect - 1.0).abs() > 0.01 {
                        warnings.push(format!(
                            "{}: `size` {width}×{height} (aspect {ours:.3}) differs from the \
                             aspect {aspect:.3} of the scene camera `{}`: its vertical field of \
                             view is kept",
                            self.source.display(),
                            cam.name
                        ));
                    }
                }
            }
            Some(path) => {
                let (first, last) = path.time_range();
                let end = self.frame_time(self.frames - 1);
                // Frames cover [0, frames / fps): a path ending there is fully used.
                let covered = self.frame_time(self.frames);
                if path.keys().len() > 1 && last > covered + 1e-9 {
                    warnings.push(format!(
                        "{}: `camera.keys` run to t = {last} s but the frames cover only \
                         t < {covered} s ({} frames at {} fps): the rest of the path is not \
                         rendered",
                        self.source.display(),
                        self.frames,
                        self.fps
                    ));
                }
                if end > last + 1e-9 && path.keys().len() > 1 {
                    warnings.push(format!(
                        "{}: the last frame is at t = {end} s but `camera.keys` end at t = {last} \
                         s: the camera holds still after that",
                        self.source.display()
                    ));
                }
                if first > 1e-9 {
                    warnings.push(format!(
                        "{}: `camera.keys` start at t = {first} s: the camera holds still until then",
                        self.source.display()
                    ));
                }
            }
        }
        warnings
    }

    /// The spec as canonical JSON (fixed field order, defaults filled in, scene path resolved):
    /// equal for equal jobs however they were written.
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(self).expect("a job spec serialises to JSON")
    }

    /// blake3 (hex) of [`JobSpec::canonical_json`]: identifies the job as written (scene by
    /// path).
    pub fn canonical_hash(&self) -> String {
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"glimpse-job-v1\n");
        hasher.update(self.canonical_json().as_bytes());
        hasher.finalize().to_hex().to_string()
    }

    /// blake3 (hex) of the canonical spec with the scene *path* replaced by the scene's content
    /// digest: a key that changes when anything that determines the pixels changes, and not
    /// when the files move.
    pub fn content_hash(&self, scene: &Scene) -> String {
        let mut value = serde_json::to_value(self).expect("a job spec serialises to JSON");
        if let Some(map) = value.as_object_mut() {
            map.insert(
                "scene".into(),
                serde_json::Value::String(scene.digest.clone()),
            );
        }
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"glimpse-job-v1\n");
        hasher.update(value.to_string().as_bytes());
        hasher.finalize().to_hex().to_string()
    }
}

/// A failed range check: an [`Error::Invalid`] naming `field`.
fn invalid(field: &str, message: String) -> Result<()> {
    Err(Error::invalid(field, message))
}

/// 1-based line of byte offset `pos`.
fn line_of(text: &str, pos: usize) -> usize {
    text.as_bytes()[..pos.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// A serde error (unknown key, wrong type, missing field) as a [`Error::JobField`] naming the
/// dotted field and the line.
fn serde_error(job_path: &Path, text: &str, doc: &toml::de::DeTable, e: &toml::de::Error) -> Error {
    let message = e.message().trim().to_string();
    let span = e.span();
    let field = if let Some(name) = backticked_after(&message, "missing field ") {
        // "missing field `x`" points at the table that lacks it.
        let table = span
            .as_ref()
            .and_then(|s| table_at(doc, "", s))
            .unwrap_or_default();
        join(&table, &name)
    } else {
        span.as_ref()
            .and_then(|s| field_at(doc, "", s.start))
            .unwrap_or_default()
    };
    let mut field = field;
    if field.is_empty() {
        field = "(top level)".into();
    }
    let message = match e.span() {
        Some(s) => format!("{message} (line {})", line_of(text, s.start)),
        None => message,
    };
    Error::JobField {
        path: job_path.to_path_buf(),
        field,
        message,
    }
}

fn backticked_after(message: &str, prefix: &str) -> Option<String> {
    let rest = &message[message.find(prefix)? + prefix.len()..];
    let rest = rest.strip_prefix('`')?;
    Some(rest[..rest.find('`')?].to_string())
}

/// The dotted path of the deepest table (or array element) whose span contains `span`
/// (`None`: the document itself).
fn table_at(
    table: &toml::de::DeTable,
    prefix: &str,
    span: &std::ops::Range<usize>,
) -> Option<String> {
    let inside = |s: std::ops::Range<usize>| s.start <= span.start && span.end <= s.end;
    // Header tables' spans need not cover their contents: search depth first.
    for (key, value) in table.iter() {
        let path = join(prefix, key.get_ref());
        match value.get_ref() {
            toml::de::DeValue::Table(t) => {
                if let Some(deeper) = table_at(t, &path, span) {
                    return Some(deeper);
                }
                if inside(value.span()) {
                    return Some(path);
                }
            }
            toml::de::DeValue::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    if let toml::de::DeValue::Table(t) = v.get_ref() {
                        let element = format!("{path}[{i}]");
                        if let Some(deeper) = table_at(t, &element, span) {
                            return Some(deeper);
                        }
                        if inside(v.span()) {
                            return Some(element);
                        }
                    }
                }
            }
            _ => {}
        }
    }
    None
}

/// The dotted path of the deepest key or value whose span contains `pos`.
fn field_at(table: &toml::de::DeTable, prefix: &str, pos: usize) -> Option<String> {
    for (key, value) in table.iter() {
        let path = join(prefix, key.get_ref());
        let in_key = key.span().contains(&pos);
        let in_value = value.span().contains(&pos) || value.span().start == pos;
        if let Some(deeper) = field_in_value(value.get_ref(), &path, pos) {
            return Some(deeper);
        }
        if in_key || in_value {
            return Some(path);
        }
    }
    None
}

fn field_in_value(value: &toml::de::DeValue, path: &str, pos: usize) -> Option<String> {
    match value {
        toml::de::DeValue::Table(t) => field_at(t, path, pos),
        toml::de::DeValue::Array(a) => a.iter().enumerate().find_map(|(i, v)| {
            let element = format!("{path}[{i}]");
            field_in_value(v.get_ref(), &element, pos)
                .or_else(|| v.span().contains(&pos).then_some(element))
        }),
        _ => None,
    }
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// Every key path in the document (tables and leaves; arrays are not entered).
fn collect_keys(table: &toml::de::DeTable, prefix: &str, out: &mut BTreeSet<String>) {
    for (key, value) in table.iter() {
        let path = join(prefix, key.get_ref());
        if let toml::de::DeValue::Table(t) = value.get_ref() {
            collect_keys(t, &path, out);
        }
        out.insert(path);
    }
}

/// Byte offset of a dotted field (`camera.keys[2].fov_deg`) in the document.
fn span_of(doc: &toml::de::DeTable, field: &str) -> Option<usize> {
    let mut table = doc;
    let mut found = None;
    let mut parts = field.split('.').peekable();
    while let Some(part) = parts.next() {
        let (name, index) = match part.find('[') {
            Some(b) => (
                &part[..b],
                part[b + 1..].trim_end_matches(']').parse::<usize>().ok(),
            ),
            None => (part, None),
        };
        let (key, value) = table.iter().find(|(k, _)| k.get_ref() == name)?;
        found = Some(key.span().start);
        let mut value = value;
        if let Some(i) = index {
            let toml::de::DeValue::Array(a) = value.get_ref() else {
                return found;
            };
            value = a.get(i)?;
            found = Some(value.span().start);
        }
        if parts.peek().is_none() {
            break;
        }
        match value.get_ref() {
            toml::de::DeValue::Table(t) => table = t,
            _ => return found,
        }
    }
    found
}
