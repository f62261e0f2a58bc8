//! Per-texel glTF materials against known answers: a normal map that encodes a known tilt
//! shades like a surface with that tilt (both tangent directions, so a flipped bitangent
//! fails); metalness and roughness read per texel; an emissive texture lights only where it is
//! bright; `MASK` coverage lets exactly the uncovered half of the shadow rays through, and
//! `BLEND` the transmitted fraction; camera rays see through a cut-out.

use std::f32::consts::FRAC_1_PI;
use std::sync::Arc;

use glam::{DVec3, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{
    AlphaMode, Material, Mesh, NormalTexture, PunctualLight, Scene, Texture, TextureRef,
};
use glimpse_worker::render::Renderer;
use glimpse_worker::render::scenes::{SceneBuilder, quad};

/// A `width`×`height` texture from a function of the texel (x, y) giving (rgb, alpha).
fn texture(width: u32, height: u32, f: impl Fn(u32, u32) -> ([f32; 3], f32)) -> Texture {
    let texels: Vec<([f32; 3], f32)> = (0..width * height)
        .map(|i| f(i % width, i / width))
        .collect();
    Texture {
        name: "test".into(),
        width,
        height,
        texels: texels.iter().map(|t| t.0).collect(),
        alpha: texels.iter().map(|t| t.1).collect(),
    }
}

/// A 4 m ground quad at y = 0 facing +y, u along +x and glTF v along +z (so the image's top,
/// the normal map's +Y, is towards −z), with MikkTSpace tangents.
fn ground() -> Mesh {
    let mut mesh = quad(
        Vec3::ZERO,
        Vec3::new(2.0, 0.0, 0.0),
        Vec3::new(0.0, 0.0, -2.0),
    );
    mesh.tangents = glimpse_common::tangents::generate(
        &mesh.positions,
        mesh.normals.as_deref(),
        mesh.uvs.as_deref().unwrap(),
        &mesh.indices,
    );
    mesh
}

/// The camera 1 m above the ground, looking straight down (image up = −z).
fn down(width: u32, height: u32) -> Camera {
    Camera::look_at(
        DVec3::new(0.0, 1.0, 0.0),
        DVec3::ZERO,
        DVec3::new(0.0, 0.0, -1.0),
        40.0,
        width,
        height,
    )
    .unwrap()
}

fn settings(spp: u32) -> RenderSettings {
    RenderSettings {
        spp,
        ..RenderSettings::default()
    }
}

fn mean(pixels: &[[f32; 3]]) -> Vec3 {
    pixels.iter().map(|p| Vec3::from(*p)).sum::<Vec3>() / pixels.len() as f32
}

/// The ground under a sun shining towards `-to_sun`, its material `m` and textures.
fn lit_ground(m: Material, textures: Vec<Texture>, to_sun: Vec3) -> Arc<Scene> {
    let mut b = SceneBuilder::new();
    let id = b.material(m);
    b.mesh("ground", id, ground());
    b.light(PunctualLight::Directional {
        direction: -to_sun.normalize(),
        irradiance: [1.0; 3],
    });
    let mut scene = b.build();
    scene.textures = textures;
    Arc::new(scene)
}

#[test]
fn a_normal_map_of_a_known_tilt_shades_like_the_tilted_surface() {
    let tilt = 35f32.to_radians();
    let to_sun = Vec3::new(0.4, 1.0, -0.7).normalize();
    let albedo = 0.6;
    // Tilted towards the tangent (+x), then towards the bitangent (image up: −z).
    for (local, world) in [
        (
            Vec3::new(tilt.sin(), 0.0, tilt.cos()),
            Vec3::new(tilt.sin(), tilt.cos(), 0.0),
        ),
        (
            Vec3::new(0.0, tilt.sin(), tilt.cos()),
            Vec3::new(0.0, tilt.cos(), -tilt.sin()),
        ),
        (
            Vec3::new(0.0, -tilt.sin(), tilt.cos()),
            Vec3::new(0.0, tilt.cos(), tilt.sin()),
        ),
    ] {
        let rgb = ((local + Vec3::ONE) * 0.5).to_array();
        let m = Material {
            base_color: [albedo; 3],
            normal_texture: Some(NormalTexture {
                texture: TextureRef::plain(0),
                scale: 1.0,
            }),
            ..Material::default()
        };
        let scene = lit_ground(m, vec![texture(2, 2, |_, _| (rgb, 1.0))], to_sun);
        let frame = Renderer::new(scene)
            .unwrap()
            .render(&down(8, 8), &settings(1), 1)
            .unwrap();
        let expected = albedo * FRAC_1_PI * world.dot(to_sun);
        let flat = albedo * FRAC_1_PI * Vec3::Y.dot(to_sun);
        let got = mean(&frame.radiance).x;
        eprintln!("tilt {local}: {got:.5} (tilted {expected:.5}, untilted {flat:.5})");
        assert!(
            (got - expected).abs() < 1e-3 * expected,
            "normal map {local}: radiance {got}, the tilted surface gives {expected}"
        );
    }
}

#[test]
fn metalness_and_roughness_are_read_per_texel() {
    // Left half of the texture: a rough dielectric (G = 1, B = 0); right half: a smooth
    // metal (G = 0.1, B = 1). Under a sun at the camera's back, the rough half is Lambertian
    // with the base colour, the metal half reflects the sun away from a camera looking
    // straight down, so it is much darker — but only if each texel is read.
    let to_sun = Vec3::new(0.0, 1.0, 0.6).normalize();
    let m = Material {
        base_color: [0.8; 3],
        metallic: 1.0,
        roughness: 1.0,
        metallic_roughness_texture: Some(TextureRef::plain(0)),
        ..Material::default()
    };
    // 64 texels across: the bilinear blend stays within a centimetre of the seam.
    let mr = texture(64, 1, |x, _| {
        if x < 32 {
            ([0.0, 1.0, 0.0], 1.0)
        } else {
            ([0.0, 0.1, 1.0], 1.0)
        }
    });
    let w = 32;
    let frame = Renderer::new(lit_ground(m, vec![mr], to_sun))
        .unwrap()
        .render(&down(w, w), &settings(4), 3)
        .unwrap();
    let half = |left: bool| -> Vec3 {
        let px: Vec<[f32; 3]> = (0..(w * w) as usize)
            .filter(|i| {
                let x = i % w as usize;
                // Stay clear of the bilinear blend at the seam and the wrap at the edges.
                if left {
                    (4..12).contains(&x)
                } else {
                    (20..28).contains(&x)
                }
            })
            .map(|i| frame.radiance[i])
            .collect();
        mean(&px)
    };
    let lambert = 0.8 * FRAC_1_PI * to_sun.y;
    let (rough, metal) = (half(true).x, half(false).x);
    eprintln!("rough half {rough:.4} (Lambert {lambert:.4}), metal half {metal:.4}");
    assert!(
        (rough - lambert).abs() < 0.02 * lambert,
        "rough half {rough}"
    );
    assert!(
        metal < 0.2 * lambert,
        "the metal half is a mirror-like metal: {metal}"
    );
}

#[test]
fn an_emissive_texture_emits_only_where_it_is_bright() {
    // Emissive factor 2, texture white on its left half, black on its right; no lights: what
    // the camera sees is the emission itself.
    let m = Material {
        base_color: [0.0; 3],
        emission: [2.0; 3],
        emissive_texture: Some(TextureRef::plain(0)),
        ..Material::default()
    };
    let tex = texture(64, 1, |x, _| {
        if x < 32 {
            ([1.0; 3], 1.0)
        } else {
            ([0.0; 3], 1.0)
        }
    });
    let mut b = SceneBuilder::new();
    let id = b.material(m);
    b.mesh("ground", id, ground());
    let mut scene = b.build();
    scene.textures = vec![tex];
    let w = 32usize;
    let frame = Renderer::new(Arc::new(scene))
        .unwrap()
        .render(&down(w as u32, w as u32), &settings(1), 1)
        .unwrap();
    // The quad spans ±2 m; the view at 1 m with 40° covers ±0.36 m: the centre of the
    // texture (u = 0.5 at x = 0) is in the middle of the frame. Bright left, dark right.
    let left = frame.radiance[(w / 2) * w + 2][0];
    let right = frame.radiance[(w / 2) * w + w - 3][0];
    assert!((left - 2.0).abs() < 1e-4, "left {left}");
    assert!(right.abs() < 1e-4, "right {right}");
}

/// The ground under an occluder 1 m above it (a 4 m quad facing down, material `occluder`,
/// textures `textures`), a sun straight overhead, and a camera between the two looking down.
fn shadowed_fraction(occluder: Material, textures: Vec<Texture>) -> f32 {
    let mut b = SceneBuilder::new();
    let ground_id = b.material(Material {
        base_color: [0.5; 3],
        ..Material::default()
    });
    let occluder_id = b.material(occluder);
    b.mesh("ground", ground_id, ground());
    b.mesh(
        "occluder",
        occluder_id,
        quad(
            Vec3::new(0.0, 2.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 2.0),
        ),
    );
    b.light(PunctualLight::Directional {
        direction: -Vec3::Y,
        irradiance: [1.0; 3],
    });
    let mut scene = b.build();
    scene.textures = textures;
    let frame = Renderer::new(Arc::new(scene))
        .unwrap()
        .render(&down(64, 64), &settings(4), 5)
        .unwrap();
    let unshadowed = 0.5 * FRAC_1_PI;
    mean(&frame.radiance).x / unshadowed
}

#[test]
fn mask_coverage_passes_exactly_the_uncovered_half_of_the_shadow_rays() {
    // A 64×64 checker of alpha 0 and 1 (small checks: 6 cm, many in view).
    let checker = || texture(64, 64, |x, y| ([1.0; 3], ((x + y) % 2) as f32));
    let tref = TextureRef {
        uv_transform: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        ..TextureRef::plain(0)
    };
    let occluder = |mode: AlphaMode| Material {
        base_color_texture: Some(tref),
        alpha_mode: mode,
        ..Material::default()
    };
    let masked = shadowed_fraction(occluder(AlphaMode::Mask { cutoff: 0.5 }), vec![checker()]);
    let opaque = shadowed_fraction(occluder(AlphaMode::Opaque), vec![checker()]);
    eprintln!("lit fraction: MASK {masked:.4}, OPAQUE {opaque:.4}");
    assert!((masked - 0.5).abs() < 0.02, "MASK lets {masked} through");
    assert!(opaque.abs() < 1e-6, "OPAQUE ignores alpha: {opaque}");
    // A cutoff above every texel's coverage removes the whole surface.
    let gone = shadowed_fraction(
        Material {
            alpha: 0.4,
            ..occluder(AlphaMode::Mask { cutoff: 0.5 })
        },
        vec![checker()],
    );
    assert!(
        (gone - 1.0).abs() < 1e-4,
        "coverage 0.4 < cutoff 0.5: {gone}"
    );
}

#[test]
fn blend_coverage_stops_its_fraction_of_rays_deterministically() {
    let occluder = Material {
        alpha: 0.3,
        alpha_mode: AlphaMode::Blend,
        ..Material::default()
    };
    let lit = shadowed_fraction(occluder.clone(), Vec::new());
    eprintln!("lit fraction under BLEND coverage 0.3: {lit:.4}");
    assert!((lit - 0.7).abs() < 0.02, "BLEND 0.3 lets {lit} through");
    assert_eq!(
        lit,
        shadowed_fraction(occluder, Vec::new()),
        "the same rays make the same decisions"
    );
}

#[test]
fn camera_rays_see_through_a_cut_out() {
    // A MASK quad in front of a glowing green wall; its left half has coverage 0. The wall
    // lights only the quad's back: its front is black where it is there.
    let mut b = SceneBuilder::new();
    let red = b.material(Material {
        base_color: [1.0, 0.0, 0.0],
        base_color_texture: Some(TextureRef::plain(0)),
        alpha_mode: AlphaMode::Mask { cutoff: 0.5 },
        ..Material::default()
    });
    let green = b.material(Material {
        emission: [0.0, 1.0, 0.0],
        ..Material::default()
    });
    let wall = |z: f32| quad(Vec3::new(0.0, 0.0, z), Vec3::X * 3.0, Vec3::Y * 3.0);
    b.mesh("cut-out", red, wall(-1.0));
    b.mesh("wall", green, wall(-2.0));
    let mut scene = b.build();
    scene.textures = vec![texture(64, 1, |x, _| ([1.0; 3], (x >= 32) as u32 as f32))];
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 60.0, 16, 16).unwrap();
    let frame = Renderer::new(Arc::new(scene))
        .unwrap()
        .render(&cam, &settings(1), 1)
        .unwrap();
    let (left, right) = (frame.radiance[8 * 16 + 2], frame.radiance[8 * 16 + 13]);
    assert_eq!(left, [0.0, 1.0, 0.0], "the wall shows through the cut-out");
    assert_eq!(right, [0.0; 3], "the covered half is there");
}

