//! Light sources: emissive triangles grouped into area lights, and glTF punctual lights.
//!
//! Area lights are sampled by area (a group's triangles share one radiance per mesh, so area is
//! power), stratified over the unit interval so that the `light_samples` shadow rays of one
//! camera sample spread across the light. Each emissive mesh is its own group, which gives every
//! light its own samples; a scene with more than [`MAX_LIGHT_GROUPS`] emissive meshes pools them
//! into one group sampled by power instead, so the cost per shading point stays bounded.

use glam::{Vec2, Vec3};
use glimpse_common::display::luminance;
use glimpse_common::scene::{PunctualLight, Scene, TextureRef};

use super::accel::{is_usable_triangle, triangle_positions};
use super::material::{MAX_RADIANCE, ShadingMaterial};
use super::sampling::uniform_triangle;
use super::texture::MipChain;

/// Above this many emissive meshes, all emissive triangles form a single power-sampled group.
pub(super) const MAX_LIGHT_GROUPS: usize = 8;

/// One emissive triangle.
#[derive(Clone, Copy, Debug)]
pub(super) struct EmissiveTriangle {
    pub(crate) p0: Vec3,
    pub(crate) e1: Vec3,
    pub(crate) e2: Vec3,
    /// Unit face normal (winding front).
    pub(crate) normal: Vec3,
    pub(crate) area: f32,
    /// Emitted radiance, W·sr⁻¹·m⁻² (the emissive factor where a texture multiplies it).
    pub(crate) radiance: Vec3,
    pub(crate) double_sided: bool,
    /// The emissive texture and the corners' coordinates in its set.
    pub(crate) texture: Option<(TextureRef, [Vec2; 3])>,
    /// Mean of the texture over the triangle (white without one): the selection weight.
    texture_mean: Vec3,
}

/// A set of emissive triangles sampled together.
#[derive(Clone, Debug)]
pub(super) struct AreaLightGroup {
    pub(crate) triangles: Vec<EmissiveTriangle>,
    /// Cumulative selection probabilities, last = 1.
    cdf: Vec<f32>,
    /// Selection probability of each triangle.
    pmf: Vec<f32>,
}

/// A point on an area light chosen for a shadow ray.
#[derive(Clone, Copy, Debug)]
pub(super) struct LightSample {
    pub(crate) position: Vec3,
    pub(crate) normal: Vec3,
    pub(crate) radiance: Vec3,
    pub(crate) double_sided: bool,
    /// Probability density per unit area of choosing this point.
    pub(super) pdf_area: f32,
    /// The emissive texture multiplying `radiance`, and the point's coordinates in it.
    pub(crate) texture: Option<(TextureRef, Vec2)>,
}

impl LightSample {
    /// The emitted radiance at the point, its texture (read at full size) applied.
    #[inline]
    pub(super) fn radiance_with(&self, mips: &[MipChain]) -> Vec3 {
        match self.texture {
            Some((tref, uv)) => mips
                .get(tref.texture as usize)
                .map_or(self.radiance, |chain| {
                    self.radiance * chain.sample(&tref, uv, 0.0)
                }),
            None => self.radiance,
        }
    }
}

impl AreaLightGroup {
    fn new(triangles: Vec<EmissiveTriangle>) -> Option<AreaLightGroup> {
        let weights: Vec<f64> = triangles
            .iter()
            .map(|t| {
                let sides = if t.double_sided { 2.0 } else { 1.0 };
                let emitted = luminance((t.radiance * t.texture_mean).to_array())
                    .max(1e-3 * luminance(t.radiance.to_array()))
                    .max(1e-12);
                t.area as f64 * emitted as f64 * sides
            })
            .collect();
        let total: f64 = weights.iter().sum();
        if !(total > 0.0 && total.is_finite()) {
            return None;
        }
        let mut acc = 0.0;
        let mut cdf = Vec::with_capacity(weights.len());
        let mut pmf = Vec::with_capacity(weights.len());
        for w in &weights {
            acc += w;
            cdf.push((acc / total) as f32);
            pmf.push((w / total) as f32);
        }
        *cdf.last_mut()? = 1.0;
        Some(AreaLightGroup {
            triangles,
            cdf,
            pmf,
        })
    }

