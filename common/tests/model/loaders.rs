//! Scene loaders: every shared test scene, the exact values of known files, synthetic glTF
//! and OBJ files written here (hierarchy, transforms, lights, cameras, `.glb`, CRLF n-gons),
//! and bad input.

use std::path::{Path, PathBuf};

use glam::Vec3;
use glimpse_common::Error;
use glimpse_common::scene::{self, LoadOptions, PunctualLight, Scene};
use glimpse_common::shared_dir::shared_scenes_dir;
use serde_json::json;

fn load(path: &Path) -> glimpse_common::Result<Scene> {
    scene::load(path, &LoadOptions::default())
}

fn load_lit(path: &Path) -> Scene {
    scene::load(
        path,
        &LoadOptions {
            default_light: true,
            ..Default::default()
        },
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn scene_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            scene_files(&p, out);
        } else if matches!(
            p.extension().and_then(|e| e.to_str()),
            Some("gltf" | "glb" | "obj")
        ) {
            out.push(p);
        }
    }
}

/// Structural invariants every loaded scene must satisfy.
fn check_invariants(path: &Path, s: &Scene) {
    let name = path.display();
    assert!(s.triangle_count() > 0, "{name}: no triangles");
    assert!(s.has_lights(), "{name}: no lights");
    assert_eq!(s.digest.len(), 64, "{name}: digest {:?}", s.digest);
    assert_eq!(s.digest, s.compute_digest(), "{name}: stale digest");
    for (i, m) in s.meshes.iter().enumerate() {
        assert_eq!(
            m.object_id,
            i as u32 + 1,
            "{name}: object ids must be 1, 2, …"
        );
        assert!(
            (m.material as usize) < s.materials.len(),
            "{name}: material index"
        );
        assert!(
            m.positions.iter().all(|p| p.is_finite()),
            "{name}: non-finite position in {}",
            m.name
        );
        let n = m.positions.len() as u32;
        assert!(
            m.indices.iter().flatten().all(|&i| i < n),
            "{name}: index range"
        );
        if let Some(ns) = &m.normals {
            assert_eq!(ns.len(), m.positions.len());
            assert!(
                ns.iter().all(|v| (v.length() - 1.0).abs() < 1e-3),
                "{name}: normals must be unit"
            );
        }
        if let Some(uvs) = &m.uvs {
            assert_eq!(uvs.len(), m.positions.len());
        }
    }
    for m in &s.materials {
        if let Some(t) = &m.base_color_texture {
            let tex = &s.textures[t.texture as usize];
            assert_eq!(tex.texels.len(), (tex.width * tex.height) as usize);
            assert!(
                tex.texels
                    .iter()
                    .flatten()
                    .all(|v| v.is_finite() && *v >= 0.0)
            );
        }
    }
}

#[test]
fn every_shared_scene_loads() {
    let mut files = Vec::new();
    scene_files(&shared_scenes_dir(), &mut files);
    assert!(
        files.len() >= 16,
        "expected the shared scenes in {}, found {files:?}",
        shared_scenes_dir().display()
    );
    for path in &files {
        let scene = match load(path) {
            Ok(s) => s,
            Err(Error::Scene { message, .. }) if message.contains("no light") => {
                // Unlit assets: refused with that reason, and fine with the default light.
                let s = load_lit(path);
                assert!(
                    matches!(s.lights.last(), Some(PunctualLight::Directional { .. })),
                    "{}: the default light is a directional light",
                    path.display()
                );
                s
            }
            Err(e) => panic!("{}: {e}", path.display()),
        };
        check_invariants(path, &scene);
        eprintln!(
            "{}: {} meshes, {} triangles, {} materials, {} textures, {} lights, {} cameras",
            path.display(),
            scene.meshes.len(),
            scene.triangle_count(),
            scene.materials.len(),
            scene.textures.len(),
            scene.lights.len(),
            scene.cameras.len()
        );
    }
}

fn material<'a>(s: &'a Scene, name: &str) -> &'a glimpse_common::scene::Material {
    s.materials
        .iter()
        .find(|m| m.name == name)
        .unwrap_or_else(|| panic!("no material {name}"))
}

#[test]
fn cornell_box_original_light_and_albedos_are_exact() {
    let path = shared_scenes_dir().join("cornell-box-mcguire/CornellBox-Original.obj");
    let s = load(&path).unwrap();
    // 36 in the file; the two boxes' "bottom" faces repeat a side face's corners.
    assert_eq!(s.triangle_count(), 32);
    assert_eq!(material(&s, "light").emission, [17.0, 12.0, 4.0]);
    // It emits from its front (downwards), like pbrt's and Mitsuba's area lights.
    assert!(!material(&s, "light").double_sided);
    assert!(material(&s, "floor").double_sided);
    assert_eq!(material(&s, "leftWall").base_color, [0.63, 0.065, 0.05]);
    assert_eq!(material(&s, "rightWall").base_color, [0.14, 0.45, 0.091]);
    for white in ["floor", "ceiling", "backWall", "shortBox", "tallBox"] {
        assert_eq!(
            material(&s, white).base_color,
            [0.725, 0.71, 0.68],
            "{white}"
        );
        assert!(!material(&s, white).is_emissive());
    }
    // The light is a mesh of its own, so it is an area light.
    let light_mesh = s
        .meshes
        .iter()
        .find(|m| s.materials[m.material as usize].name == "light")
        .expect("a light mesh");
    assert_eq!(light_mesh.indices.len(), 2);
    assert!(s.lights.is_empty(), "no punctual lights were invented");
}

#[test]
fn cornell_mirror_glass_and_glossy_materials() {
    let dir = shared_scenes_dir().join("cornell-box-mcguire");
    let sphere = load(&dir.join("CornellBox-Sphere.obj")).unwrap();
    let mirror = material(&sphere, "leftSphere");
    assert!(mirror.mirror);
    assert_eq!(mirror.mirror_color, [0.95, 0.95, 0.95]);
    let glass = material(&sphere, "rightSphere");
    assert_eq!(glass.transmission, 1.0);
    assert_eq!(glass.ior, 2.5);
    assert_eq!(glass.transmission_color, [0.1, 0.1, 0.1]);
    assert!(!glass.mirror);
    assert_eq!(material(&sphere, "light").emission, [10.0, 10.0, 10.0]);

    let tall = material(
        &load(&dir.join("CornellBox-Mirror.obj")).unwrap(),
        "tallBox",
    )
    .clone();
    assert!(tall.mirror);

    let glossy = load(&dir.join("CornellBox-Glossy.obj")).unwrap();
    use glimpse_common::frame::MaterialClass;
    assert_eq!(material(&glossy, "floor").class(), MaterialClass::Glossy);
    assert_eq!(material(&glossy, "sphere").class(), MaterialClass::Glossy);
    assert_eq!(
        material(&glossy, "backWall").class(),
        MaterialClass::Diffuse
    );
}

#[test]
fn ambient_is_not_emission_in_the_measured_cornell_box() {
    let path = shared_scenes_dir().join("cornell-box-measured/cornell_box.obj");
    let err = load(&path).unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("no light") && text.contains("Ka 20 20 20") && text.contains("Ke"),
        "{text}"
    );
    assert!(text.contains("cornell_box.obj"), "{text}");
    let lit = load_lit(&path);
    assert_eq!(lit.lights.len(), 1);
    assert!(lit.materials.iter().all(|m| !m.is_emissive()));
    assert_eq!(lit.triangle_count(), 36);
}

#[test]
fn gltf_cameras_by_name_and_index() {
    let path = shared_scenes_dir().join("Cameras/glTF/Cameras.gltf");
    let s = load_lit(&path);
    assert_eq!(s.cameras.len(), 1, "the orthographic camera is skipped");
    let by_index = s.find_camera("0").expect("camera 0");
    let by_name = s.find_camera("camera0").expect("camera0");
    assert_eq!(by_index.name, by_name.name);
    assert!((by_index.yfov_deg - (0.7f32 as f64).to_degrees()).abs() < 1e-9);
    assert_eq!(by_index.aspect_ratio, Some(1.0));
    assert!((by_index.position - glam::DVec3::new(0.5, 0.5, 3.0)).length() < 1e-6);
    assert!(by_index.rotation.angle_between(glam::DQuat::IDENTITY) < 1e-9);
    assert!(s.find_camera("1").is_none());
    assert!(s.find_camera("nope").is_none());

    let t = load(&shared_scenes_dir().join("TransmissionTest/glTF/TransmissionTest.gltf")).unwrap();
    let cam = t
        .find_camera("render_camera")
        .expect("render_camera by name");
    assert!((cam.yfov_deg - (0.602_415_7f32 as f64).to_degrees()).abs() < 1e-6);
    assert!(t.materials.iter().any(|m| m.transmission == 1.0));
}

