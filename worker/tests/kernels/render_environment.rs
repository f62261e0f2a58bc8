//! Image environments (equirectangular `.hdr`/`.exr` maps and the built-in sky): what rays
//! that miss see, where, and the light they give, against closed forms and quadrature.

use std::sync::Arc;

use glam::{DVec3, Vec2, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::environment::{EnvironmentImage, direction_of, sky};
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{Material, Scene};
use glimpse_worker::render::Renderer;
use glimpse_worker::render::environment::{EnvironmentLight, EnvironmentMap};
use glimpse_worker::render::scenes::{SceneBuilder, quad, sphere};

fn image(w: u32, h: u32, f: impl Fn(u32, u32) -> [f32; 3]) -> EnvironmentImage {
    let texels = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| f(x, y))
        .collect();
    EnvironmentImage {
        width: w,
        height: h,
        texels,
    }
}

fn lit(mut scene: Scene, env: EnvironmentImage) -> Renderer {
    scene.environment = Some(env);
    scene.digest = scene.compute_digest();
    Renderer::new(Arc::new(scene)).unwrap()
}

fn settings(spp: u32, light_samples: u32, rotation_deg: f32) -> RenderSettings {
    RenderSettings {
        spp,
        light_samples,
        max_specular_depth: 8,
        environment: Some(Environment::Image("test.exr".into())),
        environment_rotation_deg: rotation_deg,
        ..RenderSettings::default()
    }
}

fn diffuse(rgb: [f32; 3]) -> Material {
    Material {
        base_color: rgb,
        roughness: 1.0,
        ..Material::default()
    }
}

fn camera(from: [f64; 3], at: [f64; 3], fov: f64, w: u32, h: u32) -> Camera {
    Camera::look_at(DVec3::from(from), DVec3::from(at), DVec3::Y, fov, w, h).unwrap()
}

/// A sun patch in a dim sky.
fn sunny(w: u32, h: u32) -> EnvironmentImage {
    let (sx, sy) = (w * 5 / 16, h / 4);
    image(w, h, |x, y| {
        if (sx..sx + 3).contains(&x) && (sy..sy + 2).contains(&y) {
            [900.0, 800.0, 700.0]
        } else if y < h / 2 {
            [0.3, 0.45, 0.9]
        } else {
            [0.2, 0.18, 0.15]
        }
    })
}

/// ∫ L(ω) max(n·ω, 0) dω by a fine midpoint rule over the sphere, for the renderer's own
/// (bilinear) reading of the image.
fn irradiance(light: &EnvironmentLight<'_>, n: Vec3) -> Vec3 {
    let (qw, qh) = (2048u32, 1024u32);
    let mut e = [0.0f64; 3];
    for y in 0..qh {
        for x in 0..qw {
            let uv = Vec2::new((x as f32 + 0.5) / qw as f32, (y as f32 + 0.5) / qh as f32);
            let d = direction_of(uv);
            let cos = d.dot(n) as f64;
            if cos <= 0.0 {
                continue;
            }
            let solid = std::f64::consts::TAU / qw as f64 * std::f64::consts::PI / qh as f64
                * (1.0 - (d.y * d.y) as f64).sqrt();
            let l = light.radiance(d);
            for c in 0..3 {
                e[c] += l[c] as f64 * cos * solid;
            }
        }
    }
    Vec3::new(e[0] as f32, e[1] as f32, e[2] as f32)
}

