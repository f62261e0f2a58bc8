//! Texture filtering: a finely checkered ground plane seen at grazing angles, rendered with one
//! sample per pixel, must match the true average of the texture over each pixel (a 16×16
//! supersampled render, box-filtered) instead of aliasing to whichever check a pixel's one ray
//! lands on; and a small camera move must not make the distance shimmer.

use std::sync::Arc;

use glam::{DVec3, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::Frame;
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{Material, PunctualLight, Scene, Texture, TextureRef};
use glimpse_worker::render::Renderer;
use glimpse_worker::render::scenes::{SceneBuilder, quad};

/// A 200 m square ground, an 8×8 black-and-white texel checker repeated 100 times across it
/// (4 texels per metre), under a sun.
fn ground() -> Arc<Scene> {
    let mut b = SceneBuilder::new();
    let m = b.material(Material {
        base_color: [0.9; 3],
        base_color_texture: Some(TextureRef {
            texture: 0,
            uv_transform: [[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]],
            tex_coord: 0,
            wrap: Default::default(),
        }),
        ..Material::default()
    });
    b.mesh(
        "ground",
        m,
        quad(
            Vec3::ZERO,
            Vec3::new(100.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, -100.0),
        ),
    );
    b.light(PunctualLight::Directional {
        direction: Vec3::new(0.2, -1.0, -0.3).normalize(),
        irradiance: [3.0; 3],
    });
    let mut scene = b.build();
    scene.textures.push(Texture {
        name: "checker".into(),
        width: 8,
        height: 8,
        texels: (0..64)
            .map(|i| {
                let v = ((i % 8 + i / 8) % 2) as f32;
                [v, v, v]
            })
            .collect(),
        alpha: Vec::new(),
    });
    Arc::new(scene)
}

fn camera(width: u32, height: u32, x: f64) -> Camera {
    Camera::look_at(
        DVec3::new(x, 1.6, 0.0),
        DVec3::new(x, 0.0, -40.0),
        DVec3::Y,
        40.0,
        width,
        height,
    )
    .unwrap()
}

fn luminance(p: [f32; 3]) -> f32 {
    0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2]
}

/// `frame` box-filtered by `k`×`k` blocks.
fn downsample(frame: &Frame, k: usize) -> Vec<f32> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let (ow, oh) = (w / k, h / k);
    (0..ow * oh)
        .map(|i| {
            let (x, y) = (i % ow, i / ow);
            let mut s = 0.0;
            for dy in 0..k {
                for dx in 0..k {
                    s += luminance(frame.radiance[(y * k + dy) * w + x * k + dx]);
                }
            }
            s / (k * k) as f32
        })
        .collect()
}

#[test]
fn a_minified_texture_shows_its_average_and_does_not_shimmer() {
    let scene = ground();
    let renderer = Renderer::new(scene).unwrap();
    let one = RenderSettings {
        spp: 1,
        ..RenderSettings::default()
    };
    let (w, h, k) = (64u32, 48u32, 16u32);
    let render = |cam: &Camera| renderer.render(cam, &one, 7).unwrap();
    let truth = downsample(&render(&camera(w * k, h * k, 0.0)), k as usize);
    let shown = downsample(&render(&camera(w, h, 0.0)), 1);
    // Moved by a third of a check: the far ground must look the same.
    let moved = downsample(&render(&camera(w, h, 0.083)), 1);
    // The ground below the horizon from 10 m out, where a pixel covers many texels.
    let (mut err, mut shimmer, mut n, mut mean) = (0.0f32, 0.0f32, 0, 0.0f32);
    for y in (h as usize / 2 + 1)..(h as usize * 5 / 8) {
        for x in 0..w as usize {
            let i = y * w as usize + x;
            if truth[i] <= 0.0 {
                continue;
            }
            err += (shown[i] - truth[i]).abs();
            shimmer += (shown[i] - moved[i]).abs();
            mean += truth[i];
            n += 1;
        }
    }
    assert!(n > 200, "the far ground is in view ({n} pixels)");
    let (err, shimmer, mean) = (err / n as f32, shimmer / n as f32, mean / n as f32);
    eprintln!(
        "far ground, {n} pixels: mean {mean:.4}, |1 spp − truth| {:.1} %, |moved − still| {:.1} %",
        100.0 * err / mean,
        100.0 * shimmer / mean
    );
    // Unfiltered, each pixel's one ray shows a black or a white check: errors near 100 %.
    assert!(
        err < 0.15 * mean,
        "the texture aliases: {:.1} %",
        100.0 * err / mean
    );
    assert!(
        shimmer < 0.15 * mean,
        "the distance shimmers: {:.1} %",
        100.0 * shimmer / mean
    );
}
