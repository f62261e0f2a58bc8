//! The photon tracing kernel (docs/render-spec.md A2): photons from the frame's emitter table, traced
//! through the posed scene with diffuse, mirror, glossy (GGX) and dielectric (Fresnel) events
//! chosen by luminance (Russian roulette), each deposit bucketed into the lighting-mesh element
//! under the hit by its barycentric corner weights; the photon is discarded right after.

use std::f64::consts::PI;

use std::sync::Arc;

use glam::{DVec3, Vec2, Vec3};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::rng::{Pcg32, derive_seed};
use glimpse_common::scene::{Material, Scene};
use rayon::prelude::*;

use super::accel::{AccelChoice, Hit, RayCast, SharedAccelCaster};
use super::accum::{BatchRecord, ElemAccum, Tallies, add3, luminance, reduce_sparse};
use super::emit::{EmitterTable, basis, cosine_dir};
use super::mesh::LightingMesh;
use crate::render::environment::SharedEnvironment;
use crate::render::material::{ShadingMaterial, Texel};
use crate::render::texture::{MipChain, TexCoords};

/// Seed tag of photon batches (other purposes use other tags).
const TAG_PHOTON: u64 = 0x5048_4f54_4f4e_0001;

/// Settings of the photon kernel.
#[derive(Clone, Debug)]
pub struct PhotonSettings {
    pub job_seed: u64,
    /// Photons per batch (B).
    pub batch_size: u32,
    /// Surface interactions after which a photon stops (tallied `truncated`).
    pub max_depth: u32,
    /// Also bucket first hits (direct lighting) into the direct-diagnostic accumulators.
    pub deposit_direct: bool,
}

impl Default for PhotonSettings {
    fn default() -> Self {
        PhotonSettings {
            job_seed: 0,
            batch_size: 1000,
            max_depth: 16,
            deposit_direct: false,
        }
    }
}

/// The RNG of one batch: seeded from (job seed, frame), streamed by the batch index.
fn batch_rng(job_seed: u64, frame: u32, batch: u32) -> Pcg32 {
    Pcg32::new(
        derive_seed(&[TAG_PHOTON, job_seed, frame as u64]),
        batch as u64,
    )
}

/// How a material scatters photons: the renderer's material model (`render::material`) reduced
/// to the albedo of each lobe at the incidence angle, and each lobe's direction distribution.
#[derive(Clone, Copy, Debug, PartialEq)]
struct SurfaceModel {
    pub(crate) base: [f64; 3],
    pub(crate) metallic: f64,
    pub(crate) transmission: f64,
    pub(crate) transmission_color: [f64; 3],
    pub(crate) ior: f64,
    /// The dielectric layer's Fresnel reflectance at normal incidence, per channel, and at
    /// grazing incidence (`KHR_materials_ior`, `KHR_materials_specular`; the renderer's).
    pub(crate) f0: [f64; 3],
    pub(crate) f90: f64,
    /// Transmitted photons go straight through (`Material::thin_walled`).
    pub(crate) thin_walled: bool,
    /// Absorption inside the solid, m⁻¹ (`Material::attenuation`).
    pub(crate) attenuation: [f64; 3],
    /// GGX α (= roughness²); `None`: a perfect mirror lobe.
    pub(crate) alpha: Option<f64>,
    /// GGX α of the transmission lobe (glTF: roughness²); `None`: a smooth interface.
    pub(crate) transmission_alpha: Option<f64>,
    /// Whether transmission is as rough as the surface (glTF; OBJ glass is smooth).
    rough_transmission: bool,
    /// A clear coat over everything: its weight and GGX α (`KHR_materials_clearcoat`).
    pub(crate) coat: Option<(f64, f64)>,
    /// A sheen on the base, under any coat: its colour and α (`KHR_materials_sheen`).
    pub(crate) sheen: Option<([f64; 3], f64)>,
    pub(crate) kind: SurfaceKind,
    pub(crate) double_sided: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SurfaceKind {
    /// Pure Lambertian (an OBJ rough dielectric: the class `Diffuse` with no metal).
    Lambert,
    /// A perfect mirror (`Material::mirror`).
    Mirror,
    /// A dielectric layer (Fresnel-weighted GGX or mirror reflection) over a diffuse base, a
    /// metal, or a transmitting dielectric: glTF's BRDF, and OBJ's glossy and glass materials.
    Layered,
}

/// What each lobe of a surface returns of the light arriving at one incidence angle, per
/// channel (their sum is at most 1).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Albedos {
    /// Scattered diffusely: the base's Lambertian lobe, and the sheen's reflection (played as
    /// diffuse: the sheen is a soft lobe and the photons only carry its energy onwards).
    pub(crate) diffuse: [f64; 3],
    /// Reflected by the base's glossy (GGX) or mirror lobe.
    pub(crate) specular: [f64; 3],
    /// Transmitted through the base.
    pub(crate) transmission: [f64; 3],
    /// Reflected by the clear coat (white, through the coat's own GGX lobe).
    pub(crate) coat: f64,
}

