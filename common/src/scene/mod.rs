//! The scene model every stage shares: world-space triangle meshes with an object id and a
//! material, punctual lights, emissive triangles as area lights, and the scene's own cameras.
//!
//! Units: metres; radiance in W·sr⁻¹·m⁻² per linear-RGB channel; point/spot intensity in
//! W·sr⁻¹; directional irradiance in W·m⁻². Loaders ([`crate::gltf_loader`],
//! [`crate::obj_loader`]) flatten node hierarchies into world space, so renderers never see a
//! transform.

use glam::{DVec3, Vec2, Vec3, Vec4};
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
    /// The environment image the job lights the scene with (`[render] environment` naming a
    /// file or the built-in sky), read by the loader ([`LoadOptions::environment`]).
    #[serde(default)]
    pub environment: Option<crate::environment::EnvironmentImage>,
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
    /// Per-vertex texture coordinates (`TEXCOORD_0`), glTF convention: (0, 0) is the top-left
    /// corner of the image, v grows downwards (the OBJ loader flips v to match).
    pub uvs: Option<Vec<Vec2>>,
    /// The second set (`TEXCOORD_1`), read only when a material's texture asks for it.
    #[serde(default)]
    pub uvs1: Option<Vec<Vec2>>,
    /// Per-vertex tangents for normal mapping: xyz the unit tangent (direction of growing u),
    /// w = ±1 the handedness (bitangent = w · normal × tangent), as glTF's `TANGENT`. Present
    /// only when a material of the mesh has a normal map (generated with MikkTSpace when the
    /// file has none).
    #[serde(default)]
    pub tangents: Option<Vec<Vec4>>,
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
    /// glTF transmission without `KHR_materials_volume` (or with zero thickness): an
    /// infinitely thin surface that lets light through without bending it. Otherwise (OBJ
    /// glass, glTF volumes, scenes built in code) the mesh bounds a solid that refracts.
    #[serde(default)]
    pub thin_walled: bool,
    /// Absorption coefficient inside the solid, m⁻¹ per channel (`KHR_materials_volume`:
    /// −ln(attenuationColor) / attenuationDistance; Beer–Lambert); zero: clear.
    #[serde(default)]
    pub attenuation: [f32; 3],
    pub double_sided: bool,
    /// Roughness (G channel) and metalness (B), linear, multiplying `roughness` and `metallic`.
    #[serde(default)]
    pub metallic_roughness_texture: Option<TextureRef>,
    /// Linear RGB (sRGB decoded) multiplying `emission`.
    #[serde(default)]
    pub emissive_texture: Option<TextureRef>,
    /// R channel, linear, multiplying `transmission`.
    #[serde(default)]
    pub transmission_texture: Option<TextureRef>,
    /// Tangent-space normal map.
    #[serde(default)]
    pub normal_texture: Option<NormalTexture>,
    /// How coverage (`alpha` × the base-colour texture's alpha) is used.
    #[serde(default)]
    pub alpha_mode: AlphaMode,
    /// Coverage factor (glTF `baseColorFactor[3]`).
    #[serde(default = "one")]
    pub alpha: f32,
    /// The material follows the glTF BRDF (glTF materials: true): rough (diffuse-class) points
    /// keep the whole BRDF — the dielectric layer's Fresnel reflection over the diffuse base, a
    /// metal's GGX lobe — instead of being shaded as pure Lambertian with the base colour, and
    /// the dielectric layer's F0 is ((ior − 1)/(ior + 1))² × `specular_color` (clamped to 1),
    /// weighted by `specular` (`KHR_materials_ior`, `KHR_materials_specular`). OBJ `Kd`
    /// surfaces and scenes built in code: false (their diffuse colour is a Lambertian albedo
    /// by definition, and a glossy lobe has F0 = 0.04).
    #[serde(default)]
    pub gltf_brdf: bool,
    /// `KHR_materials_specular` `specularFactor`: the weight of the dielectric layer.
    #[serde(default = "one")]
    pub specular: f32,
    /// `KHR_materials_specular` `specularColorFactor`: the dielectric F0's colour.
    #[serde(default = "white")]
    pub specular_color: [f32; 3],
    /// `specularTexture`: its alpha multiplies `specular` …
    #[serde(default)]
    pub specular_texture: Option<TextureRef>,
    /// … and `specularColorTexture` (sRGB decoded) `specular_color`.
    #[serde(default)]
    pub specular_color_texture: Option<TextureRef>,
    /// `KHR_materials_sheen`: the sheen's linear colour (black: no sheen) …
    #[serde(default)]
    pub sheen_color: [f32; 3],
    /// … times this texture (sRGB decoded) …
    #[serde(default)]
    pub sheen_color_texture: Option<TextureRef>,
    /// … and its perceptual roughness, times the alpha of this texture.
    #[serde(default)]
    pub sheen_roughness: f32,
    #[serde(default)]
    pub sheen_roughness_texture: Option<TextureRef>,
    /// `KHR_materials_clearcoat`: the coat's weight (× the R channel of its texture) …
    #[serde(default)]
    pub clearcoat: f32,
    #[serde(default)]
    pub clearcoat_texture: Option<TextureRef>,
    /// … and its perceptual roughness (× the G channel of its texture).
    #[serde(default)]
    pub clearcoat_roughness: f32,
    #[serde(default)]
    pub clearcoat_roughness_texture: Option<TextureRef>,
    /// The coat's own tangent-space normal map (`clearcoatNormalTexture`); without one the
    /// coat follows the interpolated normal.
    #[serde(default)]
    pub clearcoat_normal_texture: Option<NormalTexture>,
}