#[test]
fn a_clear_coat_over_white_in_a_white_furnace_returns_the_furnace() {
    // A white Lambertian ball under a clear coat in a uniform environment of radiance 1: the
    // coat reflects F of the light and passes 1 − F to the base, which returns all of it, so
    // a smooth (traced) coat shows exactly 1 and a rough (evaluated) one a little less (its
    // GGX lobe loses what multiple scattering would return). Without the coat's attenuation of
    // the base, the ball would glow (1 + F) at grazing angles.
    for (roughness, low) in [(0.0f32, 0.998f32), (0.7, 0.95)] {
        let mut b = SceneBuilder::new();
        let m = b.material(Material {
            base_color: [1.0; 3],
            clearcoat: 1.0,
            clearcoat_roughness: roughness,
            ..Material::default()
        });
        b.mesh(
            "ball",
            m,
            glimpse_worker::render::scenes::sphere(Vec3::ZERO, 1.0, 96, 48),
        );
        let scene = Arc::new(b.build());
        let cam = Camera::look_at(
            DVec3::new(0.0, 0.0, 4.0),
            DVec3::ZERO,
            DVec3::Y,
            30.0,
            32,
            32,
        )
        .unwrap();
        let frame = Renderer::new(scene)
            .unwrap()
            .render(
                &cam,
                &RenderSettings {
                    spp: 16,
                    environment: Some(Environment::Uniform([1.0; 3])),
                    ..RenderSettings::default()
                },
                9,
            )
            .unwrap();
        // The ball fills a disc of about 15 px radius; inside 12 px (up to ~53° incidence).
        // Its mean, because a cosine sample of the sky now and then falls just under a facet
        // of the tessellated ball and is lost (−1/16 of one pixel).
        let disc: Vec<[f32; 3]> = (0..32 * 32)
            .filter(|i| {
                let (x, y) = ((i % 32) as f32 - 15.5, (i / 32) as f32 - 15.5);
                x * x + y * y < 144.0
            })
            .map(|i| frame.radiance[i])
            .collect();
        let m = mean(&disc).x;
        eprintln!(
            "coat roughness {roughness}: mean radiance {m:.5} over {} px",
            disc.len()
        );
        assert!(
            m <= 1.0005,
            "coat roughness {roughness}: the ball outshines the furnace ({m})"
        );
        assert!(m >= low, "coat roughness {roughness}: {m} < {low}");
    }
}

