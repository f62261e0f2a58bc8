//! The walkthrough task bodies on a small scene built in code (64×48, sideways camera motion).

use std::sync::Arc;

use glam::{DVec3, Vec3};
use glimpse_common::frame::{BACKGROUND_ID, MaterialClass};
use glimpse_common::scene::{Material, PunctualLight, Scene};

use super::*;
use crate::render::scenes::{SceneBuilder, column, quad, sphere};

fn scene() -> Scene {
    let mut b = SceneBuilder::new();
    let floor = b.material(Material {
        base_color: [0.6, 0.55, 0.5],
        roughness: 0.9,
        ..Default::default()
    });
    let wall = b.material(Material {
        base_color: [0.3, 0.5, 0.7],
        roughness: 0.9,
        ..Default::default()
    });
    let metal = b.material(Material {
        base_color: [0.9, 0.8, 0.6],
        metallic: 1.0,
        roughness: 0.1,
        ..Default::default()
    });
    b.mesh(
        "floor",
        floor,
        quad(Vec3::ZERO, Vec3::X * 6.0, Vec3::NEG_Z * 6.0),
    );
    b.mesh(
        "wall",
        wall,
        quad(Vec3::new(0.0, 3.0, -4.0), Vec3::X * 6.0, Vec3::Y * 3.0),
    );
    b.mesh(
        "col1",
        wall,
        column(Vec3::new(-1.0, 0.0, -1.0), 0.3, 2.5, 16, 2),
    );
    b.mesh(
        "col2",
        floor,
        column(Vec3::new(1.2, 0.0, -2.0), 0.3, 2.5, 16, 2),
    );
    b.mesh("ball", metal, sphere(Vec3::new(0.2, 0.6, 0.0), 0.6, 24, 12));
    b.light(PunctualLight::Point {
        position: Vec3::new(1.0, 4.0, 3.0),
        intensity: [40.0, 40.0, 40.0],
        range: None,
    });
    b.build()
}

fn camera(x: f64) -> Camera {
    Camera::look_at(
        DVec3::new(x, 1.5, 4.0),
        DVec3::new(x, 1.0, -2.0),
        DVec3::Y,
        50.0,
        64,
        48,
    )
    .unwrap()
}

fn params() -> WalkParams {
    WalkParams {
        masks: MaskParams::default(),
        warp: WarpParams::default(),
        composite: CompositeParams::default(),
        aqm: AqmParams::default(),
        fps: 25.0,
        ppd: glimpse_common::job::DisplaySpec::default().pixels_per_degree(64),
        aqm_median: true,
    }
}

struct Fixture {
    renderer: Renderer,
    settings: RenderSettings,
}

fn fixture() -> Fixture {
    Fixture {
        renderer: Renderer::new(Arc::new(scene())).unwrap(),
        settings: RenderSettings::default(),
    }
}

const SEED: u64 = 7;

fn psnr(a: &Frame, b: &Frame) -> f64 {
    let mut se = 0.0f64;
    for (p, q) in a.radiance.iter().zip(&b.radiance) {
        for c in 0..3 {
            let (x, y) = (p[c].clamp(0.0, 1.0) as f64, q[c].clamp(0.0, 1.0) as f64);
            se += (x - y) * (x - y);
        }
    }
    let mse = se / (3.0 * a.radiance.len() as f64);
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// Frame `f` of a sideways move over `frames` frames, 0.05 m per frame.
fn cam_at(f: u32) -> Camera {
    camera(f as f64 * 0.05)
}

#[test]
fn a_static_camera_gives_no_difference_and_no_traced_pixels() {
    let fx = fixture();
    let c = camera(0.0);
    let key = fx.renderer.render(&c, &fx.settings, SEED).unwrap();
    let mid = Neighbours {
        camera: &c,
        prev: Some(&c),
        next: Some(&c),
    };
    let eval = evaluate_segment(&fx.renderer, &key, &key, None, mid, &params()).unwrap();
    assert_eq!(eval.d_global, 0.0);
    assert!(eval.static_camera);
    assert_eq!(eval.counts.ray_traced(), 0);
    let (frame, stats) = assemble_inbetween_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &key,
        &key,
        None,
        1,
        2,
        mid,
        &[],
        &params(),
    )
    .unwrap();
    assert_eq!(frame, key);
    assert_eq!(stats.ray_traced(), 0);
}