#[test]
fn emissive_strength_multiplies_the_emissive_factor() {
    let path = shared_scenes_dir().join("EmissiveStrengthTest/glTF/EmissiveStrengthTest.gltf");
    let s = load(&path).unwrap();
    let factor = [0.1f32, 0.5, 0.9];
    for strength in [1.0f32, 2.0, 4.0, 8.0, 16.0] {
        let m = material(&s, &format!("Emit{strength}"));
        assert_eq!(m.emission, factor.map(|f| f * strength), "Emit{strength}");
    }
    assert!(!material(&s, "FlatBackdrop").is_emissive());
    assert!(material(&s, "FlatBackdrop").base_color_texture.is_some());
}

// ---------------------------------------------------------------------------------------------
// Synthetic glTF

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A glTF document exercising hierarchy, transforms, primitive modes, lights, cameras and
/// materials, with its binary buffer.
fn synthetic_gltf() -> (serde_json::Value, Vec<u8>) {
    let s3 = 1.0 / 3f32.sqrt();
    let mut bin = Vec::new();
    bin.extend(f32s(&[0., 0., 0., 1., 0., 0., 0., 1., 0.])); // 0: tri positions, 36 B
    bin.extend(f32s(&[s3, s3, s3, s3, s3, s3, s3, s3, s3])); // 36: normals, 36 B
    bin.extend([0u8, 0, 1, 0, 2, 0, 0, 0]); // 72: u16 indices + pad, 8 B
    bin.extend(f32s(&[0., 0., 0., 1., 0., 0., 0., 1., 0., 1., 1., 0.])); // 80: strip, 48 B
    assert_eq!(bin.len(), 128);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let doc = json!({
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_lights_punctual", "KHR_materials_transmission",
                           "KHR_materials_ior", "KHR_materials_emissive_strength",
                           "EXT_made_up_for_this_test"],
        "scene": 0,
        "scenes": [{"nodes": [0, 2, 3, 4, 5, 6, 7, 8]}],
        "nodes": [
            {"name": "parent", "translation": [10, 0, 0], "scale": [2, 1, 1], "children": [1]},
            {"name": "child", "rotation": [0, 0, h, h], "mesh": 0},
            {"name": "mirrored", "scale": [-1, 1, 1], "mesh": 0},
            {"name": "strips", "mesh": 1},
            {"name": "cam-node", "translation": [0, 0, 5], "camera": 0},
            {"translation": [0, 0, 5], "camera": 1},
            {"translation": [0, 3, 0], "extensions": {"KHR_lights_punctual": {"light": 0}}},
            {"translation": [0, 4, 0], "rotation": [-h, 0, 0, h],
             "extensions": {"KHR_lights_punctual": {"light": 1}}},
            {"extensions": {"KHR_lights_punctual": {"light": 2}}}
        ],
        "cameras": [
            {"name": "overview", "type": "perspective",
             "perspective": {"yfov": 0.8, "aspectRatio": 1.5, "znear": 0.1}},
            {"type": "orthographic",
             "orthographic": {"xmag": 1, "ymag": 1, "znear": 0.1, "zfar": 10}}
        ],
        "extensions": {"KHR_lights_punctual": {"lights": [
            {"type": "point", "color": [1, 0.5, 0.25], "intensity": 683},
            {"type": "spot", "intensity": 1366, "spot": {"innerConeAngle": 0.2, "outerConeAngle": 0.5}},
            {"type": "directional", "intensity": 1366}
        ]}},
        "materials": [
            {"name": "chrome", "pbrMetallicRoughness":
                {"baseColorFactor": [0.9, 0.8, 0.7, 1], "metallicFactor": 1, "roughnessFactor": 0}},
            {"name": "glass", "pbrMetallicRoughness": {"metallicFactor": 0, "roughnessFactor": 0},
             "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1},
                            "KHR_materials_ior": {"ior": 1.33}}},
            {"name": "lamp", "emissiveFactor": [1, 0.5, 1],
             "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 5}}}
        ],
        "meshes": [
            {"name": "tri", "primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1},
                                             "indices": 2, "material": 0}]},
            {"name": "strip", "primitives": [
                {"attributes": {"POSITION": 3}, "mode": 5, "material": 1},
                {"attributes": {"POSITION": 3}, "mode": 0, "material": 2}
            ]}
        ],
        "buffers": [{"uri": "synthetic.bin", "byteLength": 128}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 36},
            {"buffer": 0, "byteOffset": 72, "byteLength": 6},
            {"buffer": 0, "byteOffset": 80, "byteLength": 48}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"},
            {"bufferView": 3, "componentType": 5126, "count": 4, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]}
        ]
    });
    (doc, bin)
}

fn write_gltf(dir: &Path, doc: &serde_json::Value, bin: &[u8]) -> PathBuf {
    std::fs::write(dir.join("synthetic.bin"), bin).unwrap();
    let path = dir.join("synthetic.gltf");
    std::fs::write(&path, serde_json::to_vec_pretty(doc).unwrap()).unwrap();
    path
}

fn write_glb(path: &Path, doc: &serde_json::Value, bin: &[u8]) {
    let mut doc = doc.clone();
    doc["buffers"][0].as_object_mut().unwrap().remove("uri");
    let mut json_chunk = serde_json::to_vec(&doc).unwrap();
    while !json_chunk.len().is_multiple_of(4) {
        json_chunk.push(b' ');
    }
    let mut bin_chunk = bin.to_vec();
    while !bin_chunk.len().is_multiple_of(4) {
        bin_chunk.push(0);
    }
    let total = 12 + 8 + json_chunk.len() + 8 + bin_chunk.len();
    let mut out = Vec::new();
    out.extend(b"glTF");
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((json_chunk.len() as u32).to_le_bytes());
    out.extend(b"JSON");
    out.extend(json_chunk);
    out.extend((bin_chunk.len() as u32).to_le_bytes());
    out.extend(b"BIN\0");
    out.extend(bin_chunk);
    std::fs::write(path, out).unwrap();
}

fn close(a: Vec3, b: Vec3) -> bool {
    (a - b).length() < 1e-5
}

#[test]
fn gltf_hierarchy_transforms_primitives_lights_and_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();
    let s = load(&write_gltf(dir.path(), &doc, &bin)).unwrap();

    // Meshes: the child triangle, the mirrored triangle, the strip (points skipped).
    assert_eq!(s.meshes.len(), 3);
    assert_eq!(
        s.meshes.iter().map(|m| m.object_id).collect::<Vec<_>>(),
        [1, 2, 3]
    );
    // parent (T 10,0,0 · S 2,1,1) · child (R 90° about z).
    let child = &s.meshes[0];
    assert!(close(child.positions[0], Vec3::new(10.0, 0.0, 0.0)));
    assert!(close(child.positions[1], Vec3::new(10.0, 1.0, 0.0)));
    assert!(close(child.positions[2], Vec3::new(8.0, 0.0, 0.0)));
    // Normal (1,1,1)/√3 → rotated (-1,1,1) → inverse-transpose of the x-scale halves x.
    let expected = Vec3::new(-0.5, 1.0, 1.0).normalize();
    assert!(close(child.normals.as_ref().unwrap()[0], expected));

    // Mirroring flips the winding so the face keeps facing +z.
    let m = &s.meshes[1];
    let [a, b, c] = m.indices[0].map(|i| m.positions[i as usize]);
    assert!((b - a).cross(c - a).z > 0.0);
    assert!(close(m.positions[1], Vec3::new(-1.0, 0.0, 0.0)));

    // The strip became two triangles covering the unit square.
    let strip = &s.meshes[2];
    assert_eq!(strip.indices.len(), 2);
    let area: f32 = strip
        .indices
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| strip.positions[i as usize]);
            0.5 * (b - a).cross(c - a).length()
        })
        .sum();
    assert!((area - 1.0).abs() < 1e-6);

    // Materials: metallic 1 + roughness 0 is a mirror; transmission + ior; the lamp's
    // emission belongs to the skipped points primitive, so no material for it was needed.
    let chrome = &s.materials[child.material as usize];
    assert!(chrome.mirror);
    assert_eq!(chrome.mirror_color, [0.9, 0.8, 0.7]);
    let glass = &s.materials[strip.material as usize];
    assert_eq!((glass.transmission, glass.ior), (1.0, 1.33));
    assert!(!glass.mirror);
    assert!(s.materials.iter().all(|m| m.name != "lamp"));

    // Lights, photometric → radiometric at 683 lm/W.
    assert_eq!(s.lights.len(), 3);
    match &s.lights[0] {
        PunctualLight::Point {
            position,
            intensity,
            range,
        } => {
            assert!(close(*position, Vec3::new(0.0, 3.0, 0.0)));
            assert_eq!(*intensity, [1.0, 0.5, 0.25]);
            assert_eq!(*range, None);
        }
        other => panic!("{other:?}"),
    }
    match &s.lights[1] {
        PunctualLight::Spot {
            position,
            direction,
            intensity,
            inner_cone_rad,
            outer_cone_rad,
            ..
        } => {
            assert!(close(*position, Vec3::new(0.0, 4.0, 0.0)));
            assert!(close(*direction, Vec3::NEG_Y), "{direction}");
            assert_eq!(*intensity, [2.0; 3]);
            assert_eq!((*inner_cone_rad, *outer_cone_rad), (0.2, 0.5));
        }
        other => panic!("{other:?}"),
    }
    match &s.lights[2] {
        PunctualLight::Directional {
            direction,
            irradiance,
        } => {
            assert!(close(*direction, Vec3::NEG_Z));
            assert_eq!(*irradiance, [2.0; 3]);
        }
        other => panic!("{other:?}"),
    }

    // Cameras: the perspective one by name and index, the orthographic one skipped.
    assert_eq!(s.cameras.len(), 1);
    let cam = s.find_camera("overview").unwrap();
    assert_eq!(s.find_camera("0").unwrap().name, "overview");
    assert!((cam.yfov_deg - (0.8f32 as f64).to_degrees()).abs() < 1e-9);
    assert_eq!(cam.aspect_ratio, Some(1.5));
    assert!((cam.position - glam::DVec3::new(0.0, 0.0, 5.0)).length() < 1e-9);
    let camera = cam.to_camera(30, 20);
    assert!((camera.forward() - glam::DVec3::NEG_Z).length() < 1e-9);

    // The same content as .glb gives the same digest; other content another digest.
    let glb = dir.path().join("synthetic.glb");
    write_glb(&glb, &doc, &bin);
    let from_glb = load(&glb).unwrap();
    assert_eq!(from_glb.digest, s.digest);
    let mut changed = s.clone();
    changed.materials[0].base_color[0] = 0.5;
    assert_ne!(changed.compute_digest(), s.digest);
    // Every material parameter that changes pixels changes the digest (and so the cache keys).
    let edits: [fn(&mut glimpse_common::scene::Material); 8] = [
        |m| m.thin_walled = !m.thin_walled,
        |m| m.attenuation[2] += 1.0,
        |m| m.sheen_color[0] += 0.5,
        |m| m.sheen_roughness += 0.5,
        |m| m.sheen_color_texture = Some(glimpse_common::scene::TextureRef::plain(0)),
        |m| m.sheen_roughness_texture = Some(glimpse_common::scene::TextureRef::plain(0)),
        |m| m.specular_texture = Some(glimpse_common::scene::TextureRef::plain(0)),
        |m| m.specular_color_texture = Some(glimpse_common::scene::TextureRef::plain(0)),
    ];
    for edit in edits {
        let mut changed = s.clone();
        edit(&mut changed.materials[0]);
        assert_ne!(changed.compute_digest(), s.digest);
    }
}

