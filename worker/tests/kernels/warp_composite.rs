//! Compositing the two warped keyframes (docs/render-spec.md B4, test B11.6), validation against the
//! item buffer (B3.5), AQM hole filling (B6) and the final in-between assembly (B7).

#![allow(clippy::needless_range_loop)]

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, MaterialClass, PixelMask};
use glimpse_worker::warp::bench::wall_and_column;
use glimpse_worker::warp::composite::{fill_holes_for_aqm, push_pull};
use glimpse_worker::warp::masks::InbetweenMasks;
use glimpse_worker::warp::synthetic::{Quad, SyntheticScene, constant};
use glimpse_worker::warp::{
    AssemblyError, CompositeParams, WarpParams, WarpedFrame, aqm_inputs, assemble_inbetween,
    composite, predict_inbetween, time_weight_b, warp_frame,
};

fn shifted(cam: &Camera, dx: f64) -> Camera {
    Camera {
        position: cam.position + DVec3::new(dx, 0.0, 0.0),
        ..*cam
    }
}

/// k0 and kN either side of a column before a wall, and the middle frame.
fn segment() -> (SyntheticScene, Frame, Frame, Camera) {
    let (scene, cam) = wall_and_column(96, 64);
    let k0 = scene.render(&shifted(&cam, -0.4), 1);
    let kn = scene.render(&shifted(&cam, 0.4), 1);
    (scene, k0, kn, cam)
}

#[test]
fn keyframes_seeing_either_side_of_an_occluder_leave_holes_only_where_neither_sees() {
    let (scene, k0, kn, mid) = segment();
    let a = warp_frame(&k0, &mid, &WarpParams::default());
    let b = warp_frame(&kn, &mid, &WarpParams::default());
    assert!(a.holes.count() > 0 && b.holes.count() > 0);
    let c = composite(&a, &b, 0.5, None, &CompositeParams::default());
    let both = PixelMask::from_fn(96, 64, |x, y| {
        let i = (y * 96 + x) as usize;
        a.holes.get(i) && b.holes.get(i)
    });
    assert_eq!(
        c.holes, both,
        "composite holes must be exactly where neither warp has a sample"
    );
    // Behind the column each keyframe sees one side: A's disocclusion is filled from B.
    let filled = a.holes.indices().filter(|&i| !b.holes.get(i)).count();
    assert!(filled > 10);
    // Filled pixels show what the middle camera really sees.
    let truth = scene.render(&mid, 1);
    for i in a.holes.indices().filter(|&i| !b.holes.get(i)) {
        assert_eq!(c.object_id[i], b.object_id[i]);
        assert_eq!(c.weight_a[i], 0.0);
    }
    let wrong = (0..c.pixel_count())
        .filter(|&i| !c.holes.get(i) && c.object_id[i] != truth.object_id[i])
        .count();
    assert!(wrong <= 2 * 64, "{wrong} pixels show the wrong object");
    // Weights are shares in [0, 1]; agreeing pixels blend ½–½ (equal stretch, t = ½).
    for i in 0..c.pixel_count() {
        assert!((0.0..=1.0).contains(&c.weight_a[i]));
        assert!(c.radiance[i].iter().all(|v| v.is_finite()));
    }
    let balanced = (0..c.pixel_count())
        .filter(|&i| !a.holes.get(i) && !b.holes.get(i) && a.object_id[i] == b.object_id[i])
        .filter(|&i| (a.stretch[i] - b.stretch[i]).abs() < 1e-6 && a.stretch[i] <= 1.0)
        .filter(|&i| (a.depth[i] - b.depth[i]).abs() < 0.001 * a.depth[i])
        .inspect(|&i| assert!((c.weight_a[i] - 0.5).abs() < 1e-6, "w_a {}", c.weight_a[i]))
        .count();
    assert!(balanced > 0);
}

#[test]
fn segment_ends_return_the_keyframes_exactly() {
    let (_, k0, kn, _) = segment();
    let (c0, cn) = (k0.camera, kn.camera);
    let params = WarpParams::default();
    // j = 0: k′ is k0 warped to its own camera (the identity shortcut), k″ is kN warped there.
    let a = warp_frame(&k0, &c0, &params);
    let b = warp_frame(&kn, &c0, &params);
    let c = composite(
        &a,
        &b,
        time_weight_b(0, 24),
        None,
        &CompositeParams::default(),
    );
    assert_eq!(c.holes.count(), 0);
    for i in 0..k0.pixel_count() {
        for ch in 0..3 {
            assert_eq!(c.radiance[i][ch].to_bits(), k0.radiance[i][ch].to_bits());
        }
        assert_eq!(c.depth[i].to_bits(), k0.depth[i].to_bits());
    }
    assert_eq!(c.object_id, k0.object_id);
    // j = N: kN exactly.
    let a = warp_frame(&k0, &cn, &params);
    let b = warp_frame(&kn, &cn, &params);
    let c = composite(
        &a,
        &b,
        time_weight_b(24, 24),
        None,
        &CompositeParams::default(),
    );
    assert_eq!(c.radiance, kn.radiance);
    assert_eq!(c.depth, kn.depth);
}

