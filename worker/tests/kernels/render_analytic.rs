//! Analytic checks of the ray tracer: closed-form answers for a point-lit diffuse plane, a
//! mirror reflecting a known pattern, energy through a glass slab, and the irradiance of a small
//! square area light.

use std::sync::Arc;

use glam::{DVec3, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::MaterialClass;
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{Material, PunctualLight, Scene};
use glimpse_worker::render::scenes::{SceneBuilder, quad, sphere};
use glimpse_worker::render::{IndirectDiffuse, Renderer, SurfaceHit};

fn camera(from: [f64; 3], at: [f64; 3], fov: f64, w: u32, h: u32) -> Camera {
    Camera::look_at(DVec3::from(from), DVec3::from(at), DVec3::Y, fov, w, h).unwrap()
}

fn settings(spp: u32, light_samples: u32) -> RenderSettings {
    RenderSettings {
        spp,
        light_samples,
        max_specular_depth: 12,
        background: [0.0; 3],
        ..RenderSettings::default()
    }
}

fn rel_err(a: f32, b: f32) -> f32 {
    (a - b).abs() / b.abs().max(1e-6)
}

/// The world point a pixel's centre ray hit, from the frame's view depth.
fn hit_point(cam: &Camera, x: u32, y: u32, depth: f32) -> Vec3 {
    cam.unproject(x as f64 + 0.5, y as f64 + 0.5, depth as f64)
        .as_vec3()
}

fn diffuse(rgb: [f32; 3]) -> Material {
    Material {
        base_color: rgb,
        roughness: 1.0,
        metallic: 0.0,
        ..Default::default()
    }
}

#[test]
fn diffuse_plane_under_point_light_matches_inverse_square_cosine_law() {
    let albedo = [0.6f32, 0.5, 0.4];
    let intensity = [10.0f32, 20.0, 30.0];
    let light_pos = Vec3::new(0.7, 2.0, -0.3);
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse(albedo));
    let plane = b.mesh(
        "plane",
        m,
        quad(Vec3::ZERO, Vec3::X * 5.0, Vec3::NEG_Z * 5.0),
    );
    b.light(PunctualLight::Point {
        position: light_pos,
        intensity,
        range: None,
    });
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 3.0, 4.0], [0.0, 0.0, -0.5], 50.0, 48, 36);
    let frame = renderer.render(&cam, &settings(1, 1), 7).unwrap();

    let mut checked = 0;
    for y in 0..cam.height {
        for x in 0..cam.width {
            let i = frame.index(x, y);
            if frame.object_id[i] != plane {
                continue;
            }
            assert_eq!(frame.material_class[i], MaterialClass::Diffuse);
            let p = hit_point(&cam, x, y, frame.depth[i]);
            assert!(p.y.abs() < 1e-4, "the hit lies on the plane: {p}");
            let d = light_pos - p;
            let r2 = d.length_squared();
            let cos = d.y / r2.sqrt();
            for c in 0..3 {
                let expected = albedo[c] / std::f32::consts::PI * intensity[c] * cos / r2;
                let got = frame.radiance[i][c];
                assert!(
                    rel_err(got, expected) < 1e-3,
                    "pixel ({x},{y}) channel {c}: {got} vs {expected}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked > 48 * 36 / 2, "only {checked} plane pixels");
}

#[test]
fn mirror_reflects_a_known_pattern() {
    let tint = [0.9f32, 0.8, 0.7];
    let mut b = SceneBuilder::new();
    let mirror = b.material(Material {
        mirror: true,
        mirror_color: tint,
        ..Default::default()
    });
    let red = b.material(Material {
        base_color: [0.0; 3],
        emission: [5.0, 0.0, 0.0],
        double_sided: false,
        ..Default::default()
    });
    let green = b.material(Material {
        base_color: [0.0; 3],
        emission: [0.0, 5.0, 0.0],
        double_sided: false,
        ..Default::default()
    });
    // Mirror in z = 0 facing +z; the pattern at z = 4 facing −z, behind the camera.
    let mirror_id = b.mesh(
        "mirror",
        mirror,
        quad(Vec3::ZERO, Vec3::X * 3.0, Vec3::Y * 3.0),
    );
    b.mesh(
        "left",
        red,
        quad(Vec3::new(-1.5, 0.0, 4.0), Vec3::X * 1.5, Vec3::NEG_Y * 3.0),
    );
    b.mesh(
        "right",
        green,
        quad(Vec3::new(1.5, 0.0, 4.0), Vec3::X * 1.5, Vec3::NEG_Y * 3.0),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.3, 0.2, 2.0], [0.0, 0.0, 0.0], 60.0, 40, 30);
    let frame = renderer.render(&cam, &settings(1, 1), 3).unwrap();

    let (mut reds, mut greens) = (0, 0);
    for y in 0..cam.height {
        for x in 0..cam.width {
            let i = frame.index(x, y);
            let d = cam.ray_through(x as f64 + 0.5, y as f64 + 0.5).normalize();
            let o = cam.position;
            // Independent expectation: hit z = 0, reflect, hit z = 4.
            let t = -o.z / d.z;
            let p = o + d * t;
            if p.x.abs() > 2.95 || p.y.abs() > 2.95 {
                continue;
            }
            assert_eq!(frame.object_id[i], mirror_id);
            assert_eq!(frame.material_class[i], MaterialClass::Mirror);
            let r = DVec3::new(d.x, d.y, -d.z);
            let s = (4.0 - p.z) / r.z;
            let q = p + r * s;
            let got = frame.radiance[i];
            if q.x.abs() < 0.05 || q.x.abs() > 2.95 || q.y.abs() > 2.95 {
                continue;
            }
            let expected = if q.x < 0.0 {
                reds += 1;
                [5.0 * tint[0], 0.0, 0.0]
            } else {
                greens += 1;
                [0.0, 5.0 * tint[1], 0.0]
            };
            for c in 0..3 {
                assert!(
                    (got[c] - expected[c]).abs() < 1e-5,
                    "pixel ({x},{y}): {got:?} vs {expected:?}"
                );
            }
        }
    }
    assert!(reds > 100 && greens > 100, "reds {reds}, greens {greens}");
}

/// A closed box of glass, `half` extents, centred at `c`.
fn glass_box(b: &mut SceneBuilder, material: u32, c: Vec3, half: Vec3) -> u32 {
    let mut mesh = glimpse_common::scene::Mesh::default();
    let faces = [
        (Vec3::Z, Vec3::X, Vec3::Y),
        (Vec3::NEG_Z, Vec3::NEG_X, Vec3::Y),
        (Vec3::X, Vec3::NEG_Z, Vec3::Y),
        (Vec3::NEG_X, Vec3::Z, Vec3::Y),
        (Vec3::Y, Vec3::X, Vec3::NEG_Z),
        (Vec3::NEG_Y, Vec3::X, Vec3::Z),
    ];
    for (n, u, v) in faces {
        let q = quad(c + n * half, u * half, v * half);
        let base = mesh.positions.len() as u32;
        mesh.positions.extend(q.positions);
        mesh.indices
            .extend(q.indices.iter().map(|t| t.map(|i| i + base)));
    }
    b.mesh("glass", material, mesh)
}

fn glass() -> Material {
    Material {
        base_color: [1.0; 3],
        roughness: 0.0,
        transmission: 1.0,
        ior: 1.5,
        ..Default::default()
    }
}

#[test]
fn glass_slab_conserves_energy_in_a_uniform_surround() {
    let mut b = SceneBuilder::new();
    let g = b.material(glass());
    let id = glass_box(&mut b, g, Vec3::ZERO, Vec3::new(2.0, 2.0, 0.1));
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let background = [0.7f32, 0.5, 0.3];
    let s = RenderSettings {
        background,
        ..settings(1, 1)
    };
    for from in [[0.0, 0.0, 3.0], [0.8, 0.4, 3.0], [-1.0, -0.6, 2.5]] {
        let cam = camera(from, [0.0, 0.0, 0.0], 30.0, 24, 18);
        let frame = renderer.render(&cam, &s, 1).unwrap();
        let mut glass_pixels = 0;
        for (i, l) in frame.radiance.iter().enumerate() {
            if frame.object_id[i] == id {
                glass_pixels += 1;
                assert_eq!(frame.material_class[i], MaterialClass::Transmissive);
            }
            for c in 0..3 {
                assert!(
                    rel_err(l[c], background[c]) < 1e-3,
                    "pixel {i}: {l:?} vs background {background:?}"
                );
            }
        }
        assert!(glass_pixels > 24 * 18 / 2);
    }
}

#[test]
fn glass_slab_transmits_per_fresnel_at_normal_incidence() {
    let le = 4.0f32;
    let mut b = SceneBuilder::new();
    let g = b.material(glass());
    let panel = b.material(Material {
        base_color: [0.0; 3],
        emission: [le; 3],
        double_sided: false,
        ..Default::default()
    });
    glass_box(&mut b, g, Vec3::ZERO, Vec3::new(2.0, 2.0, 0.1));
    b.mesh(
        "panel",
        panel,
        quad(Vec3::new(0.0, 0.0, -2.0), Vec3::X * 3.0, Vec3::Y * 3.0),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], 2.0, 8, 8);
    let frame = renderer.render(&cam, &settings(1, 1), 1).unwrap();
    // Two interfaces with all internal reflections: T = (1 − R)² / (1 − R²) = (1 − R)/(1 + R).
    let r = 0.04f32;
    let expected = le * (1.0 - r) / (1.0 + r);
    for l in &frame.radiance {
        assert!(
            rel_err(l[0], expected) < 1e-3,
            "{l:?} vs {expected} (no slab would give {le})"
        );
    }
}

/// Light crossing an absorbing slab (`KHR_materials_volume`) loses exp(−σ·d) on every pass
/// through it: T = (1 − R)² τ / (1 − R² τ²) with τ = exp(−σ·0.2 m), per channel; the light
/// is attenuated where it leaves the solid, never on the way in.
#[test]
fn an_absorbing_slab_transmits_per_beer_lambert() {
    let le = 4.0f32;
    let sigma = [0.0f32, 1.0, 5.0];
    let mut b = SceneBuilder::new();
    let g = b.material(Material {
        attenuation: sigma,
        ..glass()
    });
    let panel = b.material(Material {
        base_color: [0.0; 3],
        emission: [le; 3],
        double_sided: false,
        ..Default::default()
    });
    glass_box(&mut b, g, Vec3::ZERO, Vec3::new(2.0, 2.0, 0.1));
    b.mesh(
        "panel",
        panel,
        quad(Vec3::new(0.0, 0.0, -2.0), Vec3::X * 3.0, Vec3::Y * 3.0),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], 2.0, 8, 8);
    let frame = renderer.render(&cam, &settings(1, 1), 1).unwrap();
    let r = 0.04f32;
    for l in &frame.radiance {
        for c in 0..3 {
            let tau = (-sigma[c] * 0.2).exp();
            let expected = le * (1.0 - r).powi(2) * tau / (1.0 - r * r * tau * tau);
            assert!(
                rel_err(l[c], expected) < 1e-3,
                "channel {c}: {l:?} vs {expected}"
            );
        }
    }
}