/// A constant image is the uniform furnace again: a diffuse ball shows albedo × radiance, the
/// rays that miss see the radiance exactly.
#[test]
fn a_diffuse_ball_in_a_constant_image_shows_albedo_times_radiance() {
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse([0.5, 0.25, 0.8]));
    let mut ball = sphere(Vec3::ZERO, 1.0, 64, 32);
    ball.normals = None;
    b.mesh("ball", m, ball);
    let env = [2.0, 1.0, 0.5];
    let renderer = lit(b.build(), image(32, 16, |_, _| env));
    let f = renderer
        .render(
            &camera([0.0, 0.0, 4.0], [0.0; 3], 60.0, 24, 24),
            &settings(64, 4, 0.0),
            3,
        )
        .unwrap();
    let (mut sum, mut n) = ([0.0f64; 3], 0);
    for (i, px) in f.radiance.iter().enumerate() {
        let (x, y) = ((i % 24) as i64 - 12, (i / 24) as i64 - 12);
        if f.object_id[i] == 0 && (x * x + y * y) > 7 * 7 {
            assert_eq!(*px, env, "pixel {i}: a ray that misses sees the image");
        } else if (x * x + y * y) < 4 * 4 {
            for c in 0..3 {
                sum[c] += px[c] as f64;
            }
            n += 1;
        }
    }
    let want = [0.5 * env[0], 0.25 * env[1], 0.8 * env[2]];
    for c in 0..3 {
        let mean = sum[c] / n as f64;
        assert!(
            (mean / want[c] as f64 - 1.0).abs() < 0.01,
            "channel {c}: {mean} vs {}",
            want[c]
        );
    }
}

/// An upward plane under a sun and sky: its radiance is ρ/π · E, with E integrated over the
/// image. Found by the luminance distribution, the sun converges at a few samples; turning the
/// environment does not change the irradiance of a horizontal plane.
#[test]
fn a_plane_under_a_sun_map_receives_the_irradiance_the_image_holds() {
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse([0.8, 0.8, 0.8]));
    b.mesh(
        "ground",
        m,
        quad(Vec3::ZERO, Vec3::X * 0.5, Vec3::NEG_Z * 0.5),
    );
    let img = sunny(256, 128);
    let renderer = lit(b.build(), img.clone());
    let map = EnvironmentMap::new(&img);
    let e = irradiance(&EnvironmentLight::map(&map, 0.0, 1.0), Vec3::Y);
    let cam = camera([0.0, 3.0, 0.001], [0.0; 3], 8.0, 16, 16);
    for rotation in [0.0, 137.0] {
        let f = renderer
            .render(&cam, &settings(16, 4, rotation), 11)
            .unwrap();
        assert!(
            f.object_id.iter().all(|&id| id != 0),
            "the plane fills the view"
        );
        for c in 0..3 {
            let mean = f.radiance.iter().map(|p| p[c] as f64).sum::<f64>() / f.pixel_count() as f64;
            let want = 0.8 / std::f64::consts::PI * e[c] as f64;
            assert!(
                (mean / want - 1.0).abs() < 0.02,
                "rotation {rotation}, channel {c}: {mean} vs {want}"
            );
        }
    }
}

/// A camera looking along +X sees the image's centre; turned 90° counter-clockwise (seen
/// from above), the environment brings what was at +Z there. A walkthrough's restored
/// background equals the render's bit for bit.
#[test]
fn the_image_is_seen_where_its_mapping_puts_it_and_restored_exactly() {
    // Four coloured bands across the image, in Blender's layout (docs/render-spec.md).
    let img = image(64, 32, |x, _| match x / 16 {
        0 => [1.0, 0.0, 0.0],
        1 => [0.0, 1.0, 0.0],
        2 => [0.0, 0.0, 1.0],
        _ => [1.0, 1.0, 0.0],
    });
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse([0.5; 3]));
    // Something to trace, behind the camera.
    b.mesh(
        "behind",
        m,
        quad(Vec3::new(-5.0, 0.0, 0.0), Vec3::Y, Vec3::Z),
    );
    let renderer = lit(b.build(), img);
    // Looking along +X at the horizon: u = 0.5 + a little (the bands' third, blue, starts at
    // the centre); +Z is u = 0.75 (yellow), −Z u = 0.25 (green).
    let cam = camera([0.0; 3], [1.0, 0.0, 0.05], 10.0, 8, 8);
    let centre = |rotation: f32| {
        let f = renderer.render(&cam, &settings(1, 1, rotation), 1).unwrap();
        f.radiance[4 * 8 + 4]
    };
    assert_eq!(centre(0.0), [0.0, 0.0, 1.0], "+X sees the image's centre");
    assert_eq!(
        centre(90.0),
        [1.0, 1.0, 0.0],
        "a quarter turn brings +Z to +X"
    );
    assert_eq!(centre(-90.0), [0.0, 1.0, 0.0], "and −Z the other way");

    let s = settings(4, 1, 33.0);
    let wide = camera([0.0; 3], [1.0, 0.3, 0.2], 70.0, 32, 24);
    let f = renderer.render(&wide, &s, 7).unwrap();
    let mut restored = vec![[0.0f32; 3]; f.pixel_count()];
    let n = renderer
        .restore_background(&wide, &s, 7, &mut restored, None)
        .unwrap();
    assert_eq!(n as usize, f.pixel_count(), "nothing in view");
    for (a, b) in restored.iter().zip(&f.radiance) {
        assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits));
    }
}

