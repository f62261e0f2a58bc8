//! Labelled PNG charts for reports and benchmarks: lines, points, stacked bars and threshold
//! lines on linear or log₂ axes, drawn straight into an `image::RgbImage` with the public-domain
//! 8×8 bitmap font of `font8x8`, so plots need no system fonts and no plotting stack.
//!
//! Used by [`crate::report`] (Figures 6a, 6b, 8b of the paper) and the trade-off benchmarks
//! (`glimpse bench walkthrough|dynamic`). Non-finite points are skipped; a NaN `y` breaks a line,
//! so one series can draw many separate segments.

use std::path::Path;

use anyhow::Context;
use image::{Rgb, RgbImage};

/// Distinguishable series colours (Tableau 10).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeriesKind {
    /// A polyline through the points in order; a NaN `y` starts a new line.
    Line,
    /// A marker per point.
    Points,
    /// A polyline with a marker per point.
    LinePoints,
    /// Bars at each `x`; all `StackedBars` series stack on each other at equal `x`, in series
    /// order.
    StackedBars,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub kind: SeriesKind,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, color: [u8; 3], kind: SeriesKind) -> Self {
        Series {
            name: name.into(),
            color,
            kind,
            points: Vec::new(),
        }
    }

    pub fn with_points(mut self, points: Vec<(f64, f64)>) -> Self {
        self.points = points;
        self
    }
}

