//! Environment images: the radiance arriving from infinitely far away in every direction, as an
//! equirectangular (latitude–longitude) map read from a Radiance `.hdr` or OpenEXR `.exr` file,
//! or the built-in procedural [`sky`].
//!
//! The mapping (docs/render-spec.md "Environment light") is Blender's: its Environment Texture
//! node seen through its glTF importer's Y-up → Z-up conversion, so an HDRI looks the same here
//! as in Blender (checked by rendering a banded image in Blender 3.4). Row 0 of the image is
//! the zenith (+Y), the last row the nadir; the centre column is the +X direction, a quarter
//! of the way across is −Z, three quarters +Z (see [`direction_of`]).

use std::path::Path;

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Largest accepted environment image side, texels.
const MAX_SIDE: u32 = 16_384;

/// An equirectangular radiance map, W·sr⁻¹·m⁻² per texel, linear RGB, rows top (zenith) first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvironmentImage {
    pub width: u32,
    pub height: u32,
    pub texels: Vec<[f32; 3]>,
}

impl EnvironmentImage {
    /// Texel `(x, y)` (x wraps around, y is clamped to the poles).
    #[inline]
    pub fn texel(&self, x: i64, y: i64) -> [f32; 3] {
        let (w, h) = (self.width as i64, self.height as i64);
        let x = x.rem_euclid(w);
        let y = y.clamp(0, h - 1);
        self.texels[(y * w + x) as usize]
    }
}

/// The unit direction (environment frame, +Y up) of image coordinates `uv` ∈ [0, 1]², u across
/// the image, v down it. Longitude φ = 2π(u − ½), elevation e = π(½ − v);
/// direction = (cos e cos φ, sin e, cos e sin φ).
#[inline]
pub fn direction_of(uv: Vec2) -> Vec3 {
    let phi = std::f32::consts::TAU * (uv.x - 0.5);
    let elevation = std::f32::consts::PI * (0.5 - uv.y);
    let (sin_e, cos_e) = elevation.sin_cos();
    let (sin_p, cos_p) = phi.sin_cos();
    Vec3::new(cos_e * cos_p, sin_e, cos_e * sin_p)
}

/// The image coordinates of unit direction `d` (inverse of [`direction_of`]); u ∈ [0, 1),
/// v ∈ [0, 1].
#[inline]
pub fn uv_of(d: Vec3) -> Vec2 {
    let phi = d.z.atan2(d.x);
    let u = phi * (0.5 * std::f32::consts::FRAC_1_PI) + 0.5;
    let v = 0.5 - d.y.clamp(-1.0, 1.0).asin() * std::f32::consts::FRAC_1_PI;
    Vec2::new(if u >= 1.0 { 0.0 } else { u }, v)
}

/// Reads an equirectangular environment from a `.hdr` (Radiance RGBE) or `.exr` file. Errors
/// name the file; NaN or negative texels (some EXR filters leave them) count as black, an
/// infinite one is refused.
pub(crate) fn load(path: &Path) -> Result<EnvironmentImage> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    let (width, height, mut texels) = match ext.as_deref() {
        Some("exr") => {
            let image = crate::frame_io::read_exr_rgb(path)?;
            (image.width, image.height, image.pixels)
        }
        Some("hdr") => {
            let reader = image::ImageReader::open(path)
                .map_err(|e| Error::io(path, e))?
                .with_guessed_format()
                .map_err(|e| Error::io(path, e))?;
            let decoded = reader
                .decode()
                .map_err(|e| Error::scene(path, format!("cannot decode the HDR image: {e}")))?
                .into_rgb32f();
            let (w, h) = decoded.dimensions();
            let texels = decoded.pixels().map(|p| p.0).collect();
            (w, h, texels)
        }
        _ => {
            return Err(Error::scene(
                path,
                "unknown environment image format: expected a .hdr or .exr file",
            ));
        }
    };
    if width < 2 || height < 1 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::scene(
            path,
            format!(
                "the environment image is {width}×{height}: each side must be in 1..={MAX_SIDE} \
                 (width at least 2)"
            ),
        ));
    }
    let mut cleaned = 0usize;
    for (i, t) in texels.iter_mut().enumerate() {
        for c in t.iter_mut() {
            if c.is_infinite() && *c > 0.0 {
                return Err(Error::scene(
                    path,
                    format!(
                        "texel ({}, {}) is infinite: an environment must have finite radiance",
                        i % width as usize,
                        i / width as usize
                    ),
                ));
            }
            if c.is_nan() || *c < 0.0 {
                *c = 0.0;
                cleaned += 1;
            }
        }
    }
    if cleaned > 0 {
        tracing::warn!(
            path = %path.display(),
            channels = cleaned,
            "the environment image has NaN or negative values: read as black"
        );
    }
    Ok(EnvironmentImage {
        width,
        height,
        texels,
    })
}

/// Direction of the built-in sky's sun in the environment frame: 35° above the horizon.
pub fn sky_sun_direction() -> Vec3 {
    direction_of(Vec2::new(SKY_SUN_U, 0.5 - SKY_SUN_ELEVATION_DEG / 180.0))
}

