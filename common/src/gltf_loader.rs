//! glTF 2.0 loader (`.gltf` + `.bin` + images, or `.glb`): flattens the default scene's node
//! hierarchy into world-space [`Scene`] meshes, materials, lights and cameras.
//!
//! - **Geometry.** Every mesh primitive instanced by a node becomes one [`Mesh`] with its own
//!   object id (1, 2, … in depth-first node order). Positions are transformed by the node's
//!   world matrix (f64), normals by its inverse transpose; a mirroring transform (negative
//!   determinant) flips the winding so faces keep their orientation. `TRIANGLES`,
//!   `TRIANGLE_STRIP` and `TRIANGLE_FAN` are converted to triangle lists; points and lines are
//!   skipped with a warning. A skinned node's primitives are posed by linear-blend skinning
//!   ([`crate::skin`], `JOINTS_0`/`WEIGHTS_0`) with its joints at time 0 of the file's
//!   animations, their rest transforms where no channel drives them (the node's own transform
//!   is ignored, as glTF prescribes). Morph targets displace positions, normals and tangents
//!   by their weights at time 0 (a channel's, else the node's or the mesh's defaults), before
//!   skinning. [`load_with_animation`] keeps skins whose joints animate
//!   ([`crate::skin::SkinBinding`]) and weights that animate ([`MorphBinding`]) to be posed
//!   at every frame's time.
//! - **Materials.** The metallic-roughness model per texel: base colour = `baseColorFactor` ×
//!   texture (decoded from sRGB), metalness and roughness factors × the metallic-roughness
//!   texture (B and G, linear), emission = `emissiveFactor` × `KHR_materials_emissive_strength`
//!   × the emissive texture (sRGB), read as radiance in W·sr⁻¹·m⁻²;
//!   `KHR_materials_transmission` factor × texture (R), `KHR_materials_ior` (the dielectric F0
//!   and refraction; transmitted light is tinted by the base colour, as glTF prescribes) and
//!   `KHR_materials_specular` (factors × textures: the weight in the alpha channel, the
//!   colour in RGB);
//!   `KHR_materials_clearcoat` (weight and roughness, factors × textures, and the coat's own
//!   normal map); the tangent-space normal map with
//!   its scale (the file's `TANGENT`, else MikkTSpace tangents, [`crate::tangents`]);
//!   `alphaMode` with `alphaCutoff` and the coverage of `baseColorFactor[3]` × the base
//!   texture's alpha. Every texture keeps its `KHR_texture_transform`, its `texCoord` set
//!   (0 or 1) and its sampler's wrap modes; each image is decoded once per colour space it is used
//!   in. The occlusion texture is not read: a ray tracer computes occlusion itself. A material
//!   with metallic = 1 and roughness = 0 and no metallic-roughness texture is a perfect mirror
//!   (`mirror = true`, `mirror_color` = base colour). Primitives without a material get
//!   [`Material::default`] (diffuse 0.8 grey), not glTF's default white metal. Rough points keep
//!   the whole glTF BRDF (`gltf_brdf`: the dielectric layer's Fresnel over the diffuse
//!   base, a rough metal's GGX lobe).
//!   Transmission is thin-walled (no bending) unless `KHR_materials_volume` gives a
//!   thickness: then the mesh bounds a refracting solid with Beer–Lambert absorption from
//!   `attenuationColor` and `attenuationDistance`. `KHR_materials_sheen`: colour factor ×
//!   texture, roughness factor (its texture is not read, with a warning). Other extensions are
//!   ignored with a
//!   warning; an
//!   unsupported *required* extension is an error.
//! - **Lights.** `KHR_lights_punctual` point, spot and directional lights. glTF gives point
//!   and spot intensities in candela (lm·sr⁻¹) and directional ones in lux (lm·m⁻²); we
//!   convert photometric to radiometric units at **683 lm/W** (the luminous efficacy of
//!   555 nm light) per RGB channel: `intensity_W_per_sr = colour × candela / 683`,
//!   `irradiance_W_per_m2 = colour × lux / 683`.
//! - **Cameras.** Perspective cameras instanced by nodes, in node order, named by the camera's
//!   name, else the node's name, else `camera<index>`; found with [`Scene::find_camera`] by
//!   name or index. Orthographic cameras are skipped with a warning.
//! - **Animations.** `load` poses every node at time 0 of the file's animations;
//!   [`load_with_animation`] gives the rest pose and also returns the
//!   node animations as a [`SceneAnimation`] bound to the baked meshes and lights (the dynamic
//!   mode poses the scene per frame with it).
//! - Malformed files are [`crate::Error::Scene`] naming the file, missing ones
//!   [`crate::Error::Io`]; nothing panics. The file, its buffers and images are read through
//!   `crate::asset` (confined to the scene's folder, regular files only, bounded) or from
//!   `data:` URIs; no other URI scheme is followed.

use std::collections::HashMap;
use std::path::Path;

use glam::{DMat3, DMat4, DQuat, DVec3, Vec2, Vec3, Vec4};
use gltf::mesh::Mode;

use crate::animation::{
    AnimNode, Channel, Interpolation, LightBinding, MeshBinding, SceneAnimation, Trs,
};
use crate::asset::AssetScope;
use crate::error::{Error, Result};
use crate::morph::{MorphBinding, MorphTarget};
use crate::scene::{
    AlphaMode, LoadOptions, Material, Mesh, NormalTexture, PunctualLight, Scene, SceneCamera,
    Texture, TextureRef, TextureWrap,
};

/// Luminous efficacy used to turn glTF's photometric light units into radiometric ones, lm/W.
const LUMENS_PER_WATT: f32 = 683.0;

/// Deepest node hierarchy accepted (the traversal recurses).
const MAX_NODE_DEPTH: usize = 256;

/// Extensions this loader reads (some partly, see the module header).
const SUPPORTED_EXTENSIONS: &[&str] = &[
    "KHR_lights_punctual",
    "KHR_materials_transmission",
    "KHR_materials_ior",
    "KHR_materials_emissive_strength",
    "KHR_materials_specular",
    "KHR_materials_clearcoat",
    "KHR_materials_sheen",
    "KHR_materials_volume",
    "KHR_texture_transform",
];

pub(crate) fn load(path: &Path, options: &LoadOptions) -> Result<Scene> {
    let (scene, _, animations) = import(path, options, false)?;
    if animations > 0 {
        tracing::info!(
            path = %path.display(),
            "the file has animations: loaded posed at time 0 (the dynamic mode plays them, \
             reading them with `load_with_animation`)"
        );
    }
    Ok(scene)
}

/// `load`, plus the file's node animations as a [`SceneAnimation`] bound to the baked
/// meshes and lights (every node on the way to a mesh or light is an animation node, in
/// depth-first order, so parents come first), the skins and morphs that animate. All
/// animations of the file play together. When the file animates
/// anything, [`Scene::digest`] also covers the animation (it determines the posed pixels).
pub fn load_with_animation(path: &Path, options: &LoadOptions) -> Result<(Scene, SceneAnimation)> {
    import(path, options, true).map(|(scene, animation, _)| (scene, animation))
}

fn import(
    path: &Path,
    options: &LoadOptions,
    with_animation: bool,
) -> Result<(Scene, SceneAnimation, usize)> {
    let (document, buffers, images) = import_files(path)?;
    let animations = document.animations().count();
    check_animation_targets(path, &document)?;
    // Accessors are checked before they are read, but a panic deep in the gltf crate's
    // readers must still come out as an error naming the file.
    let built = without_panics(path, "data", || {
        let mut builder = Builder::new(path, &document, &buffers, &images);
        builder.keep_animated = with_animation;
        builder.build()?;
        builder.read_animations()?;
        builder.pose_skins(0.0)?;
        if !with_animation && builder.has_channels {
            // One pose for a still scene: every node, rigid or a skin's joint, at time 0.
            builder
                .animation
                .validate(&builder.scene)
                .map_err(|e| Error::scene(path, format!("animation: {e}")))?;
            builder.scene = builder.animation.pose_scene(&builder.scene, 0.0);
        }
        Ok::<_, Error>((builder.scene, builder.animation, builder.has_channels))
    })?;
    let (scene, mut animation, has_channels) = built?;
    let mut scene = scene.finish_load(path, options, "")?;
    if !with_animation {
        return Ok((scene, animation, animations));
    }
    if !has_channels && animation.morphs.is_empty() {
        animation = SceneAnimation::default();
    } else {
        animation
            .validate(&scene)
            .map_err(|e| Error::scene(path, format!("animation: {e}")))?;
        let mut hasher = blake3::Hasher::new();
        hasher.update(scene.digest.as_bytes());
        hasher.update(
            serde_json::to_string(&animation)
                .expect("an animation serialises")
                .as_bytes(),
        );
        scene.digest = hasher.finalize().to_hex().to_string();
    }
    Ok((scene, animation, animations))
}

struct Builder<'a> {
    path: &'a Path,
    document: &'a gltf::Document,
    buffers: &'a [gltf::buffer::Data],
    images: &'a [gltf::image::Data],
    scene: Scene,
    /// glTF material index (None: no material) → index into `scene.materials`.
    material_map: HashMap<Option<usize>, u32>,
    /// (glTF image index, decoded as sRGB) → index into `scene.textures`.
    texture_map: HashMap<(usize, bool), u32>,
    /// Warnings already given, to say each once per file.
    warned: std::collections::BTreeSet<String>,
    /// Every visited node as an animation node (depth-first, parents first) …
    animation: SceneAnimation,
    /// … and where each glTF node went in `animation.nodes`.
    anim_index: HashMap<usize, usize>,
    has_channels: bool,
    /// Meshes of skinned nodes, still in their bind (mesh) space until [`Builder::pose_skins`].
    skinned: Vec<SkinnedMesh>,
    /// Morph-target weight channels of the file's animations, by glTF node index (they
    /// override the node's and the mesh's default weights).
    animated_weights: HashMap<usize, Vec<Channel<f32>>>,
    /// Keep what animates beyond rigid motion (skins, morphs) for posing at other times.
    keep_animated: bool,
}

