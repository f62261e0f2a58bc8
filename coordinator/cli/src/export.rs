//! `glimpse export JOB`: a succeeded job's frames as the viewer sees them, fetched from the
//! coordinator (`ExportFrames`: each frame's PNG through the job's one display transform), as
//! an animated PNG (`DIR/preview.png`, the default), an MP4 made by `ffmpeg`
//! (`DIR/preview.mp4`, beside the PNG sequence it is made from) or the PNG sequence alone
//! (`DIR/frames/NNNN.png`). It needs no access to the coordinator's cache.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use glimpse_proto::pb;

use super::client::{ConnectArgs, PREVIEW_APNG, export_mp4, rpc_error, runtime};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// One animated PNG, `DIR/preview.png`, looping at the job's fps.
    Apng,
    /// `DIR/preview.mp4` (H.264, needs `ffmpeg` on the PATH) and the PNGs it is made from.
    Mp4,
    /// `DIR/frames/NNNN.png`.
    PngSequence,
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Job id.
    pub job: String,
    /// Directory to write to (created if missing).
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = ExportFormat::Apng)]
    pub format: ExportFormat,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// The job's frames as PNG bytes, in frame order, and its fps.
async fn fetch(args: &ExportArgs) -> anyhow::Result<(Vec<Vec<u8>>, f64)> {
    let mut client = args.connect.client()?;
    let mut stream = client
        .export_frames(pb::ExportFramesRequest {
            job_id: args.job.clone(),
        })
        .await
        .map_err(|s| rpc_error("export refused", s))?
        .into_inner();
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let mut current = Vec::new();
    let (mut total, mut fps) = (None, 0.0);
    while let Some(chunk) = stream
        .message()
        .await
        .map_err(|s| rpc_error("export failed", s))?
    {
        let pb::ExportChunk {
            frame,
            data,
            frame_end,
            frames: count,
            fps: rate,
        } = chunk;
        if frame as usize != frames.len() {
            bail!(
                "the coordinator sent frame {frame} where frame {} was due",
                frames.len()
            );
        }
        total = Some(count);
        fps = rate;
        current.extend_from_slice(&data);
        if frame_end {
            frames.push(std::mem::take(&mut current));
        }
    }
    if total.is_some_and(|t| t as usize != frames.len()) || !current.is_empty() {
        bail!(
            "the export stream ended after {} of {} frames",
            frames.len(),
            total.unwrap_or(0)
        );
    }
    if frames.is_empty() {
        bail!("job {} has no frames to export", args.job);
    }
    Ok((frames, fps))
}

fn write_sequence(out: &Path, frames: &[Vec<u8>]) -> anyhow::Result<()> {
    let dir = out.join("frames");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for (i, png) in frames.iter().enumerate() {
        let path = dir.join(format!("{i:04}.png"));
        glimpse_common::frame_io::write_file_atomic(&path, png)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

fn write_apng(path: &Path, frames: &[Vec<u8>], fps: f64) -> anyhow::Result<()> {
    let decode = |i: usize| -> anyhow::Result<image::RgbImage> {
        Ok(
            image::load_from_memory_with_format(&frames[i], image::ImageFormat::Png)
                .with_context(|| format!("frame {i} from the coordinator is not a PNG"))?
                .into_rgb8(),
        )
    };
    let first = decode(0)?;
    let mut preview = glimpse_common::frame_io::AnimatedPreview::create(
        path,
        first.width(),
        first.height(),
        frames.len() as u32,
        fps,
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    preview
        .push_srgb8(first.dimensions(), first.as_raw())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for i in 1..frames.len() {
        let image = decode(i)?;
        preview
            .push_srgb8(image.dimensions(), image.as_raw())
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    preview.finish().map_err(|e| anyhow::anyhow!("{e}"))
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let (frames, fps) = runtime()?.block_on(fetch(&args))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let written = match args.format {
        ExportFormat::Apng => {
            let path = args.out.join(PREVIEW_APNG);
            write_apng(&path, &frames, fps)?;
            path
        }
        ExportFormat::PngSequence => {
            write_sequence(&args.out, &frames)?;
            args.out.join("frames")
        }
        ExportFormat::Mp4 => {
            write_sequence(&args.out, &frames)?;
            match export_mp4(&args.out, fps) {
                Some(path) => path,
                None => bail!(
                    "no MP4: `ffmpeg` is not on the PATH or failed (see the log); the PNG \
                     sequence is in {}",
                    args.out.join("frames").display()
                ),
            }
        }
    };
    println!(
        "{} frames of job {} at {fps} fps: {}",
        frames.len(),
        args.job,
        written.display()
    );
    Ok(())
}
