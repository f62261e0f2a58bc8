//! Job specification: the documented format (common/src/job.rs), defaults, field-naming errors with lines, camera
//! paths per frame, warnings for fields a scene cannot use, canonical hashing.

use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use glimpse_common::Error;
use glimpse_common::job::{JobSpec, Mode, QualityPreset};
use glimpse_common::render_settings::Environment;
use glimpse_common::scene::{Material, Mesh, Scene, SceneCamera};

const ISSUE_EXAMPLE: &str = r#"
scene = "scenes/atrium.gltf"      # relative to the job file
mode = "walkthrough"              # "dynamic", or "full" (every frame fully ray traced)
frames = 200
fps = 25
size = [640, 480]
seed = 1
[camera]                          # optional if the scene has an animated camera
keys = [ { t = 0.0, from = [0,1.6,8], at = [0,1.6,0], fov_deg = 50 },
         { t = 4.0, from = [3,1.6,2], at = [0,1.6,-2], fov_deg = 55 },
         { t = 8.0, from = [0,1.7,-6], at = [-4,1.5,-6], fov_deg = 50, up = [0, 1, 0] } ]
[display]                         # all optional, sensible defaults
screen_width_m = 0.5
viewing_distance_m = 0.6
peak_luminance = 100.0
[quality]
preset = "balanced"               # draft | balanced | final; individual thresholds override it
"#;

fn job_path() -> PathBuf {
    PathBuf::from("/jobs/demo/walk.toml")
}

fn parse(text: &str) -> glimpse_common::Result<JobSpec> {
    JobSpec::parse(text, &job_path())
}

/// The (field, message) of a JobField error, or a panic.
fn field_error(text: &str) -> (String, String) {
    match parse(text) {
        Err(Error::JobField {
            path,
            field,
            message,
        }) => {
            assert_eq!(path, job_path());
            (field, message)
        }
        other => panic!("expected a field error for:\n{text}\ngot {other:?}"),
    }
}

fn minimal(extra: &str) -> String {
    format!("scene = \"s.gltf\"\nframes = 10\n{extra}")
}

#[test]
fn the_issue_example_parses() {
    let job = parse(ISSUE_EXAMPLE).unwrap();
    assert_eq!(job.scene, PathBuf::from("/jobs/demo/scenes/atrium.gltf"));
    assert_eq!(job.mode, Mode::Walkthrough);
    assert_eq!(job.frames, 200);
    assert_eq!(job.fps, 25.0);
    assert_eq!(job.size, [640, 480]);
    assert_eq!(job.seed, 1);
    assert_eq!(job.quality.preset, QualityPreset::Balanced);
    assert_eq!(job.display.peak_luminance, 100.0);
    let keys = &job.camera.as_ref().unwrap().keys;
    assert_eq!(keys.len(), 3);
    assert_eq!(keys[1].from, [3.0, 1.6, 2.0]);
    assert_eq!(keys[2].up, Some([0.0, 1.0, 0.0]));
    assert_eq!(job.camera_path().unwrap().unwrap().keys().len(), 3);
    assert!(job.photons.is_none());

    // The same keys as an array of tables.
    let tables = r#"
scene = "a.glb"
frames = 3
[[camera.keys]]
t = 0
from = [0, 1.6, 8]
at = [0, 1.6, 0]
fov_deg = 50
[[camera.keys]]
t = 1
from = [1, 1.6, 8]
at = [0, 1.6, 0]
fov_deg = 50
"#;
    assert_eq!(
        parse(tables)
            .unwrap()
            .camera_path()
            .unwrap()
            .unwrap()
            .keys()
            .len(),
        2
    );
}

#[test]
fn only_scene_and_frames_are_required() {
    let job = parse(&minimal("")).unwrap();
    assert_eq!(job.mode, Mode::Walkthrough);
    assert_eq!((job.fps, job.size, job.seed), (25.0, [640, 480], 1));
    assert_eq!(job.display.screen_width_m, 0.5);
    assert_eq!(job.display.viewing_distance_m, 0.6);
    assert_eq!(job.quality, Default::default());
    assert_eq!(job.render, Default::default());
    assert!(job.camera.is_none() && job.photons.is_none());
    assert!(!job.default_light && !job.load_options().default_light);
    assert!(
        parse(&minimal("default_light = true"))
            .unwrap()
            .load_options()
            .default_light
    );
    assert!((job.frame_time(50) - 2.0).abs() < 1e-12);

    assert_eq!(field_error("frames = 10\n").0, "scene");
    let (field, message) = field_error("scene = \"s.gltf\"\n");
    assert_eq!(field, "frames");
    assert!(message.contains("missing"), "{message}");
    // A camera key without its fov.
    let (field, _) = field_error(&minimal(
        "[camera]\nkeys = [ { t = 0, from = [0,0,1], at = [0,0,0] } ]\n",
    ));
    assert_eq!(field, "camera.keys[0].fov_deg");
}

