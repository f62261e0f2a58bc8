//! Linear-blend skinning (glTF `skins`, `JOINTS_0`/`WEIGHTS_0`): a skinned mesh's vertices
//! follow its joints, each vertex by the weighted sum of up to four joint matrices
//! `world(joint) · inverseBind(joint)` (the glTF specification, "Skins"; the skinned mesh's own
//! node transform is ignored). Normals follow the inverse transpose of the blended matrix,
//! tangents its linear part.

use glam::{Mat3, Mat4, Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::scene::Mesh;

/// Which joints move each vertex of one mesh, and by how much.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct Influences {
    /// Per vertex, four indices into the skin's joint list.
    pub(crate) joints: Vec<[u16; 4]>,
    /// Per vertex, the four weights (normalised to sum 1 by [`Influences::normalised`]).
    pub(crate) weights: Vec<[f32; 4]>,
}

impl Influences {
    /// Checks the influences against a vertex count and a joint count, and normalises each
    /// vertex's weights to sum to one (glTF requires it; exporters round). A vertex whose
    /// weights are all zero stays where the mesh puts it (identity). Errors say what is wrong.
    pub(crate) fn normalised(mut self, vertices: usize, joints: usize) -> Result<Self, String> {
        if self.joints.len() != vertices || self.weights.len() != vertices {
            return Err(format!(
                "JOINTS_0/WEIGHTS_0 have {}/{} entries for {vertices} vertices",
                self.joints.len(),
                self.weights.len()
            ));
        }
        for (v, (js, ws)) in self.joints.iter().zip(self.weights.iter_mut()).enumerate() {
            if ws.iter().any(|w| !w.is_finite() || *w < 0.0) {
                return Err(format!("vertex {v}: skin weights must be finite and ≥ 0"));
            }
            for (j, w) in js.iter().zip(ws.iter()) {
                if *w > 0.0 && *j as usize >= joints {
                    return Err(format!(
                        "vertex {v}: joint {j} is out of range (the skin has {joints} joints)"
                    ));
                }
            }
            let sum: f32 = ws.iter().sum();
            if sum > 0.0 {
                ws.iter_mut().for_each(|w| *w /= sum);
            }
        }
        Ok(self)
    }
}

/// A scene mesh whose skin animates: what posing it at any time needs (the dynamic mode poses
/// it per frame, [`crate::animation::SceneAnimation::pose_scene`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SkinBinding {
    /// Index into [`crate::scene::Scene::meshes`].
    pub(crate) mesh: usize,
    /// Per joint, its node in [`crate::animation::SceneAnimation::nodes`].
    pub(crate) joints: Vec<usize>,
    pub(crate) inverse_bind: Vec<Mat4>,
    pub(crate) influences: Influences,
    /// The mesh's vertices in bind (mesh) space, morph targets applied.
    pub(crate) bind_positions: Vec<Vec3>,
    pub(crate) bind_normals: Option<Vec<Vec3>>,
    pub(crate) bind_tangents: Option<Vec<Vec4>>,
}

impl SkinBinding {
    /// `mesh` posed by its joints' world matrices `node_world` (indexed like the animation's
    /// nodes): its bind-space vertices deformed.
    pub(crate) fn pose(&self, mesh: &mut Mesh, node_world: &[Mat4]) {
        mesh.positions.clone_from(&self.bind_positions);
        mesh.normals.clone_from(&self.bind_normals);
        mesh.tangents.clone_from(&self.bind_tangents);
        self.deform(mesh, node_world);
    }

    /// `mesh`, whose vertices are in bind space already (a morph set them), posed by its
    /// joints' world matrices `node_world`.
    pub(crate) fn deform(&self, mesh: &mut Mesh, node_world: &[Mat4]) {
        let joint_world: Vec<Mat4> = self.joints.iter().map(|&j| node_world[j]).collect();
        let matrices = joint_matrices(&joint_world, &self.inverse_bind);
        deform(mesh, &matrices, &self.influences);
    }

    /// An error naming what does not fit: a joint outside `nodes` nodes, too few inverse bind
    /// matrices, or bind geometry and influences that do not cover `mesh`'s vertices.
    pub(crate) fn check(&self, mesh: &Mesh, nodes: usize) -> Result<(), String> {
        let n = mesh.positions.len();
        if let Some(j) = self.joints.iter().find(|&&j| j >= nodes) {
            return Err(format!(
                "skin joint node {j} is out of range ({nodes} nodes)"
            ));
        }
        if self.inverse_bind.len() < self.joints.len() {
            return Err(format!(
                "{} inverse bind matrices for {} joints",
                self.inverse_bind.len(),
                self.joints.len()
            ));
        }
        let covers = self.bind_positions.len() == n
            && self.influences.joints.len() == n
            && self.influences.weights.len() == n
            && self.bind_normals.as_ref().is_none_or(|v| v.len() == n)
            && self.bind_tangents.as_ref().is_none_or(|v| v.len() == n);
        let in_range = self
            .influences
            .joints
            .iter()
            .zip(&self.influences.weights)
            .all(|(js, ws)| {
                js.iter()
                    .zip(ws)
                    .all(|(&j, &w)| w <= 0.0 || (j as usize) < self.joints.len())
            });
        if !covers || !in_range {
            return Err(format!(
                "the skin's bind geometry or influences do not fit mesh {:?} ({n} vertices)",
                mesh.name
            ));
        }
        Ok(())
    }
}