/// A scene mesh that a glTF skin deforms.
struct SkinnedMesh {
    mesh: usize,
    /// glTF skin index.
    skin: usize,
    influences: crate::skin::Influences,
}

impl<'a> Builder<'a> {
    fn new(
        path: &'a Path,
        document: &'a gltf::Document,
        buffers: &'a [gltf::buffer::Data],
        images: &'a [gltf::image::Data],
    ) -> Self {
        Builder {
            path,
            document,
            buffers,
            images,
            scene: Scene::default(),
            material_map: HashMap::new(),
            texture_map: HashMap::new(),
            warned: Default::default(),
            animation: SceneAnimation::default(),
            anim_index: HashMap::new(),
            has_channels: false,
            skinned: Vec::new(),
            animated_weights: HashMap::new(),
            keep_animated: false,
        }
    }

    fn warn_once(&mut self, message: String) {
        if self.warned.insert(message.clone()) {
            tracing::warn!(path = %self.path.display(), "{message}");
        }
    }

    fn build(&mut self) -> Result<()> {
        self.read_weight_channels()?;
        for ext in self.document.extensions_required() {
            if !SUPPORTED_EXTENSIONS.contains(&ext) {
                return Err(Error::scene(
                    self.path,
                    format!(
                        "the file requires the glTF extension `{ext}`, which Glimpse does not support"
                    ),
                ));
            }
        }
        for ext in self.document.extensions_used() {
            if !SUPPORTED_EXTENSIONS.contains(&ext) {
                self.warn_once(format!("ignoring unknown glTF extension `{ext}`"));
            }
        }

        let roots: Vec<gltf::Node> = match self
            .document
            .default_scene()
            .or_else(|| self.document.scenes().next())
        {
            Some(scene) => scene.nodes().collect(),
            None => {
                // No scene at all: every node that is nobody's child is a root.
                let mut is_child = vec![false; self.document.nodes().len()];
                for n in self.document.nodes() {
                    for c in n.children() {
                        is_child[c.index()] = true;
                    }
                }
                self.document
                    .nodes()
                    .filter(|n| !is_child[n.index()])
                    .collect()
            }
        };
        let mut on_path = vec![false; self.document.nodes().len()];
        for node in roots {
            self.visit(&node, DMat4::IDENTITY, None, 0, &mut on_path)?;
        }
        Ok(())
    }

    /// Poses every skinned mesh by its joints at time `t` of the file's animations (their rest
    /// transforms where no channel drives them): vertices leave mesh space for world space.
    /// With [`Builder::keep_animated`], a skin whose joints animate or whose mesh morphs is
    /// also kept as a [`crate::skin::SkinBinding`] in the animation, to be posed at every other
    /// time.
    fn pose_skins(&mut self, t: f32) -> Result<()> {
        if self.skinned.is_empty() {
            return Ok(());
        }
        let world = self.animation.node_world(t);
        let buffers = self.buffers;
        let skinned = std::mem::take(&mut self.skinned);
        for s in &skinned {
            let Some(skin) = self.document.skins().nth(s.skin) else {
                continue;
            };
            let what = format!("skin {}", s.skin);
            let mut joint_world = Vec::with_capacity(skin.joints().len());
            let mut joint_nodes = Vec::with_capacity(skin.joints().len());
            for joint in skin.joints() {
                let Some(&n) = self.anim_index.get(&joint.index()) else {
                    return Err(Error::scene(
                        self.path,
                        format!(
                            "{what}: joint node {} is not in the scene's node hierarchy",
                            joint.index()
                        ),
                    ));
                };
                joint_world.push(world[n]);
                joint_nodes.push(n);
            }
            let inverse_bind: Vec<glam::Mat4> = match skin.inverse_bind_matrices() {
                Some(a) => {
                    use gltf::accessor::{DataType as T, Dimensions as D};
                    self.check_accessor(&a, &what, "inverseBindMatrices", |t, d| {
                        t == T::F32 && d == D::Mat4
                    })?;
                    let reader = skin.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
                    reader
                        .read_inverse_bind_matrices()
                        .map(|m| m.map(|c| glam::Mat4::from_cols_array_2d(&c)).collect())
                        .unwrap_or_default()
                }
                None => vec![glam::Mat4::IDENTITY; joint_world.len()],
            };
            if inverse_bind.len() < joint_world.len() || inverse_bind.iter().any(|m| !m.is_finite())
            {
                return Err(Error::scene(
                    self.path,
                    format!(
                        "{what}: {} finite inverse bind matrices are needed for its joints",
                        joint_world.len()
                    ),
                ));
            }
            let matrices = crate::skin::joint_matrices(&joint_world, &inverse_bind);
            let mesh = &mut self.scene.meshes[s.mesh];
            let morphs = self.animation.morphs.iter().any(|m| m.mesh == s.mesh);
            if self.keep_animated
                && (morphs || joint_nodes.iter().any(|&n| self.animation.moves(n)))
            {
                self.animation.skins.push(crate::skin::SkinBinding {
                    mesh: s.mesh,
                    joints: joint_nodes,
                    inverse_bind: inverse_bind.clone(),
                    influences: s.influences.clone(),
                    bind_positions: mesh.positions.clone(),
                    bind_normals: mesh.normals.clone(),
                    bind_tangents: mesh.tangents.clone(),
                });
            }
            crate::skin::deform(mesh, &matrices, &s.influences);
            if let Some(v) = mesh.positions.iter().position(|p| !p.is_finite()) {
                return Err(Error::scene(
                    self.path,
                    format!(
                        "{what}: vertex {v} of mesh {:?} has a non-finite posed position",
                        mesh.name
                    ),
                ));
            }
        }
        self.skinned = skinned;
        Ok(())
    }

    /// Applies the primitive's morph targets (glTF 2.0, "Morph Targets": each attribute plus
    /// the weighted sum of its targets' displacements) to its mesh-space positions, normals
    /// and tangents, at the node's weights at time 0: a channel's, else the node's, else the
    /// mesh's defaults, else zero. Returns the targets' displacements when the weights animate
    /// and the loader keeps them ([`Builder::keep_animated`]), for a [`MorphBinding`].
    #[allow(clippy::too_many_arguments)]
    fn morph(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        primitive: &gltf::Primitive,
        what: &str,
        positions: &mut [Vec3],
        mut normals: Option<&mut Vec<Vec3>>,
        mut tangents: Option<&mut Vec<Vec4>>,
    ) -> Result<Option<Vec<MorphTarget>>> {
        if primitive.morph_targets().next().is_none() {
            return Ok(None);
        }
        let animated: Option<Vec<f32>> = self
            .animated_weights
            .get(&node.index())
            .map(|channels| channels.iter().map(|c| c.sample(0.0)).collect());
        let keep = self.keep_animated && animated.is_some();
        let weights: Vec<f32> = animated
            .or_else(|| node.weights().map(<[f32]>::to_vec))
            .or_else(|| mesh.weights().map(<[f32]>::to_vec))
            .unwrap_or_default();
        if let Some(w) = weights.iter().find(|w| !w.is_finite()) {
            return Err(Error::scene(
                self.path,
                format!("{what}: morph-target weight {w} is not finite"),
            ));
        }
        let targets = self.morph_targets(primitive, what, positions.len())?;
        for (target, w) in targets.iter().zip(&weights) {
            let w = *w;
            if w == 0.0 {
                continue;
            }
            for (p, d) in positions.iter_mut().zip(target.positions.iter().flatten()) {
                *p += *d * w;
            }
            if let Some(ns) = normals.as_mut() {
                for (n, d) in ns.iter_mut().zip(target.normals.iter().flatten()) {
                    *n += *d * w;
                }
            }
            if let Some(ts) = tangents.as_mut() {
                for (t, d) in ts.iter_mut().zip(target.tangents.iter().flatten()) {
                    *t += (*d * w).extend(0.0);
                }
            }
        }
        Ok(keep.then_some(targets))
    }

    /// The primitive's morph targets in mesh space; an error names a target whose
    /// displacements do not cover the `vertex_count` vertices.
    fn morph_targets(
        &self,
        primitive: &gltf::Primitive,
        what: &str,
        vertex_count: usize,
    ) -> Result<Vec<MorphTarget>> {
        let buffers = self.buffers;
        let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
        let displacements = |d: Option<gltf::mesh::util::ReadPositionDisplacements>| {
            d.map(|d| d.map(Vec3::from).collect::<Vec<Vec3>>())
        };
        let mut out = Vec::new();
        for (k, (dp, dn, dt)) in reader.read_morph_targets().enumerate() {
            let target = MorphTarget {
                positions: displacements(dp),
                normals: displacements(dn),
                tangents: displacements(dt),
            };
            for (d, attribute) in [
                (&target.positions, "POSITION"),
                (&target.normals, "NORMAL"),
                (&target.tangents, "TANGENT"),
            ] {
                if let Some(d) = d
                    && d.len() != vertex_count
                {
                    return Err(Error::scene(
                        self.path,
                        format!(
                            "{what}: morph target {k} has {} {attribute} displacements for \
                             {vertex_count} vertices",
                            d.len()
                        ),
                    ));
                }
            }
            out.push(target);
        }
        Ok(out)
    }

