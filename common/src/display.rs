//! The display transform: how a frame's linear radiance becomes what its viewer sees — one
//! exposure for the whole job, a tone curve, and the display's luminance range.
//!
//! Everything that shows a frame or judges one goes through [`DisplayTransform::encode`]: the
//! PNG previews ([`DisplayTransform::encode_srgb8`]) and the AQM's display stage
//! (`glimpse_worker::aqm::display`), so the perceptual metric sees the frames as they are
//! delivered (docs/display.md). The job's `auto` exposure is computed once, by
//! [`auto_exposure`], from a probe render of the first frame's view that leaves out
//! background and emitters; every frame and every AQM call of the job reuses it.

use serde::{Deserialize, Serialize};

/// Rec. 709 / sRGB luminance weights of linear RGB (the photon tracer's f64 arithmetic) …
pub const LUMA_F64: [f64; 3] = [0.2126, 0.7152, 0.0722];
/// … and as everything else uses them.
const LUMA: [f32; 3] = [LUMA_F64[0] as f32, LUMA_F64[1] as f32, LUMA_F64[2] as f32];

/// Rec. 709 luminance of linear RGB.
#[inline(always)]
pub fn luminance(rgb: [f32; 3]) -> f32 {
    LUMA[0] * rgb[0] + LUMA[1] * rgb[1] + LUMA[2] * rgb[2]
}

/// The curve from exposed linear radiance to display-relative linear light.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ToneCurve {
    /// Narkowicz's fit of the ACES RRT+ODT, per channel: [0, ∞) → [0, 1), highlights roll off.
    #[default]
    Filmic,
    /// Per channel `clamp(x, 0, 1)`: a display that clips at white.
    Clip,
    /// No curve and no clip: an HDR-linear delivery (the EXR itself). The AQM models an
    /// unclipped display (values capped at `LINEAR_CAP` so its FFTs stay finite); the 8-bit
    /// preview clips at white.
    Linear,
}

impl ToneCurve {
    pub fn name(self) -> &'static str {
        match self {
            ToneCurve::Filmic => "filmic",
            ToneCurve::Clip => "clip",
            ToneCurve::Linear => "linear",
        }
    }

    /// The curve at one exposed, sanitised (≥ 0, or +∞) channel value.
    #[inline(always)]
    fn apply(self, x: f32) -> f32 {
        match self {
            ToneCurve::Filmic => filmic(x),
            ToneCurve::Clip => x.min(1.0),
            ToneCurve::Linear => x.min(LINEAR_CAP),
        }
    }
}

/// The largest display-relative value [`ToneCurve::Linear`] passes on (+∞ becomes this).
const LINEAR_CAP: f32 = 1e6;

/// The filmic curve (Narkowicz 2015, "ACES filmic tone mapping curve") on an exposed value
/// x ≥ 0; maps [0, ∞] to [0, 1]. Branch-free apart from +∞, so loops over it vectorise.
#[inline(always)]
fn filmic(x: f32) -> f32 {
    if x == f32::INFINITY {
        return 1.0;
    }
    ((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0.0, 1.0)
}

/// The sRGB opto-electronic transfer function (IEC 61966-2-1), [0, 1] → [0, 1].
pub fn srgb_oetf(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// The sRGB electro-optical transfer function (decoding), [0, 1] → [0, 1].
pub fn srgb_eotf(v: f32) -> f32 {
    if v <= 0.040_45 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// `[display]` `exposure`: `"auto"` or a fixed multiplier on radiance.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum ExposureSpec {
    /// [`auto_exposure`] of the job's probe render, once per job.
    #[default]
    Auto,
    /// This multiplier (radiance × exposure = display-relative input of the tone curve).
    Fixed(f64),
}

impl Serialize for ExposureSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ExposureSpec::Auto => s.serialize_str("auto"),
            ExposureSpec::Fixed(e) => s.serialize_f64(*e),
        }
    }
}