#[test]
fn gltf_without_lights_needs_the_default_light() {
    let dir = tempfile::tempdir().unwrap();
    let (mut doc, bin) = synthetic_gltf();
    let nodes = doc["scenes"][0]["nodes"].as_array_mut().unwrap();
    nodes.retain(|n| n.as_u64().unwrap() < 6); // drop the light nodes
    let path = write_gltf(dir.path(), &doc, &bin);
    let err = load(&path).unwrap_err();
    assert!(
        matches!(&err, Error::Scene { message, .. } if message.contains("no light")),
        "{err}"
    );
    let lit = load_lit(&path);
    // The default light travels along the first scene camera's view direction.
    match lit.lights.as_slice() {
        [PunctualLight::Directional { direction, .. }] => {
            assert!(close(*direction, Vec3::NEG_Z))
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn malformed_gltf_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();

    let garbage = dir.path().join("garbage.gltf");
    std::fs::write(&garbage, b"{ this is not json").unwrap();
    let err = load(&garbage).unwrap_err();
    assert!(
        matches!(err, Error::Scene { ref path, .. } if path == &garbage),
        "{err}"
    );

    let empty_glb = dir.path().join("empty.glb");
    std::fs::write(&empty_glb, b"glTF").unwrap();
    assert!(matches!(load(&empty_glb), Err(Error::Scene { .. })));

    // A buffer shorter than it claims.
    let short = dir.path().join("short");
    std::fs::create_dir(&short).unwrap();
    let path = write_gltf(&short, &doc, &bin[..100]);
    let err = load(&path).unwrap_err();
    assert!(matches!(err, Error::Scene { .. }), "{err}");

    // An index past the end of the vertex array.
    let bad_index = dir.path().join("bad_index");
    std::fs::create_dir(&bad_index).unwrap();
    let mut bin2 = bin.clone();
    bin2[74] = 9; // second index → 9 (only 3 vertices)
    let path = write_gltf(&bad_index, &doc, &bin2);
    let err = load(&path).unwrap_err().to_string();
    assert!(
        err.contains("out of range") && err.contains("synthetic.gltf"),
        "{err}"
    );

    // A reference to a missing accessor.
    let dangling = dir.path().join("dangling");
    std::fs::create_dir(&dangling).unwrap();
    let mut doc2 = doc.clone();
    doc2["meshes"][0]["primitives"][0]["indices"] = json!(42);
    let path = write_gltf(&dangling, &doc2, &bin);
    assert!(matches!(load(&path), Err(Error::Scene { .. })));

    // A required extension we do not know.
    let required = dir.path().join("required");
    std::fs::create_dir(&required).unwrap();
    let mut doc3 = doc.clone();
    doc3["extensionsRequired"] = json!(["EXT_made_up_for_this_test"]);
    let path = write_gltf(&required, &doc3, &bin);
    let err = load(&path).unwrap_err().to_string();
    assert!(err.contains("EXT_made_up_for_this_test"), "{err}");
}

#[test]
fn absurdly_deep_hierarchies_are_refused_without_overflowing_the_stack() {
    let dir = tempfile::tempdir().unwrap();
    let (mut doc, bin) = synthetic_gltf();
    let chain = 5000;
    let mut nodes: Vec<serde_json::Value> = (0..chain)
        .map(|i| json!({"children": [i + 1], "translation": [0.001, 0, 0]}))
        .collect();
    nodes.push(json!({"mesh": 0}));
    doc["nodes"] = json!(nodes);
    doc["scenes"] = json!([{"nodes": [0]}]);
    doc.as_object_mut().unwrap().remove("cameras");
    let path = write_gltf(dir.path(), &doc, &bin);
    let err = load_lit_result(&path).unwrap_err().to_string();
    assert!(err.contains("deeper than"), "{err}");
}

#[test]
fn missing_files_are_io_errors_with_the_path() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["nope.gltf", "nope.glb", "nope.obj"] {
        let path = dir.path().join(name);
        match load(&path) {
            Err(Error::Io { path: p, .. }) => assert_eq!(p, path),
            other => panic!("{name}: {other:?}"),
        }
    }
    let ply = dir.path().join("model.ply");
    std::fs::write(&ply, b"ply").unwrap();
    assert!(
        load(&ply)
            .unwrap_err()
            .to_string()
            .contains("unknown scene format")
    );
}

// ---------------------------------------------------------------------------------------------
// OBJ

fn crlf(lines: &[&str]) -> String {
    lines.iter().map(|l| format!("{l}\r\n")).collect()
}

#[test]
fn crlf_obj_with_quads_and_ngons_triangulates() {
    let dir = tempfile::tempdir().unwrap();
    let obj = crlf(&[
        "# quads and n-gons, CRLF",
        "mtllib shapes.mtl",
        "o quad",
        "v 0 0 0",
        "v 2 0 0",
        "v 2 1 0",
        "v 0 1 0",
        "usemtl lamp",
        "f 1 2 3 4",
        "o pentagon",
        "v 0 0 1",
        "v 1 0 1",
        "v 1.5 1 1",
        "v 0.5 2 1",
        "v -0.5 1 1",
        "usemtl matte",
        "f 5 6 7 8 9",
        "o hexagon",
        "v 0 0 2",
        "v 1 0 2",
        "v 1.5 0.866 2",
        "v 1 1.732 2",
        "v 0 1.732 2",
        "v -0.5 0.866 2",
        "usemtl mirror",
        "f -6 -5 -4 -3 -2 -1",
    ]);
    let mtl = crlf(&[
        "newmtl lamp",
        "Kd 0.5 0.5 0.5",
        "Ke 3 2 1",
        "newmtl matte",
        "Kd 0.2 0.4 0.6",
        "newmtl mirror",
        "Ks 0.9 0.9 0.9",
        "illum 5",
    ]);
    std::fs::write(dir.path().join("shapes.obj"), obj).unwrap();
    std::fs::write(dir.path().join("shapes.mtl"), mtl).unwrap();
    let s = load(&dir.path().join("shapes.obj")).unwrap();

    let counts: Vec<usize> = s.meshes.iter().map(|m| m.indices.len()).collect();
    assert_eq!(counts, [2, 3, 4]);
    let names: Vec<&str> = s.meshes.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, ["quad", "pentagon", "hexagon"]);
    // Triangle areas sum to the polygon areas (shoelace), and every triangle is proper.
    let polygon_area = |m: &glimpse_common::scene::Mesh| -> f32 {
        m.indices
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.positions[i as usize]);
                let area = 0.5 * (b - a).cross(c - a).length();
                assert!(area > 1e-4);
                assert!((b - a).cross(c - a).z > 0.0, "winding kept");
                area
            })
            .sum()
    };
    assert!((polygon_area(&s.meshes[0]) - 2.0).abs() < 1e-5);
    assert!((polygon_area(&s.meshes[1]) - 2.5).abs() < 1e-5);
    assert!((polygon_area(&s.meshes[2]) - 2.598).abs() < 1e-3);

    let lamp = &s.materials[s.meshes[0].material as usize];
    assert_eq!(lamp.emission, [3.0, 2.0, 1.0]);
    assert_eq!(
        s.materials[s.meshes[1].material as usize].base_color,
        [0.2, 0.4, 0.6]
    );
    assert!(s.materials[s.meshes[2].material as usize].mirror);
    assert!(s.has_lights());
}

