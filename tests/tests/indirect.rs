//! Global illumination for walkthrough and full jobs (`indirect = "photons"`) end to end: real
//! `glimpse serve` and `glimpse-worker` processes on 127.0.0.1, the box scene (an area light
//! under the ceiling, so the ceiling gets no direct light) at 48×32, 9 frames.
//!
//! * The photon phase runs once and every ray trace reads its mesh solution: frames are
//!   brighter than direct-only ones and shadowed pixels (direct light 0) get indirect light.
//! * Frames are bit-identical with 1 and 3 workers.
//! * A keyframe is the full render's frame (same key), and every ray-traced pixel of an
//!   in-between equals the full render's pixel (the same solution serves both).
//! * A job without the setting runs no photon task and reports no photon phase.

use std::path::Path;
use std::time::Duration;

use glimpse_common::frame::Frame;
use glimpse_proto::pb;
use glimpse_tests::*;

const FRAMES: u32 = 9;
const TIMEOUT: Duration = Duration::from_secs(180);

fn job(mode: &str, indirect: bool) -> String {
    let gi = if indirect {
        "indirect = \"photons\"\n"
    } else {
        ""
    };
    format!(
        "scene = \"box.obj\"\nmode = \"{mode}\"\nframes = {FRAMES}\nfps = {FRAMES}\n\
         size = [48, 32]\nseed = 7\n{gi}[camera]\nkeys = [\n  \
         {{ t = 0.0, from = [0.0, 1.0, 3.2], at = [0.0, 1.1, 0.0], fov_deg = 60 }},\n  \
         {{ t = 1.0, from = [0.6, 1.1, 3.0], at = [0.0, 1.1, 0.0], fov_deg = 60 }},\n]\n\
         [render]\nspp = 2\n[quality]\ninitial_segment = 5\nantialias = false\n\
         [photons]\ninitial_per_frame = 2000\nbatch_size = 500\nmax_doublings = 1\nelement_size = 0.2\n"
    )
}

async fn run(dir: &Path, job_dir: &Path, job_toml: &str, workers: usize) -> FinishedJob {
    let r = run_job(dir, job_dir, job_toml, workers, TIMEOUT)
        .await
        .unwrap();
    assert_eq!(
        r.status.state,
        pb::JobState::Succeeded as i32,
        "{:?}",
        r.status
    );
    r
}

fn mean(f: &Frame) -> f64 {
    f.radiance
        .iter()
        .map(|c| c.iter().map(|&v| v as f64).sum::<f64>())
        .sum::<f64>()
        / f.radiance.len() as f64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_walkthrough_with_photon_indirect_light() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    write_box_job(&job_dir, &job("walkthrough", true));
    let gi = run(
        &tmp.path().join("gi"),
        &job_dir,
        &job("walkthrough", true),
        1,
    )
    .await;

    // The photon phase ran once and is reported.
    let phase = &gi.report["indirect"];
    let photons = phase["photons"].as_u64().unwrap();
    assert!(photons == 2000 || photons == 4000, "{phase}");
    assert_eq!(phase["n_frame"].as_u64(), Some(photons), "{phase}");
    assert_eq!(phase["k"], 4, "{phase}");
    assert!(phase["cpu_seconds"].as_f64().unwrap() > 0.0, "{phase}");
    assert!(phase["solution_key"].is_string(), "{phase}");
    assert!(
        gi.report["frames"].is_array(),
        "the walkthrough section stays"
    );

    // Without the setting: no photon phase, and direct light only.
    let direct = run(
        &tmp.path().join("direct"),
        &job_dir,
        &job("walkthrough", false),
        1,
    )
    .await;
    assert!(direct.report.get("indirect").is_none(), "{}", direct.report);
    assert_ne!(direct.status.frame_keys, gi.status.frame_keys);
    for (f, (g, d)) in gi.frames.iter().zip(&direct.frames).enumerate() {
        assert!(
            g.radiance
                .iter()
                .flatten()
                .all(|v| v.is_finite() && *v >= 0.0),
            "frame {f}"
        );
        assert!(mean(g) > mean(d) * 1.05, "frame {f}: GI is not brighter");
    }
    // Frame 0 is a keyframe in both: pixels without direct light (the ceiling around the
    // downward-facing light) get indirect light.
    let (g0, d0) = (&gi.frames[0], &direct.frames[0]);
    let dark = d0
        .radiance
        .iter()
        .zip(&d0.object_id)
        .filter(|(c, id)| {
            c.iter().all(|&v| v == 0.0) && **id != glimpse_common::frame::BACKGROUND_ID
        })
        .count();
    let lit = d0
        .radiance
        .iter()
        .zip(&g0.radiance)
        .zip(&d0.object_id)
        .filter(|((d, g), id)| {
            d.iter().all(|&v| v == 0.0)
                && **id != glimpse_common::frame::BACKGROUND_ID
                && g.iter().any(|&v| v > 0.0)
        })
        .count();
    assert!(
        dark >= 20 && lit * 10 >= dark * 9,
        "{lit} of {dark} unlit pixels get indirect light"
    );

    // Determinism: 3 workers give the same keys and frames.
    let three = run(
        &tmp.path().join("three"),
        &job_dir,
        &job("walkthrough", true),
        3,
    )
    .await;
    assert_eq!(gi.status.frame_keys, three.status.frame_keys);
    for (f, (a, b)) in gi.frames.iter().zip(&three.frames).enumerate() {
        assert!(
            frames_identical(a, b),
            "frame {f} differs between 1 and 3 workers"
        );
    }

    // The full render with GI shares the solution: keyframes are its frames, and ray-traced
    // in-between pixels equal its pixels bit for bit.
    let full = run(&tmp.path().join("full"), &job_dir, &job("full", true), 1).await;
    assert_eq!(
        full.report["indirect"]["solution_key"],
        phase["solution_key"]
    );
    assert_eq!(gi.status.frame_keys[0], full.status.frame_keys[0]);
    assert_eq!(gi.status.frame_keys[8], full.status.frame_keys[8]);
    let mut traced_total = 0.0;
    for entry in gi.report["frames"].as_array().unwrap() {
        let px = &entry["pixels"];
        let (Some(total), Some(ibr)) = (px["total_px"].as_f64(), px["ibr_px"].as_f64()) else {
            continue; // a keyframe
        };
        let f = entry["frame"].as_u64().unwrap() as usize;
        let traced = total - ibr;
        let equal = gi.frames[f]
            .radiance
            .iter()
            .zip(&full.frames[f].radiance)
            .filter(|(a, b)| a == b)
            .count();
        assert!(
            equal as f64 >= traced,
            "frame {f}: {equal} pixels equal the full render, {traced} were ray traced"
        );
        traced_total += traced;
    }
    assert!(traced_total > 0.0, "no in-between pixel was ray traced");
    eprintln!(
        "photon phase: {photons} photons; frame 0 mean {:.4} (GI) vs {:.4} (direct); {lit} of {dark} unlit pixels lit; {traced_total} in-between pixels ray traced",
        mean(g0),
        mean(d0)
    );
}
