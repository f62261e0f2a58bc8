//! Materials as the ray tracer shades them: a Lambertian lobe plus a GGX microfacet lobe from
//! glTF metallic/roughness, a perfect mirror, and a smooth dielectric with Fresnel refraction.
//!
//! Scene materials are sanitised once (finite, clamped to their ranges), so no parameter can
//! turn into a NaN while shading. Lobe mapping (as in the render spec's photon tracer):
//! ρ_d = base·(1−metallic)·(1−transmission), specular F0 = mix(0.04, base, metallic),
//! transmission weight = (1−metallic)·transmission. Surfaces whose material class is
//! "diffuse" (rough dielectrics and rough metals, see `Material::class`) are shaded as pure
//! Lambertian with albedo = base colour: a diffuse-class pixel is then exactly
//! view-independent, which is what 3D warping assumes of it.

use glam::{Vec2, Vec3};
use glimpse_common::frame::MaterialClass;
use glimpse_common::scene::{Material, Texture, TextureRef};

use super::texture::MipChain;

use std::f32::consts::FRAC_1_PI;

/// Smallest GGX α: keeps D finite for roughness 0.
const MIN_ALPHA: f32 = 1e-3;
/// Dielectric specular reflectance at normal incidence (IOR ≈ 1.5).
const DIELECTRIC_F0: f32 = 0.04;

/// A sanitised scene material.
#[derive(Clone, Debug)]
pub struct ShadingMaterial {
    pub base_color: Vec3,
    pub base_color_texture: Option<TextureRef>,
    pub emission: Vec3,
    pub metallic: f32,
    pub roughness: f32,
    pub mirror: bool,
    pub mirror_color: Vec3,
    pub transmission: f32,
    pub ior: f32,
    pub transmission_color: Vec3,
    pub double_sided: bool,
    pub class: MaterialClass,
}

fn unit(v: f32, default: f32) -> f32 {
    if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        default
    }
}

fn unit3(c: [f32; 3], default: f32) -> Vec3 {
    Vec3::new(
        unit(c[0], default),
        unit(c[1], default),
        unit(c[2], default),
    )
}

/// Radiance is clamped to a finite range so that sums of many huge emitters stay finite.
pub const MAX_RADIANCE: f32 = 1e30;

impl ShadingMaterial {
    pub fn new(m: &Material, textures: &[Texture]) -> ShadingMaterial {
        let emission = Vec3::from(m.emission.map(|e| {
            if e.is_nan() || e <= 0.0 {
                0.0
            } else {
                e.min(MAX_RADIANCE)
            }
        }));
        let texture = m.base_color_texture.filter(|t| {
            textures.get(t.texture as usize).is_some_and(|tex| {
                tex.width > 0
                    && tex.height > 0
                    && tex.texels.len() == tex.width as usize * tex.height as usize
            }) && t.uv_transform.iter().flatten().all(|v| v.is_finite())
        });
        let ior = if m.ior.is_finite() && m.ior >= 1.0 {
            m.ior.min(10.0)
        } else {
            1.5
        };
        let sanitized = Material {
            name: String::new(),
            base_color: unit3(m.base_color, 0.8).into(),
            base_color_texture: texture,
            emission: emission.into(),
            metallic: unit(m.metallic, 0.0),
            roughness: unit(m.roughness, 1.0),
            mirror: m.mirror,
            mirror_color: unit3(m.mirror_color, 1.0).into(),
            transmission: unit(m.transmission, 0.0),
            ior,
            transmission_color: unit3(m.transmission_color, 1.0).into(),
            double_sided: m.double_sided,
        };
        ShadingMaterial {
            base_color: sanitized.base_color.into(),
            base_color_texture: texture,
            emission,
            metallic: sanitized.metallic,
            roughness: sanitized.roughness,
            mirror: sanitized.mirror,
            mirror_color: sanitized.mirror_color.into(),
            transmission: sanitized.transmission,
            ior,
            transmission_color: sanitized.transmission_color.into(),
            double_sided: sanitized.double_sided,
            class: sanitized.class(),
        }
    }

    pub fn is_emissive(&self) -> bool {
        self.emission.max_element() > 0.0
    }

    /// Does the surface emit towards a ray that hit the given side?
    pub fn emits_towards(&self, front_face: bool) -> bool {
        self.is_emissive() && (front_face || self.double_sided)
    }