#[test]
fn an_inbetween_is_complete_and_close_to_the_full_render() {
    let fx = fixture();
    let p = params();
    let (n, j) = (4u32, 2u32);
    let k0 = fx.renderer.render(&cam_at(0), &fx.settings, SEED).unwrap();
    let k1 = fx.renderer.render(&cam_at(n), &fx.settings, SEED).unwrap();
    let (cp, cj, cn) = (cam_at(j - 1), cam_at(j), cam_at(j + 1));
    let cams = Neighbours {
        camera: &cj,
        prev: Some(&cp),
        next: Some(&cn),
    };
    let eval = evaluate_segment(&fx.renderer, &k0, &k1, None, cams, &p).unwrap();
    assert!(!eval.static_camera);
    assert!((0.0..=100.0).contains(&eval.d_global), "{}", eval.d_global);
    assert_eq!(eval.counts.total(), 64 * 48);
    assert!(
        eval.specular_tested,
        "the metal ball is a specular candidate"
    );
    let measures = eval.measures();
    assert_eq!(measures[m::D_GLOBAL], eval.d_global);
    let spec = glimpse_common::task::walk_measures::specular_objects(&measures);
    assert_eq!(spec, eval.specular.selected_ids());

    let (frame, stats) = assemble_inbetween_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &k0,
        &k1,
        None,
        j,
        n,
        cams,
        &spec,
        &p,
    )
    .unwrap();
    assert_eq!(stats.counts.total(), 64 * 48);
    assert!(
        stats.counts.ibr > 0,
        "some pixels come from the warps: {stats:?}"
    );
    assert!(
        frame
            .radiance
            .iter()
            .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0))
    );
    let full = fx.renderer.render(&cj, &fx.settings, SEED).unwrap();
    assert_eq!(frame.object_id, full.object_id, "ids from the item buffer");
    let db = psnr(&frame, &full);
    assert!(
        db > 28.0,
        "in-between vs full render: {db:.1} dB ({stats:?})"
    );
    eprintln!(
        "in-between {j}/{n}: d_global {:.2} %, {db:.1} dB vs full, counts {stats:?}, specular {spec:?}",
        eval.d_global
    );

    // Determinism: the same inputs give the same frame bit for bit.
    let (again, stats2) = assemble_inbetween_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &k0,
        &k1,
        None,
        j,
        n,
        cams,
        &spec,
        &p,
    )
    .unwrap();
    assert_eq!(again, frame);
    assert_eq!(stats2, stats);
    let eval2 = evaluate_segment(&fx.renderer, &k0, &k1, None, cams, &p).unwrap();
    assert_eq!(eval2, eval);
}

#[test]
fn selecting_every_pixel_specular_traces_the_full_frame_exactly() {
    // Ray-traced pixels use the keyframe renderer's seed, so they match the full render.
    let fx = fixture();
    let p = params();
    let k0 = fx.renderer.render(&cam_at(0), &fx.settings, SEED).unwrap();
    let k1 = fx.renderer.render(&cam_at(2), &fx.settings, SEED).unwrap();
    let (c0, c1, c2) = (cam_at(0), cam_at(1), cam_at(2));
    let cams = Neighbours {
        camera: &c1,
        prev: Some(&c0),
        next: Some(&c2),
    };
    let all_ids: Vec<u32> = (0..=10).collect();
    let (frame, stats) = assemble_inbetween_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &k0,
        &k1,
        None,
        1,
        2,
        cams,
        &all_ids,
        &p,
    )
    .unwrap();
    let full = fx.renderer.render(&c1, &fx.settings, SEED).unwrap();
    assert_eq!(stats.counts.ibr, 0, "{stats:?}");
    assert_eq!(frame.radiance, full.radiance);
}

