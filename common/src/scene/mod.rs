//! The scene model every stage shares: world-space triangle meshes with an object id and a
//! material, punctual lights, emissive triangles as area lights, and the scene's own cameras.
//!
//! Units: metres; radiance in W·sr⁻¹·m⁻² per linear-RGB channel; point/spot intensity in
//! W·sr⁻¹; directional irradiance in W·m⁻². Loaders ([`crate::gltf_loader`],
//! [`crate::obj_loader`]) flatten node hierarchies into world space, so renderers never see a
//! transform.

use glam::{DVec3, Vec2, Vec3};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::frame::MaterialClass;

/// Roughness below which a non-mirror, non-transmissive surface counts as glossy
/// (view-dependent enough that warping it may be visibly wrong).
pub const GLOSSY_ROUGHNESS: f32 = 0.5;

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Scene {
    pub meshes: Vec<Mesh>,
    pub materials: Vec<Material>,
    pub textures: Vec<Texture>,
    pub lights: Vec<PunctualLight>,
    pub cameras: Vec<SceneCamera>,
    /// Content digest (blake3 hex) of everything that determines the pixels; part of every
    /// cache key derived from this scene.
    pub digest: String,
}

/// One object: a triangle mesh in world space.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Mesh {
    /// Item-buffer id, unique per mesh, ≥ 1 (0 is background).
    pub object_id: u32,
    pub name: String,
    /// Index into [`Scene::materials`].
    pub material: u32,
    pub positions: Vec<Vec3>,
    /// Per-vertex shading normals (unit); `None`: use face normals.
    pub normals: Option<Vec<Vec3>>,
    /// Per-vertex texture coordinates (`TEXCOORD_0`).
    pub uvs: Option<Vec<Vec2>>,
    pub indices: Vec<[u32; 3]>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Material {
    pub name: String,
    /// Linear RGB albedo (diffuse reflectance, or specular colour of metals).
    pub base_color: [f32; 3],
    pub base_color_texture: Option<TextureRef>,
    /// Emitted radiance, W·sr⁻¹·m⁻² (emissive factor × emissive strength already applied).
    pub emission: [f32; 3],
    pub metallic: f32,
    /// Perceptual roughness in [0, 1] (GGX α = roughness²).
    pub roughness: f32,
    /// A perfect mirror (OBJ `illum 5`): reflects `mirror_color`.
    pub mirror: bool,
    pub mirror_color: [f32; 3],
    /// Fraction of light transmitted by refraction (`KHR_materials_transmission`, OBJ `illum 7`).
    pub transmission: f32,
    /// Index of refraction (`KHR_materials_ior`, OBJ `Ni`).
    pub ior: f32,
    /// Transmittance tint applied to refracted light.
    pub transmission_color: [f32; 3],
    pub double_sided: bool,
}

impl Default for Material {
    fn default() -> Self {
        Material {
            name: String::new(),
            base_color: [0.8, 0.8, 0.8],
            base_color_texture: None,
            emission: [0.0; 3],
            metallic: 0.0,
            roughness: 1.0,
            mirror: false,
            mirror_color: [1.0; 3],
            transmission: 0.0,
            ior: 1.5,
            transmission_color: [1.0; 3],
            double_sided: true,
        }
    }
}

impl Material {
    pub fn is_emissive(&self) -> bool {
        self.emission.iter().any(|&e| e > 0.0)
    }

