//! `glimpse bench walkthrough [job.toml]`: the speed / quality trade of walkthrough mode,
//! measured in one invocation on this machine.
//!
//! Every configuration is the same job (default `examples/atrium-walkthrough.toml`, optionally
//! shortened to its first `--frames` frames and resized by `--scale`) run end to end with
//! [`run_configuration`] into its own output directory and its own frame cache
//! (`OUT/<name>/`, emptied first, so nothing is reused across configurations):
//!
//! * `full` — every frame ray traced (the reference);
//! * one walkthrough run per preset (`--presets`, default `draft,balanced,final`);
//! * a sweep of `split_threshold_pct` (`--sweep`, default 5, 10, 20, 40) at the job's own
//!   preset (a sweep value that reproduces a preset run exactly is not run twice).
//!
//! For each: wall seconds, worker CPU seconds (Σ task CPU of the report), % of pixels ray
//! traced (the plan section's Table 1 total; 100 for `full`), and quality against the `full`
//! frames: per-frame AQM d_AQM (% of pixels over 1 JND) with the pixel flow of the sequence
//! (from the full frames' depth and cameras, the job's `[quality.aqm]`, `fps` and `[display]`
//! ppd — exactly as the worker's segment evaluation calls it), its mean and max over frames,
//! and PSNR. PSNR is on the delivered display values: the job's one display transform
//! (docs/display.md; its exposure and tone curve, clipped at white), peak 1, MSE over every
//! pixel, channel and frame; identical sequences give ∞ (`null` in JSON). The quality evaluation runs on rayon, one frame per task.
//!
//! Each configuration's directory gets the exact job it ran (`OUT/<name>/job.toml`). With
//! `--reference DIR` the `full` configuration is not run: the `full` run in DIR (an earlier
//! bench's `OUT/full`: its frames and `report.json` wall and CPU seconds) is reused, so tuning
//! runs cost only the walkthrough configurations. It is refused when `DIR/job.toml` renders a
//! different job (the error names the file and the fields); a directory from before that file
//! existed is accepted with a warning when its frame count and image size match. The table
//! marks the row (`full (reused from DIR)`; `reused_from` in `--json`).
//!
//! With `--noise-floor`, `full` runs a second time with the next seed: two ray-traced renders
//! of the same frames differ by Monte-Carlo noise alone, and that row's d_AQM is the floor any
//! sequence with independently sampled pixels (an in-between's warped pixels carry their
//! keyframes' noise) is measured against.
//!
//! Output: a table with ratios against `full` and the issue's targets for the default preset
//! (≤ 25 % ray traced, ≥ 3× less CPU, mean d_AQM ≤ 5 %), `OUT/pareto.png` (CPU seconds vs mean
//! d_AQM, one point per configuration and the Pareto front), `OUT/quality.json` (per
//! configuration its per-frame d_AQM and keyframes), and with `--json` one JSON object per
//! configuration per line instead of the table (with the mean d_AQM of keyframes and of
//! in-betweens apart).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use glimpse_common::job::{JobSpec, QualityPreset};
use serde_json::{Value, json};

use super::harness::{
    BenchJobArgs, JOB_FILE, Quality, Viewing, read_frame, read_frames, references,
    run_configuration, sequence_quality, set_mode, shrink,
};
use crate::client::{JobFile, LocalRun};
use crate::plot::{Chart, PALETTE, Series, SeriesKind};
use glimpse_coordinator::plan::WalkthroughReport;

/// The `[quality]` keys a preset run keeps: every other key overrides a preset's threshold.
const NOT_PRESET_FIELDS: [&str; 2] = ["preset", "aqm"];

/// The targets at the default preset.
const TARGET_PCT_RAY_TRACED: f64 = 25.0;
const TARGET_CPU_RATIO: f64 = 3.0;
const TARGET_MEAN_D_AQM: f64 = 5.0;
/// Mean FLIP at most this multiple of the noise floor's (two `full` runs, different seeds).
const TARGET_FLIP_OVER_FLOOR: f64 = 1.5;