    /// The lobes at a hit with texture coordinates `uv`, textures read at level of detail
    /// `lod` of their pyramids `mips` (`texture.rs`).
    pub fn bsdf(&self, uv: Vec2, lod: f32, mips: &[MipChain]) -> Bsdf {
        let mut base = self.base_color;
        if let Some(tref) = self.base_color_texture
            && let Some(chain) = mips.get(tref.texture as usize)
        {
            base *= chain.sample(&tref, uv, lod);
        }
        if self.mirror {
            return Bsdf {
                diffuse: Vec3::ZERO,
                specular_f0: Vec3::ZERO,
                alpha: MIN_ALPHA,
                has_glossy: false,
                trace_glossy: false,
                mirror: Some(self.mirror_color),
                transmission: 0.0,
                ior: self.ior,
                transmission_color: Vec3::ZERO,
            };
        }
        let transmission = (1.0 - self.metallic) * self.transmission;
        let has_glossy = self.class != MaterialClass::Diffuse;
        let (diffuse, specular_f0) = if has_glossy {
            let f0 = Vec3::splat(DIELECTRIC_F0).lerp(base, self.metallic);
            (
                base * ((1.0 - self.metallic) * (1.0 - transmission) * (1.0 - DIELECTRIC_F0)),
                f0 * (1.0 - transmission),
            )
        } else {
            (base * (1.0 - transmission), Vec3::ZERO)
        };
        Bsdf {
            diffuse,
            specular_f0,
            alpha: (self.roughness * self.roughness).max(MIN_ALPHA),
            has_glossy,
            trace_glossy: self.class == MaterialClass::Glossy,
            mirror: None,
            transmission,
            ior: self.ior,
            transmission_color: self.transmission_color,
        }
    }
}

/// The scattering lobes at one hit.
#[derive(Clone, Copy, Debug)]
pub struct Bsdf {
    /// Lambertian albedo ρ_d (already weighted by the non-metal, non-transmitted fraction).
    pub diffuse: Vec3,
    /// GGX Fresnel reflectance at normal incidence (zero without a glossy lobe).
    pub specular_f0: Vec3,
    /// GGX α = roughness².
    pub alpha: f32,
    pub has_glossy: bool,
    /// Trace reflection rays through the glossy lobe (glossy-class materials only).
    pub trace_glossy: bool,
    /// Perfect mirror reflectance.
    pub mirror: Option<Vec3>,
    /// Weight of the smooth dielectric (Fresnel reflection + refraction).
    pub transmission: f32,
    pub ior: f32,
    pub transmission_color: Vec3,
}

impl Bsdf {
    /// Does the BSDF respond to light from a direction (diffuse or glossy lobe)?
    pub fn has_non_delta(&self) -> bool {
        self.diffuse.max_element() > 0.0
            || (self.has_glossy && self.specular_f0.max_element() > 0.0)
    }

    /// BRDF value f(wo, wi) of the non-delta lobes, sr⁻¹. `n` is the unit shading normal on the
    /// side of `wo`; both directions point away from the surface.
    #[inline]
    pub fn eval(&self, n: Vec3, wo: Vec3, wi: Vec3) -> Vec3 {
        let (d, g) = self.eval_parts(n, wo, wi);
        d + g
    }

