//! The emitter table of one frame (docs/render-spec.md A2.1): punctual lights, emissive triangles and
//! the environment with their RGB flux, picked in proportion to luminance flux through an alias
//! table, and photon emission from each kind.
//!
//! The environment emits as a directional light from every direction at once: a photon's
//! arrival direction ω is drawn by the environment's luminance (`sample_arrival` of
//! [`crate::render::environment::EnvironmentLight`]) and its origin uniformly on the scene's
//! bounding disc facing ω, outside the scene. A disc of radius R intercepts πR²·L(ω) dω from
//! each direction, so the environment's flux is Φ = πR²·∫L dω and a photon's weight is
//! L(ω)·πR² / (p(ω)·Y(Φ)) (docs/render-spec.md "Environment light").

use std::f64::consts::PI;

use glam::{DVec3, Vec3};
use glimpse_common::rng::Pcg32;
use glimpse_common::scene::{PunctualLight, Scene};

use super::accum::luminance;
use crate::render::environment::SharedEnvironment;

/// Which scene entity an emitter comes from (stable across frames: used to detect emitters
/// appearing or disappearing, a temporal barrier).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum EmitterKey {
    Light(u32),
    Triangle(u32),
    Environment,
}

#[derive(Clone, Debug)]
pub(crate) enum EmitterKind {
    Point {
        position: DVec3,
    },
    Spot {
        position: DVec3,
        direction: DVec3,
        intensity: [f64; 3],
        cos_inner: f64,
        cos_outer: f64,
    },
    Directional {
        direction: DVec3,
        centre: DVec3,
        radius: f64,
    },
    Area {
        p0: DVec3,
        p1: DVec3,
        p2: DVec3,
        normal: DVec3,
        double_sided: bool,
    },
    Environment {
        environment: SharedEnvironment,
        centre: DVec3,
        radius: f64,
    },
}

#[derive(Clone, Debug)]
pub struct Emitter {
    pub(crate) key: EmitterKey,
    /// RGB flux, W.
    pub(super) flux: [f64; 3],
    pub(crate) kind: EmitterKind,
}

impl Emitter {
    /// The emitting face normal of an area emitter.
    pub fn kind_normal(&self) -> Option<DVec3> {
        match self.kind {
            EmitterKind::Area { normal, .. } => Some(normal),
            _ => None,
        }
    }
}

/// All emitters of a frame.
#[derive(Clone, Debug, Default)]
pub struct EmitterTable {
    pub emitters: Vec<Emitter>,
    /// Φ_Y: total luminance flux, W.
    pub(crate) phi_y: f64,
    alias_prob: Vec<f64>,
    alias_idx: Vec<u32>,
}

/// An emitted photon: origin, unit direction and weight β̃ (Y(β̃) = 1 unless a spot falloff or
/// a textured emitter scales it).
pub(crate) struct EmittedPhoton {
    pub(crate) origin: DVec3,
    pub(crate) dir: DVec3,
    pub(crate) beta: [f64; 3],
    /// The geometric normal of an area emitter (to offset the origin), else zero.
    pub(crate) normal: DVec3,
}

fn f3(c: [f32; 3]) -> [f64; 3] {
    c.map(|x| {
        if x.is_finite() {
            x.max(0.0) as f64
        } else {
            0.0
        }
    })
}

fn dv(v: Vec3) -> DVec3 {
    v.as_dvec3()
}

/// The scene's bounding sphere (centre, radius in metres) that directional lights and the
/// environment shine onto; a unit sphere at the origin for an empty scene.
pub(crate) fn bounding_sphere(scene: &Scene) -> (DVec3, f64) {
    match scene.bounds() {
        Some(b) => {
            let (lo, hi) = (b.min.as_dvec3(), b.max.as_dvec3());
            ((lo + hi) * 0.5, (0.5 * (hi - lo).length()).max(1e-6))
        }
        None => (DVec3::ZERO, 1.0),
    }
}

/// An orthonormal basis around unit `n` (Duff et al. 2017).
pub(crate) fn basis(n: DVec3) -> (DVec3, DVec3) {
    let s = if n.z >= 0.0 { 1.0 } else { -1.0 };
    let a = -1.0 / (s + n.z);
    let b = n.x * n.y * a;
    (
        DVec3::new(1.0 + s * n.x * n.x * a, s * b, -s * n.x),
        DVec3::new(b, s + n.y * n.y * a, -n.y),
    )
}

/// Cosine-weighted direction about unit `n`.
pub(super) fn cosine_dir(n: DVec3, u1: f64, u2: f64) -> DVec3 {
    let r = u1.sqrt();
    let phi = 2.0 * PI * u2;
    let (t, b) = basis(n);
    (t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt()).normalize()
}

