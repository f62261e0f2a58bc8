//! The walkthrough job's plots (paper Figure 6, render-spec B9), drawn with [`crate::plot`] from
//! the plan section of `report.json` ([`glimpse_coordinator::plan::walkthrough::report::plan_report`]):
//!
//! * `fig6a-aqm-per-segment.png` — the AQM global measure of every evaluated segment as a
//!   horizontal bar over its frames (k0 … k1), coloured by split depth, with the split
//!   threshold as a line: a split parent lies above it, its children below (or split again);
//! * `fig6b-ray-traced-by-reason.png` — per frame, the % of pixels ray traced, stacked by
//!   reason (slow motion, specular, holes, keyframe).
//!
//! [`produced`] names how a frame was made for `report.json`'s per-frame `produced`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::Value;

use crate::plot::{Chart, HLine, PALETTE, Series, SeriesKind};

pub const FIG6A: &str = "fig6a-aqm-per-segment.png";
pub const FIG6B: &str = "fig6b-ray-traced-by-reason.png";

const WIDTH: u32 = 960;
const HEIGHT: u32 = 480;

/// The reasons of Figure 6b, bottom to top: (key in `ray_traced_pct`, label, colour).
const REASONS: [(&str, &str, [u8; 3]); 4] = [
    ("slow_motion", "slow motion", [230, 159, 0]),
    ("specular", "specular", [0, 114, 178]),
    ("holes", "holes (IBR occlusions)", [213, 94, 0]),
    ("keyframe", "keyframe", [120, 120, 120]),
];

fn last_frame(plan: &Value) -> f64 {
    plan["config"]["frames"]
        .as_f64()
        .or_else(|| plan["frames"].as_array().map(|f| f.len() as f64))
        .map_or(1.0, |n| (n - 1.0).max(1.0))
}

/// A chart over the job's frames.
fn frame_chart(title: &str, y_label: &str) -> Chart {
    Chart {
        width: WIDTH,
        height: HEIGHT,
        ..Chart::new(title, "frame", y_label)
    }
}

/// Figure 6a.
pub fn fig6a(plan: &Value) -> Chart {
    let threshold = plan["config"]["split_threshold_pct"].as_f64();
    let mut chart = frame_chart(
        "Figure 6a: AQM global measure per segment",
        "d_AQM, % of pixels over 1 JND",
    );
    let mut by_depth: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut top: f64 = threshold.unwrap_or(0.0);
    for s in plan["segments"].as_array().into_iter().flatten() {
        let (Some(k0), Some(k1), Some(d)) = (
            s["k0"].as_f64(),
            s["k1"].as_f64(),
            s["d_global"].as_f64().filter(|d| d.is_finite()),
        ) else {
            continue;
        };
        let depth = s["depth"].as_u64().unwrap_or(0) as usize;
        if by_depth.len() <= depth {
            by_depth.resize(depth + 1, Vec::new());
        }
        // One bar over the segment's frames, marked at its ends and its middle frame (where
        // the AQM ran); NaN ends it.
        let mid = s["mid"].as_f64().unwrap_or((k0 + k1) / 2.0);
        by_depth[depth].extend([(k0, d), (mid, d), (k1, d), (k1, f64::NAN)]);
        top = top.max(d);
    }
    for (depth, points) in by_depth.into_iter().enumerate() {
        if points.is_empty() {
            continue;
        }
        chart.series.push(Series {
            name: if depth == 0 {
                "initial segments".into()
            } else {
                format!("split depth {depth}")
            },
            color: PALETTE[depth % PALETTE.len()],
            kind: SeriesKind::LinePoints,
            points,
        });
    }
    if let Some(t) = threshold {
        chart.hlines.push(HLine {
            y: t,
            label: format!("split threshold {t} %"),
            color: [200, 30, 30],
        });
    }
    chart.x_range = Some((0.0, last_frame(plan)));
    chart.y_range = Some((0.0, (top * 1.1).max(1.0)));
    chart
}

/// Figure 6b.
pub fn fig6b(plan: &Value) -> Chart {
    let mut chart = frame_chart(
        "Figure 6b: pixels ray traced per frame, by reason",
        "ray traced, % of pixels",
    );
    let frames: Vec<&Value> = plan["frames"].as_array().into_iter().flatten().collect();
    for (key, label, color) in REASONS {
        let points: Vec<(f64, f64)> = frames
            .iter()
            .filter_map(|f| {
                Some((
                    f["frame"].as_f64()?,
                    f["ray_traced_pct"][key].as_f64().unwrap_or(0.0),
                ))
            })
            .collect();
        chart.series.push(Series {
            name: label.into(),
            color,
            kind: SeriesKind::StackedBars,
            points,
        });
    }
    if let Some(mean) = plan["table1"]["total"].as_f64() {
        chart.hlines.push(HLine {
            y: mean,
            label: format!("mean {mean:.1} %"),
            color: [40, 40, 40],
        });
    }
    chart.x_range = Some((-0.5, last_frame(plan) + 0.5));
    chart.y_range = Some((0.0, 100.0));
    chart
}

