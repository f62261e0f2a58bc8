//! Determinism and masked tracing: the same seed gives bit-identical frames at 1 and 2 threads;
//! tracing a mask and then its complement equals tracing the whole frame; pixels outside a mask
//! are untouched; hostile input never yields a NaN.

use std::sync::Arc;

use glam::{DVec3, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::{BACKGROUND_ID, Frame, MaterialClass, PixelMask};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{Material, Mesh, PunctualLight, Scene};
use glimpse_worker::render::scenes::{SceneBuilder, column, quad, sphere};
use glimpse_worker::render::{AccelKind, Renderer};

/// A small scene with every feature: glossy floor, mirror, glass, metal, textured-free diffuse,
/// an area light and all three punctual light kinds.
fn feature_scene() -> Scene {
    let mut b = SceneBuilder::new();
    let floor = b.material(Material {
        base_color: [0.6, 0.6, 0.65],
        roughness: 0.2,
        ..Default::default()
    });
    let wall = b.material(Material {
        base_color: [0.8, 0.3, 0.2],
        ..Default::default()
    });
    let mirror = b.material(Material {
        mirror: true,
        mirror_color: [0.95, 0.95, 0.95],
        ..Default::default()
    });
    let glass = b.material(Material {
        roughness: 0.0,
        transmission: 1.0,
        ior: 1.5,
        base_color: [1.0; 3],
        ..Default::default()
    });
    let metal = b.material(Material {
        base_color: [0.9, 0.8, 0.5],
        metallic: 1.0,
        roughness: 0.35,
        ..Default::default()
    });
    let lamp = b.material(Material {
        base_color: [0.0; 3],
        emission: [8.0, 7.5, 7.0],
        double_sided: false,
        ..Default::default()
    });
    b.mesh(
        "floor",
        floor,
        quad(Vec3::ZERO, Vec3::X * 4.0, Vec3::NEG_Z * 4.0),
    );
    b.mesh(
        "wall",
        wall,
        quad(Vec3::new(0.0, 2.0, -3.0), Vec3::X * 4.0, Vec3::Y * 2.0),
    );
    b.mesh(
        "mirror",
        mirror,
        quad(
            Vec3::new(-2.5, 1.2, -1.0),
            Vec3::new(0.5, 0.0, 0.6),
            Vec3::Y,
        ),
    );
    b.mesh(
        "glass",
        glass,
        sphere(Vec3::new(0.6, 0.7, -0.5), 0.6, 24, 12),
    );
    b.mesh(
        "metal",
        metal,
        sphere(Vec3::new(-0.9, 0.5, 0.2), 0.5, 20, 10),
    );
    b.mesh(
        "column",
        wall,
        column(Vec3::new(2.0, 0.0, -1.5), 0.3, 3.0, 16, 2),
    );
    b.mesh(
        "lamp",
        lamp,
        quad(Vec3::new(0.0, 3.5, -1.0), Vec3::X * 0.5, Vec3::Z * 0.5),
    );
    b.light(PunctualLight::Point {
        position: Vec3::new(1.5, 2.5, 1.5),
        intensity: [5.0, 5.0, 5.0],
        range: Some(20.0),
    });
    b.light(PunctualLight::Spot {
        position: Vec3::new(-1.0, 3.0, 1.0),
        direction: Vec3::new(0.3, -1.0, -0.4).normalize(),
        intensity: [20.0, 18.0, 10.0],
        range: None,
        inner_cone_rad: 0.3,
        outer_cone_rad: 0.6,
    });
    b.light(PunctualLight::Directional {
        direction: Vec3::new(-0.3, -1.0, -0.2).normalize(),
        irradiance: [0.5, 0.5, 0.6],
    });
    b.build()
}

fn camera() -> Camera {
    Camera::look_at(
        DVec3::new(0.5, 1.6, 4.0),
        DVec3::new(0.0, 0.8, -0.5),
        DVec3::Y,
        55.0,
        40,
        30,
    )
    .unwrap()
}

fn settings() -> RenderSettings {
    RenderSettings {
        spp: 4,
        light_samples: 2,
        max_specular_depth: 6,
        background: [0.05, 0.07, 0.1],
        ..RenderSettings::default()
    }
}

fn bits(f: &Frame) -> (Vec<[u32; 3]>, Vec<u32>, Vec<u32>, Vec<MaterialClass>) {
    (
        f.radiance.iter().map(|c| c.map(f32::to_bits)).collect(),
        f.depth.iter().map(|d| d.to_bits()).collect(),
        f.object_id.clone(),
        f.material_class.clone(),
    )
}

fn render_in_pool(threads: usize, seed: u64) -> Frame {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        // The BVH is built inside the pool too: its layout must not matter either.
        let r = Renderer::new(Arc::new(feature_scene())).unwrap();
        r.render(&camera(), &settings(), seed).unwrap()
    })
}