impl SurfaceModel {
    /// The model of `m` at its factors (no texture read).
    fn from_material(m: &Material) -> Self {
        Self::from_shading(&ShadingMaterial::new(m, &[]))
    }

    /// The model of the renderer's sanitised material at its factors.
    fn from_shading(m: &ShadingMaterial) -> Self {
        let kind = if m.mirror {
            SurfaceKind::Mirror
        } else if m.class_untextured() == glimpse_common::frame::MaterialClass::Diffuse
            && m.metallic == 0.0
            && m.transmission == 0.0
            && !m.gltf_brdf
        {
            SurfaceKind::Lambert
        } else {
            SurfaceKind::Layered
        };
        let model = SurfaceModel {
            base: if m.mirror {
                v3(m.mirror_color)
            } else {
                v3(m.base_color)
            },
            metallic: unit(m.metallic),
            transmission: unit(m.transmission),
            transmission_color: v3(m.transmission_color),
            ior: if m.ior.is_finite() && m.ior > 1.0 {
                m.ior as f64
            } else {
                1.5
            },
            f0: [0.0; 3],
            f90: 1.0,
            thin_walled: m.thin_walled,
            attenuation: m.attenuation.to_array().map(|a| {
                if a.is_nan() || a <= 0.0 {
                    0.0
                } else {
                    a as f64
                }
            }),
            alpha: None,
            transmission_alpha: None,
            // As the ray tracer: glTF transmission is rough, OBJ glass smooth.
            rough_transmission: m.gltf_brdf,
            coat: None,
            sheen: None,
            kind,
            double_sided: m.double_sided,
        };
        let mut model =
            model.with_layers(&m.factors(), m.coat_at(None, &[]), m.sheen_at(None, &[]));
        if m.mirror {
            model.base = v3(m.mirror_color);
        }
        model
    }

    /// This model at a point whose material reads `texel` (the renderer's reading of its
    /// textures there), with the clear coat and sheen found there: base colour, metalness,
    /// roughness, transmission and the dielectric layer's Fresnel from the texel, the
    /// transmitted tint by the base texture.
    pub(crate) fn textured(
        &self,
        texel: &Texel,
        coat: Option<(f32, f32)>,
        sheen: Option<(Vec3, f32)>,
    ) -> SurfaceModel {
        let mut m = self.with_layers(texel, coat, sheen);
        m.base = v3(texel.base);
        m.metallic = unit(texel.metallic);
        m.transmission = unit(texel.transmission);
        for (c, t) in m
            .transmission_color
            .iter_mut()
            .zip(texel.base_texture.to_array())
        {
            *c *= unit(t);
        }
        if m.kind == SurfaceKind::Lambert && (m.metallic > 0.0 || m.transmission > 0.0) {
            m.kind = SurfaceKind::Layered;
        }
        m
    }

    /// The roughness-dependent lobes, the dielectric layer's Fresnel, the coat and the sheen.
    fn with_layers(
        &self,
        texel: &Texel,
        coat: Option<(f32, f32)>,
        sheen: Option<(Vec3, f32)>,
    ) -> SurfaceModel {
        let mut m = *self;
        let roughness = unit(texel.roughness);
        m.alpha = (roughness >= 0.1).then_some((roughness * roughness).max(1e-4));
        m.transmission_alpha = (self.rough_transmission && roughness * roughness > 1e-3)
            .then_some(roughness * roughness);
        m.f0 = v3(texel.dielectric_f0);
        m.f90 = unit(texel.dielectric_f90);
        m.coat = coat
            .filter(|(w, a)| *w > 0.0 && a.is_finite())
            .map(|(w, a)| (unit(w), a.clamp(1e-4, 1.0) as f64));
        m.sheen = sheen
            .filter(|(c, a)| c.max_element() > 0.0 && a.is_finite())
            .map(|(c, a)| (v3(c), a.clamp(0.0, 1.0) as f64));
        if m.kind == SurfaceKind::Lambert && (m.coat.is_some() || m.sheen.is_some()) {
            m.kind = SurfaceKind::Layered;
        }
        m
    }

