//! Viewing geometry: pixels per visual degree of a display (docs/aqm-spec.md §4.5). The formulas live in
//! `glimpse_common::aqm_params` (the coordinator needs them too); the AQM uses the
//! centre-pixel value by default.

/// The ppd after downscaling by `s` (the image keeps its visual angle: ppd' = ppd·s).
pub(super) fn downscaled_ppd(ppd: f64, s: f64) -> f64 {
    ppd * s
}