const SKY_SUN_U: f32 = 0.375;
const SKY_SUN_ELEVATION_DEG: f32 = 35.0;
/// The sun's angular radius: larger than the real one (0.27°), so that its disc spans several
/// texels of the map and shadows are soft.
const SKY_SUN_RADIUS_DEG: f32 = 2.5;
const SKY_SUN_RADIANCE: [f32; 3] = [2000.0, 1900.0, 1700.0];
const SKY_ZENITH: [f32; 3] = [0.30, 0.48, 0.95];
const SKY_HORIZON: [f32; 3] = [0.85, 0.90, 1.00];
const SKY_GROUND: [f32; 3] = [0.26, 0.23, 0.20];

/// The built-in procedural sky (`[render] environment = "sky"`), generated in code so examples
/// and tests need no third-party image: a blue gradient from horizon to zenith, a uniform
/// grey-brown ground below the horizon, and a sun disc of radius `SKY_SUN_RADIUS_DEG` 35°
/// above the horizon. A white horizontal surface in the open receives about 1.9 W·m⁻² from the
/// sky and 6.5 from the sun. Texels at the sun's rim hold its covered fraction (4×4 samples).
pub fn sky(width: u32, height: u32) -> EnvironmentImage {
    let sun = sky_sun_direction();
    let cos_sun = SKY_SUN_RADIUS_DEG.to_radians().cos();
    let lerp = |a: [f32; 3], b: [f32; 3], t: f32| -> Vec3 { Vec3::from(a).lerp(Vec3::from(b), t) };
    let mut texels = Vec::with_capacity(width as usize * height as usize);
    for y in 0..height {
        for x in 0..width {
            let centre = Vec2::new(
                (x as f32 + 0.5) / width as f32,
                (y as f32 + 0.5) / height as f32,
            );
            let d = direction_of(centre);
            // Softened over about a degree at the horizon (no aliasing edge).
            let above = (d.y / 0.02).clamp(-1.0, 1.0) * 0.5 + 0.5;
            let sky = lerp(SKY_HORIZON, SKY_ZENITH, d.y.max(0.0).powf(0.6));
            let mut l = sky * above + Vec3::from(SKY_GROUND) * (1.0 - above);
            if d.dot(sun) > cos_sun - 0.01 {
                let mut covered = 0u32;
                for j in 0..4 {
                    for i in 0..4 {
                        let uv = Vec2::new(
                            (x as f32 + (i as f32 + 0.5) / 4.0) / width as f32,
                            (y as f32 + (j as f32 + 0.5) / 4.0) / height as f32,
                        );
                        covered += u32::from(direction_of(uv).dot(sun) >= cos_sun);
                    }
                }
                l += Vec3::from(SKY_SUN_RADIANCE) * (covered as f32 / 16.0);
            }
            texels.push(l.to_array());
        }
    }
    EnvironmentImage {
        width,
        height,
        texels,
    }
}

/// The built-in sky's resolution: about 0.35° per texel.
pub(crate) const SKY_SIZE: [u32; 2] = [1024, 512];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_and_image_coordinates_are_inverse() {
        for &(u, v) in &[
            (0.1, 0.2),
            (0.5, 0.5),
            (0.75, 0.9),
            (0.999, 0.01),
            (0.0, 0.5),
        ] {
            let uv = Vec2::new(u, v);
            let d = direction_of(uv);
            assert!((d.length() - 1.0).abs() < 1e-5);
            let back = uv_of(d);
            assert!(
                (back - uv).abs().max_element() < 1e-4,
                "{uv} → {d} → {back}"
            );
        }
        assert!(direction_of(Vec2::new(0.3, 0.0)).y > 0.9999);
        // Blender's layout: the centre is +X, a quarter across −Z (Blender's +Y).
        assert!(direction_of(Vec2::new(0.5, 0.5)).x > 0.9999);
        assert!(direction_of(Vec2::new(0.25, 0.5)).z < -0.9999);
        assert!(direction_of(Vec2::new(0.3, 1.0)).y < -0.9999);
    }

    #[test]
    fn the_sky_has_its_sun_where_it_says_and_a_darker_ground() {
        let sky = sky(256, 128);
        let uv = uv_of(sky_sun_direction());
        let sun = sky.texel((uv.x * 256.0) as i64, (uv.y * 128.0) as i64);
        assert!(sun[0] > 1000.0, "{sun:?}");
        let zenith = sky.texel(0, 0);
        let ground = sky.texel(0, 127);
        assert!(zenith[2] > zenith[0] && ground[0] < zenith[2]);
        // Irradiance on a horizontal surface from the sun: its radiance × solid angle × sin 35°.
        let (mut sun_e, mut sky_e) = (0.0f64, 0.0f64);
        for y in 0..128 {
            for x in 0..256 {
                let uv = Vec2::new((x as f32 + 0.5) / 256.0, (y as f32 + 0.5) / 128.0);
                let d = direction_of(uv);
                let solid = (std::f64::consts::TAU / 256.0)
                    * (std::f64::consts::PI / 128.0)
                    * (d.y.asin().cos() as f64);
                let l = sky.texel(x, y)[1] as f64;
                let e = l * d.y.max(0.0) as f64 * solid;
                if l > 100.0 { sun_e += e } else { sky_e += e }
            }
        }
        assert!((5.0..8.0).contains(&sun_e), "sun irradiance {sun_e}");
        assert!((1.5..2.5).contains(&sky_e), "sky irradiance {sky_e}");
    }
}
