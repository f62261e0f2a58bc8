//! Environment light: radiance from infinitely far away, uniform or an equirectangular image
//! (`glimpse_common::environment`), seen by rays that miss and lighting every surface.
//!
//! An image is importance-sampled by its luminance (a piecewise-constant 2D distribution over
//! its texels, rows weighted by their solid angle, as pbrt-v3's `InfiniteAreaLight`). Each
//! direct-light sample is drawn from a mixture of that distribution and a cosine lobe about the
//! shading normal (`MAP_SAMPLE_SHARE`), weighted by the mixture's density (the balance
//! heuristic of the two): a small bright sun is found by the map, a broad sky by the cosine
//! lobe. Radiance is read bilinearly; a texel's sampling weight is the mean luminance of that
//! reconstruction over the texel (docs/render-spec.md "Environment light"), so every
//! direction whose radiance is non-zero can be sampled, in proportion to its light on average.

use std::sync::Arc;

use glam::{Vec2, Vec3};
use glimpse_common::environment::{EnvironmentImage, direction_of, uv_of};
use glimpse_common::render_settings::{Environment, RenderSettings};

use super::integrator::sanitize_radiance;
use super::sampling::cosine_hemisphere;

/// Share of an image environment's samples drawn from its luminance distribution; the rest
/// are cosine-weighted about the shading normal.
const MAP_SAMPLE_SHARE: f32 = 0.5;

/// The mean of a bilinear reconstruction over one texel, as weights of the texel and its two
/// neighbours along each axis: over the texel's outer halves the reconstruction leans
/// towards its neighbours by a quarter on average.
const BILINEAR_TEXEL_MEAN: [(i64, f64); 3] = [(-1, 0.125), (0, 0.75), (1, 0.125)];

/// An environment image ready to be looked up and sampled.
pub struct EnvironmentMap {
    width: usize,
    height: usize,
    texels: Vec<Vec3>,
    /// The rows' cumulative probabilities: `height + 1` values from 0 to 1.
    rows: Vec<f32>,
    /// Per row, the columns' cumulative probabilities within it: `width + 1` values each.
    columns: Vec<f32>,
    /// Whether any texel has light (a black image is never sampled).
    samplable: bool,
    /// ∫ L dω over the sphere (texel radiance × texel solid angle), W·m⁻².
    integral: Vec3,
}

impl EnvironmentMap {
    pub fn new(image: &EnvironmentImage) -> EnvironmentMap {
        let (w, h) = (image.width as usize, image.height as usize);
        let texels: Vec<Vec3> = image.texels.iter().map(|t| Vec3::from(*t)).collect();
        let luminance: Vec<f32> = texels.iter().map(|t| luminance(*t)).collect();
        let lum = |x: i64, y: i64| -> f32 {
            let x = x.rem_euclid(w as i64) as usize;
            let y = y.clamp(0, h as i64 - 1) as usize;
            luminance[y * w + x]
        };
        let mut columns = Vec::with_capacity(h * (w + 1));
        let mut row_weights = Vec::with_capacity(h);
        for y in 0..h {
            let elevation = std::f64::consts::PI * (0.5 - (y as f64 + 0.5) / h as f64);
            let solid = elevation.cos();
            let weights: Vec<f64> = (0..w as i64)
                .map(|x| {
                    let mut mean = 0.0f64;
                    for (dy, ky) in BILINEAR_TEXEL_MEAN {
                        for (dx, kx) in BILINEAR_TEXEL_MEAN {
                            mean += kx * ky * lum(x + dx, y as i64 + dy) as f64;
                        }
                    }
                    mean * solid
                })
                .collect();
            let sum: f64 = weights.iter().sum();
            row_weights.push(sum);
            columns.extend(cumulative(&weights, sum));
        }
        let total: f64 = row_weights.iter().sum();
        // A row between elevations e0 > e1 subtends (2π/W)(sin e0 − sin e1) per texel.
        let mut integral = [0.0f64; 3];
        for y in 0..h {
            let e = |y: usize| std::f64::consts::PI * (0.5 - y as f64 / h as f64);
            let solid = std::f64::consts::TAU / w as f64 * (e(y).sin() - e(y + 1).sin());
            for t in &texels[y * w..(y + 1) * w] {
                for (acc, c) in integral.iter_mut().zip(t.to_array()) {
                    *acc += c as f64 * solid;
                }
            }
        }
        EnvironmentMap {
            width: w,
            height: h,
            texels,
            rows: cumulative(&row_weights, total),
            columns,
            samplable: total > 0.0 && total.is_finite(),
            integral: Vec3::from(integral.map(|c| c as f32)),
        }
    }