/// A thin-walled glass ball (glTF transmission without a volume) lets the world through
/// unbent; a solid one is a lens that turns it over. Behind the ball only the left half of
/// a panel shines.
#[test]
fn a_thin_walled_ball_does_not_refract_and_a_solid_one_does() {
    let le = 4.0f32;
    let left_half_seen = |thin_walled: bool| -> (f32, f32) {
        let mut b = SceneBuilder::new();
        let g = b.material(Material {
            thin_walled,
            ..glass()
        });
        let panel = b.material(Material {
            base_color: [0.0; 3],
            emission: [le; 3],
            double_sided: false,
            ..Default::default()
        });
        b.mesh("ball", g, sphere(Vec3::ZERO, 1.0, 96, 48));
        b.mesh(
            "panel",
            panel,
            quad(Vec3::new(-3.0, 0.0, -3.0), Vec3::X * 3.0, Vec3::Y * 6.0),
        );
        let renderer = Renderer::new(Arc::new(b.build())).unwrap();
        let cam = camera([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], 30.0, 64, 64);
        let frame = renderer.render(&cam, &settings(1, 1), 1).unwrap();
        // Rows through the middle, half way between the centre and the ball's rim.
        let (w, mid) = (64usize, 32usize);
        let at = |x: usize| frame.radiance[mid * w + x][1];
        (at(mid - 8), at(mid + 8))
    };
    let (left, right) = left_half_seen(true);
    assert!(
        left > 0.8 * le && right < 0.1 * le,
        "thin: left {left}, right {right}"
    );
    let (left, right) = left_half_seen(false);
    assert!(
        left < 0.1 * le && right > 0.5 * le,
        "solid: left {left}, right {right}"
    );
}

