//! `[photons]` job fields for dynamic mode (docs/render-spec.md Part A, defaults table): the photon
//! budget loop's start, threshold and cap, the temporal window cap, the lighting-mesh element
//! size and the batch size.
//!
//! A job's `[photons]` table deserialises into [`PhotonSettings`]; every field has the spec's
//! default. `PhotonSettings::validate` names the offending field (`photons.<name>`).

use serde::{Deserialize, Serialize};

/// Most photon batches one frame may need at its largest budget.
const MAX_BATCHES_PER_FRAME: u64 = 16_384;

/// `[photons]`: the photon-budget loop's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhotonSettings {
    /// N0, photons per frame of the initial pass and of the first noise test (spec 10,000).
    pub initial_per_frame: u64,
    /// d_thr in percent: a segment passes when d_AQM < d_thr (strict).
    pub d_thr_pct: f64,
    /// How many times N_frame may double for a segment (N_max = N0·2^max_doublings).
    pub max_doublings: u32,
    /// Longest temporal window and longest segment, frames (spec L_max 45).
    pub max_window_frames: u32,
    /// Target lighting-mesh element edge length, scene units; `None`: derived from the scene
    /// size (the mesh's target element count).
    pub element_size: Option<f64>,
    /// Temporal photon collection on (off: each frame uses only its own photons).
    pub temporal: bool,
    /// Photons per batch task B.
    batch_size: u64,
}

impl Default for PhotonSettings {
    fn default() -> Self {
        PhotonSettings {
            initial_per_frame: 10_000,
            d_thr_pct: 3.0,
            max_doublings: 7,
            max_window_frames: 45,
            element_size: None,
            temporal: true,
            batch_size: 1_000,
        }
    }
}

/// A `[photons]` field is out of range; `field` is the dotted path (`photons.d_thr_pct`).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("field `{field}`: {message}")]
pub(crate) struct PhotonSettingsError {
    pub(crate) field: String,
    pub(crate) message: String,
}

fn err(field: &str, message: String) -> PhotonSettingsError {
    PhotonSettingsError {
        field: format!("photons.{field}"),
        message,
    }
}

impl PhotonSettings {
    /// Checks every field's range.
    pub(crate) fn validate(&self) -> Result<(), PhotonSettingsError> {
        if self.initial_per_frame == 0 || self.initial_per_frame > 1 << 32 {
            return Err(err(
                "initial_per_frame",
                format!("expected 1..=2^32 photons, got {}", self.initial_per_frame),
            ));
        }
        if !(self.d_thr_pct.is_finite() && self.d_thr_pct > 0.0 && self.d_thr_pct <= 100.0) {
            return Err(err(
                "d_thr_pct",
                format!("expected a percentage in (0, 100], got {}", self.d_thr_pct),
            ));
        }
        if self.max_doublings > 20 {
            return Err(err(
                "max_doublings",
                format!("expected 0..=20, got {}", self.max_doublings),
            ));
        }
        if !(1..=1000).contains(&self.max_window_frames) {
            return Err(err(
                "max_window_frames",
                format!("expected 1..=1000 frames, got {}", self.max_window_frames),
            ));
        }
        if let Some(size) = self.element_size
            && !(size.is_finite() && size > 0.0)
        {
            return Err(err(
                "element_size",
                format!("expected a positive length, got {size}"),
            ));
        }
        if self.batch_size == 0 || self.batch_size > u32::MAX as u64 {
            return Err(err(
                "batch_size",
                format!("expected 1..=2^32-1 photons, got {}", self.batch_size),
            ));
        }
        // Every batch is a cache entry and a key in its tracing task's answer: bound how many
        // one frame may need at the largest budget.
        let most = self
            .initial_batches()
            .checked_shl(self.max_doublings)
            .unwrap_or(u64::MAX);
        if most > MAX_BATCHES_PER_FRAME {
            return Err(err(
                "batch_size",
                format!(
                    "{} photons per batch make up to {most} batches per frame \
                     (initial_per_frame / batch_size × 2^max_doublings), more than \
                     {MAX_BATCHES_PER_FRAME}: raise batch_size or lower initial_per_frame or \
                     max_doublings",
                    self.batch_size
                ),
            ));
        }
        Ok(())
    }