    /// The morph-target weight channels of the file's animations, by the node they drive
    /// (each target's weight a channel of its own).
    fn read_weight_channels(&mut self) -> Result<()> {
        use gltf::animation::Property;
        use gltf::animation::util::ReadOutputs;
        let buffers = self.buffers;
        for animation in self.document.animations() {
            for channel in animation.channels() {
                if channel.target().property() != Property::MorphTargetWeights {
                    continue;
                }
                let what = format!(
                    "animation {} channel {}",
                    animation.index(),
                    channel.index()
                );
                let sampler = channel.sampler();
                use gltf::accessor::DataType as T;
                self.check_accessor(&sampler.input(), &what, "input", |t, _| t == T::F32)?;
                self.check_accessor(&sampler.output(), &what, "output", |t, _| {
                    matches!(t, T::F32 | T::U8 | T::I8 | T::U16 | T::I16)
                })?;
                let interpolation = interpolation_of(&sampler);
                let reader = channel.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
                let (Some(times), Some(ReadOutputs::MorphTargetWeights(values))) =
                    (reader.read_inputs(), reader.read_outputs())
                else {
                    continue;
                };
                let times: Vec<f32> = times.collect();
                let values: Vec<f32> = values.into_f32().collect();
                let per_key = if interpolation == Interpolation::CubicSpline {
                    3
                } else {
                    1
                };
                let series = per_key * times.len();
                if series == 0 || values.is_empty() || !values.len().is_multiple_of(series) {
                    return Err(Error::scene(
                        self.path,
                        format!(
                            "{what}: {} morph-target weights for {} keyframes",
                            values.len(),
                            times.len()
                        ),
                    ));
                }
                let targets = values.len() / series;
                let weights = (0..targets)
                    .map(|j| {
                        let c = Channel {
                            interpolation,
                            times: times.clone(),
                            values: (0..series).map(|i| values[i * targets + j]).collect(),
                        };
                        c.validate(&what)
                            .map_err(|e| Error::scene(self.path, e.to_string()))?;
                        Ok(c)
                    })
                    .collect::<Result<Vec<Channel<f32>>>>()?;
                self.animated_weights
                    .insert(channel.target().node().index(), weights);
            }
        }
        Ok(())
    }

    /// Channels of every animation, onto the animation nodes recorded by `visit`.
    fn read_animations(&mut self) -> Result<()> {
        use gltf::animation::util::ReadOutputs;
        let buffers = self.buffers;
        for anim in self.document.animations() {
            for channel in anim.channels() {
                let target = channel.target();
                let Some(&node) = self.anim_index.get(&target.node().index()) else {
                    continue; // a node outside the loaded scene
                };
                let what = format!("animation {} channel {}", anim.index(), channel.index());
                let sampler = channel.sampler();
                for (semantic, a) in [("input", sampler.input()), ("output", sampler.output())] {
                    self.check_accessor(&a, &what, semantic, |t, _| {
                        t == gltf::accessor::DataType::F32
                    })?;
                }
                let interpolation = interpolation_of(&sampler);
                let reader = channel.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
                let Some(times) = reader.read_inputs() else {
                    continue;
                };
                let times: Vec<f32> = times.collect();
                let n = &mut self.animation.nodes[node];
                match reader.read_outputs() {
                    Some(ReadOutputs::Translations(v)) => {
                        n.translation = Some(Channel {
                            interpolation,
                            times,
                            values: v.map(Vec3::from).collect(),
                        });
                    }
                    Some(ReadOutputs::Scales(v)) => {
                        n.scale = Some(Channel {
                            interpolation,
                            times,
                            values: v.map(Vec3::from).collect(),
                        });
                    }
                    Some(ReadOutputs::Rotations(v)) => {
                        n.rotation = Some(Channel {
                            interpolation,
                            times,
                            values: v.into_f32().map(glam::Quat::from_array).collect(),
                        });
                    }
                    // Read by `read_weight_channels` (morphs, not node motion).
                    Some(ReadOutputs::MorphTargetWeights(_)) => continue,
                    None => {
                        self.warn_once(format!("{what}: a channel without outputs is skipped"));
                        continue;
                    }
                }
                self.has_channels = true;
            }
        }
        Ok(())
    }

    fn visit(
        &mut self,
        node: &gltf::Node,
        parent: DMat4,
        parent_anim: Option<usize>,
        depth: usize,
        on_path: &mut [bool],
    ) -> Result<()> {
        if on_path[node.index()] {
            return Err(Error::scene(
                self.path,
                format!(
                    "node {} is its own ancestor (cyclic node hierarchy)",
                    node.index()
                ),
            ));
        }
        if self.anim_index.contains_key(&node.index()) {
            return Err(Error::scene(
                self.path,
                format!(
                    "node {} is reached twice: a glTF node may have only one parent",
                    node.index()
                ),
            ));
        }
        if depth >= MAX_NODE_DEPTH {
            return Err(Error::scene(
                self.path,
                format!("the node hierarchy is deeper than {MAX_NODE_DEPTH} levels"),
            ));
        }
        on_path[node.index()] = true;
        let local = glam::Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4();
        let world = parent * local;
        if !world.is_finite() {
            return Err(Error::scene(
                self.path,
                format!("node {} has a non-finite transform", node.index()),
            ));
        }
        let (translation, rotation, scale) = node.transform().decomposed();
        let anim_node = self.animation.nodes.len();
        self.animation.nodes.push(AnimNode {
            name: node
                .name()
                .map(str::to_string)
                .unwrap_or_else(|| format!("node{}", node.index())),
            parent: parent_anim,
            rest: Trs {
                translation: Vec3::from(translation),
                rotation: glam::Quat::from_array(rotation),
                scale: Vec3::from(scale),
            },
            ..AnimNode::default()
        });
        self.anim_index.insert(node.index(), anim_node);
        let baked = world.as_mat4();
        let (meshes_before, lights_before) = (self.scene.meshes.len(), self.scene.lights.len());
        let skin = node.skin().filter(|_| node.mesh().is_some());
        if let Some(mesh) = node.mesh() {
            // A skinned mesh's own node transform is ignored: its joints place it.
            match &skin {
                Some(skin) => self.add_mesh(node, &mesh, DMat4::IDENTITY, Some(skin.index()))?,
                None => self.add_mesh(node, &mesh, world, None)?,
            }
        }
        if let Some(camera) = node.camera() {
            self.add_camera(node, &camera, world);
        }
        if let Some(light) = node.light() {
            self.add_light(&light, world);
        }
        for mesh in (meshes_before..self.scene.meshes.len()).filter(|_| skin.is_none()) {
            self.animation.meshes.push(MeshBinding {
                mesh,
                node: anim_node,
                baked,
            });
        }
        for light in lights_before..self.scene.lights.len() {
            self.animation.lights.push(LightBinding {
                light,
                node: anim_node,
                baked,
            });
        }
        for child in node.children() {
            self.visit(&child, world, Some(anim_node), depth + 1, on_path)?;
        }
        on_path[node.index()] = false;
        Ok(())
    }

    /// Adds the primitives of `mesh` placed by `world`; those of a node with glTF skin `skin`
    /// stay in mesh space with their joint influences, for [`Builder::pose_skins`].
    fn add_mesh(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        world: DMat4,
        skin: Option<usize>,
    ) -> Result<()> {
        let linear = DMat3::from_mat4(world);
        let det = linear.determinant();
        if det.abs() < 1e-30 {
            self.warn_once(format!(
                "node {} has a singular transform (zero scale): its mesh is skipped",
                node.index()
            ));
            return Ok(());
        }
        let placement = Placement {
            world,
            linear,
            normal_matrix: linear.inverse().transpose(),
            flip: det < 0.0,
        };
        let base_name = node
            .name()
            .or(mesh.name())
            .map(str::to_string)
            .unwrap_or_else(|| format!("mesh{}", mesh.index()));

        for primitive in mesh.primitives() {
            self.add_primitive(node, mesh, &primitive, &placement, skin, &base_name)?;
        }
        Ok(())
    }

