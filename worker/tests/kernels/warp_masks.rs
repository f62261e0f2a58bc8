//! The masks of an in-between (docs/render-spec.md B5, tests B11.7, B11.8, B11.11) and the split rule
//! (B6, B11.9 first half).

#![allow(clippy::needless_range_loop)]

use glam::{DQuat, DVec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, MaterialClass, PixelMask};
use glimpse_worker::aqm::flow::pixel_flow;
use glimpse_worker::warp::masks::{
    InbetweenMasks, MaskParams, SpecularReason, SplitDenominator, global_measure,
    has_specular_pixels, jnd_of_probability, probability_of_jnd, select_specular_objects,
    should_split, slow_mask, slow_mask_from_velocity,
};

#[test]
fn uniform_rotation_below_the_threshold_masks_everything_and_above_nothing() {
    let (w, h) = (64u32, 48u32);
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 20.0, w, h).unwrap();
    let fps: f64 = 25.0;
    // The display shows the camera's image at its own angular scale.
    let ppd = cam.focal_px() * std::f64::consts::PI / 180.0;
    let depth: Vec<f32> = (0..w * h).map(|i| 2.0 + (i % 7) as f32).collect();
    for (deg_s, expect_all) in [(0.4, true), (0.6, false)] {
        let step = (deg_s / fps).to_radians();
        let turn = |a: f64| Camera {
            rotation: cam.rotation * DQuat::from_rotation_y(a),
            ..cam
        };
        let v = pixel_flow(
            &depth,
            &cam,
            Some(&turn(-step)),
            Some(&turn(step)),
            None,
            fps,
            ppd,
        );
        // Rotation: independent of depth, ≈ the angular rate at the image centre.
        let c = (h / 2 * w + w / 2) as usize;
        let centre = v.data[c][0].hypot(v.data[c][1]) as f64;
        assert!((centre - deg_s).abs() < 0.01 * deg_s, "{centre}");
        let m = slow_mask_from_velocity(&v, w, h, MaskParams::default().slow_flow_deg_s);
        let expected = if expect_all { (w * h) as usize } else { 0 };
        assert_eq!(m.count(), expected, "{deg_s} deg/s");
    }
    // A static camera is all slow (every pixel ray traced, unless the identity shortcut).
    let still = pixel_flow(&depth, &cam, Some(&cam), Some(&cam), None, fps, ppd);
    assert_eq!(
        slow_mask_from_velocity(&still, w, h, 0.5).count(),
        (w * h) as usize
    );
    // Non-finite speeds count as slow (ray tracing is the safe side).
    assert_eq!(slow_mask(&[f32::NAN, 1.0], 2, 1, 0.5).count(), 1);
}

/// A 10×10 item buffer: object 5 (glossy) on the left half, object 6 (diffuse) on the right.
fn item_buffer() -> Frame {
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 40.0, 10, 10).unwrap();
    let mut f = Frame::new(cam);
    for y in 0..10 {
        for x in 0..10 {
            let i = y * 10 + x;
            f.depth[i] = 3.0;
            if x < 5 {
                f.object_id[i] = 5;
                f.material_class[i] = MaterialClass::Glossy;
            } else {
                f.object_id[i] = 6;
            }
        }
    }
    f
}

#[test]
fn jnd_scale_is_one_minus_a_quarter_to_the_n() {
    assert_eq!(probability_of_jnd(1.0), 0.75);
    assert_eq!(probability_of_jnd(2.0), 0.9375);
    assert!((jnd_of_probability(0.9375) - 2.0).abs() < 1e-12);
    assert!(jnd_of_probability(1.0).is_finite() && jnd_of_probability(f64::NAN) == 0.0);
}

