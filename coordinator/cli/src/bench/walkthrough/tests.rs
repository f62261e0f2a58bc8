//! The bench's configurations, its quality measures on synthetic frames, and one real run of a
//! tiny atrium job.

use glam::DVec3;

use super::*;
use glimpse_common::aqm_params::AqmParams;
use glimpse_common::camera::Camera;
use glimpse_common::display::{DisplayTransform, ToneCurve};
use glimpse_common::frame::Frame;

fn atrium_job() -> (String, PathBuf) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/atrium-walkthrough.toml");
    (std::fs::read_to_string(&path).unwrap(), path)
}

fn args(presets: &[&str], sweep: &[&str]) -> BenchWalkthroughArgs {
    BenchWalkthroughArgs {
        presets: presets.iter().map(|s| s.to_string()).collect(),
        sweep: sweep.iter().map(|s| s.to_string()).collect(),
        ..BenchWalkthroughArgs::default()
    }
}

#[test]
fn configurations_cover_full_presets_and_the_sweep_once_each() {
    let (toml, path) = atrium_job();
    let mut a = BenchWalkthroughArgs {
        run: BenchJobArgs {
            frames: Some(30),
            scale: Some(0.1),
            ..BenchJobArgs::default()
        },
        ..BenchWalkthroughArgs::default()
    };
    a.sweep = ["5", "10", "20", "40"].map(String::from).to_vec();
    let configs = configurations(&toml, &path, &a).unwrap();
    let names: Vec<&str> = configs.iter().map(|c| c.name.as_str()).collect();
    // The atrium's preset is balanced (10 %): its 10 % sweep point is the balanced run.
    assert_eq!(
        names,
        [
            "full",
            "draft",
            "balanced",
            "final",
            "balanced@split5",
            "balanced@split20",
            "balanced@split40"
        ]
    );
    let thresholds: Vec<Option<f64>> = configs.iter().map(|c| c.split_threshold_pct).collect();
    assert_eq!(
        thresholds,
        [
            None,
            Some(15.0),
            Some(10.0),
            Some(5.0),
            Some(5.0),
            Some(20.0),
            Some(40.0)
        ]
    );
    for c in &configs {
        let spec = JobSpec::parse(&c.toml, &path).unwrap();
        assert_eq!(spec.frames, 30, "{}", c.name);
        assert_eq!(spec.size, [64, 36], "{}", c.name);
        let want = if c.name == "full" {
            glimpse_common::job::Mode::Full
        } else {
            glimpse_common::job::Mode::Walkthrough
        };
        assert_eq!(spec.mode, want, "{}", c.name);
    }
    // The final preset and a 5 % sweep at balanced are different jobs (other thresholds).
    let final_q = JobSpec::parse(&configs[3].toml, &path)
        .unwrap()
        .quality
        .walkthrough();
    let split5_q = JobSpec::parse(&configs[4].toml, &path)
        .unwrap()
        .quality
        .walkthrough();
    assert_eq!(final_q.initial_segment, 17);
    assert_eq!(split5_q.initial_segment, 25);
}

#[test]
fn bad_arguments_are_named() {
    let (toml, path) = atrium_job();
    let e = configurations(&toml, &path, &args(&["fast"], &[])).unwrap_err();
    assert!(e.to_string().contains("fast"), "{e}");
    let e = configurations(&toml, &path, &args(&[], &["ten"])).unwrap_err();
    assert!(format!("{e:#}").contains("ten"), "{e:#}");
    let bad_scale = BenchWalkthroughArgs {
        run: BenchJobArgs {
            scale: Some(0.0),
            ..BenchJobArgs::default()
        },
        ..args(&[], &[])
    };
    assert!(configurations(&toml, &path, &bad_scale).is_err());
}

#[test]
fn the_pareto_front_keeps_the_undominated_by_cpu() {
    let points = [
        (10.0, 0.0),
        (3.0, 4.0),
        (4.0, 5.0),
        (2.0, 9.0),
        (3.0, 4.0 + 1e-9),
    ];
    assert_eq!(pareto_front(&points), vec![3, 1, 0]);
}