#[test]
fn background_stays_background_in_inbetweens_and_after_antialiasing() {
    let fx = Fixture {
        renderer: Renderer::new(Arc::new(scene())).unwrap(),
        settings: RenderSettings {
            spp: 4,
            background: [0.2, 0.3, 0.5],
            ..RenderSettings::default()
        },
    };
    // Looking up over the wall and past its ends (sky above and beside it), panning: the
    // background moves, so warps and the filter gather it from neighbouring pixels.
    let cam_at = |f: u32| {
        let x = f as f64 * 0.05;
        Camera::look_at(
            DVec3::new(x, 1.5, 4.0),
            DVec3::new(x + f as f64 * 0.25, 3.0, -2.0),
            DVec3::Y,
            50.0,
            64,
            48,
        )
        .unwrap()
    };
    let (n, j) = (4u32, 2u32);
    let k0 = fx.renderer.render(&cam_at(0), &fx.settings, SEED).unwrap();
    let k1 = fx.renderer.render(&cam_at(n), &fx.settings, SEED).unwrap();
    let cams: Vec<Camera> = (j - 1..=j + 1).map(cam_at).collect();
    let around = Neighbours {
        camera: &cams[1],
        prev: Some(&cams[0]),
        next: Some(&cams[2]),
    };
    let (frame, _) = assemble_inbetween_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &k0,
        &k1,
        None,
        j,
        n,
        around,
        &[],
        &params(),
    )
    .unwrap();
    let full = fx.renderer.render(&cams[1], &fx.settings, SEED).unwrap();
    // Pixels of the full render whose samples all missed: exactly the background's average.
    let background = full.radiance[full
        .object_id
        .iter()
        .position(|&id| id == BACKGROUND_ID)
        .expect("the view shows background")];
    let mut exact = 0;
    let mut differ_elsewhere = 0;
    for (i, (w, f)) in frame.radiance.iter().zip(&full.radiance).enumerate() {
        if *f == background && full.object_id[i] == BACKGROUND_ID {
            assert_eq!(w, f, "pixel {i}: the in-between smeared the background");
            exact += 1;
        } else if w != f {
            differ_elsewhere += 1;
        }
    }
    assert!(exact > 200, "{exact} background pixels");
    assert!(differ_elsewhere > 0, "the in-between is warped, not traced");
    // A temporal filter over frames that disagree at the silhouettes keeps it too.
    let frames = [&k0, &frame, &k1];
    let filtered = antialias_frame(
        &fx.renderer,
        &fx.settings,
        SEED,
        &frames,
        1,
        &AntialiasParams::default(),
    )
    .unwrap()
    .unwrap();
    for (i, f) in full.radiance.iter().enumerate() {
        if *f == background && full.object_id[i] == BACKGROUND_ID {
            assert_eq!(filtered.radiance[i], *f, "pixel {i} after antialiasing");
        }
    }
}

#[test]
fn antialiasing_a_static_sequence_is_the_identity() {
    let fx = fixture();
    let c = camera(0.0);
    let key = fx.renderer.render(&c, &fx.settings, SEED).unwrap();
    let frames = [&key, &key, &key];
    let aa = |k| {
        antialias_frame(
            &fx.renderer,
            &fx.settings,
            SEED,
            &frames,
            k,
            &AntialiasParams::default(),
        )
        .unwrap()
    };
    assert_eq!(aa(1).unwrap().radiance, key.radiance);
    assert!(aa(5).is_none());
}

/// The scene of [`scene`] with every material diffuse (rough, not metallic, no transmission).
fn diffuse_scene() -> Scene {
    let mut s = scene();
    for m in &mut s.materials {
        m.metallic = 0.0;
        m.roughness = 0.9;
        m.transmission = 0.0;
        m.mirror = false;
    }
    s
}

#[test]
fn a_scene_without_glossy_or_transmissive_materials_never_runs_the_specular_test() {
    let renderer = Renderer::new(Arc::new(diffuse_scene())).unwrap();
    let settings = RenderSettings::default();
    let p = params();
    let k0 = renderer.render(&cam_at(0), &settings, SEED).unwrap();
    let k1 = renderer.render(&cam_at(4), &settings, SEED).unwrap();
    let (cp, cj, cn) = (cam_at(1), cam_at(2), cam_at(3));
    let cams = Neighbours {
        camera: &cj,
        prev: Some(&cp),
        next: Some(&cn),
    };
    let eval = evaluate_segment(&renderer, &k0, &k1, None, cams, &p).unwrap();
    assert!(!eval.static_camera);
    assert!(!eval.specular_tested, "no specular material in the scene");
    assert!(eval.specular.decisions.is_empty());
    assert_eq!(eval.counts.specular, 0);
    let measures = eval.measures();
    assert_eq!(measures[m::SPECULAR_TESTED], 0.0);
    assert!(
        !measures
            .keys()
            .any(|k| k.starts_with(m::SPECULAR_OBJECT_PREFIX))
    );
    // The same camera path in the scene with the metal ball does run it (the test can fail).
    let fx = fixture();
    let k0 = fx.renderer.render(&cam_at(0), &fx.settings, SEED).unwrap();
    let k1 = fx.renderer.render(&cam_at(4), &fx.settings, SEED).unwrap();
    let eval = evaluate_segment(&fx.renderer, &k0, &k1, None, cams, &p).unwrap();
    assert!(eval.specular_tested);
}

