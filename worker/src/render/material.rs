//! Materials as the ray tracer shades them: a Lambertian lobe plus a GGX microfacet lobe from
//! glTF metallic/roughness, a perfect mirror, and a smooth dielectric with Fresnel refraction.
//!
//! Scene materials are sanitised once (finite, clamped to their ranges), so no parameter can
//! turn into a NaN while shading. Lobe mapping (as in the render spec's photon tracer):
//! ρ_d = base·(1−metallic)·(1−transmission), specular F0 = mix(0.04, base, metallic),
//! transmission weight = (1−metallic)·transmission. Surfaces whose material class is
//! "diffuse" (rough dielectrics and rough metals, see `Material::class`) are shaded as pure
//! Lambertian with albedo = base colour: a diffuse-class pixel is then exactly
//! view-independent, which is what 3D warping assumes of it — unless the material keeps its
//! microfacet lobe when rough (`gltf_brdf`, glTF's BRDF): then the lobe is evaluated
//! towards lights and the environment, and traced too below roughness 0.7.

use glam::Vec3;
use glimpse_common::frame::MaterialClass;
use glimpse_common::scene::{Material, NormalTexture, Texture, TextureRef};

use super::surface::SurfaceHit;
use super::texture::{MipChain, TexCoords};

use std::f32::consts::FRAC_1_PI;

/// Smallest GGX α: keeps D finite for roughness 0.
const MIN_ALPHA: f32 = 1e-3;
/// A clear coat with a smaller GGX α (roughness below `GLOSSY_ROUGHNESS`) is traced; a rougher
/// one is only evaluated towards lights and the environment.
const COAT_TRACED_ALPHA: f32 =
    glimpse_common::scene::GLOSSY_ROUGHNESS * glimpse_common::scene::GLOSSY_ROUGHNESS;
/// glTF lobes smoother than this are traced whatever their class (GGX α < 0.49, whose peak an
/// environment's cosine samples would find only now and then).
const TRACED_GLTF_ROUGHNESS: f32 = 0.7;
/// The clear coat's reflectance at normal incidence (IOR 1.5, as glTF fixes it).
const COAT_F0: f32 = 0.04;
/// Dielectric specular reflectance at normal incidence (IOR ≈ 1.5).
const DIELECTRIC_F0: f32 = 0.04;

/// A sanitised scene material.
#[derive(Clone, Debug)]
pub(crate) struct ShadingMaterial {
    pub(crate) base_color: Vec3,
    pub(super) base_color_texture: Option<TextureRef>,
    pub(crate) emission: Vec3,
    pub(crate) emissive_texture: Option<TextureRef>,
    pub(crate) metallic: f32,
    pub(crate) roughness: f32,
    /// Roughness in G, metalness in B, multiplying the factors.
    metallic_roughness_texture: Option<TextureRef>,
    pub(crate) mirror: bool,
    pub(crate) mirror_color: Vec3,
    pub(crate) transmission: f32,
    transmission_texture: Option<TextureRef>,
    pub(crate) ior: f32,
    pub(crate) transmission_color: Vec3,
    /// A thin wall: transmitted light goes straight through (`Material::thin_walled`).
    pub(crate) thin_walled: bool,
    /// Absorption inside the solid, m⁻¹ (`Material::attenuation`); zero: clear.
    pub(crate) attenuation: Vec3,
    pub(super) normal_texture: Option<NormalTexture>,
    pub(crate) double_sided: bool,
    /// Rough points keep the microfacet lobe (`Material::gltf_brdf`).
    pub(crate) gltf_brdf: bool,
    /// The dielectric layer's reflectance at normal incidence (`Material::gltf_brdf`: from the
    /// IOR and `KHR_materials_specular`; else 0.04) and at grazing incidence (its weight).
    pub(crate) dielectric_f0: Vec3,
    pub(crate) dielectric_f90: f32,
    /// What per-texel `KHR_materials_specular` needs: ((ior − 1)/(ior + 1))², the factors,
    /// and the textures (weight in alpha, colour in RGB).
    ior_f0: f32,
    pub(crate) specular: f32,
    specular_color: Vec3,
    specular_texture: Option<TextureRef>,
    specular_color_texture: Option<TextureRef>,
    /// `KHR_materials_sheen`: colour and perceptual roughness; `None` without a sheen …
    pub(crate) sheen: Option<(Vec3, f32)>,
    /// … and the textures multiplying its colour (RGB) and roughness (alpha).
    sheen_color_texture: Option<TextureRef>,
    sheen_roughness_texture: Option<TextureRef>,
    /// `KHR_materials_clearcoat`: weight and perceptual roughness, and their textures.
    clearcoat: f32,
    clearcoat_texture: Option<TextureRef>,
    clearcoat_roughness: f32,
    clearcoat_roughness_texture: Option<TextureRef>,
    pub(super) clearcoat_normal_texture: Option<NormalTexture>,
    /// The class of the factors; a textured hit has its own ([`ShadingMaterial::class_at`]).
    pub(crate) class: MaterialClass,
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

/// A texture reference that can be read: the texture exists with consistent texels and the
/// transform is finite.
fn usable(tref: Option<TextureRef>, textures: &[Texture]) -> Option<TextureRef> {
    tref.filter(|t| {
        textures.get(t.texture as usize).is_some_and(|tex| {
            tex.width > 0
                && tex.height > 0
                && tex.texels.len() == tex.width as usize * tex.height as usize
        }) && t.uv_transform.iter().flatten().all(|v| v.is_finite())
    })
}

/// Radiance is clamped to a finite range so that sums of many huge emitters stay finite.
pub(super) const MAX_RADIANCE: f32 = 1e30;

/// The material's parameters at one point, textures applied.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Texel {
    pub(crate) base: Vec3,
    /// The base-colour texture's value (white without one): it also tints transmitted light.
    pub(crate) base_texture: Vec3,
    pub(crate) metallic: f32,
    pub(crate) roughness: f32,
    pub(crate) transmission: f32,
    /// The dielectric layer's F0 and f90 (`KHR_materials_specular` textures applied).
    pub(crate) dielectric_f0: Vec3,
    pub(crate) dielectric_f90: f32,
}