    /// Each lobe's albedo at a hit with incidence cosine `cos_i` (≥ 0), `entering` the
    /// surface from its front (or through a thin wall): the renderer's weights
    /// (`render::material::Bsdf`, with its sheen and clear coat) at that angle.
    fn albedos(&self, cos_i: f64, entering: bool) -> Albedos {
        let (mut d, mut s, mut t) = match self.kind {
            SurfaceKind::Lambert => (self.base, [0.0; 3], [0.0; 3]),
            SurfaceKind::Mirror => ([0.0; 3], self.base, [0.0; 3]),
            SurfaceKind::Layered => {
                let (eta_i, eta_t) = if entering {
                    (1.0, self.ior)
                } else {
                    (self.ior, 1.0)
                };
                // The interface of a transmitting base: Schlick by the IOR on the denser
                // side's cosine, total internal reflection → F = 1.
                let sin_t2 = (eta_i / eta_t).powi(2) * (1.0 - cos_i * cos_i).max(0.0);
                let c = if eta_i > eta_t {
                    (1.0 - sin_t2).max(0.0).sqrt()
                } else {
                    cos_i
                };
                let interface = if sin_t2 >= 1.0 {
                    1.0
                } else {
                    let f0 = ((self.ior - 1.0) / (self.ior + 1.0)).powi(2);
                    f0 + (1.0 - f0) * (1.0 - c).clamp(0.0, 1.0).powi(5)
                };
                // The opaque base's dielectric layer (its F0 and f90 from the specular
                // extension), seen from outside.
                let m5 = (1.0 - cos_i).clamp(0.0, 1.0).powi(5);
                let (m, tr) = (self.metallic, self.transmission);
                // The diffuse base keeps what the dielectric layer does not reflect (the
                // renderer's rule: 1 − max F0).
                let kept = 1.0 - self.f0.iter().copied().fold(0.0, f64::max);
                let mut d = [0.0; 3];
                let mut s = [0.0; 3];
                let mut t = [0.0; 3];
                for ch in 0..3 {
                    let layer = self.f0[ch] + (self.f90 - self.f0[ch]) * m5;
                    d[ch] = self.base[ch] * (1.0 - m) * (1.0 - tr) * kept;
                    s[ch] = m * self.base[ch] + (1.0 - m) * ((1.0 - tr) * layer + tr * interface);
                    t[ch] = (1.0 - m) * tr * (1.0 - interface) * self.transmission_color[ch];
                }
                (d, s, t)
            }
        };
        // The sheen lies on the base and the coat over both (the renderer's order): each
        // takes its share of the light, the layers under it get the rest.
        if let Some((color, alpha)) = self.sheen {
            let e = crate::render::sheen::albedo(cos_i as f32, alpha as f32) as f64;
            let under = 1.0 - color.iter().copied().fold(0.0, f64::max) * e;
            for ch in 0..3 {
                d[ch] = d[ch] * under + color[ch] * e;
                s[ch] *= under;
                t[ch] *= under;
            }
        }
        let mut coat = 0.0;
        if let Some((weight, _)) = self.coat {
            coat = crate::render::material::coat_reflectance(weight as f32, cos_i as f32) as f64;
            for ch in 0..3 {
                d[ch] *= 1.0 - coat;
                s[ch] *= 1.0 - coat;
                t[ch] *= 1.0 - coat;
            }
        }
        for ch in 0..3 {
            let under = d[ch] + s[ch] + t[ch];
            if under + coat > 1.0 {
                let k = (1.0 - coat) / under;
                d[ch] *= k;
                s[ch] *= k;
                t[ch] *= k;
            }
        }
        Albedos {
            diffuse: d,
            specular: s,
            transmission: t,
            coat,
        }
    }
}

fn unit(x: f32) -> f64 {
    if x.is_finite() {
        x.clamp(0.0, 1.0) as f64
    } else {
        0.0
    }
}

fn v3(c: Vec3) -> [f64; 3] {
    c.to_array().map(unit)
}