#[derive(Debug, Clone, clap::Args)]
pub struct BenchWalkthroughArgs {
    #[command(flatten)]
    pub run: BenchJobArgs,
    /// Walkthrough presets to run.
    #[arg(long, value_delimiter = ',', default_value = "draft,balanced,final")]
    pub presets: Vec<String>,
    /// `split_threshold_pct` values to sweep at the job's preset (`--sweep ''`: none).
    #[arg(long, value_delimiter = ',', default_value = "5,10,20,40")]
    pub sweep: Vec<String>,
    /// Also run `full` with the next seed (`full@seed<N>`): its d_AQM against `full` is the
    /// measure's noise floor — what two ray-traced renders of the same frames differ by.
    #[arg(long)]
    pub noise_floor: bool,
    /// Reuse the `full` configuration of an earlier bench output (its `full/` directory:
    /// frames, `report.json`) instead of rendering it again; refused when its `job.toml`
    /// differs from the `full` job this bench would run.
    #[arg(long, value_name = "DIR")]
    pub reference: Option<PathBuf>,
}

impl Default for BenchWalkthroughArgs {
    fn default() -> Self {
        BenchWalkthroughArgs {
            run: BenchJobArgs::default(),
            presets: vec!["draft".into(), "balanced".into(), "final".into()],
            sweep: ["5", "10", "20", "40"].map(String::from).to_vec(),
            noise_floor: false,
            reference: None,
        }
    }
}

/// One configuration of the bench: a name and the job it runs.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchConfig {
    pub name: String,
    pub mode: String,
    /// The preset the run used (`None` for `full`).
    pub preset: Option<String>,
    /// The effective split threshold (`None` for `full`).
    pub split_threshold_pct: Option<f64>,
    pub toml: String,
}

/// What one configuration measured.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchResult {
    pub config: BenchConfig,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub pct_ray_traced: f64,
    pub quality: Quality,
    pub keyframes: Option<usize>,
    /// The keyframes, ascending (walkthrough runs).
    pub keyframe_list: Option<Vec<u32>>,
    /// The run was not made by this bench but reused from this directory (`--reference`).
    pub reused_from: Option<PathBuf>,
    /// Worker CPU seconds by pipeline stage (`docs/report.md`).
    pub cpu_by_stage: BTreeMap<String, f64>,
}

impl BenchResult {
    /// The `--json` object.
    pub fn to_json(&self, full_cpu_s: f64) -> Value {
        json!({
            "name": self.config.name,
            "mode": self.config.mode,
            "preset": self.config.preset,
            "split_threshold_pct": self.config.split_threshold_pct,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "cpu_ratio_vs_full": ratio(full_cpu_s, self.cpu_s),
            "pct_ray_traced": self.pct_ray_traced,
            "mean_d_aqm": self.quality.mean_d_aqm,
            "max_d_aqm": self.quality.max_d_aqm,
            // null: identical to full (PSNR = ∞).
            "psnr_db": finite(self.quality.psnr_db),
            "mean_flip": self.quality.mean_flip,
            "mean_abs_8bit": self.quality.mean_abs_8bit,
            "frames": self.quality.per_frame_d_aqm.len(),
            "keyframes": self.keyframes,
            "mean_d_aqm_keyframes": self.mean_d_aqm_where(true),
            "mean_d_aqm_inbetweens": self.mean_d_aqm_where(false),
            "reused_from": self.reused_from.as_ref().map(|d| d.display().to_string()),
            "cpu_by_stage": self.cpu_by_stage,
        })
    }

    /// The configuration's name in the table (a reused run says where it came from).
    pub fn display_name(&self) -> String {
        match &self.reused_from {
            Some(dir) => format!("{} (reused from {})", self.config.name, dir.display()),
            None => self.config.name.clone(),
        }
    }