#[test]
fn specular_rule_selects_by_group_over_2_jnd_or_share_over_1_jnd() {
    let item = item_buffer();
    let none = PixelMask::empty(10, 10);
    let params = MaskParams::default();
    let object5: Vec<usize> = (0..100).filter(|i| i % 10 < 5).collect();

    // (i) One pixel over 2 JND.
    let mut pmap = vec![0.1f32; 100];
    pmap[object5[17]] = 0.95;
    let sel = select_specular_objects(&pmap, &item, &none, &params);
    assert_eq!(
        sel.decisions.len(),
        1,
        "only the glossy object is a candidate"
    );
    assert_eq!(sel.decisions[0].reason, Some(SpecularReason::GroupOverJnd));
    assert!(sel.decisions[0].max_jnd > 2.0);

    // (ii) 30 % of its pixels in (1 JND, 2 JND]: selected; 20 %: not.
    for (share, selected) in [(15usize, true), (10, false)] {
        let mut pmap = vec![0.1f32; 100];
        for &i in object5.iter().take(share) {
            pmap[i] = 0.9;
        }
        let sel = select_specular_objects(&pmap, &item, &none, &params);
        let d = &sel.decisions[0];
        assert_eq!(d.reason.is_some(), selected, "share {share}/50");
        if selected {
            assert_eq!(d.reason, Some(SpecularReason::FractionOver1Jnd));
        }
        assert!((d.fraction_over_1jnd - share as f64 / 50.0).abs() < 1e-12);
    }

    // A diffuse object never, however visible its differences.
    let mut pmap = vec![0.1f32; 100];
    for i in 0..100 {
        if i % 10 >= 5 {
            pmap[i] = 0.999;
        }
    }
    let sel = select_specular_objects(&pmap, &item, &none, &params);
    assert!(!sel.is_selected(6) && !sel.is_selected(5));

    // Pixels already taken by mask (a) do not count.
    let mut pmap = vec![0.1f32; 100];
    pmap[object5[3]] = 0.99;
    let mut slow = PixelMask::empty(10, 10);
    slow.set(object5[3], true);
    assert!(!select_specular_objects(&pmap, &item, &slow, &params).is_selected(5));

    // With a minimum group of 4: scattered pixels do not trigger (i), a connected 2×2 does.
    let grouped = MaskParams {
        specular_min_group_px: 4,
        ..MaskParams::default()
    };
    let mut pmap = vec![0.1f32; 100];
    for &(x, y) in &[
        (0, 0),
        (2, 0),
        (4, 0),
        (0, 2),
        (2, 2),
        (4, 4),
        (0, 9),
        (3, 7),
    ] {
        pmap[y * 10 + x] = 0.99;
    }
    assert!(!select_specular_objects(&pmap, &item, &none, &grouped).is_selected(5));
    for &(x, y) in &[(1, 5), (2, 5), (1, 6), (2, 6)] {
        pmap[y * 10 + x] = 0.99;
    }
    let sel = select_specular_objects(&pmap, &item, &none, &grouped);
    assert_eq!(sel.decisions[0].reason, Some(SpecularReason::GroupOverJnd));
    // Diagonal neighbours connect (8-connectivity).
    let mut pmap = vec![0.1f32; 100];
    for &(x, y) in &[(0, 0), (1, 1), (2, 2), (3, 3)] {
        pmap[y * 10 + x] = 0.99;
    }
    assert!(select_specular_objects(&pmap, &item, &none, &grouped).is_selected(5));
}

#[test]
fn the_segment_decision_applies_to_the_objects_pixels_in_every_inbetween() {
    let item = item_buffer();
    let mut pmap = vec![0.0f32; 100];
    pmap[0] = 0.99;
    let sel = select_specular_objects(
        &pmap,
        &item,
        &PixelMask::empty(10, 10),
        &MaskParams::default(),
    );
    // Another in-between: the object has moved right by two columns.
    let mut later = item.clone();
    for y in 0..10 {
        for x in 0..10 {
            let i = y * 10 + x;
            later.object_id[i] = if (2..7).contains(&x) { 5 } else { 6 };
        }
    }
    let m = sel.mask(&later);
    assert_eq!(m.count(), 50);
    assert!((0..100).all(|i| m.get(i) == (later.object_id[i] == 5)));
    // A frame without specular materials skips the test entirely.
    let mut diffuse = item.clone();
    diffuse.material_class.fill(MaterialClass::Diffuse);
    assert!(!has_specular_pixels(&diffuse) && has_specular_pixels(&item));
    assert!(
        select_specular_objects(
            &pmap,
            &diffuse,
            &PixelMask::empty(10, 10),
            &MaskParams::default()
        )
        .decisions
        .is_empty()
    );
}

