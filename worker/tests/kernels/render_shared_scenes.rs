//! Every glTF and OBJ scene in `../shared/scenes` loads and renders a non-black, NaN-free frame
//! from its own first camera or the automatic camera that frames its bounding box.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{LoadOptions, load};
use glimpse_common::shared_dir::shared_scenes_dir;
use glimpse_worker::render::Renderer;

fn scene_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            scene_files(&path, out);
        } else if matches!(
            path.extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase)
                .as_deref(),
            Some("gltf" | "glb" | "obj")
        ) {
            out.push(path);
        }
    }
}

#[test]
fn every_shared_scene_renders_a_lit_nan_free_frame() {
    let dir = shared_scenes_dir();
    let mut files = Vec::new();
    scene_files(&dir, &mut files);
    assert!(
        files.len() >= 5,
        "expected the shared scenes in {}, found {files:?}",
        dir.display()
    );
    let settings = RenderSettings {
        spp: 1,
        light_samples: 1,
        max_specular_depth: 4,
        background: [0.0; 3],
        ..RenderSettings::default()
    };
    let mut failures = Vec::new();
    for path in &files {
        let scene = match load(
            path,
            &LoadOptions {
                default_light: true,
                ..Default::default()
            },
        ) {
            Ok(s) => s,
            Err(e) => {
                failures.push(format!("{}: load failed: {e}", path.display()));
                continue;
            }
        };
        let (w, h) = (64, 48);
        let camera = match scene.cameras.first() {
            Some(c) => c.to_camera(w, h),
            None => scene.auto_camera(w, h),
        };
        let renderer = match Renderer::new(Arc::new(scene)) {
            Ok(r) => r,
            Err(e) => {
                failures.push(format!("{}: {e}", path.display()));
                continue;
            }
        };
        let frame = renderer.render(&camera, &settings, 1).unwrap();
        let finite = frame
            .radiance
            .iter()
            .flatten()
            .all(|v| v.is_finite() && *v >= 0.0);
        let lit = frame
            .radiance
            .iter()
            .filter(|c| c.iter().any(|&v| v > 1e-6))
            .count();
        if !finite {
            failures.push(format!("{}: NaN or negative radiance", path.display()));
        }
        if lit == 0 {
            failures.push(format!("{}: black frame", path.display()));
        }
        println!(
            "{}: {lit} lit pixels of {}",
            path.display(),
            frame.pixel_count()
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