impl EmitterTable {
    /// Build the table for a (posed) scene lit also by `environment`. `centre`/`radius` is
    /// the scene bounding sphere used by directional lights and the environment.
    pub(crate) fn build(
        scene: &Scene,
        environment: Option<&SharedEnvironment>,
        centre: DVec3,
        radius: f64,
    ) -> Self {
        let mut emitters = Vec::new();
        if let Some(shared) = environment
            && let Some(light) = shared.light()
        {
            let r = radius.max(1e-6);
            let integral = light.integral().to_array();
            emitters.push(Emitter {
                key: EmitterKey::Environment,
                flux: f3(integral).map(|i| PI * r * r * i),
                kind: EmitterKind::Environment {
                    environment: shared.clone(),
                    centre,
                    radius: r,
                },
            });
        }
        for (li, light) in scene.lights.iter().enumerate() {
            let key = EmitterKey::Light(li as u32);
            match light {
                PunctualLight::Point {
                    position,
                    intensity,
                    ..
                } => emitters.push(Emitter {
                    key,
                    flux: f3(*intensity).map(|i| 4.0 * PI * i),
                    kind: EmitterKind::Point {
                        position: dv(*position),
                    },
                }),
                PunctualLight::Spot {
                    position,
                    direction,
                    intensity,
                    inner_cone_rad,
                    outer_cone_rad,
                    ..
                } => {
                    let outer = (*outer_cone_rad as f64).clamp(1e-6, PI / 2.0);
                    let inner = (*inner_cone_rad as f64).clamp(0.0, outer);
                    let (ci, co) = (inner.cos(), outer.cos());
                    let i = f3(*intensity);
                    let k = 2.0 * PI * ((1.0 - ci) + (ci - co) / 3.0);
                    emitters.push(Emitter {
                        key,
                        flux: i.map(|x| k * x),
                        kind: EmitterKind::Spot {
                            position: dv(*position),
                            direction: dv(*direction).normalize_or_zero(),
                            intensity: i,
                            cos_inner: ci,
                            cos_outer: co,
                        },
                    })
                }
                PunctualLight::Directional {
                    direction,
                    irradiance,
                } => {
                    let r = radius.max(1e-6);
                    emitters.push(Emitter {
                        key,
                        flux: f3(*irradiance).map(|e| e * PI * r * r),
                        kind: EmitterKind::Directional {
                            direction: dv(*direction).normalize_or_zero(),
                            centre,
                            radius: r,
                        },
                    })
                }
            }
        }
        // Emissive textures: a triangle emits its factor times the texture's mean over it
        // (photons leave it uniformly).
        let mut emissive_mips = std::collections::HashMap::new();
        let mut gtri = 0u32;
        for m in &scene.meshes {
            let mat = scene.materials.get(m.material as usize);
            let le = mat.map(|m| f3(m.emission)).unwrap_or([0.0; 3]);
            let emissive = luminance(le) > 0.0;
            let double_sided = mat.is_some_and(|m| m.double_sided);
            let texture = mat
                .and_then(|m| m.emissive_texture)
                .filter(|t| scene.textures.get(t.texture as usize).is_some());
            for (ti, t) in m.indices.iter().enumerate() {
                if emissive {
                    let le = match texture {
                        Some(tref) => {
                            let chain = emissive_mips.entry(tref.texture).or_insert_with(|| {
                                crate::render::texture::MipChain::build(
                                    &scene.textures[tref.texture as usize],
                                )
                            });
                            let mean = crate::render::light::triangle_mean(chain, &tref, m, ti);
                            [0, 1, 2].map(|c| le[c] * mean[c] as f64)
                        }
                        None => le,
                    };
                    let p = super::mesh::source_triangle(m, t);
                    let cross = (p[1] - p[0]).cross(p[2] - p[0]);
                    let area = 0.5 * cross.length();
                    if area > 0.0 && area.is_finite() {
                        let sides = if double_sided { 2.0 } else { 1.0 };
                        emitters.push(Emitter {
                            key: EmitterKey::Triangle(gtri),
                            flux: le.map(|l| PI * l * area * sides),
                            kind: EmitterKind::Area {
                                p0: p[0],
                                p1: p[1],
                                p2: p[2],
                                normal: cross.normalize(),
                                double_sided,
                            },
                        });
                    }
                }
                gtri += 1;
            }
        }
        emitters.retain(|e| {
            let y = luminance(e.flux);
            y > 0.0 && y.is_finite()
        });
        let phi_y: f64 = emitters.iter().map(|e| luminance(e.flux)).sum();
        let mut table = EmitterTable {
            emitters,
            phi_y,
            ..Default::default()
        };
        table.build_alias();
        table
    }