    /// Mean d_AQM over the keyframes (`true`) or the other frames; `None` without any (or
    /// for `full`, which has no keyframes).
    pub fn mean_d_aqm_where(&self, keyframes: bool) -> Option<f64> {
        let keys = self.keyframe_list.as_ref()?;
        let d: Vec<f64> = self
            .quality
            .per_frame_d_aqm
            .iter()
            .enumerate()
            .filter(|(f, _)| keys.binary_search(&(*f as u32)).is_ok() == keyframes)
            .map(|(_, d)| *d)
            .collect();
        (!d.is_empty()).then(|| d.iter().sum::<f64>() / d.len() as f64)
    }
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn ratio(a: f64, b: f64) -> Option<f64> {
    (b > 0.0).then(|| a / b)
}

// ---------------------------------------------------------------------------------------------
// Configurations
// ---------------------------------------------------------------------------------------------

fn parse_preset(name: &str) -> anyhow::Result<QualityPreset> {
    Ok(match name.trim() {
        "draft" => QualityPreset::Draft,
        "balanced" => QualityPreset::Balanced,
        "final" => QualityPreset::Final,
        other => bail!("--presets: unknown preset `{other}` (draft | balanced | final)"),
    })
}

fn preset_name(p: QualityPreset) -> &'static str {
    match p {
        QualityPreset::Draft => "draft",
        QualityPreset::Balanced => "balanced",
        QualityPreset::Final => "final",
    }
}

fn quality_table(table: &mut toml::Table) -> &mut toml::Table {
    let entry = table
        .entry("quality")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if !entry.is_table() {
        *entry = toml::Value::Table(toml::Table::new());
    }
    entry.as_table_mut().expect("a table")
}