/// A frame of a plane 4 m in front of the camera, textured, seen from `x`.
fn plane_frame(x: f64, w: u32, h: u32) -> Frame {
    let camera = Camera::look_at(
        DVec3::new(x, 0.0, 0.0),
        DVec3::new(x, 0.0, -4.0),
        DVec3::Y,
        50.0,
        w,
        h,
    )
    .unwrap();
    let mut frame = Frame::new(camera);
    for y in 0..h {
        for xx in 0..w {
            let i = (y * w + xx) as usize;
            let v = 0.3 + 0.2 * ((xx / 4 + y / 4) % 2) as f32;
            frame.radiance[i] = [v, v * 0.9, v * 0.8];
            frame.depth[i] = 4.0;
        }
    }
    frame
}

fn params() -> Viewing {
    // The AQM's own ppd default follows the image width (under 1 ppd at 48 px): fix it.
    Viewing {
        aqm: AqmParams {
            ppd: Some(30.0),
            ..AqmParams::default()
        },
        display: DisplayTransform {
            exposure: 2.0,
            tone_curve: ToneCurve::Clip,
        },
        fps: 25.0,
        ppd: 30.0,
    }
}

#[test]
fn a_sequence_matches_itself_and_an_altered_one_does_not() {
    let (w, h) = (48, 32);
    let full: Vec<Frame> = (0..3).map(|f| plane_frame(0.05 * f as f64, w, h)).collect();
    let refs = references(full.clone(), &params());
    // The camera moves sideways: the pixel flow is not zero.
    assert!(refs[1].velocity.max_speed() > 0.0);
    let same = |f: usize| Ok(full[f].radiance.clone());
    let q = sequence_quality(&refs, &same, &params()).unwrap();
    assert_eq!(q.per_frame_d_aqm, vec![0.0; 3]);
    assert_eq!(q.mean_d_aqm, 0.0);
    assert!(q.psnr_db.is_infinite());
    assert_eq!((q.mean_flip, q.mean_abs_8bit), (0.0, 0.0));

    // Frame 1 with its checker inverted in the left half: visible there only; PSNR finite.
    let altered = |f: usize| {
        let mut r = full[f].radiance.clone();
        if f == 1 {
            for y in 0..h {
                for x in 0..w / 2 {
                    let p = &mut r[(y * w + x) as usize];
                    *p = p.map(|c| 0.8 - c);
                }
            }
        }
        Ok(r)
    };
    let q = sequence_quality(&refs, &altered, &params()).unwrap();
    assert_eq!(q.per_frame_d_aqm[0], 0.0);
    assert!(q.per_frame_d_aqm[1] > 1.0, "{:?}", q.per_frame_d_aqm);
    assert_eq!(q.max_d_aqm, q.per_frame_d_aqm[1]);
    assert!((q.mean_d_aqm - q.per_frame_d_aqm[1] / 3.0).abs() < 1e-9);
    assert!(q.psnr_db.is_finite() && q.psnr_db > 0.0);
    // FLIP, on the delivered frames, sees it too, and only in frame 1.
    assert_eq!(q.per_frame_flip[0], 0.0);
    assert!(q.per_frame_flip[1] > 0.01, "{:?}", q.per_frame_flip);
    assert!(q.mean_abs_8bit > 0.0);
}

#[test]
fn psnr_is_on_display_mapped_values() {
    // One frame: a constant 0.5 reference (the display's exposure 2, clipped → displayed 1.0)
    // against 0.25 (displayed 0.5): MSE 0.25 → PSNR 10·log10(4) dB.
    let camera = Camera::look_at(DVec3::ZERO, -DVec3::Z, DVec3::Y, 50.0, 8, 8).unwrap();
    let mut full = Frame::new(camera);
    full.radiance.fill([0.5; 3]);
    let refs = references(vec![full], &params());
    let dim = |_: usize| Ok(vec![[0.25f32; 3]; 64]);
    let q = sequence_quality(&refs, &dim, &params()).unwrap();
    assert!(
        (q.psnr_db - 10.0 * 4f64.log10()).abs() < 1e-6,
        "{}",
        q.psnr_db
    );
    // Wrong size: an error naming the frame.
    let short = |_: usize| Ok(vec![[0.25f32; 3]; 10]);
    let e = sequence_quality(&refs, &short, &params()).unwrap_err();
    assert!(format!("{e:#}").contains("frame 0"), "{e:#}");
}