/// Irradiance at `p` (surface normal `n`) from a uniform polygonal emitter of radiance `le`
/// (Lambert's closed form: E = L/2 · Σ Θ_i · n·(a_i × a_{i+1})/|a_i × a_{i+1}|).
fn polygon_irradiance(p: Vec3, n: Vec3, verts: &[Vec3], le: f32) -> f32 {
    let mut sum = 0.0f64;
    for i in 0..verts.len() {
        let a = (verts[i] - p).as_dvec3().normalize();
        let b = (verts[(i + 1) % verts.len()] - p).as_dvec3().normalize();
        let theta = a.dot(b).clamp(-1.0, 1.0).acos();
        let g = a.cross(b).normalize();
        sum += theta * n.as_dvec3().dot(g);
    }
    (0.5 * le as f64 * sum.abs()) as f32
}

#[test]
fn small_square_area_light_irradiance_matches_closed_form() {
    let le = 30.0f32;
    let albedo = 0.5f32;
    let mut b = SceneBuilder::new();
    let floor = b.material(diffuse([albedo; 3]));
    let light = b.material(Material {
        base_color: [0.0; 3],
        emission: [le; 3],
        double_sided: false,
        ..Default::default()
    });
    let plane = b.mesh(
        "floor",
        floor,
        quad(Vec3::ZERO, Vec3::X * 4.0, Vec3::NEG_Z * 4.0),
    );
    let centre = Vec3::new(0.2, 1.0, -0.1);
    let half = 0.1f32;
    // Facing down (X × Z = −Y).
    b.mesh("light", light, quad(centre, Vec3::X * half, Vec3::Z * half));
    let verts = [
        centre + Vec3::new(-half, 0.0, -half),
        centre + Vec3::new(half, 0.0, -half),
        centre + Vec3::new(half, 0.0, half),
        centre + Vec3::new(-half, 0.0, half),
    ];
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 1.5, 2.5], [0.0, 0.0, -0.2], 40.0, 24, 18);
    // One sample at each pixel centre (so the expectation is the centre's irradiance), 1024
    // stratified shadow rays.
    let frame = renderer.render(&cam, &settings(1, 1024), 11).unwrap();
    let mut checked = 0;
    let mut max_err = 0.0f32;
    for y in 0..cam.height {
        for x in 0..cam.width {
            let i = frame.index(x, y);
            if frame.object_id[i] != plane {
                continue;
            }
            let p = hit_point(&cam, x, y, frame.depth[i]);
            let e = polygon_irradiance(p, Vec3::Y, &verts, le);
            let expected = albedo / std::f32::consts::PI * e;
            let got = frame.radiance[i][0];
            let err = rel_err(got, expected);
            max_err = max_err.max(err);
            assert!(err < 0.01, "pixel ({x},{y}) at {p}: {got} vs {expected}");
            checked += 1;
        }
    }
    assert!(checked > 100, "checked {checked}");
    println!("max relative error {max_err}");
}