impl<'de> Deserialize<'de> for ExposureSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = ExposureSpec;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"auto\" or a positive number")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ExposureSpec, E> {
                if v == "auto" {
                    Ok(ExposureSpec::Auto)
                } else {
                    Err(E::custom(format!(
                        "expected \"auto\" or a positive number, got \"{v}\""
                    )))
                }
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<ExposureSpec, E> {
                Ok(ExposureSpec::Fixed(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<ExposureSpec, E> {
                Ok(ExposureSpec::Fixed(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<ExposureSpec, E> {
                Ok(ExposureSpec::Fixed(v as f64))
            }
        }
        d.deserialize_any(V)
    }
}

/// One exposure and tone curve: radiance → display-relative linear light (1 = display white).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisplayTransform {
    pub exposure: f64,
    pub tone_curve: ToneCurve,
}

impl DisplayTransform {
    /// Display-relative linear light of one pixel: each channel sanitised (NaN and negative
    /// → 0, +∞ kept), times the exposure, through the tone curve. The one definition of what
    /// the viewer is shown: previews, videos and the AQM all call it.
    #[inline(always)]
    pub fn encode(&self, rgb: [f32; 3]) -> [f32; 3] {
        let e = self.exposure as f32;
        rgb.map(|c| self.tone_curve.apply(c.max(0.0) * e))
    }

    /// The frame as delivered in 8 bits: [`Self::encode`], clipped at white, sRGB-encoded,
    /// rounded; row-major RGB triplets.
    pub fn encode_srgb8(&self, radiance: &[[f32; 3]]) -> Vec<u8> {
        let mut out = Vec::with_capacity(radiance.len() * 3);
        for p in radiance {
            for v in self.encode(*p) {
                out.push((srgb_oetf(v.min(1.0)) * 255.0 + 0.5).clamp(0.0, 255.0) as u8);
            }
        }
        out
    }
}

/// Linear value the `auto` exposure maps the log-average luminance of the lit surfaces to
/// ("middle grey", the key value of Reinhard et al. 2002).
pub const AUTO_KEY: f64 = 0.18;
/// Share of the candidate pixels trimmed at each end before the log-average (fireflies at the
/// top, unlit corners at the bottom).
const AUTO_TRIM: f64 = 0.01;

/// An `auto` exposure and what went into it.
#[derive(Clone, Debug, PartialEq)]
pub struct AutoExposure {
    pub exposure: f64,
    /// Pixels the log-average was taken over (after trimming).
    pub pixels_used: usize,
    /// Set when the rule had to fall back (no lit surface, a black or non-finite frame).
    pub warning: Option<String>,
}

/// A job's display transform and, for an `auto` exposure, how it was found.
#[derive(Clone, Debug, PartialEq)]
pub struct JobDisplay {
    pub transform: DisplayTransform,
    /// `None` when `[display]` fixes the exposure.
    pub auto: Option<AutoExposure>,
}

/// Renders a job's `auto` exposure probe (docs/display.md). The coordinator resolves each
/// job's display once, at submission, but has no renderer of its own: whoever starts it
/// hands it one (the `glimpse` binary hands it the workers' renderer). Without one the
/// workers resolve the display themselves, by the same deterministic rule.
pub trait ExposureProbe: Send + Sync + std::fmt::Debug {
    /// The display transform of `spec` seen through frame 0 of `scene` (a dynamic job's
    /// scene posed by `animation`).
    fn display_for_scene(
        &self,
        spec: &crate::job::JobSpec,
        scene: &crate::scene::Scene,
        animation: Option<&crate::animation::SceneAnimation>,
    ) -> crate::Result<JobDisplay>;
}

/// The `auto` rule: `AUTO_KEY / L̄`, with `L̄` the log-average (geometric mean) of the
/// luminance of the candidate pixels — finite, positive, and `surface` where given (the
/// probe marks background and emitters false) — after trimming `AUTO_TRIM` of them at each
/// end. Falls back, with a warning, to every finite positive pixel when no surface pixel is
/// lit, and to 1 when there is none. Deterministic: a sort and a sum in ascending order.
pub fn auto_exposure(radiance: &[[f32; 3]], surface: Option<&[bool]>) -> AutoExposure {
    let mut warnings = Vec::new();
    let non_finite = radiance
        .iter()
        .filter(|p| p.iter().any(|c| !c.is_finite()))
        .count();
    if non_finite > 0 {
        warnings.push(format!("{non_finite} non-finite pixels ignored"));
    }
    let lit = |p: &[f32; 3]| p.iter().all(|c| c.is_finite()).then(|| luminance(*p));
    let mut lums: Vec<f32> = radiance
        .iter()
        .enumerate()
        .filter(|(i, _)| surface.is_none_or(|s| s.get(*i).copied().unwrap_or(false)))
        .filter_map(|(_, p)| lit(p))
        .filter(|&y| y > 0.0)
        .collect();
    if lums.is_empty() && surface.is_some() {
        warnings.push("no lit surface pixel (only background or emitters in view)".into());
        lums = radiance.iter().filter_map(lit).collect();
    }
    auto_exposure_of_luminance(lums, warnings)
}

/// The `auto` rule on luminance values already chosen as candidates (values that are not
/// finite and positive are skipped); `warnings` so far are carried into the result.
pub fn auto_exposure_of_luminance(mut lums: Vec<f32>, mut warnings: Vec<String>) -> AutoExposure {
    lums.retain(|y| y.is_finite() && *y > 0.0);
    let finish = |exposure: f64, used: usize, mut warnings: Vec<String>| {
        let exposure = if exposure.is_finite() && exposure > 0.0 {
            exposure
        } else {
            warnings.push(format!("exposure {exposure} is not usable; using 1"));
            1.0
        };
        AutoExposure {
            exposure,
            pixels_used: used,
            warning: (!warnings.is_empty()).then(|| warnings.join("; ")),
        }
    };
    if lums.is_empty() {
        warnings.push("the frame is black; exposure 1".into());
        return finish(1.0, 0, warnings);
    }
    // Sorted, so the trim and the sum in a fixed order do not depend on how `lums` was built.
    lums.sort_unstable_by(f32::total_cmp);
    let n = lums.len();
    let lo = ((n - 1) as f64 * AUTO_TRIM).floor() as usize;
    let hi = ((n - 1) as f64 * (1.0 - AUTO_TRIM)).ceil() as usize;
    let kept = &lums[lo..=hi];
    let log_sum: f64 = kept.iter().map(|&y| (y as f64).ln()).sum();
    let log_avg = (log_sum / kept.len() as f64).exp();
    finish(AUTO_KEY / log_avg, kept.len(), warnings)
}

/// Longer side, in pixels, of the probe render that the `auto` exposure is computed from:
/// fixed, so the exposure does not depend on the job's size or on a bench's scale.
const PROBE_LONG_SIDE: u32 = 256;
/// Samples per pixel of the probe render.
pub const PROBE_SPP: u32 = 4;
/// Seed of the probe render: fixed, so jobs that differ only in their seed share an exposure.
pub const PROBE_SEED: u64 = 0x6578_706f_7375_7265;

/// The probe's size for a job `width × height`: the same aspect, longer side
/// `PROBE_LONG_SIDE` whatever the job's own size, so a job and its scaled-down bench
/// configurations share one exposure.
pub fn probe_size(width: u32, height: u32) -> (u32, u32) {
    let (w, h) = (width.max(1) as f64, height.max(1) as f64);
    let s = PROBE_LONG_SIDE as f64 / w.max(h);
    (
        ((w * s).round() as u32).max(1),
        ((h * s).round() as u32).max(1),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filmic_is_monotone_and_bounded() {
        let mut last = -1.0;
        for i in 0..2000 {
            let x = i as f32 * 0.01;
            let y = filmic(x);
            assert!((0.0..=1.0).contains(&y) && y >= last, "x {x} y {y}");
            last = y;
        }
        assert_eq!(filmic(f32::INFINITY), 1.0);
        assert_eq!(filmic(0.0), 0.0);
    }

    #[test]
    fn srgb_round_trips() {
        for i in 0..=255 {
            let v = i as f32 / 255.0;
            assert!((srgb_oetf(srgb_eotf(v)) - v).abs() < 1e-5);
        }
    }

    #[test]
    fn encode_sanitises() {
        let t = DisplayTransform {
            exposure: 2.0,
            tone_curve: ToneCurve::Clip,
        };
        assert_eq!(t.encode([f32::NAN, -1.0, f32::INFINITY]), [0.0, 0.0, 1.0]);
        assert_eq!(t.encode([0.25, 0.5, 1.0]), [0.5, 1.0, 1.0]);
        let lin = DisplayTransform {
            exposure: 1.0,
            tone_curve: ToneCurve::Linear,
        };
        assert_eq!(lin.encode([f32::INFINITY; 3]), [LINEAR_CAP; 3]);
    }

    #[test]
    fn auto_maps_the_log_average_to_the_key() {
        // Half the surface at 0.5, half at 2: geometric mean 1.
        let mut px = vec![[0.5f32; 3]; 500];
        px.extend(vec![[2.0f32; 3]; 500]);
        let a = auto_exposure(&px, None);
        assert!((a.exposure - AUTO_KEY).abs() < 1e-6, "{a:?}");
        assert!(a.warning.is_none());
    }

    #[test]
    fn auto_ignores_what_the_probe_marks_and_survives_extremes() {
        // An emitter 10⁶ times brighter over a third of the frame, marked not surface.
        let mut px = vec![[1.0f32; 3]; 300];
        px.extend(vec![[1e6f32; 3]; 150]);
        let surface: Vec<bool> = (0..450).map(|i| i < 300).collect();
        let a = auto_exposure(&px, Some(&surface));
        assert!((a.exposure - AUTO_KEY).abs() < 1e-6, "{a:?}");
        // Only an emitter: finite, with a warning.
        let e = auto_exposure(&[[1e6; 3]; 16], Some(&[false; 16]));
        assert!(e.exposure.is_finite() && e.exposure > 0.0 && e.warning.is_some());
        // Black, NaN, negative: exposure 1 with a warning, never a panic.
        for px in [
            vec![[0.0f32; 3]; 9],
            vec![[f32::NAN; 3]; 9],
            vec![[-1.0f32; 3]; 9],
            vec![],
        ] {
            let a = auto_exposure(&px, None);
            assert_eq!(a.exposure, 1.0);
            assert!(a.warning.is_some());
        }
        // A few fireflies do not move it.
        let mut px = vec![[1.0f32; 3]; 1000];
        px[3] = [1e9; 3];
        px[7] = [f32::INFINITY; 3];
        let a = auto_exposure(&px, None);
        assert!((a.exposure - AUTO_KEY).abs() < 1e-6, "{a:?}");
    }

    #[test]
    fn exposure_spec_parses_auto_and_numbers() {
        #[derive(Deserialize)]
        struct T {
            e: ExposureSpec,
        }
        let t: T = toml::from_str("e = \"auto\"").unwrap();
        assert_eq!(t.e, ExposureSpec::Auto);
        let t: T = toml::from_str("e = 2").unwrap();
        assert_eq!(t.e, ExposureSpec::Fixed(2.0));
        let t: T = toml::from_str("e = 0.5").unwrap();
        assert_eq!(t.e, ExposureSpec::Fixed(0.5));
        assert!(toml::from_str::<T>("e = \"bright\"").is_err());
    }

    #[test]
    fn probe_size_keeps_aspect() {
        assert_eq!(probe_size(640, 360), (256, 144));
        assert_eq!(probe_size(1280, 720), (256, 144));
        assert_eq!(probe_size(100, 50), (256, 128));
        assert_eq!(probe_size(1, 1), (256, 256));
        assert_eq!(probe_size(4000, 1), (256, 1));
    }
}
