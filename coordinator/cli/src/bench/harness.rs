//! What the plan benches (`glimpse bench walkthrough`, `glimpse bench dynamic`) share, so that
//! both measure the same way: editing the job (`--frames`, `--scale`, its mode), running one
//! configuration end to end into a fresh directory, the reference sequence with its pixel flow,
//! and the per-frame quality of a sequence against it — d_AQM through the job's own display
//! transform and AQM parameters, PSNR of the display values, and the second opinion on the
//! delivered 8-bit frames ([`delivered`]: FLIP and mean 8-bit error).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use glimpse_common::aqm_params::AqmParams;
use glimpse_common::camera::Camera;
use glimpse_common::display::DisplayTransform;
use glimpse_common::frame::Frame;
use glimpse_common::job::JobSpec;
use glimpse_worker::aqm::{self, ImageRef, VelocityMap};
use rayon::prelude::*;

use super::delivered::{self, DeliveredError};
use crate::client::{JobFile, LocalRun, LocalRunOptions, run_job_locally};

/// What every plan bench is asked: which job, how much of it, where to, on how many workers.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BenchJobArgs {
    /// The job file (default: the bench's example, examples/atrium-walkthrough.toml or
    /// examples/room-dynamic.toml).
    pub job: Option<PathBuf>,
    /// Only the first N frames of the job.
    #[arg(long)]
    pub frames: Option<u32>,
    /// Scale the image size by S (e.g. 0.5: half width and height).
    #[arg(long)]
    pub scale: Option<f64>,
    /// Print one JSON object per configuration (one per line) instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Output directory: one subdirectory per configuration (emptied first) and the plots
    /// (default: glimpse-out/bench-walkthrough or glimpse-out/bench-dynamic).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Local worker processes per run (default: one using every core).
    #[arg(long)]
    pub workers: Option<usize>,
}

// ---------------------------------------------------------------------------------------------
// Job editing
// ---------------------------------------------------------------------------------------------

/// The job shortened to `frames` and resized by `scale`.
pub fn shrink(
    table: &mut toml::Table,
    frames: Option<u32>,
    scale: Option<f64>,
) -> anyhow::Result<()> {
    if let Some(n) = frames {
        anyhow::ensure!(n >= 1, "--frames must be at least 1");
        let have = table
            .get("frames")
            .and_then(toml::Value::as_integer)
            .unwrap_or(i64::MAX);
        table.insert("frames".into(), toml::Value::Integer(have.min(n as i64)));
    }
    if let Some(s) = scale {
        anyhow::ensure!(
            s.is_finite() && s > 0.0,
            "--scale must be a positive number, got {s}"
        );
        let size = match table.get("size").and_then(toml::Value::as_array) {
            Some(a) => {
                let dim = |i: usize| a.get(i).and_then(toml::Value::as_integer);
                match (dim(0), dim(1)) {
                    (Some(w), Some(h)) => [w, h],
                    _ => bail!("job field `size` must be [width, height]"),
                }
            }
            None => [640, 480],
        };
        let scaled = size.map(|d| toml::Value::Integer(((d as f64 * s).round() as i64).max(1)));
        table.insert("size".into(), toml::Value::Array(scaled.to_vec()));
    }
    Ok(())
}

/// Set the job's `mode`.
pub fn set_mode(table: &mut toml::Table, mode: &str) {
    table.insert("mode".into(), toml::Value::String(mode.into()));
}

// ---------------------------------------------------------------------------------------------
// Running one configuration
// ---------------------------------------------------------------------------------------------

/// The file each configuration's directory gets: the exact job it ran (`--reference` checks
/// it).
pub const JOB_FILE: &str = "job.toml";