/// Environment samples and glossy rays share the sun and sky by MIS: a glossy metal ball's
/// mean must not depend on how many environment samples are taken (the sun's highlight makes
/// one sample noisy: over seeds the 1-sample mean scatters by about 0.4 % at this size), and
/// under a constant image it must equal the ball under the same uniform environment, whose
/// weights `render_analytic.rs` checks (a count that is wrong for every `m` alike shows there).
#[test]
fn glossy_light_from_a_sky_is_the_same_with_any_number_of_environment_samples() {
    let mut b = SceneBuilder::new();
    let m = b.material(Material {
        base_color: [0.9, 0.9, 0.9],
        metallic: 1.0,
        roughness: 0.42,
        ..Material::default()
    });
    b.mesh("ball", m, sphere(Vec3::ZERO, 1.0, 64, 32));
    let scene = b.build();
    let ball_mean = |f: &glimpse_common::frame::Frame| -> f64 {
        let on: Vec<f64> = f
            .radiance
            .iter()
            .zip(&f.object_id)
            .filter(|(_, id)| **id != 0)
            .map(|(c, _)| c[1] as f64)
            .collect();
        on.iter().sum::<f64>() / on.len() as f64
    };

    let renderer = lit(scene.clone(), sky(256, 128));
    let sun = glimpse_common::environment::sky_sun_direction();
    // Seen from the sun's side, so the highlight is in view.
    let from = (sun * 4.0).as_dvec3();
    let cam = camera(from.to_array(), [0.0; 3], 35.0, 64, 64);
    let mean = |light_samples: u32| -> f64 {
        ball_mean(
            &renderer
                .render(&cam, &settings(256, light_samples, 0.0), 9)
                .unwrap(),
        )
    };
    let (one, eight) = (mean(1), mean(8));
    eprintln!("glossy ball under the sky: {one:.4} (1 sample) vs {eight:.4} (8 samples)");
    assert!(
        (one - eight).abs() < 0.02 * eight,
        "{one} vs {eight}: the MIS weights do not sum to one"
    );

    let constant = lit(scene.clone(), image(64, 32, |_, _| [0.5; 3]));
    let uniform = Renderer::new(Arc::new(scene)).unwrap();
    let cam = camera([0.0, 0.5, 4.0], [0.0; 3], 35.0, 32, 32);
    let image_mean = ball_mean(&constant.render(&cam, &settings(256, 1, 0.0), 3).unwrap());
    let uniform_settings = RenderSettings {
        environment: Some(Environment::Uniform([0.5; 3])),
        ..settings(256, 1, 0.0)
    };
    let uniform_mean = ball_mean(&uniform.render(&cam, &uniform_settings, 3).unwrap());
    eprintln!(
        "glossy ball: {image_mean:.4} in a constant image, {uniform_mean:.4} in a uniform sky"
    );
    assert!(
        (image_mean - uniform_mean).abs() < 0.01 * uniform_mean && uniform_mean < 0.5,
        "{image_mean} vs {uniform_mean}"
    );
}
