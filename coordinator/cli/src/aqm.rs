//! `glimpse aqm`: compare two frames with the Animation Quality Metric.
//!
//! Inputs: any RGB(A) OpenEXR file (linear radiance; read with the `exr` crate) or a PNG
//! (8/16-bit sRGB, decoded to linear). Both must have the same size.
//!
//! `--velocity v.exr`: an OpenEXR file of the same size whose channels **R and G are the
//! image-plane velocity vx, vy in degrees of visual angle per second** (x to the right, **y
//! downward**, i.e. along increasing rows), B/A ignored. Non-finite vectors are sanitised to 0
//! and counted. Without it the frame is treated as static.
//!
//! Outputs: a one-line summary (or one JSON object with `--json`), optionally the P and JND
//! maps as an EXR (`--map`, channels `P` and `JND`, f32) and a false-colour PNG (`--png`):
//! image a in grey, differences painted over it from green (P ≈ 0.5) through yellow (1 JND,
//! P = 0.75) to red (≥ 2 JND).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use glimpse_common::aqm_params::{AqmParams, DisplayModel, EyeModel, Masking};
use glimpse_common::display::{DisplayTransform, ToneCurve};
use glimpse_worker::aqm::{self, AqmReport, ImageRef, VelocityMap};

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum MaskingArg {
    PerChannel,
    RadialOnly,
    None,
}