#[test]
fn unknown_keys_are_errors_naming_the_key_and_line() {
    let (field, message) = field_error("scene = \"s.gltf\"\nframes = 10\nfsp = 30\n");
    assert_eq!(field, "fsp");
    assert!(
        message.contains("line 3") && message.contains("fsp"),
        "{message}"
    );

    let (field, _) = field_error(&minimal("[display]\nscreen_width = 0.4\n"));
    assert_eq!(field, "display.screen_width");
    let (field, _) = field_error(&minimal("[render]\nsamples = 4\n"));
    assert_eq!(field, "render.samples");
    let (field, _) = field_error(&minimal("[quality.aqm]\nfoo = 1\n"));
    assert_eq!(field, "quality.aqm.foo");
    let (field, _) = field_error(&minimal("[photonz]\n"));
    assert_eq!(field, "photonz");
    let (field, message) = field_error(&minimal(
        "[camera]\nkeys = [\n  { t = 0, from = [0,0,1], at = [0,0,0], fov_deg = 40 },\n  { t = 1, from = [0,0,2], at = [0,0,0], fov = 40 },\n]\n",
    ));
    assert_eq!(field, "camera.keys[1].fov");
    assert!(message.contains("line 6"), "{message}");
}

#[test]
fn wrong_types_and_values_name_the_field() {
    assert_eq!(field_error(&minimal("mode = \"fast\"")).0, "mode");
    assert_eq!(
        field_error("scene = \"s.gltf\"\nframes = \"ten\"\n").0,
        "frames"
    );
    assert_eq!(field_error(&minimal("size = [640]")).0, "size");
    assert_eq!(field_error(&minimal("size = [640, -480]")).0, "size[1]");
    assert_eq!(
        field_error(&minimal("[quality]\npreset = \"best\"")).0,
        "quality.preset"
    );
    assert_eq!(field_error("scene = \"s.gltf\"\nframes = 0\n").0, "frames");
    assert_eq!(field_error(&minimal("fps = 0")).0, "fps");
    assert_eq!(field_error(&minimal("fps = nan")).0, "fps");
    assert_eq!(
        field_error(&minimal("[display]\npeak_luminance = -1")).0,
        "display.peak_luminance"
    );
    assert_eq!(field_error(&minimal("[render]\nspp = 0")).0, "render.spp");
    assert_eq!(field_error("scene = \"s.ply\"\nframes = 1\n").0, "scene");
}

#[test]
fn image_size_limits() {
    let (field, message) = field_error(&minimal("size = [0, 480]"));
    assert_eq!(field, "size");
    assert!(message.contains("at least 1×1"), "{message}");
    let (field, message) = field_error(&minimal("size = [100000, 100000]"));
    assert_eq!(field, "size");
    assert!(
        message.contains("limit") && message.contains("16384") && message.contains("line 3"),
        "{message}"
    );
}

fn keys(entries: &[&str]) -> String {
    minimal(&format!("[camera]\nkeys = [\n{}\n]\n", entries.join(",\n")))
}

#[test]
fn bad_camera_keys_name_the_key() {
    let good = "{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }";
    let (field, message) = field_error(&keys(&[
        good,
        "{ t = 1, from = [nan, 1, 5], at = [0,1,0], fov_deg = 50 }",
    ]));
    assert_eq!(field, "camera.keys[1].from");
    assert!(
        message.contains("finite") && message.contains("line 6"),
        "{message}"
    );

    for fov in ["0", "180", "-10", "nan", "inf"] {
        let (field, message) = field_error(&keys(&[
            good,
            good.replace("t = 0", "t = 1").as_str(),
            &format!("{{ t = 2, from = [0,1,5], at = [0,1,0], fov_deg = {fov} }}"),
        ]));
        assert_eq!(field, "camera.keys[2].fov_deg", "fov {fov}");
        assert!(message.contains("(0, 180)"), "{message}");
    }
    let (field, _) = field_error(&keys(&[good, good]));
    assert_eq!(field, "camera.keys[1].t", "times must increase");
    let (field, _) = field_error(&keys(&[]));
    assert_eq!(field, "camera.keys");
    let (field, _) = field_error(&keys(&[
        "{ t = 0, from = [0,1,5], at = [0,1,5], fov_deg = 50 }",
    ]));
    assert_eq!(field, "camera.keys[0].at");
    let (field, _) = field_error(&keys(&[
        "{ t = 0, from = [0,5,0], at = [0,0,0], fov_deg = 50 }",
    ]));
    assert_eq!(
        field, "camera.keys[0].up",
        "looking straight down with the default up"
    );
    let (field, _) = field_error(&keys(&[
        "{ t = 0, from = [0,5,0], at = [0,0,0], fov_deg = 50, up = [0,0,-1] }",
        "{ t = 1, from = [0,5,0], at = [0,0,0], fov_deg = 50, up = [0,0,0] }",
    ]));
    assert_eq!(field, "camera.keys[1].up");
    // Interpolated `from` and `at` meeting mid-path is caught up front.
    let (field, message) = field_error(&keys(&[
        "{ t = 0, from = [0,0,1], at = [0,0,-1], fov_deg = 50 }",
        "{ t = 0.16, from = [0,0,-1], at = [0,0,1], fov_deg = 50 }",
    ]));
    assert_eq!(field, "camera.keys");
    assert!(message.contains("frame 2"), "{message}");
}

