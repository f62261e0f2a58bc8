//! Parameters of the Animation Quality Metric, with the defaults of `aqm-spec.md` §3.16.
//!
//! One struct, serialisable, so a job's `[quality.aqm]` table and the AQM task message carry
//! it unchanged. The metric itself is in `glimpse_worker::aqm`; this file only holds the knobs
//! and the small conversions (pixels per degree) that coordinator and worker both need.

use serde::{Deserialize, Serialize};

/// How the threshold elevation (visual masking) is computed (docs/aqm-spec.md §3.11).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Masking {
    /// One masking map per channel (31), phase-uncertainty filtered: Daly's VDP.
    #[default]
    PerChannel,
    /// One masking map per radial band, shared by its six orientations: the seed's cost cut.
    RadialOnly,
    /// No masking: threshold elevation ≡ 1 (tests the CSF path; cheapest).
    None,
}

impl Masking {
    pub fn name(self) -> &'static str {
        match self {
            Masking::PerChannel => "per-channel",
            Masking::RadialOnly => "radial-only",
            Masking::None => "none",
        }
    }
}

/// Retinal-velocity model: how much of the image motion the eye follows (docs/aqm-spec.md §4.4).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EyeModel {
    /// The eye follows everything: retinal velocity 0 (→ drift floor). Static-image VDP.
    Tracked,
    /// The eye does not move: retinal velocity = image velocity.
    Fixed,
    /// Daly 1998 smooth pursuit: gain 0.82, drift floor 0.15 deg/s, 80 deg/s cap.
    #[default]
    DalyPursuit,
}

/// Radiance → displayed luminance (docs/aqm-spec.md §3.3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DisplayModel {
    /// `L = L_black + (L_peak − L_black)·clamp(Y·e, 0, 1) + L_ambient` (a CRT/LCD).
    #[default]
    Clipped,
    /// Inputs already are luminance in cd/m² (times the exposure, 1 when `Auto`): the display
    /// model is bypassed, as in the spec's §6.7 test configuration. +∞ maps to the largest
    /// finite input value.
    Absolute,
}

/// Image borders (docs/aqm-spec.md §3.6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Boundary {
    /// Symmetric extension by `max(16, round(0.0625·max(H, W)))` px (or `pad_px` if set).
    #[default]
    Mirror,
    /// No padding: the image is treated as one period (synthetic periodic test patterns).
    Periodic,
}

/// Largest explicit mirror padding: the automatic one is at most 1,024 px (a 16,384 px image).
const MAX_PAD_PX: u32 = 4096;
/// Largest `downscale` target: the largest image side.
const MAX_DOWNSCALE_PX: u32 = 16_384;
/// Largest CSF lookup table.
const MAX_CSF_LUT_LEVELS: u32 = 1 << 16;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AqmParams {
    /// Pixels per visual degree of the display as seen by the viewer. `None`: computed from
    /// `screen_width_m`, `viewing_distance_m` and the image width (centre-pixel ppd, §4.5).
    pub ppd: Option<f64>,
    /// Physical width of the displayed image, metres (24" 16:9 by default).
    pub screen_width_m: f64,
    /// Viewer distance to the screen, metres.
    pub viewing_distance_m: f64,
    /// Display white, cd/m².
    pub peak_luminance: f64,
    /// Display black, cd/m² (kept ≥ 1e-3 so the nonlinearity never sees 0/0).
    pub black_luminance: f64,
    /// Reflected ambient light added to every pixel, cd/m².
    pub ambient_luminance: f64,
    pub display: DisplayModel,
    /// Exposure `e` shared by both images; `None` = Auto: the job rule
    /// ([`crate::display::auto_exposure`]) on the union of both images. A job's AQM calls
    /// always pass the job's exposure.
    pub exposure: Option<f64>,
    /// The tone curve of the `Clipped` display (the job's, so the AQM sees the delivered
    /// frame: `L = L_black + (L_peak − L_black)·Y(curve(e·RGB)) + L_ambient`).
    pub tone_curve: crate::display::ToneCurve,
    pub eye_model: EyeModel,
    /// Downscale the longer side to this many pixels before the metric (0: off), with
    /// ppd' = ppd·s (the seed's 256×256 trick, §3.4).
    pub downscale: u32,
    pub masking: Masking,
    /// Low-pass the threshold-elevation maps (Daly's phase uncertainty, §3.11).
    pub phase_uncertainty: bool,
    pub boundary: Boundary,
    /// Mirror padding in pixels; `None`: `max(16, round(0.0625·max(H, W)))`.
    pub pad_px: Option<u32>,
    /// Psychometric slope β.
    pub beta: f64,
    /// Masking slope s per radial band k = 1…5 and the baseband.
    pub masking_slope: [f64; 6],
    /// Nominal frequency ρ_k (cy/px) at which the CSF is evaluated per band (§3.10).
    pub band_rho: [f64; 6],
    /// CSF constants c0, c1, c2 of the spatiovelocity CSF.
    pub csf_c: [f64; 3],
    /// 0: exact CSF; n > 0: a lookup table of n levels in log10 v per band.
    pub csf_lut_levels: u32,
    /// Smooth-pursuit gain of the `DalyPursuit` eye.
    pub pursuit_gain: f64,
    /// Minimum retinal velocity (eye drift), deg/s.
    pub drift_velocity: f64,
    /// Maximum pursuit velocity, deg/s.
    pub max_pursuit_velocity: f64,
    /// Non-finite input pixels are an error instead of being sanitised and counted.
    pub strict: bool,
}