fn white() -> [f32; 3] {
    [1.0; 3]
}

fn one() -> f32 {
    1.0
}

/// glTF `alphaMode`: what a surface's coverage means.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum AlphaMode {
    /// Coverage is ignored.
    #[default]
    Opaque,
    /// A surface exists where its coverage is at least `cutoff` and nowhere else.
    Mask { cutoff: f32 },
    /// Coverage is the fraction of light the surface stops; the rest passes straight through.
    Blend,
}

/// A tangent-space normal map: RGB in [0, 1] encodes a unit normal in (tangent, bitangent,
/// normal) coordinates as `2·rgb − 1`; x and y are scaled by `scale` (glTF `normalTexture`).
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct NormalTexture {
    pub texture: TextureRef,
    pub scale: f32,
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
            thin_walled: false,
            attenuation: [0.0; 3],
            double_sided: true,
            metallic_roughness_texture: None,
            emissive_texture: None,
            transmission_texture: None,
            normal_texture: None,
            alpha_mode: AlphaMode::Opaque,
            alpha: 1.0,
            gltf_brdf: false,
            specular: 1.0,
            specular_color: [1.0; 3],
            specular_texture: None,
            specular_color_texture: None,
            sheen_color: [0.0; 3],
            sheen_color_texture: None,
            sheen_roughness_texture: None,
            sheen_roughness: 0.0,
            clearcoat: 0.0,
            clearcoat_texture: None,
            clearcoat_roughness: 0.0,
            clearcoat_roughness_texture: None,
            clearcoat_normal_texture: None,
        }
    }
}

impl Material {
    pub fn is_emissive(&self) -> bool {
        self.emission.iter().any(|&e| e > 0.0)
    }

    /// The class that decides how far warped predictions of this surface can be trusted, from
    /// its factors. A textured material's texels can differ: renderers classify each hit with
    /// [`MaterialClass::of_surface`] and the texel values.
    pub fn class(&self) -> MaterialClass {
        MaterialClass::of_surface(
            self.mirror,
            self.transmission,
            self.metallic,
            self.roughness,
        )
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct TextureRef {
    /// Index into [`Scene::textures`].
    pub texture: u32,
    /// UV transform (`KHR_texture_transform`) as a 2×3 affine matrix, row-major.
    pub uv_transform: [[f32; 3]; 2],
    /// Texture-coordinate set: 0 ([`Mesh::uvs`]) or 1 ([`Mesh::uvs1`]).
    #[serde(default)]
    pub tex_coord: u32,
    /// The sampler's wrap modes along u and v (glTF `wrapS`, `wrapT`).
    #[serde(default)]
    pub wrap: [TextureWrap; 2],
}

impl TextureRef {
    /// Texture `texture` at texture coordinates set 0, untransformed, repeating.
    pub fn plain(texture: u32) -> TextureRef {
        TextureRef {
            texture,
            uv_transform: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            tex_coord: 0,
            wrap: [TextureWrap::Repeat; 2],
        }
    }
}

/// How texture coordinates outside [0, 1] are mapped back into the image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum TextureWrap {
    #[default]
    Repeat,
    ClampToEdge,
    MirroredRepeat,
}

/// A decoded texture, row-major from the top: linear RGB (colour textures are sRGB decoded,
/// data textures as stored) and, for images that have one, the alpha channel.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Texture {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub texels: Vec<[f32; 3]>,
    /// Linear alpha per texel; empty for images without alpha (opaque).
    #[serde(default)]
    pub alpha: Vec<f32>,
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