    /// Radiance arriving from local direction `d` (unit): bilinear between texel centres.
    fn radiance(&self, d: Vec3) -> Vec3 {
        let uv = uv_of(d);
        let x = uv.x * self.width as f32 - 0.5;
        let y = uv.y * self.height as f32 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let t = |x: i64, y: i64| {
            let x = x.rem_euclid(self.width as i64) as usize;
            let y = y.clamp(0, self.height as i64 - 1) as usize;
            self.texels[y * self.width + x]
        };
        let top = t(x0, y0).lerp(t(x0 + 1, y0), fx);
        let bottom = t(x0, y0 + 1).lerp(t(x0 + 1, y0 + 1), fx);
        top.lerp(bottom, fy)
    }

    /// A local direction drawn by the luminance distribution, and its density (sr⁻¹).
    fn sample(&self, u: Vec2) -> Option<(Vec3, f32)> {
        if !self.samplable {
            return None;
        }
        let (y, dv, p_row) = pick(&self.rows, u.y);
        let row = &self.columns[y * (self.width + 1)..(y + 1) * (self.width + 1)];
        let (x, du, p_col) = pick(row, u.x);
        let uv = Vec2::new(
            (x as f32 + du) / self.width as f32,
            (y as f32 + dv) / self.height as f32,
        );
        let d = direction_of(uv);
        let pdf = self.density(p_row * p_col, d);
        (pdf > 0.0).then_some((d, pdf))
    }

    /// Density (sr⁻¹) with which [`EnvironmentMap::sample`] draws local direction `d`.
    fn pdf(&self, d: Vec3) -> f32 {
        if !self.samplable {
            return 0.0;
        }
        let uv = uv_of(d);
        let x = ((uv.x * self.width as f32) as usize).min(self.width - 1);
        let y = ((uv.y * self.height as f32) as usize).min(self.height - 1);
        let row = &self.columns[y * (self.width + 1)..];
        self.density((self.rows[y + 1] - self.rows[y]) * (row[x + 1] - row[x]), d)
    }

    /// Solid-angle density of a texel drawn with probability `p` (uniform within it in image
    /// coordinates), at direction `d`: p·W·H / (2π² cos e).
    fn density(&self, p: f32, d: Vec3) -> f32 {
        let cos_e = (1.0 - d.y * d.y).max(0.0).sqrt();
        if cos_e < 1e-6 {
            return 0.0;
        }
        let jacobian = 2.0 * std::f32::consts::PI * std::f32::consts::PI * cos_e;
        p * (self.width * self.height) as f32 / jacobian
    }
}

impl std::fmt::Debug for EnvironmentMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvironmentMap")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("integral", &self.integral)
            .finish_non_exhaustive()
    }
}

/// The cumulative distribution of `weights` (sum `sum`): `weights.len() + 1` values from 0 to
/// exactly 1; uniform when the sum is zero.
fn cumulative(weights: &[f64], sum: f64) -> Vec<f32> {
    let n = weights.len();
    let mut out = Vec::with_capacity(n + 1);
    out.push(0.0);
    let mut acc = 0.0f64;
    for (i, w) in weights.iter().enumerate() {
        acc += w;
        let c = if sum > 0.0 && sum.is_finite() {
            acc / sum
        } else {
            (i + 1) as f64 / n as f64
        };
        out.push(c as f32);
    }
    out[n] = 1.0;
    out
}

/// The bin of cumulative distribution `cdf` that `u` ∈ [0, 1) falls in, where in it (0..1),
/// and its probability.
fn pick(cdf: &[f32], u: f32) -> (usize, f32, f32) {
    let u = u.clamp(0.0, 1.0 - f32::EPSILON);
    let i = cdf.partition_point(|&c| c <= u).clamp(1, cdf.len() - 1) - 1;
    let p = cdf[i + 1] - cdf[i];
    let within = if p > 0.0 {
        ((u - cdf[i]) / p).clamp(0.0, 1.0 - f32::EPSILON)
    } else {
        0.5
    };
    (i, within, p)
}

