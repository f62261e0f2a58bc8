//! 3D warping (docs/render-spec.md B3, tests B11.1, B11.3–B11.5): identity, analytic
//! reprojection of a plane, true holes behind a column, no false holes under expansion and
//! obliquity, determinism across thread counts, degenerate inputs.

#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use glam::{DQuat, DVec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, PixelMask};
use glimpse_worker::warp::bench::wall_and_column;
use glimpse_worker::warp::synthetic::{Quad, SyntheticScene, constant};
use glimpse_worker::warp::{WarpParams, WarpedFrame, warp_frame};

fn general() -> WarpParams {
    WarpParams {
        identity_shortcut: false,
        ..WarpParams::default()
    }
}

fn linear_texture() -> glimpse_worker::warp::synthetic::Texture {
    Arc::new(|p: DVec3| [(1.0 + 0.1 * p.x) as f32, (2.0 + 0.05 * p.y) as f32, 0.5])
}

fn assert_finite(w: &WarpedFrame) {
    for i in 0..w.pixel_count() {
        assert!(
            w.radiance[i].iter().all(|c| c.is_finite()),
            "NaN radiance at {i}"
        );
        assert!(!w.depth[i].is_nan() && w.depth[i] > 0.0, "bad depth at {i}");
        assert!(w.stretch[i].is_finite() && w.flow[i].iter().all(|f| f.is_finite()));
    }
}

/// A scene with background visible around a wall, a column in front, a second object.
fn mixed_scene(w: u32, h: u32) -> (SyntheticScene, Camera) {
    let scene = SyntheticScene {
        quads: vec![
            Quad::rect_z(1, -10.0, [-3.0, 3.0], [-2.0, 2.0], linear_texture()),
            Quad::rect_z(2, -5.0, [-0.3, 0.3], [-3.0, 3.0], constant([0.9, 0.2, 0.1])),
            Quad::rect_z(3, -7.0, [1.0, 2.5], [-1.5, -0.5], constant([0.1, 0.9, 0.1])),
        ],
        background: [0.2, 0.3, 0.7],
    };
    let cam = Camera::look_at(
        DVec3::new(0.2, 0.1, 0.0),
        DVec3::new(0.0, 0.0, -10.0),
        DVec3::Y,
        45.0,
        w,
        h,
    )
    .unwrap();
    (scene, cam)
}

#[test]
fn identity_shortcut_is_a_bitwise_copy_and_general_path_reproduces_the_keyframe() {
    let (scene, cam) = mixed_scene(80, 60);
    let key = scene.render(&cam, 1);
    assert!(
        key.depth.iter().any(|d| d.is_infinite()),
        "scene must show background"
    );

    let copy = warp_frame(&key, &cam, &WarpParams::default());
    assert_eq!(copy.holes.count(), 0);
    for i in 0..key.pixel_count() {
        for c in 0..3 {
            assert_eq!(copy.radiance[i][c].to_bits(), key.radiance[i][c].to_bits());
        }
        assert_eq!(copy.depth[i].to_bits(), key.depth[i].to_bits());
    }
    assert_eq!(copy.object_id, key.object_id);
    assert_eq!(copy.material_class, key.material_class);

    let warped = warp_frame(&key, &cam, &general());
    assert_finite(&warped);
    assert_eq!(
        warped.holes.count(),
        0,
        "general identity warp opened holes"
    );
    assert_eq!(warped.object_id, key.object_id);
    for i in 0..key.pixel_count() {
        for c in 0..3 {
            let (a, b) = (warped.radiance[i][c], key.radiance[i][c]);
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1e-3),
                "pixel {i}: {a} vs {b}"
            );
        }
        let (a, b) = (warped.depth[i], key.depth[i]);
        if b.is_infinite() {
            assert_eq!(a, b);
        } else {
            assert!((a - b).abs() <= 1e-6 * b, "depth {i}: {a} vs {b}");
        }
        assert!(warped.flow[i][0].abs() < 1e-6 && warped.flow[i][1].abs() < 1e-6);
    }
}

