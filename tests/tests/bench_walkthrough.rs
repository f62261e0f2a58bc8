//! `glimpse bench walkthrough` end to end on a tiny atrium job (9 frames at 64×36): the
//! `full` reference and one preset, through the real CLI, local workers and the AQM.

use std::path::Path;
use std::process::{Command, Output};

use glimpse_tests::binaries;
use serde_json::Value;

/// `glimpse bench walkthrough` of `job` with the `balanced` preset, no sweep, JSON rows on stdout.
fn bench_walkthrough(job: &Path, frames: &str, reference: Option<&Path>, out: &Path) -> Output {
    let mut cmd = Command::new(&binaries().glimpse);
    cmd.args(["bench", "walkthrough"])
        .arg(job)
        .args(["--frames", frames])
        .args(["--scale", "0.1", "--presets", "balanced"])
        .args(["--sweep", "", "--json"]);
    if let Some(reference) = reference {
        cmd.arg("--reference").arg(reference);
    }
    cmd.arg("--out")
        .arg(out)
        .output()
        .expect("run glimpse bench walkthrough")
}

/// One JSON object per line.
fn json_rows(stdout: Vec<u8>) -> Vec<Value> {
    String::from_utf8(stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A row for `full` and one for the preset, each with finite, non-negative figures.
fn check_rows(rows: &[Value]) {
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["full", "balanced"]);
    for r in rows {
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
}

/// The reference is identical to itself; the walkthrough is not. Returns the walkthrough's
/// share of ray-traced pixels.
fn check_quality(full: &Value, walk: &Value) -> f64 {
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
    pct
}

/// The preset's own run wrote the report with the plan section and the worker CPU by stage,
/// and the bench rows carry the same split.
fn check_report(out: &Path, full: &Value, walk: &Value, pct: f64) {
    let report = read_json(&out.join("balanced/report.json"));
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
}

/// The figures are PNGs, and each configuration's directory holds the job it ran.
fn check_outputs(out: &Path) {
    for png in [
        "balanced/fig6a-aqm-per-segment.png",
        "balanced/fig6b-ray-traced-by-reason.png",
        "pareto.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }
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
}

/// Again with `--reference`: `full` is not rendered but reused (same CPU and wall seconds,
/// the same zero d_AQM), and the preset row is measured against its frames.
fn check_reused_reference(job: &Path, tmp: &Path, out: &Path, full: &Value, walk: &Value) {
    let again = tmp.join("again");
    let output = bench_walkthrough(job, "9", Some(&out.join("full")), &again);
    assert!(
        output.status.success(),
        "bench --reference failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let rows2 = json_rows(output.stdout);
    assert_eq!(rows2[0]["name"], "full");
    assert_eq!(
        rows2[0]["reused_from"],
        out.join("full").display().to_string()
    );
    assert_eq!(rows2[0]["cpu_s"], full["cpu_s"]);
    // Wall seconds as the reference's report recorded them.
    let full_report = read_json(&out.join("full/report.json"));
    assert_eq!(rows2[0]["wall_s"], full_report["totals"]["wall_seconds"]);
    assert_eq!(rows2[0]["mean_d_aqm"], 0.0);
    assert!(rows2[1]["reused_from"].is_null());
    assert!(!again.join("full").exists(), "full was rendered again");
    // Deterministic frames: the preset measures the same against the reused reference.
    assert_eq!(rows2[1]["mean_d_aqm"], walk["mean_d_aqm"]);
}

/// A reference of another job (here: another frame count) is refused, naming its job file.
fn check_foreign_reference_refused(job: &Path, tmp: &Path, out: &Path) {
    let other = tmp.join("other");
    let output = bench_walkthrough(job, "8", Some(&out.join("full")), &other);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&out.join("full").join("job.toml").display().to_string()),
        "{stderr}"
    );
    assert!(stderr.contains("frames"), "{stderr}");
}

#[test]
fn bench_walkthrough_compares_a_preset_with_full() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench");
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/atrium-walkthrough.toml");
    let output = bench_walkthrough(&job, "9", None, &out);
    assert!(
        output.status.success(),
        "bench failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let rows = json_rows(output.stdout);
    check_rows(&rows);
    let (full, walk) = (&rows[0], &rows[1]);
    let pct = check_quality(full, walk);
    check_report(&out, full, walk, pct);
    check_outputs(&out);
    check_reused_reference(&job, tmp.path(), &out, full, walk);
    check_foreign_reference_refused(&job, tmp.path(), &out);
}