fn luminance(c: Vec3) -> f32 {
    let l = glimpse_common::display::luminance(c.to_array());
    if l.is_finite() { l.max(0.0) } else { 0.0 }
}

/// The environment of one render: what rays that miss see and what direct lighting samples.
#[derive(Clone, Copy)]
pub enum EnvironmentLight<'a> {
    /// The same radiance from every direction.
    Uniform(Vec3),
    /// An image, turned by `rotation` (sin, cos of the angle about +Y) and scaled.
    Map {
        map: &'a EnvironmentMap,
        sin: f32,
        cos: f32,
        intensity: f32,
    },
}

/// The environment `settings` light a scene with, `map` being the scene's image read by
/// [`EnvironmentMap::new`] (an image environment whose map is missing lights nothing). The one
/// place settings become a light: the renderer and the photon tracer both ask here.
pub(super) fn light_of<'a>(
    map: Option<&'a EnvironmentMap>,
    settings: &RenderSettings,
) -> Option<EnvironmentLight<'a>> {
    let intensity = settings.environment_intensity;
    match &settings.environment {
        None => None,
        Some(Environment::Uniform(e)) => {
            let l = if intensity == 1.0 {
                Vec3::from(*e)
            } else {
                Vec3::from(*e) * intensity
            };
            Some(EnvironmentLight::Uniform(Vec3::from(sanitize_radiance(l))))
        }
        Some(Environment::Image(_)) => {
            map.map(|map| EnvironmentLight::map(map, settings.environment_rotation_deg, intensity))
        }
    }
}

/// An environment light that owns its map: what a kernel keeps from frame to frame (the photon
/// tracer's emitter table), lent out as an [`EnvironmentLight`] where it is used.
#[derive(Clone, Debug)]
pub struct SharedEnvironment {
    map: Option<Arc<EnvironmentMap>>,
    settings: RenderSettings,
}

impl SharedEnvironment {
    /// The environment of `settings` over `image` (the scene's, [`glimpse_common::scene::Scene::environment`]);
    /// `None` when the settings have none.
    pub fn new(image: Option<&EnvironmentImage>, settings: &RenderSettings) -> Option<Self> {
        settings.environment.as_ref()?;
        let map = match settings.environment {
            Some(Environment::Image(_)) => image.map(|i| Arc::new(EnvironmentMap::new(i))),
            _ => None,
        };
        Some(SharedEnvironment {
            map,
            settings: settings.clone(),
        })
    }

    pub fn light(&self) -> Option<EnvironmentLight<'_>> {
        light_of(self.map.as_deref(), &self.settings)
    }
}

impl<'a> EnvironmentLight<'a> {
    pub fn map(map: &'a EnvironmentMap, rotation_deg: f32, intensity: f32) -> Self {
        let (sin, cos) = rotation_deg.to_radians().sin_cos();
        EnvironmentLight::Map {
            map,
            sin,
            cos,
            intensity,
        }
    }

    /// World direction → the image's frame (turned back by the rotation).
    #[inline]
    fn to_local(sin: f32, cos: f32, d: Vec3) -> Vec3 {
        Vec3::new(d.x * cos - d.z * sin, d.y, d.x * sin + d.z * cos)
    }

    #[inline]
    fn to_world(sin: f32, cos: f32, d: Vec3) -> Vec3 {
        Vec3::new(d.x * cos + d.z * sin, d.y, -d.x * sin + d.z * cos)
    }

    /// Radiance arriving along `-wi` from direction `wi` (unit, world).
    #[inline]
    pub fn radiance(&self, wi: Vec3) -> Vec3 {
        match *self {
            EnvironmentLight::Uniform(l) => l,
            EnvironmentLight::Map {
                map,
                sin,
                cos,
                intensity,
            } => map.radiance(Self::to_local(sin, cos, wi)) * intensity,
        }
    }