/// What a job's photon scenes share from frame to frame, built once per job: the environment
/// light and the texture pyramids (the renderer's, `render::texture`).
#[derive(Clone, Default)]
pub struct PhotonShared {
    pub environment: Option<SharedEnvironment>,
    pub mips: Arc<Vec<MipChain>>,
}

impl PhotonShared {
    /// For `scene` (any pose: poses share textures) lit as `settings` say.
    pub(crate) fn new(scene: &Scene, settings: &RenderSettings) -> Self {
        PhotonShared {
            environment: SharedEnvironment::new(scene.environment.as_ref(), settings),
            mips: Arc::new(scene.textures.par_iter().map(MipChain::build).collect()),
        }
    }
}

/// A material whose textures vary how it scatters: read per hit.
struct TexturedSurface {
    shading: ShadingMaterial,
}

/// One frame's scene as the photon tracer sees it: posed triangles in a BVH, per-triangle
/// geometry and material, and the emitter table.
pub struct PhotonScene {
    caster: Box<dyn RayCast>,
    tri_verts: Vec<[DVec3; 3]>,
    tri_normal: Vec<DVec3>,
    tri_surface: Vec<u32>,
    surfaces: Vec<SurfaceModel>,
    /// Per surface, its textures where they vary how it scatters.
    textured: Vec<Option<TexturedSurface>>,
    /// Per triangle, its corners' texture coordinates (sets 0 and 1) where its surface is
    /// textured, else empty.
    tri_uv: Vec<Option<[[Vec2; 3]; 2]>>,
    mips: Arc<Vec<MipChain>>,
    pub emitters: EmitterTable,
    /// Ray-origin offset ε = 1e-5·diag, metres.
    epsilon: f64,
}

impl PhotonScene {
    /// Build from a posed scene (world space at the frame's time) lit by its own emitters
    /// (its texture pyramids built here).
    pub fn build(scene: &Scene) -> Self {
        let shared = PhotonShared::new(scene, &RenderSettings::default());
        Self::build_with(scene, &shared, AccelChoice::default())
    }

    /// Build from a posed scene lit by its emitters and the job's `shared` environment, its
    /// textures read from `shared`'s pyramids.
    pub fn build_lit(scene: &Scene, shared: &PhotonShared) -> Self {
        Self::build_with(scene, shared, AccelChoice::default())
    }

    /// [`Self::build_lit`] with a choice of BVH layout.
    pub fn build_with(scene: &Scene, shared: &PhotonShared, accel: AccelChoice) -> Self {
        let mut tri_verts = Vec::with_capacity(scene.triangle_count());
        let mut tri_normal = Vec::with_capacity(scene.triangle_count());
        let mut tri_surface = Vec::with_capacity(scene.triangle_count());
        let mut surfaces: Vec<SurfaceModel> = scene
            .materials
            .iter()
            .map(SurfaceModel::from_material)
            .collect();
        let fallback = surfaces.len() as u32;
        surfaces.push(SurfaceModel::from_material(&Material::default()));
        // Textures are read where the pyramids are there for them (the shared ones are the
        // scene's own).
        let has_pyramids = shared.mips.len() == scene.textures.len();
        let mut textured: Vec<Option<TexturedSurface>> = scene
            .materials
            .iter()
            .map(|m| {
                let shading = ShadingMaterial::new(m, &scene.textures);
                (has_pyramids && shading.scatters_by_texture())
                    .then_some(TexturedSurface { shading })
            })
            .collect();
        textured.push(None);
        let mut tri_uv = Vec::new();
        let any_textured = textured.iter().any(Option::is_some);
        for m in &scene.meshes {
            let s = if (m.material as usize) < scene.materials.len() {
                m.material
            } else {
                fallback
            };
            let reads = any_textured && textured[s as usize].is_some();
            for t in &m.indices {
                let pd = super::mesh::source_triangle(m, t);
                tri_normal.push((pd[1] - pd[0]).cross(pd[2] - pd[0]).normalize_or_zero());
                tri_verts.push(pd);
                tri_surface.push(s);
                if any_textured {
                    let corners = |set: Option<&Vec<Vec2>>| {
                        t.map(|i| {
                            set.and_then(|uv| uv.get(i as usize))
                                .copied()
                                .unwrap_or(Vec2::ZERO)
                        })
                    };
                    tri_uv.push(reads.then(|| [corners(m.uvs.as_ref()), corners(m.uvs1.as_ref())]));
                }
            }
        }
        let (centre, radius) = super::emit::bounding_sphere(scene);
        let diag = 2.0 * radius;
        PhotonScene {
            caster: Box::new(SharedAccelCaster::build(scene, tri_verts.clone(), accel)),
            tri_verts,
            tri_normal,
            tri_surface,
            surfaces,
            textured,
            tri_uv,
            mips: shared.mips.clone(),
            emitters: EmitterTable::build(scene, shared.environment.as_ref(), centre, radius),
            epsilon: 1e-5 * diag,
        }
    }

