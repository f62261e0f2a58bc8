//! The dynamic mode's plots, drawn from its `report.json` `plan` section
//! (the typed [`DynamicReport`] the plan writes) with [`crate::plot`]:
//!
//! * `fig8b-daqm-vs-photons.png` — the paper's Figure 8b: d_AQM of the even/odd noise test at
//!   each segment's central frame K against N_frame (log₂ axis), one line per segment, and the
//!   threshold d_thr as a horizontal line;
//! * `photons-per-frame.png` — photons traced per frame, one bar colour per segment (its
//!   N_frame holds for all its frames).
//!
//! A chart without data (no noise test finished yet, no frames) is not written.

use std::path::{Path, PathBuf};

use glimpse_coordinator::plan::{DynamicReport, DynamicSegmentReport};
use serde_json::Value;

use crate::plot::{Chart, HLine, PALETTE, Series, SeriesKind};

/// File name of the Figure 8b plot.
pub const FIG8B_PNG: &str = "fig8b-daqm-vs-photons.png";
/// File name of the photons-per-frame plot.
pub const PHOTONS_PNG: &str = "photons-per-frame.png";

const WIDTH: u32 = 960;
const HEIGHT: u32 = 540;

fn color(i: usize) -> [u8; 3] {
    PALETTE[i % PALETTE.len()]
}

/// The dynamic section of a `report.json` `plan` value; `None` when it is not one.
pub fn parse(plan: &Value) -> Option<DynamicReport> {
    DynamicReport::from_value(plan).ok()
}

/// A legend entry (the legend fits about 20 characters).
fn label(seg: &DynamicSegmentReport, i: usize) -> String {
    let n = if seg.segment > 0 { seg.segment } else { i + 1 };
    format!("seg {n}, K = {}", seg.k)
}

/// Figure 8b, or `None` when no segment has a noise-test result.
pub fn fig8b_chart(plan: &DynamicReport) -> Option<Chart> {
    let mut chart = Chart::new(
        "Figure 8b: noise-test d_AQM at K vs N_frame",
        "N_frame, photons per frame (log2)",
        "d_AQM, % pixels > 1 JND",
    );
    chart.width = WIDTH;
    chart.height = HEIGHT;
    chart.x_log2 = true;
    for (i, seg) in plan.segments.iter().enumerate() {
        let points: Vec<(f64, f64)> = seg
            .d_aqm_curve
            .iter()
            .map(|p| (p.n_frame as f64, p.d_aqm_pct))
            .filter(|(n, d)| *n > 0.0 && d.is_finite())
            .collect();
        if points.is_empty() {
            continue;
        }
        chart.series.push(Series {
            name: label(seg, i),
            color: color(i),
            kind: SeriesKind::LinePoints,
            points,
        });
    }
    if chart.series.is_empty() {
        return None;
    }
    if let Some(d_thr) = Some(plan.d_thr_pct).filter(|d| d.is_finite() && *d > 0.0) {
        chart.hlines.push(HLine {
            y: d_thr,
            label: format!("d_thr {d_thr} %"),
            color: [120, 120, 120],
        });
    }
    let y_max = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .chain(chart.hlines.iter().map(|h| h.y))
        .fold(0.0f64, f64::max);
    chart.y_range = Some((0.0, (y_max * 1.1).max(1.0)));
    let xs = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0));
    let (x_min, x_max) = xs.fold((f64::INFINITY, 0.0f64), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    chart.x_range = Some((x_min / 1.5, x_max * 1.5));
    Some(chart)
}

/// Photons per frame as bars coloured by segment, or `None` without frames.
pub fn photons_chart(plan: &DynamicReport) -> Option<Chart> {
    let per_frame: Vec<f64> = plan.photons.per_frame.iter().map(|&n| n as f64).collect();
    if per_frame.is_empty() {
        return None;
    }
    let mut chart = Chart::new(
        format!("Photons per frame ({} in total)", plan.photons.total),
        "frame",
        "photons",
    );
    chart.width = WIDTH;
    chart.height = HEIGHT;
    let mut covered = vec![false; per_frame.len()];
    for (i, seg) in plan.segments.iter().enumerate() {
        let points: Vec<(f64, f64)> = (seg.start as usize..=seg.end as usize)
            .filter(|&f| f < per_frame.len())
            .map(|f| {
                covered[f] = true;
                (f as f64, per_frame[f])
            })
            .collect();
        chart.series.push(Series {
            name: label(seg, i),
            color: color(i),
            kind: SeriesKind::StackedBars,
            points,
        });
    }
    // Frames no segment claims yet (the job is still in its initial pass).
    let rest: Vec<(f64, f64)> = (0..per_frame.len())
        .filter(|&f| !covered[f])
        .map(|f| (f as f64, per_frame[f]))
        .collect();
    if !rest.is_empty() {
        chart.series.push(Series {
            name: "not segmented yet".into(),
            color: [150, 150, 150],
            kind: SeriesKind::StackedBars,
            points: rest,
        });
    }
    let y_max = per_frame.iter().copied().fold(0.0f64, f64::max);
    chart.x_range = Some((-0.5, per_frame.len() as f64 - 0.5));
    chart.y_range = Some((0.0, (y_max * 1.1).max(1.0)));
    Some(chart)
}