/// A hand-made warp: every pixel the same sample.
fn flat(cam: &Camera, rgb: [f32; 3], depth: f32, id: u32, stretch: f32) -> WarpedFrame {
    let mut w = WarpedFrame::all_holes(cam);
    w.holes = PixelMask::empty(cam.width, cam.height);
    for i in 0..w.pixel_count() {
        w.radiance[i] = rgb;
        w.depth[i] = depth;
        w.object_id[i] = id;
        w.stretch[i] = stretch;
    }
    w
}

#[test]
fn agreeing_samples_blend_by_time_and_stretch_and_disagreeing_take_the_nearer() {
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 40.0, 4, 3).unwrap();
    let p = CompositeParams::default();
    // Same surface (depths within 1 %): blend by time weights.
    let a = flat(&cam, [1.0, 0.0, 2.0], 5.0, 1, 1.0);
    let b = flat(&cam, [0.0, 1.0, 2.0], 5.02, 1, 1.0);
    let c = composite(&a, &b, 0.25, None, &p);
    for i in 0..c.pixel_count() {
        assert!((c.radiance[i][0] - 0.75).abs() < 1e-6 && (c.radiance[i][1] - 0.25).abs() < 1e-6);
        assert!((c.radiance[i][2] - 2.0).abs() < 1e-6);
        assert!((c.weight_a[i] - 0.75).abs() < 1e-6);
    }
    // The more stretched source counts less: w = t / max(stretch, 1).
    let a3 = flat(&cam, [1.0, 0.0, 0.0], 5.0, 1, 3.0);
    let c = composite(&a3, &b, 0.5, None, &p);
    assert!((c.weight_a[0] - 0.25).abs() < 1e-6, "{}", c.weight_a[0]);
    assert!((c.radiance[0][0] - 0.25).abs() < 1e-6);
    // Disagreeing depths: the nearer surface, whatever the weights.
    let near = flat(&cam, [0.0, 0.0, 1.0], 3.0, 2, 10.0);
    for t in [0.1, 0.5, 0.9] {
        let c = composite(&a, &near, t, None, &p);
        assert!(c.radiance.iter().all(|r| *r == [0.0, 0.0, 1.0]));
        assert!(c.object_id.iter().all(|&id| id == 2));
        let c = composite(&near, &a, t, None, &p);
        assert!(c.object_id.iter().all(|&id| id == 2));
    }
    // Contact line (depths agree, ids differ): the larger weight.
    let other = flat(&cam, [0.0, 1.0, 0.0], 5.01, 3, 1.0);
    assert!(
        composite(&a, &other, 0.3, None, &p)
            .object_id
            .iter()
            .all(|&id| id == 1)
    );
    assert!(
        composite(&a, &other, 0.7, None, &p)
            .object_id
            .iter()
            .all(|&id| id == 3)
    );
    // One hole: the other sample. Both: a hole.
    let mut ah = a.clone();
    ah.holes.set(0, true);
    let mut bh = b.clone();
    bh.holes.set(0, true);
    bh.holes.set(1, true);
    let c = composite(&ah, &bh, 0.5, None, &p);
    assert!(c.holes.get(0) && !c.holes.get(1) && !c.holes.get(2));
    assert_eq!(c.radiance[1], a.radiance[1]);
    assert_eq!(c.weight_a[1], 1.0);
}

#[test]
fn validation_catches_a_thin_occluder_neither_keyframe_saw() {
    let (mut scene, k0, kn, mid) = segment();
    let a = warp_frame(&k0, &mid, &WarpParams::default());
    let b = warp_frame(&kn, &mid, &WarpParams::default());
    // A post that appears only in the in-between's item buffer.
    scene.quads.push(Quad::rect_z(
        7,
        -2.0,
        [0.55, 0.6],
        [-3.0, 3.0],
        constant([1.0; 3]),
    ));
    let item = scene.render(&mid, 1);
    let post = item.object_id.iter().filter(|&&id| id == 7).count();
    assert!(post > 0);
    let c = composite(&a, &b, 0.5, Some(&item), &CompositeParams::default());
    for i in 0..c.pixel_count() {
        if item.object_id[i] == 7 && !c.holes.get(i) {
            assert!(c.validation.get(i), "post pixel {i} not flagged");
        }
    }
    // Elsewhere validation is rare (silhouette pixels only).
    let other = c
        .validation
        .indices()
        .filter(|&i| item.object_id[i] != 7)
        .count();
    assert!(other <= 2 * 64, "{other} validation failures off the post");
    let off = composite(
        &a,
        &b,
        0.5,
        Some(&item),
        &CompositeParams {
            validate: false,
            ..CompositeParams::default()
        },
    );
    assert_eq!(off.validation.count(), 0);
}