struct ConstantIrradiance([f32; 3]);

impl IndirectDiffuse for ConstantIrradiance {
    fn irradiance(&self, _hit: &SurfaceHit) -> [f32; 3] {
        self.0
    }
}

#[test]
fn indirect_diffuse_provider_adds_albedo_over_pi_times_irradiance() {
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse([0.5, 0.25, 1.0]));
    b.mesh(
        "plane",
        m,
        quad(Vec3::ZERO, Vec3::X * 5.0, Vec3::NEG_Z * 5.0),
    );
    let scene: Scene = b.build();
    let renderer = Renderer::new(Arc::new(scene))
        .unwrap()
        .with_indirect(Arc::new(ConstantIrradiance([2.0, 4.0, 1.0])));
    let cam = camera([0.0, 2.0, 0.0], [0.0, 0.0, -0.01], 30.0, 8, 8);
    let frame = renderer.render(&cam, &settings(1, 1), 0).unwrap();
    let pi = std::f32::consts::PI;
    for l in &frame.radiance {
        assert!(rel_err(l[0], 0.5 * 2.0 / pi) < 1e-5);
        assert!(rel_err(l[1], 0.25 * 4.0 / pi) < 1e-5);
        assert!(rel_err(l[2], 1.0 / pi) < 1e-5);
    }
}