    /// The class that decides how far warped predictions of this surface can be trusted.
    pub fn class(&self) -> MaterialClass {
        if self.mirror {
            MaterialClass::Mirror
        } else if self.transmission > 0.0 {
            MaterialClass::Transmissive
        } else if self.roughness < GLOSSY_ROUGHNESS && (self.metallic > 0.0 || self.roughness < 0.3)
        {
            MaterialClass::Glossy
        } else {
            MaterialClass::Diffuse
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct TextureRef {
    /// Index into [`Scene::textures`].
    pub texture: u32,
    /// UV transform (`KHR_texture_transform`) as a 2×3 affine matrix, row-major.
    pub uv_transform: [[f32; 3]; 2],
}

/// A decoded texture, linear RGB (sRGB decoded), row-major from the top.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Texture {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub texels: Vec<[f32; 3]>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub enum PunctualLight {
    Point {
        position: Vec3,
        /// Radiant intensity, W·sr⁻¹ per channel.
        intensity: [f32; 3],
        /// Range beyond which the light is cut off (glTF `range`); `None`: infinite.
        range: Option<f32>,
    },
    Spot {
        position: Vec3,
        /// Unit direction the spot points to.
        direction: Vec3,
        intensity: [f32; 3],
        range: Option<f32>,
        inner_cone_rad: f32,
        outer_cone_rad: f32,
    },
    Directional {
        /// Unit direction the light travels in.
        direction: Vec3,
        /// Irradiance on a surface facing the light, W·m⁻² per channel.
        irradiance: [f32; 3],
    },
}

/// A camera defined by the scene file.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SceneCamera {
    pub name: String,
    pub position: DVec3,
    pub rotation: glam::DQuat,
    pub yfov_deg: f64,
    /// Width / height the file asks for, if any.
    pub aspect_ratio: Option<f64>,
}

impl SceneCamera {
    pub fn to_camera(&self, width: u32, height: u32) -> Camera {
        Camera {
            position: self.position,
            rotation: self.rotation,
            yfov_deg: self.yfov_deg,
            width,
            height,
        }
    }
}

/// Axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: Vec3,
    pub max: Vec3,
}

impl Scene {
    pub fn triangle_count(&self) -> usize {
        self.meshes.iter().map(|m| m.indices.len()).sum()
    }

    /// Does any material have a view-dependent (glossy, mirror, transmissive) class?
    pub fn has_specular_materials(&self) -> bool {
        self.materials.iter().any(|m| m.class().is_specular())
    }

    /// Does the scene have any light at all (punctual or emissive triangles)?
    pub fn has_lights(&self) -> bool {
        !self.lights.is_empty()
            || self
                .meshes
                .iter()
                .any(|m| self.materials[m.material as usize].is_emissive() && !m.indices.is_empty())
    }

    pub fn bounds(&self) -> Option<Bounds> {
        let mut it = self.meshes.iter().flat_map(|m| m.positions.iter());
        let first = *it.next()?;
        let (min, max) = it.fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p)));
        Some(Bounds { min, max })
    }

    /// A camera that frames the bounding box from the front (+z), for scenes without one.
    pub fn auto_camera(&self, width: u32, height: u32) -> Camera {
        let b = self.bounds().unwrap_or(Bounds {
            min: Vec3::splat(-1.0),
            max: Vec3::splat(1.0),
        });
        let centre = ((b.min + b.max) * 0.5).as_dvec3();
        let radius = ((b.max - b.min).length() as f64 * 0.5).max(1e-3);
        let yfov_deg: f64 = 45.0;
        let distance = radius / (0.5 * yfov_deg.to_radians()).sin();
        let dir = DVec3::new(0.35, 0.3, 1.0).normalize();
        Camera::look_at(
            centre + dir * distance,
            centre,
            DVec3::Y,
            yfov_deg,
            width,
            height,
        )
        .expect("auto camera from a finite bounding box is valid")
    }
}

/// How to load a scene.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Add a default light (a headlight-style directional light plus a dim sky) when the scene
    /// has none, instead of refusing it. For viewing test assets that carry no lights.
    pub default_light: bool,
}

/// Load a glTF (`.gltf`, `.glb`) or Wavefront OBJ (`.obj`) scene, by extension.
pub fn load(path: &std::path::Path, options: &LoadOptions) -> crate::Result<Scene> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("gltf") | Some("glb") => crate::gltf_loader::load(path, options),
        Some("obj") => crate::obj_loader::load(path, options),
        _ => Err(crate::Error::scene(
            path,
            "unknown scene format: expected .gltf, .glb or .obj",
        )),
    }
}