#[test]
fn a_face_written_twice_is_loaded_once() {
    let dir = tempfile::tempdir().unwrap();
    let obj = [
        "o wall",
        "v 0 0 0",
        "v 1 0 0",
        "v 1 1 0",
        "v 0 1 0",
        "v 0 0 0",
        "f 1 2 3 4",
        // The same corners again, as new vertices and rotated; then a real second face.
        "f 5 3 4",
        "f 2 3 1",
        "v 2 0 0",
        "f 2 6 3",
    ]
    .join("\n");
    std::fs::write(dir.path().join("twice.obj"), obj).unwrap();
    let s = scene::load(
        &dir.path().join("twice.obj"),
        &LoadOptions {
            default_light: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(s.meshes[0].indices.len(), 3, "{:?}", s.meshes[0].indices);
}

#[test]
fn obj_with_a_missing_mtl_still_loads_with_the_default_material() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nomtl.obj");
    std::fs::write(
        &path,
        "mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl whatever\nf 1 2 3\n",
    )
    .unwrap();
    let err = load(&path).unwrap_err();
    assert!(err.to_string().contains("no light"), "{err}");
    let s = load_lit(&path);
    assert_eq!(s.materials.len(), 1);
    assert_eq!(s.materials[0].name, "default");
    assert_eq!(s.triangle_count(), 1);
}

#[test]
fn malformed_obj_is_an_error_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let bad_number = dir.path().join("bad_number.obj");
    std::fs::write(&bad_number, "v 0 0 0\nv 1 0 0\nv 0 x 0\nf 1 2 3\n").unwrap();
    let err = load(&bad_number).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, Error::Scene { .. }));
    assert!(
        text.contains("bad_number.obj") && text.contains("line 3"),
        "{text}"
    );

    let bad_face = dir.path().join("bad_face.obj");
    std::fs::write(&bad_face, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n").unwrap();
    let text = load(&bad_face).unwrap_err().to_string();
    assert!(text.contains("line 4"), "{text}");

    let empty = dir.path().join("empty.obj");
    std::fs::write(&empty, "# nothing here\n").unwrap();
    let text = load(&empty).unwrap_err().to_string();
    assert!(text.contains("no triangles"), "{text}");

    let binary = dir.path().join("binary.obj");
    std::fs::write(&binary, [0u8, 159, 146, 150, 255, 10, 1, 2]).unwrap();
    assert!(load(&binary).is_err());
}

#[test]
fn mutated_gltf_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();
    // (JSON pointer, new value, must the load fail?)
    let mutations: Vec<(&str, serde_json::Value, bool)> = vec![
        ("/accessors/0/count", json!(1000), true),
        ("/accessors/2/count", json!(1000), true),
        ("/accessors/0/byteOffset", json!(30), true),
        ("/accessors/0/componentType", json!(5121), true),
        ("/accessors/0/type", json!("VEC2"), true),
        ("/accessors/2/componentType", json!(5126), true),
        ("/bufferViews/0/byteLength", json!(10_000), true),
        ("/bufferViews/0/byteOffset", json!(120), true),
        ("/bufferViews/0/byteStride", json!(64), true),
        ("/nodes/0/children", json!([0]), true),
        ("/nodes/1/children", json!([0]), true),
        ("/nodes/3/children", json!([1]), true), // a second parent for node 1
        (
            "/materials/0/pbrMetallicRoughness/baseColorTexture",
            json!({"index": 0}),
            true,
        ),
        ("/meshes/0/primitives/0/mode", json!(9), true),
        ("/scene", json!(5), true),
        // Survivable: the node's mesh is skipped, the camera or light is skipped.
        ("/nodes/0/scale", json!([0, 0, 0]), false),
        (
            "/nodes/0/matrix",
            json!([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]),
            false,
        ),
        ("/cameras/0/perspective/yfov", json!(0), false),
        (
            "/extensions/KHR_lights_punctual/lights/0/intensity",
            json!(-5),
            false,
        ),
    ];
    for (i, (pointer, value, must_fail)) in mutations.iter().enumerate() {
        let mut d = doc.clone();
        match d.pointer_mut(pointer) {
            Some(slot) => *slot = value.clone(),
            None => {
                let (parent, key) = pointer.rsplit_once('/').unwrap();
                d.pointer_mut(parent).unwrap()[key] = value.clone();
            }
        }
        let sub = dir.path().join(format!("m{i}"));
        std::fs::create_dir(&sub).unwrap();
        let path = write_gltf(&sub, &d, &bin);
        let outcome = std::panic::catch_unwind(|| load_lit_result(&path));
        match outcome {
            Ok(Ok(s)) => {
                assert!(!must_fail, "{pointer} = {value}: loaded");
                check_invariants(&path, &s);
            }
            Ok(Err(e)) => {
                assert!(*must_fail, "{pointer} = {value}: {e}");
                assert!(matches!(e, Error::Scene { .. }), "{e}");
            }
            Err(_) => panic!("{pointer} = {value}: the loader panicked"),
        }
    }
    // Every byte of the buffer overwritten in turn.
    for at in (0..bin.len()).step_by(3) {
        let mut b = bin.clone();
        b[at] = 0xff;
        let sub = dir.path().join(format!("b{at}"));
        std::fs::create_dir(&sub).unwrap();
        let path = write_gltf(&sub, &doc, &b);
        if let Ok(s) = load_lit_result(&path) {
            check_invariants(&path, &s);
        }
    }
}

fn load_lit_result(path: &Path) -> glimpse_common::Result<Scene> {
    scene::load(
        path,
        &LoadOptions {
            default_light: true,
            ..Default::default()
        },
    )
}

fn write_png(path: &Path, pixels: &[[u8; 3]], width: u32) {
    let height = pixels.len() as u32 / width;
    let img = image::RgbImage::from_raw(width, height, pixels.concat()).unwrap();
    img.save(path).unwrap();
}

