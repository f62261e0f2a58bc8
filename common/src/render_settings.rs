//! Ray-tracer settings: part of every ray-trace task and of every frame's cache key.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderSettings {
    /// Samples per pixel (stratified on a √spp × √spp grid when spp is a square).
    pub spp: u32,
    /// Shadow-ray samples per area light per pixel sample.
    pub light_samples: u32,
    /// Maximum chain of mirror reflections / refractions.
    pub max_specular_depth: u32,
    /// Radiance seen by rays that miss the scene (W·sr⁻¹·m⁻²); it lights nothing.
    pub background: [f32; 3],
    /// A uniform environment of this radiance (W·sr⁻¹·m⁻²) around the scene: seen by rays
    /// that miss (instead of `background`) and lighting every surface, sampled with MIS
    /// against the BSDF. `None`: no environment light.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub environment: Option<[f32; 3]>,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            spp: 4,
            light_samples: 1,
            max_specular_depth: 6,
            background: [0.0; 3],
            environment: None,
        }
    }
}
