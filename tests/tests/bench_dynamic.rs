//! `glimpse bench dynamic` end to end on a tiny dynamic job (3 frames of 32×24, a few hundred
//! photons): every configuration runs through a real embedded coordinator and worker process,
//! and the `--json` lines carry the measures docs/BENCHMARKS.md reports.

use std::process::Command;

use glimpse_tests::*;

#[test]
fn bench_dynamic_json_has_every_configuration_with_finite_measures() {
    let tmp = tempfile::tempdir().unwrap();
    let job_dir = tmp.path().join("job");
    let job_toml = full_job_toml(3, 32, 24, 1).replace("mode = \"full\"", "mode = \"dynamic\"")
        + "[photons]\ninitial_per_frame = 40\nbatch_size = 10\nmax_doublings = 1\nmax_window_frames = 3\n";
    let job = write_box_job(&job_dir, &job_toml);
    let out = tmp.path().join("bench");
    let output = Command::new(&binaries().glimpse)
        .arg("bench")
        .arg("dynamic")
        .arg(&job)
        .args([
            "--json",
            "--sweep",
            "12",
            "--ref-photons",
            "160",
            "--workers",
            "1",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .expect("run glimpse bench dynamic");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "bench failed: {}\n{stdout}",
        String::from_utf8_lossy(&output.stderr)
    );
    let rows: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    let row = |name: &str| {
        rows.iter()
            .find(|r| r["name"] == name)
            .unwrap_or_else(|| panic!("no `{name}` row in {stdout}"))
    };
    for r in &rows {
        for field in ["photons_total", "cpu_s", "mean_d_aqm", "flicker"] {
            let v = r[field].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v >= 0.0, "{field} of {r}");
        }
        assert!(r["photons_total"].as_u64().unwrap() > 0, "{r}");
        // Worker CPU by stage: photons shot and reconstructed, frames traced, and the split
        // adds up to the configuration's CPU.
        let stages = r["cpu_by_stage"].as_object().expect("cpu_by_stage");
        for stage in ["photon_trace", "reconstruction", "frame_trace"] {
            let s = stages.get(stage).and_then(|v| v.as_f64());
            assert!(s.is_some_and(|s| s > 0.0), "{stage} in {r}");
        }
        assert!(!stages.contains_key("keyframe_trace"), "{r}");
        let sum: f64 = stages.values().filter_map(|v| v.as_f64()).sum();
        let cpu = r["cpu_s"].as_f64().unwrap();
        assert!(
            (sum - cpu).abs() <= 1e-6 * cpu.max(1.0),
            "{sum} vs {cpu}: {r}"
        );
    }
    // The photon-budget loop judges noise with the AQM.
    assert!(
        row("temporal")["cpu_by_stage"]["aqm"]
            .as_f64()
            .is_some_and(|s| s > 0.0),
        "{stdout}"
    );
    let reference = row("reference");
    assert_eq!(reference["mean_d_aqm"], 0.0, "reference against itself");
    assert_eq!(reference["photons_total"], 3 * 160);
    let temporal = row("temporal");
    let baseline = row("baseline");
    assert_eq!(temporal["temporal"], true);
    assert_eq!(baseline["temporal"], false);
    // The baseline traces a fixed count per frame; the sweep point ran with its own threshold.
    assert_eq!(
        baseline["photons_total"].as_u64().unwrap() % 3,
        0,
        "{baseline}"
    );
    assert_eq!(row("d_thr=12")["d_thr_pct"], 12.0);
    // d_AQM is a percentage; both trace fewer photons than the reference.
    for r in [temporal, baseline] {
        assert!(r["mean_d_aqm"].as_f64().unwrap() <= 100.0, "{r}");
        assert!(
            r["photons_total"].as_u64() < reference["photons_total"].as_u64(),
            "{r}"
        );
    }
    assert!(out.join("tradeoff.png").is_file());
    assert_eq!(
        std::fs::read_to_string(out.join("bench.json"))
            .unwrap()
            .lines()
            .count(),
        rows.len()
    );
}