    /// One of `m` direct-light samples at a point with shading normal `n`: the direction and
    /// its weight L·cos/(pdf·m). `None` when the sample falls below the surface.
    pub(crate) fn sample(&self, n: Vec3, u: Vec2, m: u32) -> Option<(Vec3, Vec3)> {
        let m = m.max(1) as f32;
        match *self {
            // f·L·cos/pdf = f·L·π for cosine-weighted directions.
            EnvironmentLight::Uniform(l) => {
                Some((cosine_hemisphere(n, u), l * (std::f32::consts::PI / m)))
            }
            EnvironmentLight::Map { map, sin, cos, .. } => {
                let wi = if map.samplable && u.x < MAP_SAMPLE_SHARE {
                    let u = Vec2::new(u.x / MAP_SAMPLE_SHARE, u.y);
                    Self::to_world(sin, cos, map.sample(u)?.0)
                } else {
                    let share = if map.samplable { MAP_SAMPLE_SHARE } else { 0.0 };
                    let x = ((u.x - share) / (1.0 - share)).clamp(0.0, 1.0 - f32::EPSILON);
                    cosine_hemisphere(n, Vec2::new(x, u.y))
                };
                let c = n.dot(wi);
                let pdf = self.pdf(n, wi);
                if c <= 0.0 || pdf.is_nan() || pdf <= 0.0 {
                    return None;
                }
                Some((wi, self.radiance(wi) * (c / (pdf * m))))
            }
        }
    }

    /// ∫ L dω over the whole sphere, W·m⁻²: the power an environment pours through a unit
    /// area facing it from every side (a disc of area A intercepts A·∫L dω).
    pub(crate) fn integral(&self) -> Vec3 {
        match *self {
            EnvironmentLight::Uniform(l) => l * (4.0 * std::f32::consts::PI),
            EnvironmentLight::Map { map, intensity, .. } => map.integral * intensity,
        }
    }

    /// A direction light arrives from (unit, world), drawn by luminance over the whole sphere
    /// (uniformly for a uniform environment): the direction, its radiance and its density
    /// (sr⁻¹). What the photon tracer emits from; `None` for a black image.
    pub(crate) fn sample_arrival(&self, u: Vec2) -> Option<(Vec3, Vec3, f32)> {
        match *self {
            EnvironmentLight::Uniform(l) => {
                let z = 1.0 - 2.0 * u.x;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = std::f32::consts::TAU * u.y;
                let d = Vec3::new(r * phi.cos(), z, r * phi.sin());
                Some((d, l, 0.25 * std::f32::consts::FRAC_1_PI))
            }
            EnvironmentLight::Map { map, sin, cos, .. } => {
                let (local, pdf) = map.sample(u)?;
                let wi = Self::to_world(sin, cos, local);
                Some((wi, self.radiance(wi), pdf))
            }
        }
    }