    /// The emitters present (non-zero flux), in table order.
    pub fn keys(&self) -> Vec<EmitterKey> {
        self.emitters.iter().map(|e| e.key).collect()
    }

    /// Vose's alias method, in emitter order (deterministic).
    fn build_alias(&mut self) {
        let n = self.emitters.len();
        self.alias_prob = vec![1.0; n];
        self.alias_idx = (0..n as u32).collect();
        if n == 0 || self.phi_y <= 0.0 {
            return;
        }
        let scaled: Vec<f64> = self
            .emitters
            .iter()
            .map(|e| luminance(e.flux) / self.phi_y * n as f64)
            .collect();
        let mut prob = scaled.clone();
        let (mut small, mut large): (Vec<usize>, Vec<usize>) = (Vec::new(), Vec::new());
        for (i, &p) in prob.iter().enumerate() {
            if p < 1.0 {
                small.push(i)
            } else {
                large.push(i)
            }
        }
        while let (Some(s), Some(&l)) = (small.pop(), large.last()) {
            self.alias_prob[s] = prob[s];
            self.alias_idx[s] = l as u32;
            prob[l] = prob[l] + prob[s] - 1.0;
            if prob[l] < 1.0 {
                large.pop();
                small.push(l);
            }
        }
        for i in small.into_iter().chain(large) {
            self.alias_prob[i] = 1.0;
        }
    }

    fn pick(&self, u: f64) -> usize {
        let n = self.emitters.len();
        let x = u * n as f64;
        let i = (x.floor() as usize).min(n - 1);
        if x - (i as f64) < self.alias_prob[i] {
            i
        } else {
            self.alias_idx[i] as usize
        }
    }