#[test]
fn textures_are_decoded_to_linear_rgb_with_their_transform() {
    let dir = tempfile::tempdir().unwrap();
    write_png(
        &dir.path().join("two.png"),
        &[[128, 0, 255], [255, 255, 255]],
        2,
    );
    let (mut doc, mut bin) = synthetic_gltf();
    // TEXCOORD_0 for the triangle.
    bin.extend(f32s(&[0.0, 0.0, 1.0, 0.0, 0.0, 1.0]));
    doc["buffers"][0]["byteLength"] = json!(bin.len());
    doc["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(json!({"buffer": 0, "byteOffset": 128, "byteLength": 24}));
    doc["accessors"]
        .as_array_mut()
        .unwrap()
        .push(json!({"bufferView": 4, "componentType": 5126, "count": 3, "type": "VEC2"}));
    doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = json!(4);
    doc["images"] = json!([{"uri": "two.png"}]);
    doc["textures"] = json!([{"source": 0}]);
    doc["extensionsUsed"]
        .as_array_mut()
        .unwrap()
        .push(json!("KHR_texture_transform"));
    doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = json!({
        "index": 0,
        "extensions": {"KHR_texture_transform": {"offset": [0.5, 0.25], "scale": [2, 3]}}
    });
    let s = load(&write_gltf(dir.path(), &doc, &bin)).unwrap();
    let m = &s.materials[s.meshes[0].material as usize];
    let t = m.base_color_texture.expect("a base colour texture");
    assert_eq!(t.uv_transform, [[2.0, 0.0, 0.5], [0.0, 3.0, 0.25]]);
    let tex = &s.textures[t.texture as usize];
    assert_eq!((tex.width, tex.height), (2, 1));
    let srgb = |v: f32| glimpse_common::display::srgb_eotf(v / 255.0);
    assert_eq!(tex.texels[0], [srgb(128.0), 0.0, 1.0]);
    assert_eq!(tex.texels[1], [1.0; 3]);
    assert!((tex.texels[0][0] - 0.2158605).abs() < 1e-5);
    assert_eq!(
        s.meshes[0].uvs.as_deref().unwrap()[1],
        glam::Vec2::new(1.0, 0.0)
    );

    // OBJ: map_Kd, and v flipped to the glTF convention.
    std::fs::write(
        dir.path().join("tex.obj"),
        "mtllib tex.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl t\nf 1/1 2/2 3/3\n",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("tex.mtl"),
        "newmtl t\nKd 1 1 1\nKe 1 1 1\nmap_Kd two.png\n",
    )
    .unwrap();
    let s = load(&dir.path().join("tex.obj")).unwrap();
    let t = s.materials[0].base_color_texture.expect("map_Kd");
    assert_eq!(
        s.textures[t.texture as usize].texels[0],
        [srgb(128.0), 0.0, 1.0]
    );
    let uvs = s.meshes[0].uvs.as_deref().unwrap();
    assert_eq!(uvs[0], glam::Vec2::new(0.0, 1.0));
    assert_eq!(uvs[2], glam::Vec2::new(0.0, 0.0));
}

#[test]
fn gltf_animation_is_bound_to_the_baked_meshes() {
    use glimpse_common::gltf_loader::load_with_animation;
    let opts = LoadOptions {
        default_light: true,
        ..Default::default()
    };
    let path = shared_scenes_dir().join("BoxAnimated/glTF/BoxAnimated.gltf");
    let (scene, anim) = load_with_animation(&path, &opts).unwrap();
    assert!(!anim.is_static());
    anim.validate(&scene).unwrap();
    assert_eq!(anim.meshes.len(), scene.meshes.len());
    assert_ne!(
        scene.digest,
        load_lit(&path).digest,
        "the animation is part of the digest"
    );
    // One box (the inner one) rises by 2.52 over the clip; the other never moves.
    let centroid_y = |s: &Scene, m: usize| {
        let p = &s.meshes[m].positions;
        p.iter().map(|v| v.y).sum::<f32>() / p.len() as f32
    };
    let mut ranges = vec![(f32::INFINITY, f32::NEG_INFINITY); scene.meshes.len()];
    for k in 0..=75 {
        let posed = anim.pose_scene(&scene, k as f32 * 0.05);
        for (m, r) in ranges.iter_mut().enumerate() {
            let y = centroid_y(&posed, m);
            *r = (r.0.min(y), r.1.max(y));
        }
    }
    // A still load is the animation's pose at time 0.
    let still = load_lit(&path);
    let at_zero = anim.pose_scene(&scene, 0.0);
    for (a, b) in still.meshes.iter().zip(&at_zero.meshes) {
        for (p, q) in a.positions.iter().zip(&b.positions) {
            assert!(close(*p, *q), "{}: {p} vs {q}", a.name);
        }
    }
    let mut rises: Vec<f32> = ranges.iter().map(|r| r.1 - r.0).collect();
    rises.sort_by(f32::total_cmp);
    assert!(
        rises[0] < 1e-4 && (rises[1] - 2.52).abs() < 0.05,
        "{rises:?}"
    );

    // A file without animations gives an empty one and the plain digest.
    let cams = shared_scenes_dir().join("Cameras/glTF/Cameras.gltf");
    let (scene, anim) = load_with_animation(&cams, &opts).unwrap();
    assert!(anim.nodes.is_empty() && anim.is_static());
    assert_eq!(scene.digest, load_lit(&cams).digest);
}

/// Collects what `tracing` logs while a closure runs.
fn captured_logs(f: impl FnOnce()) -> String {
    #[derive(Clone, Default)]
    struct Buffer(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
    impl std::io::Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buffer = Buffer::default();
    let writer = buffer.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .with_max_level(tracing::Level::WARN)
        .finish();
    tracing::subscriber::with_default(subscriber, f);
    String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap()
}

#[test]
fn ignored_features_are_warned_about_not_silent() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();
    let path = write_gltf(dir.path(), &doc, &bin);
    let logs = captured_logs(|| {
        load(&path).unwrap();
    });
    assert!(logs.contains("WARN"), "{logs}");
    assert!(
        logs.contains("EXT_made_up_for_this_test"),
        "unknown extension: {logs}"
    );
    assert!(logs.contains("orthographic"), "skipped camera: {logs}");
    assert!(logs.contains("Points"), "skipped points primitive: {logs}");

    let measured = shared_scenes_dir().join("cornell-box-measured/cornell_box.obj");
    let logs = captured_logs(|| {
        load_lit(&measured);
    });
    assert!(logs.contains("Ka 20 20 20"), "{logs}");
    assert!(logs.contains("default directional headlight"), "{logs}");

    let nomtl = dir.path().join("nomtl.obj");
    std::fs::write(
        &nomtl,
        "mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    )
    .unwrap();
    let logs = captured_logs(|| {
        load_lit(&nomtl);
    });
    assert!(logs.contains("MTL"), "{logs}");
}

/// A message about a refused reference: names it, says refused, shows nothing of the target.
fn assert_refused(err: &str, reference: &str) {
    assert!(err.contains(reference), "the reference is not named: {err}");
    assert!(err.contains("refused"), "{err}");
    assert!(
        !err.contains("root:"),
        "the message shows the target's bytes: {err}"
    );
}

#[test]
fn gltf_references_outside_the_scene_folder_and_special_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();
    let outside_bin = dir.path().join("outside.bin");
    std::fs::write(&outside_bin, &bin).unwrap();
    let cases = [
        "/etc/passwd".to_string(),
        "file:///etc/passwd".to_string(),
        "../outside.bin".to_string(),
        outside_bin.display().to_string(),
        "/dev/zero".to_string(),
        "http://example.com/x.bin".to_string(),
    ];
    for (i, uri) in cases.iter().enumerate() {
        let scene_dir = dir.path().join(format!("case{i}"));
        std::fs::create_dir(&scene_dir).unwrap();
        let mut doc = doc.clone();
        doc["buffers"][0]["uri"] = json!(uri);
        let path = write_gltf(&scene_dir, &doc, &bin);
        let err = load(&path).unwrap_err().to_string();
        assert_refused(&err, uri);
    }
    // A link inside the folder that leads out of it.
    let linked = dir.path().join("linked");
    std::fs::create_dir(&linked).unwrap();
    let path = write_gltf(&linked, &doc, &bin);
    std::fs::remove_file(linked.join("synthetic.bin")).unwrap();
    std::os::unix::fs::symlink(&outside_bin, linked.join("synthetic.bin")).unwrap();
    assert_refused(&load(&path).unwrap_err().to_string(), "synthetic.bin");
    // An image URI outside is refused the same way.
    let image = dir.path().join("image");
    std::fs::create_dir(&image).unwrap();
    let mut with_image = doc.clone();
    with_image["images"] = json!([{"uri": "../../../../etc/hostname"}]);
    with_image["textures"] = json!([{"source": 0}]);
    with_image["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = json!({"index": 0});
    let path = write_gltf(&image, &with_image, &bin);
    assert_refused(&load(&path).unwrap_err().to_string(), "etc/hostname");
    // Percent-escapes are decoded; a malformed one is an error, not a panic.
    let escaped = dir.path().join("escaped");
    std::fs::create_dir(&escaped).unwrap();
    let mut doc2 = doc.clone();
    doc2["buffers"][0]["uri"] = json!("synthetic%2Ebin");
    load(&write_gltf(&escaped, &doc2, &bin)).expect("a percent-escaped name loads");
    doc2["buffers"][0]["uri"] = json!("synthetic%ff.bin");
    let err = load(&write_gltf(&escaped, &doc2, &bin))
        .unwrap_err()
        .to_string();
    assert!(err.contains("%-escape"), "{err}");
}

#[test]
fn obj_references_outside_the_scene_folder_and_special_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("outside.mtl"), "newmtl m\nKe 1 1 1\n").unwrap();
    let obj = |name: &str, mtllib: &str| {
        let scene_dir = dir.path().join(name);
        std::fs::create_dir(&scene_dir).unwrap();
        let path = scene_dir.join("s.obj");
        std::fs::write(
            &path,
            format!("mtllib {mtllib}\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n"),
        )
        .unwrap();
        path
    };
    for (name, mtllib) in [
        ("zero", "/dev/zero"),
        ("up", "../outside.mtl"),
        ("passwd", "/etc/passwd"),
    ] {
        assert_refused(&load(&obj(name, mtllib)).unwrap_err().to_string(), mtllib);
    }
    // A texture outside is refused too.
    let path = obj("texture", "t.mtl");
    std::fs::write(
        path.with_file_name("t.mtl"),
        "newmtl m\nKe 1 1 1\nmap_Kd /etc/hostname\n",
    )
    .unwrap();
    assert_refused(&load(&path).unwrap_err().to_string(), "/etc/hostname");
}

#[test]
fn a_malformed_mtl_line_is_an_error_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.obj");
    std::fs::write(
        &path,
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n",
    )
    .unwrap();
    // Two numbers for a colour: tobj itself panics on this.
    std::fs::write(dir.path().join("s.mtl"), "newmtl m\nKe 1 2\n").unwrap();
    let err = load(&path).unwrap_err().to_string();
    assert!(err.contains("s.mtl") && err.contains("line 2"), "{err}");
    assert!(err.contains("Ke"), "{err}");
}