/// The glTF dielectric layer's F0: ((ior − 1)/(ior + 1))² × the specular colour (clamped to
/// 1), weighted by the specular factor (`KHR_materials_ior`, `KHR_materials_specular`).
fn dielectric_f0(ior_f0: f32, specular_color: Vec3, specular: f32) -> Vec3 {
    (specular_color * ior_f0).min(Vec3::ONE) * specular
}

impl ShadingMaterial {
    pub(crate) fn new(m: &Material, textures: &[Texture]) -> ShadingMaterial {
        let emission = Vec3::from(m.emission.map(|e| {
            if e.is_nan() || e <= 0.0 {
                0.0
            } else {
                e.min(MAX_RADIANCE)
            }
        }));
        let ior = if m.ior.is_finite() && m.ior >= 1.0 {
            m.ior.min(10.0)
        } else {
            1.5
        };
        let metallic = unit(m.metallic, 0.0);
        let roughness = unit(m.roughness, 1.0);
        let transmission = unit(m.transmission, 0.0);
        let ior_f0 = ((ior - 1.0) / (ior + 1.0)).powi(2);
        let specular = unit(m.specular, 1.0);
        let specular_color = Vec3::from(
            m.specular_color
                .map(|c| if c.is_finite() { c.max(0.0) } else { 1.0 }),
        );
        ShadingMaterial {
            base_color: unit3(m.base_color, 0.8),
            base_color_texture: usable(m.base_color_texture, textures),
            emission,
            emissive_texture: usable(m.emissive_texture, textures),
            metallic,
            roughness,
            metallic_roughness_texture: usable(m.metallic_roughness_texture, textures),
            mirror: m.mirror,
            mirror_color: unit3(m.mirror_color, 1.0),
            transmission,
            transmission_texture: usable(m.transmission_texture, textures),
            ior,
            transmission_color: unit3(m.transmission_color, 1.0),
            thin_walled: m.thin_walled,
            attenuation: Vec3::from(m.attenuation.map(|a| {
                if a.is_nan() || a <= 0.0 {
                    0.0
                } else {
                    a.min(f32::MAX)
                }
            })),
            normal_texture: m
                .normal_texture
                .filter(|n| n.scale.is_finite())
                .and_then(|n| {
                    usable(Some(n.texture), textures).map(|texture| NormalTexture { texture, ..n })
                }),
            double_sided: m.double_sided,
            gltf_brdf: m.gltf_brdf,
            dielectric_f0: if m.gltf_brdf {
                dielectric_f0(ior_f0, specular_color, specular)
            } else {
                Vec3::splat(DIELECTRIC_F0)
            },
            dielectric_f90: if m.gltf_brdf { specular } else { 1.0 },
            ior_f0,
            specular,
            specular_color,
            specular_texture: usable(m.specular_texture, textures).filter(|_| m.gltf_brdf),
            specular_color_texture: usable(m.specular_color_texture, textures)
                .filter(|_| m.gltf_brdf),
            sheen: {
                let color = unit3(m.sheen_color, 0.0);
                let r = unit(m.sheen_roughness, 0.0);
                (color.max_element() > 0.0).then_some((color, r))
            },
            sheen_color_texture: usable(m.sheen_color_texture, textures),
            sheen_roughness_texture: usable(m.sheen_roughness_texture, textures),
            clearcoat: unit(m.clearcoat, 0.0),
            clearcoat_texture: usable(m.clearcoat_texture, textures),
            clearcoat_roughness: unit(m.clearcoat_roughness, 0.0),
            clearcoat_roughness_texture: usable(m.clearcoat_roughness_texture, textures),
            clearcoat_normal_texture: m
                .clearcoat_normal_texture
                .filter(|n| n.scale.is_finite())
                .and_then(|n| {
                    usable(Some(n.texture), textures).map(|texture| NormalTexture { texture, ..n })
                }),
            class: MaterialClass::of_surface(m.mirror, transmission, metallic, roughness),
        }
    }