#[test]
fn sideways_motion_before_a_plane_matches_analytic_reprojection() {
    let (w, h) = (96u32, 64u32);
    let d = 5.0;
    let scene = SyntheticScene {
        quads: vec![Quad::rect_z(
            1,
            -d,
            [-50.0, 50.0],
            [-50.0, 50.0],
            linear_texture(),
        )],
        background: [0.0; 3],
    };
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 40.0, w, h).unwrap();
    let key = scene.render(&cam, 1);
    let b = 0.12;
    let target = Camera {
        position: DVec3::new(b, 0.0, 0.0),
        ..cam
    };
    let warped = warp_frame(&key, &target, &WarpParams::default());
    assert_finite(&warped);
    let truth = scene.render(&target, 1);
    let shift = cam.focal_px() * b / d; // pixels the image moves left
    let mut checked = 0;
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            // Columns whose surface point the keyframe saw (with a pixel of margin).
            let src_x = x as f64 + 0.5 + shift;
            if src_x < 1.0 || src_x > w as f64 - 1.0 {
                continue;
            }
            assert!(!warped.holes.get(i), "hole at ({x},{y})");
            // Interior rows come from the mesh (exact for a linear texture); the edge rows of
            // the keyframe are point splats, off by up to half a pixel (0.1·½·5/f_px).
            let tol = if y == 0 || y == h - 1 {
                0.1 * 0.6 * d / cam.focal_px()
            } else {
                2e-5
            };
            for c in 0..3 {
                let (a, t) = (warped.radiance[i][c] as f64, truth.radiance[i][c] as f64);
                assert!((a - t).abs() < tol, "({x},{y}) ch {c}: {a} vs {t}");
            }
            assert!((warped.depth[i] - d as f32).abs() < 1e-4);
            assert!(
                (warped.flow[i][0] as f64 + shift).abs() < 1e-3,
                "flow {:?}",
                warped.flow[i]
            );
            assert!(warped.flow[i][1].abs() < 1e-3);
            checked += 1;
        }
    }
    assert!(checked > (w * h) as usize * 3 / 4);
    // The strip the keyframe never saw is a hole: ⌈shift⌉ columns, ±1.
    let strip = warped.holes.count() as f64 / h as f64;
    assert!(
        (strip - shift).abs() <= 1.0,
        "strip {strip} vs shift {shift}"
    );
}

/// Dilate a mask by one pixel (8-neighbourhood).
fn dilate(m: &PixelMask) -> PixelMask {
    let (w, h) = (m.width as i64, m.height as i64);
    PixelMask::from_fn(m.width, m.height, |x, y| {
        (-1..=1).any(|dy| {
            (-1..=1).any(|dx| {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                nx >= 0 && ny >= 0 && nx < w && ny < h && m.get((ny * w + nx) as usize)
            })
        })
    })
}

#[test]
fn disocclusion_behind_a_column_opens_holes_exactly_where_the_geometry_says() {
    let (w, h) = (120u32, 80u32);
    let (scene, cam) = wall_and_column(w, h);
    let key = scene.render(&cam, 1);
    let target = Camera {
        position: DVec3::new(0.25, 0.0, 0.0),
        ..cam
    };
    let warped = warp_frame(&key, &target, &WarpParams::default());
    assert_finite(&warped);
    // Expected: wall pixels of the target whose wall point the keyframe did not see (hidden
    // by the column, or outside the keyframe's view).
    let truth = scene.render(&target, 1);
    let expected = PixelMask::from_fn(w, h, |x, y| {
        let i = (y * w + x) as usize;
        if truth.object_id[i] != 1 {
            return false;
        }
        let p = target.unproject(x as f64 + 0.5, y as f64 + 0.5, truth.depth[i] as f64);
        let Some(q) = cam.project(p, 1e-6) else {
            return true;
        };
        if q.x < 0.0 || q.y < 0.0 || q.x >= w as f64 || q.y >= h as f64 {
            return true;
        }
        let hit = scene.trace(cam.position, cam.ray_through(q.x, q.y));
        hit.is_some_and(|(_, k)| scene.quads[k].id != 1)
    });
    assert!(
        expected.count() > 20,
        "test geometry must disocclude something"
    );
    let holes = &warped.holes;
    let (dh, de) = (dilate(holes), dilate(&expected));
    for i in holes.indices() {
        assert!(
            de.get(i),
            "false hole at {i} ({}, {})",
            i % w as usize,
            i / w as usize
        );
    }
    for i in expected.indices() {
        assert!(
            dh.get(i),
            "missed hole at {i} ({}, {})",
            i % w as usize,
            i / w as usize
        );
    }
    // Outside the holes the ids match what the target really sees, except within a pixel of
    // a hole or a silhouette.
    let column = PixelMask::from_fn(w, h, |x, y| truth.object_id[(y * w + x) as usize] == 2);
    let (dc, dh2) = (dilate(&column), dilate(&dh));
    for i in 0..(w * h) as usize {
        if !holes.get(i) && !dh2.get(i) && !dc.get(i) {
            assert_eq!(warped.object_id[i], truth.object_id[i], "id at {i}");
        }
    }
}