/// A `KHR_materials_sheen` ball in a uniform environment of radiance 1, seen from `cos_o`
/// across a tilted plate: returns the plate's mean radiance.
fn sheen_plate(base: f32, sheen: f32, roughness: f32, cos_o: f32) -> f32 {
    let mut b = SceneBuilder::new();
    let m = b.material(Material {
        base_color: [base; 3],
        sheen_color: [sheen; 3],
        sheen_roughness: roughness,
        ..Material::default()
    });
    // A plate facing +Z, seen along a direction at `cos_o` to its normal from far away.
    b.mesh("plate", m, quad(Vec3::ZERO, Vec3::X * 50.0, Vec3::Y * 50.0));
    let scene = Arc::new(b.build());
    let theta = cos_o.acos();
    let from = DVec3::new(0.0, -(theta.sin() as f64), theta.cos() as f64) * 40.0;
    let cam = Camera::look_at(from, DVec3::ZERO, DVec3::Z, 2.0, 16, 16).unwrap();
    let frame = Renderer::new(scene)
        .unwrap()
        .render(
            &cam,
            &RenderSettings {
                spp: 64,
                environment: Some(Environment::Uniform([1.0; 3])),
                ..RenderSettings::default()
            },
            5,
        )
        .unwrap();
    mean(&frame.radiance).x
}