    pub(super) fn is_emissive(&self) -> bool {
        self.emission.max_element() > 0.0
    }

    /// Does the surface emit towards a ray that hit the given side?
    pub(super) fn emits_towards(&self, front_face: bool) -> bool {
        self.is_emissive() && (front_face || self.double_sided)
    }

    /// Does shading read any texture (so a hit needs [`TexCoords`])?
    pub(super) fn is_textured(&self) -> bool {
        self.base_color_texture.is_some()
            || self.emissive_texture.is_some()
            || self.metallic_roughness_texture.is_some()
            || self.transmission_texture.is_some()
            || self.normal_texture.is_some()
            || self.clearcoat_texture.is_some()
            || self.clearcoat_roughness_texture.is_some()
            || self.clearcoat_normal_texture.is_some()
            || self.sheen_color_texture.is_some()
            || self.sheen_roughness_texture.is_some()
            || self.specular_texture.is_some()
            || self.specular_color_texture.is_some()
    }

    /// The sheen at a point: its colour (the texture applied) and α, `None` without one.
    pub(crate) fn sheen_at(
        &self,
        coords: Option<&TexCoords>,
        mips: &[MipChain],
    ) -> Option<(Vec3, f32)> {
        let (mut color, mut roughness) = self.sheen?;
        if let Some(c) = coords {
            if let Some(tref) = self.sheen_color_texture {
                color *= read(mips, &tref, c).clamp(Vec3::ZERO, Vec3::ONE);
            }
            if let Some(tref) = self.sheen_roughness_texture {
                roughness *= read_alpha(mips, &tref, c);
            }
        }
        (color.max_element() > 0.0).then_some((color, roughness * roughness))
    }

    /// The clear coat at a point: its weight and GGX α, `None` without one.
    pub(crate) fn coat_at(
        &self,
        coords: Option<&TexCoords>,
        mips: &[MipChain],
    ) -> Option<(f32, f32)> {
        if self.clearcoat <= 0.0 {
            return None;
        }
        let mut weight = self.clearcoat;
        let mut roughness = self.clearcoat_roughness;
        if let Some(c) = coords {
            if let Some(tref) = self.clearcoat_texture {
                weight *= read(mips, &tref, c).x.clamp(0.0, 1.0);
            }
            if let Some(tref) = self.clearcoat_roughness_texture {
                roughness *= read(mips, &tref, c).y.clamp(0.0, 1.0);
            }
        }
        (weight > 0.0).then(|| (weight, (roughness * roughness).max(MIN_ALPHA)))
    }

    /// Emitted radiance at a point (the emissive texture applied).
    pub(super) fn emission_at(&self, coords: &TexCoords, mips: &[MipChain]) -> Vec3 {
        match self.emissive_texture {
            Some(tref) => self.emission * read(mips, &tref, coords),
            None => self.emission,
        }
    }

    /// Whether a texture varies how the point scatters light (base colour, metalness,
    /// roughness, transmission, specular, clear coat, sheen): what the photon tracer reads per
    /// hit.
    pub(crate) fn scatters_by_texture(&self) -> bool {
        !self.mirror
            && (self.base_color_texture.is_some()
                || self.metallic_roughness_texture.is_some()
                || self.transmission_texture.is_some()
                || self.specular_texture.is_some()
                || self.specular_color_texture.is_some()
                || self.clearcoat_texture.is_some()
                || self.clearcoat_roughness_texture.is_some()
                || self.sheen_color_texture.is_some()
                || self.sheen_roughness_texture.is_some())
    }

    /// The material's parameters where no texture is read: its factors.
    pub(crate) fn factors(&self) -> Texel {
        Texel {
            base: self.base_color,
            base_texture: Vec3::ONE,
            metallic: self.metallic,
            roughness: self.roughness,
            transmission: self.transmission,
            dielectric_f0: self.dielectric_f0,
            dielectric_f90: self.dielectric_f90,
        }
    }