#[test]
fn every_pixel_gets_exactly_one_reason_in_priority_order() {
    let (w, h) = (16u32, 8u32);
    let slow = PixelMask::from_fn(w, h, |x, _| x < 4);
    let specular = PixelMask::from_fn(w, h, |x, _| (2..8).contains(&x));
    let holes = PixelMask::from_fn(w, h, |x, y| (6..10).contains(&x) || y == 0);
    let validation = PixelMask::from_fn(w, h, |x, _| (9..12).contains(&x));
    let m = InbetweenMasks::build(&slow, &specular, &holes, &validation);
    let c = m.counts;
    assert_eq!(c.total(), (w * h) as u64);
    assert_eq!(c.slow, 4 * 8);
    assert_eq!(c.specular, 4 * 8);
    assert_eq!(c.holes, 2 * 8 + 6); // columns 8–9, and row 0 of columns 10–15
    assert_eq!(c.validation, 2 * 7); // columns 10–11 below row 0
    assert_eq!(c.ibr, 4 * 7);
    assert_eq!(m.ray_trace.count() as u64, c.ray_traced());
    assert_eq!(c.keyframe, 0);
    let pct = c.percentages();
    assert!((pct.iter().sum::<f64>() - 100.0).abs() < 1e-9);
    assert_eq!(pct[3], 100.0 * (22 + 14) as f64 / 128.0);
    // A keyframe is 100 % "keyframe".
    let key = glimpse_worker::warp::ReasonCounts::keyframe(128);
    assert_eq!(key.percentages(), [100.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(key.ray_traced(), 128);
    for i in 0..(w * h) as usize {
        let n = [&m.slow, &m.specular, &m.holes, &m.validation]
            .iter()
            .filter(|mm| mm.get(i))
            .count();
        assert!(n <= 1, "pixel {i} has {n} reasons");
        assert_eq!(n == 1, m.ray_trace.get(i));
    }
}

#[test]
fn split_rule_counts_unmasked_pixels_over_1_jnd() {
    let n = 1000;
    let params = MaskParams::default();
    let none = PixelMask::empty(100, 10);
    for (over, split) in [(110, true), (90, false), (100, false)] {
        let mut pmap = vec![0.5f32; n];
        pmap[..over].fill(0.8);
        let d = global_measure(&pmap, &none, SplitDenominator::AllPixels);
        assert!((d - over as f64 / 10.0).abs() < 1e-9);
        assert_eq!(should_split(d, &params), split, "{over} of {n}");
    }
    // Masked pixels never count; P exactly 0.75 is not over 1 JND.
    let mut pmap = vec![0.75f32; n];
    pmap[..300].fill(0.99);
    let masked = PixelMask::from_fn(100, 10, |x, y| y * 100 + x < 300);
    assert_eq!(
        global_measure(&pmap, &masked, SplitDenominator::AllPixels),
        0.0
    );
    let mut pmap = vec![0.0f32; n];
    pmap[..100].fill(0.9);
    pmap[500..550].fill(0.9);
    let masked = PixelMask::from_fn(100, 10, |_, y| y >= 5);
    assert!((global_measure(&pmap, &masked, SplitDenominator::AllPixels) - 10.0).abs() < 1e-9);
    assert!((global_measure(&pmap, &masked, SplitDenominator::Unmasked) - 20.0).abs() < 1e-9);
    assert_eq!(
        global_measure(&pmap, &PixelMask::full(100, 10), SplitDenominator::Unmasked),
        0.0
    );
}