    /// The surface model of triangle `tri` at barycentrics `(b1, b2)`: its material's, with
    /// base colour, metalness, roughness and transmission read from their textures where it
    /// has them (full-resolution bilinear lookups: photons land at random points, so their
    /// mean is the texture's mean over the surface).
    fn surface_at(&self, tri: usize, b1: f64, b2: f64) -> SurfaceModel {
        let s = self.tri_surface[tri] as usize;
        let model = self.surfaces[s];
        let (Some(textured), Some(Some(uv))) = (&self.textured[s], self.tri_uv.get(tri)) else {
            return model;
        };
        let (b1, b2) = (b1 as f32, b2 as f32);
        let at = |c: &[Vec2; 3]| c[0] * (1.0 - b1 - b2) + c[1] * b1 + c[2] * b2;
        let coords = TexCoords::sharp([at(&uv[0]), at(&uv[1])]);
        let shading = &textured.shading;
        model.textured(
            &shading.texel(&coords, &self.mips),
            shading.coat_at(Some(&coords), &self.mips),
            shading.sheen_at(Some(&coords), &self.mips),
        )
    }
}

fn mul3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

fn scale3(a: [f64; 3], k: f64) -> [f64; 3] {
    a.map(|x| x * k)
}

fn reflect(d: DVec3, n: DVec3) -> DVec3 {
    d - n * (2.0 * d.dot(n))
}

/// GGX D(h)·cosθ_h sampling of a half vector about `n`.
fn ggx_half(n: DVec3, alpha: f64, u1: f64, u2: f64) -> DVec3 {
    let tan2 = alpha * alpha * u1 / (1.0 - u1).max(1e-12);
    let cos_t = 1.0 / (1.0 + tan2).sqrt();
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let phi = 2.0 * PI * u2;
    let (t, b) = basis(n);
    (t * (sin_t * phi.cos()) + b * (sin_t * phi.sin()) + n * cos_t).normalize()
}

/// A reflection of the photon travelling along `dir` through a GGX microfacet of `alpha`
/// about `n` (on the incident side): the direction and the weight G·(v·h)/((n·v)(n·h)) of
/// sampling h ∝ D(h)(n·h); `None` when it would leave below the surface (absorbed).
fn ggx_reflection(dir: DVec3, n: DVec3, alpha: f64, rng: &mut Pcg32) -> Option<(DVec3, f64)> {
    let h = ggx_half(n, alpha, rng.next_f64(), rng.next_f64());
    let wo = -dir;
    let wi = reflect(dir, h);
    let (nv, nl, nh, vh) = (n.dot(wo), n.dot(wi), n.dot(h), wo.dot(h));
    if nl <= 0.0 || nv <= 0.0 || nh <= 0.0 || vh <= 0.0 {
        return None;
    }
    let g = smith_g1(nv, alpha) * smith_g1(nl, alpha);
    Some((wi, g * vh / (nv * nh)))
}

fn smith_g1(n_dot: f64, alpha: f64) -> f64 {
    let c2 = n_dot * n_dot;
    let tan2 = (1.0 - c2).max(0.0) / c2.max(1e-12);
    2.0 / (1.0 + (1.0 + alpha * alpha * tan2).sqrt())
}

/// Trace one batch of one frame. A pure function of its inputs.
pub fn trace_batch(
    scene: &PhotonScene,
    mesh: &LightingMesh,
    settings: &PhotonSettings,
    frame: u32,
    batch: u32,
) -> BatchRecord {
    let mut rec = BatchRecord {
        frame,
        batch,
        photons: settings.batch_size,
        phi_y: scene.emitters.phi_y,
        ..Default::default()
    };
    if scene.emitters.phi_y <= 0.0 || scene.emitters.emitters.is_empty() {
        return rec;
    }
    let mut rng = batch_rng(settings.job_seed, frame, batch);
    let tracer = BatchTracer {
        scene,
        mesh,
        settings,
    };
    let mut deposits = Deposits::default();
    let t = &mut rec.tallies;
    for _ in 0..settings.batch_size {
        tracer.trace_photon(&mut rng, t, &mut deposits);
    }
    rec.indirect = reduce_sparse(deposits.indirect);
    rec.direct = reduce_sparse(deposits.direct);
    rec
}