    /// Density (sr⁻¹) with which [`EnvironmentLight::sample`] draws `wi` at a point with
    /// shading normal `n`.
    pub(crate) fn pdf(&self, n: Vec3, wi: Vec3) -> f32 {
        let cosine = n.dot(wi).max(0.0) * std::f32::consts::FRAC_1_PI;
        match *self {
            EnvironmentLight::Uniform(_) => cosine,
            EnvironmentLight::Map { map, sin, cos, .. } => {
                if map.samplable {
                    MAP_SAMPLE_SHARE * map.pdf(Self::to_local(sin, cos, wi))
                        + (1.0 - MAP_SAMPLE_SHARE) * cosine
                } else {
                    cosine
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::sampling::Sampler;

    fn image(w: u32, h: u32, f: impl Fn(u32, u32) -> [f32; 3]) -> EnvironmentImage {
        let texels = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect();
        EnvironmentImage {
            width: w,
            height: h,
            texels,
        }
    }

    /// Monte Carlo over the sphere by uniform directions: ∫ pdf dω ≈ 1.
    #[test]
    fn the_map_density_integrates_to_one_and_matches_its_samples() {
        let img = image(64, 32, |x, y| {
            if (20..23).contains(&x) && (8..10).contains(&y) {
                [500.0; 3]
            } else {
                [0.2, 0.3, 0.5]
            }
        });
        let map = EnvironmentMap::new(&img);
        let mut s = Sampler::for_pixel(7, 0);
        let n = 400_000;
        let (mut integral, mut light, mut light_on_sun) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let u = s.next_2d();
            let z = 1.0 - 2.0 * u.x;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = std::f32::consts::TAU * u.y;
            let d = Vec3::new(r * phi.cos(), z, r * phi.sin());
            integral += map.pdf(d) as f64 * 4.0 * std::f64::consts::PI;
            let l = map.radiance(d).x as f64;
            light += l;
            if l > 50.0 {
                light_on_sun += l;
            }
        }
        let integral = integral / n as f64;
        assert!((integral - 1.0).abs() < 0.03, "∫pdf = {integral}");
        // Samples land on the bright patch nearly as often as its share of the light says (the
        // density is constant over a texel where the bilinear radiance is not, so a little
        // less: 0.86 of the share; a 3×3 maximum as the texel weight gives 0.55), and each
        // reports the density its texel has.
        let share = light_on_sun / light;
        let (mut bright, mut mismatched) = (0, 0);
        for _ in 0..20_000 {
            let (d, pdf) = map.sample(s.next_2d()).expect("samplable");
            // (A sample on a texel's edge may be looked up in its neighbour.)
            if (pdf - map.pdf(d)).abs() > 1e-3 * pdf {
                mismatched += 1;
            }
            if map.radiance(d).x > 50.0 {
                bright += 1;
            }
        }
        assert!(
            mismatched < 20,
            "{mismatched} samples disagree with their density"
        );
        let sampled = bright as f64 / 20_000.0;
        assert!(
            sampled > 0.8 * share && sampled <= share,
            "{bright} of 20000 samples on the sun, which holds {share:.3} of the light"
        );
    }

    #[test]
    fn an_estimate_of_irradiance_from_the_mixture_is_unbiased() {
        // A sun patch and a dim sky; irradiance on an upward surface by quadrature vs by the
        // mixture's samples.
        let img = image(128, 64, |x, y| {
            if (40..43).contains(&x) && (14..16).contains(&y) {
                [800.0; 3]
            } else {
                [0.5; 3]
            }
        });
        let map = EnvironmentMap::new(&img);
        let light = EnvironmentLight::map(&map, 30.0, 2.0);
        let n = Vec3::Y;
        let mut quad = 0.0f64;
        let (qw, qh) = (1024, 512);
        for y in 0..qh {
            for x in 0..qw {
                let uv = Vec2::new((x as f32 + 0.5) / qw as f32, (y as f32 + 0.5) / qh as f32);
                let d = direction_of(uv);
                let solid = std::f64::consts::TAU / qw as f64 * std::f64::consts::PI / qh as f64
                    * (1.0 - (d.y * d.y) as f64).sqrt();
                quad += light.radiance(d).x as f64 * d.dot(n).max(0.0) as f64 * solid;
            }
        }
        let mut s = Sampler::for_pixel(3, 0);
        let count = 200_000;
        let mut est = 0.0f64;
        for _ in 0..count {
            if let Some((_, w)) = light.sample(n, s.next_2d(), 1) {
                est += w.x as f64;
            }
        }
        let est = est / count as f64;
        assert!(
            (est / quad - 1.0).abs() < 0.01,
            "estimate {est} vs quadrature {quad}"
        );
    }

    #[test]
    fn a_black_image_lights_nothing_and_is_not_sampled() {
        let map = EnvironmentMap::new(&image(8, 4, |_, _| [0.0; 3]));
        assert!(map.sample(Vec2::new(0.3, 0.3)).is_none());
        let light = EnvironmentLight::map(&map, 0.0, 1.0);
        let s = light.sample(Vec3::Y, Vec2::new(0.7, 0.2), 1);
        assert!(s.is_none_or(|(_, w)| w == Vec3::ZERO));
    }

    #[test]
    fn rotation_turns_the_image_counter_clockwise_seen_from_above() {
        // One bright column, looked up before and after a quarter turn.
        let img = image(64, 32, |x, _| if x == 16 { [1.0; 3] } else { [0.0; 3] });
        let map = EnvironmentMap::new(&img);
        let d = direction_of(Vec2::new(16.5 / 64.0, 0.5));
        let turned = EnvironmentLight::map(&map, 90.0, 1.0);
        // A right-handed quarter turn about +Y takes d to (d.z, d.y, −d.x).
        let d_turned = Vec3::new(d.z, d.y, -d.x);
        assert!(turned.radiance(d_turned).x > 0.9);
        assert!(turned.radiance(d).x < 0.1);
    }
}