#[test]
fn same_seed_is_bit_identical_at_one_and_two_threads() {
    let one = render_in_pool(1, 42);
    let two = render_in_pool(2, 42);
    assert!(
        bits(&one) == bits(&two),
        "1-thread and 2-thread frames differ"
    );
    // The frame has content, and the seed matters (the test could fail).
    assert!(one.radiance.iter().any(|c| c[0] > 0.1));
    let other = render_in_pool(2, 43);
    assert!(
        bits(&one).0 != bits(&other).0,
        "a different seed changed nothing"
    );
    // The frame records its camera.
    assert_eq!(one.camera, camera());
}

#[test]
fn every_class_and_the_background_appear_in_the_item_buffer() {
    let f = render_in_pool(2, 1);
    for class in [
        MaterialClass::Diffuse,
        MaterialClass::Glossy,
        MaterialClass::Mirror,
        MaterialClass::Transmissive,
    ] {
        assert!(f.material_class.contains(&class), "no {class:?} pixel");
    }
    // Background pixels: id 0, depth +∞, background radiance.
    let bg: Vec<usize> = (0..f.pixel_count())
        .filter(|&i| f.object_id[i] == BACKGROUND_ID)
        .collect();
    assert!(!bg.is_empty());
    for &i in &bg {
        assert_eq!(f.depth[i], f32::INFINITY);
    }
    for (i, d) in f.depth.iter().enumerate() {
        if f.object_id[i] != BACKGROUND_ID {
            assert!(d.is_finite() && *d > 0.0);
        }
    }
    let r = Renderer::new(Arc::new(feature_scene())).unwrap();
    let items = r.item_buffer(&camera()).unwrap();
    assert_eq!(items.object_id, f.object_id);
    assert_eq!(items.depth, f.depth);
    assert_eq!(items.material_class, f.material_class);
}

#[test]
fn mask_then_complement_equals_the_full_frame_and_leaves_others_untouched() {
    let r = Renderer::new(Arc::new(feature_scene())).unwrap();
    let cam = camera();
    let s = settings();
    let full = r.render(&cam, &s, 9).unwrap();

    let mask = PixelMask::from_fn(cam.width, cam.height, |x, y| {
        (x * 7 + y * 13) % 5 < 2 || (10..20).contains(&x)
    });
    // A sentinel frame: pixels outside the mask must keep these values.
    let mut frame = Frame::new(cam);
    frame.radiance.iter_mut().for_each(|c| *c = [-1.0; 3]);
    frame.depth.iter_mut().for_each(|d| *d = -2.0);
    frame.object_id.iter_mut().for_each(|id| *id = 777);
    let stats = r.render_masked(&cam, &s, 9, &mask, &mut frame).unwrap();
    assert_eq!(stats.pixels as usize, mask.count());
    // Cost proportional to the mask: one centre ray plus spp camera rays per masked pixel.
    assert_eq!(
        stats.rays.primary as usize,
        mask.count() * (1 + s.spp as usize)
    );
    for i in 0..frame.pixel_count() {
        if !mask.get(i) {
            assert_eq!(frame.radiance[i], [-1.0; 3]);
            assert_eq!(frame.depth[i], -2.0);
            assert_eq!(frame.object_id[i], 777);
        } else {
            assert_eq!(
                frame.radiance[i].map(f32::to_bits),
                full.radiance[i].map(f32::to_bits)
            );
        }
    }
    r.render_masked(&cam, &s, 9, &mask.complement(), &mut frame)
        .unwrap();
    assert!(
        bits(&frame) == bits(&full),
        "mask + complement differs from the full frame"
    );

    // An empty mask costs nothing and changes nothing.
    let before = bits(&frame);
    let stats = r
        .render_masked(
            &cam,
            &s,
            9,
            &PixelMask::empty(cam.width, cam.height),
            &mut frame,
        )
        .unwrap();
    assert_eq!(stats.rays.total(), 0);
    assert!(bits(&frame) == before);

    // A mask of the wrong size is refused, not a panic.
    let err = r
        .render_masked(&cam, &s, 9, &PixelMask::full(3, 3), &mut frame)
        .unwrap_err();
    assert!(err.to_string().contains("mask"));
}

