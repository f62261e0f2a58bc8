//! The walkthrough job's plots (paper Figure 6, docs/render-spec.md B9), drawn with [`crate::plot`] from
//! the plan section of `report.json` (the typed [`WalkthroughReport`] the plan writes):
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
use glimpse_coordinator::plan::{RayTracedPct, WalkthroughReport};
use serde_json::Value;

use crate::plot::{Chart, HLine, PALETTE, Series, SeriesKind};

pub const FIG6A: &str = "fig6a-aqm-per-segment.png";
pub const FIG6B: &str = "fig6b-ray-traced-by-reason.png";

const WIDTH: u32 = 960;
const HEIGHT: u32 = 480;

/// A reason a pixel is ray traced, as Figure 6b stacks them.
#[derive(Clone, Copy)]
enum Reason {
    SlowMotion,
    Specular,
    Holes,
    Keyframe,
}

impl Reason {
    fn of(self, pct: &RayTracedPct) -> f64 {
        match self {
            Reason::SlowMotion => pct.slow_motion,
            Reason::Specular => pct.specular,
            Reason::Holes => pct.holes,
            Reason::Keyframe => pct.keyframe,
        }
    }
}

/// The reasons of Figure 6b, bottom to top: (reason, label, colour).
const REASONS: [(Reason, &str, [u8; 3]); 4] = [
    (Reason::SlowMotion, "slow motion", [230, 159, 0]),
    (Reason::Specular, "specular", [0, 114, 178]),
    (Reason::Holes, "holes (IBR occlusions)", [213, 94, 0]),
    (Reason::Keyframe, "keyframe", [120, 120, 120]),
];

/// The walkthrough section of a `report.json` `plan` value; `None` when it is not one (a
/// different mode's section, or no section).
pub fn parse(plan: &Value) -> Option<WalkthroughReport> {
    WalkthroughReport::from_value(plan).ok()
}

fn last_frame(plan: &WalkthroughReport) -> f64 {
    let n = match plan.config.frames {
        0 => plan.frames.len(),
        n => n as usize,
    };
    (n as f64 - 1.0).max(1.0)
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
pub fn fig6a(plan: &WalkthroughReport) -> Chart {
    let threshold = Some(plan.config.split_threshold_pct).filter(|t| *t > 0.0);
    let mut chart = frame_chart(
        "Figure 6a: AQM global measure per segment",
        "d_AQM, % of pixels over 1 JND",
    );
    let mut by_depth: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut top: f64 = threshold.unwrap_or(0.0);
    for s in &plan.segments {
        let Some(d) = s.d_global.filter(|d| d.is_finite()) else {
            continue;
        };
        let (k0, k1) = (s.k0 as f64, s.k1 as f64);
        let depth = s.depth as usize;
        if by_depth.len() <= depth {
            by_depth.resize(depth + 1, Vec::new());
        }
        // One bar over the segment's frames, marked at its ends and its middle frame (where
        // the AQM ran); NaN ends it.
        let mid = s.mid as f64;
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
pub fn fig6b(plan: &WalkthroughReport) -> Chart {
    let mut chart = frame_chart(
        "Figure 6b: pixels ray traced per frame, by reason",
        "ray traced, % of pixels",
    );
    for (reason, label, color) in REASONS {
        let points: Vec<(f64, f64)> = plan
            .frames
            .iter()
            .map(|f| (f.frame as f64, reason.of(&f.ray_traced_pct)))
            .collect();
        chart.series.push(Series {
            name: label.into(),
            color,
            kind: SeriesKind::StackedBars,
            points,
        });
    }
    if !plan.frames.is_empty() {
        let mean = plan.table1.total;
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

/// Write Figures 6a and 6b of a `report.json` `plan` value into `out`; returns the paths
/// written.
pub fn write_plots(plan: &Value, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let plan = parse(plan).unwrap_or_default();
    let plan = &plan;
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

/// How frame `frame` was produced, for `report.json`'s per-frame `produced`, from the
/// walkthrough section ([`parse`]): `keyframe`, `warped (+N % ray traced)`, `static copy`, or
/// `from cache` for a keyframe the cache already held (`cached`). `None` without a walkthrough
/// section or when it lacks the frame.
pub fn produced(plan: Option<&WalkthroughReport>, frame: u32, cached: bool) -> Option<String> {
    let plan = plan.filter(|p| p.mode == "walkthrough")?;
    let f = plan.frames.get(frame as usize)?;
    Some(match f.role.as_str() {
        "" => return None,
        "keyframe" if cached => "from cache".into(),
        "in-between" => format!("warped (+{:.1} % ray traced)", f.ray_traced_pct.total),
        role => role.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn produced(plan: &Value, frame: u32, cached: bool) -> Option<String> {
        super::produced(parse(plan).as_ref(), frame, cached)
    }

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
