//! `glimpse bench dynamic [job.toml]`: the dynamic mode's photon trade, measured in one
//! invocation. Each configuration is a full local run of the job
//! through the service ([`run_configuration`]) with its own output directory and its own cache,
//! so nothing is reused between configurations:
//!
//! * **(b) `temporal`** — the job as written: temporal photon collection and the AQM
//!   photon-budget loop (`[photons]` as in the file).
//! * **(c) `reference`** — temporal collection off, `--ref-photons` photons per frame (default
//!   [`REF_FACTOR`] × (b)'s largest N_frame), no doubling (`max_doublings = 0`).
//! * **(a) `baseline`** — temporal collection off (every frame only its own photons), a fixed
//!   N per frame, no doubling: N starts at (b)'s N0 and doubles until the mean d_AQM against the
//!   reference is ≤ (b)'s (tries are listed as `baseline_try`). N stays ≤ half the reference's
//!   count; if that does not get there, the ratio is reported as a lower bound.
//! * **`d_thr=X`** — (b) with `photons.d_thr_pct = X` for each `--sweep` value (the run of (b)
//!   stands for its own d_thr): the time-vs-quality table and `tradeoff.png`.
//!
//! Every configuration uses the job's seed, so photon batches of one frame are the same
//! photons in every configuration (batch seeds depend on job seed, frame and batch only): a
//! configuration shares the first of the reference's batches. That correlation makes d_AQM
//! against the reference smaller than against an independent one, most for the baseline's
//! largest tries (up to half the reference's photons), so the baseline's photon count found is
//! if anything too low, and the measured ratio (a)/(b) is conservative.
//!
//! Measures per configuration (`--json`: one object per line with these names):
//! * `photons_total` — photons traced, from the run's plan report (`plan.photons.total`);
//! * `cpu_s` — Σ worker task CPU seconds; `wall_s` — the run's wall time;
//! * `mean_d_aqm` — d_AQM in percent of pixels above 1 JND, of each frame against the reference
//!   frame, averaged over frames. The AQM runs with the job's `[quality.aqm]` parameters and
//!   the reference frame's pixel flow (its depth reprojected into the cameras of the frames
//!   before and after, at the job's fps and display ppd), as the walkthrough tasks call it;
//! * `flicker` — temporal flicker of static pixels, percent of display white:
//!   with v(p) the Rec. 709 luminance of what the job's display transform shows of the pixel
//!   (docs/display.md: its one exposure and tone curve, clipped at white), a pixel p
//!   is *static* between frames f and f+1 when the reference has the same object id there in
//!   both, the same view depth (both background, or within 10⁻⁴ relative) and a display value
//!   that changes by at most [`STATIC_REF_CHANGE`]; flicker = 100 · mean over all static
//!   (f, p) of |v(I_{f+1}(p)) − v(I_f(p))|. Lighting that really changes (a moving shadow)
//!   changes the reference and is excluded; what is left is noise that changes from frame to
//!   frame, which the eye sees as flicker;
//! * `mean_flip`, `mean_abs_8bit` — a second opinion the AQM did not write: FLIP and the mean
//!   |Δ| of the 8-bit values, of each delivered frame (the job's display transform, sRGB)
//!   against the reference's, averaged over frames.
//!
//! The target: (b) traces ≥ 4× fewer photons than (a) at equal or lower d_AQM, with
//! lower flicker. The table prints the measured ratio next to it.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use glimpse_common::display::{DisplayTransform, luminance};
use glimpse_common::frame::Frame;
use glimpse_common::job::JobSpec;
use serde_json::{Value, json};

use super::harness::{
    BenchJobArgs, Reference, Viewing, read_frames, references, run_configuration, sequence_quality,
    set_mode, shrink,
};
use crate::client::{JobFile, LocalRun};
use crate::plot::{Chart, PALETTE, Series, SeriesKind};
use glimpse_coordinator::plan::DynamicReport;

/// The reference traces this many times (b)'s largest N_frame per frame, unless
/// `--ref-photons` says otherwise.
pub const REF_FACTOR: u64 = 32;
/// A pixel whose reference display value changes by more than this between two frames is not
/// static (fraction of display white).
pub const STATIC_REF_CHANGE: f32 = 0.01;
/// The target ratio of baseline to temporal photons.
pub const TARGET_RATIO: f64 = 4.0;