    /// Photons per batch actually used: B, or N0/2 (at least 1) when N0 < 2B, so that the
    /// even and odd halves always hold at least one batch each.
    pub fn effective_batch(&self) -> u64 {
        self.batch_size.min(self.initial_per_frame / 2).max(1)
    }

    /// N0 rounded up to a multiple of 2·[`Self::effective_batch`] (even and odd halves of equal
    /// size), in batches.
    pub fn initial_batches(&self) -> u64 {
        let b = self.effective_batch();
        let n = self.initial_per_frame.div_ceil(b);
        n + n % 2
    }

    /// d_thr as a fraction.
    pub fn d_thr(&self) -> f64 {
        self.d_thr_pct / 100.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_of_more_batches_per_frame_than_the_bound_is_refused() {
        // The hostile case: a million photons in batches of one.
        let s = PhotonSettings {
            initial_per_frame: 1_000_000,
            batch_size: 1,
            ..PhotonSettings::default()
        };
        let e = s.validate().unwrap_err();
        assert_eq!(e.field, "photons.batch_size");
        assert!(e.message.contains("batches per frame"), "{e}");
        // The same photons in larger batches are fine.
        let ok = PhotonSettings {
            batch_size: 10_000,
            ..s
        };
        ok.validate().unwrap();
    }

    #[test]
    fn defaults_match_the_spec_table() {
        let s: PhotonSettings = toml::from_str("").unwrap();
        assert_eq!(s, PhotonSettings::default());
        assert_eq!(s.initial_per_frame, 10_000);
        assert_eq!(s.batch_size, 1_000);
        assert_eq!(s.initial_per_frame << s.max_doublings, 1_280_000);
        assert_eq!(s.initial_batches(), 10);
        assert!((s.d_thr() - 0.03).abs() < 1e-12);
        assert!(s.validate().is_ok());
    }

    #[test]
    fn fields_parse_and_unknown_fields_are_refused() {
        let s: PhotonSettings =
            toml::from_str("initial_per_frame = 20000\ntemporal = false\nelement_size = 0.1\n")
                .unwrap();
        assert_eq!(s.initial_per_frame, 20_000);
        assert!(!s.temporal);
        assert_eq!(s.element_size, Some(0.1));
        assert!(toml::from_str::<PhotonSettings>("n_photons = 3\n").is_err());
    }

    #[test]
    fn validation_names_the_field() {
        let cases: [(PhotonSettings, &str); 5] = [
            (
                PhotonSettings {
                    initial_per_frame: 0,
                    ..Default::default()
                },
                "photons.initial_per_frame",
            ),
            (
                PhotonSettings {
                    d_thr_pct: f64::NAN,
                    ..Default::default()
                },
                "photons.d_thr_pct",
            ),
            (
                PhotonSettings {
                    max_doublings: 99,
                    ..Default::default()
                },
                "photons.max_doublings",
            ),
            (
                PhotonSettings {
                    element_size: Some(-1.0),
                    ..Default::default()
                },
                "photons.element_size",
            ),
            (
                PhotonSettings {
                    batch_size: 0,
                    ..Default::default()
                },
                "photons.batch_size",
            ),
        ];
        for (s, field) in cases {
            let e = s.validate().unwrap_err();
            assert_eq!(e.field, field);
            assert!(e.to_string().contains(field), "{e}");
        }
    }

    #[test]
    fn one_photon_per_frame_rounds_up_to_two_batches_of_one() {
        let s = PhotonSettings {
            initial_per_frame: 1,
            ..Default::default()
        };
        assert!(s.validate().is_ok());
        assert_eq!(s.effective_batch(), 1);
        assert_eq!(s.initial_batches(), 2);
        let s = PhotonSettings {
            initial_per_frame: 2500,
            ..Default::default()
        };
        assert_eq!(s.effective_batch(), 1000);
        assert_eq!(s.initial_batches(), 4);
    }
}
