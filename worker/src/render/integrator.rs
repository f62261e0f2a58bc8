//! The light-transport integrator: Whitted-style recursive ray tracing with exact direct
//! lighting.
//!
//! At each hit: emission (when the path may count it), direct light from punctual lights and
//! stratified area-light samples with shadow rays through the diffuse and GGX lobes, an optional
//! indirect-diffuse term from an [`IndirectDiffuse`] provider, and recursion through perfect
//! mirrors, smooth dielectrics (Fresnel-weighted reflection and refraction, total internal
//! reflection) and one GGX-sampled ray for glossy-class surfaces, up to `max_specular_depth`.
//! Area lights reflected by a glossy lobe are reached both by light sampling and by the traced
//! glossy ray; the two are combined by multiple importance sampling (power heuristic), which
//! keeps sharp highlights on smooth floors free of fireflies.
//!
//! [`Lobes`] splits a camera ray's first hit: in `All` (every render) its view-independent
//! part — emission, diffuse direct light, indirect diffuse — is also recorded apart, without
//! changing a bit of the radiance; `ViewDependent` leaves that part out (walkthrough
//! in-betweens warp it instead) and skips the shadow rays only it needed.

use glam::{Vec2, Vec3};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::Scene;

use super::accel::{Accel, make_ray};
use super::environment::EnvironmentLight;
use super::light::{LightSet, MAX_LIGHT_GROUPS};
use super::material::{
    Bsdf, MAX_RADIANCE, ShadingMaterial, fresnel_dielectric, reflect, refract, smith_g2,
};
use super::sampling::{Sampler, sample_ggx_half_vector, stratified_1d};
use super::surface::SurfaceHit;
use super::texture::{MipChain, TexCoords};

/// Indirect diffuse illumination supplied from outside the ray tracer (the photon tracer's
/// lighting mesh). Without one, diffuse surfaces receive direct light only.
pub trait IndirectDiffuse: Send + Sync {
    /// Indirect irradiance arriving at the side of `hit` the ray came from, W·m⁻² per channel.
    /// The ray tracer adds `ρ_d/π · irradiance` to the outgoing radiance.
    fn irradiance(&self, hit: &SurfaceHit) -> [f32; 3];
}

/// How a path counts the emission of the surface it hits next.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Emission {
    /// Fully: camera, mirror and glass paths (light sampling cannot reach these).
    Count,
    /// With the multiple-importance weight of a glossy-lobe sample drawn with this solid-angle
    /// density (light sampling covered the same emitter; the power heuristic splits it).
    Glossy { pdf: f32 },
}

/// Power-heuristic weight of a strategy with density `a` (taken `na` times) against one with
/// density `b` (taken `nb` times).
#[inline]
fn power_heuristic(na: f32, a: f32, nb: f32, b: f32) -> f32 {
    let (x, y) = ((na * a) * (na * a), (nb * b) * (nb * b));
    if x + y > 0.0 && (x + y).is_finite() {
        x / (x + y)
    } else if a.is_infinite() {
        1.0
    } else {
        0.0
    }
}

/// Paths whose throughput drops below this are not continued.
const MIN_THROUGHPUT: f32 = 1e-4;

/// Rays traced, by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RayCounts {
    /// Camera rays (including the pixel-centre item-buffer ray).
    pub primary: u64,
    /// Occlusion rays towards lights.
    pub shadow: u64,
    /// Mirror, glass and glossy rays.
    pub secondary: u64,
}

impl RayCounts {
    pub(crate) fn add(&mut self, o: &RayCounts) {
        self.primary += o.primary;
        self.shadow += o.shadow;
        self.secondary += o.secondary;
    }
    pub fn total(&self) -> u64 {
        self.primary + self.shadow + self.secondary
    }
}