    /// Adds one primitive of [`Builder::add_mesh`] as a scene mesh: morphed at time 0, placed,
    /// triangulated, with its material, texture coordinates and tangents and, for a skinned
    /// node, its joint influences. A primitive that is not made of triangles, has no positions
    /// or has only degenerate triangles is skipped.
    fn add_primitive(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        primitive: &gltf::Primitive,
        placement: &Placement,
        skin: Option<usize>,
        base_name: &str,
    ) -> Result<()> {
        let what = format!("mesh {} primitive {}", mesh.index(), primitive.index());
        let mode = primitive.mode();
        if !matches!(
            mode,
            Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
        ) {
            self.warn_once(format!(
                "{what}: {mode:?} primitives are skipped (only triangles are rendered)"
            ));
            return Ok(());
        }
        self.check_primitive_accessors(primitive, &what, skin.is_some())?;
        let buffers = self.buffers;
        let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
        let Some(mut vertices) = Vertices::read(&reader) else {
            self.warn_once(format!("{what}: no POSITION attribute, skipped"));
            return Ok(());
        };
        let vertex_count = vertices.positions.len();
        // The unmorphed vertices, kept where the weights animate (for a MorphBinding).
        let unmorphed = (self.keep_animated && self.animated_weights.contains_key(&node.index()))
            .then(|| vertices.clone());
        let targets = self.morph(
            node,
            mesh,
            primitive,
            &what,
            &mut vertices.positions,
            vertices.normals.as_mut(),
            vertices.tangents.as_mut(),
        )?;
        let positions = self.place_positions(&what, placement, vertices.positions)?;
        let normals = self.place_normals(&what, placement, vertices.normals, vertex_count);

        let material = self.material(&primitive.material())?;
        let sets = self.tex_coord_use(material, &what);
        let read_set = |set: u32| {
            reader
                .read_tex_coords(set)
                .map(|uv| uv.into_f32().map(Vec2::from).collect::<Vec<Vec2>>())
                .filter(|uv| uv.len() == vertex_count)
        };
        let uvs = read_set(0);
        let uvs1 = if sets.set1 { read_set(1) } else { None };
        let tangents = sets
            .normal_map
            .and(vertices.tangents)
            .map(|ts| placement.tangents(ts))
            .filter(|ts| {
                ts.len() == vertex_count && ts.iter().all(|t| t.is_finite() && t.w != 0.0)
            });

        let raw: Vec<u32> = match reader.read_indices() {
            Some(ix) => ix.into_u32().collect(),
            None => (0..vertex_count as u32).collect(),
        };
        let indices = self.triangle_list(&what, mode, &raw, vertex_count, placement.flip)?;
        if indices.is_empty() {
            return Ok(());
        }

        let mut scene_mesh = Mesh {
            object_id: self.scene.meshes.len() as u32 + 1,
            name: if mesh.primitives().len() > 1 {
                format!("{base_name}#{}", primitive.index())
            } else {
                base_name.to_string()
            },
            material,
            positions,
            normals,
            uvs,
            uvs1,
            tangents: None,
            indices,
        };
        let file_tangents = tangents.is_some();
        scene_mesh.tangents =
            self.normal_map_tangents(&what, sets.normal_map, tangents, &scene_mesh);
        if let Some(skin) = skin {
            let influences = self.skin_influences(
                &what,
                skin,
                reader.read_joints(0),
                reader.read_weights(0),
                vertex_count,
            )?;
            self.skinned.push(SkinnedMesh {
                mesh: self.scene.meshes.len(),
                skin,
                influences,
            });
        }
        if let (Some(targets), Some(mut base)) = (targets, unmorphed) {
            // Only the attributes the mesh keeps are morphed at other times.
            if scene_mesh.normals.is_none() {
                base.normals = None;
            }
            if !file_tangents {
                base.tangents = None;
            }
            let weights = self.animated_weights[&node.index()].clone();
            let binding = placement.morph_binding(self.scene.meshes.len(), base, targets, weights);
            self.animation.morphs.push(binding);
        }
        self.scene.meshes.push(scene_mesh);
        Ok(())
    }

    /// Checks the types and extents of the primitive's accessors before reading them: the
    /// crate's readers assert on mistyped or short accessors. `skinned`: also the joint
    /// influences (warning that a second set is not read).
    fn check_primitive_accessors(
        &mut self,
        primitive: &gltf::Primitive,
        what: &str,
        skinned: bool,
    ) -> Result<()> {
        use gltf::accessor::{DataType as T, Dimensions as D};
        use gltf::mesh::Semantic;
        let vec3_f32 = |t, d| t == T::F32 && d == D::Vec3;
        if let Some(a) = primitive.get(&Semantic::Positions) {
            self.check_accessor(&a, what, "POSITION", vec3_f32)?;
        }
        if let Some(a) = primitive.get(&Semantic::Normals) {
            self.check_accessor(&a, what, "NORMAL", vec3_f32)?;
        }
        if let Some(a) = primitive.get(&Semantic::Tangents) {
            self.check_accessor(&a, what, "TANGENT", |t, d| t == T::F32 && d == D::Vec4)?;
        }
        for a in primitive
            .attributes()
            .filter_map(|(s, a)| matches!(s, Semantic::TexCoords(_)).then_some(a))
        {
            self.check_accessor(&a, what, "TEXCOORD", |t, d| {
                d == D::Vec2 && matches!(t, T::F32 | T::U8 | T::U16)
            })?;
        }
        for (k, target) in primitive.morph_targets().enumerate() {
            let name = format!("morph target {k}");
            for a in [target.positions(), target.normals(), target.tangents()]
                .into_iter()
                .flatten()
            {
                self.check_accessor(&a, what, &name, vec3_f32)?;
            }
        }
        if let Some(a) = primitive.indices() {
            self.check_accessor(&a, what, "indices", |t, d| {
                d == D::Scalar && matches!(t, T::U8 | T::U16 | T::U32)
            })?;
        }
        if skinned {
            if let Some(a) = primitive.get(&Semantic::Joints(0)) {
                self.check_accessor(&a, what, "JOINTS_0", |t, d| {
                    d == D::Vec4 && matches!(t, T::U8 | T::U16)
                })?;
            }
            if let Some(a) = primitive.get(&Semantic::Weights(0)) {
                self.check_accessor(&a, what, "WEIGHTS_0", |t, d| {
                    d == D::Vec4 && matches!(t, T::F32 | T::U8 | T::U16)
                })?;
            }
            if primitive.get(&Semantic::Joints(1)).is_some() {
                self.warn_once(format!(
                    "{what}: JOINTS_1/WEIGHTS_1 are not read (four influences per vertex)"
                ));
            }
        }
        Ok(())
    }

