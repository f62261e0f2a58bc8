//! Ray-tracer settings: part of every ray-trace task and of every frame's cache key.

use std::path::PathBuf;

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
    /// The light arriving from far away around the scene: seen by rays that miss (instead of
    /// `background`) and lighting every surface, sampled with MIS against the BSDF. `None`: no
    /// environment light.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub environment: Option<Environment>,
    /// Rotation of the environment about the up (+Y) axis, degrees, counter-clockwise seen from
    /// above.
    #[serde(skip_serializing_if = "is_zero")]
    pub environment_rotation_deg: f32,
    /// Factor on the environment's radiance.
    #[serde(skip_serializing_if = "is_one")]
    pub environment_intensity: f32,
}

impl RenderSettings {
    /// Checks the environment fields: `Err((field, message))` names the bad one.
    pub fn validate_environment(&self) -> Result<(), (&'static str, String)> {
        match &self.environment {
            None => return Ok(()),
            Some(Environment::Uniform(rgb)) => {
                if rgb.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                    return Err((
                        "environment",
                        format!("must be finite and non-negative radiance, got {rgb:?}"),
                    ));
                }
            }
            Some(e @ Environment::Image(file)) if !e.is_sky() => {
                let ext = file
                    .extension()
                    .and_then(|e| e.to_str())
                    .map(|e| e.to_ascii_lowercase());
                if !matches!(ext.as_deref(), Some("hdr") | Some("exr")) {
                    return Err((
                        "environment",
                        format!(
                            "`{}`: expected [r, g, b] radiance, a .hdr or .exr file, or \"sky\" \
                             (the built-in sky)",
                            file.display()
                        ),
                    ));
                }
            }
            Some(Environment::Image(_)) => {}
        }
        if !self.environment_rotation_deg.is_finite() {
            return Err((
                "environment_rotation_deg",
                format!("must be finite, got {}", self.environment_rotation_deg),
            ));
        }
        if !(self.environment_intensity.is_finite() && self.environment_intensity >= 0.0) {
            return Err((
                "environment_intensity",
                format!(
                    "must be finite and non-negative, got {}",
                    self.environment_intensity
                ),
            ));
        }
        Ok(())
    }
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

fn is_one(v: &f32) -> bool {
    *v == 1.0
}

/// An environment light (`[render] environment`).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Environment {
    /// The same radiance `[r, g, b]` (W·sr⁻¹·m⁻²) from every direction.
    Uniform([f32; 3]),
    /// An equirectangular image: a `.hdr` or `.exr` file (a job resolves a relative path
    /// against its file's directory), or [`Environment::SKY`], the built-in procedural sky
    /// (`crate::environment::sky`).
    Image(PathBuf),
}

impl Environment {
    /// The name of the built-in procedural sky.
    pub const SKY: &'static str = "sky";

    /// Is this the built-in sky?
    pub fn is_sky(&self) -> bool {
        matches!(self, Environment::Image(p) if p.as_os_str() == Environment::SKY)
    }

    /// Parses what `glimpse render --environment` takes: `R,G,B`, a file or `sky`.
    pub fn from_arg(arg: &str) -> Result<Environment, String> {
        let parts: Vec<&str> = arg.split(',').map(str::trim).collect();
        if parts.len() == 3
            && let Ok(rgb) = parts
                .iter()
                .map(|p| p.parse::<f32>())
                .collect::<Result<Vec<_>, _>>()
        {
            return Ok(Environment::Uniform([rgb[0], rgb[1], rgb[2]]));
        }
        let path = PathBuf::from(arg);
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("hdr") || e.eq_ignore_ascii_case("exr"));
        if arg == Environment::SKY || is_image {
            return Ok(Environment::Image(path));
        }
        Err(format!(
            "`{arg}`: expected a radiance R,G,B (three numbers), a .hdr or .exr file, or `sky`"
        ))
    }
}

impl<'de> Deserialize<'de> for Environment {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = Environment;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(
                    "a uniform radiance [r, g, b], a .hdr or .exr file, or \"sky\" (the built-in sky)",
                )
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Environment, E> {
                Ok(Environment::Image(PathBuf::from(v)))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Environment, A::Error> {
                let mut rgb = [0.0f32; 3];
                for (i, c) in rgb.iter_mut().enumerate() {
                    *c = seq
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                if seq.next_element::<f32>()?.is_some() {
                    return Err(serde::de::Error::invalid_length(4, &self));
                }
                Ok(Environment::Uniform(rgb))
            }
        }
        d.deserialize_any(Visitor)
    }
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            spp: 4,
            light_samples: 1,
            max_specular_depth: 6,
            background: [0.0; 3],
            environment: None,
            environment_rotation_deg: 0.0,
            environment_intensity: 1.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_arguments_are_radiance_files_or_the_sky() {
        assert_eq!(
            Environment::from_arg("1, 0.5,2").unwrap(),
            Environment::Uniform([1.0, 0.5, 2.0])
        );
        assert!(Environment::from_arg("sky").unwrap().is_sky());
        assert_eq!(
            Environment::from_arg("studio.HDR").unwrap(),
            Environment::Image("studio.HDR".into())
        );
        for bad in ["1,1", "1,x,2", "", "studio.png"] {
            let e = Environment::from_arg(bad).unwrap_err();
            assert!(e.contains("R,G,B") && e.contains(bad), "{bad}: {e}");
        }
    }
}