impl From<MaskingArg> for Masking {
    fn from(m: MaskingArg) -> Masking {
        match m {
            MaskingArg::PerChannel => Masking::PerChannel,
            MaskingArg::RadialOnly => Masking::RadialOnly,
            MaskingArg::None => Masking::None,
        }
    }
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ToneCurveArg {
    Filmic,
    Clip,
    Linear,
}

impl From<ToneCurveArg> for ToneCurve {
    fn from(t: ToneCurveArg) -> ToneCurve {
        match t {
            ToneCurveArg::Filmic => ToneCurve::Filmic,
            ToneCurveArg::Clip => ToneCurve::Clip,
            ToneCurveArg::Linear => ToneCurve::Linear,
        }
    }
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum EyeArg {
    Tracked,
    Fixed,
    DalyPursuit,
}

impl From<EyeArg> for EyeModel {
    fn from(e: EyeArg) -> EyeModel {
        match e {
            EyeArg::Tracked => EyeModel::Tracked,
            EyeArg::Fixed => EyeModel::Fixed,
            EyeArg::DalyPursuit => EyeModel::DalyPursuit,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct AqmArgs {
    /// First rendering (EXR or PNG).
    pub a: PathBuf,
    /// Second rendering of the same frame (EXR or PNG).
    pub b: PathBuf,
    /// Image-plane velocity map: EXR with R, G = vx, vy in deg/s (y down).
    #[arg(long)]
    pub velocity: Option<PathBuf>,
    /// Pixels per visual degree (instead of the screen geometry).
    #[arg(long, conflicts_with_all = ["screen_width_m", "viewing_distance_m"])]
    pub ppd: Option<f64>,
    /// Physical width of the displayed image, metres (default 0.5313, a 24" 16:9 screen).
    #[arg(long)]
    pub screen_width_m: Option<f64>,
    /// Viewing distance, metres (default 0.6).
    #[arg(long)]
    pub viewing_distance_m: Option<f64>,
    #[arg(long, value_enum, default_value = "per-channel")]
    pub masking: MaskingArg,
    #[arg(long, value_enum, default_value = "daly-pursuit")]
    pub eye: EyeArg,
    /// Downscale the longer side to this many pixels first (the seed used 256).
    #[arg(long)]
    pub downscale: Option<u32>,
    /// Exposure shared by both images (default: auto, the job's rule of docs/display.md on
    /// both images — the log-average of their lit pixels mapped to 0.18; for two PNG
    /// inputs, which already are display-encoded, 1).
    #[arg(long)]
    pub exposure: Option<f64>,
    /// Tone curve of the display (default filmic, the job's default; for two PNG inputs
    /// clip, since their curve is already applied).
    #[arg(long, value_enum)]
    pub tone_curve: Option<ToneCurveArg>,
    /// Display white, cd/m² (default 100).
    #[arg(long)]
    pub peak_luminance: Option<f64>,
    /// Inputs already are luminance in cd/m²: bypass the display model.
    #[arg(long)]
    pub absolute: bool,
    /// Non-finite pixels are an error instead of being sanitised.
    #[arg(long)]
    pub strict: bool,
    /// Write the P and JND maps to this EXR.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// Write a false-colour PNG of the differences over the grey image.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Print one JSON object instead of a summary line.
    #[arg(long)]
    pub json: bool,
}

/// A decoded input: linear RGB, row-major.
#[derive(Debug)]
pub struct LinearRgb {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<[f32; 3]>,
}

fn linear_to_srgb(v: f32) -> f32 {
    glimpse_common::display::srgb_oetf(v.clamp(0.0, 1.0))
}

fn is_exr(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("exr"))
}

/// Any RGB (or grey) EXR, through the frame reader's checks: a header whose size is beyond
/// the render limits is refused before anything is allocated.
fn read_exr_rgb(path: &Path) -> anyhow::Result<LinearRgb> {
    let image = glimpse_common::frame_io::read_exr_rgb(path)
        .with_context(|| format!("{}: not a readable RGB OpenEXR file", path.display()))?;
    Ok(LinearRgb {
        width: image.width as usize,
        height: image.height as usize,
        pixels: image.pixels,
    })
}

/// Read an EXR (linear) or PNG (sRGB → linear) image.
pub fn read_linear(path: &Path) -> anyhow::Result<LinearRgb> {
    if is_exr(path) {
        return read_exr_rgb(path);
    }
    let img = image::open(path)
        .with_context(|| format!("{}: cannot decode image", path.display()))?
        .into_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let pixels = img
        .pixels()
        .map(|p| {
            [
                glimpse_common::display::srgb_eotf(p.0[0]),
                glimpse_common::display::srgb_eotf(p.0[1]),
                glimpse_common::display::srgb_eotf(p.0[2]),
            ]
        })
        .collect();
    Ok(LinearRgb {
        width: w,
        height: h,
        pixels,
    })
}

fn read_velocity(path: &Path, w: usize, h: usize) -> anyhow::Result<VelocityMap> {
    if !is_exr(path) {
        bail!(
            "{}: the velocity map must be an OpenEXR file (R, G = vx, vy in deg/s)",
            path.display()
        );
    }
    let v = read_exr_rgb(path)?;
    if v.width != w || v.height != h {
        bail!(
            "{}: velocity map is {}×{}, the images are {w}×{h}",
            path.display(),
            v.width,
            v.height
        );
    }
    Ok(VelocityMap {
        width: w,
        height: h,
        data: v.pixels.iter().map(|p| [p[0], p[1]]).collect(),
    })
}

fn write_map(path: &Path, r: &AqmReport) -> anyhow::Result<()> {
    use exr::prelude::*;
    let channels = AnyChannels::sort(SmallVec::from_vec(vec![
        AnyChannel::new("P", FlatSamples::F32(r.p_map.clone())),
        AnyChannel::new("JND", FlatSamples::F32(r.jnd_map.clone())),
    ]));
    let layer = Layer::new(
        (r.width, r.height),
        LayerAttributes::named("aqm"),
        Encoding::FAST_LOSSLESS,
        channels,
    );
    // Encoded in memory with one thread (the same bytes every run), then written atomically
    // like every frame: never a half-written map, nothing left of an earlier file.
    let mut bytes = Vec::new();
    Image::from_layer(layer)
        .write()
        .non_parallel()
        .to_buffered(std::io::Cursor::new(&mut bytes))
        .with_context(|| format!("{}: cannot encode the EXR map", path.display()))?;
    glimpse_common::frame_io::write_file_atomic(path, &bytes)
        .with_context(|| format!("{}: cannot write the EXR map", path.display()))
}

/// Colour of a probability: none below 0.25, green → yellow (0.75) → red (≥ 0.9375), and
/// its opacity.
fn false_colour(p: f32) -> ([f32; 3], f32) {
    let alpha = ((p - 0.25) / 0.5).clamp(0.0, 1.0) * 0.85;
    let c = if p < 0.75 {
        let t = ((p - 0.5) / 0.25).clamp(0.0, 1.0);
        [t, 1.0, 0.0]
    } else {
        let t = ((p - 0.75) / 0.1875).clamp(0.0, 1.0);
        [1.0, 1.0 - t, 0.0]
    };
    (c, alpha)
}

fn write_png(
    path: &Path,
    a: &LinearRgb,
    r: &AqmReport,
    tone_curve: ToneCurve,
) -> anyhow::Result<()> {
    // Grey image as displayed, at the map's resolution (box-averaged when the metric
    // downscaled).
    let display = DisplayTransform {
        exposure: r.exposure,
        tone_curve,
    };
    let lum: Vec<[f32; 1]> = a
        .pixels
        .iter()
        .map(|p| [aqm::display::luminance(display.encode(*p))])
        .collect();
    let grey = if (a.width, a.height) == (r.width, r.height) {
        lum
    } else {
        aqm::display::box_resample(&lum, a.height, a.width, r.height, r.width)
    };
    let mut out = image::RgbImage::new(r.width as u32, r.height as u32);
    for (i, px) in out.pixels_mut().enumerate() {
        let g = linear_to_srgb(if grey[i][0].is_finite() {
            grey[i][0]
        } else {
            1.0
        });
        let (c, alpha) = false_colour(r.p_map[i]);
        let mix = |k: usize| (((1.0 - alpha) * g + alpha * c[k]) * 255.0).round() as u8;
        *px = image::Rgb([mix(0), mix(1), mix(2)]);
    }
    out.save(path)
        .with_context(|| format!("{}: cannot write the PNG", path.display()))
}

/// Are `a` and `b` the same file (an output path naming an input)?
fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

pub fn run(args: AqmArgs) -> anyhow::Result<()> {
    let inputs = [Some(&args.a), Some(&args.b), args.velocity.as_ref()];
    for output in [&args.map, &args.png].into_iter().flatten() {
        if let Some(input) = inputs.iter().flatten().find(|i| same_file(i, output)) {
            bail!(
                "{}: this output would overwrite the input {}",
                output.display(),
                input.display()
            );
        }
    }
    let a = read_linear(&args.a)?;
    let b = read_linear(&args.b)?;
    if (a.width, a.height) != (b.width, b.height) {
        bail!(
            "{} is {}×{} but {} is {}×{}: the AQM compares two renderings of the same frame",
            args.a.display(),
            a.width,
            a.height,
            args.b.display(),
            b.width,
            b.height
        );
    }
    let velocity = args
        .velocity
        .as_deref()
        .map(|p| read_velocity(p, a.width, a.height))
        .transpose()?;
    // Two PNGs are delivered frames: their exposure and curve are already applied.
    let display_referred = !is_exr(&args.a) && !is_exr(&args.b);
    let mut params = AqmParams {
        ppd: args.ppd,
        masking: args.masking.into(),
        eye_model: args.eye.into(),
        downscale: args.downscale.unwrap_or(0),
        exposure: args.exposure.or(display_referred.then_some(1.0)),
        tone_curve: args
            .tone_curve
            .map(ToneCurve::from)
            .unwrap_or(if display_referred {
                ToneCurve::Clip
            } else {
                ToneCurve::Filmic
            }),
        strict: args.strict,
        ..AqmParams::default()
    };
    if let Some(w) = args.screen_width_m {
        params.screen_width_m = w;
    }
    if let Some(d) = args.viewing_distance_m {
        params.viewing_distance_m = d;
    }
    if let Some(l) = args.peak_luminance {
        params.peak_luminance = l;
    }
    if args.absolute {
        params.display = DisplayModel::Absolute;
        params.black_luminance = 0.0;
    }
    let start = Instant::now();
    let report = aqm::compare(
        &ImageRef::rgb(a.width, a.height, &a.pixels),
        &ImageRef::rgb(b.width, b.height, &b.pixels),
        velocity.as_ref(),
        None,
        &params,
    )?;
    let millis = start.elapsed().as_secs_f64() * 1e3;
    if let Some(path) = &args.map {
        write_map(path, &report)?;
    }
    if let Some(path) = &args.png {
        write_png(path, &a, &report, params.tone_curve)?;
    }
    if args.json {
        let j = serde_json::json!({
            "pct_over_1jnd": report.pct_over_1jnd,
            "mean_p": report.mean_p,
            "mean_jnd": report.mean_jnd,
            "p95_jnd": report.p95_jnd,
            "effective_ppd": report.effective_ppd,
            "width": report.width,
            "height": report.height,
            "input_width": a.width,
            "input_height": a.height,
            "millis": millis,
            "sanitized_pixels": report.sanitized_pixels,
            "sanitized_velocities": report.sanitized_velocities,
            "exposure": report.exposure,
            "tone_curve": params.tone_curve.name(),
            "ffts": report.ffts,
            "params": report.param_string,
        });
        println!("{j}");
    } else {
        println!(
            "d_AQM {:.3} % of pixels > 1 JND, mean P {:.5}, mean JND {:.5}, p95 JND {:.4}, \
             {}×{} at {:.3} ppd, {:.1} ms{}",
            report.pct_over_1jnd,
            report.mean_p,
            report.mean_jnd,
            report.p95_jnd,
            report.width,
            report.height,
            report.effective_ppd,
            millis,
            if report.sanitized_pixels != [0, 0] {
                format!(
                    " ({} + {} non-finite pixels sanitised)",
                    report.sanitized_pixels[0], report.sanitized_pixels[1]
                )
            } else {
                String::new()
            }
        );
        println!("{}", report.param_string);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(a: &Path, b: &Path) -> AqmArgs {
        AqmArgs {
            a: a.to_path_buf(),
            b: b.to_path_buf(),
            velocity: None,
            ppd: Some(32.0),
            screen_width_m: None,
            viewing_distance_m: None,
            masking: MaskingArg::RadialOnly,
            eye: EyeArg::DalyPursuit,
            downscale: None,
            exposure: None,
            tone_curve: None,
            peak_luminance: None,
            absolute: false,
            strict: false,
            map: None,
            png: None,
            json: true,
        }
    }

    fn pattern(x: usize, y: usize, amp: f32) -> f32 {
        0.4 + amp * (((x / 3) + (y / 3)) % 2) as f32
    }

    #[test]
    fn an_output_that_names_an_input_is_refused_and_the_input_kept() {
        let dir = tempfile::tempdir().unwrap();
        let pa = dir.path().join("a.exr");
        let pb = dir.path().join("b.exr");
        for p in [&pa, &pb] {
            exr::prelude::write_rgb_file(p, 8, 8, |_, _| (0.5f32, 0.5f32, 0.5f32)).unwrap();
        }
        let before = std::fs::read(&pb).unwrap();
        let mut a = args(&pa, &pb);
        // Through another spelling of the same path.
        a.map = Some(dir.path().join(".").join("b.exr"));
        let err = format!("{:#}", run(a).unwrap_err());
        assert!(err.contains("would overwrite the input"), "{err}");
        assert_eq!(std::fs::read(&pb).unwrap(), before);
    }

    #[test]
    fn an_exr_whose_header_claims_a_huge_image_is_refused_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.exr");
        exr::prelude::write_rgb_file(&path, 8, 8, |_, _| (0.5f32, 0.5f32, 0.5f32)).unwrap();
        // Make the header's data window 100000 × 100000 (xMax, yMax of the box2i).
        let mut bytes = std::fs::read(&path).unwrap();
        let tag = b"dataWindow\0box2i\0";
        let at = bytes
            .windows(tag.len())
            .position(|w| w == tag)
            .expect("a dataWindow attribute")
            + tag.len()
            + 4;
        for corner in [8, 12] {
            bytes[at + corner..at + corner + 4].copy_from_slice(&99_999i32.to_le_bytes());
        }
        std::fs::write(&path, &bytes).unwrap();
        let err = format!("{:#}", read_linear(&path).unwrap_err());
        assert!(err.contains("outside the limits"), "{err}");
        assert!(err.contains("huge.exr"), "{err}");
    }

    #[test]
    fn exr_and_png_pairs_with_velocity_map_and_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (96usize, 72usize);
        let pa = dir.path().join("a.exr");
        let pb = dir.path().join("b.exr");
        let pv = dir.path().join("v.exr");
        exr::prelude::write_rgb_file(&pa, w, h, |x, y| {
            let v = pattern(x, y, 0.1);
            (v, v, v)
        })
        .unwrap();
        exr::prelude::write_rgb_file(&pb, w, h, |x, y| {
            let v = pattern(x, y, if x > w / 2 { 0.3 } else { 0.1 });
            (v, v, v)
        })
        .unwrap();
        exr::prelude::write_rgb_file(&pv, w, h, |_, _| (1e6f32, 0.0f32, 0.0f32)).unwrap();

        let a = read_linear(&pa).unwrap();
        assert_eq!((a.width, a.height), (w, h));
        assert!((a.pixels[0][1] - 0.4).abs() < 1e-6);

        let mut args1 = args(&pa, &pb);
        args1.map = Some(dir.path().join("map.exr"));
        args1.png = Some(dir.path().join("map.png"));
        run(args1).unwrap();
        // The map holds P and JND; the differences are in the right half.
        let map = exr::prelude::read_all_flat_layers_from_file(dir.path().join("map.exr")).unwrap();
        let layer = &map.layer_data[0];
        let names: Vec<String> = layer
            .channel_data
            .list
            .iter()
            .map(|c| c.name.to_string())
            .collect();
        assert_eq!(names, vec!["JND".to_string(), "P".to_string()]);
        let p: Vec<f32> = layer.channel_data.list[1]
            .sample_data
            .values_as_f32()
            .collect();
        let left: f32 = (0..w * h).filter(|i| i % w < w / 2 - 8).map(|i| p[i]).sum();
        let right: f32 = (0..w * h).filter(|i| i % w > w / 2 + 8).map(|i| p[i]).sum();
        assert!(right > 10.0 * left.max(1e-3), "{left} {right}");
        let png = image::open(dir.path().join("map.png")).unwrap().into_rgb8();
        assert_eq!((png.width() as usize, png.height() as usize), (w, h));
        // Differences are painted (red/yellow dominate green-less grey on the right).
        let px = png.get_pixel((w - 10) as u32, (h / 2) as u32).0;
        assert!(px[0] > px[2], "{px:?}");
        // Written again over a larger file: the same bytes as the first time, nothing left over.
        let first = std::fs::read(dir.path().join("map.exr")).unwrap();
        std::fs::write(dir.path().join("map.exr"), vec![7u8; first.len() * 3]).unwrap();
        let mut again = args(&pa, &pb);
        again.map = Some(dir.path().join("map.exr"));
        run(again).unwrap();
        assert!(std::fs::read(dir.path().join("map.exr")).unwrap() == first);

        // PNG inputs (sRGB) and a velocity map.
        let qa = dir.path().join("a.png");
        let qb = dir.path().join("b.png");
        let enc = |v: f32| (linear_to_srgb(v) * 255.0).round() as u8;
        image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let v = enc(pattern(x as usize, y as usize, 0.1));
            image::Rgb([v, v, v])
        })
        .save(&qa)
        .unwrap();
        image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let v = enc(pattern(x as usize, y as usize, 0.3));
            image::Rgb([v, v, v])
        })
        .save(&qb)
        .unwrap();
        let la = read_linear(&qa).unwrap();
        assert!((la.pixels[0][0] - 0.4).abs() < 3e-3);
        run(args(&qa, &qb)).unwrap();
        let mut with_v = args(&qa, &qb);
        with_v.velocity = Some(pv.clone());
        run(with_v).unwrap();
        let v = read_velocity(&pv, w, h).unwrap();
        assert_eq!(v.data[0], [1e6, 0.0]);
        // Size mismatches and bad files are errors naming the file.
        let e = read_velocity(&pv, w + 1, h).unwrap_err().to_string();
        assert!(e.contains("v.exr"), "{e}");
        let e = read_linear(&dir.path().join("missing.png")).unwrap_err();
        assert!(format!("{e:#}").contains("missing.png"));
    }

    #[test]
    fn false_colour_ramp() {
        assert_eq!(false_colour(0.1).1, 0.0);
        assert_eq!(false_colour(0.75).0, [1.0, 1.0, 0.0]);
        assert_eq!(false_colour(1.0).0, [1.0, 0.0, 0.0]);
    }
}