    /// `positions` placed by `placement`; an error names the first one that is not finite.
    fn place_positions(
        &self,
        what: &str,
        placement: &Placement,
        positions: Vec<Vec3>,
    ) -> Result<Vec<Vec3>> {
        let positions: Vec<Vec3> = positions.into_iter().map(|p| placement.point(p)).collect();
        if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::scene(
                self.path,
                format!("{what}: vertex {i} has a non-finite position"),
            ));
        }
        Ok(positions)
    }

    /// The file's normals placed by the inverse transpose and normalised; `None` (face
    /// normals, with a warning) when they do not cover the `vertex_count` vertices or one is
    /// zero or not finite.
    fn place_normals(
        &mut self,
        what: &str,
        placement: &Placement,
        normals: Option<Vec<Vec3>>,
        vertex_count: usize,
    ) -> Option<Vec<Vec3>> {
        let normals = normals.map(|ns| {
            ns.into_iter()
                .map(|n| {
                    let t = (placement.normal_matrix * n.as_dvec3()).normalize_or_zero();
                    t.as_vec3()
                })
                .collect::<Vec<Vec3>>()
        });
        match normals {
            Some(ns)
                if ns.len() == vertex_count
                    && ns.iter().all(|n| n.is_finite() && *n != Vec3::ZERO) =>
            {
                Some(ns)
            }
            Some(_) => {
                self.warn_once(format!(
                    "{what}: unusable NORMAL attribute, using face normals"
                ));
                None
            }
            None => None,
        }
    }

    /// The texture coordinate sets scene material `material` reads; warns once that sets
    /// above `TEXCOORD_1` are not read.
    fn tex_coord_use(&mut self, material: u32, what: &str) -> TexCoordUse {
        let mat = &self.scene.materials[material as usize];
        let refs = [
            mat.base_color_texture,
            mat.metallic_roughness_texture,
            mat.emissive_texture,
            mat.transmission_texture,
            mat.normal_texture.map(|n| n.texture),
            mat.clearcoat_texture,
            mat.clearcoat_roughness_texture,
            mat.clearcoat_normal_texture.map(|n| n.texture),
            mat.sheen_color_texture,
            mat.sheen_roughness_texture,
            mat.specular_texture,
            mat.specular_color_texture,
        ];
        // Tangents for the normal maps (the base's set, else the coat's).
        let normal_map = mat
            .normal_texture
            .or(mat.clearcoat_normal_texture)
            .map(|n| n.texture.tex_coord);
        if refs.iter().flatten().any(|t| t.tex_coord > 1) {
            self.warn_once(format!(
                "{what}: texture coordinate sets above TEXCOORD_1 are not read (set 0 is used)"
            ));
        }
        TexCoordUse {
            normal_map,
            set1: refs.iter().flatten().any(|t| t.tex_coord == 1),
        }
    }

    /// The triangle list of a primitive drawn in `mode` from its `raw` indices (an error
    /// names one out of range), wound the other way under a mirroring transform (`flip`) so
    /// faces keep their orientation, without degenerate triangles.
    fn triangle_list(
        &self,
        what: &str,
        mode: Mode,
        raw: &[u32],
        vertex_count: usize,
        flip: bool,
    ) -> Result<Vec<[u32; 3]>> {
        if let Some(&bad) = raw.iter().find(|&&i| i as usize >= vertex_count) {
            return Err(Error::scene(
                self.path,
                format!("{what}: index {bad} is out of range ({vertex_count} vertices)"),
            ));
        }
        let mut indices = triangles(mode, raw);
        if flip {
            for t in &mut indices {
                t.swap(1, 2);
            }
        }
        indices.retain(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2]);
        Ok(indices)
    }

    /// The tangents of `mesh` for a normal map in texture coordinate set `normal_map`: the
    /// file's (`file`, already placed) when usable, else MikkTSpace tangents generated from
    /// the map's coordinates; without those the map is not applied (with a warning).
    fn normal_map_tangents(
        &mut self,
        what: &str,
        normal_map: Option<u32>,
        file: Option<Vec<Vec4>>,
        mesh: &Mesh,
    ) -> Option<Vec<Vec4>> {
        match (normal_map, file) {
            (None, _) => None,
            (Some(_), Some(t)) => Some(t),
            (Some(set), None) => {
                let uv = if set == 1 {
                    mesh.uvs1.as_ref()
                } else {
                    mesh.uvs.as_ref()
                };
                match uv {
                    Some(uv) => crate::tangents::generate(
                        &mesh.positions,
                        mesh.normals.as_deref(),
                        uv,
                        &mesh.indices,
                    ),
                    None => {
                        self.warn_once(format!(
                            "{what}: its material's normal map has no texture coordinates: \
                             the map is not applied"
                        ));
                        None
                    }
                }
            }
        }
    }

    /// The normalised joint influences of a primitive of a node with glTF skin `skin`, from
    /// its `JOINTS_0` and `WEIGHTS_0`; an error when it has none or they do not fit the skin.
    fn skin_influences(
        &self,
        what: &str,
        skin: usize,
        joints: Option<gltf::mesh::util::ReadJoints<'_>>,
        weights: Option<gltf::mesh::util::ReadWeights<'_>>,
        vertex_count: usize,
    ) -> Result<crate::skin::Influences> {
        let (Some(joints), Some(weights)) = (joints, weights) else {
            return Err(Error::scene(
                self.path,
                format!(
                    "{what}: the node has a skin but the primitive has no JOINTS_0 and WEIGHTS_0"
                ),
            ));
        };
        let joint_count = self
            .document
            .skins()
            .nth(skin)
            .map_or(0, |s| s.joints().len());
        crate::skin::Influences {
            joints: joints.into_u16().collect(),
            weights: weights.into_f32().collect(),
        }
        .normalised(vertex_count, joint_count)
        .map_err(|e| Error::scene(self.path, format!("{what}: skin {skin}: {e}")))
    }

    fn check_accessor(
        &self,
        accessor: &gltf::Accessor,
        what: &str,
        semantic: &str,
        type_ok: fn(gltf::accessor::DataType, gltf::accessor::Dimensions) -> bool,
    ) -> Result<()> {
        let index = accessor.index();
        if !type_ok(accessor.data_type(), accessor.dimensions()) {
            return Err(Error::scene(
                self.path,
                format!(
                    "{what}: accessor {index} for {semantic} has the wrong type ({:?} {:?})",
                    accessor.data_type(),
                    accessor.dimensions()
                ),
            ));
        }
        if accessor.sparse().is_some() {
            return Err(Error::scene(
                self.path,
                format!(
                    "{what}: accessor {index} for {semantic} is sparse, which is not supported"
                ),
            ));
        }
        let Some(view) = accessor.view() else {
            return Ok(());
        };
        let buffer_len = self
            .buffers
            .get(view.buffer().index())
            .map_or(0, |b| b.0.len());
        let element = accessor.size();
        let stride = view.stride().unwrap_or(element).max(element);
        let needed = match accessor.count() {
            0 => 0,
            n => accessor.offset() + stride * (n - 1) + element,
        };
        if view.offset() + view.length() > buffer_len || needed > view.length() {
            return Err(Error::scene(
                self.path,
                format!(
                    "{what}: accessor {index} for {semantic} reads past the end of its buffer \
                     view ({needed} bytes needed, view {} has {} bytes of a {buffer_len}-byte buffer)",
                    view.index(),
                    view.length()
                ),
            ));
        }
        Ok(())
    }

    fn material(&mut self, m: &gltf::Material) -> Result<u32> {
        if let Some(&i) = self.material_map.get(&m.index()) {
            return Ok(i);
        }
        let index = self.scene.materials.len() as u32;
        let material = match m.index() {
            None => Material {
                name: "default".into(),
                ..Material::default()
            },
            Some(gltf_index) => self.convert_material(m, gltf_index)?,
        };
        self.scene.materials.push(material);
        self.material_map.insert(m.index(), index);
        Ok(index)
    }

    fn convert_material(&mut self, m: &gltf::Material, gltf_index: usize) -> Result<Material> {
        let name = m
            .name()
            .map(str::to_string)
            .unwrap_or_else(|| format!("material{gltf_index}"));
        let pbr = m.pbr_metallic_roughness();
        let [r, g, b, alpha] = pbr.base_color_factor();
        let base_color = [r, g, b];

        // The textures are read in this order, which sets their indices in the scene.
        let base_color_texture = pbr
            .base_color_texture()
            .map(|info| self.texture_info(&info, true))
            .transpose()?;
        let metallic_roughness_texture = pbr
            .metallic_roughness_texture()
            .map(|info| self.texture_info(&info, false))
            .transpose()?;
        let metallic = pbr.metallic_factor();
        let roughness = pbr.roughness_factor();
        let (emission, emissive_texture) = self.material_emission(m)?;
        let (transmission, transmission_texture) = self.material_transmission(m)?;
        let normal_texture = self.material_normal_texture(m)?;
        let specular = self.specular_layer(m)?;
        let coat = self.clearcoat_layer(m)?;
        let sheen = self.sheen_layer(m)?;
        let (thin_walled, attenuation) = volume_of(m);
        let alpha_mode = alpha_mode_of(m);

        let cutoff = match alpha_mode {
            AlphaMode::Mask { cutoff } => cutoff,
            _ => 0.0,
        };
        let scale = normal_texture.map_or(1.0, |n| n.scale);
        let scalars = [
            metallic,
            roughness,
            transmission,
            alpha,
            cutoff,
            scale,
            specular.factor,
            coat.factor,
            coat.roughness,
        ];
        let mut values = base_color
            .iter()
            .chain(emission.iter())
            .chain(scalars.iter());
        if values.any(|v| !v.is_finite()) {
            return Err(Error::scene(
                self.path,
                format!("material `{name}` has a non-finite factor"),
            ));
        }
        let metallic = metallic.clamp(0.0, 1.0);
        let roughness = roughness.clamp(0.0, 1.0);
        let mirror = metallic == 1.0
            && roughness == 0.0
            && transmission == 0.0
            && metallic_roughness_texture.is_none();
        Ok(Material {
            name,
            base_color,
            base_color_texture,
            emission: emission.map(|e| e.max(0.0)),
            metallic,
            roughness,
            mirror,
            mirror_color: if mirror { base_color } else { [1.0; 3] },
            transmission: transmission.clamp(0.0, 1.0),
            ior: m
                .ior()
                .filter(|i| i.is_finite() && *i >= 1.0)
                .unwrap_or(1.5),
            transmission_color: base_color,
            thin_walled,
            attenuation,
            double_sided: m.double_sided(),
            metallic_roughness_texture,
            emissive_texture,
            transmission_texture,
            normal_texture,
            alpha_mode,
            alpha: alpha.clamp(0.0, 1.0),
            gltf_brdf: true,
            sheen_color: sheen.color,
            sheen_color_texture: sheen.color_texture,
            sheen_roughness_texture: sheen.roughness_texture,
            sheen_roughness: sheen.roughness,
            clearcoat: coat.factor.clamp(0.0, 1.0),
            clearcoat_texture: coat.texture,
            clearcoat_roughness: coat.roughness.clamp(0.0, 1.0),
            clearcoat_roughness_texture: coat.roughness_texture,
            clearcoat_normal_texture: coat.normal_texture,
            specular: specular.factor.max(0.0),
            specular_color: specular
                .color
                .map(|c| if c.is_finite() { c.max(0.0) } else { 1.0 }),
            specular_texture: specular.texture,
            specular_color_texture: specular.color_texture,
        })
    }

    /// The material's emission (`emissiveFactor` × `KHR_materials_emissive_strength`, not
    /// yet checked) and emissive texture (sRGB).
    fn material_emission(&mut self, m: &gltf::Material) -> Result<([f32; 3], Option<TextureRef>)> {
        let strength = m.emissive_strength().unwrap_or(1.0);
        let emission = m.emissive_factor().map(|e| e * strength);
        let emissive_texture = m
            .emissive_texture()
            .map(|info| self.texture_info(&info, true))
            .transpose()?;
        Ok((emission, emissive_texture))
    }

    /// `KHR_materials_transmission`: the factor (not yet checked) and texture; 0 without it.
    fn material_transmission(&mut self, m: &gltf::Material) -> Result<(f32, Option<TextureRef>)> {
        Ok(match m.transmission() {
            Some(t) => (
                t.transmission_factor(),
                t.transmission_texture()
                    .map(|info| self.texture_info(&info, false))
                    .transpose()?,
            ),
            None => (0.0, None),
        })
    }

    /// The material's tangent-space normal map with its scale (its texture is read as data,
    /// not sRGB).
    fn material_normal_texture(&mut self, m: &gltf::Material) -> Result<Option<NormalTexture>> {
        let Some(n) = m.normal_texture() else {
            return Ok(None);
        };
        let texture = self.texture(n.texture().source().index(), false)?;
        let mut tref = TextureRef {
            texture,
            uv_transform: IDENTITY_UV,
            tex_coord: n.tex_coord(),
            wrap: wrap_modes(&n.texture().sampler()),
        };
        if let Some(t) = n.extension_value("KHR_texture_transform") {
            apply_texture_transform_json(&mut tref, t);
        }
        Ok(Some(NormalTexture {
            texture: tref,
            scale: n.scale(),
        }))
    }

    /// `KHR_materials_specular`; glTF's defaults (weight 1, white) without it.
    fn specular_layer(&mut self, m: &gltf::Material) -> Result<SpecularLayer> {
        let Some(sp) = m.specular() else {
            return Ok(SpecularLayer {
                factor: 1.0,
                color: [1.0; 3],
                texture: None,
                color_texture: None,
            });
        };
        Ok(SpecularLayer {
            factor: sp.specular_factor(),
            color: sp.specular_color_factor(),
            // The weight is the texture's alpha (linear), the colour its RGB (sRGB).
            texture: sp
                .specular_texture()
                .map(|t| self.texture_info(&t, false))
                .transpose()?,
            color_texture: sp
                .specular_color_texture()
                .map(|t| self.texture_info(&t, true))
                .transpose()?,
        })
    }

    /// `KHR_materials_clearcoat`, read from its JSON (the crate does not parse it); no coat
    /// without it.
    fn clearcoat_layer(&mut self, m: &gltf::Material) -> Result<ClearcoatLayer> {
        let coat = m.extension_value("KHR_materials_clearcoat");
        let coat_number = |key: &str, default: f32| -> f32 {
            coat.and_then(|c| c.get(key))
                .and_then(|v| v.as_f64())
                .map_or(default, |v| v as f32)
        };
        let factor = coat_number("clearcoatFactor", 0.0);
        let roughness = coat_number("clearcoatRoughnessFactor", 0.0);
        let texture = self.json_texture(coat, "clearcoatTexture", false)?;
        let roughness_texture = self.json_texture(coat, "clearcoatRoughnessTexture", false)?;
        let normal_texture = self
            .json_texture(coat, "clearcoatNormalTexture", false)?
            .map(|texture| NormalTexture {
                texture,
                scale: coat
                    .and_then(|c| c.get("clearcoatNormalTexture")?.get("scale")?.as_f64())
                    .map_or(1.0, |s| s as f32),
            });
        Ok(ClearcoatLayer {
            factor,
            roughness,
            texture,
            roughness_texture,
            normal_texture,
        })
    }

    /// `KHR_materials_sheen`, read from its JSON (the crate does not parse it); no sheen
    /// without it.
    fn sheen_layer(&mut self, m: &gltf::Material) -> Result<SheenLayer> {
        let sheen = m.extension_value("KHR_materials_sheen");
        let sheen_number = |key: &str| -> Option<f64> { sheen.and_then(|v| v.get(key))?.as_f64() };
        let color = sheen
            .and_then(|v| v.get("sheenColorFactor"))
            .and_then(|c| c.as_array())
            .filter(|c| c.len() == 3)
            .map_or([0.0; 3], |c| {
                [0, 1, 2].map(|i| c[i].as_f64().map_or(0.0, |x| x as f32))
            });
        let roughness = sheen_number("sheenRoughnessFactor").map_or(0.0, |r| r as f32);
        let color_texture = self.json_texture(sheen, "sheenColorTexture", true)?;
        // Its alpha channel (linear) multiplies the roughness factor.
        let roughness_texture = self.json_texture(sheen, "sheenRoughnessTexture", false)?;
        Ok(SheenLayer {
            color: color.map(|c| {
                if c.is_finite() {
                    c.clamp(0.0, 1.0)
                } else {
                    0.0
                }
            }),
            roughness: if roughness.is_finite() {
                roughness.clamp(0.0, 1.0)
            } else {
                0.0
            },
            color_texture,
            roughness_texture,
        })
    }

    /// The texture reference of a material's texture slot: its image (decoded once per colour
    /// space), `KHR_texture_transform`, coordinate set and wrap modes.
    fn texture_info(&mut self, info: &gltf::texture::Info, srgb: bool) -> Result<TextureRef> {
        let texture = self.texture(info.texture().source().index(), srgb)?;
        let (uv_transform, tex_coord) = match info.texture_transform() {
            Some(t) => (
                uv_matrix(t.offset(), t.rotation(), t.scale()),
                t.tex_coord().unwrap_or(info.tex_coord()),
            ),
            None => (IDENTITY_UV, info.tex_coord()),
        };
        Ok(TextureRef {
            texture,
            uv_transform,
            tex_coord,
            wrap: wrap_modes(&info.texture().sampler()),
        })
    }

    /// A texture slot an extension the crate does not parse holds in its JSON (`{"index": i,
    /// "texCoord": s, "extensions": {"KHR_texture_transform": …}}`); `None` when absent. A
    /// slot naming a texture the file does not have is an error.
    fn json_texture(
        &mut self,
        extension: Option<&serde_json::Value>,
        key: &str,
        srgb: bool,
    ) -> Result<Option<TextureRef>> {
        let Some(slot) = extension.and_then(|e| e.get(key)) else {
            return Ok(None);
        };
        let texture = slot
            .get("index")
            .and_then(|i| i.as_u64())
            .and_then(|i| self.document.textures().nth(i as usize))
            .ok_or_else(|| {
                Error::scene(
                    self.path,
                    format!("{key} names a texture the file does not have"),
                )
            })?;
        let index = self.texture(texture.source().index(), srgb)?;
        let mut tref = TextureRef {
            texture: index,
            uv_transform: IDENTITY_UV,
            tex_coord: slot
                .get("texCoord")
                .and_then(|v| v.as_u64())
                .map_or(0, |v| v.min(u32::MAX as u64) as u32),
            wrap: wrap_modes(&texture.sampler()),
        };
        if let Some(t) = slot
            .get("extensions")
            .and_then(|e| e.get("KHR_texture_transform"))
        {
            apply_texture_transform_json(&mut tref, t);
        }
        Ok(Some(tref))
    }

    /// The scene texture for glTF image `image`, decoded to linear RGB (and alpha) once per
    /// colour space: sRGB for colours, as stored for data (normals, roughness, …).
    fn texture(&mut self, image: usize, srgb: bool) -> Result<u32> {
        if let Some(&i) = self.texture_map.get(&(image, srgb)) {
            return Ok(i);
        }
        let data = self
            .images
            .get(image)
            .ok_or_else(|| Error::scene(self.path, format!("image {image} was not decoded")))?;
        let (texels, alpha) = decode_texels(data, srgb).ok_or_else(|| {
            Error::scene(
                self.path,
                format!("image {image}: unsupported pixel format"),
            )
        })?;
        let name = self
            .document
            .images()
            .nth(image)
            .and_then(|i| i.name().map(str::to_string))
            .unwrap_or_else(|| format!("image{image}"));
        let index = self.scene.textures.len() as u32;
        self.scene.textures.push(Texture {
            name,
            width: data.width,
            height: data.height,
            texels,
            alpha,
        });
        self.texture_map.insert((image, srgb), index);
        Ok(index)
    }

    fn add_camera(&mut self, node: &gltf::Node, camera: &gltf::Camera, world: DMat4) {
        let name = camera
            .name()
            .or(node.name())
            .map(str::to_string)
            .unwrap_or_else(|| format!("camera{}", camera.index()));
        match camera.projection() {
            gltf::camera::Projection::Orthographic(_) => {
                self.warn_once(format!(
                    "camera `{name}` is orthographic: skipped (only perspective cameras are supported)"
                ));
            }
            gltf::camera::Projection::Perspective(p) => {
                let yfov_deg = (p.yfov() as f64).to_degrees();
                if !(yfov_deg.is_finite() && yfov_deg > 0.0 && yfov_deg < 180.0) {
                    self.warn_once(format!(
                        "camera `{name}` has an invalid yfov of {yfov_deg}°: skipped"
                    ));
                    return;
                }
                let (_scale, rotation, position) = world.to_scale_rotation_translation();
                let rotation = orthonormal_rotation(world).unwrap_or(rotation);
                self.scene.cameras.push(SceneCamera {
                    name,
                    position,
                    rotation,
                    yfov_deg,
                    aspect_ratio: p
                        .aspect_ratio()
                        .map(|a| a as f64)
                        .filter(|a| a.is_finite() && *a > 0.0),
                });
            }
        }
    }

    fn add_light(&mut self, light: &gltf::khr_lights_punctual::Light, world: DMat4) {
        let colour = light.color();
        let photometric = light.intensity();
        let radiometric = colour.map(|c| c * photometric / LUMENS_PER_WATT);
        if radiometric.iter().any(|v| !v.is_finite() || *v < 0.0) {
            self.warn_once(format!(
                "light {} has an invalid colour or intensity: skipped",
                light.index()
            ));
            return;
        }
        let position = world.transform_point3(DVec3::ZERO).as_vec3();
        let direction = world
            .transform_vector3(DVec3::NEG_Z)
            .normalize_or_zero()
            .as_vec3();
        let range = light.range().filter(|r| r.is_finite() && *r > 0.0);
        let converted = match light.kind() {
            gltf::khr_lights_punctual::Kind::Point => PunctualLight::Point {
                position,
                intensity: radiometric,
                range,
            },
            gltf::khr_lights_punctual::Kind::Spot {
                inner_cone_angle,
                outer_cone_angle,
            } => PunctualLight::Spot {
                position,
                direction,
                intensity: radiometric,
                range,
                inner_cone_rad: inner_cone_angle.clamp(0.0, outer_cone_angle),
                outer_cone_rad: outer_cone_angle,
            },
            gltf::khr_lights_punctual::Kind::Directional => PunctualLight::Directional {
                direction,
                irradiance: radiometric,
            },
        };
        if direction == Vec3::ZERO && !matches!(converted, PunctualLight::Point { .. }) {
            self.warn_once(format!(
                "light {} has a degenerate orientation: skipped",
                light.index()
            ));
            return;
        }
        self.scene.lights.push(converted);
    }
}