/// A horizontal reference line (a threshold), dashed and labelled.
#[derive(Clone, Debug, PartialEq)]
pub struct HLine {
    pub y: f64,
    pub label: String,
    pub color: [u8; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Image size, pixels.
    pub width: u32,
    pub height: u32,
    /// Axis ranges; `None`: from the data.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Logarithmic x axis (base 2; non-positive x are skipped).
    pub x_log2: bool,
    pub series: Vec<Series>,
    pub hlines: Vec<HLine>,
}

const GLYPH: i64 = 8;
const MARGIN_LEFT: i64 = 80;
const MARGIN_RIGHT: i64 = 20;
const MARGIN_TOP: i64 = 40;
const MARGIN_BOTTOM: i64 = 50;
const LEGEND_WIDTH: i64 = 190;
const WHITE: [u8; 3] = [255, 255, 255];
const BLACK: [u8; 3] = [0, 0, 0];
const GRID: [u8; 3] = [225, 225, 225];

impl Chart {
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Chart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            width: 960,
            height: 540,
            x_range: None,
            y_range: None,
            x_log2: false,
            series: Vec::new(),
            hlines: Vec::new(),
        }
    }

    pub fn save_png(&self, path: &Path) -> anyhow::Result<()> {
        let image = self.render();
        let tmp = path.with_extension("png.tmp");
        image
            .save_with_format(&tmp, image::ImageFormat::Png)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    pub fn render(&self) -> RgbImage {
        let width = self.width.max(320);
        let height = self.height.max(200);
        let mut canvas = Canvas {
            image: RgbImage::from_pixel(width, height, Rgb(WHITE)),
        };
        let legend = self.series.iter().any(|s| !s.name.is_empty());
        let plot = Rect {
            x0: MARGIN_LEFT,
            y0: MARGIN_TOP,
            x1: width as i64 - MARGIN_RIGHT - if legend { LEGEND_WIDTH } else { 0 },
            y1: height as i64 - MARGIN_BOTTOM,
        };
        let (x_axis, y_axis) = self.axes();
        let map = Mapping {
            plot,
            x: x_axis,
            y: y_axis,
            x_log2: self.x_log2,
        };

        // Grid and tick labels.
        for tick in map.x_ticks() {
            let px = map.px(tick);
            canvas.vline(px, plot.y0, plot.y1, GRID);
            let label = format_tick(tick);
            canvas.text(px - text_width(&label) / 2, plot.y1 + 6, &label, BLACK, 1);
        }
        for tick in ticks(y_axis.0, y_axis.1) {
            let py = map.py(tick);
            canvas.hline(plot.x0, plot.x1, py, GRID);
            let label = format_tick(tick);
            canvas.text(
                plot.x0 - 6 - text_width(&label),
                py - GLYPH / 2,
                &label,
                BLACK,
                1,
            );
        }

        self.draw_bars(&mut canvas, &map);
        for series in &self.series {
            let draw_line = matches!(series.kind, SeriesKind::Line | SeriesKind::LinePoints);
            let draw_marks = matches!(series.kind, SeriesKind::Points | SeriesKind::LinePoints);
            let mut last: Option<(i64, i64)> = None;
            for &(x, y) in &series.points {
                let Some(p) = map.point(x, y) else {
                    last = None;
                    continue;
                };
                if draw_line && let Some(q) = last {
                    canvas.line(q, p, series.color);
                }
                if draw_marks {
                    canvas.fill(p.0 - 3, p.1 - 3, p.0 + 3, p.1 + 3, series.color);
                }
                last = Some(p);
            }
        }
        for h in &self.hlines {
            if !h.y.is_finite() {
                continue;
            }
            let py = map.py(h.y);
            if py < plot.y0 || py > plot.y1 {
                continue;
            }
            let mut x = plot.x0;
            while x < plot.x1 {
                canvas.hline(x, (x + 8).min(plot.x1), py, h.color);
                canvas.hline(x, (x + 8).min(plot.x1), py + 1, h.color);
                x += 14;
            }
            canvas.text(
                plot.x1 - text_width(&h.label) - 4,
                py - GLYPH - 4,
                &h.label,
                h.color,
                1,
            );
        }

        // Frame, title, axis labels, legend.
        canvas.rect_outline(plot, BLACK);
        canvas.text(
            (width as i64 - text_width(&self.title) * 2) / 2,
            10,
            &self.title,
            BLACK,
            2,
        );
        canvas.text(
            plot.x0 + (plot.x1 - plot.x0 - text_width(&self.x_label)) / 2,
            plot.y1 + 26,
            &self.x_label,
            BLACK,
            1,
        );
        canvas.text_vertical(
            12,
            plot.y0 + (plot.y1 - plot.y0 + text_width(&self.y_label)) / 2,
            &self.y_label,
            BLACK,
        );
        if legend {
            let mut y = plot.y0 + 4;
            for s in self.series.iter().filter(|s| !s.name.is_empty()) {
                let x = plot.x1 + 14;
                canvas.fill(x, y, x + 12, y + 8, s.color);
                canvas.text(x + 18, y, &s.name, BLACK, 1);
                y += 16;
            }
        }
        canvas.image
    }

    /// Axis ranges from the data (bars start at 0 and reach their stacked sums).
    fn axes(&self) -> ((f64, f64), (f64, f64)) {
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for s in &self.series {
            for &(x, y) in &s.points {
                if x.is_finite() && (!self.x_log2 || x > 0.0) {
                    xs.push(x);
                }
                if y.is_finite() && s.kind != SeriesKind::StackedBars {
                    ys.push(y);
                }
            }
        }
        let stacks = self.stacks();
        if !stacks.is_empty() {
            ys.push(0.0);
            let half = bar_half_width(&stacks.iter().map(|s| s.0).collect::<Vec<_>>());
            for (x, segments) in &stacks {
                xs.push(x - half);
                xs.push(x + half);
                ys.push(segments.last().map_or(0.0, |s| s.2));
            }
        }
        ys.extend(self.hlines.iter().map(|h| h.y).filter(|y| y.is_finite()));
        let x = self.x_range.unwrap_or_else(|| span(&xs, false));
        let y = self.y_range.unwrap_or_else(|| span(&ys, true));
        let x = if self.x_log2 {
            (x.0.max(f64::MIN_POSITIVE), x.1.max(x.0 * 2.0))
        } else {
            widen(x)
        };
        (x, widen(y))
    }

    /// Per distinct x of the bar series: (x, [(color, bottom, top)]).
    #[allow(clippy::type_complexity)]
    fn stacks(&self) -> Vec<(f64, Vec<([u8; 3], f64, f64)>)> {
        let mut stacks: Vec<(f64, Vec<([u8; 3], f64, f64)>)> = Vec::new();
        for s in self
            .series
            .iter()
            .filter(|s| s.kind == SeriesKind::StackedBars)
        {
            for &(x, y) in &s.points {
                if !x.is_finite() || !y.is_finite() || y <= 0.0 {
                    continue;
                }
                let stack = match stacks.iter().position(|(sx, _)| *sx == x) {
                    Some(i) => &mut stacks[i].1,
                    None => {
                        stacks.push((x, Vec::new()));
                        &mut stacks.last_mut().expect("just pushed").1
                    }
                };
                let bottom = stack.last().map_or(0.0, |seg| seg.2);
                stack.push((s.color, bottom, bottom + y));
            }
        }
        stacks.sort_by(|a, b| a.0.total_cmp(&b.0));
        stacks
    }

    fn draw_bars(&self, canvas: &mut Canvas, map: &Mapping) {
        let stacks = self.stacks();
        let xs: Vec<f64> = stacks.iter().map(|s| s.0).collect();
        let half = bar_half_width(&xs);
        for (x, segments) in &stacks {
            let left = map.px(x - half);
            let right = map.px(x + half).max(left + 1);
            for &(color, bottom, top) in segments {
                let (y_top, y_bottom) = (map.py(top), map.py(bottom));
                canvas.fill(
                    left.max(map.plot.x0),
                    y_top.max(map.plot.y0),
                    right.min(map.plot.x1) - 1,
                    y_bottom.min(map.plot.y1),
                    color,
                );
            }
        }
    }
}