#[test]
fn bvh2_and_cwbvh_render_the_same_item_buffer() {
    let scene = Arc::new(feature_scene());
    let a = Renderer::with_accel(scene.clone(), AccelKind::CwBvh).unwrap();
    let b = Renderer::with_accel(scene, AccelKind::Bvh2).unwrap();
    let fa = a.item_buffer(&camera()).unwrap();
    let fb = b.item_buffer(&camera()).unwrap();
    assert_eq!(fa.object_id, fb.object_id);
    assert_eq!(fa.depth, fb.depth);
}

#[test]
fn hostile_scenes_render_without_nan_and_empty_ones_are_refused() {
    assert!(Renderer::new(Arc::new(Scene::default())).is_err());

    let mut s = feature_scene();
    // Zero normals, NaN normals and UVs, a zero-area emitter, a NaN vertex, huge emission,
    // an out-of-range material and absurd material parameters.
    s.meshes[0].normals = Some(vec![Vec3::ZERO; s.meshes[0].positions.len()]);
    if let Some(n) = s.meshes[3].normals.as_mut() {
        n[5] = Vec3::NAN;
    }
    s.meshes[3].uvs = Some(vec![glam::Vec2::NAN; s.meshes[3].positions.len()]);
    s.materials.push(Material {
        emission: [f32::INFINITY, 1e38, f32::NAN],
        base_color: [f32::NAN, -1.0, 5.0],
        roughness: f32::NAN,
        metallic: 7.0,
        ior: 0.0,
        transmission: f32::NAN,
        ..Default::default()
    });
    let hot = s.materials.len() as u32 - 1;
    s.meshes.push(Mesh {
        object_id: 99,
        name: "degenerate emitter".into(),
        material: hot,
        positions: vec![
            Vec3::ZERO,
            Vec3::X,
            Vec3::X * 2.0,
            Vec3::new(f32::NAN, 0.0, 0.0),
        ],
        normals: None,
        uvs: None,
        indices: vec![[0, 1, 2], [0, 1, 3], [0, 0, 0]],
        tangents: None,
        uvs1: None,
    });
    s.meshes.push(Mesh {
        object_id: 100,
        name: "hot and bad material".into(),
        material: hot,
        ..quad(Vec3::new(0.0, 1.0, 1.0), Vec3::X * 0.3, Vec3::Y * 0.3)
    });
    s.meshes.push(Mesh {
        object_id: 101,
        name: "missing material".into(),
        material: 1000,
        ..quad(Vec3::new(1.0, 1.0, 1.0), Vec3::X * 0.3, Vec3::Y * 0.3)
    });
    s.lights.push(PunctualLight::Point {
        position: Vec3::new(0.0, 1.0, 0.5),
        intensity: [f32::NAN, f32::INFINITY, 1.0],
        range: Some(f32::NAN),
    });
    s.lights.push(PunctualLight::Spot {
        position: Vec3::ONE,
        direction: Vec3::ZERO,
        intensity: [1.0; 3],
        range: None,
        inner_cone_rad: f32::NAN,
        outer_cone_rad: f32::NAN,
    });
    let r = Renderer::new(Arc::new(s)).unwrap();
    let f = r.render(&camera(), &settings(), 5).unwrap();
    for c in &f.radiance {
        assert!(c.iter().all(|v| v.is_finite() && *v >= 0.0), "{c:?}");
    }
    assert!(f.object_id.contains(&100));
    assert!(f.object_id.contains(&101));
    // Bad settings are refused with the field named.
    let bad = RenderSettings {
        spp: 0,
        ..settings()
    };
    assert!(
        r.render(&camera(), &bad, 1)
            .unwrap_err()
            .to_string()
            .contains("spp")
    );
}