#[test]
fn glossy_mis_is_unbiased_against_pure_light_sampling() {
    // A smooth metal floor under a square area light: with specular depth 0 the highlight comes
    // from light sampling alone; with depth > 0 light samples and glossy-lobe rays share it by
    // multiple importance sampling. Both estimate the same image.
    let mut b = SceneBuilder::new();
    let metal = b.material(Material {
        base_color: [0.9, 0.9, 0.9],
        metallic: 1.0,
        roughness: 0.25,
        ..Default::default()
    });
    let lamp = b.material(Material {
        base_color: [0.0; 3],
        emission: [10.0; 3],
        double_sided: false,
        ..Default::default()
    });
    b.mesh(
        "floor",
        metal,
        quad(Vec3::ZERO, Vec3::X * 4.0, Vec3::NEG_Z * 4.0),
    );
    b.mesh(
        "lamp",
        lamp,
        quad(Vec3::new(0.0, 1.5, -1.0), Vec3::X * 0.3, Vec3::Z * 0.3),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 0.8, 1.5], [0.0, 0.0, -0.6], 45.0, 24, 18);
    let mean = |depth: u32| -> f64 {
        let s = RenderSettings {
            spp: 64,
            light_samples: 4,
            max_specular_depth: depth,
            background: [0.0; 3],
            ..RenderSettings::default()
        };
        let f = renderer.render(&cam, &s, 5).unwrap();
        f.radiance.iter().map(|c| c[0] as f64).sum::<f64>() / f.pixel_count() as f64
    };
    let light_only = mean(0);
    let mis = mean(4);
    assert!(light_only > 0.01, "the highlight is in view: {light_only}");
    let rel = (mis - light_only).abs() / light_only;
    assert!(
        rel < 0.03,
        "MIS {mis} vs light sampling {light_only} ({rel:.3})"
    );
}

