//! Animation sampling: STEP, LINEAR (slerp), CUBICSPLINE (Hermite, tangents scaled by the key
//! interval) against hand-computed values and against the InterpolationTest glTF asset.

use glam::{Mat4, Quat, Vec3};
use glimpse_common::animation::*;
use glimpse_common::scene::{Mesh, PunctualLight, Scene};

fn close3(a: Vec3, b: Vec3, eps: f32) -> bool {
    (a - b).abs().max_element() <= eps
}

fn closeq(a: Quat, b: Quat, eps: f32) -> bool {
    // q and -q are the same rotation.
    a.dot(b).abs() >= 1.0 - eps
}

fn vec_channel(interpolation: Interpolation, times: &[f32], values: &[Vec3]) -> Channel<Vec3> {
    Channel {
        interpolation,
        times: times.to_vec(),
        values: values.to_vec(),
    }
}

#[test]
fn step_holds_the_previous_key_and_clamps() {
    let c = vec_channel(
        Interpolation::Step,
        &[1.0, 2.0, 4.0],
        &[Vec3::X, Vec3::Y, Vec3::Z],
    );
    c.validate("t").unwrap();
    assert_eq!(c.sample(0.0), Vec3::X); // before the first key
    assert_eq!(c.sample(1.0), Vec3::X);
    assert_eq!(c.sample(1.999), Vec3::X);
    assert_eq!(c.sample(2.0), Vec3::Y);
    assert_eq!(c.sample(3.9), Vec3::Y);
    assert_eq!(c.sample(4.0), Vec3::Z);
    assert_eq!(c.sample(100.0), Vec3::Z); // after the last key
    assert!(c.has_step_in(1.5, 2.0));
    assert!(!c.has_step_in(2.0, 3.0));
}

#[test]
fn linear_interpolates_translation() {
    let c = vec_channel(
        Interpolation::Linear,
        &[0.0, 2.0],
        &[Vec3::new(0.0, 0.0, 0.0), Vec3::new(4.0, -2.0, 1.0)],
    );
    assert!(close3(c.sample(0.5), Vec3::new(1.0, -0.5, 0.25), 1e-6));
    assert!(close3(c.sample(1.5), Vec3::new(3.0, -1.5, 0.75), 1e-6));
    assert!(!c.has_step_in(0.0, 2.0));
}

#[test]
fn linear_rotation_is_slerp_on_the_short_arc() {
    let a = Quat::IDENTITY;
    let b = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
    let c = Channel {
        interpolation: Interpolation::Linear,
        times: vec![0.0, 1.0],
        values: vec![a, -b], // same rotation, opposite hemisphere
    };
    // Slerp: a quarter of the way is a rotation by 22.5°, not the normalised lerp.
    let q = c.sample(0.25);
    assert!(closeq(
        q,
        Quat::from_rotation_z(std::f32::consts::PI / 8.0),
        1e-6
    ));
    let q = c.sample(0.5);
    assert!(closeq(
        q,
        Quat::from_rotation_z(std::f32::consts::FRAC_PI_4),
        1e-6
    ));
}

#[test]
fn cubic_spline_scales_tangents_by_the_interval() {
    // Keys at t = 1 and t = 3 (interval 2). Values 0 and 1 in x, out-tangent of key 0 is 1,
    // in-tangent of key 1 is 2 (per second).
    let v = |x: f32| Vec3::new(x, 0.0, 0.0);
    let c = vec_channel(
        Interpolation::CubicSpline,
        &[1.0, 3.0],
        &[v(9.0), v(0.0), v(1.0), v(2.0), v(1.0), v(9.0)],
    );
    c.validate("cubic").unwrap();
    // At s = 0.5: h00 = h01 = 0.5, h10 = 0.125, h11 = -0.125; tangents × td = 2.
    // p = 0.5·0 + 0.125·(2·1) + 0.5·1 - 0.125·(2·2) = 0.25
    assert!(close3(c.sample(2.0), v(0.25), 1e-6));
    // At s = 0.25: h00 = 0.84375, h10 = 0.140625, h01 = 0.15625, h11 = -0.046875.
    // p = 0.140625·2 + 0.15625 - 0.046875·4 = 0.25
    assert!(close3(c.sample(1.5), v(0.25), 1e-6));
    // Keys themselves, and clamping, use the value (middle of the triple), never a tangent.
    assert_eq!(c.sample(1.0), v(0.0));
    assert_eq!(c.sample(3.0), v(1.0));
    assert_eq!(c.sample(-5.0), v(0.0));
    assert_eq!(c.sample(5.0), v(1.0));
}

