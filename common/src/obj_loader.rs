//! Wavefront OBJ/MTL loader (with `tobj`): every OBJ object/group × material becomes one
//! [`Mesh`] with its own object id (1, 2, … in file order); OBJ has no hierarchy, so positions
//! are already in world space (metres are assumed).
//!
//! - Polygons (quads, n-gons) are fan-triangulated; CRLF line endings are fine; points and
//!   lines are skipped. Texture coordinates get v flipped to the glTF convention of
//!   [`Mesh::uvs`]. Normals are used when every vertex of a group has one.
//! - A triangle with the same three corners as an earlier one of its object (a face written
//!   twice, as the shared Cornell boxes' "bottom" faces are) is dropped with one warning per
//!   object: coincident copies fight over every hit, and the photon solution would split its
//!   light between them.
//! - MTL: `Kd` → base colour (`map_Kd` → texture, sRGB-decoded); `Ke` → emitted radiance
//!   (W·sr⁻¹·m⁻²) from the front face only (the side the face's winding points to, as in pbrt
//!   and Mitsuba: an area light under a ceiling lights the room, not the gap above it); the
//!   surface is then single-sided. Phong `Ks`/`Ns` (when `Ks` > 0 and `illum` ≥ 2) → a glossy lobe: roughness
//!   from the Beckmann-equivalent α = √(2/(Ns+2)) (Walter et al. 2007), roughness = √α, and
//!   metallic = max(Ks)/(max(Ks)+max(Kd)), the specular share of the reflected energy (an
//!   approximation: the metallic/roughness model cannot hold an independent specular colour).
//!   `illum 5` is a perfect mirror with `mirror_color = Ks`; `illum 7` is glass: transmission 1,
//!   `ior = Ni` (1.5 if absent), `transmission_color = Tf` (white if absent).
//! - `Ka` is ambient reflectance and is **never** emission. Some files (the "measured" Cornell
//!   box of tinyobjloader/Embree) put the light's power in `Ka`; such a scene has no light, and
//!   loading it fails with a message that points at that `Ka`, unless
//!   [`LoadOptions::default_light`] is set. Give it a `Ke` line to light it.
//! - A missing MTL file is not fatal when the OBJ is fine: a warning, and every object gets
//!   the default material. A malformed MTL line is an error naming the file and line. The OBJ,
//!   its MTL files and textures are read through `crate::asset`: confined to the scene's
//!   folder, regular files only, bounded. A malformed OBJ is [`crate::Error::Scene`] naming
//!   the file (and the line, when it can be found); a missing one [`crate::Error::Io`].

use std::path::Path;

use glam::{Vec2, Vec3};

use crate::asset::AssetScope;
use crate::error::{Error, Result};
use crate::scene::{LoadOptions, Material, Mesh, Scene, Texture, TextureRef};

pub fn load(path: &Path, options: &LoadOptions) -> Result<Scene> {
    let text = crate::asset::read_regular(path)?;
    let scope = AssetScope::of_scene(path)?;
    let (models, materials) = parse_obj(path, &scope, &text)?;

    let mut scene = Scene::default();
    let obj_materials = match materials {
        Ok(m) => m,
        Err(e) => {
            tracing::warn!(
                path = %path.display(),
                "could not load the MTL file ({e}): every object gets the default material"
            );
            Vec::new()
        }
    };
    let no_light_hint = add_materials(path, &scope, &obj_materials, &mut scene)?;
    let mut default_material = None;
    for model in models {
        add_model(
            path,
            model,
            obj_materials.len(),
            &mut default_material,
            &mut scene,
        )?;
    }
    scene.finish_load(path, options, &no_light_hint)
}