#[derive(Debug, clap::Args)]
pub struct BenchDynamicArgs {
    #[command(flatten)]
    pub run: BenchJobArgs,
    /// `photons.d_thr_pct` values of the sweep (`--sweep ''`: none).
    #[arg(long, value_delimiter = ',', default_value = "1.5,3,6,12")]
    pub sweep: Vec<String>,
    /// Photons per frame of the reference (default: 32 × (b)'s largest N_frame).
    #[arg(long)]
    pub ref_photons: Option<u64>,
}

/// One measured configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigResult {
    pub name: String,
    /// `photons.d_thr_pct` (the loop's threshold), `None` without the loop.
    pub d_thr_pct: Option<f64>,
    pub temporal: bool,
    pub photons_total: u64,
    pub photons_per_frame: f64,
    pub cpu_s: f64,
    pub wall_s: f64,
    pub mean_d_aqm: f64,
    pub d_aqm_per_frame: Vec<f64>,
    /// Mean FLIP of the delivered 8-bit frames against the reference's (`super::delivered`).
    pub mean_flip: f64,
    /// Mean |Δ| of the delivered 8-bit values against the reference's, code values.
    pub mean_abs_8bit: f64,
    pub flicker: f64,
    pub out: PathBuf,
    /// Worker CPU seconds by pipeline stage (`docs/report.md`).
    pub cpu_by_stage: std::collections::BTreeMap<String, f64>,
}

impl ConfigResult {
    pub fn to_json(&self) -> Value {
        json!({
            "name": self.name,
            "photons_total": self.photons_total,
            "photons_per_frame": self.photons_per_frame,
            "cpu_s": self.cpu_s,
            "wall_s": self.wall_s,
            "mean_d_aqm": self.mean_d_aqm,
            "mean_flip": self.mean_flip,
            "mean_abs_8bit": self.mean_abs_8bit,
            "flicker": self.flicker,
            "cpu_by_stage": self.cpu_by_stage,
            "d_thr_pct": self.d_thr_pct,
            "temporal": self.temporal,
            "d_aqm_per_frame": self.d_aqm_per_frame,
        })
    }
}

/// Everything the bench measured.
#[derive(Clone, Debug)]
pub struct BenchResult {
    pub reference: ConfigResult,
    pub temporal: ConfigResult,
    pub baseline: ConfigResult,
    /// The baseline's tries below the chosen one.
    pub baseline_tries: Vec<ConfigResult>,
    /// The baseline reached (b)'s d_AQM (else the ratio is a lower bound).
    pub baseline_reached: bool,
    /// The sweep, by d_thr_pct (the run of (b) included at its own value).
    pub sweep: Vec<ConfigResult>,
    pub plot: Option<PathBuf>,
}

impl BenchResult {
    /// Photons of (a) per photon of (b).
    pub fn photon_ratio(&self) -> f64 {
        self.baseline.photons_total as f64 / self.temporal.photons_total.max(1) as f64
    }
    /// Every configuration in the order the JSON lists them.
    pub fn rows(&self) -> Vec<&ConfigResult> {
        let mut rows = vec![&self.reference, &self.temporal, &self.baseline];
        rows.extend(&self.baseline_tries);
        rows.extend(self.sweep.iter().filter(|c| c.name != self.temporal.name));
        rows
    }
}

// ---------------------------------------------------------------------------------------------
// Job editing
// ---------------------------------------------------------------------------------------------

/// What a configuration changes in the job.
#[derive(Clone, Debug, Default, PartialEq)]
struct Edits {
    temporal: Option<bool>,
    initial_per_frame: Option<u64>,
    max_doublings: Option<u32>,
    d_thr_pct: Option<f64>,
}

/// The job text with `mode = "dynamic"`, `--frames`, `--scale` and `edits` applied.
fn edit_job(
    text: &str,
    frames: Option<u32>,
    scale: Option<f64>,
    edits: &Edits,
) -> anyhow::Result<String> {
    let mut doc: toml::Table = toml::from_str(text).context("parsing the job")?;
    set_mode(&mut doc, "dynamic");
    shrink(&mut doc, frames, scale)?;
    if *edits == Edits::default() {
        return Ok(toml::to_string(&doc)?);
    }
    let photons = doc
        .entry("photons")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .context("the job's `photons` is not a table")?;
    if let Some(t) = edits.temporal {
        photons.insert("temporal".into(), toml::Value::Boolean(t));
    }
    if let Some(n) = edits.initial_per_frame {
        photons.insert("initial_per_frame".into(), toml::Value::Integer(n as i64));
    }
    if let Some(d) = edits.max_doublings {
        photons.insert("max_doublings".into(), toml::Value::Integer(d as i64));
    }
    if let Some(d) = edits.d_thr_pct {
        photons.insert("d_thr_pct".into(), toml::Value::Float(d));
    }
    Ok(toml::to_string(&doc)?)
}