/// Half a bar's width in data units: 40 % of the smallest gap between bars.
fn bar_half_width(xs: &[f64]) -> f64 {
    let gap = xs
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|g| *g > 0.0)
        .fold(f64::INFINITY, f64::min);
    if gap.is_finite() { gap * 0.4 } else { 0.4 }
}

fn span(values: &[f64], include_zero: bool) -> (f64, f64) {
    let mut lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let mut hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if include_zero {
        lo = lo.min(0.0);
        hi = hi.max(0.0);
    }
    (lo, hi)
}

/// A degenerate range becomes a unit one; others get 5 % headroom at the top.
fn widen((lo, hi): (f64, f64)) -> (f64, f64) {
    if !(hi - lo).is_finite() || hi - lo <= f64::EPSILON * lo.abs().max(1.0) {
        return (lo - 0.5, lo + 0.5);
    }
    (lo, hi + 0.05 * (hi - lo))
}

/// "Nice" ticks (1, 2, 5 × 10ᵏ) covering `[lo, hi]`, at most about 8.
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let range = hi - lo;
    if !range.is_finite() || range <= 0.0 {
        return vec![lo];
    }
    let raw = range / 6.0;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .find(|s| range / s <= 8.0)
        .unwrap_or(10.0 * magnitude);
    // The ε keeps an end that is a multiple of the step despite rounding (0.3 / 0.05).
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        format!("{v:.0e}")
    } else if (v - v.round()).abs() < 1e-9 * a.max(1.0) {
        format!("{}", v.round() as i64)
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').to_string()
    }
}

fn text_width(text: &str) -> i64 {
    text.chars().count() as i64 * GLYPH
}

#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

struct Mapping {
    plot: Rect,
    x: (f64, f64),
    y: (f64, f64),
    x_log2: bool,
}

impl Mapping {
    fn px(&self, x: f64) -> i64 {
        let (lo, hi, v) = if self.x_log2 {
            (
                self.x.0.log2(),
                self.x.1.log2(),
                x.max(f64::MIN_POSITIVE).log2(),
            )
        } else {
            (self.x.0, self.x.1, x)
        };
        let t = (v - lo) / (hi - lo);
        self.plot.x0 + (t * (self.plot.x1 - self.plot.x0) as f64).round() as i64
    }

    fn py(&self, y: f64) -> i64 {
        let t = (y - self.y.0) / (self.y.1 - self.y.0);
        self.plot.y1 - (t * (self.plot.y1 - self.plot.y0) as f64).round() as i64
    }

    /// A data point in pixels, clamped just outside the plot; `None` when not drawable.
    fn point(&self, x: f64, y: f64) -> Option<(i64, i64)> {
        if !x.is_finite() || !y.is_finite() || (self.x_log2 && x <= 0.0) {
            return None;
        }
        let clamp = |v: i64, lo: i64, hi: i64| v.clamp(lo - 2, hi + 2);
        Some((
            clamp(self.px(x), self.plot.x0, self.plot.x1),
            clamp(self.py(y), self.plot.y0, self.plot.y1),
        ))
    }

    fn x_ticks(&self) -> Vec<f64> {
        if !self.x_log2 {
            return ticks(self.x.0, self.x.1);
        }
        let (lo, hi) = (
            self.x.0.log2().ceil() as i32,
            self.x.1.log2().floor() as i32,
        );
        let every = ((hi - lo) / 10 + 1).max(1) as usize;
        (lo..=hi.max(lo))
            .step_by(every)
            .map(|e| 2f64.powi(e))
            .collect()
    }
}