/// What every photon of a batch is traced against.
struct BatchTracer<'a> {
    scene: &'a PhotonScene,
    mesh: &'a LightingMesh,
    settings: &'a PhotonSettings,
}

/// A batch's deposits so far, per element (reduced once, at the end of the batch).
#[derive(Default)]
struct Deposits {
    indirect: Vec<(u32, ElemAccum)>,
    direct: Vec<(u32, ElemAccum)>,
}

/// A photon in flight: its weight, where and which way it leaves, and the surface
/// interactions it has had.
struct Photon {
    beta: [f64; 3],
    origin: DVec3,
    dir: DVec3,
    depth: u32,
}

/// A photon's hit on a surface: the surface model there and the geometry its events need.
struct Interaction {
    hit: Hit,
    surf: SurfaceModel,
    /// The hit point.
    x: DVec3,
    /// The geometric normal facing the incident side.
    n_in: DVec3,
    cos_i: f64,
    /// The photon arrives on the front side.
    front: bool,
    /// The photon goes from air into the surface's material.
    entering: bool,
}

/// Where an event sends the photon: its new direction and weight, the normal its origin is
/// offset along, and whether the event was a microfacet one (whose weight is not
/// renormalised).
struct Scatter {
    dir: DVec3,
    beta: [f64; 3],
    offset_n: DVec3,
    microfacet: bool,
}

impl BatchTracer<'_> {
    /// One photon from emission until it is absorbed, escapes or reaches the depth limit.
    #[inline]
    fn trace_photon(&self, rng: &mut Pcg32, t: &mut Tallies, deposits: &mut Deposits) {
        let (scene, settings) = (self.scene, self.settings);
        let eps = scene.epsilon;
        let e = scene.emitters.emit(rng);
        add3(&mut t.emitted, e.beta);
        let mut p = Photon {
            beta: e.beta,
            origin: e.origin + e.normal * eps,
            dir: e.dir,
            depth: 0,
        };
        loop {
            if luminance(p.beta) <= 0.0 {
                break;
            }
            let Some(hit) = scene.caster.closest(
                Vec3::new(p.origin.x as f32, p.origin.y as f32, p.origin.z as f32),
                Vec3::new(p.dir.x as f32, p.dir.y as f32, p.dir.z as f32),
                f32::INFINITY,
            ) else {
                add3(&mut t.escaped, p.beta);
                break;
            };
            let at = self.interaction(hit, p.dir);
            if !at.front && at.surf.attenuation != [0.0; 3] && !survive_inside(&mut p, &at, rng, t)
            {
                break;
            }
            let albedos = at.surf.albedos(at.cos_i, at.entering);
            let (rd, rs, rt, rc) = (
                albedos.diffuse,
                albedos.specular,
                albedos.transmission,
                albedos.coat,
            );
            // 1. Deposit.
            if luminance(rd) > 0.0 {
                self.deposit(&at, &p, t, deposits);
            }
            // Expected absorption at this interaction.
            let mut absorbed = [0.0; 3];
            for ch in 0..3 {
                absorbed[ch] = p.beta[ch] * (1.0 - rd[ch] - rs[ch] - rt[ch] - rc).max(0.0);
            }
            add3(&mut t.absorbed_expected, absorbed);
            // 2. Choose an event by luminance.
            let Some(event) = scatter(&p, &at, &albedos, rng) else {
                break;
            };
            // Renormalise (not after microfacet events, whose weight may drift by design).
            p.beta = if event.microfacet {
                event.beta
            } else {
                let y = luminance(event.beta);
                if y > 0.0 {
                    scale3(event.beta, 1.0 / y)
                } else {
                    event.beta
                }
            };
            p.depth += 1;
            if p.depth >= settings.max_depth {
                add3(&mut t.truncated, p.beta);
                break;
            }
            p.origin = at.x + event.offset_n * eps;
            p.dir = event.dir;
        }
    }

    /// The surface and geometry at `hit` of a photon travelling along `dir`.
    #[inline]
    fn interaction(&self, hit: Hit, dir: DVec3) -> Interaction {
        let scene = self.scene;
        let tri = hit.tri as usize;
        let ng = scene.tri_normal[tri];
        let surf = scene.surface_at(tri, hit.b1 as f64, hit.b2 as f64);
        let cos_g = dir.dot(ng);
        let front = cos_g < 0.0;
        // Hit point from the barycentrics (more accurate than origin + t·dir).
        let v = &scene.tri_verts[tri];
        let (b1, b2) = (hit.b1 as f64, hit.b2 as f64);
        let x = v[0] + (v[1] - v[0]) * b1 + (v[2] - v[0]) * b2;
        let n_in = if front { ng } else { -ng }; // facing the incident side
        let cos_i = cos_g.abs();
        // A thin wall has air on both sides.
        let entering = front || surf.thin_walled;
        Interaction {
            hit,
            surf,
            x,
            n_in,
            cos_i,
            front,
            entering,
        }
    }

    /// Bucket the photon's weight into the element under the hit (indirect after the first
    /// bounce; direct only when asked for), or tally why it is not.
    #[inline]
    fn deposit(&self, at: &Interaction, p: &Photon, t: &mut Tallies, deposits: &mut Deposits) {
        let (mesh, settings) = (self.mesh, self.settings);
        let (beta, depth, hit) = (p.beta, p.depth, &at.hit);
        if at.front || at.surf.double_sided {
            if depth >= 1 || settings.deposit_direct {
                let (elem, w) = mesh.locate(hit.tri, hit.b1, hit.b2);
                if mesh.elem_area[elem as usize] > 0.0 {
                    let mut a = ElemAccum::default();
                    a.deposit(beta, w);
                    if depth >= 1 {
                        deposits.indirect.push((elem, a));
                        add3(&mut t.deposited_indirect, beta);
                    } else {
                        deposits.direct.push((elem, a));
                        add3(&mut t.deposited_direct, beta);
                    }
                } else {
                    add3(&mut t.lost, beta);
                }
            }
        } else {
            add3(&mut t.backface, beta);
        }
    }
}