// ---- Split radiance: view-independent part warped, view-dependent part traced ---------------

/// A polished dielectric floor (roughness 0.18, like the atrium's) under a point light and an
/// area light, with a diffuse wall and column to reflect.
fn glossy_scene() -> Scene {
    let mut b = SceneBuilder::new();
    let floor = b.material(Material {
        base_color: [0.7, 0.6, 0.5],
        roughness: 0.18,
        ..Default::default()
    });
    let wall = b.material(Material {
        base_color: [0.3, 0.5, 0.7],
        roughness: 0.9,
        ..Default::default()
    });
    let lamp = b.material(Material {
        emission: [20.0, 18.0, 15.0],
        ..Default::default()
    });
    b.mesh(
        "floor",
        floor,
        quad(Vec3::ZERO, Vec3::X * 6.0, Vec3::NEG_Z * 6.0),
    );
    b.mesh(
        "wall",
        wall,
        quad(Vec3::new(0.0, 3.0, -4.0), Vec3::X * 6.0, Vec3::Y * 3.0),
    );
    b.mesh(
        "col",
        wall,
        column(Vec3::new(-0.8, 0.0, -1.5), 0.3, 2.5, 16, 2),
    );
    b.mesh(
        "lamp",
        lamp,
        quad(Vec3::new(0.5, 2.5, -3.9), Vec3::X * 0.6, Vec3::Y * 0.4),
    );
    b.light(PunctualLight::Point {
        position: Vec3::new(1.0, 4.0, 3.0),
        intensity: [40.0, 40.0, 40.0],
        range: None,
    });
    b.build()
}

fn glossy_fixture() -> Fixture {
    Fixture {
        renderer: Renderer::new(Arc::new(glossy_scene())).unwrap(),
        settings: RenderSettings::default(),
    }
}

#[test]
fn a_split_keyframe_is_the_full_frame_plus_its_view_independent_part() {
    let fx = glossy_fixture();
    let c = camera(0.0);
    let full = fx.renderer.render(&c, &fx.settings, SEED).unwrap();
    let (frame, vi) = trace_keyframe(&fx.renderer, &c, &fx.settings, SEED).unwrap();
    assert_eq!(
        frame, full,
        "a keyframe is bit-identical to the full plan's frame"
    );
    assert_eq!(vi.depth, full.depth);
    assert_eq!(vi.object_id, full.object_id);
    let (mut diffuse, mut glossy) = (0, 0);
    for i in 0..full.pixel_count() {
        let (f, v) = (full.radiance[i], vi.radiance[i]);
        match full.material_class[i] {
            MaterialClass::Diffuse => {
                // Lambertian: all of it is view-independent, exactly (unless some of the
                // pixel's samples hit the floor at its edge).
                assert!(
                    v[0] <= f[0] * (1.0 + 1e-5) + 1e-7,
                    "pixel {i}: {v:?} > {f:?}"
                );
                if v == f {
                    diffuse += 1;
                }
            }
            MaterialClass::Glossy => {
                for ch in 0..3 {
                    assert!(
                        v[ch] <= f[ch] * (1.0 + 1e-5) + 1e-7,
                        "pixel {i}: {v:?} > {f:?}"
                    );
                }
                if v[0] < 0.99 * f[0] {
                    glossy += 1;
                }
            }
            _ => {}
        }
    }
    assert!(
        diffuse > 100 && glossy > 100,
        "{diffuse} diffuse, {glossy} visibly glossy pixels"
    );
}

