//! Scene animation: node TRS channels (glTF `STEP`, `LINEAR`, `CUBICSPLINE`) sampled at a time t,
//! and the bindings that say which baked meshes and lights each animated node moves.
//!
//! Loaders bake meshes into world space at rest ([`crate::scene::Scene`] never carries a
//! transform). An animation therefore yields, per mesh and time, a *delta* transform
//! `D(t) = world(t) · baked⁻¹` that carries the baked positions to their posed positions; a
//! skin whose joints animate is posed from its bind geometry ([`crate::skin::SkinBinding`]).
//! The dynamic mode poses the scene per frame ([`SceneAnimation::pose_scene`]) and rebuilds its
//! BVH; the lighting mesh stays keyed by source triangle (a point keeps its barycentrics), its
//! element areas following each triangle's posed area.
//!
//! Two sources feed the model: glTF node animations (hooked in by the glTF loader) and keyed
//! object motion from the job file ([`KeyedMotion`]).

use glam::{Mat3, Mat4, Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::scene::{PunctualLight, Scene};

/// How a channel interpolates between keyframes (glTF `animation.sampler.interpolation`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    Step,
    #[default]
    Linear,
    /// Cubic Hermite spline; values are stored as (in-tangent, value, out-tangent) triples.
    CubicSpline,
}

/// A value that can be keyframed.
pub trait Animatable: Copy {
    fn lerp_value(a: Self, b: Self, s: f32) -> Self;
    /// Hermite combination `h00·v0 + h10·m0 + h01·v1 + h11·m1`.
    fn hermite(v0: Self, m0: Self, v1: Self, m1: Self, s: f32) -> Self;
    /// Scale a tangent by the keyframe interval.
    fn scaled(self, k: f32) -> Self;
}

impl Animatable for Vec3 {
    fn lerp_value(a: Self, b: Self, s: f32) -> Self {
        a + (b - a) * s
    }
    fn hermite(v0: Self, m0: Self, v1: Self, m1: Self, s: f32) -> Self {
        let (h00, h10, h01, h11) = hermite_basis(s);
        v0 * h00 + m0 * h10 + v1 * h01 + m1 * h11
    }
    fn scaled(self, k: f32) -> Self {
        self * k
    }
}

/// A morph-target weight.
impl Animatable for f32 {
    fn lerp_value(a: Self, b: Self, s: f32) -> Self {
        a + (b - a) * s
    }
    fn hermite(v0: Self, m0: Self, v1: Self, m1: Self, s: f32) -> Self {
        let (h00, h10, h01, h11) = hermite_basis(s);
        v0 * h00 + m0 * h10 + v1 * h01 + m1 * h11
    }
    fn scaled(self, k: f32) -> Self {
        self * k
    }
}

impl Animatable for Quat {
    /// Spherical linear interpolation along the shorter arc (glTF: "slerp").
    fn lerp_value(a: Self, b: Self, s: f32) -> Self {
        slerp_shortest(a, b, s)
    }
    /// glTF: the cubic spline result of a rotation is normalised.
    fn hermite(v0: Self, m0: Self, v1: Self, m1: Self, s: f32) -> Self {
        let (h00, h10, h01, h11) = hermite_basis(s);
        let q = v0 * h00 + m0 * h10 + v1 * h01 + m1 * h11;
        let len = q.length();
        if len > 0.0 && len.is_finite() {
            q / len
        } else {
            v0
        }
    }
    fn scaled(self, k: f32) -> Self {
        self * k
    }
}

fn hermite_basis(s: f32) -> (f32, f32, f32, f32) {
    let s2 = s * s;
    let s3 = s2 * s;
    (
        2.0 * s3 - 3.0 * s2 + 1.0,
        s3 - 2.0 * s2 + s,
        -2.0 * s3 + 3.0 * s2,
        s3 - s2,
    )
}

fn slerp_shortest(a: Quat, b: Quat, s: f32) -> Quat {
    let mut d = a.dot(b);
    let b = if d < 0.0 {
        d = -d;
        -b
    } else {
        b
    };
    if d > 0.9995 {
        return (a + (b - a) * s).normalize();
    }
    let theta = d.clamp(-1.0, 1.0).acos();
    let sin = theta.sin();
    let wa = ((1.0 - s) * theta).sin() / sin;
    let wb = (s * theta).sin() / sin;
    (a * wa + b * wb).normalize()
}