    /// Choose a point: `u.x` picks the triangle (and is reused within it, keeping
    /// stratification), `u.y` the rest.
    #[inline]
    pub(crate) fn sample(&self, u: Vec2) -> Option<LightSample> {
        let i = self
            .cdf
            .partition_point(|&c| c <= u.x)
            .min(self.cdf.len() - 1);
        let lo = if i == 0 { 0.0 } else { self.cdf[i - 1] };
        let p = self.pmf[i];
        if p <= 0.0 {
            return None;
        }
        let ux = ((u.x - lo) / p).clamp(0.0, 1.0);
        let tri = &self.triangles[i];
        let b = uniform_triangle(Vec2::new(ux, u.y));
        Some(LightSample {
            position: tri.p0 + tri.e1 * b.x + tri.e2 * b.y,
            normal: tri.normal,
            radiance: tri.radiance,
            double_sided: tri.double_sided,
            pdf_area: p / tri.area,
            texture: tri
                .texture
                .map(|(tref, uv)| (tref, uv[0] + (uv[1] - uv[0]) * b.x + (uv[2] - uv[0]) * b.y)),
        })
    }
}

/// A punctual light's contribution at a shading point.
#[derive(Clone, Copy, Debug)]
pub(super) struct PunctualSample {
    /// Unit direction from the shading point towards the light.
    pub(crate) wi: Vec3,
    /// Distance to the light (∞ for directional lights).
    pub(crate) distance: f32,
    /// Irradiance on a surface facing the light, W·m⁻² (multiply by BRDF·cosθ).
    pub(crate) irradiance: Vec3,
}

/// A sanitised punctual light.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Punctual {
    Point {
        position: Vec3,
        intensity: Vec3,
        range: Option<f32>,
    },
    Spot {
        position: Vec3,
        direction: Vec3,
        intensity: Vec3,
        range: Option<f32>,
        cos_inner: f32,
        cos_outer: f32,
    },
    Directional {
        /// Unit direction towards the light.
        to_light: Vec3,
        irradiance: Vec3,
    },
}

fn clean_rgb(c: [f32; 3]) -> Vec3 {
    Vec3::from(c.map(|v| {
        if v.is_nan() || v <= 0.0 {
            0.0
        } else {
            v.min(MAX_RADIANCE)
        }
    }))
}

fn clean_range(r: Option<f32>) -> Option<f32> {
    r.filter(|r| r.is_finite() && *r > 0.0)
}

/// glTF `KHR_lights_punctual` recommended range window, times inverse-square falloff.
#[inline]
fn distance_falloff(d2: f32, range: Option<f32>) -> f32 {
    let inv = 1.0 / d2.max(1e-12);
    match range {
        None => inv,
        Some(r) => {
            let q = d2 * d2 / (r * r * r * r);
            let w = (1.0 - q).clamp(0.0, 1.0);
            w * w * inv
        }
    }
}

