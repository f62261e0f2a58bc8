//! Labelled charts for reports and benchmarks: lines, points, stacked bars and dashed threshold
//! lines on linear or log₂ x axes, written as PNG (for the report pages) and SVG (for print).
//!
//! Drawing is done by `plotters`: it brings real axes, tick labels, anti-aliased text and an SVG
//! backend next to the bitmap one, so this module only decides ranges, ticks and layout. It is
//! built without default features, so no system fonts, fontconfig or freetype are involved: the
//! text is set in DejaVu Sans (embedded from `assets/`, with its licence), registered with
//! plotters' `ab_glyph` font table on first use (it sizes the text of SVG files). PNG text is
//! rasterised by `GlyphText`, a thin backend wrapper that places each glyph at its side
//! bearing, which plotters' own `ab_glyph` text does not.
//!
//! Used by [`crate::report`] (Figures 6a, 6b, 8b of the paper) and the trade-off benchmarks
//! (`glimpse bench walkthrough|dynamic`). Non-finite points are skipped and break a line (a NaN
//! `y` is the usual marker), so one series can draw many separate segments.

use std::ops::Range;
use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{Font as _, FontRef, ScaleFont as _};
use anyhow::{Context, anyhow};
use image::RgbImage;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters_backend::{BackendColor, BackendCoord, DrawingErrorKind};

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
    /// Image size, pixels (at least 320 × 200).
    pub width: u32,
    pub height: u32,
    /// Axis ranges; `None` (or an empty or non-finite range): from the data.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Logarithmic x axis (base 2; non-positive x are skipped).
    pub x_log2: bool,
    pub series: Vec<Series>,
    pub hlines: Vec<HLine>,
}

/// The embedded font and the family name it is registered (and named in SVG files) under.
const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";
const TITLE_PX: u32 = 22;
const DESC_PX: u32 = 16;
const TICK_PX: u32 = 15;
const LEGEND_PX: u32 = 15;
const MIN_SIZE: (u32, u32) = (320, 200);
const INK: RGBColor = RGBColor(0, 0, 0);
const GRID: RGBColor = RGBColor(225, 225, 225);
const MARKER_RADIUS: i32 = 4;
const LINE_WIDTH: u32 = 2;

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Registers [`FONT`] with plotters once; false if it could not be parsed (text is then
/// missing, and drawing stops at the first label).
fn font_registered() -> bool {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    *REGISTERED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok())
}

fn rgb([r, g, b]: [u8; 3]) -> RGBColor {
    RGBColor(r, g, b)
}