/// One keyframed channel.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Channel<T> {
    pub interpolation: Interpolation,
    /// Keyframe times in seconds, strictly increasing.
    pub times: Vec<f32>,
    /// One value per key, or three per key (in-tangent, value, out-tangent) for CUBICSPLINE.
    pub values: Vec<T>,
}

impl<T: Animatable> Channel<T> {
    /// Check the key count and the time order; `what` names the channel in the error.
    pub fn validate(&self, what: &str) -> crate::Result<()> {
        let per_key = if self.interpolation == Interpolation::CubicSpline {
            3
        } else {
            1
        };
        if self.times.is_empty() {
            return Err(crate::Error::invalid(
                "animation",
                format!("{what}: no keyframes"),
            ));
        }
        if self.values.len() != per_key * self.times.len() {
            return Err(crate::Error::invalid(
                "animation",
                format!(
                    "{what}: {} values for {} keyframes (expected {})",
                    self.values.len(),
                    self.times.len(),
                    per_key * self.times.len()
                ),
            ));
        }
        if self.times.iter().any(|t| !t.is_finite()) || self.times.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(crate::Error::invalid(
                "animation",
                format!("{what}: keyframe times must be finite and strictly increasing"),
            ));
        }
        Ok(())
    }

    fn key_value(&self, k: usize) -> T {
        match self.interpolation {
            Interpolation::CubicSpline => self.values[3 * k + 1],
            _ => self.values[k],
        }
    }

    /// The channel's value at time `t`, clamped to the first/last key outside the key range.
    pub fn sample(&self, t: f32) -> T {
        let n = self.times.len();
        if n == 1 || t <= self.times[0] || t.is_nan() {
            return self.key_value(0);
        }
        if t >= self.times[n - 1] {
            return self.key_value(n - 1);
        }
        // Last key with time ≤ t.
        let k = self.times.partition_point(|&x| x <= t) - 1;
        let (t0, t1) = (self.times[k], self.times[k + 1]);
        let td = t1 - t0;
        let s = (t - t0) / td;
        match self.interpolation {
            Interpolation::Step => self.values[k],
            Interpolation::Linear => T::lerp_value(self.values[k], self.values[k + 1], s),
            Interpolation::CubicSpline => {
                let v0 = self.values[3 * k + 1];
                let b0 = self.values[3 * k + 2];
                let a1 = self.values[3 * (k + 1)];
                let v1 = self.values[3 * (k + 1) + 1];
                T::hermite(v0, b0.scaled(td), v1, a1.scaled(td), s)
            }
        }
    }

    /// Does the channel jump (a STEP key) at a time in (t0, t1]?
    pub fn has_step_in(&self, t0: f32, t1: f32) -> bool {
        self.interpolation == Interpolation::Step
            && self
                .times
                .iter()
                .enumerate()
                .any(|(k, &tk)| k > 0 && tk > t0 && tk <= t1)
    }
}

/// Translation, rotation, scale.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trs {
    pub translation: Vec3,
    pub rotation: Quat,
    pub scale: Vec3,
}

impl Default for Trs {
    fn default() -> Self {
        Trs {
            translation: Vec3::ZERO,
            rotation: Quat::IDENTITY,
            scale: Vec3::ONE,
        }
    }
}

impl Trs {
    fn matrix(&self) -> Mat4 {
        Mat4::from_scale_rotation_translation(self.scale, self.rotation, self.translation)
    }
}

/// One node of the animation hierarchy: its rest TRS and the channels that override it.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct AnimNode {
    pub name: String,
    /// Index of the parent in [`SceneAnimation::nodes`] (parents come before children).
    pub parent: Option<usize>,
    /// Local transform used where a channel is absent.
    pub rest: Trs,
    pub translation: Option<Channel<Vec3>>,
    pub rotation: Option<Channel<Quat>>,
    pub scale: Option<Channel<Vec3>>,
    /// A pivot (in the parent's space) the local transform acts about; zero for glTF nodes,
    /// the object's rest centre for job-file keyed motion.
    pub pivot: Vec3,
}

impl AnimNode {
    fn local_trs(&self, t: f32) -> Trs {
        Trs {
            translation: self
                .translation
                .as_ref()
                .map_or(self.rest.translation, |c| c.sample(t)),
            rotation: self
                .rotation
                .as_ref()
                .map_or(self.rest.rotation, |c| c.sample(t)),
            scale: self.scale.as_ref().map_or(self.rest.scale, |c| c.sample(t)),
        }
    }