    /// Does the scene have any light at all (punctual or emissive triangles)?
    pub fn has_lights(&self) -> bool {
        !self.lights.is_empty()
            || self.meshes.iter().any(|m| {
                !m.indices.is_empty()
                    && self
                        .materials
                        .get(m.material as usize)
                        .is_some_and(Material::is_emissive)
            })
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
        // In f64: the diagonal of a box wider than ~1.8e19 overflows f32.
        let (min, max) = (b.min.as_dvec3(), b.max.as_dvec3());
        let centre = (min + max) * 0.5;
        let radius = ((max - min).length() * 0.5).max(1e-3);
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

/// Largest distance of a vertex from the origin, metres (a light year is ~9.5e15 m).
const MAX_COORDINATE_M: f32 = 1e15;

/// How to load a scene.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// When the scene has no light at all, add `Scene::default_light` (one directional
    /// "headlight") and warn, instead of refusing the scene. For viewing test assets that carry
    /// no lights.
    pub default_light: bool,
    /// The environment the job lights the scene with (`[render] environment`, a file path
    /// already resolved): a scene without lights of its own is fine, and an image environment
    /// is read into [`Scene::environment`].
    pub environment: Option<crate::render_settings::Environment>,
}

/// Irradiance of the default light on a surface facing it, W·m⁻²: π, so that a white
/// Lambertian surface facing it has radiance 1.
const DEFAULT_LIGHT_IRRADIANCE: f32 = std::f32::consts::PI;

impl Scene {
    /// The blake3 digest (hex) of everything in the scene that can change a pixel or a camera
    /// lookup: meshes (ids, names, materials, positions, normals, uvs, indices), materials,
    /// textures, lights and cameras, fed in a fixed order as little-endian bytes. Loaders
    /// store it in [`Scene::digest`].
    pub fn compute_digest(&self) -> String {
        // The digest is a cache key: the bytes fed and their order must never change (the
        // `DigestWriter` methods each feed one item, in the order below).
        let mut h = DigestWriter(blake3::Hasher::new());
        h.bytes(b"glimpse-scene-v2");
        h.u64(self.meshes.len() as u64);
        for m in &self.meshes {
            h.mesh(m);
        }
        h.u64(self.materials.len() as u64);
        for m in &self.materials {
            h.material(m);
        }
        h.u64(self.textures.len() as u64);
        for t in &self.textures {
            h.texture(t);
        }
        h.u64(self.lights.len() as u64);
        for l in &self.lights {
            h.light(l);
        }
        h.u64(self.cameras.len() as u64);
        for c in &self.cameras {
            h.camera(c);
        }
        // Only scenes lit by an image carry it (every other digest stays as it was).
        if let Some(env) = &self.environment {
            h.environment(env);
        }
        h.0.finalize().to_hex().to_string()
    }

    /// A scene camera by name, or else by its index in [`Scene::cameras`] (`"0"`, `"1"`, …).
    pub fn find_camera(&self, name_or_index: &str) -> Option<&SceneCamera> {
        if let Some(c) = self.cameras.iter().find(|c| c.name == name_or_index) {
            return Some(c);
        }
        name_or_index
            .trim()
            .parse::<usize>()
            .ok()
            .and_then(|i| self.cameras.get(i))
    }

    /// The light [`LoadOptions::default_light`] adds: one directional light of irradiance
    /// [`DEFAULT_LIGHT_IRRADIANCE`] travelling along the view direction of the scene's first
    /// camera, or of [`Scene::auto_camera`] when it has none (a "headlight": everything the
    /// camera sees is lit, nothing else is added).
    fn default_light(&self) -> PunctualLight {
        let direction = match self.cameras.first() {
            Some(c) => c.rotation * DVec3::NEG_Z,
            None => self.auto_camera(64, 64).forward(),
        };
        PunctualLight::Directional {
            direction: direction.normalize().as_vec3(),
            irradiance: [DEFAULT_LIGHT_IRRADIANCE; 3],
        }
    }