/// Which lobes a camera ray's first hit contributes (docs/render-spec.md B7, split radiance).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) enum Lobes {
    /// Everything: the radiance of a normal render.
    #[default]
    All,
    /// Only the view-dependent part at the first hit: glossy lobe (direct and traced), mirror
    /// and dielectric paths. Emission, diffuse direct light and indirect diffuse at the first
    /// hit — the view-independent part, which 3D warping moves correctly — are left out, and a
    /// shadow ray is traced only where the glossy lobe carries more than
    /// [`VIEW_DEPENDENT_SHADOW_SHARE`] of the light sample's contribution. Deeper hits are
    /// shaded in full.
    ViewDependent,
}

/// In [`Lobes::ViewDependent`] tracing, a light sample whose glossy contribution is at most
/// this share of its whole (diffuse + glossy) contribution gets no shadow ray and counts 0.
/// The GGX lobe of a polished floor (α ≈ 0.03) is below 1e-5 of its peak 30° away from the
/// mirror direction, so this skips most shadow rays of the first hit; what it drops is at most
/// 0.1 % of that sample's light, far below a visible difference.
const VIEW_DEPENDENT_SHADOW_SHARE: f32 = 1e-3;

/// Per-pixel mutable state.
pub(crate) struct PathContext {
    pub(super) sampler: Sampler,
    pub(crate) counts: RayCounts,
    /// Cranley–Patterson rotation of each area-light group's strata for this pixel.
    pub(super) light_offsets: [f32; MAX_LIGHT_GROUPS],
    /// Index of the current camera sample within the pixel, and the pixel's sample count.
    pub(super) sample_index: u32,
    pub(crate) spp: u32,
    /// The lobes the first hit contributes.
    pub(crate) lobes: Lobes,
    /// The view-independent part (emission, diffuse direct, indirect diffuse) of the current
    /// camera sample's first hit, accumulated by [`Tracer::shade`] at depth 0 in
    /// [`Lobes::All`] (already included in the returned radiance).
    pub(crate) view_independent: Vec3,
    /// The ray cone of texture filtering (`texture.rs`): its spread, radians (one pixel's
    /// angle at the camera), and its width at the current ray's origin, metres.
    pub(super) cone_spread: f32,
    pub(super) cone_width: f32,
    /// The shading normal of the last hit that sampled the environment (its sampling density
    /// for the MIS weight of the glossy ray traced from the same hit).
    pub(super) environment_normal: Vec3,
}

/// Read-only everything the integrator needs.
pub(crate) struct Tracer<'a> {
    pub(crate) scene: &'a Scene,
    pub(crate) accel: &'a dyn Accel,
    pub(crate) materials: &'a [ShadingMaterial],
    pub(super) material_of_mesh: &'a [u32],
    pub(crate) lights: &'a LightSet,
    pub(crate) indirect: Option<&'a dyn IndirectDiffuse>,
    pub(crate) settings: &'a RenderSettings,
    /// What rays that miss see: the environment's radiance when there is one.
    pub(crate) background: Vec3,
    /// The environment light (`RenderSettings::environment`).
    pub(crate) environment: Option<EnvironmentLight<'a>>,
    /// Ray-origin offset scale: 1e-5 of the scene diagonal.
    pub(super) scene_epsilon: f32,
    /// Each scene texture's mip pyramid.
    pub(crate) mips: &'a [MipChain],
}