    /// The diffuse and glossy parts of [`Bsdf::eval`] separately.
    #[inline]
    pub fn eval_parts(&self, n: Vec3, wo: Vec3, wi: Vec3) -> (Vec3, Vec3) {
        let cos_i = n.dot(wi);
        let cos_o = n.dot(wo);
        if cos_i <= 0.0 || cos_o <= 0.0 {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        let diffuse = self.diffuse * FRAC_1_PI;
        let mut glossy = Vec3::ZERO;
        if self.has_glossy {
            let h = (wi + wo).normalize_or_zero();
            if h != Vec3::ZERO {
                let cos_h = n.dot(h).max(0.0);
                let d = ggx_d(cos_h, self.alpha);
                let g = smith_g2(cos_o, cos_i, self.alpha);
                let fr = schlick(self.specular_f0, wo.dot(h).max(0.0));
                glossy = fr * (d * g / (4.0 * cos_o * cos_i));
            }
        }
        (diffuse, glossy)
    }

    /// Solid-angle density of sampling `wi` through the glossy lobe (half vectors distributed
    /// as D(h)·(n·h)).
    #[inline]
    pub fn glossy_pdf(&self, n: Vec3, wo: Vec3, wi: Vec3) -> f32 {
        let h = (wi + wo).normalize_or_zero();
        let o_h = wo.dot(h);
        let cos_h = n.dot(h);
        if h == Vec3::ZERO || o_h <= 0.0 || cos_h <= 0.0 {
            return 0.0;
        }
        ggx_d(cos_h, self.alpha) * cos_h / (4.0 * o_h)
    }

    /// Weight f·cos/pdf of a glossy-lobe reflection through microfacet normal `h` sampled with
    /// pdf D(h)(n·h); zero when the reflected direction leaves the hemisphere.
    #[inline]
    pub fn glossy_sample_weight(&self, n: Vec3, wo: Vec3, h: Vec3) -> (Vec3, Vec3) {
        let wi = (2.0 * wo.dot(h)) * h - wo;
        let cos_i = n.dot(wi);
        let cos_o = n.dot(wo);
        let cos_h = n.dot(h);
        let o_h = wo.dot(h);
        if cos_i <= 0.0 || cos_o <= 0.0 || cos_h <= 0.0 || o_h <= 0.0 {
            return (wi, Vec3::ZERO);
        }
        let g = smith_g2(cos_o, cos_i, self.alpha);
        let fr = schlick(self.specular_f0, o_h);
        (wi, fr * (g * o_h / (cos_o * cos_h)))
    }
}

/// GGX / Trowbridge–Reitz normal distribution.
#[inline]
pub fn ggx_d(cos_h: f32, alpha: f32) -> f32 {
    let a2 = alpha * alpha;
    let d = cos_h * cos_h * (a2 - 1.0) + 1.0;
    a2 / (std::f32::consts::PI * d * d)
}

/// Height-correlated Smith masking–shadowing for GGX.
#[inline]
pub fn smith_g2(cos_o: f32, cos_i: f32, alpha: f32) -> f32 {
    let a2 = alpha * alpha;
    let lo = cos_i * (cos_o * cos_o * (1.0 - a2) + a2).sqrt();
    let li = cos_o * (cos_i * cos_i * (1.0 - a2) + a2).sqrt();
    let denom = lo + li;
    if denom > 0.0 {
        (2.0 * cos_o * cos_i / denom).min(1.0)
    } else {
        0.0
    }
}

#[inline]
pub fn schlick(f0: Vec3, cos: f32) -> Vec3 {
    let m = (1.0 - cos).clamp(0.0, 1.0);
    let m5 = m * m * m * m * m;
    f0 + (Vec3::ONE - f0) * m5
}

/// Unpolarised Fresnel reflectance of a smooth dielectric interface. `cos_i` is the cosine of
/// the incident angle on the incident side, `eta` = n_incident / n_transmitted. Returns
/// (reflectance, cos of the transmitted angle); reflectance 1 on total internal reflection.
#[inline]
pub fn fresnel_dielectric(cos_i: f32, eta: f32) -> (f32, f32) {
    let cos_i = cos_i.clamp(0.0, 1.0);
    let sin2_t = eta * eta * (1.0 - cos_i * cos_i);
    if sin2_t >= 1.0 {
        return (1.0, 0.0);
    }
    let cos_t = (1.0 - sin2_t).sqrt();
    let rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    let rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    (0.5 * (rs * rs + rp * rp), cos_t)
}

/// Refract unit `wo` (pointing away from the surface, on the side of unit `n`) with relative
/// index `eta` = n_incident / n_transmitted, given the transmitted cosine.
#[inline]
pub fn refract(wo: Vec3, n: Vec3, eta: f32, cos_t: f32) -> Vec3 {
    let cos_i = n.dot(wo);
    (-wo * eta + n * (eta * cos_i - cos_t)).normalize_or(-n)
}

/// Mirror `wo` about unit `n`.
#[inline]
pub fn reflect(wo: Vec3, n: Vec3) -> Vec3 {
    (2.0 * n.dot(wo)) * n - wo
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_matches_known_values() {
        // Normal incidence into glass: ((1 - 1.5) / (1 + 1.5))² = 0.04.
        let (r, cos_t) = fresnel_dielectric(1.0, 1.0 / 1.5);
        assert!((r - 0.04).abs() < 1e-6 && (cos_t - 1.0).abs() < 1e-6);
        // Beyond the critical angle from inside: total internal reflection.
        let (r, _) = fresnel_dielectric(0.3, 1.5);
        assert_eq!(r, 1.0);
        // Grazing: everything reflects.
        let (r, _) = fresnel_dielectric(0.0, 1.0 / 1.5);
        assert!((r - 1.0).abs() < 1e-6);
    }

    #[test]
    fn refraction_obeys_snell() {
        let n = Vec3::Z;
        let wo = Vec3::new(0.6, 0.0, 0.8);
        let eta = 1.0 / 1.5;
        let (_, cos_t) = fresnel_dielectric(0.8, eta);
        let wt = refract(wo, n, eta, cos_t);
        let sin_i = 0.6;
        let sin_t = (wt.x * wt.x + wt.y * wt.y).sqrt();
        assert!((sin_i - 1.5 * sin_t).abs() < 1e-5);
        assert!(wt.z < 0.0 && wt.x < 0.0);
    }

    #[test]
    fn rough_dielectric_is_pure_lambert_and_sanitised() {
        let m = Material {
            base_color: [0.5, f32::NAN, 2.0],
            roughness: 0.9,
            ..Default::default()
        };
        let sm = ShadingMaterial::new(&m, &[]);
        let b = sm.bsdf(Vec2::ZERO, 0.0, &[]);
        assert_eq!(b.diffuse, Vec3::new(0.5, 0.8, 1.0));
        let n = Vec3::Z;
        let f1 = b.eval(n, Vec3::Z, Vec3::new(0.6, 0.0, 0.8));
        let f2 = b.eval(n, Vec3::new(-0.6, 0.0, 0.8), Vec3::new(0.6, 0.0, 0.8));
        assert_eq!(f1, f2);
        assert!((f1.x - 0.5 / std::f32::consts::PI).abs() < 1e-7);
    }

    #[test]
    fn rough_metal_is_diffuse_class_and_lambertian_with_base_albedo() {
        let m = Material {
            base_color: [0.9, 0.6, 0.3],
            metallic: 1.0,
            roughness: 0.8,
            ..Default::default()
        };
        let sm = ShadingMaterial::new(&m, &[]);
        assert_eq!(sm.class, MaterialClass::Diffuse);
        let b = sm.bsdf(Vec2::ZERO, 0.0, &[]);
        assert!(!b.has_glossy);
        assert_eq!(b.diffuse, Vec3::new(0.9, 0.6, 0.3));
    }

    #[test]
    fn ggx_reciprocity_and_energy_bound() {
        let m = Material {
            base_color: [0.9, 0.9, 0.9],
            metallic: 1.0,
            roughness: 0.3,
            ..Default::default()
        };
        let b = ShadingMaterial::new(&m, &[]).bsdf(Vec2::ZERO, 0.0, &[]);
        let n = Vec3::Z;
        let a = Vec3::new(0.3, 0.1, 0.9).normalize();
        let c = Vec3::new(-0.5, 0.2, 0.7).normalize();
        let f_ac = b.eval(n, a, c);
        let f_ca = b.eval(n, c, a);
        assert!((f_ac - f_ca).abs().max_element() < 1e-5);
        // Directional albedo ≤ 1 (midpoint quadrature over the hemisphere).
        let wo = Vec3::new(0.5, 0.0, 0.866).normalize();
        let (nt, np) = (200, 400);
        let mut albedo = 0.0;
        for i in 0..nt {
            let theta = (i as f32 + 0.5) / nt as f32 * std::f32::consts::FRAC_PI_2;
            for j in 0..np {
                let phi = (j as f32 + 0.5) / np as f32 * std::f32::consts::TAU;
                let wi = Vec3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let dw = theta.sin()
                    * (std::f32::consts::FRAC_PI_2 / nt as f32)
                    * (std::f32::consts::TAU / np as f32);
                albedo += b.eval(n, wo, wi).x * wi.z * dw;
            }
        }
        assert!(albedo > 0.5 && albedo <= 1.0, "albedo {albedo}");
    }
}
