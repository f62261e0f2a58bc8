//! Motion-compensated spatiotemporal antialiasing (docs/render-spec.md B8, test B11.10).

#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, MaterialClass};
use glimpse_worker::warp::synthetic::{Quad, SyntheticScene, Texture, constant};
use glimpse_worker::warp::{AntialiasParams, motion_compensated_filter};

const W: u32 = 48;
const H: u32 = 32;

fn camera_at(x: f64) -> Camera {
    Camera::look_at(
        DVec3::new(x, 0.0, 0.0),
        DVec3::new(x, 0.0, -5.0),
        DVec3::Y,
        40.0,
        W,
        H,
    )
    .unwrap()
}

/// Cameras moving sideways by `px_per_frame` pixels (at depth 5) per frame.
fn path(frames: usize, px_per_frame: f64) -> Vec<Camera> {
    let f = camera_at(0.0).focal_px();
    (0..frames)
        .map(|k| camera_at(k as f64 * px_per_frame * 5.0 / f))
        .collect()
}

fn wall(texture: Texture) -> Quad {
    Quad::rect_z(1, -5.0, [-20.0, 20.0], [-20.0, 20.0], texture)
}

fn render_all(scene: &SyntheticScene, cams: &[Camera], spp_side: u32) -> Vec<Frame> {
    cams.iter().map(|c| scene.render(c, spp_side)).collect()
}

fn refs(frames: &[Frame]) -> Vec<&Frame> {
    frames.iter().collect()
}

fn mean_abs_error(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x[0] - y[0]).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn static_camera_returns_the_input_and_a_constant_scene_stays_constant() {
    let scene = SyntheticScene {
        quads: vec![wall(Arc::new(|p: DVec3| {
            [(p.x * 7.0).sin().abs() as f32, 0.0, 0.0]
        }))],
        background: [0.0; 3],
    };
    let still = render_all(&scene, &path(5, 0.0), 1);
    let out = motion_compensated_filter(&refs(&still), 2, &AntialiasParams::default());
    assert_eq!(out, still[2].radiance);

    let flat = SyntheticScene {
        quads: vec![wall(constant([0.3, 0.6, 0.9]))],
        background: [0.3, 0.6, 0.9],
    };
    let moving = render_all(&flat, &path(5, 0.7), 1);
    let out = motion_compensated_filter(&refs(&moving), 2, &AntialiasParams::default());
    for c in &out {
        for (k, want) in [0.3f32, 0.6, 0.9].into_iter().enumerate() {
            assert!((c[k] - want).abs() <= 1e-6 * want, "{c:?}");
        }
    }
    // Switched off: the input.
    let off = AntialiasParams {
        enabled: false,
        ..AntialiasParams::default()
    };
    assert_eq!(
        motion_compensated_filter(&refs(&moving), 2, &off),
        moving[2].radiance
    );
    // Out of range: nothing, no panic.
    assert!(motion_compensated_filter(&refs(&moving), 9, &off).is_empty());
}

#[test]
fn a_moving_slanted_edge_at_1_spp_gets_closer_to_64_spp() {
    // Slanted step edge fixed in the world; the camera slides 0.37 px per frame.
    let edge: Texture = Arc::new(|p: DVec3| {
        let v = if p.x + 0.3 * p.y > 0.0123 { 1.0 } else { 0.0 };
        [v, v, v]
    });
    let scene = SyntheticScene {
        quads: vec![wall(edge)],
        background: [0.0; 3],
    };
    let cams = path(5, 0.37);
    let aliased = render_all(&scene, &cams, 1);
    let reference = scene.render(&cams[2], 8);
    let out = motion_compensated_filter(&refs(&aliased), 2, &AntialiasParams::default());
    let before = mean_abs_error(&aliased[2].radiance, &reference.radiance);
    let after = mean_abs_error(&out, &reference.radiance);
    assert!(before > 0.0);
    assert!(after < 0.8 * before, "error {before} → {after}");
}