    fn local_matrix(&self, t: f32) -> Mat4 {
        let m = self.local_trs(t).matrix();
        if self.pivot == Vec3::ZERO {
            m
        } else {
            Mat4::from_translation(self.pivot) * m * Mat4::from_translation(-self.pivot)
        }
    }

    fn is_animated(&self) -> bool {
        self.translation.is_some() || self.rotation.is_some() || self.scale.is_some()
    }

    fn has_step_in(&self, t0: f32, t1: f32) -> bool {
        self.translation
            .as_ref()
            .is_some_and(|c| c.has_step_in(t0, t1))
            || self
                .rotation
                .as_ref()
                .is_some_and(|c| c.has_step_in(t0, t1))
            || self.scale.as_ref().is_some_and(|c| c.has_step_in(t0, t1))
    }
}

/// "Scene mesh `mesh` is carried by node `node`; the loader baked it with world matrix `baked`."
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MeshBinding {
    /// Index into [`Scene::meshes`].
    pub mesh: usize,
    pub node: usize,
    /// The node's world matrix the loader used when baking the mesh.
    pub baked: Mat4,
}

/// The same for a punctual light (index into [`Scene::lights`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LightBinding {
    pub light: usize,
    pub node: usize,
    pub baked: Mat4,
}

/// All animation of a scene. An empty one is a static scene.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SceneAnimation {
    pub nodes: Vec<AnimNode>,
    pub meshes: Vec<MeshBinding>,
    pub lights: Vec<LightBinding>,
    /// Meshes that deform: skins whose joints animate, or whose mesh morphs (posed from their
    /// bind geometry).
    #[serde(default)]
    pub skins: Vec<crate::skin::SkinBinding>,
    /// Meshes whose morph-target weights animate (blended before skinning or the node's motion).
    #[serde(default)]
    pub morphs: Vec<crate::morph::MorphBinding>,
}

impl SceneAnimation {
    /// Check channels, node order and binding indices against `scene`.
    pub fn validate(&self, scene: &Scene) -> crate::Result<()> {
        for (i, n) in self.nodes.iter().enumerate() {
            if let Some(p) = n.parent
                && p >= i
            {
                return Err(crate::Error::invalid(
                    "animation",
                    format!(
                        "animation node {i} ({}): parent {p} must come before it",
                        n.name
                    ),
                ));
            }
            if let Some(c) = &n.translation {
                c.validate(&format!("node {} translation", n.name))?;
            }
            if let Some(c) = &n.rotation {
                c.validate(&format!("node {} rotation", n.name))?;
            }
            if let Some(c) = &n.scale {
                c.validate(&format!("node {} scale", n.name))?;
            }
        }
        for b in &self.meshes {
            if b.mesh >= scene.meshes.len() || b.node >= self.nodes.len() {
                return Err(crate::Error::invalid(
                    "animation",
                    format!(
                        "animation binding: mesh {} / node {} out of range",
                        b.mesh, b.node
                    ),
                ));
            }
        }
        for s in &self.skins {
            let Some(mesh) = scene.meshes.get(s.mesh) else {
                return Err(crate::Error::invalid(
                    "animation",
                    format!("skin binding: mesh {} out of range", s.mesh),
                ));
            };
            s.check(mesh, self.nodes.len())
                .map_err(|e| crate::Error::invalid("animation", e))?;
        }
        for m in &self.morphs {
            let Some(mesh) = scene.meshes.get(m.mesh) else {
                return Err(crate::Error::invalid(
                    "animation",
                    format!("morph binding: mesh {} out of range", m.mesh),
                ));
            };
            m.check(mesh)
                .map_err(|e| crate::Error::invalid("animation", e))?;
        }
        for b in &self.lights {
            if b.light >= scene.lights.len() || b.node >= self.nodes.len() {
                return Err(crate::Error::invalid(
                    "animation",
                    format!(
                        "animation binding: light {} / node {} out of range",
                        b.light, b.node
                    ),
                ));
            }
        }
        Ok(())
    }

    /// True if nothing moves: photons of any frame are valid for every frame.
    pub fn is_static(&self) -> bool {
        self.morphs.is_empty() && !self.bound_nodes().any(|n| self.moves(n))
    }