    /// The material's parameters at `coords`, read from their pyramids `mips`.
    pub(crate) fn texel(&self, coords: &TexCoords, mips: &[MipChain]) -> Texel {
        let mut t = self.factors();
        if self.specular_texture.is_some() || self.specular_color_texture.is_some() {
            let mut weight = self.specular;
            let mut colour = self.specular_color;
            if let Some(tref) = self.specular_texture {
                weight *= read_alpha(mips, &tref, coords);
            }
            if let Some(tref) = self.specular_color_texture {
                colour *= read(mips, &tref, coords);
            }
            t.dielectric_f0 = dielectric_f0(self.ior_f0, colour, weight);
            t.dielectric_f90 = weight;
        }
        if let Some(tref) = self.base_color_texture {
            t.base_texture = read(mips, &tref, coords);
            t.base *= t.base_texture;
        }
        if let Some(tref) = self.metallic_roughness_texture {
            let mr = read(mips, &tref, coords);
            t.roughness = (t.roughness * mr.y).clamp(0.0, 1.0);
            t.metallic = (t.metallic * mr.z).clamp(0.0, 1.0);
        }
        if let Some(tref) = self.transmission_texture {
            t.transmission = (t.transmission * read(mips, &tref, coords).x).clamp(0.0, 1.0);
        }
        t
    }

    fn texel_class(&self, t: &Texel) -> MaterialClass {
        MaterialClass::of_surface(self.mirror, t.transmission, t.metallic, t.roughness)
    }

    /// The class of the surface at a point: the factors' class, or the texels' where metalness,
    /// roughness or transmission are textured; at least glossy under a glossy clear coat.
    pub(super) fn class_at(&self, coords: &TexCoords, mips: &[MipChain]) -> MaterialClass {
        let base =
            if self.metallic_roughness_texture.is_none() && self.transmission_texture.is_none() {
                self.class
            } else {
                self.texel_class(&self.texel(coords, mips))
            };
        match self.coat_at(Some(coords), mips) {
            Some((_, alpha)) if base == MaterialClass::Diffuse && alpha < COAT_TRACED_ALPHA => {
                MaterialClass::Glossy
            }
            _ => base,
        }
    }

    /// The class of an untextured hit (see [`ShadingMaterial::class_at`]).
    pub(crate) fn class_untextured(&self) -> MaterialClass {
        match self.coat_at(None, &[]) {
            Some((_, alpha))
                if self.class == MaterialClass::Diffuse && alpha < COAT_TRACED_ALPHA =>
            {
                MaterialClass::Glossy
            }
            _ => self.class,
        }
    }

    /// The shading normal at `hit` seen from direction `wo` with the normal map applied
    /// (tangent space, glTF: the texel's `2·rgb − 1` with x, y scaled, in the frame of the
    /// interpolated tangent, the bitangent `w · n × t` and the interpolated normal), on the
    /// side the ray came from, and tilted back towards the geometric normal just enough that
    /// the mirror reflection of `wo` stays above the surface ([`ensure_valid_reflection`]).
    /// The hit's own normal without a map or a usable tangent.
    pub(super) fn shading_normal(
        &self,
        hit: &SurfaceHit,
        wo: Vec3,
        coords: &TexCoords,
        mips: &[MipChain],
    ) -> Vec3 {
        mapped_normal(self.normal_texture, hit, wo, coords, mips)
    }

    /// The clear coat's normal at a hit: its own normal map applied as
    /// [`ShadingMaterial::shading_normal`] applies the base's, else the interpolated normal.
    pub(super) fn coat_normal(
        &self,
        hit: &SurfaceHit,
        wo: Vec3,
        coords: &TexCoords,
        mips: &[MipChain],
    ) -> Vec3 {
        mapped_normal(self.clearcoat_normal_texture, hit, wo, coords, mips)
    }

    /// The lobes at a hit whose textures are read at `coords` (`None`: an untextured lookup,
    /// the factors alone) from their pyramids `mips` (`texture.rs`).
    pub(super) fn bsdf(&self, coords: Option<&TexCoords>, mips: &[MipChain]) -> Bsdf {
        let t = match coords {
            Some(c) => self.texel(c, mips),
            None => self.factors(),
        };
        if self.mirror {
            return Bsdf {
                diffuse: Vec3::ZERO,
                specular_f0: Vec3::ZERO,
                specular_f90: 0.0,
                alpha: MIN_ALPHA,
                has_glossy: false,
                trace_glossy: false,
                mirror: Some(self.mirror_color),
                transmission: 0.0,
                transmission_alpha: 0.0,
                ior: self.ior,
                transmission_color: Vec3::ZERO,
                coat: None,
                sheen: None,
            };
        }
        let class = self.texel_class(&t);
        let base = t.base;
        let transmission = (1.0 - t.metallic) * t.transmission;
        // A diffuse-class point is pure Lambertian (exactly view-independent, as warping
        // assumes) unless the material asks for the whole BRDF.
        let has_glossy = class != MaterialClass::Diffuse || self.gltf_brdf;
        let (diffuse, specular_f0, specular_f90) = if has_glossy {
            let f0 = t.dielectric_f0.lerp(base, t.metallic);
            let f90 = t.dielectric_f90 + (1.0 - t.dielectric_f90) * t.metallic;
            // The diffuse base keeps what the dielectric layer does not reflect.
            let kept = 1.0 - t.dielectric_f0.max_element();
            (
                base * ((1.0 - t.metallic) * (1.0 - transmission) * kept),
                f0 * (1.0 - transmission),
                f90 * (1.0 - transmission),
            )
        } else {
            (base * (1.0 - transmission), Vec3::ZERO, 0.0)
        };
        Bsdf {
            diffuse,
            specular_f0,
            specular_f90,
            alpha: (t.roughness * t.roughness).max(MIN_ALPHA),
            has_glossy,
            // A glTF lobe of moderate roughness is traced too (with MIS), though the point
            // warps as diffuse: evaluated towards a sky alone, its peak would sparkle.
            trace_glossy: class == MaterialClass::Glossy
                || (self.gltf_brdf && has_glossy && t.roughness < TRACED_GLTF_ROUGHNESS),
            mirror: None,
            transmission,
            // glTF's transmission lobe is the microfacet BTDF of the material's roughness
            // (OBJ glass is smooth).
            transmission_alpha: if self.gltf_brdf && t.roughness * t.roughness > MIN_ALPHA {
                t.roughness * t.roughness
            } else {
                0.0
            },
            ior: self.ior,
            // glTF tints transmitted light by the base colour, texture included.
            transmission_color: self.transmission_color * t.base_texture,
            coat: None,
            sheen: None,
        }
    }
}