fn textured_plane_scene() -> SyntheticScene {
    let checker = Arc::new(|p: DVec3| {
        let c = ((p.x * 4.0).floor() + (p.y * 4.0).floor()).rem_euclid(2.0);
        [c as f32, 0.5, 1.0 - c as f32]
    });
    SyntheticScene {
        quads: vec![Quad::rect_z(1, -8.0, [-30.0, 30.0], [-30.0, 30.0], checker)],
        background: [0.0; 3],
    }
}

#[test]
fn zooming_in_by_two_and_four_opens_no_holes() {
    let scene = textured_plane_scene();
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 50.0, 64, 48).unwrap();
    let key = scene.render(&cam, 1);
    for zoom in [2.0, 4.0] {
        // Moving to 1/zoom of the distance magnifies the plane zoom×.
        let target = Camera {
            position: DVec3::new(0.0, 0.0, -8.0 + 8.0 / zoom),
            ..cam
        };
        let warped = warp_frame(&key, &target, &WarpParams::default());
        assert_finite(&warped);
        assert_eq!(warped.holes.count(), 0, "zoom {zoom}× opened holes");
        assert!(
            warped
                .stretch
                .iter()
                .any(|&s| s > zoom as f32 * zoom as f32 * 0.9)
        );
        let truth = scene.render(&target, 1);
        for i in 0..warped.pixel_count() {
            assert!((warped.depth[i] - truth.depth[i]).abs() < 1e-4 * truth.depth[i]);
        }
    }
}

#[test]
fn rotating_to_80_degrees_obliquity_opens_no_holes_where_the_keyframe_saw() {
    let scene = textured_plane_scene();
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 50.0, 64, 48).unwrap();
    let key = scene.render(&cam, 1);
    let centre = DVec3::new(0.0, 0.0, -8.0);
    for from_oblique in [false, true] {
        // Orbit about the plane's centre point: the view meets the plane at 80° from its normal.
        let angle = 80f64.to_radians();
        let eye = centre + 3.0 * DVec3::new(angle.sin(), 0.0, angle.cos());
        let oblique = Camera::look_at(eye, centre, DVec3::Y, 30.0, 64, 48).unwrap();
        let (src_cam, dst_cam) = if from_oblique {
            (oblique, cam)
        } else {
            (cam, oblique)
        };
        let src = if from_oblique {
            scene.render(&oblique, 1)
        } else {
            key.clone()
        };
        let warped = warp_frame(&src, &dst_cam, &WarpParams::default());
        assert_finite(&warped);
        let truth = scene.render(&dst_cam, 1);
        let mut seen = 0;
        for y in 0..48u32 {
            for x in 0..64u32 {
                let i = (y * 64 + x) as usize;
                if truth.object_id[i] != 1 {
                    continue;
                }
                let p = dst_cam.unproject(x as f64 + 0.5, y as f64 + 0.5, truth.depth[i] as f64);
                let Some(q) = src_cam.project(p, 1e-6) else {
                    continue;
                };
                let m = 1.5;
                if q.x < m || q.y < m || q.x > 64.0 - m || q.y > 48.0 - m {
                    continue;
                }
                // Up to 80° between the keyframe's ray and the plane normal (beyond it the
                // keyframe undersamples the plane and the mesh rightly disconnects).
                let ray = (p - src_cam.position).normalize();
                if ray.z.abs() < 80f64.to_radians().cos() - 1e-9 {
                    continue;
                }
                seen += 1;
                assert!(
                    !warped.holes.get(i),
                    "false hole at ({x},{y}), oblique source {from_oblique}"
                );
                assert!(
                    (warped.depth[i] - truth.depth[i]).abs() < 1e-3 * truth.depth[i],
                    "({x},{y}) oblique source {from_oblique}: depth {} vs {} stretch {}",
                    warped.depth[i],
                    truth.depth[i],
                    warped.stretch[i]
                );
            }
        }
        assert!(
            seen > if from_oblique { 50 } else { 200 },
            "only {seen} pixels checked"
        );
    }
}

fn bits(w: &WarpedFrame) -> Vec<u32> {
    let mut v = Vec::new();
    for i in 0..w.pixel_count() {
        v.extend(w.radiance[i].iter().map(|c| c.to_bits()));
        v.push(w.depth[i].to_bits());
        v.push(w.object_id[i]);
        v.push(w.material_class[i] as u32);
        v.push(w.stretch[i].to_bits());
        v.extend(w.flow[i].iter().map(|c| c.to_bits()));
        v.push(w.holes.get(i) as u32);
    }
    v
}

#[test]
fn warp_is_bit_identical_with_one_and_two_threads() {
    let (scene, cam) = mixed_scene(97, 61);
    let key = scene.render(&cam, 1);
    let target = Camera {
        position: cam.position + DVec3::new(0.3, -0.1, -0.5),
        rotation: cam.rotation * DQuat::from_rotation_y(0.05),
        ..cam
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| warp_frame(&key, &target, &WarpParams::default()))
    };
    let (a, b, c) = (run(1), run(2), run(4));
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(bits(&a), bits(&c));
    assert!(a.holes.count() > 0 && a.holes.count() < a.pixel_count() / 2);
}