/// The skinning matrix of every joint: `world(joint) · inverse_bind(joint)`.
pub(crate) fn joint_matrices(joint_world: &[Mat4], inverse_bind: &[Mat4]) -> Vec<Mat4> {
    joint_world
        .iter()
        .zip(inverse_bind)
        .map(|(w, b)| *w * *b)
        .collect()
}

/// Poses `mesh`, whose vertices are in its own (bind) space, by `matrices` (one per joint).
/// A vertex with no weight keeps its position; a normal or tangent that degenerates keeps its
/// bind-space direction.
pub(crate) fn deform(mesh: &mut Mesh, matrices: &[Mat4], influences: &Influences) {
    let blended = |v: usize| -> Option<Mat4> {
        let (js, ws) = (&influences.joints[v], &influences.weights[v]);
        let mut m = Mat4::ZERO;
        let mut any = false;
        for (j, w) in js.iter().zip(ws) {
            if *w > 0.0 {
                m += matrices[*j as usize] * *w;
                any = true;
            }
        }
        any.then_some(m)
    };
    let per_vertex: Vec<Option<Mat4>> = (0..mesh.positions.len()).map(blended).collect();
    for (p, m) in mesh.positions.iter_mut().zip(&per_vertex) {
        if let Some(m) = m {
            *p = m.transform_point3(*p);
        }
    }
    if let Some(normals) = &mut mesh.normals {
        for (n, m) in normals.iter_mut().zip(&per_vertex) {
            if let Some(m) = m {
                let normal_matrix = Mat3::from_mat4(*m).inverse().transpose();
                let posed = (normal_matrix * *n).normalize_or_zero();
                if posed.is_finite() && posed != Vec3::ZERO {
                    *n = posed;
                }
            }
        }
    }
    if let Some(tangents) = &mut mesh.tangents {
        for (t, m) in tangents.iter_mut().zip(&per_vertex) {
            if let Some(m) = m {
                let posed = (Mat3::from_mat4(*m) * t.truncate()).normalize_or_zero();
                if posed.is_finite() && posed != Vec3::ZERO {
                    *t = Vec4::from((posed, t.w));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strip() -> Mesh {
        Mesh {
            object_id: 1,
            name: "strip".into(),
            material: 0,
            positions: vec![
                Vec3::ZERO,
                Vec3::new(0.0, 1.0, 0.0),
                Vec3::new(0.0, 2.0, 0.0),
            ],
            normals: Some(vec![Vec3::X; 3]),
            uvs: None,
            uvs1: None,
            tangents: None,
            indices: vec![[0, 1, 2]],
        }
    }

    #[test]
    fn vertices_blend_their_joints_matrices() {
        // Joint 0 stays, joint 1 (bound at y = 1) turns 90° about z.
        let bind = [
            Mat4::IDENTITY,
            Mat4::from_translation(Vec3::new(0.0, -1.0, 0.0)),
        ];
        let world = [
            Mat4::IDENTITY,
            Mat4::from_translation(Vec3::Y) * Mat4::from_rotation_z(std::f32::consts::FRAC_PI_2),
        ];
        let m = joint_matrices(&world, &bind);
        let influences = Influences {
            joints: vec![[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]],
            weights: vec![
                [1.0, 0.0, 0.0, 0.0],
                [0.5, 0.5, 0.0, 0.0],
                [2.0, 0.0, 0.0, 0.0],
            ],
        }
        .normalised(3, 2)
        .unwrap();
        let mut mesh = strip();
        deform(&mut mesh, &m, &influences);
        assert!(mesh.positions[0].abs_diff_eq(Vec3::ZERO, 1e-6));
        // The middle vertex is at the joint: both matrices leave it at (0, 1, 0).
        assert!(mesh.positions[1].abs_diff_eq(Vec3::Y, 1e-6));
        // The tip turns about the joint to (−1, 1, 0), its normal to +Y.
        assert!(mesh.positions[2].abs_diff_eq(Vec3::new(-1.0, 1.0, 0.0), 1e-6));
        let n = mesh.normals.as_ref().unwrap();
        assert!(n[2].abs_diff_eq(Vec3::Y, 1e-6), "{:?}", n[2]);
        assert!(n[0].abs_diff_eq(Vec3::X, 1e-6));
    }

    #[test]
    fn bad_influences_are_named() {
        let short = Influences {
            joints: vec![[0; 4]],
            weights: vec![[1.0, 0.0, 0.0, 0.0]],
        };
        assert!(
            short
                .clone()
                .normalised(2, 1)
                .unwrap_err()
                .contains("2 vertices")
        );
        let out_of_range = Influences {
            joints: vec![[3, 0, 0, 0]],
            weights: vec![[1.0, 0.0, 0.0, 0.0]],
        };
        assert!(
            out_of_range
                .normalised(1, 2)
                .unwrap_err()
                .contains("joint 3")
        );
        let negative = Influences {
            joints: vec![[0; 4]],
            weights: vec![[-1.0, 0.0, 0.0, 0.0]],
        };
        assert!(negative.normalised(1, 1).unwrap_err().contains("vertex 0"));
    }
}