/// How a node's world transform places a primitive's vertices.
struct Placement {
    world: DMat4,
    /// The linear part of `world`, for directions (tangents, displacements).
    linear: DMat3,
    /// The inverse transpose of `linear`, for normals.
    normal_matrix: DMat3,
    /// Whether `world` mirrors (negative determinant): windings and tangent handedness flip.
    flip: bool,
}

impl Placement {
    fn point(&self, p: Vec3) -> Vec3 {
        self.world.transform_point3(p.as_dvec3()).as_vec3()
    }

    /// The placed handedness (±1) of a tangent whose w is `w`.
    fn handedness(&self, w: f32) -> f32 {
        if (w < 0.0) != self.flip { -1.0 } else { 1.0 }
    }

    /// The file's tangents placed: directions by the linear part, normalised.
    fn tangents(&self, tangents: Vec<Vec4>) -> Vec<Vec4> {
        tangents
            .into_iter()
            .map(|t| {
                let v = (self.linear * DVec3::new(t[0] as f64, t[1] as f64, t[2] as f64))
                    .normalize_or_zero()
                    .as_vec3();
                v.extend(self.handedness(t[3]))
            })
            .collect()
    }

    /// The [`MorphBinding`] of scene mesh `mesh`: its unmorphed vertices `base` and the
    /// targets' displacements under the same transforms as the morphed vertices, before
    /// normalising.
    fn morph_binding(
        &self,
        mesh: usize,
        base: Vertices,
        targets: Vec<MorphTarget>,
        weights: Vec<Channel<f32>>,
    ) -> MorphBinding {
        let along = |m: &DMat3, d: Vec3| (*m * d.as_dvec3()).as_vec3();
        MorphBinding {
            mesh,
            positions: base.positions.into_iter().map(|p| self.point(p)).collect(),
            normals: base.normals.map(|ns| {
                ns.into_iter()
                    .map(|n| along(&self.normal_matrix, n))
                    .collect()
            }),
            tangents: base.tangents.map(|ts| {
                ts.into_iter()
                    .map(|t| along(&self.linear, t.truncate()).extend(self.handedness(t.w)))
                    .collect()
            }),
            targets: targets
                .into_iter()
                .map(|t| MorphTarget {
                    positions: t
                        .positions
                        .map(|d| d.into_iter().map(|d| along(&self.linear, d)).collect()),
                    normals: t.normals.map(|d| {
                        d.into_iter()
                            .map(|d| along(&self.normal_matrix, d))
                            .collect()
                    }),
                    tangents: t
                        .tangents
                        .map(|d| d.into_iter().map(|d| along(&self.linear, d)).collect()),
                })
                .collect(),
            weights,
        }
    }
}