/// A uniform environment of radiance L around a convex diffuse object: every point sees the
/// whole hemisphere of sky, so its radiance is exactly ρ·L (the furnace test), and the rays
/// that miss see L.
#[test]
fn a_diffuse_sphere_in_a_uniform_environment_shows_albedo_times_radiance() {
    let mut b = SceneBuilder::new();
    let m = b.material(diffuse([0.5, 0.25, 0.8]));
    // Face normals: with interpolated ones, sky directions near a facet's horizon lie below
    // the facet and are (rightly) shadowed, which an exact test cannot allow for.
    let mut ball = glimpse_worker::render::scenes::sphere(Vec3::ZERO, 1.0, 64, 32);
    ball.normals = None;
    b.mesh("ball", m, ball);
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], 40.0, 32, 32);
    let env = [2.0, 1.0, 0.5];
    let s = RenderSettings {
        environment: Some(Environment::Uniform(env)),
        ..settings(4, 2)
    };
    let f = renderer.render(&cam, &s, 3).unwrap();
    let (mut on, mut off) = (0, 0);
    let w = 32usize;
    // Pixels away from the silhouette (all eight neighbours alike): their samples all hit, or
    // all miss.
    let interior = |i: usize| {
        let (x, y) = ((i % w) as i64, (i / w) as i64);
        (-1..=1).all(|dy| {
            (-1..=1).all(|dx| {
                let (nx, ny) = (x + dx, y + dy);
                !(0..w as i64).contains(&nx)
                    || !(0..w as i64).contains(&ny)
                    || f.object_id[ny as usize * w + nx as usize] == f.object_id[i]
            })
        })
    };
    for (i, px) in f.radiance.iter().enumerate() {
        if !interior(i) {
            continue;
        }
        if f.object_id[i] == 0 {
            assert_eq!(*px, env, "a ray that misses sees the environment");
            off += 1;
        } else {
            let want = [0.5 * env[0], 0.25 * env[1], 0.8 * env[2]];
            for ch in 0..3 {
                assert!(
                    rel_err(px[ch], want[ch]) < 2e-3,
                    "pixel {i}: {px:?} vs {want:?}"
                );
            }
            on += 1;
        }
    }
    assert!(on > 150 && off > 150, "{on} on the ball, {off} off");
}

/// A glossy metal ball in the same environment: environment samples and glossy rays share
/// the light by MIS, so the estimate must not depend on how many environment samples it
/// takes (a weight that does not sum to one shows as a shift with the sample count).
#[test]
fn glossy_light_from_the_environment_is_the_same_with_any_number_of_samples() {
    let mut b = SceneBuilder::new();
    let m = b.material(Material {
        base_color: [0.9, 0.9, 0.9],
        metallic: 1.0,
        roughness: 0.4,
        ..Material::default()
    });
    b.mesh(
        "ball",
        m,
        glimpse_worker::render::scenes::sphere(Vec3::ZERO, 1.0, 64, 32),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], 40.0, 24, 24);
    let mean = |light_samples: u32| -> f64 {
        let s = RenderSettings {
            environment: Some(Environment::Uniform([1.0; 3])),
            ..settings(256, light_samples)
        };
        let f = renderer.render(&cam, &s, 9).unwrap();
        let on: Vec<f64> = f
            .radiance
            .iter()
            .zip(&f.object_id)
            .filter(|(_, id)| **id != 0)
            .map(|(c, _)| c[1] as f64)
            .collect();
        on.iter().sum::<f64>() / on.len() as f64
    };
    let (one, eight) = (mean(1), mean(8));
    eprintln!("glossy ball in a white sky: {one:.4} (1 sample) vs {eight:.4} (8 samples)");
    assert!(
        (one - eight).abs() < 0.01 * eight,
        "{one} vs {eight}: the MIS weights do not sum to one"
    );
    // Single-scattering GGX loses energy at this roughness, never gains it.
    assert!(eight < 0.9 * 1.0 + 1e-3 && eight > 0.6, "{eight}");
}

/// glTF glass of roughness `roughness` (its transmission lobe is the microfacet BTDF).
fn rough_glass(roughness: f32, thin_walled: bool) -> Material {
    Material {
        roughness,
        gltf_brdf: true,
        thin_walled,
        ..glass()
    }
}