fn text_style(px: u32) -> TextStyle<'static> {
    TextStyle::from((FAMILY, px).into_font()).color(&INK)
}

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

    /// Writes the chart as PNG to `path` and, through [`Chart::save_svg`], as SVG beside it
    /// (same stem, `.svg`). Each file is written to a temporary name and renamed into place.
    pub fn save_png(&self, path: &Path) -> anyhow::Result<()> {
        let image = self.render();
        let tmp = path.with_extension("png.tmp");
        image
            .save_with_format(&tmp, image::ImageFormat::Png)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        self.save_svg(&path.with_extension("svg"))
    }

    /// Writes the chart as SVG (text as `<text>` in the viewer's sans-serif face).
    pub fn save_svg(&self, path: &Path) -> anyhow::Result<()> {
        let (width, height) = self.size();
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
            self.draw(&root)
                .and_then(|()| root.present())
                .map_err(|e| anyhow!("drawing {}: {e}", path.display()))?;
        }
        let tmp = path.with_extension("svg.tmp");
        std::fs::write(&tmp, svg).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// The chart as an RGB image of [`Chart::width`] × [`Chart::height`] pixels.
    pub fn render(&self) -> RgbImage {
        let (width, height) = self.size();
        let mut buffer = vec![255u8; width as usize * height as usize * 3];
        {
            let root = GlyphText::new(BitMapBackend::with_buffer(&mut buffer, (width, height)))
                .into_drawing_area();
            if let Err(e) = self.draw(&root).and_then(|()| root.present()) {
                tracing::warn!("chart {:?} drawn incompletely: {e}", self.title);
            }
        }
        RgbImage::from_raw(width, height, buffer).expect("the buffer holds width × height pixels")
    }

    fn size(&self) -> (u32, u32) {
        (self.width.max(MIN_SIZE.0), self.height.max(MIN_SIZE.1))
    }

    /// `x` on the drawn axis (its log₂ on a log axis); `None` when it cannot be drawn.
    fn axis_x(&self, x: f64) -> Option<f64> {
        match (x.is_finite(), self.x_log2) {
            (false, _) => None,
            (true, false) => Some(x),
            (true, true) => (x > 0.0).then(|| x.log2()),
        }
    }

    /// A point in plot coordinates (x on the drawn axis); `None` when it cannot be drawn.
    fn point(&self, (x, y): (f64, f64)) -> Option<(f64, f64)> {
        Some((self.axis_x(x)?, y)).filter(|_| y.is_finite())
    }

    /// Axis ranges, x on the drawn axis (log₂ units on a log axis): explicit ones where given
    /// and usable, otherwise from the data (bars start at 0 and reach their stacked sums;
    /// threshold lines are kept in view). Never empty.
    fn axes(&self) -> (Range<f64>, Range<f64>) {
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for s in self
            .series
            .iter()
            .filter(|s| s.kind != SeriesKind::StackedBars)
        {
            for p in s.points.iter().filter_map(|&p| self.point(p)) {
                xs.push(p.0);
                ys.push(p.1);
            }
        }
        let stacks = self.stacks();
        if !stacks.is_empty() {
            ys.push(0.0);
            let half = bar_half_width(&stacks);
            for (x, segments) in &stacks {
                xs.extend([x - half, x + half]);
                ys.push(segments.last().map_or(0.0, |s| s.2));
            }
        }
        ys.extend(self.hlines.iter().map(|h| h.y).filter(|y| y.is_finite()));

        let explicit_x = self
            .x_range
            .and_then(|(lo, hi)| usable(self.axis_x(lo)?..self.axis_x(hi)?));
        let x = explicit_x.unwrap_or_else(|| {
            if xs.is_empty() {
                return 0.0..1.0;
            }
            let (lo, hi) = span(&xs);
            if hi - lo <= f64::EPSILON * lo.abs().max(1.0) {
                // A single x: a unit range (one octave on a log axis) around it.
                lo - 0.5..lo + 0.5
            } else {
                let pad = 0.02 * (hi - lo);
                lo - pad..hi + pad
            }
        });
        let y = self
            .y_range
            .and_then(|(lo, hi)| usable(lo..hi))
            .unwrap_or_else(|| {
                let (lo, hi) = span(&ys);
                let (lo, hi) = (lo.min(0.0), hi.max(0.0));
                if hi - lo <= f64::EPSILON * lo.abs().max(hi.abs()).max(1.0) {
                    return 0.0..1.0;
                }
                let pad = 0.05 * (hi - lo);
                (if lo < 0.0 { lo - pad } else { lo })..hi + pad
            });
        (x, y)
    }

    /// Per distinct x of the bar series (on the drawn axis): (x, [(color, bottom, top)]).
    #[allow(clippy::type_complexity)]
    fn stacks(&self) -> Vec<(f64, Vec<([u8; 3], f64, f64)>)> {
        let mut stacks: Vec<(f64, Vec<([u8; 3], f64, f64)>)> = Vec::new();
        for s in self
            .series
            .iter()
            .filter(|s| s.kind == SeriesKind::StackedBars)
        {
            for (x, y) in s.points.iter().filter_map(|&p| self.point(p)) {
                if y <= 0.0 {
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

    /// The tick positions on the drawn x axis: nice numbers, or whole powers of two on a log
    /// axis when the range spans any.
    fn x_ticks(&self, x: &Range<f64>) -> Vec<f64> {
        if !self.x_log2 {
            return ticks(x.start, x.end);
        }
        let (lo, hi) = (x.start.ceil(), x.end.floor());
        if hi < lo || hi - lo > 4096.0 {
            return ticks(x.start, x.end);
        }
        let every = ((hi - lo) / 10.0).floor() + 1.0;
        (0..)
            .map(|i| lo + i as f64 * every)
            .take_while(|e| *e <= hi)
            .collect()
    }

    /// Labels for the x ticks: powers of two on a log axis, else as [`tick_labels`].
    fn x_tick_labels(&self, ticks: &[f64]) -> Vec<String> {
        if self.x_log2 && ticks.iter().all(|v| *v == v.round() && v.abs() < 1e4) {
            return ticks
                .iter()
                .map(|&v| format!("2{}", superscript(v as i64)))
                .collect();
        }
        if self.x_log2 {
            return ticks.iter().map(|v| format_tick(v.exp2())).collect();
        }
        tick_labels(ticks)
    }

    /// Draws the whole chart onto `root`: the plot on the left, the legend in a column to its
    /// right (so it never covers data).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        font_registered();
        root.fill(&WHITE)?;
        let (width, height) = self.size();
        let (x, y) = self.axes();
        let (x_ticks, y_ticks) = (self.x_ticks(&x), ticks(y.start, y.end));
        let x_labels = self.x_tick_labels(&x_ticks);
        let y_labels = tick_labels(&y_ticks);

        let text_width = |text: &str, px: u32| {
            root.estimate_text_size(text, &text_style(px))
                .map_or(text.chars().count() as u32 * px * 6 / 10, |s| s.0)
        };
        let named: Vec<&Series> = self.series.iter().filter(|s| !s.name.is_empty()).collect();
        let legend_width = named
            .iter()
            .map(|s| text_width(&s.name, LEGEND_PX) + 56)
            .max()
            .map_or(0, |w| w.min(width * 2 / 5));
        let (main, _) = root.split_horizontally(width - legend_width);

        let y_tick_width = y_labels
            .iter()
            .map(|l| text_width(l, TICK_PX))
            .max()
            .unwrap_or(0);
        let y_area = y_tick_width + 12 + if self.y_label.is_empty() { 0 } else { 22 };
        let x_area = TICK_PX + 12 + if self.x_label.is_empty() { 0 } else { 24 };
        let mut builder = ChartBuilder::on(&main);
        builder
            .margin_top(if self.title.is_empty() { 16 } else { 8 })
            .margin_right(if legend_width > 0 { 8 } else { 24 })
            .margin_left(6)
            .margin_bottom(6)
            .x_label_area_size(x_area)
            .y_label_area_size(y_area);
        if !self.title.is_empty() {
            builder.caption(&self.title, text_style(TITLE_PX));
        }
        let label = |ticks: &[f64], labels: &[String], v: f64| {
            ticks
                .iter()
                .position(|t| *t == v)
                .map_or_else(|| format_tick(v), |i| labels[i].clone())
        };
        let x_label = |v: &f64| label(&x_ticks, &x_labels, *v);
        let y_label = |v: &f64| label(&y_ticks, &y_labels, *v);
        let mut chart = builder.build_cartesian_2d(
            Axis::new(&x, x_ticks.clone()),
            Axis::new(&y, y_ticks.clone()),
        )?;
        chart
            .configure_mesh()
            .bold_line_style(GRID)
            .light_line_style(TRANSPARENT)
            .axis_style(INK)
            .label_style(text_style(TICK_PX))
            .axis_desc_style(text_style(DESC_PX))
            .x_desc(self.x_label.as_str())
            .y_desc(self.y_label.as_str())
            .x_label_formatter(&x_label)
            .y_label_formatter(&y_label)
            .draw()?;

        // Bars, then lines and markers, then thresholds over them.
        let stacks = self.stacks();
        let half = bar_half_width(&stacks);
        chart.draw_series(stacks.iter().flat_map(|(x, segments)| {
            segments.iter().map(move |&(color, bottom, top)| {
                Rectangle::new([(x - half, bottom), (x + half, top)], rgb(color).filled())
            })
        }))?;
        // All lines before any markers, so no line hides a point.
        for s in self
            .series
            .iter()
            .filter(|s| matches!(s.kind, SeriesKind::Line | SeriesKind::LinePoints))
        {
            let style = rgb(s.color).stroke_width(LINE_WIDTH);
            chart.draw_series(self.runs(s).into_iter().map(|r| PathElement::new(r, style)))?;
        }
        for s in self
            .series
            .iter()
            .filter(|s| matches!(s.kind, SeriesKind::Points | SeriesKind::LinePoints))
        {
            let style = rgb(s.color).filled();
            chart.draw_series(
                s.points
                    .iter()
                    .filter_map(|&p| self.point(p))
                    .map(|p| Circle::new(p, MARKER_RADIUS, style)),
            )?;
        }
        let (plot_x, plot_y) = chart.plotting_area().get_pixel_range();
        for h in self
            .hlines
            .iter()
            .filter(|h| h.y >= y.start && h.y <= y.end)
        {
            let color = rgb(h.color);
            chart.draw_series(std::iter::once(DashedPathElement::new(
                [(x.start, h.y), (x.end, h.y)],
                8,
                6,
                color.stroke_width(LINE_WIDTH),
            )))?;
            if h.label.is_empty() {
                continue;
            }
            // Right-aligned above the line, or below it when there is no room above.
            let (_, py) = chart.backend_coord(&(x.end, h.y));
            let label_h = TICK_PX as i32 + 2;
            let above = py - plot_y.start > label_h + 8;
            let (label_y, v_pos, top) = if above {
                (py - 5, VPos::Bottom, py - 5 - label_h)
            } else {
                (py + 5, VPos::Top, py + 4)
            };
            let label_x = plot_x.end - 6;
            let label_w = text_width(&h.label, TICK_PX) as i32;
            root.draw(&Rectangle::new(
                [(label_x - label_w - 3, top), (label_x + 3, top + label_h)],
                WHITE.mix(0.75).filled(),
            ))?;
            root.draw(&Text::new(
                h.label.clone(),
                (label_x, label_y),
                text_style(TICK_PX)
                    .color(&color)
                    .pos(Pos::new(HPos::Right, v_pos)),
            ))?;
        }
        root.draw(&Rectangle::new(
            [(plot_x.start, plot_y.start), (plot_x.end, plot_y.end)],
            INK.stroke_width(1),
        ))?;

        let left = (width - legend_width) as i32 + 4;
        draw_legend(root, &named, left, plot_y.start, height)?;
        Ok(())
    }

    /// The drawable stretches of a series' polyline, split at every point that cannot be drawn.
    fn runs(&self, s: &Series) -> Vec<Vec<(f64, f64)>> {
        let mut runs = vec![Vec::new()];
        for &p in &s.points {
            match self.point(p) {
                Some(p) => runs.last_mut().expect("never empty").push(p),
                None => runs.push(Vec::new()),
            }
        }
        runs.retain(|r| r.len() >= 2);
        runs
    }
}

/// A backend that sets text itself, glyph by glyph at its side bearing: plotters' `ab_glyph`
/// text (0.3.7) places every glyph's ink at the pen, so "j" and "1" sit visibly apart. Everything
/// else goes to the wrapped backend.
struct GlyphText<B> {
    inner: B,
    font: Option<FontRef<'static>>,
}

impl<B> GlyphText<B> {
    fn new(inner: B) -> Self {
        static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
        let font = FONT_REF
            .get_or_init(|| FontRef::try_from_slice(FONT).ok())
            .clone();
        GlyphText { inner, font }
    }
}

/// Width and height in pixels of `text` at `px`, as [`GlyphText`] sets it.
fn text_extent(font: &FontRef<'static>, px: f64, text: &str) -> (f32, f32) {
    let font = font.as_scaled(px as f32);
    let mut prev = None;
    let width = text.chars().fold(0.0, |w, c| {
        let id = font.glyph_id(c);
        let kern = prev.map_or(0.0, |p| font.kern(p, id));
        prev = Some(id);
        w + kern + font.h_advance(id)
    });
    (width, font.ascent() - font.descent())
}

type BackendResult<B> = Result<(), DrawingErrorKind<<B as DrawingBackend>::ErrorType>>;

impl<B: DrawingBackend> DrawingBackend for GlyphText<B> {
    type ErrorType = B::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> BackendResult<B> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> BackendResult<B> {
        self.inner.present()
    }
    fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> BackendResult<B> {
        self.inner.draw_pixel(point, color)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> BackendResult<B> {
        self.inner.draw_line(from, to, style)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> BackendResult<B> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> BackendResult<B> {
        self.inner.draw_path(path, style)
    }
    fn draw_circle<S: plotters_backend::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> BackendResult<B> {
        self.inner.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> BackendResult<B> {
        self.inner.fill_polygon(vert, style)
    }
    fn blit_bitmap(&mut self, pos: BackendCoord, size: (u32, u32), src: &[u8]) -> BackendResult<B> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn draw_text<S: plotters_backend::BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> BackendResult<B> {
        let Some(font) = &self.font else {
            return self.inner.draw_text(text, style, pos);
        };
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let (width, height) = text_extent(font, style.size(), text);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0.0,
            HPos::Center => -width / 2.0,
            HPos::Right => -width,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0.0,
            VPos::Center => -height / 2.0,
            VPos::Bottom => -height,
        };
        let scaled = font.as_scaled(style.size() as f32);
        let (transform, (w, h)) = (style.transform(), self.get_size());
        let mut coverage = Vec::new();
        let (mut pen, mut prev) = (dx, None);
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            pen += prev.map_or(0.0, |p| scaled.kern(p, id));
            prev = Some(id);
            let glyph = id.with_scale_and_position(
                scaled.scale(),
                ab_glyph::point(pen, dy + scaled.ascent()),
            );
            pen += scaled.h_advance(id);
            if let Some(outline) = scaled.outline_glyph(glyph) {
                let min = outline.px_bounds().min;
                outline.draw(|x, y, c| {
                    coverage.push((min.x as i32 + x as i32, min.y as i32 + y as i32, c));
                });
            }
        }
        for (x, y, c) in coverage.into_iter().filter(|p| p.2 > 0.0) {
            let (x, y) = transform.transform(x, y);
            let (x, y) = (pos.0 + x, pos.1 + y);
            if x >= 0 && y >= 0 && x < w as i32 && y < h as i32 {
                let alpha = color.alpha * f64::from(c.min(1.0));
                self.inner
                    .draw_pixel((x, y), BackendColor { alpha, ..color })?;
            }
        }
        Ok(())
    }

    fn estimate_text_size<S: plotters_backend::BackendTextStyle>(
        &self,
        text: &str,
        style: &S,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        let Some(font) = &self.font else {
            return self.inner.estimate_text_size(text, style);
        };
        let (width, height) = text_extent(font, style.size(), text);
        Ok((width.ceil() as u32, height.ceil() as u32))
    }
}

/// A linear axis with our own ticks (plotters' key-point wrapper loses the float formatter).
struct Axis {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl Axis {
    fn new(range: &Range<f64>, ticks: Vec<f64>) -> Self {
        Axis {
            inner: range.clone().into(),
            ticks,
        }
    }
}

impl Ranged for Axis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.inner.range()
    }
}

/// Half a bar's width in axis units: 40 % of the smallest gap between bars.
#[allow(clippy::type_complexity)]
fn bar_half_width(stacks: &[(f64, Vec<([u8; 3], f64, f64)>)]) -> f64 {
    let gap = stacks
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .filter(|g| *g > 0.0)
        .fold(f64::INFINITY, f64::min);
    if gap.is_finite() { gap * 0.4 } else { 0.4 }
}

/// A range that can be drawn: finite, and not empty.
fn usable(r: Range<f64>) -> Option<Range<f64>> {
    (r.start.is_finite() && r.end.is_finite() && r.end > r.start).then_some(r)
}

/// (min, max) of finite values; (0, 0) when there are none.
fn span(values: &[f64]) -> (f64, f64) {
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if lo.is_finite() && hi.is_finite() {
        (lo, hi)
    } else {
        (0.0, 0.0)
    }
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
    let first = (lo / step - 1e-9).ceil();
    let last = (hi / step + 1e-9).floor();
    if !step.is_normal() || !(0.0..=16.0).contains(&(last - first)) {
        return vec![lo, hi];
    }
    (0..=(last - first) as i64)
        .map(|i| (first + i as f64) * step)
        .collect()
}

/// Labels for a row of ticks, all with the decimals their step needs; beyond a million in
/// millions ("2.5M") or billions ("G").
fn tick_labels(ticks: &[f64]) -> Vec<String> {
    let step = ticks
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    let max = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    let (scale, suffix) = if max >= 1e9 {
        (1e9, "G")
    } else if max >= 1e6 {
        (1e6, "M")
    } else {
        (1.0, "")
    };
    let step = step / scale;
    if !(1e-3..1e15).contains(&max) || !step.is_normal() {
        return ticks.iter().map(|&t| format_tick(t)).collect();
    }
    let decimals = (-step.log10() - 1e-9).ceil().clamp(0.0, 6.0) as usize;
    ticks
        .iter()
        .map(|&t| match t / scale {
            0.0 => "0".to_string(),
            v => format!("{v:.decimals$}{suffix}"),
        })
        .collect()
}

/// One value, compactly: 0.25, 200, 12.5, 2.5e6.
fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        // Up to three significant digits: 2.5e6, 1e-4.
        let s = format!("{v:.2e}");
        let (mantissa, exponent) = s.split_once('e').unwrap_or((&s, "0"));
        let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
        format!("{mantissa}e{exponent}")
    } else if (v - v.round()).abs() < 1e-9 * a.max(1.0) {
        format!("{}", v.round() as i64)
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').to_string()
    }
}