/// A shading normal `n` for which the mirror reflection of the unit direction `wo` (towards
/// the viewer) about it leaves the surface of geometric normal `ng` (both on `wo`'s side):
/// `n` itself when it does, else `n` rotated towards `ng` in their plane until the reflection
/// is `min(0.9·(wo·ng), 0.01)` above the surface — Cycles' `ensure_valid_specular_reflection`
/// (Blender, `intern/cycles/kernel/geom/`), so that normal-mapped glossy surfaces neither go
/// black where the map tilts away from the viewer nor differ from the reference there.
fn ensure_valid_reflection(ng: Vec3, wo: Vec3, n: Vec3) -> Vec3 {
    let r = n * (2.0 * n.dot(wo)) - wo;
    let iz = wo.dot(ng);
    let threshold = (0.9 * iz).min(0.01);
    if ng.dot(r) >= threshold {
        return n;
    }
    let x = (n - ng * n.dot(ng)).normalize_or_zero();
    if x == Vec3::ZERO {
        return ng;
    }
    let ix = wo.dot(x);
    let (ix2, iz2) = (ix * ix, iz * iz);
    let a = ix2 + iz2;
    if a.is_nan() || a <= 0.0 {
        return ng;
    }
    let b = (ix2 * (a - threshold * threshold)).max(0.0).sqrt();
    let c = iz * threshold + a;
    let fac = 0.5 / a;
    let (n1_z2, n2_z2) = (fac * (b + c), fac * (c - b));
    let ok = |z2: f32| z2 > 1e-5 && z2 <= 1.0 + 1e-5;
    let at = |z2: f32| ((1.0 - z2).max(0.0).sqrt(), z2.max(0.0).sqrt());
    let (nx, nz) = match (ok(n1_z2), ok(n2_z2)) {
        (true, true) => {
            let (n1, n2) = (at(n1_z2), at(n2_z2));
            let r1 = 2.0 * (n1.0 * ix + n1.1 * iz) * n1.1 - iz;
            let r2 = 2.0 * (n2.0 * ix + n2.1 * iz) * n2.1 - iz;
            if r1 >= 1e-5 && r2 >= 1e-5 {
                // Both lift the reflection: the shallower one is closer to the original.
                if r1 < r2 { n1 } else { n2 }
            } else if r1 > r2 {
                n1
            } else {
                n2
            }
        }
        (true, false) => at(n1_z2),
        (false, true) => at(n2_z2),
        (false, false) => return ng,
    };
    let out = (x * nx + ng * nz).normalize_or_zero();
    if out == Vec3::ZERO || !out.is_finite() {
        ng
    } else {
        out
    }
}

/// `hit`'s normal through the tangent-space normal map `map` (see
/// [`ShadingMaterial::shading_normal`]); the hit's own normal without a map or a usable tangent.
fn mapped_normal(
    map: Option<NormalTexture>,
    hit: &SurfaceHit,
    wo: Vec3,
    coords: &TexCoords,
    mips: &[MipChain],
) -> Vec3 {
    let (Some(map), Some(tangent)) = (map, hit.tangent) else {
        return hit.shading_normal;
    };
    // The map is defined in the frame of the front face.
    let side = if hit.front_face { 1.0 } else { -1.0 };
    let n = hit.shading_normal * side;
    let t = (tangent.truncate() - n * n.dot(tangent.truncate())).normalize_or_zero();
    if t == Vec3::ZERO {
        return hit.shading_normal;
    }
    let b = n.cross(t) * tangent.w;
    let c = read(mips, &map.texture, coords) * 2.0 - Vec3::ONE;
    let local = Vec3::new(c.x * map.scale, c.y * map.scale, c.z);
    let mapped = (t * local.x + b * local.y + n * local.z).normalize_or_zero() * side;
    if mapped == Vec3::ZERO || !mapped.is_finite() {
        return hit.shading_normal;
    }
    ensure_valid_reflection(hit.geometric_normal, wo, mapped)
}