/// Run `toml` (a configuration of `job` called `name`) end to end on this machine into `dir`,
/// emptied first, with its own frame cache `dir/cache` and journal, so nothing is reused from
/// an earlier run; `dir/job.toml` gets the exact job text.
pub fn run_configuration(
    job: &JobFile,
    name: &str,
    toml: &str,
    dir: &Path,
    workers: Option<usize>,
    quiet: bool,
) -> anyhow::Result<LocalRun> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("emptying {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let job_file = dir.join(JOB_FILE);
    std::fs::write(&job_file, toml).with_context(|| format!("writing {}", job_file.display()))?;
    let run_job = JobFile {
        toml: toml.to_string(),
        base_dir: job.base_dir.clone(),
        name: format!("{}-{name}", job.name),
        file_name: job.file_name.clone(),
    };
    run_job_locally(
        &run_job,
        &LocalRunOptions {
            out: dir.to_path_buf(),
            cache: Some(dir.join("cache")),
            workers,
            threads_per_worker: None,
            quiet,
            keep_serving: false,
        },
    )
    .with_context(|| format!("configuration {name}"))
}

/// Every frame a run delivered, in frame order, read in parallel.
pub fn read_frames(paths: &[PathBuf]) -> anyhow::Result<Vec<Frame>> {
    paths.par_iter().map(|p| read_frame(p)).collect()
}

// ---------------------------------------------------------------------------------------------
// Quality against a reference sequence
// ---------------------------------------------------------------------------------------------

/// The quality of a sequence against its reference.
#[derive(Clone, Debug, PartialEq)]
pub struct Quality {
    pub per_frame_d_aqm: Vec<f64>,
    pub mean_d_aqm: f64,
    pub max_d_aqm: f64,
    /// dB; +∞ when the sequences are identical.
    pub psnr_db: f64,
    /// FLIP of each delivered 8-bit frame against the reference's ([`delivered`]).
    pub per_frame_flip: Vec<f64>,
    pub mean_flip: f64,
    /// Mean |Δ| of the delivered 8-bit values against the reference, code values.
    pub mean_abs_8bit: f64,
}

/// One reference frame, ready to compare against.
pub struct Reference {
    pub width: usize,
    pub height: usize,
    pub radiance: Vec<[f32; 3]>,
    /// The sequence's pixel flow at this frame, deg/s.
    pub velocity: VelocityMap,
}

/// What the comparisons need of the job: its AQM parameters, display, fps and display ppd.
#[derive(Clone, Debug)]
pub struct Viewing {
    pub aqm: AqmParams,
    /// The job's display transform (docs/display.md): the AQM's display stage, the PSNR's
    /// values, the delivered frames FLIP sees and the dynamic bench's flicker.
    pub display: DisplayTransform,
    pub fps: f64,
    /// Pixels per degree of the job's display.
    pub ppd: f64,
}

impl Viewing {
    /// The job's parameters, with its display transform as its workers compute it.
    pub fn of_job(spec: &JobSpec) -> anyhow::Result<Viewing> {
        let display = glimpse_worker::render::exposure::job_display(spec)
            .map_err(|e| anyhow::anyhow!("display exposure: {e}"))?
            .transform;
        Ok(Viewing {
            aqm: spec.aqm_params(&display),
            display,
            fps: spec.fps,
            ppd: spec.display.pixels_per_degree(spec.size[0]),
        })
    }
}

/// The references of a sequence of frames: pixel flow from each frame's depth and the
/// cameras of its neighbours, as the worker's AQM calls see it.
pub fn references(full: Vec<Frame>, params: &Viewing) -> Vec<Reference> {
    let cameras: Vec<Camera> = full.iter().map(|f| f.camera).collect();
    full.into_par_iter()
        .enumerate()
        .map(|(i, frame)| {
            let prev = i.checked_sub(1).map(|j| &cameras[j]);
            let next = cameras.get(i + 1);
            let velocity = aqm::pixel_flow(
                &frame.depth,
                &frame.camera,
                prev,
                next,
                None,
                params.fps,
                params.ppd,
            );
            Reference {
                width: frame.camera.width as usize,
                height: frame.camera.height as usize,
                radiance: frame.radiance,
                velocity,
            }
        })
        .collect()
}

