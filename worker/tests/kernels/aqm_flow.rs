//! Pixel flow (docs/aqm-spec.md §4, docs/render-spec.md B2/B11.2): static camera, own camera, sideways
//! translation over a plane, pure rotation, background, the §4.3 worked example.

use glam::{DQuat, DVec3};
use glimpse_common::aqm_params::ppd_centre;
use glimpse_common::camera::Camera;
use glimpse_worker::aqm::flow::{displacement, pixel_flow};

fn cam_at(x: f64, w: u32, h: u32, fov: f64) -> Camera {
    Camera {
        position: DVec3::new(x, 0.0, 0.0),
        rotation: DQuat::IDENTITY,
        yfov_deg: fov,
        width: w,
        height: h,
    }
}

#[test]
fn static_camera_and_own_camera_give_zero_flow() {
    let c = Camera::look_at(
        DVec3::new(1.0, 2.0, 3.0),
        DVec3::ZERO,
        DVec3::Y,
        50.0,
        64,
        48,
    )
    .unwrap();
    let depth: Vec<f32> = (0..64 * 48).map(|i| 1.0 + (i % 17) as f32 * 0.3).collect();
    let v = pixel_flow(&depth, &c, Some(&c), Some(&c), None, 25.0, 30.0);
    assert!(
        v.data
            .iter()
            .all(|d| d[0].abs() < 1e-9 && d[1].abs() < 1e-9),
        "{}",
        v.max_speed()
    );
    // Only one neighbour (sequence end), also the own camera.
    let v = pixel_flow(&depth, &c, None, Some(&c), None, 25.0, 30.0);
    assert!(v.max_speed() < 1e-9);
    let v = pixel_flow(&depth, &c, None, None, None, 25.0, 30.0);
    assert_eq!(v.max_speed(), 0.0);
}

#[test]
fn sideways_translation_over_a_plane_gives_the_analytic_flow() {
    let (w, h) = (80u32, 60u32);
    let (b, d, fps, ppd) = (0.05, 4.0, 30.0, 40.0);
    let t = cam_at(0.0, w, h, 45.0);
    let prev = cam_at(-b, w, h, 45.0);
    let next = cam_at(b, w, h, 45.0);
    let depth = vec![d as f32; (w * h) as usize];
    let v = pixel_flow(&depth, &t, Some(&prev), Some(&next), None, fps, ppd);
    let shift = t.focal_px() * b / d; // px per frame, leftward when the camera moves right
    let want = -shift * fps / ppd;
    let mut checked = 0;
    for (i, vel) in v.data.iter().enumerate() {
        let x = i % w as usize;
        // Pixels whose reprojection leaves the image use one side; the speed is the same.
        if x > 2 && x < w as usize - 3 {
            assert!(
                ((vel[0] as f64) - want).abs() < 1e-5 * want.abs(),
                "{vel:?} vs {want}"
            );
            assert!(vel[1].abs() < 1e-6);
            checked += 1;
        }
    }
    assert!(checked > 4000);
    // The displacement itself is exactly f·b/d px.
    let dp = displacement(&t, &next, 40.5, 30.5, d).unwrap();
    assert!((dp[0] + shift).abs() < 1e-9 && dp[1].abs() < 1e-9);
    // Background (depth ∞) does not move under pure translation.
    let sky = vec![f32::INFINITY; (w * h) as usize];
    let v = pixel_flow(&sky, &t, Some(&prev), Some(&next), None, fps, ppd);
    assert!(v.max_speed() < 1e-9);
    // Pixels of tracked (animated) objects get 0.
    let tracked = vec![true; (w * h) as usize];
    let v = pixel_flow(
        &depth,
        &t,
        Some(&prev),
        Some(&next),
        Some(&tracked),
        fps,
        ppd,
    );
    assert_eq!(v.max_speed(), 0.0);
}

#[test]
fn pure_rotation_is_independent_of_depth() {
    let (w, h) = (64u32, 64u32);
    let t = cam_at(0.0, w, h, 60.0);
    let mut next = t;
    next.rotation = DQuat::from_rotation_y(0.01);
    let mut prev = t;
    prev.rotation = DQuat::from_rotation_y(-0.01);
    let near: Vec<f32> = vec![0.5; (w * h) as usize];
    let far: Vec<f32> = vec![f32::INFINITY; (w * h) as usize];
    let a = pixel_flow(&near, &t, Some(&prev), Some(&next), None, 25.0, 30.0);
    let b = pixel_flow(&far, &t, Some(&prev), Some(&next), None, 25.0, 30.0);
    for (x, y) in a.data.iter().zip(&b.data) {
        assert!((x[0] - y[0]).abs() < 1e-4 && (x[1] - y[1]).abs() < 1e-4);
    }
    // Rotating left (about +y) moves content to the right at the centre.
    let centre = a.data[(32 * w + 32) as usize];
    let want = t.focal_px() * 0.01f64.tan() * 25.0 / 30.0;
    assert!(
        (centre[0] as f64 - want).abs() < 1e-3 * want,
        "{centre:?} vs {want}"
    );
}

#[test]
fn worked_example_of_spec_4_3() {
    let t = cam_at(0.0, 1920, 1080, 60.0);
    let prev = cam_at(-0.1, 1920, 1080, 60.0);
    let next = cam_at(0.1, 1920, 1080, 60.0);
    let (px, py) = (1200.5, 300.5);
    let world = t.unproject(px, py, 10.0);
    assert!(
        (world - DVec3::new(2.571347, 2.560655, -10.0)).length() < 1e-5,
        "{world}"
    );
    let dm = displacement(&t, &prev, px, py, 10.0).unwrap();
    let dp = displacement(&t, &next, px, py, 10.0).unwrap();
    assert!((dm[0] - 9.35307).abs() < 1e-5 && dm[1].abs() < 1e-9);
    assert!((dp[0] + 9.35307).abs() < 1e-5 && dp[1].abs() < 1e-9);
    let ppd = ppd_centre(1920.0, 0.5313, 0.6);
    assert!((ppd - 37.8434).abs() < 1e-3);
    let mut depth = vec![f32::INFINITY; 1920 * 1080];
    depth[300 * 1920 + 1200] = 10.0;
    let v = pixel_flow(&depth, &t, Some(&prev), Some(&next), None, 30.0, ppd);
    let got = v.data[300 * 1920 + 1200];
    assert!(
        (got[0] as f64 + 7.4146).abs() < 1e-3 && got[1].abs() < 1e-6,
        "{got:?}"
    );
}