#[test]
fn per_frame_noise_on_a_textured_wall_is_reduced() {
    let texture: Texture =
        Arc::new(|p: DVec3| [(0.5 + 0.2 * (p.x * 1.3).sin() * (p.y * 0.7).cos()) as f32; 3]);
    let scene = SyntheticScene {
        quads: vec![wall(texture)],
        background: [0.0; 3],
    };
    let cams = path(5, 0.61);
    let clean = render_all(&scene, &cams, 1);
    // Independent noise per frame and pixel (a deterministic hash), ±0.1.
    let noisy: Vec<Frame> = clean
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let mut f = f.clone();
            for (i, c) in f.radiance.iter_mut().enumerate() {
                let h = (i as u64 * 2_654_435_761 + k as u64 * 40_503)
                    .wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let n = ((h >> 40) as f64 / (1u64 << 24) as f64 - 0.5) * 0.2;
                *c = [(c[0] as f64 + n) as f32; 3];
            }
            f
        })
        .collect();
    let out = motion_compensated_filter(&refs(&noisy), 2, &AntialiasParams::default());
    let before = mean_abs_error(&noisy[2].radiance, &clean[2].radiance);
    let after = mean_abs_error(&out, &clean[2].radiance);
    assert!(after < 0.75 * before, "noise {before} → {after}");
}

/// A bright wall with a dark column in front; the camera moves so the column sweeps across.
fn occlusion_frames(column_id: u32) -> Vec<Frame> {
    let scene = SyntheticScene {
        quads: vec![
            wall(constant([1.0; 3])),
            Quad::rect_z(
                column_id,
                -2.0,
                [-0.1, 0.1],
                [-3.0, 3.0],
                constant([0.0; 3]),
            ),
        ],
        background: [1.0; 3],
    };
    render_all(&scene, &path(5, 1.3), 1)
}

#[test]
fn a_foreground_object_passing_in_front_gives_no_weight_across_the_edge() {
    for column_id in [2, 1] {
        // id 2: rejected by the id test; id 1 (same object id as the wall): by the depth test.
        let frames = occlusion_frames(column_id);
        let k = &frames[2];
        assert!(
            k.depth.iter().any(|&d| d < 3.0),
            "the column must be in view"
        );
        let out = motion_compensated_filter(&refs(&frames), 2, &AntialiasParams::default());
        for i in 0..out.len() {
            let want = if k.depth[i] < 3.0 { 0.0 } else { 1.0 };
            assert!(
                (out[i][0] - want).abs() < 1e-6,
                "pixel {i} (column id {column_id}): {} vs {want}",
                out[i][0]
            );
        }
    }
}

#[test]
fn specular_pixels_are_left_alone_and_results_do_not_depend_on_threads() {
    let texture: Texture = Arc::new(|p: DVec3| [((p.x * 9.0).sin() * 0.5 + 0.5) as f32, 0.2, 0.1]);
    let mut mirror = Quad::rect_z(3, -4.0, [-0.5, 0.5], [-0.5, 0.5], constant([0.9; 3]));
    mirror.material = MaterialClass::Mirror;
    let scene = SyntheticScene {
        quads: vec![wall(texture), mirror],
        background: [0.0; 3],
    };
    let frames = render_all(&scene, &path(5, 0.8), 1);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| motion_compensated_filter(&refs(&frames), 2, &AntialiasParams::default()))
    };
    let (a, b) = (run(1), run(2));
    let bits = |v: &[[f32; 3]]| {
        v.iter()
            .flat_map(|c| c.map(f32::to_bits))
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&a), bits(&b));
    let k = &frames[2];
    let mut changed = 0;
    for i in 0..a.len() {
        if k.material_class[i] == MaterialClass::Mirror {
            assert_eq!(a[i], k.radiance[i]);
        } else if a[i] != k.radiance[i] {
            changed += 1;
        }
    }
    assert!(
        changed > a.len() / 4,
        "the filter must act on the textured wall"
    );
    // Sequence ends: the window is clipped, never a panic.
    let first = motion_compensated_filter(&refs(&frames), 0, &AntialiasParams::default());
    assert!(first.iter().all(|c| c.iter().all(|v| v.is_finite())));
    let one = motion_compensated_filter(&refs(&frames[..1]), 0, &AntialiasParams::default());
    assert_eq!(one, frames[0].radiance);
}