#[test]
fn the_view_dependent_part_completes_the_view_independent_part_for_fewer_shadow_rays() {
    let fx = glossy_fixture();
    let c = camera(0.3);
    let (full, vi) = fx.renderer.render_split(&c, &fx.settings, SEED).unwrap();
    let mut glossy = PixelMask::empty(c.width, c.height);
    for (i, class) in full.material_class.iter().enumerate() {
        if *class == MaterialClass::Glossy {
            glossy.set(i, true);
        }
    }
    assert!(glossy.count() > 500, "the floor fills much of the frame");
    let mut whole = Frame::new(c);
    let all = fx
        .renderer
        .render_masked(&c, &fx.settings, SEED, &glossy, &mut whole)
        .unwrap();
    let mut part = Frame::new(c);
    let vd = fx
        .renderer
        .render_masked_view_dependent(&c, &fx.settings, SEED, &glossy, &mut part)
        .unwrap();
    let mut worst = 0.0f32;
    for i in glossy.indices() {
        for ch in 0..3 {
            let sum = vi.radiance[i][ch] + part.radiance[i][ch];
            let f = full.radiance[i][ch];
            worst = worst.max((sum - f).abs() / (f + 1e-3));
        }
    }
    // Only light samples whose glossy share is under 0.1 % are dropped.
    assert!(
        worst < 2e-3,
        "view-independent + view-dependent vs full: {worst}"
    );
    assert_eq!(vd.rays.primary, all.rays.primary);
    assert_eq!(
        vd.rays.secondary, all.rays.secondary,
        "the same glossy paths"
    );
    assert!(
        (vd.rays.shadow as f64) < 0.8 * all.rays.shadow as f64,
        "shadow rays: {} view-dependent vs {} full",
        vd.rays.shadow,
        all.rays.shadow
    );
}

#[test]
fn an_inbetween_with_split_keyframes_traces_only_the_view_dependent_part_of_specular_objects() {
    let fx = glossy_fixture();
    let p = params();
    let (n, j) = (4u32, 1u32);
    let (k0, v0) = trace_keyframe(&fx.renderer, &cam_at(0), &fx.settings, SEED).unwrap();
    let (k1, v1) = trace_keyframe(&fx.renderer, &cam_at(n), &fx.settings, SEED).unwrap();
    let (cp, cj, cn) = (cam_at(j - 1), cam_at(j), cam_at(j + 1));
    let cams = Neighbours {
        camera: &cj,
        prev: Some(&cp),
        next: Some(&cn),
    };
    let full = fx.renderer.render(&cj, &fx.settings, SEED).unwrap();
    // The floor is the selected specular object.
    let floor_id = full.object_id[(47 * 64 + 32) as usize];
    assert_eq!(
        full.material_class[(47 * 64 + 32) as usize],
        MaterialClass::Glossy
    );
    let assemble = |vi: Option<(&Frame, &Frame)>| {
        let before = fx.renderer.counters().rays.shadow;
        let (frame, stats) = assemble_inbetween_frame(
            &fx.renderer,
            &fx.settings,
            SEED,
            &k0,
            &k1,
            vi,
            j,
            n,
            cams,
            &[floor_id],
            &p,
        )
        .unwrap();
        (frame, stats, fx.renderer.counters().rays.shadow - before)
    };
    let (plain, plain_stats, plain_shadow) = assemble(None);
    let (split, stats, shadow) = assemble(Some((&v0, &v1)));
    assert_eq!(plain_stats.view_dependent, 0);
    assert_eq!(
        stats.counts, plain_stats.counts,
        "the same pixels, for the same reasons"
    );
    assert!(
        stats.view_dependent > 0 && stats.view_dependent <= stats.counts.specular,
        "{stats:?}"
    );
    assert!(
        shadow < plain_shadow,
        "shadow rays {shadow} with the split vs {plain_shadow}"
    );
    assert!(
        split
            .radiance
            .iter()
            .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0))
    );
    assert_eq!(split.object_id, full.object_id);
    // Traced in full, the floor equals the full render; split, its diffuse part carries the
    // keyframes' sampling noise instead, and stays close.
    let (db_plain, db_split) = (psnr(&plain, &full), psnr(&split, &full));
    assert!(
        db_split > db_plain - 1.0,
        "split in-between vs full: {db_split:.1} dB, traced in full {db_plain:.1} dB"
    );
    // Outside the view-dependent pixels the two are the same frame.
    let differing = (0..full.pixel_count())
        .filter(|&i| plain.radiance[i] != split.radiance[i])
        .count() as u64;
    assert!(
        differing <= stats.view_dependent,
        "{differing} pixels differ"
    );
}