#[test]
fn cubic_spline_rotation_is_normalised() {
    let a = Quat::IDENTITY;
    let b = Quat::from_rotation_y(1.0);
    let z = Quat::from_xyzw(0.0, 0.0, 0.0, 0.0);
    let c = Channel {
        interpolation: Interpolation::CubicSpline,
        times: vec![0.0, 1.0],
        values: vec![z, a, z, z, b, z],
    };
    let q = c.sample(0.5);
    assert!((q.length() - 1.0).abs() < 1e-6);
    // Zero tangents: the Hermite curve is symmetric, so at s = 0.5 it is nlerp(a, b, 0.5).
    assert!(closeq(q, (a + b).normalize(), 1e-6));
}

#[test]
fn bad_channels_are_rejected() {
    let c = vec_channel(Interpolation::CubicSpline, &[0.0, 1.0], &[Vec3::ZERO; 2]);
    assert!(c.validate("x").is_err());
    let c = vec_channel(Interpolation::Linear, &[1.0, 1.0], &[Vec3::ZERO; 2]);
    assert!(c.validate("x").is_err());
    let c = vec_channel(Interpolation::Linear, &[], &[]);
    assert!(c.validate("x").is_err());
}

fn unit_quad(name: &str) -> Mesh {
    Mesh {
        object_id: 1,
        name: name.into(),
        material: 0,
        positions: vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ],
        normals: Some(vec![Vec3::Z; 4]),
        uvs: None,
        indices: vec![[0, 1, 2], [0, 2, 3]],
        tangents: None,
        uvs1: None,
    }
}

#[test]
fn posing_moves_bound_meshes_relative_to_their_baked_pose() {
    let mut scene = Scene {
        meshes: vec![unit_quad("a"), unit_quad("b")],
        lights: vec![PunctualLight::Point {
            position: Vec3::new(0.0, 0.0, 1.0),
            intensity: [1.0; 3],
            range: None,
        }],
        ..Default::default()
    };
    scene.meshes[1].object_id = 2;
    // Node 0 (parent) rests at x = 10; node 1 (child) rotates about z from 0 to 90°.
    // The loader baked mesh 0 with the rest world matrix of node 1 (translation x = 10).
    let parent = AnimNode {
        name: "parent".into(),
        rest: Trs {
            translation: Vec3::new(10.0, 0.0, 0.0),
            ..Default::default()
        },
        ..Default::default()
    };
    let child = AnimNode {
        name: "child".into(),
        parent: Some(0),
        rotation: Some(Channel {
            interpolation: Interpolation::Linear,
            times: vec![0.0, 1.0],
            values: vec![
                Quat::IDENTITY,
                Quat::from_rotation_z(std::f32::consts::FRAC_PI_2),
            ],
        }),
        ..Default::default()
    };
    let baked = Mat4::from_translation(Vec3::new(10.0, 0.0, 0.0));
    // Shift the baked positions to match that world matrix.
    for p in &mut scene.meshes[0].positions {
        *p += Vec3::new(10.0, 0.0, 0.0);
    }
    let anim = SceneAnimation {
        nodes: vec![parent, child],
        meshes: vec![MeshBinding {
            mesh: 0,
            node: 1,
            baked,
        }],
        lights: vec![LightBinding {
            light: 0,
            node: 1,
            baked,
        }],
        skins: Vec::new(),
        morphs: Vec::new(),
    };
    anim.validate(&scene).unwrap();
    assert!(!anim.is_static());
    let at0 = anim.pose_scene(&scene, 0.0);
    for (a, b) in at0.meshes[0]
        .positions
        .iter()
        .zip(&scene.meshes[0].positions)
    {
        assert!(close3(*a, *b, 1e-5));
    }
    let at1 = anim.pose_scene(&scene, 1.0);
    // Local (1, 0, 0) → rotated to (0, 1, 0) → world (10, 1, 0).
    assert!(close3(
        at1.meshes[0].positions[1],
        Vec3::new(10.0, 1.0, 0.0),
        1e-5
    ));
    // Mesh b is not bound: unchanged.
    assert_eq!(at1.meshes[1].positions, scene.meshes[1].positions);
    // The light baked at (0, 0, 1) is local (-10, 0, 1) → rotated (0, -10, 1) → world (10, -10, 1).
    match &at1.lights[0] {
        PunctualLight::Point { position, .. } => {
            assert!(
                close3(*position, Vec3::new(10.0, -10.0, 1.0), 1e-4),
                "{position}"
            )
        }
        _ => unreachable!(),
    }
    assert!(SceneAnimation::default().is_static());
}