/// Parses the OBJ `text` and its MTL files with `tobj`, after checking it line by line (an
/// error names the first bad line); the MTL files' own result is kept apart, as a missing MTL
/// file is not fatal.
fn parse_obj(path: &Path, scope: &AssetScope, text: &[u8]) -> Result<ObjContents> {
    let load_options = tobj::LoadOptions {
        single_index: true,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
    };
    if let Some((line, why)) = locate_bad_line(&String::from_utf8_lossy(text)) {
        return Err(Error::scene(
            path,
            format!("not a valid OBJ file: line {line}: {why}"),
        ));
    }
    // The MTL files go through the scope (confined, regular, bounded) and are checked line by
    // line first; a refusal or a malformed line is kept here and becomes the load's error.
    let mtl_error = std::cell::RefCell::new(None::<Error>);
    let loaded = tobj::load_obj_buf(&mut std::io::Cursor::new(text), &load_options, |mtl| {
        let reference = mtl.to_string_lossy();
        let checked = scope.read("mtllib", &reference).and_then(|bytes| {
            check_mtl(&bytes).map_err(|(line, why)| {
                Error::scene(path, format!("mtllib `{reference}`: line {line}: {why}"))
            })?;
            Ok(bytes)
        });
        match checked {
            Ok(bytes) => tobj::load_mtl_buf(&mut std::io::Cursor::new(bytes)),
            Err(Error::Io { cause, .. }) if cause.kind() == std::io::ErrorKind::NotFound => {
                Err(tobj::LoadError::OpenFileFailed)
            }
            Err(e) => {
                mtl_error.borrow_mut().get_or_insert(e);
                Err(tobj::LoadError::OpenFileFailed)
            }
        }
    });
    if let Some(e) = mtl_error.into_inner() {
        return Err(e);
    }
    loaded.map_err(|e| Error::scene(path, format!("not a valid OBJ file: {e}")))
}

/// Converts the MTL materials into `scene.materials` (same indices). Returns a hint for the
/// "no light" error when a material's `Ka` looks like emission, warning about each such one.
fn add_materials(
    path: &Path,
    scope: &AssetScope,
    obj_materials: &[tobj::Material],
    scene: &mut Scene,
) -> Result<String> {
    let mut no_light_hint = String::new();
    for m in obj_materials {
        let material = convert_material(path, scope, m, scene)?;
        if let Some(ka) = m.ambient
            && !material.is_emissive()
            && ka.iter().any(|&a| a > 1.0)
        {
            tracing::warn!(
                path = %path.display(),
                "material `{}` has Ka {} {} {}: Ka is ambient reflectance, not emission (use Ke)",
                m.name, ka[0], ka[1], ka[2]
            );
            if no_light_hint.is_empty() {
                no_light_hint = format!(
                    " (material `{}` has `Ka {} {} {}`, which some files use for emission, but \
                     Glimpse reads emission only from `Ke`)",
                    m.name, ka[0], ka[1], ka[2]
                );
            }
        }
        scene.materials.push(material);
    }
    Ok(no_light_hint)
}

/// Adds an OBJ object/group × material as a scene mesh (skipped when no triangle is left).
/// Objects without a known material share one default material, added on first use
/// (`default_material` remembers its index).
fn add_model(
    path: &Path,
    model: tobj::Model,
    obj_material_count: usize,
    default_material: &mut Option<u32>,
    scene: &mut Scene,
) -> Result<()> {
    let mesh = model.mesh;
    let vertex_count = mesh.positions.len() / 3;
    let positions: Vec<Vec3> = mesh
        .positions
        .chunks_exact(3)
        .map(|p| Vec3::new(p[0], p[1], p[2]))
        .collect();
    if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
        return Err(Error::scene(
            path,
            format!(
                "object `{}`: vertex {i} has a non-finite position",
                model.name
            ),
        ));
    }
    let indices: Vec<[u32; 3]> = mesh
        .indices
        .chunks_exact(3)
        .map(|t| [t[0], t[1], t[2]])
        .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
        .collect();
    if let Some(bad) = indices
        .iter()
        .flatten()
        .find(|&&i| i as usize >= vertex_count)
    {
        return Err(Error::scene(
            path,
            format!("object `{}`: vertex index {bad} out of range", model.name),
        ));
    }
    let indices = drop_duplicate_triangles(path, &model.name, &positions, indices);
    if indices.is_empty() {
        return Ok(());
    }
    let normals = (mesh.normals.len() == mesh.positions.len())
        .then(|| {
            mesh.normals
                .chunks_exact(3)
                .map(|n| Vec3::new(n[0], n[1], n[2]).normalize_or_zero())
                .collect::<Vec<Vec3>>()
        })
        .filter(|ns| ns.iter().all(|n| n.is_finite() && *n != Vec3::ZERO));
    let uvs = (mesh.texcoords.len() / 2 == vertex_count && !mesh.texcoords.is_empty()).then(|| {
        mesh.texcoords
            .chunks_exact(2)
            .map(|t| Vec2::new(t[0], 1.0 - t[1]))
            .collect::<Vec<Vec2>>()
    });
    let material = match mesh.material_id {
        Some(i) if i < obj_material_count => i as u32,
        _ => *default_material.get_or_insert_with(|| {
            scene.materials.push(Material {
                name: "default".into(),
                ..Material::default()
            });
            scene.materials.len() as u32 - 1
        }),
    };
    scene.meshes.push(Mesh {
        object_id: scene.meshes.len() as u32 + 1,
        name: model.name,
        material,
        positions,
        normals,
        uvs,
        indices,
        tangents: None,
        uvs1: None,
    });
    Ok(())
}