/// What a job renders, independent of how its `[quality]` was written (a preset, or the same
/// values as overrides): two configurations with equal keys are the same run.
fn run_key(text: &str, job_path: &Path) -> anyhow::Result<(String, f64)> {
    let spec = JobSpec::parse(text, job_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let q = spec.quality.walkthrough();
    let mut key = serde_json::to_value(&spec)?;
    key["quality"] = json!({ "resolved": q, "aqm": spec.quality.aqm });
    Ok((key.to_string(), q.split_threshold_pct))
}

/// The configurations of one bench: `full`, the presets, the sweep (a configuration that
/// renders the same job as an earlier one is dropped).
pub fn configurations(
    job_toml: &str,
    job_path: &Path,
    args: &BenchWalkthroughArgs,
) -> anyhow::Result<Vec<BenchConfig>> {
    let mut base: toml::Table = toml::from_str(job_toml)
        .with_context(|| format!("parsing job file {}", job_path.display()))?;
    shrink(&mut base, args.run.frames, args.run.scale)?;
    let job_preset = JobSpec::parse(job_toml, job_path)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .quality
        .preset;

    let mut configs: Vec<BenchConfig> = Vec::new();
    let mut keys: Vec<String> = Vec::new();
    let mut push = |name: String, preset: Option<&str>, table: toml::Table| -> anyhow::Result<()> {
        let toml = toml::to_string(&table)?;
        let (key, threshold) = run_key(&toml, job_path)?;
        if keys.contains(&key) {
            return Ok(());
        }
        keys.push(key);
        let full = preset.is_none();
        configs.push(BenchConfig {
            name,
            mode: if full { "full" } else { "walkthrough" }.into(),
            preset: preset.map(str::to_string),
            split_threshold_pct: (!full).then_some(threshold),
            toml,
        });
        Ok(())
    };

    let mut full = base.clone();
    set_mode(&mut full, "full");
    push("full".into(), None, full.clone())?;
    if args.noise_floor {
        let seed = full
            .get("seed")
            .and_then(toml::Value::as_integer)
            .unwrap_or(0)
            .wrapping_add(1);
        full.insert("seed".into(), toml::Value::Integer(seed));
        push(format!("full@seed{seed}"), None, full)?;
    }

    for name in &args.presets {
        if name.trim().is_empty() {
            continue;
        }
        let preset = preset_name(parse_preset(name)?);
        let mut t = base.clone();
        set_mode(&mut t, "walkthrough");
        let q = quality_table(&mut t);
        q.retain(|key, _| NOT_PRESET_FIELDS.contains(&key));
        q.insert("preset".into(), toml::Value::String(preset.into()));
        push(preset.into(), Some(preset), t)?;
    }

    let job_preset = preset_name(job_preset);
    for value in &args.sweep {
        if value.trim().is_empty() {
            continue;
        }
        let pct: f64 = value
            .trim()
            .parse()
            .with_context(|| format!("--sweep: `{value}` is not a number"))?;
        let mut t = base.clone();
        set_mode(&mut t, "walkthrough");
        let q = quality_table(&mut t);
        q.insert("preset".into(), toml::Value::String(job_preset.into()));
        q.insert("split_threshold_pct".into(), toml::Value::Float(pct));
        push(
            format!("{job_preset}@split{}", fmt_pct(pct)),
            Some(job_preset),
            t,
        )?;
    }
    Ok(configs)
}

fn fmt_pct(v: f64) -> String {
    if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
}

// ---------------------------------------------------------------------------------------------
// Running
// ---------------------------------------------------------------------------------------------

fn default_job() -> PathBuf {
    let local = PathBuf::from("examples/atrium-walkthrough.toml");
    if local.is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/atrium-walkthrough.toml")
}

/// A run's walkthrough plan section (`None` for `full`).
fn walkthrough_report(run: &LocalRun) -> Option<WalkthroughReport> {
    run.report
        .get("plan")
        .and_then(crate::report::walkthrough::parse)
        .filter(|p| p.mode == "walkthrough")
}

/// The % of pixels ray traced of a run: the plan section's Table 1 total (100 for `full`).
fn pct_ray_traced(
    config: &BenchConfig,
    run: &LocalRun,
    plan: Option<&WalkthroughReport>,
) -> anyhow::Result<f64> {
    if config.mode == "full" {
        return Ok(100.0);
    }
    plan.map(|p| p.table1.total).with_context(|| {
        format!(
            "{}: report {} has no walkthrough plan section",
            config.name,
            run.report_path.display()
        )
    })
}

/// The top-level (and `[quality]`) fields on which two jobs' resolved forms differ.
fn differing_fields(a: &Value, b: &Value) -> Vec<String> {
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return vec!["(the whole job)".into()];
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let mut out = Vec::new();
    for k in keys {
        match (a.get(k), b.get(k)) {
            (Some(x), Some(y)) if x == y => {}
            (Some(x), Some(y)) if k == "quality" && x.is_object() && y.is_object() => {
                out.extend(
                    differing_fields(x, y)
                        .into_iter()
                        .map(|f| format!("quality.{f}")),
                );
            }
            _ => out.push(k.clone()),
        }
    }
    out
}

/// The `full` run of an earlier bench output `dir` (frames, `report.json` wall and CPU), in
/// place of running `config` again. With `dir/job.toml` the two jobs must render the same
/// (else an error naming the file and the differing fields); an older directory without it
/// is accepted with a warning when its frame count and image size match.
pub fn reuse_reference(
    dir: &Path,
    config: &BenchConfig,
    job_path: &Path,
) -> anyhow::Result<LocalRun> {
    let report_path = dir.join("report.json");
    let text = std::fs::read_to_string(&report_path)
        .with_context(|| format!("--reference: reading {}", report_path.display()))?;
    let report: Value = serde_json::from_str(&text)
        .with_context(|| format!("--reference: {} is not JSON", report_path.display()))?;
    let mode = report["mode"].as_str().unwrap_or("");
    anyhow::ensure!(
        mode == "full",
        "--reference: {} is a `{mode}` run, not `full`",
        report_path.display()
    );
    let spec = JobSpec::parse(&config.toml, job_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let job_file = dir.join(JOB_FILE);
    if job_file.is_file() {
        let theirs = std::fs::read_to_string(&job_file)
            .with_context(|| format!("--reference: reading {}", job_file.display()))?;
        // A `full` job renders the same whatever its walkthrough thresholds say.
        let key = |text: &str| -> anyhow::Result<Value> {
            let mut v: Value = serde_json::from_str(&run_key(text, job_path)?.0)?;
            if let Some(q) = v["quality"].as_object_mut() {
                q.remove("resolved");
            }
            Ok(v)
        };
        let ours = key(&config.toml)?;
        let theirs =
            key(&theirs).with_context(|| format!("--reference: {}", job_file.display()))?;
        if ours != theirs {
            let fields = differing_fields(&theirs, &ours);
            bail!(
                "--reference: {} differs from the `full` job this bench would run (fields: {}); \
                 run the bench without --reference, or with the same job, --frames and --scale",
                job_file.display(),
                fields.join(", ")
            );
        }
    }
    let mut frames: Vec<(u64, PathBuf)> = report["frames"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|f| Some((f["frame"].as_u64()?, dir.join(f["exr"].as_str()?))))
                .collect()
        })
        .unwrap_or_default();
    frames.sort_by_key(|f| f.0);
    anyhow::ensure!(
        frames.len() == spec.frames as usize
            && frames.iter().enumerate().all(|(i, f)| f.0 == i as u64),
        "--reference: {} has {} frames, the `full` job {}",
        report_path.display(),
        frames.len(),
        spec.frames
    );
    if !job_file.is_file() {
        let first = &frames[0].1;
        let frame =
            read_frame(first).with_context(|| format!("--reference: {}", first.display()))?;
        let size = [frame.camera.width, frame.camera.height];
        anyhow::ensure!(
            size == spec.size,
            "--reference: {} is {}×{}, the `full` job {}×{}",
            first.display(),
            size[0],
            size[1],
            spec.size[0],
            spec.size[1]
        );
        eprintln!(
            "bench walkthrough: warning: {} has no {JOB_FILE}; reusing it as `full` because its \
             frame count ({}) and image size ({}×{}) match — the rest of the job is not checked",
            dir.display(),
            spec.frames,
            size[0],
            size[1]
        );
    }
    let seconds = |key: &str| {
        report["totals"][key]
            .as_f64()
            .with_context(|| format!("--reference: {} has no totals.{key}", report_path.display()))
    };
    // Older reports have no split: the table then shows none for the reused run.
    let cpu_by_stage = serde_json::from_value(report["cpu_by_stage"].clone()).unwrap_or_default();
    Ok(LocalRun {
        wall_seconds: seconds("wall_seconds")?,
        cpu_seconds: seconds("cpu_seconds")?,
        cpu_by_stage,
        report,
        report_path,
        frame_exrs: frames.into_iter().map(|f| f.1).collect(),
    })
}