impl Default for AqmParams {
    fn default() -> Self {
        AqmParams {
            ppd: None,
            screen_width_m: 0.5313,
            viewing_distance_m: 0.6,
            peak_luminance: 100.0,
            black_luminance: 1.0,
            ambient_luminance: 0.0,
            display: DisplayModel::Clipped,
            exposure: None,
            tone_curve: crate::display::ToneCurve::Filmic,
            eye_model: EyeModel::DalyPursuit,
            downscale: 0,
            masking: Masking::PerChannel,
            phase_uncertainty: true,
            boundary: Boundary::Mirror,
            pad_px: None,
            beta: 3.5,
            masking_slope: [1.0, 1.0, 1.0, 0.8, 0.8, 0.7],
            band_rho: [
                0.5,
                1.0 / 3.0,
                1.0 / 6.0,
                1.0 / 12.0,
                1.0 / 24.0,
                1.0 / 48.0,
            ],
            csf_c: [1.14, 0.67, 1.7],
            csf_lut_levels: 0,
            pursuit_gain: 0.82,
            drift_velocity: 0.15,
            max_pursuit_velocity: 80.0,
            strict: false,
        }
    }
}

impl AqmParams {
    /// The ppd of an image `width_px` wide: `ppd` if given, else the centre-pixel ppd of the
    /// screen geometry.
    pub fn resolve_ppd(&self, width_px: usize) -> f64 {
        match self.ppd {
            Some(p) => p,
            None => ppd_centre(
                width_px as f64,
                self.screen_width_m,
                self.viewing_distance_m,
            ),
        }
    }

    /// Checks every value for range; the error names the field.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        fn pos(name: &'static str, v: f64) -> Result<(), (&'static str, String)> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err((name, format!("must be finite and > 0, got {v}")))
            }
        }
        if let Some(p) = self.ppd {
            pos("ppd", p)?;
        }
        pos("screen_width_m", self.screen_width_m)?;
        pos("viewing_distance_m", self.viewing_distance_m)?;
        pos("peak_luminance", self.peak_luminance)?;
        if !(self.black_luminance.is_finite()
            && self.black_luminance >= 0.0
            && self.black_luminance < self.peak_luminance)
        {
            return Err((
                "black_luminance",
                format!(
                    "must be in [0, peak_luminance), got {}",
                    self.black_luminance
                ),
            ));
        }
        if !(self.ambient_luminance.is_finite() && self.ambient_luminance >= 0.0) {
            return Err((
                "ambient_luminance",
                format!("must be finite and ≥ 0, got {}", self.ambient_luminance),
            ));
        }
        if let Some(e) = self.exposure {
            pos("exposure", e)?;
        }
        pos("beta", self.beta)?;
        for &s in &self.masking_slope {
            pos("masking_slope", s)?;
        }
        for &r in &self.band_rho {
            pos("band_rho", r)?;
        }
        for &c in &self.csf_c {
            pos("csf_c", c)?;
        }
        if !(self.pursuit_gain.is_finite() && (0.0..=1.0).contains(&self.pursuit_gain)) {
            return Err((
                "pursuit_gain",
                format!("must be in [0, 1], got {}", self.pursuit_gain),
            ));
        }
        pos("drift_velocity", self.drift_velocity)?;
        pos("max_pursuit_velocity", self.max_pursuit_velocity)?;
        if self.csf_lut_levels == 1 || self.csf_lut_levels > MAX_CSF_LUT_LEVELS {
            return Err((
                "csf_lut_levels",
                format!(
                    "must be 0 (exact) or in 2..={MAX_CSF_LUT_LEVELS}, got {}",
                    self.csf_lut_levels
                ),
            ));
        }
        if let Some(p) = self.pad_px
            && p > MAX_PAD_PX
        {
            return Err((
                "pad_px",
                format!("must be at most {MAX_PAD_PX} pixels, got {p}"),
            ));
        }
        if self.downscale > MAX_DOWNSCALE_PX {
            return Err((
                "downscale",
                format!(
                    "must be 0 (off) or a size of at most {MAX_DOWNSCALE_PX} pixels, got {}",
                    self.downscale
                ),
            ));
        }
        Ok(())
    }

    /// One line naming every parameter that changes the result (report it with every AQM
    /// figure, docs/aqm-spec.md §7.5).
    pub fn describe(&self, ppd: f64) -> String {
        format!(
            "AQM ppd={ppd:.3} display={:?} tone={} Lpeak={} Lblack={} Lamb={} exposure={} eye={:?} \
             downscale={} masking={} phase_uncertainty={} boundary={:?} beta={} slopes={:?} \
             band_rho={:?} csf_c={:?} lut={}",
            self.display,
            self.tone_curve.name(),
            self.peak_luminance,
            self.black_luminance,
            self.ambient_luminance,
            self.exposure
                .map_or_else(|| "auto".to_string(), |e| e.to_string()),
            self.eye_model,
            self.downscale,
            self.masking.name(),
            self.phase_uncertainty,
            self.boundary,
            self.beta,
            self.masking_slope,
            self.band_rho,
            self.csf_c,
            self.csf_lut_levels
        )
    }
}