#[test]
fn keyed_motion_from_a_job_file() {
    let scene = Scene {
        meshes: vec![unit_quad("cube")],
        ..Default::default()
    };
    let motion: KeyedMotion = toml::from_str(
        r#"
        object = "cube"
        interpolation = "linear"
        keys = [
          { t = 0.0 },
          { t = 2.0, translation = [2.0, 0.0, 0.0], rotation_deg = [0.0, 0.0, 90.0] },
        ]
        "#,
    )
    .unwrap();
    let mut anim = SceneAnimation::default();
    anim.add_keyed_motion(&scene, &motion).unwrap();
    assert!(!anim.is_static());
    let posed = anim.pose_scene(&scene, 1.0);
    // Half way: +1 in x and 45° about the quad's centre (0.5, 0.5, 0).
    // Vertex (0,0,0): relative (-0.5,-0.5) → rotated (0, -√½) → (0.5, 0.5-√½) + (1, 0).
    let h = std::f32::consts::FRAC_1_SQRT_2;
    assert!(close3(
        posed.meshes[0].positions[0],
        Vec3::new(1.5, 0.5 - h, 0.0),
        1e-5
    ));
    let bad = KeyedMotion {
        object: "nope".into(),
        ..motion.clone()
    };
    assert!(anim.add_keyed_motion(&scene, &bad).is_err());
    let step = KeyedMotion {
        interpolation: Interpolation::Step,
        ..motion
    };
    let mut anim = SceneAnimation::default();
    anim.add_keyed_motion(&scene, &step).unwrap();
    assert!(anim.has_step_in(1.9, 2.0));
    assert!(!anim.has_step_in(0.0, 1.9));
}

/// Parse the InterpolationTest asset's animations with the `gltf` crate into our channels and
/// check them at every key and half way between keys against values computed from the raw data.
#[test]
fn interpolation_test_asset() {
    let path = glimpse_common::shared_dir::shared_scenes_dir()
        .join("InterpolationTest/glTF/InterpolationTest.gltf");
    if !path.exists() {
        eprintln!("skipping: {} not found", path.display());
        return;
    }
    let (doc, buffers, _) = gltf::import(&path).unwrap();
    let mut checked = [0usize; 3];
    for anim in doc.animations() {
        for ch in anim.channels() {
            let reader = ch.reader(|b| Some(&buffers[b.index()]));
            let times: Vec<f32> = reader.read_inputs().unwrap().collect();
            let interp = match ch.sampler().interpolation() {
                gltf::animation::Interpolation::Step => Interpolation::Step,
                gltf::animation::Interpolation::Linear => Interpolation::Linear,
                gltf::animation::Interpolation::CubicSpline => Interpolation::CubicSpline,
            };
            let cubic = interp == Interpolation::CubicSpline;
            let key_val = |k: usize| if cubic { 3 * k + 1 } else { k };
            match reader.read_outputs().unwrap() {
                gltf::animation::util::ReadOutputs::Translations(it)
                | gltf::animation::util::ReadOutputs::Scales(it) => {
                    let values: Vec<Vec3> = it.map(Vec3::from).collect();
                    let c = vec_channel(interp, &times, &values);
                    c.validate("asset").unwrap();
                    for k in 0..times.len() {
                        assert!(close3(c.sample(times[k]), values[key_val(k)], 1e-5));
                    }
                    for k in 0..times.len() - 1 {
                        let tm = 0.5 * (times[k] + times[k + 1]);
                        let td = times[k + 1] - times[k];
                        let (v0, v1) = (values[key_val(k)], values[key_val(k + 1)]);
                        let expect = match interp {
                            Interpolation::Step => v0,
                            Interpolation::Linear => (v0 + v1) * 0.5,
                            Interpolation::CubicSpline => {
                                let b0 = values[3 * k + 2];
                                let a1 = values[3 * (k + 1)];
                                (v0 + v1) * 0.5 + (b0 - a1) * (td / 8.0)
                            }
                        };
                        assert!(
                            close3(c.sample(tm), expect, 1e-4),
                            "{interp:?} at {tm}: {} vs {expect}",
                            c.sample(tm)
                        );
                    }
                    checked[interp as usize] += 1;
                }
                gltf::animation::util::ReadOutputs::Rotations(r) => {
                    let values: Vec<Quat> = r.into_f32().map(Quat::from_array).collect();
                    let c = Channel {
                        interpolation: interp,
                        times: times.clone(),
                        values: values.clone(),
                    };
                    c.validate("asset").unwrap();
                    for k in 0..times.len() {
                        assert!(closeq(
                            c.sample(times[k]),
                            values[key_val(k)].normalize(),
                            1e-5
                        ));
                    }
                    for k in 0..times.len() - 1 {
                        let tm = 0.5 * (times[k] + times[k + 1]);
                        let (q0, q1) = (values[key_val(k)], values[key_val(k + 1)]);
                        let q = c.sample(tm);
                        assert!((q.length() - 1.0).abs() < 1e-5);
                        match interp {
                            Interpolation::Step => assert!(closeq(q, q0, 1e-5)),
                            // Slerp half way: equal angle to both ends.
                            Interpolation::Linear => {
                                let (d0, d1) = (q.dot(q0).abs(), q.dot(q1).abs());
                                assert!((d0 - d1).abs() < 1e-4, "{d0} vs {d1}");
                            }
                            Interpolation::CubicSpline => {}
                        }
                    }
                    checked[interp as usize] += 1;
                }
                _ => {}
            }
        }
    }
    assert_eq!(checked, [3, 3, 3], "three channels of each interpolation");
}