    /// Every node that places something: a mesh, a light or a skin's joint.
    fn bound_nodes(&self) -> impl Iterator<Item = usize> + '_ {
        self.meshes
            .iter()
            .map(|b| b.node)
            .chain(self.lights.iter().map(|b| b.node))
            .chain(self.skins.iter().flat_map(|s| s.joints.iter().copied()))
    }

    /// Does node `node` move: is it or an ancestor animated?
    pub(crate) fn moves(&self, node: usize) -> bool {
        let mut n = Some(node);
        while let Some(i) = n {
            if self.nodes[i].is_animated() {
                return true;
            }
            n = self.nodes[i].parent;
        }
        false
    }

    /// World matrices of all nodes at time `t`.
    pub(crate) fn node_world(&self, t: f32) -> Vec<Mat4> {
        let mut world: Vec<Mat4> = Vec::with_capacity(self.nodes.len());
        for n in &self.nodes {
            let local = n.local_matrix(t);
            let m = match n.parent {
                Some(p) => world[p] * local,
                None => local,
            };
            world.push(m);
        }
        world
    }

    fn mesh_transforms_in(&self, scene: &Scene, world: &[Mat4]) -> Vec<Mat4> {
        let mut out = vec![Mat4::IDENTITY; scene.meshes.len()];
        for b in &self.meshes {
            if let Some(slot) = out.get_mut(b.mesh) {
                *slot = world[b.node] * b.baked.inverse();
            }
        }
        out
    }

    /// Per punctual light, the delta transform at `t`.
    fn light_transforms(&self, scene: &Scene, t: f32) -> Vec<Mat4> {
        let world = self.node_world(t);
        let mut out = vec![Mat4::IDENTITY; scene.lights.len()];
        for b in &self.lights {
            if let Some(slot) = out.get_mut(b.light) {
                *slot = world[b.node] * b.baked.inverse();
            }
        }
        out
    }

    /// The scene posed at time `t`: moved meshes and lights in world space, skins deformed by
    /// their joints.
    pub fn pose_scene(&self, scene: &Scene, t: f32) -> Scene {
        let mut posed = scene.clone();
        let world = self.node_world(t);
        // Morphs first (in the space the mesh is baked in), then the node's motion or the skin.
        let mut morphed = vec![false; posed.meshes.len()];
        for morph in &self.morphs {
            if let Some(mesh) = posed.meshes.get_mut(morph.mesh) {
                morph.pose(mesh, t);
                morphed[morph.mesh] = true;
            }
        }
        for (mesh, m) in posed
            .meshes
            .iter_mut()
            .zip(self.mesh_transforms_in(scene, &world))
        {
            if m != Mat4::IDENTITY {
                apply_to_mesh(mesh, &m);
            }
        }
        for skin in &self.skins {
            if let Some(mesh) = posed.meshes.get_mut(skin.mesh) {
                if morphed[skin.mesh] {
                    skin.deform(mesh, &world);
                } else {
                    skin.pose(mesh, &world);
                }
            }
        }
        for (light, m) in posed.lights.iter_mut().zip(self.light_transforms(scene, t)) {
            if m != Mat4::IDENTITY {
                apply_to_light(light, &m);
            }
        }
        posed
    }

    /// Does any bound node jump (a STEP key) at a time in (t0, t1]? Such a jump is a temporal
    /// barrier for photon collection.
    pub fn has_step_in(&self, t0: f32, t1: f32) -> bool {
        let jumps = |node: usize| {
            let mut n = Some(node);
            while let Some(i) = n {
                if self.nodes[i].has_step_in(t0, t1) {
                    return true;
                }
                n = self.nodes[i].parent;
            }
            false
        };
        self.bound_nodes().any(jumps)
            || self
                .morphs
                .iter()
                .flat_map(|m| &m.weights)
                .any(|c| c.has_step_in(t0, t1))
    }

    /// Add job-file keyed motion: one root node per entry, bound to every mesh named
    /// `motion.object`, rotating about the objects' rest bounding-box centre.
    pub fn add_keyed_motion(&mut self, scene: &Scene, motion: &KeyedMotion) -> crate::Result<()> {
        let meshes: Vec<usize> = scene
            .meshes
            .iter()
            .enumerate()
            .filter(|(_, m)| m.name == motion.object)
            .map(|(i, _)| i)
            .collect();
        if meshes.is_empty() {
            return Err(crate::Error::invalid(
                "animation",
                format!("motion: no object named {:?} in the scene", motion.object),
            ));
        }
        if motion.keys.is_empty() {
            return Err(crate::Error::invalid(
                "animation",
                format!("motion for {:?}: no keys", motion.object),
            ));
        }
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for &i in &meshes {
            for &p in &scene.meshes[i].positions {
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        let pivot = if lo.x <= hi.x {
            (lo + hi) * 0.5
        } else {
            Vec3::ZERO
        };
        let times: Vec<f32> = motion.keys.iter().map(|k| k.t).collect();
        let translation = Channel {
            interpolation: motion.interpolation,
            times: times.clone(),
            values: motion
                .keys
                .iter()
                .map(|k| Vec3::from(k.translation))
                .collect(),
        };
        let rotation = Channel {
            interpolation: motion.interpolation,
            times,
            values: motion
                .keys
                .iter()
                .map(|k| {
                    let r = k.rotation_deg;
                    Quat::from_euler(
                        glam::EulerRot::XYZ,
                        r[0].to_radians(),
                        r[1].to_radians(),
                        r[2].to_radians(),
                    )
                })
                .collect(),
        };
        if motion.interpolation == Interpolation::CubicSpline {
            return Err(crate::Error::invalid(
                "animation",
                format!(
                    "motion for {:?}: interpolation must be \"step\" or \"linear\"",
                    motion.object
                ),
            ));
        }
        let what = format!("motion for {:?}", motion.object);
        translation.validate(&what)?;
        rotation.validate(&what)?;
        let node = self.nodes.len();
        self.nodes.push(AnimNode {
            name: motion.object.clone(),
            parent: None,
            rest: Trs::default(),
            translation: Some(translation),
            rotation: Some(rotation),
            scale: None,
            pivot,
        });
        for mesh in meshes {
            self.meshes.push(MeshBinding {
                mesh,
                node,
                baked: Mat4::IDENTITY,
            });
        }
        Ok(())
    }
}

/// Load a scene with its animation: glTF files with their node animations
/// ([`crate::gltf_loader::load_with_animation`], whose digest then covers the animation), other
/// formats static. The dynamic mode loads every scene this way (coordinator and workers alike,
/// so both see the same digest).
pub fn load_animated(
    path: &std::path::Path,
    options: &crate::scene::LoadOptions,
) -> crate::Result<(Scene, SceneAnimation)> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    let (scene, animation) = match ext.as_deref() {
        Some("gltf") | Some("glb") => crate::gltf_loader::load_with_animation(path, options)?,
        _ => (
            crate::scene::load(path, options)?,
            SceneAnimation::default(),
        ),
    };
    Ok((scene, animation))
}