/// Leaving a solid: Beer–Lambert over the distance crossed inside it, played as Russian
/// roulette like every other absorption here (the survivor's weight is renormalised, so the
/// light lost is the photons lost). `false`: absorbed.
#[inline]
fn survive_inside(p: &mut Photon, at: &Interaction, rng: &mut Pcg32, t: &mut Tallies) -> bool {
    let beta = p.beta;
    let d = (at.x - p.origin).length();
    let mut kept = beta;
    let mut absorbed = [0.0; 3];
    for ch in 0..3 {
        kept[ch] = beta[ch] * (-at.surf.attenuation[ch] * d).exp();
        absorbed[ch] = beta[ch] - kept[ch];
    }
    add3(&mut t.absorbed_expected, absorbed);
    let survive = luminance(kept) / luminance(beta);
    if rng.next_f64() >= survive {
        return false;
    }
    p.beta = scale3(kept, 1.0 / survive);
    true
}

/// The event at an interaction, chosen by luminance among the lobes' albedos: diffuse,
/// specular, clear coat, transmission; `None`: absorbed.
#[inline]
fn scatter(p: &Photon, at: &Interaction, albedos: &Albedos, rng: &mut Pcg32) -> Option<Scatter> {
    let (beta, dir, n_in, surf) = (p.beta, p.dir, at.n_in, &at.surf);
    let (rd, rs, rt, rc) = (
        albedos.diffuse,
        albedos.specular,
        albedos.transmission,
        albedos.coat,
    );
    let yb = luminance(beta);
    let pd = luminance(mul3(beta, rd)) / yb;
    let ps = luminance(mul3(beta, rs)) / yb;
    let pt = luminance(mul3(beta, rt)) / yb;
    let pc = rc;
    let sum = pd + ps + pt + pc;
    let (pd, ps, pt, pc) = if sum > 1.0 {
        (pd / sum, ps / sum, pt / sum, pc / sum)
    } else {
        (pd, ps, pt, pc)
    };
    let u = rng.next_f64();
    let (new_dir, new_beta, offset_n) = if u < pd {
        let b = scale3(mul3(beta, rd), 1.0 / pd);
        (cosine_dir(n_in, rng.next_f64(), rng.next_f64()), b, n_in)
    } else if u < pd + ps {
        let b = scale3(mul3(beta, rs), 1.0 / ps);
        match surf.alpha.filter(|_| surf.kind == SurfaceKind::Layered) {
            None => (reflect(dir, n_in), b, n_in),
            Some(alpha) => {
                // Sampled below the surface: the lobe absorbs it.
                let (wi, k) = ggx_reflection(dir, n_in, alpha, rng)?;
                (wi, scale3(b, k), n_in)
            }
        }
    } else if u < pd + ps + pc {
        // The clear coat: white, through its own GGX lobe.
        let b = scale3(beta, rc / pc);
        let alpha = surf.coat.map_or(1e-4, |(_, a)| a);
        let (wi, k) = ggx_reflection(dir, n_in, alpha, rng)?;
        (wi, scale3(b, k), n_in)
    } else if u < pd + ps + pc + pt {
        let b = scale3(mul3(beta, rt), 1.0 / pt);
        transmit(dir, at, b, rng)?
    } else {
        return None; // absorbed
    };
    let microfacet = surf.kind == SurfaceKind::Layered
        && ((surf.alpha.is_some() && u >= pd && u < pd + ps)
            || (u >= pd + ps && u < pd + ps + pc)
            || (surf.transmission_alpha.is_some() && u >= pd + ps + pc));
    Some(Scatter {
        dir: new_dir,
        beta: new_beta,
        offset_n,
        microfacet,
    })
}

