//! Morph targets whose weights animate (glTF 2.0, "Morph Targets"): a mesh's base geometry and
//! its targets' displacements, kept in the space the loader bakes the mesh in (world space at
//! rest; a skinned mesh's bind space), blended at any time by the weights' channels. The dynamic
//! mode poses them per frame ([`crate::animation::SceneAnimation::pose_scene`]); still scenes
//! are morphed once, at time 0, by the loader.
//!
//! Blending in the baked space is exact for positions (the node's transform is affine) and, for
//! normals and tangents, the same as blending in mesh space and transforming after: the base
//! and displacements are kept transformed but not normalised, and the blend is normalised.

use glam::{Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::animation::Channel;
use crate::scene::Mesh;

/// One target's displacements, one per vertex, in the baked space.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct MorphTarget {
    pub(crate) positions: Option<Vec<Vec3>>,
    pub(crate) normals: Option<Vec<Vec3>>,
    pub(crate) tangents: Option<Vec<Vec3>>,
}

/// A scene mesh whose morph-target weights animate.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MorphBinding {
    /// Index into [`crate::scene::Scene::meshes`].
    pub(crate) mesh: usize,
    /// Positions with every weight zero.
    pub(crate) positions: Vec<Vec3>,
    /// Normals with every weight zero, transformed, not normalised; `None` where the mesh has
    /// none (face normals).
    pub(crate) normals: Option<Vec<Vec3>>,
    /// The file's tangents with every weight zero (xyz transformed, not normalised; w the
    /// handedness); `None` where the mesh has none or generated them (they stay as generated
    /// at time 0).
    pub(crate) tangents: Option<Vec<Vec4>>,
    pub(crate) targets: Vec<MorphTarget>,
    /// Each target's weight over time, in target order.
    pub(crate) weights: Vec<Channel<f32>>,
}

impl MorphBinding {
    /// `mesh`'s vertices at time `t`: the base plus each target's displacements times its
    /// weight; a normal or tangent that degenerates keeps the base direction.
    pub(crate) fn pose(&self, mesh: &mut Mesh, t: f32) {
        let weights: Vec<f32> = self.weights.iter().map(|c| c.sample(t)).collect();
        let blend = |base: &[Vec3], of: fn(&MorphTarget) -> Option<&Vec<Vec3>>| -> Vec<Vec3> {
            let mut out = base.to_vec();
            for (target, &w) in self.targets.iter().zip(&weights) {
                if w == 0.0 || !w.is_finite() {
                    continue;
                }
                if let Some(d) = of(target) {
                    for (o, d) in out.iter_mut().zip(d) {
                        *o += *d * w;
                    }
                }
            }
            out
        };
        mesh.positions = blend(&self.positions, |t| t.positions.as_ref());
        if let (Some(base), Some(normals)) = (&self.normals, &mut mesh.normals) {
            let blended = blend(base, |t| t.normals.as_ref());
            for ((n, b), base) in normals.iter_mut().zip(blended).zip(base) {
                *n = unit_or(b, *base);
            }
        }
        if let (Some(base), Some(tangents)) = (&self.tangents, &mut mesh.tangents) {
            let xyz: Vec<Vec3> = base.iter().map(|t| t.truncate()).collect();
            let blended = blend(&xyz, |t| t.tangents.as_ref());
            for ((t, b), base) in tangents.iter_mut().zip(blended).zip(base) {
                *t = unit_or(b, base.truncate()).extend(base.w);
            }
        }
    }

    /// An error saying what does not fit `mesh`: a base or a displacement that does not cover
    /// its vertices, or a weight channel per target missing.
    pub(crate) fn check(&self, mesh: &Mesh) -> Result<(), String> {
        let n = mesh.positions.len();
        let fits = |v: Option<usize>| v.is_none_or(|len| len == n);
        let ok = self.positions.len() == n
            && fits(self.normals.as_ref().map(Vec::len))
            && fits(self.tangents.as_ref().map(Vec::len))
            && self.targets.iter().all(|t| {
                fits(t.positions.as_ref().map(Vec::len))
                    && fits(t.normals.as_ref().map(Vec::len))
                    && fits(t.tangents.as_ref().map(Vec::len))
            });
        if !ok {
            return Err(format!(
                "the morph targets of mesh {:?} do not cover its {n} vertices",
                mesh.name
            ));
        }
        if self.weights.len() < self.targets.len() {
            return Err(format!(
                "mesh {:?}: {} weight channels for {} morph targets",
                mesh.name,
                self.weights.len(),
                self.targets.len()
            ));
        }
        for c in &self.weights {
            c.validate(&format!("mesh {:?} morph weights", mesh.name))
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

fn unit_or(v: Vec3, fallback: Vec3) -> Vec3 {
    let u = v.normalize_or_zero();
    if u.is_finite() && u != Vec3::ZERO {
        u
    } else {
        fallback.normalize_or_zero()
    }
}