#[test]
fn the_specular_test_ignores_differences_of_the_view_independent_part() {
    let glossy = [[0.2, 0.1, 0.05], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]];
    let vi_a = [[0.5, 0.5, 0.5], [0.1, 0.2, 0.3], [0.0, 0.0, 0.0]];
    let vi_b = [[0.7, 0.4, 0.6], [0.3, 0.2, 0.1], [0.2, 0.0, 0.1]];
    let add = |v: &[[f32; 3]; 3], g: &[[f32; 3]; 3]| -> Vec<[f32; 3]> {
        (0..3)
            .map(|i| [v[i][0] + g[i][0], v[i][1] + g[i][1], v[i][2] + g[i][2]])
            .collect()
    };
    let (fa, fb) = (add(&vi_a, &glossy), add(&vi_b, &glossy));
    let (a, b) = view_dependent_predictions((&fa, &fb), (&vi_a, &vi_b));
    for i in 0..3 {
        for c in 0..3 {
            assert!(
                (a[i][c] - b[i][c]).abs() < 1e-6,
                "same glossy part: {a:?} vs {b:?}"
            );
            let want = 0.5 * (vi_a[i][c] + vi_b[i][c]) + glossy[i][c];
            assert!((a[i][c] - want).abs() < 1e-6);
        }
    }
    // A different view-dependent part still differs.
    let fb2 = add(&vi_b, &[[0.9, 0.1, 0.05], [0.0; 3], [1.0, 2.0, 3.0]]);
    let (a, b) = view_dependent_predictions((&fa, &fb2), (&vi_a, &vi_b));
    assert!((a[0][0] - b[0][0]).abs() > 0.6);
}

#[test]
fn split_keyframes_change_only_the_specular_selection_of_an_evaluation() {
    let fx = glossy_fixture();
    let p = params();
    let (k0, v0) = trace_keyframe(&fx.renderer, &cam_at(0), &fx.settings, SEED).unwrap();
    let (k1, v1) = trace_keyframe(&fx.renderer, &cam_at(4), &fx.settings, SEED).unwrap();
    let (cp, cj, cn) = (cam_at(1), cam_at(2), cam_at(3));
    let cams = Neighbours {
        camera: &cj,
        prev: Some(&cp),
        next: Some(&cn),
    };
    let plain = evaluate_segment(&fx.renderer, &k0, &k1, None, cams, &p).unwrap();
    let split = evaluate_segment(&fx.renderer, &k0, &k1, Some((&v0, &v1)), cams, &p).unwrap();
    assert!(plain.specular_tested && split.specular_tested);
    // The global measure compares the whole predictions either way.
    assert_eq!(split.counts.holes, plain.counts.holes);
    assert_eq!(split.counts.slow, plain.counts.slow);
    let again = evaluate_segment(&fx.renderer, &k0, &k1, Some((&v0, &v1)), cams, &p).unwrap();
    assert_eq!(again, split, "deterministic");
}

/// A 32×16 frame whose selected specular object is the rectangle x 4..28, y 3..13: both
/// predictions show the same view-dependent shading (plus independent noise) on its left half
/// (x < 16); on its right half the second one's highlight sits elsewhere.
/// (object, prediction a, prediction b, agree, adaptation frame)
type Predictions = (
    PixelMask,
    Vec<[f32; 3]>,
    Vec<[f32; 3]>,
    PixelMask,
    Vec<[f32; 3]>,
);

fn two_predictions() -> Predictions {
    let (w, h) = (32u32, 16u32);
    let object = PixelMask::from_fn(w, h, |x, y| (4..28).contains(&x) && (3..13).contains(&y));
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.08
    };
    let mut a = vec![[0.0f32; 3]; (w * h) as usize];
    let mut b = a.clone();
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let base = 0.2 + 0.01 * x as f32;
            let highlight = |cx: f32| (-((x as f32 - cx).powi(2)) / 4.0).exp() * 0.8;
            let (va, vb) = if x < 16 {
                (base, base)
            } else {
                (base + highlight(20.0), base + highlight(25.0))
            };
            a[i] = [va + noise(); 3];
            b[i] = [vb + noise(); 3];
        }
    }
    let agree = PixelMask::full(w, h);
    let adapt = vec![[0.5f32; 3]; (w * h) as usize];
    (object, a, b, agree, adapt)
}