impl Punctual {
    pub(crate) fn new(light: &PunctualLight) -> Option<Punctual> {
        let finite = |v: glam::Vec3| v.is_finite();
        match *light {
            PunctualLight::Point {
                position,
                intensity,
                range,
            } => finite(position).then_some(Punctual::Point {
                position,
                intensity: clean_rgb(intensity),
                range: clean_range(range),
            }),
            PunctualLight::Spot {
                position,
                direction,
                intensity,
                range,
                inner_cone_rad,
                outer_cone_rad,
            } => {
                let direction = direction.normalize_or_zero();
                if !finite(position) || direction == Vec3::ZERO {
                    return None;
                }
                let outer = if outer_cone_rad.is_finite() {
                    outer_cone_rad.clamp(0.0, std::f32::consts::FRAC_PI_2)
                } else {
                    std::f32::consts::FRAC_PI_4
                };
                let inner = if inner_cone_rad.is_finite() {
                    inner_cone_rad.clamp(0.0, outer)
                } else {
                    0.0
                };
                Some(Punctual::Spot {
                    position,
                    direction,
                    intensity: clean_rgb(intensity),
                    range: clean_range(range),
                    cos_inner: inner.cos(),
                    cos_outer: outer.cos(),
                })
            }
            PunctualLight::Directional {
                direction,
                irradiance,
            } => {
                let d = direction.normalize_or_zero();
                (d != Vec3::ZERO).then_some(Punctual::Directional {
                    to_light: -d,
                    irradiance: clean_rgb(irradiance),
                })
            }
        }
    }

    /// The light's contribution at `p`, `None` when it gives nothing there.
    #[inline]
    pub(super) fn illuminate(&self, p: Vec3) -> Option<PunctualSample> {
        match *self {
            Punctual::Point {
                position,
                intensity,
                range,
            } => {
                let d = position - p;
                let d2 = d.length_squared();
                let dist = d2.sqrt();
                if dist.is_nan() || dist <= 0.0 {
                    return None;
                }
                let e = intensity * distance_falloff(d2, range);
                (e.max_element() > 0.0).then_some(PunctualSample {
                    wi: d / dist,
                    distance: dist,
                    irradiance: e,
                })
            }
            Punctual::Spot {
                position,
                direction,
                intensity,
                range,
                cos_inner,
                cos_outer,
            } => {
                let d = position - p;
                let d2 = d.length_squared();
                let dist = d2.sqrt();
                if dist.is_nan() || dist <= 0.0 {
                    return None;
                }
                let wi = d / dist;
                let cd = direction.dot(-wi);
                // glTF cone falloff: squared linear ramp in cosθ between the cones.
                let cone = if cos_inner > cos_outer {
                    let t = ((cd - cos_outer) / (cos_inner - cos_outer)).clamp(0.0, 1.0);
                    t * t
                } else if cd >= cos_outer {
                    1.0
                } else {
                    0.0
                };
                let e = intensity * (cone * distance_falloff(d2, range));
                (e.max_element() > 0.0).then_some(PunctualSample {
                    wi,
                    distance: dist,
                    irradiance: e,
                })
            }
            Punctual::Directional {
                to_light,
                irradiance,
            } => (irradiance.max_element() > 0.0).then_some(PunctualSample {
                wi: to_light,
                distance: f32::INFINITY,
                irradiance,
            }),
        }
    }
}

/// The mean of a texture over triangle `tri` of `mesh`: the mean of four lookups (centroid and
/// the three points halfway to the corners) at the level of detail whose texel covers a
/// quarter of the triangle.
pub(crate) fn triangle_mean(
    chain: &MipChain,
    tref: &TextureRef,
    mesh: &glimpse_common::scene::Mesh,
    tri: usize,
) -> Vec3 {
    let set = if tref.tex_coord == 1 {
        &mesh.uvs1
    } else {
        &mesh.uvs
    };
    let (Some(uvs), Some(idx)) = (set.as_ref(), mesh.indices.get(tri)) else {
        return Vec3::ONE;
    };
    let (Some(&a), Some(&b), Some(&c)) = (
        uvs.get(idx[0] as usize),
        uvs.get(idx[1] as usize),
        uvs.get(idx[2] as usize),
    ) else {
        return Vec3::ONE;
    };
    let uv_area = 0.5 * (b - a).perp_dot(c - a).abs();
    // A footprint of a quarter of the triangle's texture area: ½·log2(area/4) in uv units.
    let footprint = if uv_area > 0.0 {
        0.5 * (uv_area / 4.0).log2()
    } else {
        f32::NEG_INFINITY
    };
    let lod = chain.lod_for(tref, footprint);
    let centre = (a + b + c) / 3.0;
    let points = [
        centre,
        (centre + a) * 0.5,
        (centre + b) * 0.5,
        (centre + c) * 0.5,
    ];
    let sum: Vec3 = points.iter().map(|&uv| chain.sample(tref, uv, lod)).sum();
    sum / 4.0
}