    /// What both loaders do last: refuse empty or unlit scenes (or add the default light),
    /// and fill [`Scene::digest`]. `no_light_hint` is appended to the no-light error.
    pub(crate) fn finish_load(
        mut self,
        path: &std::path::Path,
        options: &LoadOptions,
        no_light_hint: &str,
    ) -> crate::Result<Scene> {
        if self.triangle_count() == 0 {
            return Err(crate::Error::scene(path, "the scene has no triangles"));
        }
        if let Some(b) = self.bounds() {
            let extent = b.min.abs().max(b.max.abs()).max_element();
            if extent > MAX_COORDINATE_M {
                return Err(crate::Error::scene(
                    path,
                    format!(
                        "the scene reaches {extent:e} m from the origin: coordinates beyond \
                         ±{MAX_COORDINATE_M:e} m are refused (single-precision ray tracing \
                         cannot resolve them)"
                    ),
                ));
            }
        }
        if let Some(env) = &options.environment {
            self.environment = match env {
                crate::render_settings::Environment::Uniform(_) => None,
                e if e.is_sky() => Some(crate::environment::sky(
                    crate::environment::SKY_SIZE[0],
                    crate::environment::SKY_SIZE[1],
                )),
                crate::render_settings::Environment::Image(file) => {
                    Some(crate::environment::load(file)?)
                }
            };
        }
        if !self.has_lights() && options.environment.is_none() {
            if options.default_light {
                tracing::warn!(
                    path = %path.display(),
                    "the scene has no light (no emissive surface, no punctual light): adding a \
                     default directional headlight"
                );
                let light = self.default_light();
                self.lights.push(light);
            } else {
                return Err(crate::Error::scene(
                    path,
                    format!(
                        "the scene has no light: no emissive material on any triangle and no \
                         punctual light{no_light_hint}; add a light to the scene, light it with an \
                         environment (`[render] environment = [r, g, b]`, a .hdr/.exr file or \
                         \"sky\" in the job, `--environment R,G,B|FILE|sky` for `glimpse \
                         render`), or load it with the \
                         default-light option to view it under a headlight"
                    ),
                ));
            }
        }
        self.digest = self.compute_digest();
        Ok(self)
    }
}

struct DigestWriter(blake3::Hasher);

impl DigestWriter {
    fn bytes(&mut self, b: &[u8]) {
        self.0.update(b);
    }
    fn u8(&mut self, v: u8) {
        self.0.update(&[v]);
    }
    fn u32(&mut self, v: u32) {
        self.0.update(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.update(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.0.update(s.as_bytes());
    }
    fn f32s(&mut self, vs: &[f32]) {
        for v in vs {
            self.0.update(&v.to_bits().to_le_bytes());
        }
    }
    fn f64s(&mut self, vs: &[f64]) {
        for v in vs {
            self.0.update(&v.to_bits().to_le_bytes());
        }
    }
    fn texture_ref(&mut self, t: Option<&TextureRef>) {
        match t {
            Some(t) => {
                self.u8(1);
                self.u32(t.texture);
                self.f32s(&t.uv_transform[0]);
                self.f32s(&t.uv_transform[1]);
                self.u32(t.tex_coord);
                for w in t.wrap {
                    self.u8(w as u8);
                }
            }
            None => self.u8(0),
        }
    }

    /// One mesh for [`Scene::compute_digest`]: id, name, material, then the vertex
    /// attributes (each optional one after a presence byte) and the triangles.
    fn mesh(&mut self, m: &Mesh) {
        self.u32(m.object_id);
        self.str(&m.name);
        self.u32(m.material);
        self.u64(m.positions.len() as u64);
        for p in &m.positions {
            self.f32s(&p.to_array());
        }
        match &m.normals {
            Some(ns) => {
                self.u8(1);
                for n in ns {
                    self.f32s(&n.to_array());
                }
            }
            None => self.u8(0),
        }
        for set in [&m.uvs, &m.uvs1] {
            match set {
                Some(uvs) => {
                    self.u8(1);
                    for uv in uvs {
                        self.f32s(&uv.to_array());
                    }
                }
                None => self.u8(0),
            }
        }
        match &m.tangents {
            Some(ts) => {
                self.u8(1);
                for t in ts {
                    self.f32s(&t.to_array());
                }
            }
            None => self.u8(0),
        }
        self.u64(m.indices.len() as u64);
        for t in &m.indices {
            self.u32(t[0]);
            self.u32(t[1]);
            self.u32(t[2]);
        }
    }

    /// One material for [`Scene::compute_digest`]: every factor and texture slot, in a fixed
    /// order.
    fn material(&mut self, m: &Material) {
        self.str(&m.name);
        self.f32s(&m.base_color);
        self.texture_ref(m.base_color_texture.as_ref());
        self.f32s(&m.emission);
        self.f32s(&[m.metallic, m.roughness]);
        self.u8(m.mirror as u8);
        self.f32s(&m.mirror_color);
        self.f32s(&[m.transmission, m.ior]);
        self.f32s(&m.transmission_color);
        self.u8(m.double_sided as u8);
        self.texture_ref(m.metallic_roughness_texture.as_ref());
        self.texture_ref(m.emissive_texture.as_ref());
        self.texture_ref(m.transmission_texture.as_ref());
        self.texture_ref(m.normal_texture.as_ref().map(|n| &n.texture));
        self.f32s(&[m.normal_texture.map_or(0.0, |n| n.scale), m.alpha]);
        self.u8(m.gltf_brdf as u8);
        self.f32s(&[m.specular]);
        self.f32s(&m.specular_color);
        self.f32s(&[m.clearcoat, m.clearcoat_roughness]);
        self.texture_ref(m.clearcoat_texture.as_ref());
        self.texture_ref(m.clearcoat_roughness_texture.as_ref());
        self.texture_ref(m.clearcoat_normal_texture.as_ref().map(|n| &n.texture));
        self.f32s(&[m.clearcoat_normal_texture.map_or(0.0, |n| n.scale)]);
        self.u8(m.thin_walled as u8);
        self.f32s(&m.attenuation);
        self.f32s(&m.sheen_color);
        self.f32s(&[m.sheen_roughness]);
        self.texture_ref(m.sheen_color_texture.as_ref());
        self.texture_ref(m.sheen_roughness_texture.as_ref());
        self.texture_ref(m.specular_texture.as_ref());
        self.texture_ref(m.specular_color_texture.as_ref());
        match m.alpha_mode {
            AlphaMode::Opaque => self.u8(0),
            AlphaMode::Mask { cutoff } => {
                self.u8(1);
                self.f32s(&[cutoff]);
            }
            AlphaMode::Blend => self.u8(2),
        }
    }

    /// One texture for [`Scene::compute_digest`]: name, size, texels and alpha.
    fn texture(&mut self, t: &Texture) {
        self.str(&t.name);
        self.u32(t.width);
        self.u32(t.height);
        self.u64(t.texels.len() as u64);
        for texel in &t.texels {
            self.f32s(texel);
        }
        self.u64(t.alpha.len() as u64);
        self.f32s(&t.alpha);
    }

    /// One punctual light for [`Scene::compute_digest`]: its kind (0 point, 1 spot,
    /// 2 directional), then its parameters.
    fn light(&mut self, l: &PunctualLight) {
        match l {
            PunctualLight::Point {
                position,
                intensity,
                range,
            } => {
                self.u8(0);
                self.f32s(&position.to_array());
                self.f32s(intensity);
                self.f32s(&[range.unwrap_or(f32::INFINITY)]);
            }
            PunctualLight::Spot {
                position,
                direction,
                intensity,
                range,
                inner_cone_rad,
                outer_cone_rad,
            } => {
                self.u8(1);
                self.f32s(&position.to_array());
                self.f32s(&direction.to_array());
                self.f32s(intensity);
                self.f32s(&[
                    range.unwrap_or(f32::INFINITY),
                    *inner_cone_rad,
                    *outer_cone_rad,
                ]);
            }
            PunctualLight::Directional {
                direction,
                irradiance,
            } => {
                self.u8(2);
                self.f32s(&direction.to_array());
                self.f32s(irradiance);
            }
        }
    }

    /// One scene camera for [`Scene::compute_digest`].
    fn camera(&mut self, c: &SceneCamera) {
        self.str(&c.name);
        self.f64s(&c.position.to_array());
        self.f64s(&c.rotation.to_array());
        self.f64s(&[c.yfov_deg, c.aspect_ratio.unwrap_or(0.0)]);
    }

    /// The environment image that lights the scene, for [`Scene::compute_digest`].
    fn environment(&mut self, env: &crate::environment::EnvironmentImage) {
        self.bytes(b"environment");
        self.u32(env.width);
        self.u32(env.height);
        let bytes: Vec<u8> = env
            .texels
            .iter()
            .flatten()
            .flat_map(|v| v.to_bits().to_le_bytes())
            .collect();
        self.bytes(&bytes);
    }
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