/// Run every configuration and measure it (the bench without its output).
pub fn measure(args: &BenchWalkthroughArgs) -> anyhow::Result<(Vec<BenchResult>, PathBuf)> {
    let job_path = args.run.job.clone().unwrap_or_else(default_job);
    let job = JobFile::read(&job_path)?;
    let configs = configurations(&job.toml, &job_path, args)?;
    let out = args
        .run
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("glimpse-out/bench-walkthrough"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;

    let mut runs: Vec<(BenchConfig, LocalRun, Option<PathBuf>)> = Vec::new();
    for (i, config) in configs.into_iter().enumerate() {
        if i == 0
            && let Some(reference) = &args.reference
        {
            let run = reuse_reference(reference, &config, &job_path)?;
            eprintln!(
                "bench walkthrough: {} reused from {} ({:.1} s wall, {:.1} s CPU)",
                config.name,
                reference.display(),
                run.wall_seconds,
                run.cpu_seconds
            );
            runs.push((config, run, Some(reference.clone())));
            continue;
        }
        let dir = out.join(config.name.replace(['@', '/'], "_"));
        eprintln!("bench walkthrough: running {} …", config.name);
        let run = run_configuration(
            &job,
            &config.name,
            &config.toml,
            &dir,
            args.run.workers,
            true,
        )?;
        eprintln!(
            "bench walkthrough: {} done in {:.1} s wall, {:.1} s CPU",
            config.name, run.wall_seconds, run.cpu_seconds
        );
        runs.push((config, run, None));
    }

    let (full_config, full_run, _) = &runs[0];
    let spec = JobSpec::parse(&full_config.toml, &job_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let params = Viewing::of_job(&spec)?;
    eprintln!("bench walkthrough: evaluating quality against full …");
    let refs = references(read_frames(&full_run.frame_exrs)?, &params);

    let mut results = Vec::with_capacity(runs.len());
    for (config, run, reused_from) in &runs {
        anyhow::ensure!(
            run.frame_exrs.len() == refs.len(),
            "{}: {} frames, full has {}",
            config.name,
            run.frame_exrs.len(),
            refs.len()
        );
        let load = |f: usize| read_frame(&run.frame_exrs[f]).map(|fr| fr.radiance);
        let quality = sequence_quality(&refs, &load, &params)
            .with_context(|| format!("quality of {}", config.name))?;
        let plan = walkthrough_report(run);
        results.push(BenchResult {
            pct_ray_traced: pct_ray_traced(config, run, plan.as_ref())?,
            wall_s: run.wall_seconds,
            cpu_s: run.cpu_seconds,
            keyframes: plan.as_ref().map(|p| p.keyframes.len()),
            keyframe_list: plan.map(|p| {
                let mut k = p.keyframes;
                k.sort_unstable();
                k
            }),
            quality,
            config: config.clone(),
            reused_from: reused_from.clone(),
            cpu_by_stage: run.cpu_by_stage.clone(),
        });
    }
    Ok((results, out))
}

/// The configurations no other beats on both CPU and mean d_AQM, by CPU.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    let mut front: Vec<usize> = (0..points.len())
        .filter(|&i| {
            let (c, d) = points[i];
            !points
                .iter()
                .enumerate()
                .any(|(j, &(cj, dj))| j != i && cj <= c && dj <= d && (cj < c || dj < d))
        })
        .collect();
    front.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    front
}

/// Which quality figure a Pareto plot puts on its y axis.
#[derive(Clone, Copy, Debug)]
pub enum ParetoAxis {
    /// Mean d_AQM, %.
    DAqm,
    /// Mean FLIP of the delivered frames.
    Flip,
}

/// `OUT/pareto.png` (mean d_AQM) or `OUT/pareto-flip.png` (mean FLIP): worker CPU seconds vs
/// quality, one point per configuration, the front as a line.
pub fn write_pareto(results: &[BenchResult], axis: ParetoAxis, path: &Path) -> anyhow::Result<()> {
    let (label, value): (&str, fn(&Quality) -> f64) = match axis {
        ParetoAxis::DAqm => ("mean d_AQM vs full, %", |q| q.mean_d_aqm),
        ParetoAxis::Flip => ("mean FLIP vs full (delivered 8-bit)", |q| q.mean_flip),
    };
    let points: Vec<(f64, f64)> = results
        .iter()
        .map(|r| (r.cpu_s, value(&r.quality)))
        .collect();
    let mut chart = Chart::new("walkthrough: worker CPU vs quality", "worker CPU, s", label);
    for (i, (r, &p)) in results.iter().zip(&points).enumerate() {
        chart.series.push(Series {
            name: r.config.name.clone(),
            color: PALETTE[i % PALETTE.len()],
            kind: SeriesKind::Points,
            points: vec![p],
        });
    }
    // From the origin, with room around the extreme points.
    let top = |f: fn(&(f64, f64)) -> f64| {
        points
            .iter()
            .map(f)
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max)
    };
    chart.x_range = Some((0.0, (top(|p| p.0) * 1.1).max(1e-3)));
    let y_min = match axis {
        ParetoAxis::DAqm => 1.0,
        ParetoAxis::Flip => 0.01,
    };
    chart.y_range = Some((0.0, (top(|p| p.1) * 1.1).max(y_min)));
    chart.series.push(Series {
        name: "Pareto front".into(),
        color: [40, 40, 40],
        kind: SeriesKind::Line,
        points: pareto_front(&points)
            .into_iter()
            .map(|i| points[i])
            .collect(),
    });
    chart.save_png(path)
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) => format!("{v:.digits$}"),
        None => "–".into(),
    }
}

