//! `glimpse bench walkthrough` end to end on a tiny atrium job (9 frames at 64×36): the
//! `full` reference and one preset, through the real CLI, local workers and the AQM.

use std::path::Path;
use std::process::Command;

use glimpse_tests::binaries;

#[test]
fn bench_walkthrough_compares_a_preset_with_full() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench");
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/atrium-walkthrough.toml");
    let output = Command::new(&binaries().glimpse)
        .args(["bench", "walkthrough"])
        .arg(&job)
        .args(["--frames", "9", "--scale", "0.1", "--presets", "balanced"])
        .args(["--sweep", "", "--json", "--out"])
        .arg(&out)
        .output()
        .expect("run glimpse bench walkthrough");
    assert!(
        output.status.success(),
        "bench failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    let rows: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["full", "balanced"]);
    for r in &rows {
        for key in [
            "wall_s",
            "cpu_s",
            "pct_ray_traced",
            "mean_d_aqm",
            "max_d_aqm",
        ] {
            let v = r[key].as_f64().unwrap_or_else(|| panic!("{key} in {r}"));
            assert!(v.is_finite() && v >= 0.0, "{key} in {r}");
        }
        assert!(r["cpu_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r.get("psnr_db").is_some(), "{r}");
        assert_eq!(r["frames"], 9, "{r}");
    }
    let (full, walk) = (&rows[0], &rows[1]);
    // The reference against itself.
    assert_eq!(full["pct_ray_traced"], 100.0);
    assert_eq!(full["mean_d_aqm"], 0.0);
    assert_eq!(full["max_d_aqm"], 0.0);
    assert!(full["psnr_db"].is_null(), "identical frames: PSNR ∞ → null");
    // Walkthrough mode warps some pixels, so it is not identical to full.
    let pct = walk["pct_ray_traced"].as_f64().unwrap();
    assert!(pct < 100.0, "{walk}");
    assert!(walk["max_d_aqm"].as_f64().unwrap() >= walk["mean_d_aqm"].as_f64().unwrap());
    assert!(walk["psnr_db"].as_f64().is_some_and(|p| p > 0.0), "{walk}");
    // Its own run wrote the report with the plan section and both figures.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("balanced/report.json")).unwrap())
            .unwrap();
    assert!((report["plan"]["table1"]["total"].as_f64().unwrap() - pct).abs() < 1e-9);
    // Worker CPU by stage: the walkthrough's own stages ran, and they add up to its CPU.
    let stages = report["cpu_by_stage"].as_object().expect("cpu_by_stage");
    for stage in ["keyframe_trace", "warp", "aqm", "masked_trace", "composite"] {
        let s = stages.get(stage).and_then(|v| v.as_f64());
        assert!(s.is_some_and(|s| s > 0.0), "{stage} in {stages:?}");
    }
    assert!(!stages.contains_key("photon_trace"), "{stages:?}");
    let sum: f64 = stages.values().filter_map(|v| v.as_f64()).sum();
    let cpu = report["totals"]["cpu_seconds"].as_f64().unwrap();
    assert!(
        (sum - cpu).abs() <= 1e-6 * cpu.max(1.0),
        "{sum} vs {cpu}: {stages:?}"
    );
    // The bench row carries the same split; `full` traces frames, no keyframes.
    assert_eq!(&walk["cpu_by_stage"], &report["cpu_by_stage"]);
    assert!(
        full["cpu_by_stage"]["frame_trace"]
            .as_f64()
            .is_some_and(|s| s > 0.0),
        "{full}"
    );
    assert!(
        full["cpu_by_stage"].get("keyframe_trace").is_none(),
        "{full}"
    );
    for png in [
        "balanced/fig6a-aqm-per-segment.png",
        "balanced/fig6b-ray-traced-by-reason.png",
        "pareto.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }
    // Each configuration's directory holds the job it ran.
    for name in ["full", "balanced"] {
        let job = std::fs::read_to_string(out.join(name).join("job.toml")).unwrap();
        assert!(
            job.contains(&format!(
                "mode = \"{}\"",
                if name == "full" {
                    "full"
                } else {
                    "walkthrough"
                }
            )),
            "{job}"
        );
    }

    // Again with `--reference`: `full` is not rendered but reused (same CPU and wall seconds,
    // the same zero d_AQM), and the preset row is measured against its frames.
    let again = tmp.path().join("again");
    let output = Command::new(&binaries().glimpse)
        .args(["bench", "walkthrough"])
        .arg(&job)
        .args(["--frames", "9", "--scale", "0.1", "--presets", "balanced"])
        .args(["--sweep", "", "--json", "--reference"])
        .arg(out.join("full"))
        .arg("--out")
        .arg(&again)
        .output()
        .expect("run glimpse bench walkthrough --reference");
    assert!(
        output.status.success(),
        "bench --reference failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let rows2: Vec<serde_json::Value> = String::from_utf8(output.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(rows2[0]["name"], "full");
    assert_eq!(
        rows2[0]["reused_from"],
        out.join("full").display().to_string()
    );
    assert_eq!(rows2[0]["cpu_s"], full["cpu_s"]);
    // Wall seconds as the reference's report recorded them.
    let full_report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("full/report.json")).unwrap())
            .unwrap();
    assert_eq!(rows2[0]["wall_s"], full_report["totals"]["wall_seconds"]);
    assert_eq!(rows2[0]["mean_d_aqm"], 0.0);
    assert!(rows2[1]["reused_from"].is_null());
    assert!(!again.join("full").exists(), "full was rendered again");
    // Deterministic frames: the preset measures the same against the reused reference.
    assert_eq!(rows2[1]["mean_d_aqm"], walk["mean_d_aqm"]);

    // A reference of another job is refused, naming its job file.
    let other = tmp.path().join("other");
    let output = Command::new(&binaries().glimpse)
        .args(["bench", "walkthrough"])
        .arg(&job)
        .args(["--frames", "8", "--scale", "0.1", "--presets", "balanced"])
        .args(["--sweep", "", "--json", "--reference"])
        .arg(out.join("full"))
        .arg("--out")
        .arg(&other)
        .output()
        .expect("run glimpse bench walkthrough --reference");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&out.join("full").join("job.toml").display().to_string()),
        "{stderr}"
    );
    assert!(stderr.contains("frames"), "{stderr}");
}