    /// Emit one photon. Call only when the table is non-empty (Φ_Y > 0).
    pub(crate) fn emit(&self, rng: &mut Pcg32) -> EmittedPhoton {
        let e = &self.emitters[self.pick(rng.next_f64())];
        let y = luminance(e.flux);
        let beta0 = e.flux.map(|c| c / y);
        let (u1, u2) = (rng.next_f64(), rng.next_f64());
        match &e.kind {
            EmitterKind::Point { position } => {
                let z = 1.0 - 2.0 * u1;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = 2.0 * PI * u2;
                EmittedPhoton {
                    origin: *position,
                    dir: DVec3::new(r * phi.cos(), r * phi.sin(), z),
                    beta: beta0,
                    normal: DVec3::ZERO,
                }
            }
            EmitterKind::Spot {
                position,
                direction,
                intensity,
                cos_inner,
                cos_outer,
            } => {
                let cos_t = 1.0 - u1 * (1.0 - cos_outer);
                let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
                let phi = 2.0 * PI * u2;
                let (t, b) = basis(*direction);
                let dir = (t * (sin_t * phi.cos()) + b * (sin_t * phi.sin()) + *direction * cos_t)
                    .normalize();
                let ramp = if cos_inner - cos_outer > 1e-12 {
                    ((cos_t - cos_outer) / (cos_inner - cos_outer)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let falloff = ramp * ramp;
                let solid = 2.0 * PI * (1.0 - cos_outer);
                EmittedPhoton {
                    origin: *position,
                    dir,
                    beta: intensity.map(|i| falloff * solid * i / y),
                    normal: DVec3::ZERO,
                }
            }
            EmitterKind::Directional {
                direction,
                centre,
                radius,
            } => {
                let r = radius * u1.sqrt();
                let phi = 2.0 * PI * u2;
                let (t, b) = basis(*direction);
                let origin = *centre - *direction * (radius * (1.0 + 1e-3))
                    + t * (r * phi.cos())
                    + b * (r * phi.sin());
                EmittedPhoton {
                    origin,
                    dir: *direction,
                    beta: beta0,
                    normal: DVec3::ZERO,
                }
            }
            EmitterKind::Environment {
                environment,
                centre,
                radius,
            } => {
                let light = environment.light();
                let arrival =
                    light.and_then(|l| l.sample_arrival(glam::Vec2::new(u1 as f32, u2 as f32)));
                let (v1, v2) = (rng.next_f64(), rng.next_f64());
                let Some((wi, radiance, pdf)) = arrival.filter(|a| a.2 > 0.0) else {
                    // A direction the map cannot draw: the photon carries nothing.
                    return EmittedPhoton {
                        origin: *centre,
                        dir: DVec3::Y,
                        beta: [0.0; 3],
                        normal: DVec3::ZERO,
                    };
                };
                let wi = dv(wi).normalize();
                let r = radius * v1.sqrt();
                let phi = 2.0 * PI * v2;
                let (t, b) = basis(wi);
                let origin = *centre
                    + wi * (radius * (1.0 + 1e-3))
                    + t * (r * phi.cos())
                    + b * (r * phi.sin());
                let k = PI * radius * radius / (pdf as f64 * y);
                EmittedPhoton {
                    origin,
                    dir: -wi,
                    beta: f3(radiance.to_array()).map(|l| l * k),
                    normal: DVec3::ZERO,
                }
            }
            EmitterKind::Area {
                p0,
                p1,
                p2,
                normal,
                double_sided,
            } => {
                let su = u1.sqrt();
                let (a, b) = (1.0 - su, u2 * su);
                let origin = *p0 + (*p1 - *p0) * (1.0 - a - b) + (*p2 - *p0) * b;
                // (1-a-b) and b are the weights of p1 and p2; a of p0 — uniform on the triangle.
                let mut n = *normal;
                let (v1, v2) = (rng.next_f64(), rng.next_f64());
                if *double_sided && rng.next_f32() < 0.5 {
                    n = -n;
                }
                EmittedPhoton {
                    origin,
                    dir: cosine_dir(n, v1, v2),
                    beta: beta0,
                    normal: n,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene_with(lights: Vec<PunctualLight>) -> Scene {
        Scene {
            lights,
            ..Default::default()
        }
    }

    fn point(i: f32) -> PunctualLight {
        PunctualLight::Point {
            position: Vec3::ZERO,
            intensity: [i; 3],
            range: None,
        }
    }

    #[test]
    fn emitters_are_picked_in_proportion_to_power() {
        let t = EmitterTable::build(
            &scene_with(vec![point(1.0), point(0.0), point(2.0), point(7.0)]),
            None,
            DVec3::ZERO,
            1.0,
        );
        // The zero-power light is dropped.
        assert_eq!(
            t.keys(),
            vec![
                EmitterKey::Light(0),
                EmitterKey::Light(2),
                EmitterKey::Light(3)
            ]
        );
        assert!((t.phi_y - 4.0 * PI * 10.0).abs() < 1e-9);
        let mut counts = [0u32; 3];
        let mut rng = Pcg32::new(1, 2);
        let n = 200_000;
        for _ in 0..n {
            counts[t.pick(rng.next_f64())] += 1;
        }
        for (c, want) in counts.iter().zip([0.1, 0.2, 0.7]) {
            let p = *c as f64 / n as f64;
            let sd = (want * (1.0 - want) / n as f64).sqrt();
            assert!((p - want).abs() < 5.0 * sd, "{p} vs {want}");
        }
    }

    #[test]
    fn spot_photon_weights_average_to_the_flux() {
        let spot = PunctualLight::Spot {
            position: Vec3::ZERO,
            direction: Vec3::NEG_Y,
            intensity: [3.0, 2.0, 1.0],
            range: None,
            inner_cone_rad: 0.3,
            outer_cone_rad: 0.7,
        };
        let t = EmitterTable::build(&scene_with(vec![spot]), None, DVec3::ZERO, 1.0);
        let flux = t.emitters[0].flux;
        let y = luminance(flux);
        let mut rng = Pcg32::new(3, 4);
        let n = 200_000;
        let mut mean = [0.0; 3];
        for _ in 0..n {
            let p = t.emit(&mut rng);
            assert!(p.dir.y <= -(0.7f64.cos()) + 1e-9, "inside the outer cone");
            for (m, b) in mean.iter_mut().zip(p.beta) {
                *m += b / n as f64;
            }
        }
        for ch in 0..3 {
            let want = flux[ch] / y;
            assert!(
                (mean[ch] - want).abs() < 0.01 * want,
                "{mean:?} vs {flux:?}"
            );
        }
    }

    #[test]
    fn directional_photons_start_outside_the_scene_and_cover_its_disc() {
        let dir = PunctualLight::Directional {
            direction: Vec3::NEG_Y,
            irradiance: [2.0; 3],
        };
        let (centre, r) = (DVec3::new(1.0, 2.0, 3.0), 5.0);
        let t = EmitterTable::build(&scene_with(vec![dir]), None, centre, r);
        assert!((t.phi_y - 2.0 * PI * r * r).abs() < 1e-9);
        let mut rng = Pcg32::new(5, 6);
        for _ in 0..10_000 {
            let p = t.emit(&mut rng);
            let rel = p.origin - centre;
            assert!(rel.y > r, "outside the bounding sphere");
            assert!((rel.x * rel.x + rel.z * rel.z).sqrt() <= r + 1e-9);
            assert_eq!(p.dir, DVec3::NEG_Y);
        }
    }
}