/// Write Figures 6a and 6b into `out`; returns the paths written.
pub fn write_plots(plan: &Value, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    for (name, chart) in [(FIG6A, fig6a(plan)), (FIG6B, fig6b(plan))] {
        let path = out.join(name);
        chart
            .save_png(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// How frame `frame` was produced, for `report.json`'s per-frame `produced`, from a plan
/// section written by `plan_report`: `keyframe`, `warped (+N % ray traced)`, `static copy`,
/// or `from cache` for a keyframe the cache already held (`cached`). `None` when `plan` is not
/// a walkthrough section or lacks the frame.
pub fn produced(plan: &Value, frame: u32, cached: bool) -> Option<String> {
    if plan["mode"] != "walkthrough" {
        return None;
    }
    let f = plan["frames"].as_array()?.get(frame as usize)?;
    Some(match f["role"].as_str()? {
        "keyframe" if cached => "from cache".into(),
        "in-between" => {
            let pct = f["ray_traced_pct"]["total"].as_f64().unwrap_or(0.0);
            format!("warped (+{pct:.1} % ray traced)")
        }
        role => role.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A plan section as `plan_report` writes it: 9 frames, 0–8 split at 4 (d 25 → 6, 8).
    fn plan() -> Value {
        let pct = |slow: f64, spec: f64, holes: f64, key: f64| {
            json!({ "slow_motion": slow, "specular": spec, "holes": holes, "keyframe": key,
                    "total": slow + spec + holes + key })
        };
        let frames: Vec<Value> = (0..9)
            .map(|f| {
                let p = if f % 4 == 0 {
                    pct(0.0, 0.0, 0.0, 100.0)
                } else {
                    pct(3.0, 30.0, 2.0, 0.0)
                };
                let role = if f % 4 == 0 { "keyframe" } else { "in-between" };
                json!({ "frame": f, "role": role, "ray_traced_pct": p })
            })
            .collect();
        json!({
            "mode": "walkthrough",
            "config": { "frames": 9, "split_threshold_pct": 10.0 },
            "frames": frames,
            "segments": [
                { "k0": 0, "k1": 4, "mid": 2, "depth": 1, "d_global": 6.0 },
                { "k0": 0, "k1": 8, "mid": 4, "depth": 0, "d_global": 25.0 },
                { "k0": 4, "k1": 8, "mid": 6, "depth": 1, "d_global": 8.0 },
            ],
            "table1": { "total": 52.0 },
        })
    }

    #[test]
    fn produced_names_the_role() {
        let r = plan();
        assert_eq!(produced(&r, 0, false).as_deref(), Some("keyframe"));
        assert_eq!(produced(&r, 0, true).as_deref(), Some("from cache"));
        assert_eq!(
            produced(&r, 1, false).as_deref(),
            Some("warped (+35.0 % ray traced)")
        );
        assert_eq!(produced(&r, 9, false), None);
        let copy = json!({ "mode": "walkthrough", "frames": [{ "role": "static copy" }] });
        assert_eq!(produced(&copy, 0, true).as_deref(), Some("static copy"));
        assert_eq!(produced(&json!({"mode": "dynamic"}), 0, false), None);
        assert_eq!(produced(&Value::Null, 0, false), None);
    }

    fn count_colour(img: &image::RgbImage, c: [u8; 3]) -> usize {
        img.pixels().filter(|p| p.0 == c).count()
    }

    #[test]
    fn both_figures_are_written_and_show_their_data() {
        let dir = tempfile::tempdir().unwrap();
        let paths = write_plots(&plan(), dir.path()).unwrap();
        assert_eq!(paths, vec![dir.path().join(FIG6A), dir.path().join(FIG6B)]);
        for p in &paths {
            let img = image::open(p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT), "{}", p.display());
            let first = *img.get_pixel(0, 0);
            let differing = img.pixels().filter(|&&px| px != first).count();
            assert!(
                differing > (WIDTH * HEIGHT / 100) as usize,
                "{} is nearly blank",
                p.display()
            );
        }
        let a = image::open(&paths[0]).unwrap().to_rgb8();
        // Both depths drawn in their colours, and the threshold line.
        assert!(count_colour(&a, PALETTE[0]) > 20);
        assert!(count_colour(&a, PALETTE[1]) > 20);
        assert!(count_colour(&a, [200, 30, 30]) > 50);
        let b = image::open(&paths[1]).unwrap().to_rgb8();
        // Keyframe bars are tall (100 %), specular bars large: both colours cover many pixels.
        for (_, label, colour) in REASONS {
            assert!(count_colour(&b, colour) > 30, "{label} bars missing");
        }
    }

    #[test]
    fn an_empty_plan_still_draws_axes() {
        let dir = tempfile::tempdir().unwrap();
        let paths = write_plots(&json!({}), dir.path()).unwrap();
        for p in paths {
            let img = image::open(&p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        }
    }
}