/// Centre-pixel pixels per degree (exact), the default (docs/aqm-spec.md §4.5, as cvvdp reports it).
pub fn ppd_centre(width_px: f64, width_m: f64, distance_m: f64) -> f64 {
    let pitch = width_m / width_px;
    1.0 / (2.0 * (pitch / (2.0 * distance_m)).atan()).to_degrees()
}

/// Small-angle pixels per degree (FLIP's formula).
#[cfg(test)]
fn ppd_small_angle(width_px: f64, width_m: f64, distance_m: f64) -> f64 {
    distance_m * width_px / width_m * std::f64::consts::PI / 180.0
}

/// Average pixels per degree over the screen width (docs/render-spec.md B2, HDR-VDP-2 style).
#[cfg(test)]
fn ppd_average(width_px: f64, width_m: f64, distance_m: f64) -> f64 {
    width_px / (2.0 * (width_m / (2.0 * distance_m)).atan()).to_degrees()
}

/// Screen width in metres of a display with diagonal `inches` and aspect `w_px / h_px`.
#[cfg(test)]
fn width_from_diagonal(inches: f64, aspect: f64) -> f64 {
    0.0254 * inches * aspect / (1.0 + aspect * aspect).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn ppd_examples_of_the_spec() {
        assert!(rel(ppd_centre(1024.0, 0.32, 0.5), 27.925) < 2e-5);
        assert!(rel(ppd_average(1024.0, 0.32, 0.5), 28.854) < 2e-5);
        assert!(rel(ppd_centre(1920.0, 0.5313, 0.6), 37.8434) < 1e-5);
        assert!(rel(ppd_average(1920.0, 0.5313, 0.6), 40.199) < 2e-5);
        assert!(rel(ppd_centre(3840.0, 0.6641, 0.7472), 75.407) < 2e-5);
        assert!(rel(ppd_small_angle(3840.0, 0.7, 0.7), 67.02) < 1e-4);
        assert!(rel(width_from_diagonal(24.0, 16.0 / 9.0), 0.5313) < 1e-3);
    }

    #[test]
    fn defaults_round_trip_through_toml_and_json() {
        let p = AqmParams::default();
        p.validate().unwrap();
        let t = toml::to_string(&p).unwrap();
        let back: AqmParams = toml::from_str(&t).unwrap();
        assert_eq!(back, p);
        let j = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<AqmParams>(&j).unwrap(), p);
        // A partial table keeps the other defaults.
        let q: AqmParams = toml::from_str("masking = \"radial-only\"\ndownscale = 256").unwrap();
        assert_eq!(q.masking, Masking::RadialOnly);
        assert_eq!(q.downscale, 256);
        assert_eq!(q.beta, 3.5);
        assert!(toml::from_str::<AqmParams>("bogus = 1").is_err());
    }

    #[test]
    fn validation_names_the_field() {
        let p = AqmParams {
            beta: -1.0,
            ..AqmParams::default()
        };
        assert_eq!(p.validate().unwrap_err().0, "beta");
        let p = AqmParams {
            black_luminance: 200.0,
            ..AqmParams::default()
        };
        assert_eq!(p.validate().unwrap_err().0, "black_luminance");
    }
}