fn superscript(n: i64) -> String {
    n.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '0' => '⁰',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            d => char::from_u32(0x2070 + d.to_digit(10).unwrap_or(0)).unwrap_or(d),
        })
        .collect()
}

/// The legend: a sample of each named series as it is drawn, then its name, one row each in a
/// column from `left`, starting level with the plot's top edge `top`.
fn draw_legend<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    named: &[&Series],
    left: i32,
    top: i32,
    height: u32,
) -> DrawResult<DB> {
    for (i, s) in named.iter().enumerate() {
        let mid = top + 10 + i as i32 * 22;
        if mid + 10 > height as i32 {
            break;
        }
        let color = rgb(s.color);
        if s.kind == SeriesKind::StackedBars {
            root.draw(&Rectangle::new(
                [(left + 4, mid - 6), (left + 24, mid + 6)],
                color.filled(),
            ))?;
        }
        if matches!(s.kind, SeriesKind::Line | SeriesKind::LinePoints) {
            root.draw(&PathElement::new(
                [(left, mid), (left + 28, mid)],
                color.stroke_width(LINE_WIDTH),
            ))?;
        }
        if matches!(s.kind, SeriesKind::Points | SeriesKind::LinePoints) {
            root.draw(&Circle::new(
                (left + 14, mid),
                MARKER_RADIUS,
                color.filled(),
            ))?;
        }
        root.draw(&Text::new(
            s.name.clone(),
            (left + 36, mid),
            text_style(LEGEND_PX).pos(Pos::new(HPos::Left, VPos::Center)),
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const BLACK: [u8; 3] = [0, 0, 0];

    fn count(image: &RgbImage, color: [u8; 3]) -> usize {
        image.pixels().filter(|p| p.0 == color).count()
    }

    #[test]
    fn the_embedded_font_registers() {
        assert!(font_registered());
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
        assert_eq!(format_tick(2.5e6), "2.5e6");
        assert_eq!(format_tick(1e-4), "1e-4");
        assert_eq!(superscript(-12), "⁻¹²");
        let labels = |t: &[f64]| tick_labels(t).join(" ");
        assert_eq!(labels(&[0.0, 0.5, 1.0, 1.5]), "0 0.5 1.0 1.5");
        assert_eq!(labels(&[1.0, 1.05, 1.1]), "1.00 1.05 1.10");
        assert_eq!(labels(&[0.0, 5e5, 1e6, 1.5e6]), "0 0.5M 1.0M 1.5M");
        assert_eq!(labels(&[0.0, 20.0, 40.0]), "0 20 40");
        assert_eq!(superscript(4567890), "⁴⁵⁶⁷⁸⁹⁰");
    }

    #[test]
    fn log2_ticks_are_whole_powers_of_two() {
        let chart = Chart {
            x_log2: true,
            x_range: Some((1000.0, 5e6)),
            ..Chart::new("", "", "")
        };
        let (x, _) = chart.axes();
        let t = chart.x_ticks(&x);
        assert_eq!(t.first(), Some(&10.0));
        assert_eq!(t.last(), Some(&22.0));
        assert_eq!(chart.x_tick_labels(&[14.0, 16.0]), ["2¹⁴", "2¹⁶"]);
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
        assert_eq!(y.start, 0.0);
        assert!(y.end >= 40.0, "axis reaches the stacked sum: {y:?}");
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

    /// Every kind, on both axes, with data no range can be taken from or only a point of.
    #[test]
    fn degenerate_data_renders_at_the_declared_size() {
        let kinds = [
            SeriesKind::Line,
            SeriesKind::Points,
            SeriesKind::LinePoints,
            SeriesKind::StackedBars,
        ];
        let data: [Vec<(f64, f64)>; 6] = [
            vec![],
            vec![(3.0, 7.0)],
            vec![(2.0, 4.0), (2.0, 4.0), (2.0, 4.0)],
            vec![(1.0, 5.0), (2.0, 5.0), (4.0, 5.0)],
            vec![
                (f64::NAN, 1.0),
                (1.0, f64::INFINITY),
                (f64::NEG_INFINITY, 0.0),
            ],
            vec![(-1.0, -2.0), (0.0, 0.0), (1e300, -1e300)],
        ];
        for kind in kinds {
            for (i, points) in data.iter().enumerate() {
                for x_log2 in [false, true] {
                    let mut chart = Chart::new("degenerate", "x", "y");
                    chart.width = 500;
                    chart.height = 300;
                    chart.x_log2 = x_log2;
                    chart
                        .series
                        .push(Series::new("s", PALETTE[0], kind).with_points(points.clone()));
                    chart.hlines.push(HLine {
                        y: f64::NAN,
                        label: "nan".into(),
                        color: PALETTE[3],
                    });
                    let image = chart.render();
                    assert_eq!(image.dimensions(), (500, 300), "{kind:?} {i} {x_log2}");
                    let (x, y) = chart.axes();
                    assert!(
                        x.end > x.start && y.end > y.start,
                        "{kind:?} {i}: {x:?} {y:?}"
                    );
                }
            }
        }
        // Unusable explicit ranges fall back to the data; a tiny size is raised to the minimum.
        let mut chart = Chart::new("bad ranges", "x", "y");
        chart.x_range = Some((5.0, 5.0));
        chart.y_range = Some((f64::NAN, 1.0));
        chart.width = 10;
        chart.height = 10;
        chart.series.push(
            Series::new("s", PALETTE[0], SeriesKind::LinePoints)
                .with_points(vec![(1.0, 1.0), (2.0, 3.0)]),
        );
        let (x, y) = chart.axes();
        assert!(x.start < 1.0 && x.end > 2.0 && y.start == 0.0 && y.end > 3.0);
        assert_eq!(chart.render().dimensions(), MIN_SIZE);
    }

    #[test]
    fn save_png_writes_a_decodable_file_and_an_svg_beside_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("chart.png");
        let mut chart = Chart::new("t", "x", "y");
        chart.width = 320;
        chart.height = 200;
        chart
            .series
            .push(Series::new("s", PALETTE[0], SeriesKind::Line).with_points(vec![(0.0, 1.0)]));
        chart.save_png(&path).unwrap();
        let decoded = image::open(&path).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (320, 200));
        let svg = std::fs::read_to_string(dir.path().join("chart.svg")).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("width=\"320\""),
            "{svg:.200}"
        );
        assert!(svg.contains(">\nt\n</text>"), "title in the SVG");
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 2, "no temporary files left");
    }
}