#[test]
fn every_assembled_inbetween_is_complete_and_matches_the_ray_tracer_in_its_mask() {
    let (scene, k0, kn, _) = segment();
    let (c0, cn) = (k0.camera, kn.camera);
    let p = CompositeParams::default();
    for j in 0..=8u32 {
        let t = time_weight_b(j, 8);
        let cam = Camera {
            position: c0.position.lerp(cn.position, t),
            ..c0
        };
        let a = warp_frame(&k0, &cam, &WarpParams::default());
        let b = warp_frame(&kn, &cam, &WarpParams::default());
        let item = scene.render(&cam, 1);
        let c = composite(&a, &b, t, Some(&item), &p);
        let none = PixelMask::empty(96, 64);
        let masks = InbetweenMasks::build(&none, &none, &c.holes, &c.validation);
        assert_eq!(masks.counts.total(), 96 * 64);
        // The "ray tracer": the analytic scene traced from the masked pixels' camera.
        let traced = scene.render(&cam, 1);
        let frame = assemble_inbetween(&c, &traced, &masks.ray_trace, Some(&item)).unwrap();
        for i in 0..frame.pixel_count() {
            assert!(frame.radiance[i].iter().all(|v| v.is_finite()));
            if masks.ray_trace.get(i) {
                assert_eq!(frame.radiance[i], traced.radiance[i]);
            }
        }
        assert_eq!(frame.object_id, item.object_id);
        // Leaving a hole out of the mask is refused.
        if c.holes.count() > 0 {
            let err = assemble_inbetween(&c, &traced, &none, Some(&item)).unwrap_err();
            assert!(matches!(err, AssemblyError::UnfilledHoles { .. }), "{err}");
        }
    }
    // A NaN from the tracer is refused too.
    let a = warp_frame(&k0, &c0, &WarpParams::default());
    let c = composite(&a, &a, 0.0, None, &p);
    let mut traced = k0.clone();
    traced.radiance[5] = [f32::NAN, 0.0, 0.0];
    let mut mask = PixelMask::empty(96, 64);
    mask.set(5, true);
    assert!(matches!(
        assemble_inbetween(&c, &traced, &mask, None),
        Err(AssemblyError::NonFinite { first: 5, .. })
    ));
    let small = Frame::new(c0.with_size(4, 4));
    assert!(matches!(
        assemble_inbetween(&c, &small, &mask, None),
        Err(AssemblyError::SizeMismatch { .. })
    ));
}

#[test]
fn aqm_inputs_have_holes_filled_identically() {
    let (_, k0, kn, mid) = segment();
    let a = warp_frame(&k0, &mid, &WarpParams::default());
    let b = warp_frame(&kn, &mid, &WarpParams::default());
    let (fa, fb) = fill_holes_for_aqm(&a, &b);
    for i in 0..a.pixel_count() {
        if a.holes.get(i) || b.holes.get(i) {
            assert_eq!(fa[i], fb[i], "pixel {i}");
        } else {
            assert_eq!(fa[i], a.radiance[i]);
            assert_eq!(fb[i], b.radiance[i]);
        }
        assert!(fa[i].iter().all(|v| v.is_finite()));
    }
    // Push–pull: unknown pixels take the average of the known ones around them.
    let vals = vec![[2.0f32, 4.0, 6.0]; 9];
    let mut known = vec![true; 9];
    known[4] = false;
    let filled = push_pull(&vals, &known, 3, 3);
    assert_eq!(filled[4], [2.0, 4.0, 6.0]);
    assert_eq!(push_pull(&vals, &[false; 9], 3, 3)[0], [0.0; 3]);
}

#[test]
fn task_level_helpers_chain_the_kernels() {
    let (scene, k0, kn, mid) = segment();
    let item = scene.render(&mid, 1);
    let (wp, cp) = (WarpParams::default(), CompositeParams::default());
    let c = predict_inbetween(&k0, &kn, &mid, 12, 24, Some(&item), &wp, &cp);
    let a = warp_frame(&k0, &mid, &wp);
    let b = warp_frame(&kn, &mid, &wp);
    assert_eq!(c, composite(&a, &b, 0.5, Some(&item), &cp));
    let inputs = aqm_inputs(&k0, &kn, &mid, &wp);
    assert_eq!(inputs.holes, c.holes);
    let (fa, fb) = fill_holes_for_aqm(&a, &b);
    assert_eq!((inputs.from_start, inputs.from_end), (fa, fb));
}

#[test]
fn composite_is_bit_identical_with_one_and_two_threads() {
    let (scene, k0, kn, mid) = segment();
    let item = scene.render(&mid, 1);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let a = warp_frame(&k0, &mid, &WarpParams::default());
            let b = warp_frame(&kn, &mid, &WarpParams::default());
            composite(&a, &b, 0.37, Some(&item), &CompositeParams::default())
        })
    };
    let (x, y) = (run(1), run(2));
    let bits = |c: &glimpse_worker::warp::Composited| {
        c.radiance
            .iter()
            .flat_map(|r| r.map(f32::to_bits))
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&x), bits(&y));
    assert_eq!(x.holes, y.holes);
    assert_eq!(x.validation, y.validation);
    assert_eq!(x.material_class, vec![MaterialClass::Diffuse; 96 * 64]);
}