/// A texture's alpha; opaque when the pyramid is missing.
#[inline]
fn read_alpha(mips: &[MipChain], tref: &TextureRef, coords: &TexCoords) -> f32 {
    mips.get(tref.texture as usize)
        .map_or(1.0, |chain| chain.lookup_alpha(tref, coords))
}

/// A texture lookup; white when the pyramid is missing.
#[inline]
fn read(mips: &[MipChain], tref: &TextureRef, coords: &TexCoords) -> Vec3 {
    mips.get(tref.texture as usize)
        .map_or(Vec3::ONE, |chain| chain.lookup(tref, coords))
}

/// The share of light a clear coat of `weight` reflects at incidence cosine `cos` (glTF
/// `KHR_materials_clearcoat`: weight × Schlick's Fresnel of F0 = 0.04); the layers under it
/// get the rest.
#[inline]
pub(crate) fn coat_reflectance(weight: f32, cos: f32) -> f32 {
    weight * schlick(Vec3::splat(COAT_F0), cos.max(0.0)).x
}

/// The share of light a sheen of `color` and α `alpha` takes at incidence cosine `cos`, which
/// the layers under it do not get (glTF `KHR_materials_sheen`'s albedo scaling:
/// max(colour) × the sheen lobe's directional albedo). The sheen reflects its colour times
/// that albedo.
#[inline]
fn sheen_cover(color: Vec3, alpha: f32, cos: f32) -> f32 {
    color.max_element() * super::sheen::albedo(cos.max(0.0), alpha)
}

/// The scattering lobes at one hit.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Bsdf {
    /// Lambertian albedo ρ_d (already weighted by the non-metal, non-transmitted fraction).
    pub(crate) diffuse: Vec3,
    /// GGX Fresnel reflectance at normal incidence (zero without a glossy lobe) …
    specular_f0: Vec3,
    /// … and at grazing incidence (Schlick's f90).
    specular_f90: f32,
    /// GGX α = roughness².
    pub(crate) alpha: f32,
    pub(super) has_glossy: bool,
    /// Trace reflection rays through the glossy lobe (glossy-class materials only).
    pub(super) trace_glossy: bool,
    /// Perfect mirror reflectance.
    pub(crate) mirror: Option<Vec3>,
    /// Weight of the dielectric (Fresnel reflection + refraction).
    pub(crate) transmission: f32,
    /// GGX α of the dielectric's microfacets (glTF: roughness²); 0: a smooth interface.
    pub(crate) transmission_alpha: f32,
    pub(crate) ior: f32,
    pub(crate) transmission_color: Vec3,
    /// The clear coat over everything else, once [`Bsdf::with_coat`] has laid it on.
    pub(crate) coat: Option<Coat>,
    /// The sheen over the base, once [`Bsdf::with_sheen`] has laid it on.
    pub(crate) sheen: Option<Sheen>,
}

/// A sheen layer (`KHR_materials_sheen`): the Charlie lobe of `color` and α over the base,
/// whose lobes keep 1 − max(color)·E(n·wo) of the light (the extension's albedo scaling,
/// for the view direction).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Sheen {
    pub(crate) color: Vec3,
    pub(crate) alpha: f32,
}

/// A clear coat (`KHR_materials_clearcoat`, as the extension defines it): a GGX layer of IOR
/// 1.5 that reflects `reflectance` = weight × Schlick(0.04, n_c·wo) of the light and passes the
/// rest to the layers below (whose lobes are scaled by 1 − `reflectance`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Coat {
    pub(crate) reflectance: f32,
    pub(crate) alpha: f32,
    /// The coat's unit normal (the interpolated normal: the base's normal map is under it).
    pub(crate) normal: Vec3,
    /// Trace the coat's reflection (smooth coats); otherwise it is only evaluated.
    pub(crate) traced: bool,
}

impl Bsdf {
    /// The BSDF under a clear coat of `weight` and GGX `alpha` with unit normal `normal`, seen
    /// from `wo`.
    pub(super) fn with_coat(mut self, weight: f32, alpha: f32, normal: Vec3, wo: Vec3) -> Bsdf {
        let reflectance = coat_reflectance(weight, normal.dot(wo));
        let under = 1.0 - reflectance;
        self.diffuse *= under;
        self.specular_f0 *= under;
        self.specular_f90 *= under;
        self.transmission *= under;
        if let Some(m) = self.mirror.as_mut() {
            *m *= under;
        }
        if let Some(sheen) = self.sheen.as_mut() {
            sheen.color *= under;
        }
        self.coat = Some(Coat {
            reflectance,
            alpha,
            normal,
            traced: alpha < COAT_TRACED_ALPHA,
        });
        self
    }