struct Canvas {
    image: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.image.width() && (y as u32) < self.image.height() {
            self.image.put_pixel(x as u32, y as u32, Rgb(color));
        }
    }

    fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: [u8; 3]) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.put(x, y, color);
            }
        }
    }

    fn hline(&mut self, x0: i64, x1: i64, y: i64, color: [u8; 3]) {
        self.fill(x0, y, x1, y, color);
    }

    fn vline(&mut self, x: i64, y0: i64, y1: i64, color: [u8; 3]) {
        self.fill(x, y0, x, y1, color);
    }

    fn rect_outline(&mut self, r: Rect, color: [u8; 3]) {
        self.hline(r.x0, r.x1, r.y0, color);
        self.hline(r.x0, r.x1, r.y1, color);
        self.vline(r.x0, r.y0, r.y1, color);
        self.vline(r.x1, r.y0, r.y1, color);
    }

    /// A 2-pixel-wide line (Bresenham).
    fn line(&mut self, (mut x0, mut y0): (i64, i64), (x1, y1): (i64, i64), color: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        loop {
            self.fill(x0, y0, x0 + 1, y0 + 1, color);
            if x0 == x1 && y0 == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x0 += sx;
            }
            if e2 <= dx {
                err += dx;
                y0 += sy;
            }
        }
    }

    fn glyph(c: char) -> [u8; 8] {
        let code = c as usize;
        if code < 128 {
            font8x8::legacy::BASIC_LEGACY[code]
        } else {
            font8x8::legacy::BASIC_LEGACY['?' as usize]
        }
    }

    /// Text with its top-left corner at (x, y), each font pixel `scale`² pixels.
    fn text(&mut self, x: i64, y: i64, text: &str, color: [u8; 3], scale: i64) {
        for (i, c) in text.chars().enumerate() {
            let rows = Self::glyph(c);
            for (row, bits) in rows.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        let px = x + (i as i64 * GLYPH + col) * scale;
                        let py = y + row as i64 * scale;
                        self.fill(px, py, px + scale - 1, py + scale - 1, color);
                    }
                }
            }
        }
    }

    /// Text reading bottom to top with its baseline start at (x, y).
    fn text_vertical(&mut self, x: i64, y: i64, text: &str, color: [u8; 3]) {
        for (i, c) in text.chars().enumerate() {
            let rows = Self::glyph(c);
            for (row, bits) in rows.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.put(x + row as i64, y - i as i64 * GLYPH - col, color);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(image: &RgbImage, color: [u8; 3]) -> usize {
        image.pixels().filter(|p| p.0 == color).count()
    }

    #[test]
    fn nice_ticks_cover_the_range() {
        let close = |a: Vec<f64>, b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
        };
        assert!(close(ticks(0.0, 10.0), &[0.0, 2.0, 4.0, 6.0, 8.0, 10.0]));
        assert!(close(
            ticks(0.0, 0.3),
            &[0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3]
        ));
        assert_eq!(ticks(3.0, 3.0), vec![3.0]);
        assert_eq!(format_tick(0.25), "0.25");
        assert_eq!(format_tick(200.0), "200");
    }

    #[test]
    fn a_line_and_a_threshold_are_drawn_in_their_colours() {
        let mut chart = Chart::new("AQM per segment", "frame", "d_AQM %");
        chart.series.push(
            Series::new("depth 0", PALETTE[0], SeriesKind::Line).with_points(vec![
                (0.0, 5.0),
                (24.0, 5.0),
                (24.0, f64::NAN),
                (25.0, 30.0),
            ]),
        );
        chart.hlines.push(HLine {
            y: 10.0,
            label: "threshold".into(),
            color: PALETTE[3],
        });
        let image = chart.render();
        assert_eq!((image.width(), image.height()), (960, 540));
        assert!(count(&image, PALETTE[0]) > 500, "line and legend");
        assert!(count(&image, PALETTE[3]) > 300, "dashed threshold");
        assert!(count(&image, BLACK) > 1000, "axes and text");
    }

    #[test]
    fn stacked_bars_stack_and_start_at_zero() {
        let mut chart = Chart::new("ray traced", "frame", "%");
        chart.width = 400;
        chart.height = 300;
        chart.series.push(
            Series::new("holes", PALETTE[1], SeriesKind::StackedBars)
                .with_points(vec![(0.0, 10.0), (1.0, 10.0)]),
        );
        chart.series.push(
            Series::new("specular", PALETTE[2], SeriesKind::StackedBars)
                .with_points(vec![(0.0, 30.0), (1.0, 0.0)]),
        );
        let (_, y) = chart.axes();
        assert_eq!(y.0, 0.0);
        assert!(y.1 >= 40.0, "axis reaches the stacked sum: {y:?}");
        let image = chart.render();
        // The second series' bar is three times the first's at x = 0 (legend swatches equal).
        let holes = count(&image, PALETTE[1]);
        let specular = count(&image, PALETTE[2]);
        assert!(
            specular > holes,
            "specular {specular} px vs holes {holes} px"
        );
    }

    #[test]
    fn empty_and_degenerate_charts_render() {
        let mut chart = Chart::new("", "", "");
        assert!(count(&chart.render(), BLACK) > 0);
        chart.x_log2 = true;
        chart.series.push(
            Series::new("", PALETTE[0], SeriesKind::LinePoints).with_points(vec![
                (0.0, 1.0),
                (1.0, f64::INFINITY),
                (8.0, 2.0),
            ]),
        );
        let image = chart.render();
        assert!(count(&image, PALETTE[0]) > 0);
    }

    #[test]
    fn save_png_writes_a_decodable_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("chart.png");
        let mut chart = Chart::new("t", "x", "y");
        chart.width = 320;
        chart.height = 200;
        chart.save_png(&path).unwrap();
        let decoded = image::open(&path).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (320, 200));
    }
}