#[test]
fn degenerate_inputs_do_not_panic_or_produce_nan() {
    let (scene, cam) = mixed_scene(40, 30);
    let key = scene.render(&cam, 1);
    // 1×1 frames, both ways.
    let tiny_cam = cam.with_size(1, 1);
    let tiny = scene.render(&tiny_cam, 1);
    let moved = Camera {
        position: cam.position + DVec3::X * 0.1,
        ..tiny_cam
    };
    let w = warp_frame(&tiny, &moved, &general());
    assert_finite(&w);
    assert_eq!(w.pixel_count(), 1);
    assert_finite(&warp_frame(&key, &moved, &general()));
    assert_finite(&warp_frame(&tiny, &cam, &general()));
    // All background.
    let empty = SyntheticScene {
        quads: vec![],
        background: [0.5; 3],
    };
    let sky = empty.render(&cam, 1);
    let rotated = Camera {
        rotation: cam.rotation * DQuat::from_rotation_y(0.1),
        ..cam
    };
    let w = warp_frame(&sky, &rotated, &general());
    assert_finite(&w);
    // Rotation of the sky: only the strip that enters the view is a hole.
    assert!(
        w.holes.count() < w.pixel_count() / 4,
        "{} holes",
        w.holes.count()
    );
    // Teleport far away and backwards; a camera behind the geometry looking away.
    for target in [
        Camera {
            position: DVec3::new(1e6, -3e5, 2e7),
            ..cam
        },
        Camera::look_at(
            DVec3::new(0.0, 0.0, -20.0),
            DVec3::new(0.0, 0.0, -40.0),
            DVec3::Y,
            45.0,
            40,
            30,
        )
        .unwrap(),
        Camera::look_at(
            DVec3::new(0.0, 0.0, -9.99),
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::Y,
            45.0,
            40,
            30,
        )
        .unwrap(),
        Camera::look_at(
            DVec3::new(0.0, 0.0, -4.9),
            DVec3::new(0.5, 0.1, -4.9),
            DVec3::Y,
            170.0,
            40,
            30,
        )
        .unwrap(),
    ] {
        assert_finite(&warp_frame(&key, &target, &general()));
    }
    // Buffers that do not match the camera: all holes, no panic.
    let mut broken: Frame = key.clone();
    broken.depth.pop();
    let w = warp_frame(&broken, &cam, &general());
    assert_eq!(w.holes.count(), w.pixel_count());
    // Garbage depths.
    let mut garbage = key.clone();
    garbage.depth[0] = f32::NAN;
    garbage.depth[1] = -1.0;
    garbage.depth[2] = 0.0;
    garbage.radiance[3] = [1e30, 0.0, 0.0];
    assert_finite(&warp_frame(&garbage, &moved.with_size(40, 30), &general()));
}

#[test]
fn the_mesh_alone_is_watertight_under_rotation_and_translation() {
    // Without point splats, any crack between triangles would show as a hole inside the plane.
    let scene = textured_plane_scene();
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 50.0, 80, 60).unwrap();
    let key = scene.render(&cam, 1);
    let mesh_only = WarpParams {
        point_splats: false,
        ..WarpParams::default()
    };
    for (roll, shift, push) in [(0.3f64, 0.2, 0.0), (-0.05, -0.4, 1.5), (1.1, 0.0, -2.0)] {
        let target = Camera {
            position: DVec3::new(shift, 0.1, -push),
            rotation: cam.rotation * DQuat::from_rotation_z(roll) * DQuat::from_rotation_y(0.04),
            ..cam
        };
        let warped = warp_frame(&key, &target, &mesh_only);
        assert_finite(&warped);
        let truth = scene.render(&target, 1);
        let mut inside = 0;
        for y in 0..60u32 {
            for x in 0..80u32 {
                let i = (y * 80 + x) as usize;
                let p = target.unproject(x as f64 + 0.5, y as f64 + 0.5, truth.depth[i] as f64);
                let q = cam.project(p, 1e-6).unwrap();
                // Strictly inside the keyframe's mesh (its outer samples are pixel centres).
                if q.x < 0.6 || q.y < 0.6 || q.x > 79.4 || q.y > 59.4 {
                    continue;
                }
                inside += 1;
                assert!(!warped.holes.get(i), "crack at ({x},{y}), roll {roll}");
                assert!(warped.stretch[i] > 0.0);
            }
        }
        assert!(inside > 2000, "{inside}");
    }
}
