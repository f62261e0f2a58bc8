//! `glimpse bench aqm`: the AQM's time per pair against the bare FFT bound of the same
//! transforms, per image size and masking mode.

use glimpse_common::aqm_params::Masking;
use glimpse_worker::aqm;

use crate::aqm::MaskingArg;

#[derive(Debug, clap::Args)]
pub struct BenchAqmArgs {
    /// Print one JSON object per size and mode (one per line).
    #[arg(long)]
    pub json: bool,
    /// Timed pairs per measurement at 256² (1080p uses a fifth of it, at least 3).
    #[arg(long, default_value_t = 20)]
    pub reps: usize,
    /// Only the 256² pair (a quick look; the same as `--size 256`).
    #[arg(long)]
    pub small_only: bool,
    /// Only these sizes: `256` (256×256), `1080` (1920×1080) or `WxH`; repeatable.
    #[arg(long = "size", value_parser = parse_bench_size)]
    pub sizes: Vec<(usize, usize)>,
    /// Only these masking modes; repeatable (default: all three).
    #[arg(long = "masking", value_enum)]
    pub maskings: Vec<MaskingArg>,
}

/// `256`, `1080` or `WxH` (as `--size` everywhere else: `crate::render::parse_size`).
fn parse_bench_size(s: &str) -> Result<(usize, usize), String> {
    match s {
        "256" => Ok((256, 256)),
        "1080" => Ok((1920, 1080)),
        _ => crate::render::parse_size(s)
            .map(|(w, h)| (w as usize, h as usize))
            .map_err(|e| format!("`{s}`: expected 256, 1080 or WxH (e.g. 640x360): {e}")),
    }
}

pub fn run(args: BenchAqmArgs) -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    if !args.json {
        println!("AQM benchmark: {threads} threads, f32 FFTs (realfft/rustfft), velocity map on");
        println!(
            "{:>11} {:>12} {:>10} {:>6} {:>14} {:>7} {:>9}  target",
            "size", "masking", "ms/pair", "ffts", "fft bound ms", "ratio", "peak MB"
        );
    }
    let sizes: Vec<(usize, usize)> = if !args.sizes.is_empty() {
        args.sizes.clone()
    } else if args.small_only {
        vec![(256, 256)]
    } else {
        vec![(256, 256), (1920, 1080)]
    };
    let modes: Vec<Masking> = if args.maskings.is_empty() {
        vec![Masking::PerChannel, Masking::RadialOnly, Masking::None]
    } else {
        args.maskings.iter().map(|&m| m.into()).collect()
    };
    aqm::bench::run(&sizes, &modes, args.reps, |r| {
        if args.json {
            println!("{}", serde_json::to_string(r).unwrap_or_default());
        } else {
            println!(
                "{:>11} {:>12} {:>10.2} {:>6} {:>14.2} {:>7.2} {:>9.0}  {}",
                format!("{}×{}", r.width, r.height),
                r.masking,
                r.millis,
                r.ffts,
                r.fft_bound_millis,
                r.ratio,
                r.peak_rss_mb,
                r.target()
            );
        }
    })?;
    Ok(())
}