// ---------------------------------------------------------------------------------------------
// Measures
// ---------------------------------------------------------------------------------------------

fn check_sizes(frames: &[Frame], reference: &[Frame]) -> anyhow::Result<()> {
    if frames.len() != reference.len() {
        bail!(
            "{} frames against a reference of {}",
            frames.len(),
            reference.len()
        );
    }
    for (i, (a, r)) in frames.iter().zip(reference).enumerate() {
        if (a.width(), a.height()) != (r.width(), r.height()) {
            bail!(
                "frame {i} is {}×{}, the reference {}×{}",
                a.width(),
                a.height(),
                r.width(),
                r.height()
            );
        }
    }
    Ok(())
}

/// Display value of a pixel: the luminance of what the job's display shows (docs/display.md),
/// clipped at white; non-finite input as the display transform sanitises it.
fn display_value(rgb: [f32; 3], display: &DisplayTransform) -> f32 {
    luminance(display.encode(rgb).map(|v| v.min(1.0)))
}

fn same_depth(a: f32, b: f32) -> bool {
    if a.is_infinite() || b.is_infinite() {
        return a == b;
    }
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs())
}

/// The flicker of `frames` (module header): percent of display white, mean over static pixels
/// of consecutive frames; 0 when no pixel is static. Also returns the static pixel count.
pub fn flicker(
    frames: &[Frame],
    reference: &[Frame],
    display: &DisplayTransform,
) -> anyhow::Result<(f64, u64)> {
    check_sizes(frames, reference)?;
    let e = display;
    let mut sum = 0.0f64;
    let mut count = 0u64;
    for f in 1..frames.len() {
        let (r0, r1) = (&reference[f - 1], &reference[f]);
        if (r0.width(), r0.height()) != (r1.width(), r1.height()) {
            continue;
        }
        let (i0, i1) = (&frames[f - 1], &frames[f]);
        for p in 0..r0.pixel_count() {
            let still = r0.object_id[p] == r1.object_id[p]
                && same_depth(r0.depth[p], r1.depth[p])
                && (display_value(r1.radiance[p], e) - display_value(r0.radiance[p], e)).abs()
                    <= STATIC_REF_CHANGE;
            if still {
                sum += (display_value(i1.radiance[p], e) - display_value(i0.radiance[p], e)).abs()
                    as f64;
                count += 1;
            }
        }
    }
    Ok((
        if count > 0 {
            100.0 * sum / count as f64
        } else {
            0.0
        },
        count,
    ))
}

// ---------------------------------------------------------------------------------------------
// Running configurations
// ---------------------------------------------------------------------------------------------

/// The bench's inputs, resolved.
struct Bench {
    job: JobFile,
    frames: Option<u32>,
    scale: Option<f64>,
    out: PathBuf,
    workers: Option<usize>,
    quiet: bool,
}

/// One finished run: its frames and plan report.
struct Run {
    local: LocalRun,
    frames: Vec<Frame>,
    plan: DynamicReport,
}

impl Bench {
    fn run(&self, name: &str, edits: &Edits) -> anyhow::Result<Run> {
        let toml = edit_job(&self.job.toml, self.frames, self.scale, edits)
            .with_context(|| format!("configuration {name}"))?;
        if !self.quiet {
            eprintln!("bench dynamic: running {name} …");
        }
        let out = self.out.join(name);
        let local = run_configuration(&self.job, name, &toml, &out, self.workers, self.quiet)?;
        let frames = read_frames(&local.frame_exrs)?;
        let plan = local
            .report
            .get("plan")
            .and_then(crate::report::dynamic::parse)
            .filter(|p| p.mode == "dynamic")
            .with_context(|| {
                format!(
                    "configuration {name}: report {} has no dynamic plan section (did the job run in dynamic mode?)",
                    local.report_path.display()
                )
            })?;
        // The cache holds every photon batch: drop it, the frames are exported.
        let _ = std::fs::remove_dir_all(out.join("cache"));
        Ok(Run {
            local,
            frames,
            plan,
        })
    }
}