fn print_table(results: &[BenchResult], job: &str, default_preset: Option<&str>) {
    let full = &results[0];
    let frames = full.quality.per_frame_d_aqm.len();
    println!(
        "walkthrough bench: {job}, {frames} frames; quality against `full` (d_AQM: % pixels over 1 JND with the sequence's pixel flow; PSNR on display-mapped RGB; FLIP and |Δ| on the delivered 8-bit frames)"
    );
    println!(
        "{:<18} {:>8} {:>9} {:>7} {:>9} {:>8} {:>8} {:>8} {:>7} {:>6} {:>6}",
        "config",
        "wall s",
        "CPU s",
        "CPU ×",
        "% traced",
        "mean d",
        "max d",
        "PSNR dB",
        "FLIP",
        "|Δ| 8b",
        "keys"
    );
    for r in results {
        let psnr = if r.quality.psnr_db.is_finite() {
            format!("{:.2}", r.quality.psnr_db)
        } else {
            "∞".into()
        };
        println!(
            "{:<18} {:>8.1} {:>9.1} {:>7} {:>9.1} {:>8.2} {:>8.2} {:>8} {:>7.4} {:>6.2} {:>6}",
            r.display_name(),
            r.wall_s,
            r.cpu_s,
            fmt_opt(ratio(full.cpu_s, r.cpu_s), 2),
            r.pct_ray_traced,
            r.quality.mean_d_aqm,
            r.quality.max_d_aqm,
            psnr,
            r.quality.mean_flip,
            r.quality.mean_abs_8bit,
            r.keyframes
                .map(|k| k.to_string())
                .unwrap_or_else(|| "all".into()),
        );
    }
    let Some(preset) = default_preset else {
        return;
    };
    let Some(r) = results
        .iter()
        .find(|r| r.config.mode == "walkthrough" && r.config.name == preset)
    else {
        return;
    };
    let ok = |b: bool| if b { "met" } else { "NOT met" };
    let cpu_ratio = ratio(full.cpu_s, r.cpu_s).unwrap_or(f64::INFINITY);
    println!("targets at the default preset `{preset}`:");
    println!(
        "  % pixels ray traced {:.1} ≤ {TARGET_PCT_RAY_TRACED}: {} (paper: 49.5)",
        r.pct_ray_traced,
        ok(r.pct_ray_traced <= TARGET_PCT_RAY_TRACED)
    );
    println!(
        "  worker CPU {cpu_ratio:.2}× less than full ≥ {TARGET_CPU_RATIO}×: {}",
        ok(cpu_ratio >= TARGET_CPU_RATIO)
    );
    println!(
        "  mean d_AQM {:.2} % ≤ {TARGET_MEAN_D_AQM} %: {}",
        r.quality.mean_d_aqm,
        ok(r.quality.mean_d_aqm <= TARGET_MEAN_D_AQM)
    );
    match results
        .iter()
        .find(|q| q.config.mode == "full" && q.config.name != full.config.name)
    {
        Some(floor) => {
            let limit = TARGET_FLIP_OVER_FLOOR * floor.quality.mean_flip;
            println!(
                "  mean FLIP {:.4} ≤ {TARGET_FLIP_OVER_FLOOR}× the noise floor {:.4} ({}): {}",
                r.quality.mean_flip,
                floor.quality.mean_flip,
                floor.config.name,
                ok(r.quality.mean_flip <= limit)
            );
        }
        None => println!("  mean FLIP against its noise floor: run with --noise-floor"),
    }
}