    /// The BSDF under a sheen of `color` and α `alpha` (lay it on before a clear coat, which
    /// lies over it), shading normal `n`, seen from `wo`.
    pub(super) fn with_sheen(mut self, color: Vec3, alpha: f32, n: Vec3, wo: Vec3) -> Bsdf {
        let under = 1.0 - sheen_cover(color, alpha, n.dot(wo));
        self.diffuse *= under;
        self.specular_f0 *= under;
        self.specular_f90 *= under;
        self.transmission *= under;
        if let Some(m) = self.mirror.as_mut() {
            *m *= under;
        }
        self.sheen = Some(Sheen { color, alpha });
        self
    }

    /// The coat's reflection weight f·cos/pdf through microfacet normal `h` sampled with pdf
    /// D(h)(n_c·h), and the reflected direction.
    pub(super) fn coat_sample_weight(&self, coat: &Coat, wo: Vec3, h: Vec3) -> (Vec3, f32) {
        let n = coat.normal;
        let wi = (2.0 * wo.dot(h)) * h - wo;
        let (cos_i, cos_o, cos_h, o_h) = (n.dot(wi), n.dot(wo), n.dot(h), wo.dot(h));
        if cos_i <= 0.0 || cos_o <= 0.0 || cos_h <= 0.0 || o_h <= 0.0 {
            return (wi, 0.0);
        }
        let g = smith_g2(cos_o, cos_i, coat.alpha);
        (wi, coat.reflectance * g * o_h / (cos_o * cos_h))
    }

    /// Does the BSDF respond to light from a direction (diffuse or glossy lobe)?
    pub(super) fn has_non_delta(&self) -> bool {
        self.diffuse.max_element() > 0.0
            || (self.has_glossy && self.specular_f0.max_element() > 0.0)
            || self.coat.is_some_and(|c| !c.traced)
            || self.sheen.is_some()
    }

    /// BRDF value f(wo, wi) of the non-delta lobes, sr⁻¹. `n` is the unit shading normal on the
    /// side of `wo`; both directions point away from the surface.
    #[inline]
    pub(crate) fn eval(&self, n: Vec3, wo: Vec3, wi: Vec3) -> Vec3 {
        let (d, g) = self.eval_parts(n, wo, wi);
        d + g
    }

    /// The layers that are evaluated but never sampled by a traced ray — an untraced clear
    /// coat and a sheen — as their part of the glossy lobe, sr⁻¹ (kept out of MIS weights).
    #[inline]
    pub(super) fn eval_unsampled_layers(&self, n: Vec3, wo: Vec3, wi: Vec3) -> Vec3 {
        let mut f = Vec3::ZERO;
        if let Some(sheen) = self.sheen {
            let h = (wi + wo).normalize_or_zero();
            if h != Vec3::ZERO {
                let b = super::sheen::brdf(n.dot(wi), n.dot(wo), n.dot(h), sheen.alpha);
                f += sheen.color * b;
            }
        }
        f + self.eval_coat(wo, wi)
    }

    /// The evaluated (untraced) clear coat's part of the glossy lobe, sr⁻¹.
    #[inline]
    fn eval_coat(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        let Some(coat) = self.coat.filter(|c| !c.traced) else {
            return Vec3::ZERO;
        };
        let (ci, co) = (coat.normal.dot(wi), coat.normal.dot(wo));
        let h = (wi + wo).normalize_or_zero();
        if ci <= 0.0 || co <= 0.0 || h == Vec3::ZERO {
            return Vec3::ZERO;
        }
        let d = ggx_d(coat.normal.dot(h).max(0.0), coat.alpha);
        let g = smith_g2(co, ci, coat.alpha);
        Vec3::splat(coat.reflectance * d * g / (4.0 * co * ci))
    }