/// What `tobj` reads from an OBJ file: its models, and its materials or why they could not
/// be read.
type ObjContents = (
    Vec<tobj::Model>,
    std::result::Result<Vec<tobj::Material>, tobj::LoadError>,
);

/// `indices` without the triangles whose three corner positions (in any order) repeat an
/// earlier triangle's; warns once when there were any.
fn drop_duplicate_triangles(
    path: &Path,
    object: &str,
    positions: &[Vec3],
    indices: Vec<[u32; 3]>,
) -> Vec<[u32; 3]> {
    let mut seen = std::collections::HashSet::with_capacity(indices.len());
    let before = indices.len();
    let kept: Vec<[u32; 3]> = indices
        .into_iter()
        .filter(|t| {
            let mut corners = t.map(|i| positions[i as usize].to_array().map(f32::to_bits));
            corners.sort_unstable();
            seen.insert(corners)
        })
        .collect();
    if kept.len() < before {
        tracing::warn!(
            path = %path.display(),
            "object `{object}`: {} triangle(s) repeat another triangle's corners and are dropped",
            before - kept.len()
        );
    }
    kept
}

fn convert_material(
    path: &Path,
    scope: &AssetScope,
    m: &tobj::Material,
    scene: &mut Scene,
) -> Result<Material> {
    let name = m.name.clone();
    let kd = m.diffuse.unwrap_or([0.8; 3]);
    let ke = m.emissive.unwrap_or([0.0; 3]);
    let ks = m.specular.unwrap_or([0.0; 3]);
    let tf = m
        .unknown_param
        .get("Tf")
        .map(|v| parse_colour(v))
        .transpose()
        .map_err(|why| Error::scene(path, format!("material `{name}`: Tf: {why}")))?;
    for (what, v) in [
        ("Kd", kd),
        ("Ke", ke),
        ("Ks", ks),
        ("Tf", tf.unwrap_or([1.0; 3])),
    ] {
        if v.iter().any(|c| !c.is_finite() || *c < 0.0) {
            return Err(Error::scene(
                path,
                format!("material `{name}`: {what} must be finite and non-negative, got {v:?}"),
            ));
        }
    }
    let illum = m.illumination_model.unwrap_or(2);
    let mut material = Material {
        name: name.clone(),
        base_color: kd,
        emission: ke,
        double_sided: !ke.iter().any(|&e| e > 0.0),
        ..Material::default()
    };
    let ks_max = ks.iter().cloned().fold(0.0f32, f32::max);
    let kd_max = kd.iter().cloned().fold(0.0f32, f32::max);
    match illum {
        5 => {
            material.mirror = true;
            material.mirror_color = ks;
            material.metallic = 1.0;
            material.roughness = 0.0;
        }
        7 => {
            material.transmission = 1.0;
            material.ior = m
                .optical_density
                .filter(|n| n.is_finite() && *n >= 1.0)
                .unwrap_or(1.5);
            material.transmission_color = tf.unwrap_or([1.0; 3]);
            material.roughness = 0.0;
        }
        // illum 0 and 1 have no specular term, whatever Ks says.
        0 | 1 => {}
        _ if ks_max > 0.0 => {
            let ns = m.shininess.unwrap_or(0.0).max(0.0);
            let alpha = (2.0 / (ns + 2.0)).sqrt();
            material.roughness = alpha.sqrt().clamp(0.0, 1.0);
            material.metallic = (ks_max / (ks_max + kd_max)).clamp(0.0, 1.0);
        }
        _ => {}
    }
    if let Some(d) = m.dissolve
        && d < 1.0
        && illum != 7
    {
        tracing::warn!(
            path = %path.display(),
            "material `{name}`: dissolve d {d} is ignored (rendered opaque)"
        );
    }
    if let Some(file) = &m.diffuse_texture {
        match load_texture(scope, file) {
            Ok(texture) => {
                scene.textures.push(texture);
                material.base_color_texture =
                    Some(TextureRef::plain(scene.textures.len() as u32 - 1));
            }
            // A reference the scope refuses is an error, like every refused reference.
            Err(e @ Error::Scene { .. }) => return Err(e),
            Err(e) => tracing::warn!(
                path = %path.display(),
                "material `{name}`: texture {file} not loaded ({e}): using Kd alone"
            ),
        }
    }
    Ok(material)
}