impl Tracer<'_> {
    /// Closest hit of a unit-direction ray, as a surface interaction.
    #[inline]
    pub(super) fn intersect(&self, origin: Vec3, dir: Vec3, tmin: f32) -> Option<SurfaceHit> {
        if !(origin.is_finite() && dir.is_finite()) || dir == Vec3::ZERO {
            return None;
        }
        let ray = make_ray(origin, dir, tmin, f32::INFINITY);
        let hit = self.accel.closest_hit(&ray)?;
        let source = self.accel.source(hit.prim);
        let material = self.material_of_mesh[source.mesh as usize];
        Some(SurfaceHit::new(
            self.scene, source, material, origin, dir, hit.t,
        ))
    }

    /// Whether a unit-direction ray from `origin` hits any surface — exactly when
    /// [`Tracer::intersect`] (from distance 0) finds one, as an any-hit query (no closest hit,
    /// no surface interaction).
    #[inline]
    pub(super) fn hits_anything(&self, origin: Vec3, dir: Vec3) -> bool {
        origin.is_finite()
            && dir.is_finite()
            && dir != Vec3::ZERO
            && self
                .accel
                .occluded(&make_ray(origin, dir, 0.0, f32::INFINITY))
    }

    /// Distance from `hit` to the next surface along the mirror reflection of `wo` (the unit
    /// direction back towards the viewer) about the shading normal (the geometric normal when
    /// that reflection points into the surface, as the mirror path does); +∞ when it leaves
    /// the scene.
    pub(super) fn mirror_distance(&self, hit: &SurfaceHit, wo: Vec3) -> f32 {
        let (n, ng) = (hit.shading_normal, hit.geometric_normal);
        let mut r = reflect(wo, n);
        if r.dot(ng) <= 0.0 {
            r = reflect(wo, ng);
        }
        let origin = hit.position + ng * self.epsilon_at(hit.position);
        self.intersect(origin, r, 0.0)
            .map_or(f32::INFINITY, |next| next.t)
    }

    /// Offset distance for a ray leaving point `p`.
    #[inline]
    fn epsilon_at(&self, p: Vec3) -> f32 {
        self.scene_epsilon + p.abs().max_element() * 1e-6
    }

    /// Is the segment from `p` (offset along `ng` towards `wi`) to distance `dist` free?
    #[inline]
    fn visible(&self, p: Vec3, ng: Vec3, wi: Vec3, dist: f32, ctx: &mut PathContext) -> bool {
        let eps = self.epsilon_at(p);
        let origin = p + ng * eps;
        let tmax = if dist.is_finite() {
            dist * (1.0 - 1e-4) - 2.0 * eps
        } else {
            f32::INFINITY
        };
        if tmax.is_nan() || tmax <= 0.0 {
            return true;
        }
        ctx.counts.shadow += 1;
        !self.accel.occluded(&make_ray(origin, wi, 0.0, tmax))
    }

    /// Radiance arriving at `origin` from direction `-dir` (unit `dir`).
    pub(crate) fn radiance(
        &self,
        origin: Vec3,
        dir: Vec3,
        depth: u32,
        throughput: Vec3,
        emission: Emission,
        ctx: &mut PathContext,
    ) -> Vec3 {
        match self.intersect(origin, dir, 0.0) {
            // A glossy ray into the environment shares its light with the environment's own
            // samples (power heuristic, as for area lights).
            None => match (emission, &self.environment) {
                (Emission::Glossy { pdf }, Some(env)) => {
                    let env_pdf = env.pdf(ctx.environment_normal, dir);
                    let m = self.settings.light_samples.max(1) as f32;
                    env.radiance(dir) * power_heuristic(1.0, pdf, m, env_pdf)
                }
                _ => self.miss(dir),
            },
            Some(hit) => {
                // `shade` widens the cone to the hit for the rays it spawns; restore it for
                // this ray's siblings.
                let (width_here, normal_here) = (ctx.cone_width, ctx.environment_normal);
                let l = self.shade(&hit, -dir, depth, throughput, emission, ctx);
                ctx.cone_width = width_here;
                ctx.environment_normal = normal_here;
                // Leaving a solid through its back face: the light crossed `t` metres of it
                // (Beer–Lambert).
                let absorbs = self.materials[hit.material as usize].attenuation;
                if !hit.front_face && absorbs != Vec3::ZERO {
                    l * (-absorbs * hit.t).exp()
                } else {
                    l
                }
            }
        }
    }

    /// The weight with which a path arriving by `emission` counts the light emitted at `hit`.
    fn emission_weight(&self, hit: &SurfaceHit, wo: Vec3, emission: Emission) -> f32 {
        match emission {
            Emission::Count => 1.0,
            Emission::Glossy { pdf } => {
                let Some(pdf_area) = self.lights.area_pdf(hit.mesh, hit.triangle) else {
                    return 1.0;
                };
                let cos_l = wo.dot(hit.geometric_normal).abs();
                if cos_l <= 0.0 {
                    return 1.0;
                }
                let light_pdf = pdf_area * hit.t * hit.t / cos_l;
                let m = self.settings.light_samples.max(1) as f32;
                power_heuristic(1.0, pdf, m, light_pdf)
            }
        }
    }

    /// Outgoing radiance at `hit` towards `wo`.
    pub(crate) fn shade(
        &self,
        hit: &SurfaceHit,
        wo: Vec3,
        depth: u32,
        throughput: Vec3,
        emission: Emission,
        ctx: &mut PathContext,
    ) -> Vec3 {
        let mat = &self.materials[hit.material as usize];
        let mut l = Vec3::ZERO;
        // The first hit of a camera ray: its view-independent part is recorded (All) or
        // left out (ViewDependent).
        let first = depth == 0;
        let view_dependent_only = first && ctx.lobes == Lobes::ViewDependent;
        ctx.cone_width += ctx.cone_spread * hit.t;
        let coords = mat.is_textured().then(|| {
            TexCoords::at(
                &self.scene.meshes[hit.mesh as usize],
                hit.triangle as usize,
                [hit.uv, hit.uv1],
                ctx.cone_width,
                wo.dot(hit.geometric_normal),
            )
        });
        if mat.emits_towards(hit.front_face) && !view_dependent_only {
            let radiance = match &coords {
                Some(c) => mat.emission_at(c, self.mips),
                None => mat.emission,
            };
            let e = radiance * self.emission_weight(hit, wo, emission);
            l += e;
            if first {
                ctx.view_independent += e;
            }
        }
        let mut bsdf = mat.bsdf(coords.as_ref(), self.mips);
        if let Some((color, alpha)) = mat.sheen_at(coords.as_ref(), self.mips) {
            // The sheen lies on the base, under any coat.
            bsdf = bsdf.with_sheen(color, alpha, hit.shading_normal, wo);
        }
        if let Some((weight, alpha)) = mat.coat_at(coords.as_ref(), self.mips) {
            // The coat lies over the base's normal map: it follows its own map, else the
            // interpolated normal.
            let normal = match (&coords, mat.clearcoat_normal_texture) {
                (Some(c), Some(_)) => mat.coat_normal(hit, wo, c, self.mips),
                _ => hit.shading_normal,
            };
            bsdf = bsdf.with_coat(weight, alpha, normal, wo);
        }
        let mapped;
        let hit = match (&coords, mat.normal_texture) {
            (Some(c), Some(_)) => {
                mapped = SurfaceHit {
                    shading_normal: mat.shading_normal(hit, wo, c, self.mips),
                    ..*hit
                };
                &mapped
            }
            _ => hit,
        };
        let can_recurse = depth < self.settings.max_specular_depth;
        let p = hit.position;
        let ng = hit.geometric_normal;
        let n = hit.shading_normal;

        if let Some(mirror) = bsdf.mirror {
            if can_recurse {
                let t = throughput * mirror;
                if t.max_element() >= MIN_THROUGHPUT {
                    let mut r = reflect(wo, n);
                    if r.dot(ng) <= 0.0 {
                        r = reflect(wo, ng);
                    }
                    ctx.counts.secondary += 1;
                    let o = p + ng * self.epsilon_at(p);
                    l += mirror * self.radiance(o, r, depth + 1, t, Emission::Count, ctx);
                }
            }
            return l;
        }

        let glossy_ray = can_recurse && bsdf.trace_glossy && bsdf.has_glossy;
        if bsdf.has_non_delta() {
            let (direct, diffuse_direct) =
                self.direct_light(hit, &bsdf, wo, glossy_ray, view_dependent_only, ctx);
            l += direct;
            if first {
                ctx.view_independent += diffuse_direct;
            }
            if let Some(indirect) = self.indirect
                && bsdf.diffuse.max_element() > 0.0
                && !view_dependent_only
            {
                let e = Vec3::from(indirect.irradiance(hit));
                if e.is_finite() {
                    let c = bsdf.diffuse * std::f32::consts::FRAC_1_PI * e.max(Vec3::ZERO);
                    l += c;
                    if first {
                        ctx.view_independent += c;
                    }
                }
            }
        }

        if glossy_ray {
            let h = sample_ggx_half_vector(n, bsdf.alpha, ctx.sampler.next_2d());
            let (wi, w) = bsdf.glossy_sample_weight(n, wo, h);
            let t = throughput * w;
            if t.max_element() >= MIN_THROUGHPUT && wi.dot(ng) > 0.0 {
                ctx.counts.secondary += 1;
                let o = p + ng * self.epsilon_at(p);
                let pdf = bsdf.glossy_pdf(n, wo, wi);
                l += w * self.radiance(o, wi, depth + 1, t, Emission::Glossy { pdf }, ctx);
            }
        }

        if let Some(coat) = bsdf.coat
            && coat.traced
            && can_recurse
        {
            let h = sample_ggx_half_vector(coat.normal, coat.alpha, ctx.sampler.next_2d());
            let (wi, w) = bsdf.coat_sample_weight(&coat, wo, h);
            let t = throughput * w;
            if t.max_element() >= MIN_THROUGHPUT && wi.dot(ng) > 0.0 {
                ctx.counts.secondary += 1;
                let o = p + ng * self.epsilon_at(p);
                l += w * self.radiance(o, wi, depth + 1, t, Emission::Count, ctx);
            }
        }

        if can_recurse && bsdf.transmission > 0.0 {
            l += self.dielectric(hit, &bsdf, wo, depth, throughput, ctx);
        }
        l
    }

    /// Fresnel-weighted reflection and refraction at a dielectric interface: smooth, or rough
    /// through one GGX microfacet normal m sampled with pdf D(m)(n·m), both branches weighted
    /// by (wo·m)·G2/((n·wo)(n·m)) (Walter et al. 2007, "Microfacet Models for Refraction
    /// through Rough Surfaces"). A thin wall transmits the reflection mirrored through the
    /// surface plane (glTF's thin-walled BTDF): straight through when smooth.
    fn dielectric(
        &self,
        hit: &SurfaceHit,
        bsdf: &Bsdf,
        wo: Vec3,
        depth: u32,
        throughput: Vec3,
        ctx: &mut PathContext,
    ) -> Vec3 {
        let p = hit.position;
        let ng = hit.geometric_normal;
        let n = hit.shading_normal;
        let eps = self.epsilon_at(p);
        // Entering through the front face, leaving through the back; a thin wall has air on
        // both sides.
        let thin = self.materials[hit.material as usize].thin_walled;
        let eta = if hit.front_face || thin {
            1.0 / bsdf.ior
        } else {
            bsdf.ior
        };
        let alpha = bsdf.transmission_alpha;
        let (m, microfacet) = if alpha > 0.0 {
            let m = sample_ggx_half_vector(n, alpha, ctx.sampler.next_2d());
            let (cos_o, cos_m, o_m) = (n.dot(wo), n.dot(m), wo.dot(m));
            if cos_o <= 0.0 || cos_m <= 0.0 || o_m <= 0.0 {
                // A facet turned away from the viewer: the sample carries nothing.
                return Vec3::ZERO;
            }
            (m, o_m / (cos_o * cos_m))
        } else {
            (n, 1.0)
        };
        // Masking–shadowing of a rough interface towards an outgoing direction.
        let shadowing = |wi: Vec3| {
            if alpha > 0.0 {
                smith_g2(n.dot(wo), n.dot(wi).abs(), alpha)
            } else {
                1.0
            }
        };
        let cos_i = m.dot(wo).max(0.0);
        let (fresnel, cos_t) = fresnel_dielectric(cos_i, eta);
        let mut l = Vec3::ZERO;

        let mut r = reflect(wo, m);
        if alpha == 0.0 && r.dot(ng) <= 0.0 {
            r = reflect(wo, ng);
        }
        let w_reflect = Vec3::splat(bsdf.transmission * fresnel * microfacet * shadowing(r));
        let t = throughput * w_reflect;
        if t.max_element() >= MIN_THROUGHPUT && r.dot(ng) > 0.0 {
            ctx.counts.secondary += 1;
            l += w_reflect * self.radiance(p + ng * eps, r, depth + 1, t, Emission::Count, ctx);
        }

        if fresnel < 1.0 {
            let mut d = if thin && alpha > 0.0 {
                r - n * (2.0 * r.dot(n))
            } else if thin {
                -wo
            } else {
                refract(wo, m, eta, cos_t)
            };
            if alpha == 0.0 && d.dot(ng) >= 0.0 {
                // The shading normal bent the refraction outwards: refract about the face.
                let (_, cos_tg) = fresnel_dielectric(ng.dot(wo).max(0.0), eta);
                d = refract(wo, ng, eta, cos_tg);
            }
            let w_refract = bsdf.transmission_color
                * (bsdf.transmission * (1.0 - fresnel) * microfacet * shadowing(d));
            let t = throughput * w_refract;
            if t.max_element() >= MIN_THROUGHPUT && d.dot(ng) < 0.0 {
                ctx.counts.secondary += 1;
                l += w_refract * self.radiance(p - ng * eps, d, depth + 1, t, Emission::Count, ctx);
            }
        }
        l
    }

    /// What a ray along unit `dir` that misses the scene sees: the environment, else the
    /// background.
    #[inline]
    pub(super) fn miss(&self, dir: Vec3) -> Vec3 {
        match &self.environment {
            Some(env) => env.radiance(dir),
            None => self.background,
        }
    }

    /// Direct light through the diffuse and glossy lobes, and its diffuse-lobe part. With
    /// `glossy_mis`, a glossy-lobe ray is also traced from this point, and area-light samples
    /// weight the glossy part by the power heuristic. With `glossy_only`, only the glossy lobe
    /// is evaluated (the diffuse part returned is 0) and samples whose glossy share is
    /// negligible get no shadow ray ([`VIEW_DEPENDENT_SHADOW_SHARE`]); the random numbers
    /// drawn are the same either way, so the glossy part matches a full render's sample for
    /// sample.
    fn direct_light(
        &self,
        hit: &SurfaceHit,
        bsdf: &Bsdf,
        wo: Vec3,
        glossy_mis: bool,
        glossy_only: bool,
        ctx: &mut PathContext,
    ) -> (Vec3, Vec3) {
        let p = hit.position;
        let ng = hit.geometric_normal;
        let n = hit.shading_normal;
        let mut l = Vec3::ZERO;
        let mut l_diffuse = Vec3::ZERO;
        // Glossy-only: keep a sample whose glossy part is more than a negligible share of it.
        let glossy_kept = |g: Vec3, whole: Vec3| {
            g.is_finite() && g.max_element() > VIEW_DEPENDENT_SHADOW_SHARE * whole.max_element()
        };

        for light in &self.lights.punctual {
            let Some(s) = light.illuminate(p) else {
                continue;
            };
            let cos = n.dot(s.wi);
            if cos <= 0.0 || ng.dot(s.wi) <= 0.0 {
                continue;
            }
            let (fd, fs) = bsdf.eval_parts(n, wo, s.wi);
            // Same expression order as `eval(..) * irradiance * cos`: a full render's bits.
            let (c, cd) = if glossy_only {
                let g = fs * s.irradiance * cos;
                if !glossy_kept(g, (fd + fs) * s.irradiance * cos) {
                    continue;
                }
                (g, Vec3::ZERO)
            } else {
                let c = (fd + fs) * s.irradiance * cos;
                if c.max_element() <= 0.0 {
                    continue;
                }
                (c, fd * s.irradiance * cos)
            };
            if self.visible(p, ng, s.wi, s.distance, ctx) {
                l += c;
                l_diffuse += cd;
            }
        }

        if let Some(env) = &self.environment {
            // `m` directions per hit, each weighted L·cos/(pdf·m) (environment.rs).
            ctx.environment_normal = n;
            let m = self.settings.light_samples.max(1);
            for _ in 0..m {
                let Some((wi, k)) = env.sample(n, ctx.sampler.next_2d(), m) else {
                    continue;
                };
                if ng.dot(wi) <= 0.0 {
                    continue;
                }
                let (fd, mut fs) = bsdf.eval_parts(n, wo, wi);
                if glossy_mis {
                    let env_pdf = env.pdf(n, wi);
                    let coat = bsdf.eval_unsampled_layers(n, wo, wi);
                    fs = (fs - coat)
                        * power_heuristic(m as f32, env_pdf, 1.0, bsdf.glossy_pdf(n, wo, wi))
                        + coat;
                }
                let (c, cd) = if glossy_only {
                    let g = fs * k;
                    if !glossy_kept(g, (fd + fs) * k) {
                        continue;
                    }
                    (g, Vec3::ZERO)
                } else {
                    let c = (fd + fs) * k;
                    if !c.is_finite() || c.max_element() <= 0.0 {
                        continue;
                    }
                    (c, fd * k)
                };
                if self.visible(p, ng, wi, f32::INFINITY, ctx) {
                    l += c;
                    l_diffuse += cd;
                }
            }
        }

        let m = self.settings.light_samples.max(1);
        let strata = ctx.spp.max(1).saturating_mul(m);
        for (g, group) in self.lights.area_groups.iter().enumerate() {
            let offset = ctx.light_offsets[g % MAX_LIGHT_GROUPS];
            let inv_m = 1.0 / m as f32;
            for j in 0..m {
                let k = ctx.sample_index.saturating_mul(m).saturating_add(j);
                let xi = ctx.sampler.next_2d();
                let u = Vec2::new(stratified_1d(k % strata, strata, xi.x, offset), xi.y);
                let Some(ls) = group.sample(u) else {
                    continue;
                };
                let d = ls.position - p;
                let dist2 = d.length_squared();
                if dist2.is_nan() || dist2 <= 0.0 {
                    continue;
                }
                let dist = dist2.sqrt();
                let wi = d / dist;
                let cos_x = n.dot(wi);
                if cos_x <= 0.0 || ng.dot(wi) <= 0.0 {
                    continue;
                }
                let mut cos_l = -ls.normal.dot(wi);
                if ls.double_sided {
                    cos_l = cos_l.abs();
                }
                if cos_l <= 0.0 {
                    continue;
                }
                let (fd, mut fs) = bsdf.eval_parts(n, wo, wi);
                if glossy_mis {
                    let light_pdf = ls.pdf_area * dist2 / cos_l;
                    let coat = bsdf.eval_unsampled_layers(n, wo, wi);
                    fs = (fs - coat)
                        * power_heuristic(m as f32, light_pdf, 1.0, bsdf.glossy_pdf(n, wo, wi))
                        + coat;
                }
                let geom = cos_x * cos_l * inv_m / (dist2 * ls.pdf_area);
                let radiance = ls.radiance_with(self.mips);
                let (c, cd) = if glossy_only {
                    let g = fs * radiance * geom;
                    if !glossy_kept(g, (fd + fs) * radiance * geom) {
                        continue;
                    }
                    (g, Vec3::ZERO)
                } else {
                    let c = (fd + fs) * radiance * geom;
                    if !c.is_finite() || c.max_element() <= 0.0 {
                        continue;
                    }
                    (c, fd * radiance * geom)
                };
                if self.visible(p, ng, wi, dist, ctx) {
                    l += c;
                    l_diffuse += cd;
                }
            }
        }
        (l, l_diffuse)
    }
}

/// Make a radiance value safe to store: NaN → 0, clamped to [0, MAX_RADIANCE].
#[inline]
pub(super) fn sanitize_radiance(c: Vec3) -> [f32; 3] {
    c.to_array().map(|v| {
        if v.is_nan() {
            0.0
        } else {
            v.clamp(0.0, MAX_RADIANCE)
        }
    })
}