#[test]
fn per_pixel_specular_traces_only_where_the_two_predictions_disagree() {
    let (object, a, b, agree, adapt) = two_predictions();
    let none = PixelMask::empty(32, 16);
    let mut p = MaskParams {
        specular_pixel_contrast: 0.05,
        ..MaskParams::default()
    };
    let traced = masks::specular_pixels_to_trace(&object, &a, &b, &agree, &none, &adapt, &p);
    let reach = (p.specular_pixel_window_px + p.specular_pixel_dilate_px) as usize;
    for i in object.indices() {
        let x = i % 32;
        if (18..28).contains(&x) {
            // Around both highlights: always traced.
            assert!(traced.get(i), "pixel ({x}, {}) not traced", i / 32);
        }
        if x + reach < 16 {
            // Agreeing half, away from the disagreeing one: warped despite the noise.
            assert!(!traced.get(i), "pixel ({x}, {}) traced", i / 32);
        }
    }
    assert!(traced.indices().all(|i| object.get(i)), "only the object");
    let half = object.count() / 2;
    assert!(
        traced.count() > half / 2 && traced.count() < half + 4 * 10 * reach,
        "{} of {} pixels traced",
        traced.count(),
        object.count()
    );

    // Where the two warps do not show the same surface, the pixel is traced.
    let mut partial = agree.clone();
    partial.set(5 * 32 + 6, false);
    let t = masks::specular_pixels_to_trace(&object, &a, &b, &partial, &none, &adapt, &p);
    assert!(t.get(5 * 32 + 6) && !traced.get(5 * 32 + 6));
    // … unless the one warp that covers it comes from a keyframe near enough to trust alone.
    let mut near = none.clone();
    near.set(5 * 32 + 6, true);
    let t = masks::specular_pixels_to_trace(&object, &a, &b, &partial, &near, &adapt, &p);
    assert_eq!(t, traced);

    // Threshold 0: the whole object (the paper's rule).
    p.specular_pixel_contrast = 0.0;
    let whole = masks::specular_pixels_to_trace(&object, &a, &b, &agree, &none, &adapt, &p);
    assert_eq!(whole, object);
}

#[test]
fn an_inbetween_traces_the_specular_pixels_whose_predictions_disagree() {
    let fx = glossy_fixture();
    let (n, j) = (4u32, 2u32);
    let (k0, v0) = trace_keyframe(&fx.renderer, &cam_at(0), &fx.settings, SEED).unwrap();
    let (k1, v1) = trace_keyframe(&fx.renderer, &cam_at(n), &fx.settings, SEED).unwrap();
    let (cp, cj, cn) = (cam_at(j - 1), cam_at(j), cam_at(j + 1));
    let cams = Neighbours {
        camera: &cj,
        prev: Some(&cp),
        next: Some(&cn),
    };
    let full = fx.renderer.render(&cj, &fx.settings, SEED).unwrap();
    let floor_id = full.object_id[(47 * 64 + 32) as usize];
    let assemble = |contrast: f64| {
        let mut p = params();
        p.masks.specular_pixel_contrast = contrast;
        assemble_inbetween_frame(
            &fx.renderer,
            &fx.settings,
            SEED,
            &k0,
            &k1,
            Some((&v0, &v1)),
            j,
            n,
            cams,
            &[floor_id],
            &p,
        )
        .unwrap()
    };
    let (whole, whole_stats) = assemble(0.0);
    let (refined, stats) = assemble(0.05);
    let (_, loose_stats) = assemble(100.0);
    assert_eq!(whole_stats.specular_warped, 0);
    // Every pixel keeps one reason; pixels of the object not traced for it are warped.
    for s in [&whole_stats, &stats, &loose_stats] {
        assert_eq!(s.counts.total(), 64 * 48);
        assert_eq!(s.counts.slow, whole_stats.counts.slow);
    }
    let object_px = |s: &FrameStats| s.counts.specular + s.specular_warped;
    assert!(
        object_px(&stats)
            <= whole_stats.counts.specular
                + whole_stats.counts.holes
                + whole_stats.counts.validation
    );
    assert!(
        stats.counts.specular < whole_stats.counts.specular && stats.specular_warped > 0,
        "{stats:?} vs {whole_stats:?}"
    );
    assert!(
        loose_stats.counts.specular <= stats.counts.specular,
        "{loose_stats:?}"
    );
    assert!(stats.ray_traced() < whole_stats.ray_traced());
    // Pixels outside the object, and the object's traced pixels, are the same in both.
    let differing = (0..full.pixel_count())
        .filter(|&i| whole.radiance[i] != refined.radiance[i])
        .count() as u64;
    assert!(
        differing <= stats.specular_warped,
        "{differing} pixels differ"
    );
    assert!(
        refined
            .radiance
            .iter()
            .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0))
    );
}

// ---- Reflection layers: view-dependent parts warped by the depth of what they reflect -------