/// All lights of a scene.
#[derive(Clone, Debug, Default)]
pub(crate) struct LightSet {
    pub(super) area_groups: Vec<AreaLightGroup>,
    pub(crate) punctual: Vec<Punctual>,
    /// Per scene mesh: its area-light group and, per mesh triangle, the index in that group
    /// (`u32::MAX` for a triangle that is not a light). `None` for non-emissive meshes.
    mesh_lights: Vec<Option<(u32, Vec<u32>)>>,
}

impl LightSet {
    /// `materials` are the sanitised scene materials; `material_of_mesh` the range-checked
    /// material index of every mesh.
    /// `mips` are the scene textures' pyramids (emissive textures weight their triangles).
    pub(crate) fn new(
        scene: &Scene,
        materials: &[ShadingMaterial],
        material_of_mesh: &[u32],
        mips: &[MipChain],
    ) -> LightSet {
        let mut groups: Vec<Vec<EmissiveTriangle>> = Vec::new();
        let mut mesh_lights: Vec<Option<(u32, Vec<u32>)>> = vec![None; scene.meshes.len()];
        for (mi, mesh) in scene.meshes.iter().enumerate() {
            let mat = &materials[material_of_mesh[mi] as usize];
            if !mat.is_emissive() {
                continue;
            }
            let mut tris = Vec::new();
            let mut index = vec![u32::MAX; mesh.indices.len()];
            for (ti, idx) in mesh.indices.iter().enumerate() {
                let Some(p) = triangle_positions(&mesh.positions, idx) else {
                    continue;
                };
                if !is_usable_triangle(p) {
                    continue;
                }
                let e1 = p[1] - p[0];
                let e2 = p[2] - p[0];
                let c = e1.cross(e2);
                let area = 0.5 * c.length();
                if !(area > 0.0 && area.is_finite()) {
                    continue;
                }
                index[ti] = tris.len() as u32;
                let texture = mat.emissive_texture.and_then(|tref| {
                    let set = if tref.tex_coord == 1 {
                        &mesh.uvs1
                    } else {
                        &mesh.uvs
                    };
                    let uvs = set.as_ref()?;
                    let corner = |k: usize| uvs.get(idx[k] as usize).copied();
                    Some((tref, [corner(0)?, corner(1)?, corner(2)?]))
                });
                let texture_mean = match texture {
                    Some((tref, _)) => mips
                        .get(tref.texture as usize)
                        .map_or(Vec3::ONE, |chain| triangle_mean(chain, &tref, mesh, ti)),
                    None => Vec3::ONE,
                };
                tris.push(EmissiveTriangle {
                    p0: p[0],
                    e1,
                    e2,
                    normal: c.normalize(),
                    area,
                    radiance: mat.emission,
                    double_sided: mat.double_sided,
                    texture,
                    texture_mean,
                });
            }
            if !tris.is_empty() {
                mesh_lights[mi] = Some((groups.len() as u32, index));
                groups.push(tris);
            }
        }
        if groups.len() > MAX_LIGHT_GROUPS {
            // Pool every group into one: shift each mesh's indices by the triangles before it.
            let offsets: Vec<u32> = groups
                .iter()
                .scan(0u32, |acc, g| {
                    let o = *acc;
                    *acc += g.len() as u32;
                    Some(o)
                })
                .collect();
            for (g, index) in mesh_lights.iter_mut().flatten() {
                let off = offsets[*g as usize];
                index
                    .iter_mut()
                    .filter(|i| **i != u32::MAX)
                    .for_each(|i| *i += off);
                *g = 0;
            }
            groups = vec![groups.into_iter().flatten().collect()];
        }
        // A group whose power is zero is dropped; a mesh pointing at it loses its entry.
        let mut area_groups = Vec::new();
        let mut renumber = Vec::new();
        for tris in groups {
            match AreaLightGroup::new(tris) {
                Some(g) => {
                    renumber.push(Some(area_groups.len() as u32));
                    area_groups.push(g);
                }
                None => renumber.push(None),
            }
        }
        for entry in mesh_lights.iter_mut() {
            if let Some((g, _)) = entry {
                match renumber[*g as usize] {
                    Some(new) => *g = new,
                    None => *entry = None,
                }
            }
        }
        LightSet {
            area_groups,
            punctual: scene.lights.iter().filter_map(Punctual::new).collect(),
            mesh_lights,
        }
    }