fn parse_colour(v: &str) -> std::result::Result<[f32; 3], String> {
    let parts: Vec<f32> = v
        .split_whitespace()
        .take_while(|w| !w.starts_with('#'))
        .map(|w| {
            w.parse::<f32>()
                .map_err(|_| format!("`{w}` is not a number"))
        })
        .collect::<std::result::Result<_, _>>()?;
    match parts.as_slice() {
        [g] => Ok([*g; 3]),
        [r, g, b] => Ok([*r, *g, *b]),
        _ => Err(format!("expected 1 or 3 numbers, got `{v}`")),
    }
}

fn load_texture(scope: &AssetScope, file: &str) -> Result<Texture> {
    let bytes = scope.read("map_Kd", file)?;
    let image = crate::gltf_loader::decode_image(&bytes)
        .map_err(|why| Error::invalid(format!("map_Kd `{file}`"), why))?
        .to_rgb32f();
    let (width, height) = image.dimensions();
    let texels = image
        .pixels()
        .map(|p| p.0.map(crate::display::srgb_eotf))
        .collect();
    Ok(Texture {
        name: file.to_string(),
        width,
        height,
        texels,
        alpha: Vec::new(),
    })
}

/// The first MTL line whose statement tobj would misread (1-based line, why): colours need
/// one or three numbers (tobj panics on two), scalars one.
fn check_mtl(bytes: &[u8]) -> std::result::Result<(), (usize, String)> {
    let text = String::from_utf8_lossy(bytes);
    for (n, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        let args: Vec<&str> = words.take_while(|w| !w.starts_with('#')).collect();
        let numbers = |counts: &[usize]| -> Option<String> {
            if !counts.contains(&args.len()) {
                let want: Vec<String> = counts.iter().map(|c| c.to_string()).collect();
                return Some(format!(
                    "`{key}` needs {} numbers, got {}",
                    want.join(" or "),
                    args.len()
                ));
            }
            args.iter()
                .find(|a| a.parse::<f32>().is_err())
                .map(|a| format!("`{key}`: `{a}` is not a number"))
        };
        let bad = match key {
            "Ka" | "Kd" | "Ks" | "Ke" => numbers(&[3]),
            "Tf" => numbers(&[1, 3]),
            "Ns" | "Ni" | "d" | "Tr" => numbers(&[1]),
            "illum" => (args.len() != 1 || args[0].parse::<i32>().is_err())
                .then(|| format!("`illum` needs one integer, got `{}`", args.join(" "))),
            "newmtl" => args
                .is_empty()
                .then(|| "`newmtl` needs a material name".to_string()),
            _ => None,
        };
        if let Some(why) = bad {
            return Err((n + 1, why));
        }
    }
    Ok(())
}

/// Find the first OBJ line tobj would refuse or misread (an error naming the line): checked
/// before tobj reads the file, because a face index before the first element overflows
/// inside tobj instead of being refused.
fn locate_bad_line(text: &str) -> Option<(usize, String)> {
    let (mut v, mut vt, mut vn) = (0i64, 0i64, 0i64);
    for (n, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        let args: Vec<&str> = words.collect();
        let numbers = |need: usize, most: usize| -> Option<String> {
            if args.len() < need || args.len() > most {
                return Some(format!("`{key}` needs {need} numbers, got {}", args.len()));
            }
            args.iter()
                .find(|a| a.parse::<f64>().is_err())
                .map(|a| format!("`{a}` is not a number"))
        };
        let bad = match key {
            "v" => {
                v += 1;
                numbers(3, 7)
            }
            "vt" => {
                vt += 1;
                numbers(1, 3)
            }
            "vn" => {
                vn += 1;
                numbers(3, 3)
            }
            "f" => {
                if args.len() < 3 {
                    Some(format!(
                        "a face needs at least 3 vertices, got {}",
                        args.len()
                    ))
                } else {
                    args.iter().find_map(|a| {
                        for (k, part) in a.split('/').enumerate() {
                            if part.is_empty() && k > 0 {
                                continue;
                            }
                            let count = [v, vt, vn][k.min(2)];
                            match part.parse::<i64>() {
                                Ok(i) if i != 0 && i.abs() <= count => {}
                                Ok(i) => {
                                    return Some(format!(
                                        "face index {i} refers to a missing element ({count} defined)"
                                    ));
                                }
                                Err(_) => return Some(format!("`{a}` is not a face vertex")),
                            }
                        }
                        None
                    })
                }
            }
            _ => None,
        };
        if let Some(why) = bad {
            return Some((n + 1, why));
        }
    }
    None
}