#[test]
fn a_scene_that_is_a_device_or_a_fifo_is_refused_without_hanging() {
    let dir = tempfile::tempdir().unwrap();
    let device = dir.path().join("zero.gltf");
    std::os::unix::fs::symlink("/dev/zero", &device).unwrap();
    let err = load(&device).unwrap_err().to_string();
    assert!(err.contains("not a regular file"), "{err}");
    let fifo = dir.path().join("pipe.obj");
    let status = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(status.success());
    let err = load(&fifo).unwrap_err().to_string();
    assert!(err.contains("not a regular file"), "{err}");
}

#[test]
fn broken_gltf_indices_are_errors_naming_the_file_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = synthetic_gltf();
    // An attribute naming an accessor that does not exist (the gltf crate's validation
    // panics on this).
    let attribute = dir.path().join("attribute");
    std::fs::create_dir(&attribute).unwrap();
    let mut doc1 = doc.clone();
    doc1["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = json!(77);
    let err = load(&write_gltf(&attribute, &doc1, &bin)).unwrap_err();
    assert!(matches!(err, Error::Scene { .. }), "{err}");
    // An animation channel aimed at a node that does not exist.
    let channel = dir.path().join("channel");
    std::fs::create_dir(&channel).unwrap();
    let mut doc2 = doc.clone();
    doc2["animations"] = json!([{
        "channels": [{"sampler": 0, "target": {"node": 99, "path": "translation"}}],
        "samplers": [{"input": 2, "output": 0}]
    }]);
    let path = write_gltf(&channel, &doc2, &bin);
    let err = glimpse_common::gltf_loader::load_with_animation(&path, &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("node 99") || err.contains("synthetic.gltf"),
        "{err}"
    );
    assert!(!err.contains("unwrap"), "{err}");
}

#[test]
fn a_scene_too_large_for_f32_is_refused_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wide.obj");
    std::fs::write(
        &path,
        "mtllib w.mtl\nv -3e19 0 0\nv 3e19 0 0\nv 0 3e19 0\nusemtl m\nf 1 2 3\n",
    )
    .unwrap();
    std::fs::write(dir.path().join("w.mtl"), "newmtl m\nKe 1 1 1\n").unwrap();
    let err = load(&path).unwrap_err().to_string();
    assert!(err.contains("coordinates beyond"), "{err}");
    // The automatic camera of a wide but accepted scene is finite.
    let mut scene = glimpse_common::scene::Scene::default();
    scene.meshes.push(glimpse_common::scene::Mesh {
        positions: vec![Vec3::splat(-9e14), Vec3::splat(9e14)],
        ..Default::default()
    });
    let camera = scene.auto_camera(64, 64);
    assert!(camera.position.is_finite());
}

#[test]
fn a_relative_face_index_before_the_first_element_is_an_error_naming_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.obj");
    std::fs::write(dir.path().join("s.mtl"), "newmtl m\nKe 1 1 1\n").unwrap();
    // Normal -4 of one: tobj computed the index, overflowed and panicked.
    std::fs::write(
        &path,
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nusemtl m\nf 1//1 2//-4 3//1\n",
    )
    .unwrap();
    let err = load(&path).unwrap_err().to_string();
    assert!(err.contains("line 7"), "{err}");
    // In range, relative indices load.
    std::fs::write(
        &path,
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nusemtl m\nf -3//-1 -2//-1 -1//-1\n",
    )
    .unwrap();
    load(&path).expect("relative indices in range load");
}

#[test]
fn textured_assets_keep_every_material_texture_per_texel() {
    let dir = shared_scenes_dir();
    let helmet = load_lit(&dir.join("DamagedHelmet/glTF/DamagedHelmet.gltf"));
    let m = &helmet.materials[0];
    let (Some(base), Some(mr), Some(emissive), Some(normal)) = (
        m.base_color_texture,
        m.metallic_roughness_texture,
        m.emissive_texture,
        m.normal_texture,
    ) else {
        panic!(
            "DamagedHelmet keeps its base, metal-roughness, emissive and normal textures: {m:?}"
        );
    };
    // Colour textures are decoded from sRGB, data textures are not: distinct decodings.
    let textures = [
        base.texture,
        mr.texture,
        emissive.texture,
        normal.texture.texture,
    ];
    for (i, a) in textures.iter().enumerate() {
        for b in &textures[i + 1..] {
            assert_ne!(a, b, "each slot has its own decoded image");
        }
    }
    assert_eq!(m.emission, [1.0; 3], "the factor, not an average");
    assert!(!m.mirror, "a textured metal is not a perfect mirror");
    let mesh = &helmet.meshes[0];
    let tangents = mesh
        .tangents
        .as_ref()
        .expect("MikkTSpace tangents for the normal map");
    assert_eq!(tangents.len(), mesh.positions.len());
    let normals = mesh.normals.as_ref().unwrap();
    for (t, n) in tangents.iter().zip(normals) {
        assert!(t.w == 1.0 || t.w == -1.0);
        assert!((t.truncate().length() - 1.0).abs() < 1e-3);
        assert!(
            t.truncate().dot(*n).abs() < 0.05,
            "tangent {t} ⟂ normal {n}"
        );
    }

    // The sampler's wrap modes reach the texture references.
    use glimpse_common::scene::TextureWrap;
    let settings = load_lit(&dir.join("TextureSettingsTest/glTF/TextureSettingsTest.gltf"));
    let wraps: std::collections::BTreeSet<String> = settings
        .materials
        .iter()
        .filter_map(|m| m.base_color_texture)
        .map(|t| format!("{:?}", t.wrap))
        .collect();
    for expected in [
        [TextureWrap::Repeat, TextureWrap::ClampToEdge],
        [TextureWrap::ClampToEdge, TextureWrap::Repeat],
        [TextureWrap::Repeat, TextureWrap::MirroredRepeat],
        [TextureWrap::MirroredRepeat, TextureWrap::Repeat],
    ] {
        assert!(
            wraps.contains(&format!("{expected:?}")),
            "{expected:?} in {wraps:?}"
        );
    }

    // Alpha modes and cut-offs.
    use glimpse_common::scene::AlphaMode;
    let alpha = load_lit(&dir.join("AlphaBlendModeTest/glTF/AlphaBlendModeTest.gltf"));
    let modes: Vec<AlphaMode> = alpha.materials.iter().map(|m| m.alpha_mode).collect();
    assert!(modes.contains(&AlphaMode::Blend), "{modes:?}");
    assert!(modes.contains(&AlphaMode::Opaque), "{modes:?}");
    assert!(
        modes
            .iter()
            .any(|m| matches!(m, AlphaMode::Mask { cutoff } if *cutoff != 0.5)),
        "a MASK material with its own cut-off: {modes:?}"
    );
    assert!(
        alpha
            .textures
            .iter()
            .any(|t| t.alpha.len() == t.texels.len()),
        "the alpha channel is decoded"
    );
}

#[test]
fn no_shared_scene_averages_a_texture_into_a_factor() {
    let mut files = Vec::new();
    scene_files(&shared_scenes_dir(), &mut files);
    for path in files {
        let logs = captured_logs(|| {
            let _ = load_lit_result(&path);
        });
        assert!(!logs.contains("averaged"), "{}: {logs}", path.display());
    }
}

/// A two-joint strip: joint `root` at the origin, joint `bend` one metre up, whose only
/// rotation channel turns it 90° about z at t = 0 (its rest rotation is the identity). The
/// lower two vertices follow `root`, the upper two `bend`; the mesh node's own translation
/// must be ignored.
fn skinned_strip() -> (serde_json::Value, Vec<u8>) {
    let mut bin = Vec::new();
    let f32s = |bin: &mut Vec<u8>, values: &[f32]| {
        for v in values {
            bin.extend(v.to_le_bytes());
        }
    };
    f32s(
        &mut bin,
        &[0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 2.0, 0.0, 0.1, 2.0, 0.0],
    ); // 0..48
    f32s(&mut bin, &[1.0, 0.0, 0.0].repeat(4)); // 48..96
    bin.extend([0u8, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0]); // 96..112 joints
    f32s(&mut bin, &[3.0, 0.0, 0.0, 0.0].repeat(4)); // 112..176 weights (normalised on load)
    for i in [0u16, 1, 2, 1, 3, 2] {
        bin.extend(i.to_le_bytes()); // 176..188
    }
    let identity = glam::Mat4::IDENTITY.to_cols_array();
    let down = glam::Mat4::from_translation(Vec3::new(0.0, -1.0, 0.0)).to_cols_array();
    f32s(&mut bin, &identity); // 188..252
    f32s(&mut bin, &down); // 252..316
    f32s(&mut bin, &[0.0, 1.0]); // 316..324 times
    let h = std::f32::consts::FRAC_1_SQRT_2;
    f32s(&mut bin, &[0.0, 0.0, h, h, 0.0, 0.0, 1.0, 0.0]); // 324..356 rotations
    let doc = json!({
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [
            {"name": "strip", "mesh": 0, "skin": 0, "translation": [100, 0, 0]},
            {"name": "root", "children": [2]},
            {"name": "bend", "translation": [0, 1, 0]}
        ],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": 5}],
        "meshes": [{"primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "JOINTS_0": 2, "WEIGHTS_0": 3},
            "indices": 4
        }]}],
        "animations": [{
            "samplers": [{"input": 6, "output": 7, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 2, "path": "rotation"}}]
        }],
        "buffers": [{"uri": "synthetic.bin", "byteLength": bin.len()}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 48},
            {"buffer": 0, "byteOffset": 48, "byteLength": 48},
            {"buffer": 0, "byteOffset": 96, "byteLength": 16},
            {"buffer": 0, "byteOffset": 112, "byteLength": 64},
            {"buffer": 0, "byteOffset": 176, "byteLength": 12},
            {"buffer": 0, "byteOffset": 188, "byteLength": 128},
            {"buffer": 0, "byteOffset": 316, "byteLength": 8},
            {"buffer": 0, "byteOffset": 324, "byteLength": 32}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
             "min": [0, 0, 0], "max": [0.1, 2, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5121, "count": 4, "type": "VEC4"},
            {"bufferView": 3, "componentType": 5126, "count": 4, "type": "VEC4"},
            {"bufferView": 4, "componentType": 5123, "count": 6, "type": "SCALAR"},
            {"bufferView": 5, "componentType": 5126, "count": 2, "type": "MAT4"},
            {"bufferView": 6, "componentType": 5126, "count": 2, "type": "SCALAR",
             "min": [0], "max": [1]},
            {"bufferView": 7, "componentType": 5126, "count": 2, "type": "VEC4"}
        ]
    });
    (doc, bin)
}