/// Σ squared error of display-mapped RGB (see the module docs) and the number of samples.
fn squared_error(
    reference: &Reference,
    test: &[[f32; 3]],
    display: &DisplayTransform,
) -> (f64, usize) {
    let map = |p: [f32; 3]| display.encode(p).map(|v| v.min(1.0) as f64);
    let sum = reference
        .radiance
        .iter()
        .zip(test)
        .map(|(a, b)| {
            let (a, b) = (map(*a), map(*b));
            (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>()
        })
        .sum();
    (sum, 3 * test.len())
}

/// One frame against its reference.
#[derive(Clone, Copy, Debug)]
pub struct FrameQuality {
    /// % of pixels over 1 JND, with the sequence's pixel flow.
    pub d_aqm: f64,
    /// Σ squared error of the display values and the number of values.
    pub squared_error: f64,
    pub values: usize,
    pub delivered: DeliveredError,
}

/// d_AQM of `test` against `reference`, its squared error, and the second opinion on the
/// delivered frames.
pub fn compare_frame(
    reference: &Reference,
    test: &[[f32; 3]],
    params: &Viewing,
) -> anyhow::Result<FrameQuality> {
    anyhow::ensure!(
        test.len() == reference.radiance.len(),
        "frame has {} pixels, the reference {}",
        test.len(),
        reference.radiance.len()
    );
    let report = aqm::compare(
        &ImageRef::rgb(reference.width, reference.height, &reference.radiance),
        &ImageRef::rgb(reference.width, reference.height, test),
        Some(&reference.velocity),
        None,
        &params.aqm,
    )
    .map_err(|e| anyhow::anyhow!("AQM: {e}"))?;
    let (squared_error, values) = squared_error(reference, test, &params.display);
    let delivered = delivered::compare(
        &reference.radiance,
        test,
        reference.width,
        reference.height,
        &params.display,
        params.ppd,
    )?;
    Ok(FrameQuality {
        d_aqm: report.pct_over_1jnd,
        squared_error,
        values,
        delivered,
    })
}

/// The quality of a sequence (`load(f)` gives frame f's radiance) against the references, one
/// frame per rayon task.
pub fn sequence_quality(
    references: &[Reference],
    load: &(dyn Fn(usize) -> anyhow::Result<Vec<[f32; 3]>> + Sync),
    params: &Viewing,
) -> anyhow::Result<Quality> {
    let per_frame: Vec<FrameQuality> = references
        .par_iter()
        .enumerate()
        .map(|(f, r)| {
            let test = load(f)?;
            compare_frame(r, &test, params).with_context(|| format!("frame {f}"))
        })
        .collect::<anyhow::Result<_>>()?;
    let d: Vec<f64> = per_frame.iter().map(|p| p.d_aqm).collect();
    let flip: Vec<f64> = per_frame.iter().map(|p| p.delivered.flip_mean).collect();
    let (se, n) = per_frame.iter().fold((0.0, 0usize), |(s, n), p| {
        (s + p.squared_error, n + p.values)
    });
    let mse = if n > 0 { se / n as f64 } else { 0.0 };
    let psnr_db = if mse > 0.0 {
        -10.0 * mse.log10()
    } else {
        f64::INFINITY
    };
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let abs: Vec<f64> = per_frame
        .iter()
        .map(|p| p.delivered.mean_abs_8bit)
        .collect();
    Ok(Quality {
        mean_d_aqm: mean(&d),
        max_d_aqm: d.iter().copied().fold(0.0, f64::max),
        per_frame_d_aqm: d,
        psnr_db,
        mean_flip: mean(&flip),
        per_frame_flip: flip,
        mean_abs_8bit: mean(&abs),
    })
}

/// One frame EXR as the job delivered it.
pub fn read_frame(path: &Path) -> anyhow::Result<Frame> {
    glimpse_common::frame_io::read_exr(path).map_err(|e| anyhow::anyhow!("{e}"))
}