/// Writes the dynamic mode's plots of a `report.json` `plan` value into `out`; returns the
/// paths written.
pub fn write_plots(plan: &Value, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let plan = parse(plan).unwrap_or_default();
    let plan = &plan;
    let mut written = Vec::new();
    for (name, chart) in [
        (FIG8B_PNG, fig8b_chart(plan)),
        (PHOTONS_PNG, photons_chart(plan)),
    ] {
        if let Some(chart) = chart {
            let path = out.join(name);
            chart.save_png(&path)?;
            written.push(path);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn photons_chart(plan: &Value) -> Option<Chart> {
        super::photons_chart(&parse(plan)?)
    }

    fn plan() -> Value {
        json!({
            "d_thr_pct": 3.0,
            "segments": [
                { "segment": 1, "start": 0, "end": 4, "k": 2, "n_frame": 40000, "d_aqm_curve": [
                    { "n_frame": 10000, "d_aqm_pct": 12.0 },
                    { "n_frame": 20000, "d_aqm_pct": 6.5 },
                    { "n_frame": 40000, "d_aqm_pct": 2.4 } ] },
                { "segment": 2, "start": 5, "end": 9, "k": 7, "n_frame": 10000, "d_aqm_curve": [
                    { "n_frame": 10000, "d_aqm_pct": 1.1 } ] },
            ],
            "photons": { "total": 250000, "per_frame": [
                40000, 40000, 40000, 40000, 40000, 10000, 10000, 10000, 10000, 10000 ] },
        })
    }

    fn count_color(img: &image::RgbImage, c: [u8; 3]) -> usize {
        img.pixels().filter(|p| p.0 == c).count()
    }

    #[test]
    fn writes_both_pngs_at_their_size_and_not_blank() {
        let dir = tempfile::tempdir().unwrap();
        let paths = write_plots(&plan(), dir.path()).unwrap();
        assert_eq!(
            paths,
            vec![dir.path().join(FIG8B_PNG), dir.path().join(PHOTONS_PNG)]
        );
        for p in &paths {
            let img = image::open(p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT), "{}", p.display());
            let first = img.get_pixel(0, 0).0;
            let other = img.pixels().filter(|q| q.0 != first).count();
            assert!(other > 2000, "{} nearly blank: {other} pixels", p.display());
            // Both segments' colours are drawn.
            for c in [PALETTE[0], PALETTE[1]] {
                assert!(
                    count_color(&img, c) > 20,
                    "{}: colour {c:?} missing",
                    p.display()
                );
            }
        }
    }

    #[test]
    fn more_photons_give_taller_bars() {
        let before = photons_chart(&plan()).unwrap().render();
        let mut p = plan();
        for f in 5..10 {
            p["photons"]["per_frame"][f] = json!(40000);
        }
        // Segment 2's bars are 4× taller on the same axis.
        let after = photons_chart(&p).unwrap().render();
        let (b, a) = (
            count_color(&before, PALETTE[1]),
            count_color(&after, PALETTE[1]),
        );
        assert!(a > 2 * b, "segment 2 bars: {b} → {a} pixels");
    }

    #[test]
    fn nothing_to_plot_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        assert!(write_plots(&Value::Null, dir.path()).unwrap().is_empty());
        let empty = json!({ "segments": [], "photons": { "total": 0, "per_frame": [] } });
        assert!(write_plots(&empty, dir.path()).unwrap().is_empty());
        // Frames but no noise test yet: only the photons chart.
        let partial = json!({ "segments": [], "photons": { "total": 20, "per_frame": [10, 10] } });
        let paths = write_plots(&partial, dir.path()).unwrap();
        assert_eq!(paths, vec![dir.path().join(PHOTONS_PNG)]);
    }
}