#[test]
fn toml_syntax_errors_give_the_line() {
    let text = "scene = \"s.gltf\"\nframes = 10\n[camera\nkeys = []\n";
    match parse(text) {
        Err(Error::JobSyntax {
            path,
            line,
            message,
        }) => {
            assert_eq!(path, job_path());
            assert_eq!(line, 3, "{message}");
            let shown = parse(text).unwrap_err().to_string();
            assert!(shown.starts_with("/jobs/demo/walk.toml:3:"), "{shown}");
        }
        other => panic!("{other:?}"),
    }
    match parse("scene = \"s.gltf\"\nframes = 10\nframes = 11\n") {
        Err(Error::JobSyntax { line, .. }) => assert_eq!(line, 3),
        other => panic!("duplicate key: {other:?}"),
    }
}

fn scene_with(camera: Option<SceneCamera>, material: Material) -> Scene {
    let mut scene = Scene {
        meshes: vec![Mesh {
            object_id: 1,
            name: "tri".into(),
            material: 0,
            positions: vec![DVec3::ZERO.as_vec3(), glam::Vec3::X, glam::Vec3::Y],
            indices: vec![[0, 1, 2]],
            ..Default::default()
        }],
        materials: vec![material],
        cameras: camera.into_iter().collect(),
        ..Default::default()
    };
    scene.digest = scene.compute_digest();
    scene
}

fn a_scene_camera() -> SceneCamera {
    SceneCamera {
        name: "cam".into(),
        position: DVec3::new(1.0, 2.0, 3.0),
        rotation: DQuat::from_rotation_y(0.3),
        yfov_deg: 40.0,
        aspect_ratio: Some(4.0 / 3.0),
    }
}