#[test]
fn the_noise_floor_is_full_again_with_the_next_seed() {
    let (toml, path) = atrium_job();
    let a = BenchWalkthroughArgs {
        noise_floor: true,
        ..args(&["balanced"], &[])
    };
    let configs = configurations(&toml, &path, &a).unwrap();
    let names: Vec<&str> = configs.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["full", "full@seed2", "balanced"]);
    let (full, floor) = (
        JobSpec::parse(&configs[0].toml, &path).unwrap(),
        JobSpec::parse(&configs[1].toml, &path).unwrap(),
    );
    assert_eq!(floor.mode, glimpse_common::job::Mode::Full);
    assert_eq!((full.seed, floor.seed), (1, 2));
    assert_eq!(floor.frames, full.frames);
    assert_eq!(configs[1].split_threshold_pct, None);
}

/// A fake earlier `full` run of `config` in `dir`: `frames` frames of `size`, a report with
/// its totals, and (optionally) the job file.
fn fake_reference(dir: &Path, config: &BenchConfig, frames: u32, size: [u32; 2], job: bool) {
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let camera = Camera::look_at(DVec3::ZERO, -DVec3::Z, DVec3::Y, 50.0, size[0], size[1]).unwrap();
    let mut listed = Vec::new();
    for f in 0..frames {
        let exr = format!("frames/{f:04}.exr");
        glimpse_common::frame_io::write_exr(&dir.join(&exr), &Frame::new(camera)).unwrap();
        listed.push(json!({ "frame": f, "exr": exr }));
    }
    let report = json!({
        "mode": "full",
        "frames": listed,
        "totals": { "wall_seconds": 12.5, "cpu_seconds": 40.25, "frames": frames },
    });
    std::fs::write(dir.join("report.json"), report.to_string()).unwrap();
    if job {
        std::fs::write(dir.join(JOB_FILE), &config.toml).unwrap();
    }
}

#[test]
fn a_reference_full_run_is_reused_only_for_the_same_job() {
    let (toml, path) = atrium_job();
    let a = BenchWalkthroughArgs {
        run: BenchJobArgs {
            frames: Some(3),
            scale: Some(0.05),
            ..BenchJobArgs::default()
        },
        ..args(&["balanced"], &[])
    };
    let configs = configurations(&toml, &path, &a).unwrap();
    let full = &configs[0];
    let size = JobSpec::parse(&full.toml, &path).unwrap().size;
    let tmp = tempfile::tempdir().unwrap();

    // Same job: its frames in order, wall and CPU from the report.
    let same = tmp.path().join("same");
    fake_reference(&same, full, 3, size, true);
    let run = reuse_reference(&same, full, &path).unwrap();
    assert_eq!((run.wall_seconds, run.cpu_seconds), (12.5, 40.25));
    assert_eq!(
        run.frame_exrs,
        (0..3)
            .map(|f| same.join(format!("frames/{f:04}.exr")))
            .collect::<Vec<_>>()
    );

    // A walkthrough threshold does not change a `full` job; the seed does.
    let mut other = full.clone();
    other.toml = other
        .toml
        .replace("preset = \"balanced\"", "preset = \"final\"");
    assert_ne!(other.toml, full.toml);
    let dir = tmp.path().join("preset");
    fake_reference(&dir, &other, 3, size, true);
    reuse_reference(&dir, full, &path).unwrap();
    other.toml = other.toml.replace("seed = 1", "seed = 7");
    let dir = tmp.path().join("seed");
    fake_reference(&dir, &other, 3, size, true);
    let e = format!("{:#}", reuse_reference(&dir, full, &path).unwrap_err());
    assert!(e.contains(&dir.join(JOB_FILE).display().to_string()), "{e}");
    assert!(e.contains("seed"), "{e}");

    // Without a job file: accepted when frame count and size match, refused otherwise.
    let old = tmp.path().join("old");
    fake_reference(&old, full, 3, size, false);
    reuse_reference(&old, full, &path).unwrap();
    let short = tmp.path().join("short");
    fake_reference(&short, full, 2, size, false);
    let e = format!("{:#}", reuse_reference(&short, full, &path).unwrap_err());
    assert!(e.contains("2 frames"), "{e}");
    let small = tmp.path().join("small");
    fake_reference(&small, full, 3, [size[0] + 1, size[1]], false);
    let e = format!("{:#}", reuse_reference(&small, full, &path).unwrap_err());
    assert!(e.contains("0000.exr"), "{e}");

    // Not a bench output at all.
    let e = format!(
        "{:#}",
        reuse_reference(tmp.path(), full, &path).unwrap_err()
    );
    assert!(e.contains("report.json"), "{e}");
}