/// A transmission event of a photon travelling along `dir` with weight `b` (already the
/// event's): the refracted (or, past the critical angle, reflected) direction, its weight,
/// and the side it leaves on; `None`: the rough lobe absorbs it.
#[inline]
fn transmit(
    dir: DVec3,
    at: &Interaction,
    b: [f64; 3],
    rng: &mut Pcg32,
) -> Option<(DVec3, [f64; 3], DVec3)> {
    let (surf, n_in, cos_i) = (&at.surf, at.n_in, at.cos_i);
    let eta = if at.entering {
        1.0 / surf.ior
    } else {
        surf.ior
    };
    // Through one GGX microfacet normal when rough (the ray tracer's model); the
    // event's probability already holds the interface's Fresnel.
    let (m, weight) = match surf.transmission_alpha {
        None => (n_in, 1.0),
        Some(alpha) => {
            let m = ggx_half(n_in, alpha, rng.next_f64(), rng.next_f64());
            let (nv, nm, vm) = (cos_i, n_in.dot(m), -dir.dot(m));
            if nm <= 0.0 || vm <= 0.0 {
                return None; // a facet turned away: the lobe absorbs it
            }
            (m, vm / (nv.max(1e-12) * nm))
        }
    };
    let c = -dir.dot(m);
    let k = 1.0 - eta * eta * (1.0 - c * c);
    let (d, side) = if surf.thin_walled && surf.transmission_alpha.is_none() {
        (dir, -n_in)
    } else if surf.thin_walled {
        let r = reflect(dir, m);
        (r - n_in * (2.0 * r.dot(n_in)), -n_in)
    } else if k < 0.0 {
        (reflect(dir, m), n_in)
    } else {
        ((dir * eta + m * (eta * c - k.sqrt())).normalize(), -n_in)
    };
    match surf.transmission_alpha {
        None => Some((d, b, side)),
        Some(alpha) => {
            if d.dot(side) <= 0.0 {
                return None; // left on the wrong side of the surface: absorbed
            }
            let g = smith_g1(cos_i, alpha) * smith_g1(d.dot(n_in).abs(), alpha);
            Some((d, scale3(b, g * weight), side))
        }
    }
}

/// Trace batches `batches` of one frame on the current rayon pool; records come back in
/// ascending batch order.
pub fn trace_batches(
    scene: &PhotonScene,
    mesh: &LightingMesh,
    settings: &PhotonSettings,
    frame: u32,
    batches: std::ops::Range<u32>,
) -> Vec<BatchRecord> {
    batches
        .into_par_iter()
        .map(|b| trace_batch(scene, mesh, settings, frame, b))
        .collect()
}

#[allow(dead_code)]
fn _assert_send_sync() {
    fn f<T: Send + Sync>() {}
    f::<PhotonScene>();
    let _ = Tallies::default();
}