#[test]
fn a_sheen_reflects_its_albedo_and_keeps_a_white_furnace_white() {
    use glimpse_worker::render::sheen::albedo;
    for (roughness, cos_o) in [(0.8f32, 0.3f32), (0.5, 0.7), (0.3, 0.15)] {
        let alpha = roughness * roughness;
        // Over a black base, what the sheen lobe returns of a uniform sky is its directional
        // albedo (a quadrature of the extension's BRDF; here the renderer's own sampling
        // integrates it; 3 %: the table is bilinear) …
        let alone = sheen_plate(0.0, 1.0, roughness, cos_o);
        let e = albedo(cos_o, alpha);
        eprintln!("sheen r {roughness}, cos {cos_o}: {alone:.4} vs albedo {e:.4}");
        assert!(
            (alone - e).abs() < 0.03 * e.max(0.05),
            "r {roughness}, cos {cos_o}: {alone} vs {e}"
        );
        // … and over a white base the base keeps the rest: the furnace stays 1.
        let furnace = sheen_plate(1.0, 1.0, roughness, cos_o);
        assert!(
            (furnace - 1.0).abs() < 0.01,
            "r {roughness}, cos {cos_o}: furnace {furnace}"
        );
    }
}

/// The sheen colour texture multiplies the sheen per texel: where it is black there is no
/// sheen, where it is white the sheen is the factor's, bit for bit.
#[test]
fn the_sheen_colour_texture_is_read_per_texel() {
    let sheen = |textured: bool| Material {
        base_color: [0.0; 3],
        sheen_color: [0.9, 0.6, 0.3],
        sheen_roughness: 0.5,
        sheen_color_texture: textured.then(|| TextureRef::plain(0)),
        ..Material::default()
    };
    // Black on the left half of the image (u < 0.5), white on the right; fine enough that the
    // filtered edge stays within a pixel or two of the middle of the view.
    let halves = texture(256, 4, |x, _| {
        if x < 128 {
            ([0.0; 3], 1.0)
        } else {
            ([1.0; 3], 1.0)
        }
    });
    let grazing_sun = Vec3::new(0.3, 0.4, 1.0);
    let render = |scene: Arc<Scene>| {
        Renderer::new(scene)
            .unwrap()
            .render(&down(32, 32), &settings(4), 3)
            .unwrap()
    };
    let textured = render(lit_ground(sheen(true), vec![halves.clone()], grazing_sun));
    let plain = render(lit_ground(sheen(false), vec![halves], grazing_sun));
    for y in 4..28 {
        for x in 2..14 {
            assert_eq!(
                textured.radiance[y * 32 + x],
                [0.0; 3],
                "({x}, {y}) is black"
            );
        }
        for x in 18..30 {
            let (a, b) = (textured.radiance[y * 32 + x], plain.radiance[y * 32 + x]);
            assert!(b[0] > 0.0 && a == b, "({x}, {y}): {a:?} vs {b:?}");
        }
    }
}