    /// Area density with which light sampling picks a point on triangle `triangle` of mesh
    /// `mesh` (within its group), if that triangle is an area light.
    pub(super) fn area_pdf(&self, mesh: u32, triangle: u32) -> Option<f32> {
        let (g, index) = self.mesh_lights.get(mesh as usize)?.as_ref()?;
        let i = *index.get(triangle as usize)?;
        let group = self.area_groups.get(*g as usize)?;
        let tri = group.triangles.get(i as usize)?;
        Some(group.pmf[i as usize] / tri.area)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spot_cone_follows_gltf_falloff() {
        let spot = Punctual::new(&PunctualLight::Spot {
            position: Vec3::new(0.0, 2.0, 0.0),
            direction: Vec3::NEG_Y,
            intensity: [10.0; 3],
            range: None,
            inner_cone_rad: 0.2,
            outer_cone_rad: 0.4,
        })
        .unwrap();
        let on_axis = spot.illuminate(Vec3::ZERO).unwrap();
        assert!((on_axis.irradiance.x - 10.0 / 4.0).abs() < 1e-5);
        // Halfway (in cosθ) between the cones: (½)² of the axis value, times the distance ratio.
        let c = 0.5 * (0.2f32.cos() + 0.4f32.cos());
        let angle = c.acos();
        let p = Vec3::new(2.0 * angle.tan(), 0.0, 0.0);
        let s = spot.illuminate(p).unwrap();
        let d2 = (Vec3::new(0.0, 2.0, 0.0) - p).length_squared();
        assert!((s.irradiance.x - 0.25 * 10.0 / d2).abs() < 1e-4);
        assert!(spot.illuminate(Vec3::new(5.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn range_window_cuts_off_point_lights() {
        let p = Punctual::new(&PunctualLight::Point {
            position: Vec3::ZERO,
            intensity: [1.0; 3],
            range: Some(2.0),
        })
        .unwrap();
        assert!(p.illuminate(Vec3::new(2.5, 0.0, 0.0)).is_none());
        let near = p.illuminate(Vec3::new(0.1, 0.0, 0.0)).unwrap();
        assert!((near.irradiance.x - 100.0).abs() < 0.1);
    }

    #[test]
    fn area_sampling_is_area_weighted() {
        let tri = |scale: f32| EmissiveTriangle {
            p0: Vec3::ZERO,
            e1: Vec3::X * scale,
            e2: Vec3::Y * scale,
            normal: Vec3::Z,
            area: 0.5 * scale * scale,
            radiance: Vec3::ONE,
            double_sided: false,
            texture: Default::default(),
            texture_mean: Vec3::ONE,
        };
        let g = AreaLightGroup::new(vec![tri(1.0), tri(2.0)]).unwrap();
        // Triangle areas 0.5 and 2: the first takes the first fifth of the unit interval.
        let s = g.sample(Vec2::new(0.1, 0.5)).unwrap();
        assert!((s.pdf_area - 0.2 / 0.5).abs() < 1e-5);
        let s = g.sample(Vec2::new(0.5, 0.5)).unwrap();
        assert!((s.pdf_area - 0.8 / 2.0).abs() < 1e-5);
    }
}