/// A rough thin-walled pane blurs what lies behind it and a smooth one does not, with about
/// the same light going through: behind the pane only the left half of a panel shines.
#[test]
fn a_rough_pane_blurs_the_world_behind_it_and_keeps_its_light() {
    let le = 4.0f32;
    let row = |roughness: f32| -> Vec<f32> {
        let mut b = SceneBuilder::new();
        let g = b.material(rough_glass(roughness, true));
        let panel = b.material(Material {
            base_color: [0.0; 3],
            emission: [le; 3],
            double_sided: false,
            ..Default::default()
        });
        b.mesh("pane", g, quad(Vec3::ZERO, Vec3::X * 3.0, Vec3::Y * 3.0));
        b.mesh(
            "panel",
            panel,
            quad(Vec3::new(-3.0, 0.0, -1.0), Vec3::X * 3.0, Vec3::Y * 6.0),
        );
        let renderer = Renderer::new(Arc::new(b.build())).unwrap();
        let cam = camera([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], 40.0, 64, 16);
        let frame = renderer.render(&cam, &settings(256, 1), 5).unwrap();
        (0..64)
            .map(|x| (0..16).map(|y| frame.radiance[y * 64 + x][1]).sum::<f32>() / 16.0)
            .collect()
    };
    let (smooth, rough) = (row(0.0), row(0.5));
    // Normal incidence through one interface of IOR 1.5 each way (thin wall): 1 − F ≈ 0.96.
    let through = le * 0.96;
    assert!(
        smooth[8] > 0.95 * through && smooth[28] > 0.95 * through && smooth[36] < 1e-3,
        "smooth: {smooth:?}"
    );
    // Rough: light spreads across the edge (x = 32), both ways.
    assert!(
        rough[34] > 0.1 * through && rough[30] < 0.9 * through,
        "rough: {rough:?}"
    );
    // Far from the edge about the same light goes through, less what single-scattering GGX
    // loses at these angles (8 % head-on at this roughness).
    let mean = |r: &[f32]| r[2..14].iter().sum::<f32>() / 12.0;
    let kept = mean(&rough) / mean(&smooth);
    assert!(kept > 0.8 && kept < 0.97, "{kept}");
}

/// Single-scattering GGX directional albedo at normal incidence (F = 1), by quadrature
/// rather than by sampling: E(α) = ∫ D(m)·G2(n, r(m))·(n·m) dω_m over the microfacet normals
/// whose mirror direction r stays above the surface (tilts below 45°); E(1) = 1 − ln 2.
fn ggx_albedo_at_normal_incidence(alpha: f64) -> f64 {
    let a2 = alpha * alpha;
    let steps = 200_000;
    let h = std::f64::consts::FRAC_PI_4 / steps as f64;
    (0..steps)
        .map(|k| {
            let theta = (k as f64 + 0.5) * h;
            let c = theta.cos();
            let d = a2 / (std::f64::consts::PI * (c * c * (a2 - 1.0) + 1.0).powi(2));
            let ci = (2.0 * theta).cos();
            let g2 = 2.0 * ci / (ci + (ci * ci * (1.0 - a2) + a2).sqrt());
            d * g2 * c * std::f64::consts::TAU * theta.sin() * h
        })
        .sum()
}

/// A rough thin-walled pane seen head-on in a uniform white environment: whatever its
/// Fresnel split, reflection and transmission are the same microfacet lobe (the second
/// mirrored through the pane), so the pane shows exactly the lobe's albedo.
#[test]
fn a_rough_thin_pane_in_a_white_furnace_shows_the_ggx_albedo() {
    assert!((ggx_albedo_at_normal_incidence(1.0) - (1.0 - 2f64.ln())).abs() < 1e-6);
    for roughness in [0.3f32, 0.5, 0.7, 1.0] {
        let mut b = SceneBuilder::new();
        let g = b.material(rough_glass(roughness, true));
        b.mesh("pane", g, quad(Vec3::ZERO, Vec3::X, Vec3::Y));
        let renderer = Renderer::new(Arc::new(b.build())).unwrap();
        let cam = camera([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], 2.0, 4, 4);
        let s = RenderSettings {
            environment: Some(Environment::Uniform([1.0; 3])),
            ..settings(4096, 1)
        };
        let f = renderer.render(&cam, &s, 4).unwrap();
        let mean = f.radiance.iter().map(|c| c[1] as f64).sum::<f64>() / 16.0;
        let want = ggx_albedo_at_normal_incidence((roughness * roughness) as f64);
        eprintln!("rough pane {roughness}: {mean:.4}, GGX albedo {want:.4}");
        assert!(
            (mean - want).abs() < 0.01 * want,
            "roughness {roughness}: {mean} vs {want}"
        );
    }
}