/// The `KHR_materials_specular` textures (weight in alpha, colour in RGB) and the sheen
/// roughness texture (alpha) multiply their factors per texel: on the half of the ground where
/// the texture holds a value v, the frame equals, bit for bit, the frame of the same material
/// with the factor set to v and no texture; on the other half (v = 1) it equals the factor's.
#[test]
fn specular_and_sheen_roughness_textures_are_read_per_texel() {
    let srgb = |b: u8| glimpse_common::display::srgb_eotf(b as f32 / 255.0);
    let grazing_sun = Vec3::new(0.3, 0.4, 1.0);
    let render = |m: Material, textures: Vec<Texture>| {
        Renderer::new(lit_ground(m, textures, grazing_sun))
            .unwrap()
            .render(&down(32, 32), &settings(4), 3)
            .unwrap()
    };
    // A glossy black dielectric (its light is all the dielectric layer's), with a sheen.
    let base = Material {
        base_color: [0.0; 3],
        roughness: 0.4,
        gltf_brdf: true,
        sheen_color: [0.5; 3],
        sheen_roughness: 0.8,
        ..Material::default()
    };
    let v = 77.0 / 255.0;
    let yellow = [1.0, srgb(200), 0.0];
    // Left half (u < 0.5): the test value, right half: 1.
    let halves = |left: ([f32; 3], f32)| {
        texture(
            256,
            4,
            move |x, _| if x < 128 { left } else { ([1.0; 3], 1.0) },
        )
    };
    type Edit = fn(&mut Material, f32, [f32; 3]);
    type Case = (&'static str, ([f32; 3], f32), Edit, Edit);
    let cases: [Case; 3] = [
        (
            "specular weight",
            ([1.0; 3], v),
            |m, _, _| m.specular_texture = Some(TextureRef::plain(0)),
            |m, v, _| m.specular = v,
        ),
        (
            "specular colour",
            (yellow, 1.0),
            |m, _, _| m.specular_color_texture = Some(TextureRef::plain(0)),
            |m, _, c| m.specular_color = c,
        ),
        (
            "sheen roughness",
            ([1.0; 3], v),
            |m, _, _| {
                m.sheen_roughness = 1.0;
                m.sheen_roughness_texture = Some(TextureRef::plain(0));
            },
            |m, v, _| m.sheen_roughness = v,
        ),
    ];
    for (name, left, textured, factor) in cases {
        let mut with_texture = base.clone();
        textured(&mut with_texture, v, yellow);
        let mut with_factor = base.clone();
        factor(&mut with_factor, v, yellow);
        // The right half's factor: what the textured material has times 1.
        let mut with_one = with_texture.clone();
        with_one.specular_texture = None;
        with_one.specular_color_texture = None;
        with_one.sheen_roughness_texture = None;
        let t = render(with_texture, vec![halves(left)]);
        let (l, r) = (
            render(with_factor, Vec::new()),
            render(with_one, Vec::new()),
        );
        for y in 4..28 {
            for x in 2..14 {
                let i = y * 32 + x;
                assert_eq!(t.radiance[i], l.radiance[i], "{name}: ({x}, {y}) left");
                assert_ne!(t.radiance[i], r.radiance[i], "{name}: ({x}, {y}) differs");
            }
            for x in 18..30 {
                let i = y * 32 + x;
                assert_eq!(t.radiance[i], r.radiance[i], "{name}: ({x}, {y}) right");
            }
        }
    }
}

/// A clear coat with its own normal map of a known tilt (`clearcoatNormalTexture`) over a
/// black base reflects a sun as a coat tilted that way: each pixel's radiance is the coat lobe
/// (weight × Schlick(0.04) × GGX D·G2/(4 cos cos)) about the tilted normal, times the sun's
/// irradiance on the surface.
#[test]
fn a_clear_coat_follows_its_own_normal_map() {
    use glimpse_worker::render::material::{ggx_d, schlick, smith_g2};
    let tilt = 25f32.to_radians();
    let n_coat = Vec3::new(tilt.sin(), tilt.cos(), 0.0);
    // Near the mirror direction of a view from above about the tilted normal.
    let to_sun = Vec3::new(0.75, 0.66, 0.0).normalize();
    let local = Vec3::new(tilt.sin(), 0.0, tilt.cos()); // towards the tangent (+x)
    let rgb = ((local + Vec3::ONE) * 0.5).to_array();
    let m = Material {
        base_color: [0.0; 3],
        clearcoat: 1.0,
        clearcoat_roughness: 0.8, // evaluated, not traced: a closed form per pixel
        clearcoat_normal_texture: Some(NormalTexture {
            texture: TextureRef::plain(0),
            scale: 1.0,
        }),
        ..Material::default()
    };
    let scene = lit_ground(m, vec![texture(2, 2, |_, _| (rgb, 1.0))], to_sun);
    let cam = Camera::look_at(
        DVec3::new(0.0, 1.0, 0.0),
        DVec3::ZERO,
        DVec3::new(0.0, 0.0, -1.0),
        20.0,
        48,
        48,
    )
    .unwrap();
    let frame = Renderer::new(scene)
        .unwrap()
        .render(&cam, &settings(16), 1)
        .unwrap();
    let alpha = 0.8f32 * 0.8;
    let lobe = |n: Vec3, wo: Vec3| {
        let h = (wo + to_sun).normalize();
        let (co, ci) = (n.dot(wo), n.dot(to_sun));
        let reflectance = schlick(Vec3::splat(0.04), co).x;
        reflectance * ggx_d(n.dot(h), alpha) * smith_g2(co, ci, alpha) / (4.0 * co * ci)
            * Vec3::Y.dot(to_sun)
    };
    let (mut got, mut tilted, mut flat) = (0.0f64, 0.0f64, 0.0f64);
    for y in 0..48u32 {
        for x in 0..48u32 {
            let i = frame.index(x, y);
            let p = cam
                .unproject(x as f64 + 0.5, y as f64 + 0.5, frame.depth[i] as f64)
                .as_vec3();
            let wo = (Vec3::Y - p).normalize();
            got += frame.radiance[i][0] as f64;
            tilted += lobe(n_coat, wo) as f64;
            flat += lobe(Vec3::Y, wo) as f64;
        }
    }
    eprintln!("coat normal map: {got:.4} (tilted coat {tilted:.4}, untilted {flat:.4})");
    assert!(
        (got - tilted).abs() < 0.01 * tilted && (flat - tilted).abs() > 0.2 * tilted,
        "coat normal map: {got}, the tilted coat gives {tilted}, an untilted one {flat}"
    );
}