#[test]
fn a_skinned_mesh_is_posed_by_its_joints_at_time_zero() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = skinned_strip();
    let path = write_gltf(dir.path(), &doc, &bin);
    let s = load_lit(&path);
    let m = &s.meshes[0];
    // The root's vertices stay (the node's translation of 100 is ignored) …
    assert!(close(m.positions[0], Vec3::ZERO), "{:?}", m.positions[0]);
    assert!(close(m.positions[1], Vec3::new(0.1, 0.0, 0.0)));
    // … the upper ones turn 90° about the bend joint at (0, 1, 0), by its channel at t = 0.
    assert!(
        close(m.positions[2], Vec3::new(-1.0, 1.0, 0.0)),
        "{:?}",
        m.positions[2]
    );
    assert!(close(m.positions[3], Vec3::new(-1.0, 1.1, 0.0)));
    let n = m.normals.as_ref().unwrap();
    assert!(close(n[0], Vec3::X) && close(n[2], Vec3::Y), "{n:?}");

    // The dynamic mode plays the skin: time 0 is the still pose, and at t = 0.5 the bend joint
    // has turned half-way from 90° to 180° about z (slerp: 135°), carrying the tip at bind
    // (0, 2, 0), one unit above the joint, to (0, 1, 0) + (−sin 135°, cos 135°, 0).
    let opts = LoadOptions {
        default_light: true,
        ..Default::default()
    };
    let (rest, animation) = glimpse_common::gltf_loader::load_with_animation(&path, &opts).unwrap();
    assert!(!animation.is_static(), "an animated skin moves the scene");
    assert_eq!(animation.skins.len(), 1);
    let at0 = animation.pose_scene(&rest, 0.0);
    for (a, b) in at0.meshes[0].positions.iter().zip(&m.positions) {
        assert!(close(*a, *b), "{a:?} vs the still pose {b:?}");
    }
    let mid = animation.pose_scene(&rest, 0.5);
    let (s45, c45) = (
        std::f32::consts::FRAC_1_SQRT_2,
        std::f32::consts::FRAC_1_SQRT_2,
    );
    let tip = &mid.meshes[0];
    assert!(close(tip.positions[0], Vec3::ZERO), "the root stays");
    assert!(
        close(tip.positions[2], Vec3::new(-s45, 1.0 - c45, 0.0)),
        "{:?}",
        tip.positions[2]
    );
    let n = tip.normals.as_ref().unwrap();
    assert!(close(n[2], Vec3::new(-c45, s45, 0.0)), "{:?}", n[2]);

    // A joint outside the scene, or an influence on a joint the skin does not have, is an
    // error naming the skin or the primitive.
    let mut outside = doc.clone();
    outside["scenes"][0]["nodes"] = json!([0]);
    let err = load(&write_gltf(dir.path(), &outside, &bin))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("skin 0") && err.contains("joint node 1"),
        "{err}"
    );
    let mut one_joint = doc.clone();
    one_joint["skins"][0]["joints"] = json!([1]);
    let err = load(&write_gltf(dir.path(), &one_joint, &bin))
        .unwrap_err()
        .to_string();
    assert!(err.contains("joint 1 is out of range"), "{err}");
}

/// The shared skinned assets load posed, inside the bounds of their joints' reach.
#[test]
fn shared_skinned_assets_load_posed() {
    for name in [
        "SimpleSkin/glTF/SimpleSkin.gltf",
        "RiggedSimple/glTF/RiggedSimple.gltf",
    ] {
        let path = shared_scenes_dir().join(name);
        if !path.exists() {
            eprintln!("skipping: {} not found", path.display());
            continue;
        }
        let s = load_lit(&path);
        assert!(!s.meshes.is_empty(), "{name}");
        assert!(
            s.meshes
                .iter()
                .all(|m| m.positions.iter().all(|p| p.is_finite())),
            "{name}"
        );
    }
}

/// CesiumMan (a walking figure, 19 joints) loads posed as Blender 3.4's glTF importer poses it
/// at time 0: the bounding box and centroid below were read off Blender's evaluated mesh
/// (armature modifier at frame 0, converted to glTF's Y-up axes). Its unposed vertices (the
/// bind-space positions with the mesh node's transform) are elsewhere, so this fails without
/// skinning.
#[test]
fn cesium_man_is_posed_as_blender_poses_it() {
    let path = shared_scenes_dir().join("CesiumMan/glTF/CesiumMan.gltf");
    if !path.exists() {
        eprintln!("skipping: {} not found", path.display());
        return;
    }
    let s = load_lit(&path);
    let m = &s.meshes[0];
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = -lo;
    let mut sum = Vec3::ZERO;
    for p in &m.positions {
        lo = lo.min(*p);
        hi = hi.max(*p);
        sum += *p;
    }
    let centroid = sum / m.positions.len() as f32;
    let blender = [
        Vec3::new(-0.3105, -0.0106, -0.4466),
        Vec3::new(0.1947, 1.4472, 0.4499),
        Vec3::new(-0.0531, 1.0378, 0.0433),
    ];
    for (got, want) in [lo, hi, centroid].iter().zip(blender) {
        assert!(
            (*got - want).abs().max_element() < 1e-3,
            "{got:?} vs Blender {want:?}"
        );
    }
}

/// The bounding box (low, high corner) and centroid of every vertex of `scene`.
fn extent(scene: &glimpse_common::scene::Scene) -> [Vec3; 3] {
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = -lo;
    let (mut sum, mut n) = (Vec3::ZERO, 0usize);
    for m in &scene.meshes {
        for p in &m.positions {
            lo = lo.min(*p);
            hi = hi.max(*p);
            sum += *p;
            n += 1;
        }
    }
    [lo, hi, sum / n as f32]
}

/// The shared skinned assets in motion: the dynamic mode's pose of CesiumMan (walking, 19
/// joints) at 0.5 s and 1.25 s and of RiggedSimple (a bending cylinder, 2 joints) at 0.75 s and
/// 1.5 s — times where the files have keys, frames 12, 30, 18 and 36 of Blender's 24 fps
/// timeline — matches Blender 3.4's evaluated mesh (its glTF importer's armature at those
/// frames, converted to glTF's Y-up axes): bounding box and centroid to 10⁻³ m. The skin
/// follows its joints' animation, not just their pose at time 0.
#[test]
fn skinned_assets_move_as_blender_animates_them() {
    let v = Vec3::new;
    let assets = [
        (
            "CesiumMan/glTF/CesiumMan.gltf",
            [
                (
                    0.5,
                    [
                        v(-0.2547, 0.0175, -0.4057),
                        v(0.1899, 1.502, 0.3718),
                        v(-0.0106, 1.0754, 0.0202),
                    ],
                ),
                (
                    1.25,
                    [
                        v(-0.2359, 0.0091, -0.2633),
                        v(0.1907, 1.494, 0.23),
                        v(-0.0303, 1.082, 0.0441),
                    ],
                ),
            ],
        ),
        (
            "RiggedSimple/glTF/RiggedSimple.gltf",
            [
                (
                    0.75,
                    [
                        v(-1.0, -4.5751, -1.0),
                        v(2.2982, 4.365, 1.0),
                        v(0.7553, -0.1577, 0.0),
                    ],
                ),
                (
                    1.5,
                    [
                        v(-1.0, -4.5751, -1.0),
                        v(1.933, 4.4772, 1.0),
                        v(0.6032, -0.098, 0.0),
                    ],
                ),
            ],
        ),
    ];
    let opts = LoadOptions {
        default_light: true,
        ..Default::default()
    };
    for (asset, poses) in assets {
        let path = shared_scenes_dir().join(asset);
        if !path.exists() {
            eprintln!("skipping: {} not found", path.display());
            continue;
        }
        let (rest, animation) =
            glimpse_common::gltf_loader::load_with_animation(&path, &opts).unwrap();
        for (t, want) in poses {
            let got = extent(&animation.pose_scene(&rest, t));
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (*g - w).abs().max_element() < 1e-3,
                    "{asset} at {t} s: {got:?} vs Blender {want:?}"
                );
            }
        }
    }
}