/// The reference run, ready to measure the other configurations against.
struct Measurer {
    /// The reference frames as delivered (flicker needs their depth and object ids).
    frames: Vec<Frame>,
    /// The same frames with their pixel flow, for the per-frame quality.
    references: Vec<Reference>,
    viewing: Viewing,
}

impl Measurer {
    fn measure(
        &self,
        name: &str,
        run: &Run,
        temporal: bool,
        d_thr_pct: Option<f64>,
    ) -> anyhow::Result<ConfigResult> {
        check_sizes(&run.frames, &self.frames).with_context(|| format!("configuration {name}"))?;
        let load = |f: usize| Ok(run.frames[f].radiance.clone());
        let quality = sequence_quality(&self.references, &load, &self.viewing)
            .with_context(|| format!("configuration {name}"))?;
        let (flicker, _) = flicker(&run.frames, &self.frames, &self.viewing.display)?;
        let photons_total = run.plan.photons.total;
        let n = run.frames.len().max(1) as f64;
        Ok(ConfigResult {
            name: name.into(),
            d_thr_pct,
            temporal,
            photons_total,
            photons_per_frame: photons_total as f64 / n,
            cpu_s: run.local.cpu_seconds,
            wall_s: run.local.wall_seconds,
            cpu_by_stage: run.local.cpu_by_stage.clone(),
            mean_d_aqm: quality.mean_d_aqm,
            d_aqm_per_frame: quality.per_frame_d_aqm,
            mean_flip: quality.mean_flip,
            mean_abs_8bit: quality.mean_abs_8bit,
            flicker,
            out: run
                .local
                .report_path
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_default(),
        })
    }
}

fn sweep_name(d: f64) -> String {
    format!("d_thr={d}")
}