#[test]
fn a_mirror_floor_reflects_the_wall_at_its_virtual_image() {
    // A mirror floor at y = 0 before a wall at z = −4: the wall's mirror image is the plane
    // z = −4 below the floor, so each floor pixel's reflection depth puts it there, on the
    // pixel's own ray.
    let mut b = SceneBuilder::new();
    let mirror = b.material(Material {
        base_color: [0.9, 0.9, 0.9],
        metallic: 1.0,
        roughness: 0.0,
        mirror: true,
        ..Default::default()
    });
    let wall = b.material(Material {
        base_color: [0.3, 0.5, 0.7],
        roughness: 0.9,
        ..Default::default()
    });
    b.mesh(
        "floor",
        mirror,
        quad(Vec3::ZERO, Vec3::X * 20.0, Vec3::NEG_Z * 8.0),
    );
    b.mesh(
        "wall",
        wall,
        quad(Vec3::new(0.0, 10.0, -4.0), Vec3::X * 20.0, Vec3::Y * 10.0),
    );
    let renderer = Renderer::new(Arc::new(b.build())).unwrap();
    let cam = camera(0.0);
    let item = renderer.item_buffer(&cam).unwrap();
    let depth = renderer.reflection_depth(&cam).unwrap();
    // Kept: the same camera again gives the same depths without tracing them again.
    assert!(Arc::ptr_eq(
        &depth,
        &renderer.reflection_depth(&cam).unwrap()
    ));
    let mut on_floor = 0;
    for (i, &d) in depth.iter().enumerate() {
        if item.material_class[i] != MaterialClass::Mirror {
            assert!(d.is_nan(), "pixel {i}: {d}");
            continue;
        }
        on_floor += 1;
        assert!(
            d.is_finite() && d > item.depth[i],
            "pixel {i}: {d} vs {}",
            item.depth[i]
        );
        let (x, y) = ((i % 64) as f64 + 0.5, (i / 64) as f64 + 0.5);
        let p = cam.unproject(x, y, f64::from(d));
        assert!(
            (p.z + 4.0).abs() < 1e-3 && p.y < 0.0,
            "pixel {i}: virtual point {p}"
        );
    }
    assert!(on_floor > 64 * 10, "{on_floor} floor pixels");
}

#[test]
fn a_warped_reflection_layer_predicts_the_moved_reflections_better_than_the_surface_warp() {
    // The glossy floor seen from 0.4 m to the side: its view-dependent part (reflections of
    // the wall, column and lamp) predicted by warping keyframe 0's by the floor's depth and by
    // the reflection depth, against the target's own.
    let fx = glossy_fixture();
    let settings = RenderSettings {
        spp: 64,
        ..RenderSettings::default()
    };
    let (k0, v0) = trace_keyframe(&fx.renderer, &cam_at(0), &settings, SEED).unwrap();
    let target = cam_at(8);
    let (t_full, t_vi) = fx.renderer.render_split(&target, &settings, SEED).unwrap();
    let floor_id = t_full.object_id[(47 * 64 + 32) as usize];
    let vd = |full: &Frame, vi: &Frame| -> Vec<[f32; 3]> {
        full.radiance
            .iter()
            .zip(&vi.radiance)
            .map(|(f, v)| [f[0] - v[0], f[1] - v[1], f[2] - v[2]])
            .collect()
    };
    let truth = vd(&t_full, &t_vi);
    let layer = reflection_layer(&fx.renderer, &k0, &v0, &[floor_id]).unwrap();
    let mut at_surface = layer.clone();
    at_surface.depth = k0
        .depth
        .iter()
        .zip(&layer.depth)
        .map(|(&d, &l)| if l.is_nan() { l } else { d })
        .collect();
    let warp = |f: &Frame| crate::warp::reproject::warp_frame(f, &target, &WarpParams::default());
    let (by_reflection, by_surface) = (warp(&layer), warp(&at_surface));
    let lum = |c: [f32; 3]| f64::from(crate::aqm::display::luminance(c));
    let (mut err_reflection, mut err_surface, mut n) = (0.0, 0.0, 0usize);
    for (i, &truth) in truth.iter().enumerate() {
        if t_full.object_id[i] != floor_id || by_reflection.holes.get(i) || by_surface.holes.get(i)
        {
            continue;
        }
        err_reflection += (lum(by_reflection.radiance[i]) - lum(truth)).abs();
        err_surface += (lum(by_surface.radiance[i]) - lum(truth)).abs();
        n += 1;
    }
    assert!(n > 500, "{n} comparable floor pixels");
    assert!(
        err_reflection < 0.5 * err_surface,
        "mean |ΔY| by reflection depth {} vs by surface depth {}",
        err_reflection / n as f64,
        err_surface / n as f64
    );
}