/// `KHR_materials_volume` (the shared AttenuationTest): a material with a thickness bounds a
/// solid whose absorption is −ln(attenuationColor) / attenuationDistance; transmission
/// without a volume is thin-walled. Checked against the file's JSON, read here on its own.
#[test]
fn volumes_become_absorbing_solids_and_other_transmission_thin_walls() {
    let path = shared_scenes_dir().join("AttenuationTest/glTF/AttenuationTest.gltf");
    if !path.exists() {
        eprintln!("skipping: {} not found", path.display());
        return;
    }
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let s = load_lit(&path);
    let mut solids = 0;
    for m in json["materials"].as_array().unwrap() {
        let name = m["name"].as_str().unwrap();
        let Some(loaded) = s.materials.iter().find(|l| l.name == name) else {
            continue; // not used by any mesh
        };
        let volume = &m["extensions"]["KHR_materials_volume"];
        let thickness = volume["thicknessFactor"].as_f64().unwrap_or(0.0);
        if thickness > 0.0 {
            solids += 1;
            assert!(!loaded.thin_walled, "{name}");
            let distance = volume["attenuationDistance"].as_f64().unwrap();
            for c in 0..3 {
                let colour = volume["attenuationColor"][c].as_f64().unwrap();
                let sigma = -colour.ln() / distance;
                assert!(
                    (loaded.attenuation[c] as f64 - sigma).abs() < 1e-5,
                    "{name}: {:?}",
                    loaded.attenuation
                );
            }
        } else {
            assert!(
                loaded.thin_walled && loaded.attenuation == [0.0; 3],
                "{name}"
            );
        }
    }
    assert!(solids >= 5, "{solids} volume materials");
}

/// `KHR_materials_sheen` factors (the shared SheenChair) reach the material as written.
#[test]
fn sheen_factors_are_read() {
    let path = shared_scenes_dir().join("SheenChair/glTF/SheenChair.gltf");
    if !path.exists() {
        eprintln!("skipping: {} not found", path.display());
        return;
    }
    let s = load_lit(&path);
    let velvet = s
        .materials
        .iter()
        .find(|m| m.name == "fabric Mystere Mango Velvet")
        .expect("the velvet material");
    assert_eq!(velvet.sheen_color, [1.0, 0.329, 0.1]);
    assert!((velvet.sheen_roughness - 0.8).abs() < 1e-6);
    let wood = s.materials.iter().find(|m| m.name == "wood Brown").unwrap();
    assert_eq!(wood.sheen_color, [0.0; 3]);
}

/// A triangle with two morph targets: one lifts its apex along +Z (and tilts its normal),
/// the other moves the apex along +X.
fn morphed_triangle() -> (serde_json::Value, Vec<u8>) {
    let mut bin = Vec::new();
    let f32s = |bin: &mut Vec<u8>, values: &[f32]| {
        for v in values {
            bin.extend(v.to_le_bytes());
        }
    };
    f32s(&mut bin, &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]); // 0..36 positions
    f32s(&mut bin, &[0.0, 0.0, 1.0].repeat(3)); // 36..72 normals
    f32s(&mut bin, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]); // 72..108 target 0: apex +2z
    f32s(&mut bin, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0]); // 108..144 normal deltas
    f32s(&mut bin, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0]); // 144..180 target 1: apex +4x
    f32s(&mut bin, &[0.0, 1.0]); // 180..188 times
    f32s(&mut bin, &[0.5, 0.25, 1.0, 0.0]); // 188..204 weights per key
    let doc = json!({
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "blob", "mesh": 0, "weights": [0.25, 1.0]}],
        "meshes": [{
            "weights": [1.0, 0.5],
            "primitives": [{
                "attributes": {"POSITION": 0, "NORMAL": 1},
                "targets": [{"POSITION": 2, "NORMAL": 3}, {"POSITION": 4}]
            }]
        }],
        "animations": [{
            "samplers": [{"input": 5, "output": 6, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
        }],
        "buffers": [{"uri": "synthetic.bin", "byteLength": bin.len()}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 36},
            {"buffer": 0, "byteOffset": 72, "byteLength": 36},
            {"buffer": 0, "byteOffset": 108, "byteLength": 36},
            {"buffer": 0, "byteOffset": 144, "byteLength": 36},
            {"buffer": 0, "byteOffset": 180, "byteLength": 8},
            {"buffer": 0, "byteOffset": 188, "byteLength": 16}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [0, 0, 2]},
            {"bufferView": 3, "componentType": 5126, "count": 3, "type": "VEC3"},
            {"bufferView": 4, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [4, 0, 0]},
            {"bufferView": 5, "componentType": 5126, "count": 2, "type": "SCALAR",
             "min": [0], "max": [1]},
            {"bufferView": 6, "componentType": 5126, "count": 4, "type": "SCALAR"}
        ]
    });
    (doc, bin)
}

#[test]
fn morph_targets_displace_the_mesh_by_their_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (doc, bin) = morphed_triangle();
    let apex = |doc: &serde_json::Value| -> (Vec3, Vec3) {
        let s = load_lit(&write_gltf(dir.path(), doc, &bin));
        let m = &s.meshes[0];
        (m.positions[2], m.normals.as_ref().unwrap()[2])
    };
    // The channel's weights at t = 0 (0.5, 0.25) win over the node's and the mesh's.
    let (p, n) = apex(&doc);
    assert!(close(p, Vec3::new(1.0, 1.0, 1.0)), "{p}");
    assert!(close(n, Vec3::new(0.0, 0.5, 0.5).normalize()), "{n}");
    // Without the animation, the node's weights (0.25, 1) …
    let mut still = doc.clone();
    still.as_object_mut().unwrap().remove("animations");
    assert!(close(apex(&still).0, Vec3::new(4.0, 1.0, 0.5)));
    // … and without those, the mesh's (1, 0.5).
    still["nodes"][0].as_object_mut().unwrap().remove("weights");
    assert!(close(apex(&still).0, Vec3::new(2.0, 1.0, 2.0)));
    // No weights anywhere: the base mesh.
    still["meshes"][0]
        .as_object_mut()
        .unwrap()
        .remove("weights");
    assert!(close(apex(&still).0, Vec3::new(0.0, 1.0, 0.0)));

    // The dynamic mode plays the weights: at t = 0.5 they are half-way, (0.75, 0.125), so the
    // apex is (0, 1, 0) + 0.75·(0, 0, 2) + 0.125·(4, 0, 0) and its normal (0, 0.75, 0.25)
    // before the node's transform (here a translation by 10 along x and a stretch by 2 along
    // y, whose inverse transpose halves a normal's y).
    let opts = LoadOptions {
        default_light: true,
        ..Default::default()
    };
    let mut placed = doc.clone();
    placed["nodes"][0]["translation"] = json!([10, 0, 0]);
    placed["nodes"][0]["scale"] = json!([1, 2, 1]);
    let (rest, animation) = glimpse_common::gltf_loader::load_with_animation(
        &write_gltf(dir.path(), &placed, &bin),
        &opts,
    )
    .unwrap();
    assert!(!animation.is_static(), "animated weights move the scene");
    let at0 = animation.pose_scene(&rest, 0.0);
    assert_eq!(at0.meshes[0].positions, rest.meshes[0].positions);
    assert!(close(
        rest.meshes[0].positions[2],
        Vec3::new(11.0, 2.0, 1.0)
    ));
    let mid = animation.pose_scene(&rest, 0.5);
    let m = &mid.meshes[0];
    assert!(
        close(m.positions[2], Vec3::new(10.5, 2.0, 1.5)),
        "{}",
        m.positions[2]
    );
    let n = m.normals.as_ref().unwrap()[2];
    assert!(close(n, Vec3::new(0.0, 0.375, 0.25).normalize()), "{n}");
    assert!(
        close(m.positions[0], Vec3::new(10.0, 0.0, 0.0)),
        "the base stays"
    );
    // Static weights are fine there.
    glimpse_common::gltf_loader::load_with_animation(&write_gltf(dir.path(), &still, &bin), &opts)
        .unwrap();

    // A target whose displacements do not cover the vertices is an error naming it.
    let mut short = doc.clone();
    short["accessors"][4]["count"] = json!(2);
    let err = load(&write_gltf(dir.path(), &short, &bin))
        .unwrap_err()
        .to_string();
    assert!(err.contains("morph target 1"), "{err}");
}