/// `glimpse bench walkthrough`.
pub fn run(args: BenchWalkthroughArgs) -> anyhow::Result<()> {
    let (results, out) = measure(&args)?;
    let pareto = out.join("pareto.png");
    write_pareto(&results, ParetoAxis::DAqm, &pareto)?;
    let pareto_flip = out.join("pareto-flip.png");
    write_pareto(&results, ParetoAxis::Flip, &pareto_flip)?;
    let per_frame: Vec<Value> = results
        .iter()
        .map(|r| {
            json!({
                "name": r.config.name,
                "keyframes": r.keyframe_list,
                "d_aqm": r.quality.per_frame_d_aqm,
                "flip": r.quality.per_frame_flip,
            })
        })
        .collect();
    let per_frame_path = out.join("quality.json");
    std::fs::write(&per_frame_path, serde_json::to_string_pretty(&per_frame)?)
        .with_context(|| format!("writing {}", per_frame_path.display()))?;
    let full_cpu = results[0].cpu_s;
    if args.run.json {
        for r in &results {
            println!("{}", r.to_json(full_cpu));
        }
    } else {
        let job = args.run.job.clone().unwrap_or_else(default_job);
        let default_preset = std::fs::read_to_string(&job)
            .ok()
            .and_then(|t| JobSpec::parse(&t, &job).ok())
            .map(|s| preset_name(s.quality.preset));
        print_table(&results, &job.display().to_string(), default_preset);
        let stages: Vec<(String, &BTreeMap<String, f64>)> = results
            .iter()
            .map(|r| (r.display_name(), &r.cpu_by_stage))
            .collect();
        crate::bench::print_cpu_by_stage(&stages);
        println!("plots: {} {}", pareto.display(), pareto_flip.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests;