/// A primitive's `POSITION`, `NORMAL` and `TANGENT` as the file stores them (mesh space).
#[derive(Clone)]
struct Vertices {
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    tangents: Option<Vec<Vec4>>,
}

impl Vertices {
    /// Reads the attributes; `None` when the primitive has no positions.
    fn read<'a, 's, F>(reader: &gltf::mesh::Reader<'a, 's, F>) -> Option<Self>
    where
        F: Clone + Fn(gltf::Buffer<'a>) -> Option<&'s [u8]>,
    {
        let positions = reader.read_positions()?.map(Vec3::from).collect();
        Some(Vertices {
            positions,
            normals: reader.read_normals().map(|ns| ns.map(Vec3::from).collect()),
            tangents: reader
                .read_tangents()
                .map(|ts| ts.map(Vec4::from).collect()),
        })
    }
}

/// Which texture coordinate sets a primitive's material reads.
struct TexCoordUse {
    /// The set of the normal map that needs tangents (the base's, else the coat's).
    normal_map: Option<u32>,
    /// Whether some texture reads `TEXCOORD_1`.
    set1: bool,
}

/// A material's `KHR_materials_specular` layer as the file gives it.
struct SpecularLayer {
    /// The weight, checked and clamped with the material's other factors.
    factor: f32,
    color: [f32; 3],
    texture: Option<TextureRef>,
    color_texture: Option<TextureRef>,
}

/// A material's `KHR_materials_clearcoat` layer; the factors are checked and clamped with
/// the material's other factors.
struct ClearcoatLayer {
    factor: f32,
    roughness: f32,
    texture: Option<TextureRef>,
    roughness_texture: Option<TextureRef>,
    /// The coat's own normal map.
    normal_texture: Option<NormalTexture>,
}

/// A material's `KHR_materials_sheen` layer, its factors already made finite and clamped to
/// [0, 1].
struct SheenLayer {
    color: [f32; 3],
    roughness: f32,
    color_texture: Option<TextureRef>,
    roughness_texture: Option<TextureRef>,
}

/// `KHR_materials_volume`: whether transmission is thin-walled, and else the solid's
/// Beer–Lambert absorption coefficients from `attenuationColor` and `attenuationDistance`.
fn volume_of(m: &gltf::Material) -> (bool, [f32; 3]) {
    // glTF: transmission is thin-walled unless a volume with a thickness says the mesh
    // bounds a solid; the solid's absorption is Beer–Lambert (the thickness texture is a
    // rasteriser's stand-in for the distance a ray tracer measures, so it is not read).
    let volume = m.volume().filter(|v| v.thickness_factor() > 0.0);
    let thin_walled = volume.is_none();
    let attenuation = volume.map_or([0.0; 3], |v| {
        let distance = v.attenuation_distance();
        v.attenuation_color().map(|c| {
            if distance.is_nan() || distance <= 0.0 || distance.is_infinite() || c >= 1.0 {
                0.0
            } else if c > 0.0 {
                -c.ln() / distance
            } else {
                f32::MAX
            }
        })
    });
    (thin_walled, attenuation)
}

/// The material's `alphaMode`, a mask with its `alphaCutoff` (0.5 by default).
fn alpha_mode_of(m: &gltf::Material) -> AlphaMode {
    match m.alpha_mode() {
        gltf::material::AlphaMode::Opaque => AlphaMode::Opaque,
        gltf::material::AlphaMode::Mask => AlphaMode::Mask {
            cutoff: m.alpha_cutoff().unwrap_or(0.5),
        },
        gltf::material::AlphaMode::Blend => AlphaMode::Blend,
    }
}

/// Triangle list from a primitive's index stream.
fn triangles(mode: Mode, ix: &[u32]) -> Vec<[u32; 3]> {
    match mode {
        Mode::Triangles => ix.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        Mode::TriangleStrip => (0..ix.len().saturating_sub(2))
            .map(|i| {
                if i % 2 == 0 {
                    [ix[i], ix[i + 1], ix[i + 2]]
                } else {
                    [ix[i + 1], ix[i], ix[i + 2]]
                }
            })
            .collect(),
        Mode::TriangleFan => (1..ix.len().saturating_sub(1))
            .map(|i| [ix[0], ix[i], ix[i + 1]])
            .collect(),
        _ => Vec::new(),
    }
}

const IDENTITY_UV: [[f32; 3]; 2] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

/// `KHR_texture_transform`: uv' = T · R · S · uv, as a row-major 2×3 matrix.
fn uv_matrix(offset: [f32; 2], rotation: f32, scale: [f32; 2]) -> [[f32; 3]; 2] {
    let (s, c) = rotation.sin_cos();
    [
        [c * scale[0], s * scale[1], offset[0]],
        [-s * scale[0], c * scale[1], offset[1]],
    ]
}

/// The rotation of a world matrix with its (possibly non-uniform) scale removed.
fn orthonormal_rotation(world: DMat4) -> Option<DQuat> {
    let m = DMat3::from_mat4(world);
    let x = m.x_axis.normalize_or_zero();
    let y = (m.y_axis - x * x.dot(m.y_axis)).normalize_or_zero();
    let z = x.cross(y);
    if x == DVec3::ZERO || y == DVec3::ZERO {
        return None;
    }
    Some(DQuat::from_mat3(&DMat3::from_cols(x, y, z)).normalize())
}

/// A panic inside the gltf crate (its validation, its readers) as an error naming the file.
fn without_panics<T>(path: &Path, what: &str, f: impl FnOnce() -> T) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        Error::scene(path, format!("malformed glTF ({what}): {why}"))
    })
}

/// `gltf::import`, with every file read through [`crate::asset`]: the glTF (or GLB) itself,
/// its buffers and its images are regular files of bounded size under the scene's folder, or
/// `data:` URIs; nothing else is opened.
fn import_files(
    path: &Path,
) -> Result<(
    gltf::Document,
    Vec<gltf::buffer::Data>,
    Vec<gltf::image::Data>,
)> {
    let bytes = crate::asset::read_regular(path)?;
    let scope = AssetScope::of_scene(path)?;
    let gltf = without_panics(path, "validation", || gltf::Gltf::from_slice(&bytes))?
        .map_err(|e| Error::scene(path, format!("not a valid glTF 2.0 file: {e}")))?;
    let gltf::Gltf { document, mut blob } = gltf;
    let mut buffers = Vec::new();
    for buffer in document.buffers() {
        let what = format!("buffer {}", buffer.index());
        let mut data = match buffer.source() {
            gltf::buffer::Source::Bin => blob.take().ok_or_else(|| {
                Error::scene(path, format!("{what}: the file has no binary chunk"))
            })?,
            gltf::buffer::Source::Uri(uri) => read_uri(path, &scope, &what, uri)?,
        };
        if data.len() < buffer.length() {
            return Err(Error::scene(
                path,
                format!(
                    "{what}: holds {} bytes, the file says {}",
                    data.len(),
                    buffer.length()
                ),
            ));
        }
        while data.len() % 4 != 0 {
            data.push(0);
        }
        buffers.push(gltf::buffer::Data(data));
    }
    let mut images = Vec::new();
    for image in document.images() {
        let what = format!("image {}", image.index());
        let encoded = match image.source() {
            gltf::image::Source::View { view, .. } => {
                let data = &buffers[view.buffer().index()].0;
                let range = view.offset()..view.offset().saturating_add(view.length());
                data.get(range)
                    .ok_or_else(|| {
                        Error::scene(path, format!("{what}: its buffer view is out of range"))
                    })?
                    .to_vec()
            }
            gltf::image::Source::Uri { uri, .. } => read_uri(path, &scope, &what, uri)?,
        };
        let decoded =
            decode_image(&encoded).map_err(|why| Error::scene(path, format!("{what}: {why}")))?;
        images.push(image_data(decoded));
    }
    Ok((document, buffers, images))
}