/// Job-file object motion: keys of translation and rotation for the object(s) of one name.
/// Offsets are relative to the object's rest pose; rotation acts about its rest centre.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KeyedMotion {
    /// Mesh name in the scene.
    pub object: String,
    #[serde(default)]
    pub interpolation: Interpolation,
    pub keys: Vec<MotionKey>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotionKey {
    /// Seconds.
    pub t: f32,
    #[serde(default)]
    pub translation: [f32; 3],
    /// Euler angles X, Y, Z in degrees (applied in XYZ order).
    #[serde(default)]
    pub rotation_deg: [f32; 3],
}

/// Transform a mesh in place by an affine matrix (normals by the inverse transpose).
fn apply_to_mesh(mesh: &mut crate::scene::Mesh, m: &Mat4) {
    for p in &mut mesh.positions {
        *p = m.transform_point3(*p);
    }
    if let Some(normals) = &mut mesh.normals {
        let nm = Mat3::from_mat4(*m).inverse().transpose();
        for n in normals {
            *n = (nm * *n).normalize_or_zero();
        }
    }
    if m.determinant() < 0.0 {
        for tri in &mut mesh.indices {
            tri.swap(1, 2);
        }
    }
}

/// Transform a punctual light in place.
fn apply_to_light(light: &mut PunctualLight, m: &Mat4) {
    match light {
        PunctualLight::Point { position, .. } => *position = m.transform_point3(*position),
        PunctualLight::Spot {
            position,
            direction,
            ..
        } => {
            *position = m.transform_point3(*position);
            *direction = m.transform_vector3(*direction).normalize_or_zero();
        }
        PunctualLight::Directional { direction, .. } => {
            *direction = m.transform_vector3(*direction).normalize_or_zero();
        }
    }
}