/// Runs every configuration (module header) and writes `tradeoff.png` into `out`.
fn run_bench(
    bench: &Bench,
    sweep: &[f64],
    ref_photons: Option<u64>,
) -> anyhow::Result<BenchResult> {
    // (b): the job as written.
    let b = bench.run("temporal", &Edits::default())?;
    let spec_text = edit_job(
        &bench.job.toml,
        bench.frames,
        bench.scale,
        &Edits::default(),
    )?;
    let spec = JobSpec::parse(
        &spec_text,
        &bench.job.base_dir.join(format!("{}.toml", bench.job.name)),
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let b_thr = b.plan.d_thr_pct;
    let n0 = b.plan.initial_per_frame.max(1);
    let batch = b.plan.batch_size.max(1);

    // (c): temporal off, many photons per frame.
    let n_ref = ref_photons
        .unwrap_or_else(|| {
            REF_FACTOR
                * b.plan
                    .segments
                    .iter()
                    .map(|s| s.n_frame)
                    .max()
                    .unwrap_or(0)
                    .max(n0)
        })
        .max(2 * batch);
    let c = bench.run(
        "reference",
        &Edits {
            temporal: Some(false),
            initial_per_frame: Some(n_ref),
            max_doublings: Some(0),
            ..Default::default()
        },
    )?;
    let viewing = Viewing::of_job(&spec)?;
    let m = Measurer {
        references: references(c.frames.clone(), &viewing),
        frames: c.frames.clone(),
        viewing,
    };
    let reference = m.measure("reference", &c, false, None)?;
    let temporal = m.measure("temporal", &b, true, Some(b_thr))?;

    // (a): temporal off, fixed N doubling until its d_AQM is no worse than (b)'s.
    let mut tries = Vec::new();
    let mut n = n0;
    let (baseline, reached) = loop {
        let name = format!("baseline-n{n}");
        let run = bench.run(
            &name,
            &Edits {
                temporal: Some(false),
                initial_per_frame: Some(n),
                max_doublings: Some(0),
                ..Default::default()
            },
        )?;
        let r = m.measure(&name, &run, false, None)?;
        if !bench.quiet {
            eprintln!(
                "bench dynamic: baseline at {n} photons/frame: mean d_AQM {:.3} % (temporal {:.3} %)",
                r.mean_d_aqm, temporal.mean_d_aqm
            );
        }
        if r.mean_d_aqm <= temporal.mean_d_aqm {
            break (r, true);
        }
        if n * 2 > n_ref / 2 {
            break (r, false);
        }
        tries.push(r);
        n *= 2;
    };
    let mut baseline = baseline;
    baseline.name = "baseline".into();
    for t in &mut tries {
        t.name = "baseline_try".into();
    }

    // The d_thr sweep; (b) is its own point.
    let mut sweep_rows = Vec::new();
    for &d in sweep {
        if !(d.is_finite() && d > 0.0 && d <= 100.0) {
            bail!("--sweep: d_thr_pct must be in (0, 100], got {d}");
        }
        if (d - b_thr).abs() < 1e-9 {
            sweep_rows.push(temporal.clone());
            continue;
        }
        let name = sweep_name(d);
        let run = bench.run(
            &name,
            &Edits {
                d_thr_pct: Some(d),
                ..Default::default()
            },
        )?;
        sweep_rows.push(m.measure(&name, &run, true, Some(d))?);
    }
    sweep_rows.sort_by(|x, y| {
        x.d_thr_pct
            .partial_cmp(&y.d_thr_pct)
            .unwrap_or(std::cmp::Ordering::Equal)
    });

    let mut result = BenchResult {
        reference,
        temporal,
        baseline,
        baseline_tries: tries,
        baseline_reached: reached,
        sweep: sweep_rows,
        plot: None,
    };
    let plot = bench.out.join("tradeoff.png");
    tradeoff_chart(&result).save_png(&plot)?;
    result.plot = Some(plot);
    Ok(result)
}

/// CPU seconds against mean d_AQM: the d_thr sweep as a line, (a) and (b) as points.
pub fn tradeoff_chart(r: &BenchResult) -> Chart {
    let mut chart = Chart::new(
        "Dynamic mode: time vs quality",
        "mean d_AQM against the reference, % pixels > 1 JND",
        "worker CPU s",
    );
    chart.series.push(Series {
        name: "(b) d_thr sweep".into(),
        color: PALETTE[0],
        kind: SeriesKind::LinePoints,
        points: r.sweep.iter().map(|c| (c.mean_d_aqm, c.cpu_s)).collect(),
    });
    chart.series.push(Series {
        name: format!(
            "(b) temporal, d_thr {} %",
            r.temporal.d_thr_pct.unwrap_or(0.0)
        ),
        color: PALETTE[1],
        kind: SeriesKind::Points,
        points: vec![(r.temporal.mean_d_aqm, r.temporal.cpu_s)],
    });
    let mut base: Vec<(f64, f64)> = r
        .baseline_tries
        .iter()
        .chain(std::iter::once(&r.baseline))
        .map(|c| (c.mean_d_aqm, c.cpu_s))
        .collect();
    base.sort_by(|a, b| a.0.total_cmp(&b.0));
    chart.series.push(Series {
        name: "(a) no temporal".into(),
        color: PALETTE[2],
        kind: SeriesKind::LinePoints,
        points: base,
    });
    chart
}

fn print_table(r: &BenchResult) {
    println!(
        "{:<24} {:>6} {:>9} {:>13} {:>14} {:>9} {:>8} {:>12} {:>8} {:>7} {:>10}",
        "configuration",
        "d_thr%",
        "temporal",
        "photons/frame",
        "photons total",
        "CPU s",
        "wall s",
        "mean d_AQM%",
        "FLIP",
        "|Δ| 8b",
        "flicker%"
    );
    for c in r.rows() {
        println!(
            "{:<24} {:>6} {:>9} {:>13.0} {:>14} {:>9.1} {:>8.1} {:>12.3} {:>8.4} {:>7.2} {:>10.4}",
            match c.name.as_str() {
                "baseline_try" => "  (a) try".to_string(),
                "baseline" => "(a) baseline".to_string(),
                "temporal" => "(b) temporal + AQM".to_string(),
                "reference" => "(c) reference".to_string(),
                other => other.to_string(),
            },
            c.d_thr_pct.map_or("-".to_string(), |d| format!("{d}")),
            if c.temporal { "on" } else { "off" },
            c.photons_per_frame,
            c.photons_total,
            c.cpu_s,
            c.wall_s,
            c.mean_d_aqm,
            c.mean_flip,
            c.mean_abs_8bit,
            c.flicker
        );
    }
    let ratio = r.photon_ratio();
    println!();
    println!(
        "target: (b) traces ≥ {TARGET_RATIO}× fewer photons than (a) at equal or lower d_AQM, and lower flicker"
    );
    println!(
        "measured: (a)/(b) photons {}{ratio:.2}× ({}), d_AQM (b) {:.3} % vs (a) {:.3} %, flicker (b) {:.4} % vs (a) {:.4} % ({}); CPU (a)/(b) {:.2}×",
        if r.baseline_reached { "" } else { "≥ " },
        if ratio >= TARGET_RATIO {
            "met"
        } else {
            "not met"
        },
        r.temporal.mean_d_aqm,
        r.baseline.mean_d_aqm,
        r.temporal.flicker,
        r.baseline.flicker,
        if r.temporal.flicker < r.baseline.flicker {
            "lower"
        } else {
            "not lower"
        },
        r.baseline.cpu_s / r.temporal.cpu_s.max(1e-9),
    );
    if let Some(last) = r.baseline_tries.last().filter(|_| r.baseline_reached) {
        // Doubling brackets the baseline's equal-quality count between its last failing try
        // and the one that passed.
        println!(
            "bracket: (a) fails at {:.0} photons/frame (d_AQM {:.3} %) and passes at {:.0}: the equal-d_AQM ratio lies in ({:.2}×, {ratio:.2}×]",
            last.photons_per_frame,
            last.mean_d_aqm,
            r.baseline.photons_per_frame,
            last.photons_total as f64 / r.temporal.photons_total.max(1) as f64,
        );
    }
    if !r.baseline_reached {
        println!(
            "note: the baseline did not reach (b)'s d_AQM below half the reference's photons; the ratio is a lower bound"
        );
    }
    let stages: Vec<(String, &std::collections::BTreeMap<String, f64>)> = r
        .rows()
        .into_iter()
        .map(|c| (c.name.clone(), &c.cpu_by_stage))
        .collect();
    crate::bench::print_cpu_by_stage(&stages);
    if let Some(p) = &r.plot {
        println!("plot: {}", p.display());
    }
}

pub fn run(args: BenchDynamicArgs) -> anyhow::Result<()> {
    let path = args
        .run
        .job
        .clone()
        .unwrap_or_else(|| PathBuf::from("examples/room-dynamic.toml"));
    let job = JobFile::read(&path)?;
    let out = args
        .run
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("glimpse-out/bench-dynamic"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let bench = Bench {
        job,
        frames: args.run.frames,
        scale: args.run.scale,
        out: out.clone(),
        workers: args.run.workers,
        quiet: args.run.json,
    };
    let sweep = args
        .sweep
        .iter()
        .filter(|v| !v.trim().is_empty())
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .map_err(|e| anyhow::anyhow!("--sweep: `{v}` is not a d_thr_pct value: {e}"))
        })
        .collect::<anyhow::Result<Vec<f64>>>()?;
    let result = run_bench(&bench, &sweep, args.ref_photons)?;
    let lines: Vec<String> = result
        .rows()
        .iter()
        .map(|c| c.to_json().to_string())
        .collect();
    std::fs::write(out.join("bench.json"), lines.join("\n") + "\n")
        .with_context(|| format!("writing {}", out.join("bench.json").display()))?;
    if args.run.json {
        for l in lines {
            println!("{l}");
        }
    } else {
        print_table(&result);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use glam::DVec3;
    use glimpse_common::camera::Camera;

    use super::*;

    /// Exposure 2, clipped: the reference's 0.5 is display white.
    const CLIP_2: DisplayTransform = DisplayTransform {
        exposure: 2.0,
        tone_curve: glimpse_common::display::ToneCurve::Clip,
    };

    fn camera(w: u32, h: u32) -> Camera {
        Camera::look_at(DVec3::new(0.0, 0.0, 3.0), DVec3::ZERO, DVec3::Y, 50.0, w, h).unwrap()
    }

    /// A grey wall 2 m away everywhere, id 1; value `v` per pixel.
    fn frame(v: impl Fn(usize) -> f32) -> Frame {
        let mut f = Frame::new(camera(8, 4));
        for p in 0..f.pixel_count() {
            let x = v(p);
            f.radiance[p] = [x, x, x];
            f.depth[p] = 2.0;
            f.object_id[p] = 1;
        }
        f
    }

    #[test]
    fn flicker_is_zero_for_a_steady_sequence_and_grows_with_noise() {
        let reference: Vec<Frame> = (0..4).map(|_| frame(|_| 0.5)).collect();
        let e = &CLIP_2;
        let (f0, n) = flicker(&reference, &reference, e).unwrap();
        assert_eq!((f0, n), (0.0, 3 * 32));
        // 0.25 ± 2 %, the sign alternating per frame: v = 0.5 ± 0.01, |Δv| = 0.02 → 2 % of white.
        let noisy: Vec<Frame> = (0..4)
            .map(|f| frame(move |p| 0.25 * (1.0 + if (p + f) % 2 == 0 { 0.02 } else { -0.02 })))
            .collect();
        let (f1, _) = flicker(&noisy, &reference, e).unwrap();
        assert!((f1 - 2.0).abs() < 1e-3, "{f1}");
        let noisier: Vec<Frame> = (0..4)
            .map(|f| frame(move |p| 0.25 * (1.0 + if (p + f) % 2 == 0 { 0.05 } else { -0.05 })))
            .collect();
        assert!(flicker(&noisier, &reference, e).unwrap().0 > f1);
    }

    #[test]
    fn flicker_ignores_pixels_that_change_in_the_reference() {
        // The left half of the reference moves (depth and id change) or its lighting changes:
        // those pixels do not count, however much the sequence changes there.
        let reference: Vec<Frame> = (0..3)
            .map(|f| {
                let mut fr = frame(|p| if p % 8 < 2 && f % 2 == 1 { 0.1 } else { 0.5 });
                for p in 0..fr.pixel_count() {
                    if p % 8 == 2 || p % 8 == 3 {
                        fr.object_id[p] = 1 + f as u32;
                    }
                }
                fr
            })
            .collect();
        let seq: Vec<Frame> = (0..3)
            .map(|f| frame(|p| if p % 8 < 4 { [0.0, 1.0][f % 2] } else { 0.5 }))
            .collect();
        let e = &CLIP_2;
        let (fl, n) = flicker(&seq, &reference, e).unwrap();
        assert_eq!(n, 2 * 4 * 4, "only the right half is static");
        assert_eq!(fl, 0.0);
        // Non-finite pixels count as black/white, never NaN.
        let mut bad = seq.clone();
        bad[1].radiance[7] = [f32::NAN; 3];
        bad[2].radiance[7] = [f32::INFINITY; 3];
        assert!(flicker(&bad, &reference, e).unwrap().0.is_finite());
        // Mismatched sequences are refused.
        assert!(flicker(&seq[..2], &reference, e).is_err());
    }

    #[test]
    fn job_edits_set_mode_frames_size_and_photons() {
        let text =
            "scene = \"s.gltf\"\nframes = 40\nsize = [320, 240]\n[photons]\nd_thr_pct = 3.0\n";
        let out = edit_job(
            text,
            Some(5),
            Some(0.25),
            &Edits {
                temporal: Some(false),
                initial_per_frame: Some(64_000),
                max_doublings: Some(0),
                d_thr_pct: Some(6.0),
            },
        )
        .unwrap();
        let doc: toml::Table = toml::from_str(&out).unwrap();
        assert_eq!(doc["mode"].as_str(), Some("dynamic"));
        assert_eq!(doc["frames"].as_integer(), Some(5));
        assert_eq!(doc["size"].as_array().unwrap()[0].as_integer(), Some(80));
        assert_eq!(doc["size"].as_array().unwrap()[1].as_integer(), Some(60));
        let p = doc["photons"].as_table().unwrap();
        assert_eq!(p["temporal"].as_bool(), Some(false));
        assert_eq!(p["initial_per_frame"].as_integer(), Some(64_000));
        assert_eq!(p["max_doublings"].as_integer(), Some(0));
        assert_eq!(p["d_thr_pct"].as_float(), Some(6.0));
        // --frames never adds frames; no [photons] table is created when nothing is set.
        let out = edit_job(
            "scene = \"s.gltf\"\nframes = 3\n",
            Some(10),
            None,
            &Edits::default(),
        )
        .unwrap();
        let doc: toml::Table = toml::from_str(&out).unwrap();
        assert_eq!(doc["frames"].as_integer(), Some(3));
        assert!(!doc.contains_key("photons"));
        assert!(edit_job(text, None, Some(-1.0), &Edits::default()).is_err());
    }
}