/// The bytes a glTF URI names: a base64 `data:` URI, or a relative reference (percent-encoded,
/// RFC 3986) to a file in the scene's scope. Other schemes (`file:`, `http:`) are refused.
fn read_uri(path: &Path, scope: &AssetScope, what: &str, uri: &str) -> Result<Vec<u8>> {
    use base64::Engine;
    if let Some(rest) = uri.strip_prefix("data:") {
        let Some((_, payload)) = rest.split_once(";base64,") else {
            return Err(Error::scene(
                path,
                format!("{what}: a data: URI must be base64-encoded"),
            ));
        };
        return base64::engine::general_purpose::STANDARD
            .decode(payload)
            .map_err(|e| Error::scene(path, format!("{what}: bad base64 data: {e}")));
    }
    let scheme = uri.split_once(':').map(|(s, _)| s);
    if scheme.is_some_and(|s| {
        !s.is_empty()
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
    }) {
        return Err(Error::scene(
            path,
            format!(
                "{what} `{}`: URI scheme `{}:` refused: only files in the scene's folder \
                 (relative references) and data: URIs are read",
                crate::asset::printable(uri),
                scheme.unwrap_or_default()
            ),
        ));
    }
    let reference = crate::asset::percent_decode(uri).ok_or_else(|| {
        Error::scene(
            path,
            format!(
                "{what} `{}`: the URI has a malformed %-escape or is not UTF-8",
                crate::asset::printable(uri)
            ),
        )
    })?;
    scope.read(what, &reference)
}

/// Decodes a PNG or JPEG held in memory, refusing images beyond the render size limits.
pub(crate) fn decode_image(bytes: &[u8]) -> std::result::Result<image::DynamicImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(crate::camera::MAX_IMAGE_SIDE);
    limits.max_image_height = Some(crate::camera::MAX_IMAGE_SIDE);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| format!("cannot decode the image: {e}"))
}

/// A decoded image in the gltf crate's form (what its own importer makes of it).
fn image_data(image: image::DynamicImage) -> gltf::image::Data {
    use gltf::image::Format;
    use image::DynamicImage as D;
    let (width, height) = (image.width(), image.height());
    let (format, pixels) = match image {
        D::ImageLuma8(i) => (Format::R8, i.into_raw()),
        D::ImageLumaA8(i) => (Format::R8G8, i.into_raw()),
        D::ImageRgb8(i) => (Format::R8G8B8, i.into_raw()),
        D::ImageRgba8(i) => (Format::R8G8B8A8, i.into_raw()),
        other => (Format::R8G8B8A8, other.to_rgba8().into_raw()),
    };
    gltf::image::Data {
        pixels,
        format,
        width,
        height,
    }
}

/// Animation channels and samplers must name nodes and accessors that exist (the gltf crate
/// would panic reading them).
fn check_animation_targets(path: &Path, document: &gltf::Document) -> Result<()> {
    let json = document.as_json();
    let (nodes, accessors) = (json.nodes.len(), json.accessors.len());
    for (a, animation) in json.animations.iter().enumerate() {
        for (c, channel) in animation.channels.iter().enumerate() {
            let node = channel.target.node.value();
            if node >= nodes {
                return Err(Error::scene(
                    path,
                    format!(
                        "animation {a} channel {c} targets node {node}, but the file has {nodes} nodes"
                    ),
                ));
            }
            let sampler = channel.sampler.value();
            if sampler >= animation.samplers.len() {
                return Err(Error::scene(
                    path,
                    format!(
                        "animation {a} channel {c} uses sampler {sampler}, but the animation has {}",
                        animation.samplers.len()
                    ),
                ));
            }
        }
        for (k, sampler) in animation.samplers.iter().enumerate() {
            for (role, accessor) in [
                ("input", sampler.input.value()),
                ("output", sampler.output.value()),
            ] {
                if accessor >= accessors {
                    return Err(Error::scene(
                        path,
                        format!(
                            "animation {a} sampler {k} {role} is accessor {accessor}, but the file has {accessors} accessors"
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// A sampler's interpolation as the animation model names it.
fn interpolation_of(sampler: &gltf::animation::Sampler) -> Interpolation {
    use gltf::animation::Interpolation as Gltf;
    match sampler.interpolation() {
        Gltf::Step => Interpolation::Step,
        Gltf::Linear => Interpolation::Linear,
        Gltf::CubicSpline => Interpolation::CubicSpline,
    }
}

/// Texels of a decoded glTF image as linear RGB (grey images replicate their channel), and
/// its alpha channel (always linear; empty when the image has none).
fn decode_texels(data: &gltf::image::Data, srgb: bool) -> Option<(Vec<[f32; 3]>, Vec<f32>)> {
    use gltf::image::Format;
    let (channels, bytes_per_channel) = match data.format {
        Format::R8 => (1, 1),
        Format::R8G8 => (2, 1),
        Format::R8G8B8 => (3, 1),
        Format::R8G8B8A8 => (4, 1),
        Format::R16 => (1, 2),
        Format::R16G16 => (2, 2),
        Format::R16G16B16 => (3, 2),
        Format::R16G16B16A16 => (4, 2),
        Format::R32G32B32FLOAT => (3, 4),
        Format::R32G32B32A32FLOAT => (4, 4),
    };
    let count = data.width as usize * data.height as usize;
    let stride = channels * bytes_per_channel;
    if data.pixels.len() < count * stride {
        return None;
    }
    let raw = |texel: &[u8], c: usize| -> f32 {
        let b = &texel[c * bytes_per_channel..(c + 1) * bytes_per_channel];
        match bytes_per_channel {
            1 => b[0] as f32 / 255.0,
            2 => u16::from_ne_bytes([b[0], b[1]]) as f32 / 65535.0,
            _ => f32::from_ne_bytes([b[0], b[1], b[2], b[3]]),
        }
    };
    let colour = |texel: &[u8], c: usize| -> f32 {
        let v = raw(texel, c);
        if srgb && bytes_per_channel < 4 {
            crate::display::srgb_eotf(v)
        } else {
            v
        }
    };
    let texels = data.pixels.chunks_exact(stride).take(count);
    let rgb = texels
        .clone()
        .map(|t| {
            if channels < 3 {
                let g = colour(t, 0);
                [g, g, g]
            } else {
                [colour(t, 0), colour(t, 1), colour(t, 2)]
            }
        })
        .collect();
    let alpha = match channels {
        2 | 4 => texels.map(|t| raw(t, channels - 1)).collect(),
        _ => Vec::new(),
    };
    Some((rgb, alpha))
}

/// The sampler's wrap modes (u, v).
fn wrap_modes(sampler: &gltf::texture::Sampler) -> [TextureWrap; 2] {
    use gltf::texture::WrappingMode as W;
    let map = |w: W| match w {
        W::ClampToEdge => TextureWrap::ClampToEdge,
        W::MirroredRepeat => TextureWrap::MirroredRepeat,
        W::Repeat => TextureWrap::Repeat,
    };
    [map(sampler.wrap_s()), map(sampler.wrap_t())]
}

/// `KHR_texture_transform` on a texture slot the crate does not parse it for (`normalTexture`),
/// read from its JSON; malformed members keep their defaults.
fn apply_texture_transform_json(tref: &mut TextureRef, value: &serde_json::Value) {
    let pair = |key: &str, default: [f32; 2]| -> [f32; 2] {
        value
            .get(key)
            .and_then(|v| v.as_array())
            .and_then(|a| Some([a.first()?.as_f64()? as f32, a.get(1)?.as_f64()? as f32]))
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .unwrap_or(default)
    };
    let rotation = value
        .get("rotation")
        .and_then(|v| v.as_f64())
        .map(|r| r as f32)
        .filter(|r| r.is_finite())
        .unwrap_or(0.0);
    tref.uv_transform = uv_matrix(
        pair("offset", [0.0, 0.0]),
        rotation,
        pair("scale", [1.0, 1.0]),
    );
    if let Some(set) = value.get("texCoord").and_then(|v| v.as_u64()) {
        tref.tex_coord = set.min(u32::MAX as u64) as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_and_fans_become_triangle_lists() {
        assert_eq!(
            triangles(Mode::TriangleStrip, &[0, 1, 2, 3, 4]),
            vec![[0, 1, 2], [2, 1, 3], [2, 3, 4]]
        );
        assert_eq!(
            triangles(Mode::TriangleFan, &[0, 1, 2, 3]),
            vec![[0, 1, 2], [0, 2, 3]]
        );
        assert!(triangles(Mode::Triangles, &[0, 1]).is_empty());
    }

    #[test]
    fn texture_transform_matches_the_extension() {
        // Offset (0.5, 0), rotation 90°, scale 2: uv (1, 0) → S (2, 0) → R (0, -2) → T (0.5, -2).
        let m = uv_matrix([0.5, 0.0], std::f32::consts::FRAC_PI_2, [2.0, 2.0]);
        let (u, v) = (1.0, 0.0);
        let x = m[0][0] * u + m[0][1] * v + m[0][2];
        let y = m[1][0] * u + m[1][1] * v + m[1][2];
        assert!((x - 0.5).abs() < 1e-6 && (y + 2.0).abs() < 1e-6, "{x} {y}");
    }

    #[test]
    fn srgb_decoding_hits_known_points() {
        use crate::display::srgb_eotf;
        assert_eq!(srgb_eotf(0.0), 0.0);
        assert!((srgb_eotf(1.0) - 1.0).abs() < 1e-6);
        assert!((srgb_eotf(0.5) - 0.214_041).abs() < 1e-5);
    }
}