    /// The diffuse and glossy parts of [`Bsdf::eval`] separately (the glossy part includes the
    /// evaluated layers, [`Bsdf::eval_unsampled_layers`]).
    #[inline]
    pub(super) fn eval_parts(&self, n: Vec3, wo: Vec3, wi: Vec3) -> (Vec3, Vec3) {
        let cos_i = n.dot(wi);
        let cos_o = n.dot(wo);
        if cos_i <= 0.0 || cos_o <= 0.0 {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        let diffuse = self.diffuse * FRAC_1_PI;
        let mut glossy = self.eval_unsampled_layers(n, wo, wi);
        if self.has_glossy {
            let h = (wi + wo).normalize_or_zero();
            if h != Vec3::ZERO {
                let cos_h = n.dot(h).max(0.0);
                let d = ggx_d(cos_h, self.alpha);
                let g = smith_g2(cos_o, cos_i, self.alpha);
                let fr = schlick_f90(self.specular_f0, self.specular_f90, wo.dot(h).max(0.0));
                glossy += fr * (d * g / (4.0 * cos_o * cos_i));
            }
        }
        (diffuse, glossy)
    }

    /// Solid-angle density of sampling `wi` through the glossy lobe (half vectors distributed
    /// as D(h)·(n·h)).
    #[inline]
    pub(super) fn glossy_pdf(&self, n: Vec3, wo: Vec3, wi: Vec3) -> f32 {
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
    pub(super) fn glossy_sample_weight(&self, n: Vec3, wo: Vec3, h: Vec3) -> (Vec3, Vec3) {
        let wi = (2.0 * wo.dot(h)) * h - wo;
        let cos_i = n.dot(wi);
        let cos_o = n.dot(wo);
        let cos_h = n.dot(h);
        let o_h = wo.dot(h);
        if cos_i <= 0.0 || cos_o <= 0.0 || cos_h <= 0.0 || o_h <= 0.0 {
            return (wi, Vec3::ZERO);
        }
        let g = smith_g2(cos_o, cos_i, self.alpha);
        let fr = schlick_f90(self.specular_f0, self.specular_f90, o_h);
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

/// Schlick's Fresnel with reflectance `f0` at normal and `f90` at grazing incidence.
#[inline]
fn schlick_f90(f0: Vec3, f90: f32, cos: f32) -> Vec3 {
    let m = (1.0 - cos).clamp(0.0, 1.0);
    let m5 = m * m * m * m * m;
    f0 + (Vec3::splat(f90) - f0) * m5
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
pub(super) fn fresnel_dielectric(cos_i: f32, eta: f32) -> (f32, f32) {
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
pub(super) fn refract(wo: Vec3, n: Vec3, eta: f32, cos_t: f32) -> Vec3 {
    let cos_i = n.dot(wo);
    (-wo * eta + n * (eta * cos_i - cos_t)).normalize_or(-n)
}

/// Mirror `wo` about unit `n`.
#[inline]
pub(crate) fn reflect(wo: Vec3, n: Vec3) -> Vec3 {
    (2.0 * n.dot(wo)) * n - wo
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_valid_reflection_normal_keeps_the_reflection_above_the_surface() {
        let ng = Vec3::Z;
        // A normal that already reflects upwards is kept.
        let wo = Vec3::new(0.0, 0.6, 0.8);
        let n = Vec3::new(0.0, 0.1, 1.0).normalize();
        assert_eq!(ensure_valid_reflection(ng, wo, n), n);
        // Tilted far away from the viewer: the reflection would go into the surface.
        for tilt in [50f32, 70.0, 89.0] {
            let t = tilt.to_radians();
            let n = Vec3::new(0.0, -t.sin(), t.cos());
            let wo = Vec3::new(0.0, 0.8, 0.6);
            assert!(reflect(wo, n).dot(ng) < 0.0, "the case under test");
            let fixed = ensure_valid_reflection(ng, wo, n);
            assert!((fixed.length() - 1.0).abs() < 1e-5);
            let r = reflect(wo, fixed);
            assert!(r.dot(ng) >= 0.0099, "tilt {tilt}: reflection {r}");
            // Rotated towards ng in the plane of n and ng, not beyond it.
            assert!(fixed.x.abs() < 1e-6 && fixed.y <= 0.0, "{fixed}");
        }
    }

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
        let b = sm.bsdf(None, &[]);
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
        let b = sm.bsdf(None, &[]);
        assert!(!b.has_glossy);
        assert_eq!(b.diffuse, Vec3::new(0.9, 0.6, 0.3));
    }

    /// An evaluated (rough) coat over a glossy base adds its lobe to the base's, which it
    /// dims by 1 − R: neither replaces the other.
    #[test]
    fn a_rough_coat_adds_to_a_glossy_base() {
        let m = Material {
            base_color: [0.9; 3],
            metallic: 1.0,
            roughness: 0.3,
            ..Default::default()
        };
        let (n, wo) = (Vec3::Z, Vec3::new(0.3, 0.0, 0.95).normalize());
        let wi = Vec3::new(-0.4, 0.1, 0.9).normalize();
        let base = ShadingMaterial::new(&m, &[]).bsdf(None, &[]);
        let coated = base.with_coat(1.0, 0.5, n, wo);
        let coat = coated.eval_unsampled_layers(n, wo, wi);
        assert!(coat.max_element() > 0.0);
        let under = 1.0 - coated.coat.unwrap().reflectance;
        let expected = base.eval_parts(n, wo, wi).1 * under + coat;
        let got = coated.eval_parts(n, wo, wi).1;
        assert!(
            (got - expected).abs().max_element() < 1e-5,
            "{got} vs {expected}"
        );
    }

    #[test]
    fn ggx_reciprocity_and_energy_bound() {
        let m = Material {
            base_color: [0.9, 0.9, 0.9],
            metallic: 1.0,
            roughness: 0.3,
            ..Default::default()
        };
        let b = ShadingMaterial::new(&m, &[]).bsdf(None, &[]);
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