#[test]
fn cameras_per_frame() {
    let job = parse(ISSUE_EXAMPLE).unwrap();
    let scene = scene_with(None, Material::default());
    // Frame 0 is key 0; frame 100 (t = 4 s) is key 1, exactly.
    let c0 = job.camera_at_frame(&scene, 0).unwrap();
    assert!((c0.position - DVec3::new(0.0, 1.6, 8.0)).length() < 1e-12);
    assert!((c0.forward() - DVec3::NEG_Z).length() < 1e-12);
    assert_eq!((c0.width, c0.height, c0.yfov_deg), (640, 480, 50.0));
    let c100 = job.camera_at_frame(&scene, 100).unwrap();
    assert!((c100.position - DVec3::new(3.0, 1.6, 2.0)).length() < 1e-12);
    assert!((c100.yfov_deg - 55.0).abs() < 1e-12);
    // In between: moving, fov between its keys.
    let c50 = job.camera_at_frame(&scene, 50).unwrap();
    assert!(c50.yfov_deg > 50.0 && c50.yfov_deg < 55.0);
    assert!((c50.position - c0.position).length() > 0.1);
    let c199 = job.camera_at_frame(&scene, 199).unwrap();
    assert!(c199.position.is_finite());
    let err = job.camera_at_frame(&scene, 200).unwrap_err().to_string();
    assert!(err.contains("out of range"), "{err}");

    // No [camera]: the scene's first camera, the same every frame.
    let job = parse(&minimal("size = [320, 240]")).unwrap();
    let with_cam = scene_with(Some(a_scene_camera()), Material::default());
    let a = job.camera_at_frame(&with_cam, 0).unwrap();
    let b = job.camera_at_frame(&with_cam, 9).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.position, DVec3::new(1.0, 2.0, 3.0));
    assert_eq!((a.width, a.height, a.yfov_deg), (320, 240, 40.0));
    assert!(job.validate_for_scene(&with_cam).is_ok());

    // Neither: an error that says `[camera]` is required.
    match job.camera_at_frame(&scene, 0) {
        Err(Error::JobField { field, message, .. }) => {
            assert_eq!(field, "camera");
            assert!(message.contains("[camera]"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    assert!(job.validate_for_scene(&scene).is_err());
}

#[test]
fn warnings_for_fields_the_scene_cannot_use() {
    let diffuse = scene_with(Some(a_scene_camera()), Material::default());
    let mirror = scene_with(
        Some(a_scene_camera()),
        Material {
            mirror: true,
            ..Material::default()
        },
    );
    let example = parse(ISSUE_EXAMPLE).unwrap();
    assert!(
        example.warnings_for_scene(&diffuse).is_empty(),
        "200 frames at 25 fps use a path to t = 8 s fully: {:?}",
        example.warnings_for_scene(&diffuse)
    );
    let plain = parse(&minimal("")).unwrap();
    assert!(
        plain.warnings_for_scene(&diffuse).is_empty(),
        "{:?}",
        plain.warnings_for_scene(&diffuse)
    );

    let depth = parse(&minimal("[render]\nmax_specular_depth = 3\n")).unwrap();
    let w = depth.warnings_for_scene(&diffuse);
    assert!(
        w.len() == 1 && w[0].contains("render.max_specular_depth"),
        "{w:?}"
    );
    assert!(depth.warnings_for_scene(&mirror).is_empty());

    let area = parse(&minimal("[render]\nlight_samples = 4\n")).unwrap();
    assert!(area.warnings_for_scene(&diffuse)[0].contains("light_samples"));
    let lamp = scene_with(
        None,
        Material {
            emission: [1.0; 3],
            ..Material::default()
        },
    );
    assert!(area.warnings_for_scene(&lamp).is_empty());

    let full = parse(&minimal(
        "mode = \"full\"\n[photons]\n[quality]\npreset = \"final\"\n",
    ))
    .unwrap();
    let w = full.warnings_for_scene(&diffuse).join("\n");
    assert!(w.contains("`photons`") && w.contains("`quality`"), "{w}");
    let walk = parse(&minimal("[photons]\n[quality]\npreset = \"final\"\n")).unwrap();
    let w = walk.warnings_for_scene(&diffuse).join("\n");
    assert!(w.contains("`photons`") && !w.contains("`quality`"), "{w}");
    let dynamic = parse(&minimal("mode = \"dynamic\"\n[photons]\n")).unwrap();
    assert!(dynamic.warnings_for_scene(&diffuse).is_empty());

    // Aspect mismatch with the scene camera the job falls back to.
    let square = parse(&minimal("size = [256, 256]")).unwrap();
    assert!(square.warnings_for_scene(&diffuse)[0].contains("aspect"));

    // A path longer than the frames, and frames beyond the path.
    let short = parse(&keys(&[
        "{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }",
        "{ t = 100, from = [1,1,5], at = [0,1,0], fov_deg = 50 }",
    ]))
    .unwrap();
    assert!(short.warnings_for_scene(&diffuse)[0].contains("not rendered"));
    let long = parse(&keys(&[
        "{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }",
        "{ t = 0.1, from = [1,1,5], at = [0,1,0], fov_deg = 50 }",
    ]))
    .unwrap();
    assert!(long.warnings_for_scene(&diffuse)[0].contains("holds still"));
}

#[test]
fn canonical_form_and_content_hash() {
    let scene = scene_with(None, Material::default());
    let a = parse(&minimal(
        "seed = 1\n[camera]\nkeys = [{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }]",
    ))
    .unwrap();
    // Same job, written differently: other order, defaults spelled out, integers as floats.
    let b = JobSpec::parse(
        "frames = 10\nfps = 25.0\nmode = \"walkthrough\"\nscene = \"s.gltf\"\n[camera]\nkeys = [{ fov_deg = 50.0, at = [0.0,1,0], from = [0,1.0,5], t = 0.0, up = [0,1,0] }]\n",
        Path::new("/elsewhere/job.toml"),
    )
    .unwrap();
    assert_ne!(a.canonical_json(), b.canonical_json(), "scene paths differ");
    let b_here = JobSpec::parse(
        "frames = 10\nfps = 25.0\nmode = \"walkthrough\"\nscene = \"s.gltf\"\n[camera]\nkeys = [{ fov_deg = 50.0, at = [0.0,1,0], from = [0,1.0,5], t = 0.0 }]\n",
        &job_path(),
    )
    .unwrap();
    assert_eq!(a.canonical_json(), b_here.canonical_json());
    assert_eq!(a.canonical_hash(), b_here.canonical_hash());
    assert_ne!(a.canonical_hash(), b.canonical_hash());
    assert_eq!(a.content_hash(&scene), b_here.content_hash(&scene));
    // The content hash ignores where the scene file is, not what it holds or the settings.
    let b_up = JobSpec::parse(
        "frames = 10\nscene = \"s.gltf\"\n[camera]\nkeys = [{ fov_deg = 50, at = [0,1,0], from = [0,1,5], t = 0, up = [0,1,0] }]\n",
        Path::new("/elsewhere/job.toml"),
    )
    .unwrap();
    assert_ne!(
        a.content_hash(&scene),
        b_up.content_hash(&scene),
        "explicit up is part of the spec"
    );
    let seed2 = parse(&minimal(
        "seed = 2\n[camera]\nkeys = [{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }]",
    ))
    .unwrap();
    assert_ne!(a.content_hash(&scene), seed2.content_hash(&scene));
    let other_scene = scene_with(
        None,
        Material {
            base_color: [0.1; 3],
            ..Material::default()
        },
    );
    assert_ne!(a.content_hash(&scene), a.content_hash(&other_scene));
    let moved = JobSpec::parse(
        &minimal(
            "seed = 1\n[camera]\nkeys = [{ t = 0, from = [0,1,5], at = [0,1,0], fov_deg = 50 }]",
        ),
        Path::new("/moved/job.toml"),
    )
    .unwrap();
    assert_eq!(a.content_hash(&scene), moved.content_hash(&scene));
}

#[test]
fn load_reads_the_file_and_resolves_the_scene_next_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("job.toml");
    std::fs::write(&path, minimal("")).unwrap();
    let job = JobSpec::load(&path).unwrap();
    assert_eq!(job.scene, dir.path().join("s.gltf"));
    assert_eq!(job.source, path);
    let missing = dir.path().join("missing.toml");
    match JobSpec::load(&missing) {
        Err(Error::Io { path, .. }) => assert_eq!(path, missing),
        other => panic!("{other:?}"),
    }
    let absolute = parse("scene = \"/data/x.obj\"\nframes = 1\n").unwrap();
    assert_eq!(absolute.scene, PathBuf::from("/data/x.obj"));
}

#[test]
fn the_repository_example_job_parses() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/atrium-walkthrough.toml");
    if !path.exists() {
        eprintln!("{} not written yet", path.display());
        return;
    }
    let job = JobSpec::load(&path).unwrap_or_else(|e| panic!("{e}"));
    assert!(job.frames >= 1);
    assert!(
        job.camera_path().unwrap().is_some(),
        "the example walks its own camera path"
    );
}

#[test]
fn messages_read_as_file_field_and_line() {
    let shown = parse(&minimal("[camera]\n")).unwrap_err().to_string();
    assert_eq!(
        shown,
        "/jobs/demo/walk.toml: field `camera.keys`: missing field `keys` (line 3)"
    );
    let shown = parse(&minimal("[render]\nspp = -1"))
        .unwrap_err()
        .to_string();
    assert!(
        shown.starts_with("/jobs/demo/walk.toml: field `render.spp`:")
            && shown.ends_with("(line 4)"),
        "{shown}"
    );
}

#[test]
fn canonical_json_round_trips_through_a_worker() {
    let job = parse(ISSUE_EXAMPLE).unwrap();
    let back = JobSpec::from_canonical_json(&job.canonical_json()).unwrap();
    let scene = scene_with(None, Material::default());
    assert_eq!(back.canonical_json(), job.canonical_json());
    for frame in [0, 37, 199] {
        assert_eq!(
            back.camera_at_frame(&scene, frame).unwrap(),
            job.camera_at_frame(&scene, frame).unwrap()
        );
    }
    // Validation runs again on the way in.
    let bad = job
        .canonical_json()
        .replace("\"fov_deg\":55.0", "\"fov_deg\":180.0");
    assert_ne!(bad, job.canonical_json());
    match JobSpec::from_canonical_json(&bad) {
        Err(Error::Invalid { field, .. }) => assert_eq!(field, "camera.keys[1].fov_deg"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn photon_fields_parse_and_errors_name_field_and_line() {
    let job = parse(&minimal(
        "mode = \"dynamic\"\n[photons]\ninitial_per_frame = 2000\nd_thr_pct = 5.0\n\
         max_doublings = 3\nmax_window_frames = 12\nelement_size = 0.05\ntemporal = false\n",
    ))
    .unwrap();
    let p = job.photon_settings();
    assert_eq!(p.initial_per_frame, 2000);
    assert_eq!(p.d_thr_pct, 5.0);
    assert_eq!(p.max_doublings, 3);
    assert_eq!(p.max_window_frames, 12);
    assert_eq!(p.element_size, Some(0.05));
    assert!(!p.temporal);
    // Unset: the spec's defaults (element size derived from the scene).
    let p = parse(&minimal("mode = \"dynamic\"\n"))
        .unwrap()
        .photon_settings();
    assert_eq!(
        p,
        glimpse_common::photon_settings::PhotonSettings::default()
    );
    assert_eq!(p.element_size, None);

    let (field, message) = field_error(&minimal("[photons]\n\nd_thr_pct = -2\n"));
    assert_eq!(field, "photons.d_thr_pct");
    assert!(message.contains("line 5"), "{message}");
    let (field, message) = field_error(&minimal("[photons]\nelement_size = 0.0\n"));
    assert_eq!(field, "photons.element_size");
    assert!(message.contains("line 4"), "{message}");
    let (field, _) = field_error(&minimal("[photons]\nphotons_per_frame = 10\n"));
    assert_eq!(field, "photons.photons_per_frame");
    let (field, message) = field_error(&minimal("[photons]\ntemporal = \"yes\"\n"));
    assert_eq!(field, "photons.temporal");
    assert!(message.contains("line 4"), "{message}");
    // The canonical form round-trips with the photon settings.
    let job = parse(&minimal(
        "mode = \"dynamic\"\n[photons]\nmax_doublings = 2\n",
    ))
    .unwrap();
    let back = JobSpec::from_canonical_json(&job.canonical_json()).unwrap();
    assert_eq!(back.photon_settings().max_doublings, 2);
}

/// `[[motion]]`: job-file keys move a named object of the scene in dynamic mode; a wrong object
/// name or key is an error naming the field; other modes warn that it is ignored.
#[test]
fn job_file_motion_moves_the_named_object() {
    let dir = tempfile::tempdir().unwrap();
    let scene_path = glimpse_common::example::write_room(dir.path()).unwrap();
    let job = |mode: &str, object: &str| {
        format!(
            "scene = {:?}\nmode = \"{mode}\"\nframes = 3\nfps = 1\n\
             [[motion]]\nobject = \"{object}\"\n\
             keys = [ {{ t = 0.0 }}, {{ t = 2.0, translation = [1.0, 0.0, 0.0] }} ]\n",
            scene_path.display().to_string()
        )
    };
    let job_path = dir.path().join("job.toml");
    let spec = JobSpec::parse(&job("dynamic", "box_diffuse"), &job_path).unwrap();
    assert_eq!(spec.motion.len(), 1);
    let (scene, animation) = spec.load_animated_scene().unwrap();
    assert!(!animation.is_static());
    let moved = animation.pose_scene(&scene, 1.0);
    let index = scene
        .meshes
        .iter()
        .position(|m| m.name == "box_diffuse")
        .unwrap();
    let (rest, posed) = (&scene.meshes[index], &moved.meshes[index]);
    for (a, b) in rest.positions.iter().zip(&posed.positions) {
        assert!(
            (b.x - a.x - 0.5).abs() < 1e-4 && (b.y - a.y).abs() < 1e-5,
            "{a} → {b}"
        );
    }
    let floor = scene.meshes.iter().position(|m| m.name == "floor").unwrap();
    assert_eq!(scene.meshes[floor].positions, moved.meshes[floor].positions);
    assert!(spec.warnings_for_scene(&scene).is_empty());

    let wrong = JobSpec::parse(&job("dynamic", "no_such_object"), &job_path).unwrap();
    let err = wrong.load_animated_scene().unwrap_err().to_string();
    assert!(
        err.contains("motion[0]") && err.contains("no_such_object"),
        "{err}"
    );
    let typo = job("dynamic", "box_diffuse").replace("translation", "translate");
    assert!(matches!(
        JobSpec::parse(&typo, &job_path),
        Err(Error::JobField { ref field, .. }) if field.starts_with("motion")
    ));
    let walk = JobSpec::parse(&job("walkthrough", "box_diffuse"), &job_path).unwrap();
    let warnings = walk.warnings_for_scene(&scene);
    assert!(
        warnings.iter().any(|w| w.contains("`motion` is ignored")),
        "{warnings:?}"
    );
}

#[test]
fn indirect_field_parses_and_errors_name_it() {
    use glimpse_common::job::Indirect;
    let plain = parse(&minimal("")).unwrap();
    assert_eq!(plain.indirect, Indirect::None);
    assert!(!plain.photon_indirect());
    let gi = parse(&minimal(
        "indirect = \"photons\"\n[photons]\nd_thr_pct = 5\n",
    ))
    .unwrap();
    assert_eq!(gi.indirect, Indirect::Photons);
    assert!(gi.photon_indirect());
    // `[photons]` is used by a walkthrough with photon indirect light: no warning.
    let diffuse = scene_with(None, Material::default());
    let w = gi.warnings_for_scene(&diffuse).join("\n");
    assert!(!w.contains("`photons`"), "{w}");
    // The canonical form of a job without the field is unchanged (its cache keys too).
    assert!(!plain.canonical_json().contains("indirect"));
    assert!(gi.canonical_json().contains("\"indirect\":\"photons\""));

    let (field, message) = field_error(&minimal("indirect = \"radiosity\"\n"));
    assert_eq!(field, "indirect");
    assert!(
        message.contains("photons") && message.contains("line 3"),
        "{message}"
    );
    let (field, message) = field_error(&minimal("mode = \"dynamic\"\nindirect = \"none\"\n"));
    assert_eq!(field, "indirect");
    assert!(message.contains("always"), "{message}");
    assert!(
        parse(&minimal("mode = \"dynamic\"\nindirect = \"photons\"\n"))
            .unwrap()
            .photon_indirect()
    );
}

#[test]
fn display_transform_is_parsed_and_validated_in_display_only() {
    use glimpse_common::display::{ExposureSpec, ToneCurve};
    let d = parse(&minimal("")).unwrap().display;
    assert_eq!(d.exposure, ExposureSpec::Auto);
    assert_eq!(d.tone_curve, ToneCurve::Filmic);
    assert_eq!(d.fixed_exposure(), None);
    let d = parse(&minimal("[display]\nexposure = 4\ntone_curve = \"clip\"\n"))
        .unwrap()
        .display;
    assert_eq!(
        (d.fixed_exposure(), d.tone_curve),
        (Some(4.0), ToneCurve::Clip)
    );
    let d = parse(&minimal("[display]\nexposure_ev = -2\n"))
        .unwrap()
        .display;
    assert_eq!(d.fixed_exposure(), Some(0.25));
    for (extra, field) in [
        ("[display]\nexposure = 0\n", "display.exposure"),
        ("[display]\nexposure = -1.5\n", "display.exposure"),
        (
            "[display]\nexposure = 2\nexposure_ev = 1\n",
            "display.exposure_ev",
        ),
        ("[display]\nexposure_ev = 1e9\n", "display.exposure_ev"),
        (
            "[display]\nblack_luminance = 200\n",
            "display.black_luminance",
        ),
        (
            "[display]\nambient_luminance = -1\n",
            "display.ambient_luminance",
        ),
        ("[quality.aqm]\nexposure = 2\n", "quality.aqm.exposure"),
        (
            "[quality.aqm]\npeak_luminance = 200\n",
            "quality.aqm.peak_luminance",
        ),
    ] {
        let (path, message) = field_error(&minimal(extra));
        assert_eq!(path, field, "{extra}: {message}");
    }
    for bad in [
        "[display]\nexposure = \"bright\"\n",
        "[display]\ntone_curve = \"reinhard\"\n",
    ] {
        assert!(parse(&minimal(bad)).is_err(), "{bad} accepted");
    }
}

#[test]
fn aqm_values_a_worker_would_refuse_fail_at_submission_naming_the_field() {
    for (table, field) in [
        ("ppd = -1", "quality.aqm.ppd"),
        ("beta = 0", "quality.aqm.beta"),
        ("pad_px = 100000", "quality.aqm.pad_px"),
        ("downscale = 1000000", "quality.aqm.downscale"),
        ("csf_lut_levels = 1", "quality.aqm.csf_lut_levels"),
        ("drift_velocity = -1", "quality.aqm.drift_velocity"),
    ] {
        let (got, message) = field_error(&minimal(&format!("[quality.aqm]\n{table}\n")));
        assert_eq!(got, field, "{table}: {message}");
    }
    // The display's own fields are rejected in `[quality.aqm]` (set in `[display]`).
    let (got, _) = field_error(&minimal("[quality.aqm]\nexposure = -1\n"));
    assert_eq!(got, "quality.aqm.exposure");
    // In range: accepted.
    parse(&minimal("[quality.aqm]\npad_px = 64\nbeta = 4\n")).unwrap();
}

#[test]
fn an_environment_light_is_validated_and_lets_a_scene_without_lights_load() {
    let ok = parse(&minimal("[render]\nenvironment = [0.5, 0.6, 0.7]\n")).unwrap();
    assert_eq!(
        ok.render.environment,
        Some(Environment::Uniform([0.5, 0.6, 0.7]))
    );
    assert!(ok.load_options().environment.is_some());
    assert!(
        parse(&minimal(""))
            .unwrap()
            .load_options()
            .environment
            .is_none()
    );
    for (extra, says) in [
        ("[render]\nenvironment = [1.0, -1.0, 1.0]\n", "non-negative"),
        (
            "[render]\nenvironment = [1.0, 1.0, 1.0]\nbackground = [0.2, 0.2, 0.2]\n",
            "background",
        ),
    ] {
        let (field, message) = field_error(&minimal(extra));
        assert_eq!(field, "render.environment", "{extra}");
        assert!(message.contains(says), "{extra}: {message}");
    }
    // Photons trace the environment too: dynamic jobs and photon indirect light take it.
    for extra in [
        "mode = \"dynamic\"\n[render]\nenvironment = [1.0, 1.0, 1.0]\n",
        "indirect = \"photons\"\n[render]\nenvironment = [1.0, 1.0, 1.0]\n",
    ] {
        let spec = parse(&minimal(extra));
        assert!(spec.is_ok(), "{extra}: {:?}", spec.err());
    }
    // A scene with no light of its own loads when the job lights it.
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("dark.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let refused = glimpse_common::scene::load(&obj, &Default::default()).unwrap_err();
    assert!(refused.to_string().contains("environment"), "{refused}");
    glimpse_common::scene::load(
        &obj,
        &glimpse_common::scene::LoadOptions {
            environment: Some(Environment::Uniform([1.0; 3])),
            ..Default::default()
        },
    )
    .unwrap();
}

#[test]
fn an_image_environment_is_resolved_against_the_job_file_and_validated() {
    let job = parse(&minimal(
        "[render]\nenvironment = \"maps/studio.hdr\"\nenvironment_rotation_deg = 90\n\
         environment_intensity = 2.5\n",
    ))
    .unwrap();
    assert_eq!(
        job.render.environment,
        Some(Environment::Image(PathBuf::from(
            "/jobs/demo/maps/studio.hdr"
        )))
    );
    assert_eq!(job.render.environment_rotation_deg, 90.0);
    assert_eq!(job.render.environment_intensity, 2.5);
    assert_eq!(job.load_options().environment, job.render.environment);
    // The built-in sky is a name, not a file.
    let sky = parse(&minimal("[render]\nenvironment = \"sky\"\n")).unwrap();
    assert!(
        sky.render
            .environment
            .as_ref()
            .is_some_and(Environment::is_sky)
    );
    for (extra, field, says) in [
        (
            "[render]\nenvironment = \"studio.png\"\n",
            "render.environment",
            ".hdr or .exr",
        ),
        ("[render]\nenvironment = [1, 2]\n", "render", "[r, g, b]"),
        (
            "[render]\nenvironment = \"sky\"\nenvironment_intensity = -1\n",
            "render.environment_intensity",
            "non-negative",
        ),
        (
            "[render]\nenvironment = \"sky\"\nenvironment_rotation_deg = nan\n",
            "render.environment_rotation_deg",
            "finite",
        ),
    ] {
        match parse(&minimal(extra)) {
            Err(Error::JobField {
                field: got,
                message,
                ..
            }) => {
                assert!(got.starts_with(field), "{extra}: field {got}");
                assert!(message.contains(says), "{extra}: {message}");
            }
            Err(other) => assert!(other.to_string().contains(says), "{extra}: {other}"),
            Ok(_) => panic!("accepted: {extra}"),
        }
    }
}

/// A scene loaded with an image environment carries the image (and its digest changes with
/// it); an image that cannot be read is an error naming the file.
#[test]
fn the_loader_reads_hdr_and_exr_environments() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("tri.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let load = |env: Environment| {
        glimpse_common::scene::load(
            &obj,
            &glimpse_common::scene::LoadOptions {
                environment: Some(env),
                ..Default::default()
            },
        )
    };
    // Radiance .hdr (RGBE), 8×4, a gradient.
    let hdr = dir.path().join("grad.hdr");
    let pixels: Vec<image::Rgb<f32>> = (0..32)
        .map(|i| image::Rgb([i as f32 * 0.5, 1.0, 0.25]))
        .collect();
    let file = std::fs::File::create(&hdr).unwrap();
    image::codecs::hdr::HdrEncoder::new(file)
        .encode(&pixels, 8, 4)
        .unwrap();
    let scene = load(Environment::Image(hdr.clone())).unwrap();
    let env = scene.environment.as_ref().expect("the image is loaded");
    assert_eq!((env.width, env.height), (8, 4));
    assert!(
        (env.texel(3, 2)[0] - 9.5).abs() < 0.1,
        "{:?}",
        env.texel(3, 2)
    );
    // OpenEXR, through the frame writer.
    let exr = dir.path().join("grey.exr");
    let camera =
        glimpse_common::camera::Camera::look_at(DVec3::Z, DVec3::ZERO, DVec3::Y, 40.0, 8, 4)
            .unwrap();
    let mut frame = glimpse_common::frame::Frame::new(camera);
    frame.radiance.iter_mut().for_each(|p| *p = [0.5, 0.5, 0.5]);
    glimpse_common::frame_io::write_exr(&exr, &frame).unwrap();
    let grey = load(Environment::Image(exr)).unwrap();
    assert_eq!(grey.environment.as_ref().unwrap().texel(1, 1), [0.5; 3]);
    assert_ne!(scene.digest, grey.digest);
    let sky = load(Environment::Image(Environment::SKY.into())).unwrap();
    assert!(sky.environment.is_some());
    let uniform = load(Environment::Uniform([1.0; 3])).unwrap();
    assert!(uniform.environment.is_none());
    // Missing and unreadable files name themselves.
    let missing = dir.path().join("nope.hdr");
    let err = load(Environment::Image(missing.clone())).unwrap_err();
    assert!(err.to_string().contains("nope.hdr"), "{err}");
    let junk = dir.path().join("junk.exr");
    std::fs::write(&junk, b"not an exr").unwrap();
    let err = load(Environment::Image(junk)).unwrap_err();
    assert!(err.to_string().contains("junk.exr"), "{err}");
}
