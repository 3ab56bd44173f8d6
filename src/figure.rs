//! Figures as PNG: a small description of panels and series ([`Figure`]) rendered with
//! plotters, for the experiments' figures and `evompc plot`.
//!
//! Invariant: text is drawn with the DejaVu Sans font compiled into the binary, so a
//! figure renders the same on a machine without any system font, and the same input
//! gives the same PNG bytes.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::combinators::{LogCoord, WithKeyPoints};
use plotters::coord::Shift;
use plotters::prelude::*;

/// A figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[error("figure {path}: {message}")]
pub struct FigureError {
    /// The PNG being written.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

/// How a series is stroked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stroke {
    /// A solid line.
    Solid,
    /// A dashed line (predictions, references, bounds).
    Dashed,
    /// A line with a circle at every point (few points: table curves).
    Marked,
    /// Circles alone, no line: events (misses, faults) that are not a trace.
    Points,
    /// A filled bar from zero to each point (a histogram's counts); several bar series
    /// in one panel stand side by side.
    Bars,
}

/// One curve.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Points; a non-finite one is a gap that breaks the line.
    pub points: Vec<(f64, f64)>,
    /// How the curve is drawn: solid, dashed or marked.
    pub stroke: Stroke,
    /// Palette entry, if not the series' place in the panel (a bound drawn as two lines).
    pub colour: Option<usize>,
}

impl Series {
    /// A solid series.
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
            stroke: Stroke::Solid,
            colour: None,
        }
    }
    /// The same series in palette entry `i`.
    pub fn coloured(mut self, i: usize) -> Self {
        self.colour = Some(i);
        self
    }
    /// The same series with another stroke.
    pub fn stroked(mut self, stroke: Stroke) -> Self {
        self.stroke = stroke;
        self
    }
}

/// One set of axes.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption above the axes.
    pub title: String,
    /// x-axis label, with its unit.
    pub x_label: String,
    /// y-axis label, with its unit.
    pub y_label: String,
    /// The curves, drawn in order (the legend lists them so).
    pub series: Vec<Series>,
    /// A logarithmic x axis (cycles, rollouts).
    pub log_x: bool,
    /// A logarithmic y axis (errors spanning decades).
    pub log_y: bool,
}

impl Panel {
    /// A panel with linear axes.
    pub fn new(title: impl Into<String>, x_label: &str, y_label: &str) -> Self {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log_x: false,
            log_y: false,
        }
    }
    /// Adds a curve.
    pub fn with(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
}

/// Panels in a grid under one title.
#[derive(Debug, Clone)]
pub struct Figure {
    /// Title of the whole figure.
    pub title: String,
    /// Panels, row by row.
    pub panels: Vec<Panel>,
    /// Panels per row.
    pub columns: usize,
}

impl Figure {
    /// Panels stacked in one column.
    pub fn stacked(title: impl Into<String>, panels: Vec<Panel>) -> Self {
        Figure {
            title: title.into(),
            panels,
            columns: 1,
        }
    }

    /// Renders to a PNG at `path`.
    pub fn save(&self, path: &Path) -> Result<(), FigureError> {
        register_font();
        let err = |e: &dyn std::fmt::Display| FigureError {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let cols = self.columns.max(1);
        let rows = self.panels.len().div_ceil(cols).max(1);
        // One column gets a wide page, so that long titles and 15 s of oscillation fit.
        let w = if cols == 1 {
            900
        } else {
            560 * cols as u32 + 40
        };
        let h = 300 * rows as u32 + 50;
        {
            let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
            root.fill(&WHITE).map_err(|e| err(&e))?;
            let root = root
                .titled(&self.title, (FONT, 20).into_font())
                .map_err(|e| err(&e))?;
            let areas = root.split_evenly((rows, cols));
            for (area, panel) in areas.iter().zip(&self.panels) {
                draw_panel(area, panel).map_err(|e| err(&e))?;
            }
            root.present().map_err(|e| err(&e))?;
        }
        Ok(())
    }
}

const FONT: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is a valid TrueType file compiled in; failure would leave plotters
        // without text, which draw_panel reports as an error on first use.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

/// Colour-blind-safe palette (Okabe–Ito, and a purple for an eighth series), in legend order.
const PALETTE: [RGBColor; 8] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
    RGBColor(117, 112, 179),
];

/// The range the finite values cover, widened by 5 % (and made non-empty).
fn range(values: impl Iterator<Item = f64>, log: bool) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return if log { (1.0, 10.0) } else { (0.0, 1.0) };
    }
    if log {
        return (lo / 1.2, hi * 1.2);
    }
    if hi - lo < 1e-12 * (1.0 + lo.abs()) {
        let pad = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        return (lo - pad, hi + pad);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// The mesh, the series and the legend of one panel on `$chart`, whatever its axes'
/// coordinate types (linear or log on each), which is why it is a macro: plotters gives
/// each combination its own chart type.
macro_rules! panel_body {
    ($chart:expr, $p:expr, $pts:expr, $label:expr, $legend:expr, $xr:expr, $yr:expr) => {{
        let (p, pts, label, legend): (&Panel, Vec<Vec<Vec<(f64, f64)>>>, _, bool) =
            ($p, $pts, $label, $legend);
        let ((x0, x1), (y0, y1)): ((f64, f64), (f64, f64)) = ($xr, $yr);
        let mut chart = $chart;
        // A log axis's ticks are its own key points (`log_axis`), every one labelled,
        // plainly: whole numbers (cycles, rollouts) as such; below 1 (milliseconds) two
        // digits. A linear axis keeps plotters' ticks.
        let decades = |v: &f64| {
            if *v >= 1.0 {
                format!("{v:.0}")
            } else {
                two_digits(*v)
            }
        };
        let two = |v: &f64| two_digits(*v);
        // A linear axis's labels get the decimals their spacing needs (a flow of 1e-4
        // m³/s does not read 0.0001 on every tick), scientific where tiny or huge.
        let x_ticks = crate::readable::tick_formatter(x0, x1, 6);
        let y_ticks = crate::readable::tick_formatter(y0, y1, 6);
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(&p.x_label)
            .y_desc(&p.y_label)
            .label_style(label.clone())
            .axis_desc_style(label.clone())
            .light_line_style(RGBColor(235, 235, 235));
        if p.log_x {
            mesh.x_labels(64).x_label_formatter(&decades);
        } else {
            mesh.x_labels(6).x_label_formatter(&x_ticks);
        }
        if p.log_y {
            mesh.y_labels(64).y_label_formatter(&two);
        } else {
            mesh.y_labels(6).y_label_formatter(&y_ticks);
        }
        mesh.draw().map_err(text)?;
        let _ = legend;
        let bar_series: Vec<usize> = (0..p.series.len())
            .filter(|&i| p.series[i].stroke == Stroke::Bars)
            .collect();
        let bar_width = bar_width(&p.series, &bar_series, &|q: &(f64, f64)| {
            chart.backend_coord(q).0
        });
        for (i, (s, segments)) in p.series.iter().zip(pts).enumerate() {
            let c = colour(s, i);
            let style = c.stroke_width(2);
            let bar_slot = bar_series.iter().position(|&j| j == i).unwrap_or(0) as i32;
            // Each run of finite points is its own line: a gap is never bridged.
            for seg in segments {
                let pixels: Vec<(i32, i32)> = seg.iter().map(|q| chart.backend_coord(q)).collect();
                match s.stroke {
                    Stroke::Solid if is_dense(&pixels) => {
                        // Many samples per pixel column: a line zigzags through each
                        // column and leaves a hatched outline; the band it covers is
                        // what the trace shows, so each column is filled min to max.
                        let (bx, by) = chart.plotting_area().get_base_pixel();
                        let area = chart.plotting_area().strip_coord_spec();
                        envelope(&pixels).into_iter().try_for_each(|(x, lo, hi)| {
                            area.draw(&Rectangle::new(
                                [(x - bx, lo - by - 1), (x - bx + 1, hi - by + 1)],
                                c.filled(),
                            ))
                        })
                    }
                    Stroke::Solid => chart.draw_series(LineSeries::new(seg, style)).map(|_| ()),
                    Stroke::Dashed => chart
                        .draw_series(DashedLineSeries::new(seg, 8, 5, style))
                        .map(|_| ()),
                    Stroke::Marked => chart
                        .draw_series(seg.iter().map(|&q| Circle::new(q, 3, c.filled())))
                        .map(|_| ())
                        .and_then(|()| chart.draw_series(LineSeries::new(seg, style)).map(|_| ())),
                    Stroke::Points => chart
                        .draw_series(seg.iter().map(|&q| Circle::new(q, 3, c.filled())))
                        .map(|_| ()),
                    Stroke::Bars => {
                        let (bx, by) = chart.plotting_area().get_base_pixel();
                        let area = chart.plotting_area().strip_coord_spec();
                        // From zero, or from the axis's foot where zero is not on it (log).
                        let foot = chart.backend_coord(&(x0, y0.max(0.0))).1;
                        let n = bar_series.len() as i32;
                        pixels.iter().try_for_each(|&(x, y)| {
                            let left = x - n * bar_width / 2 + bar_slot * bar_width;
                            area.draw(&Rectangle::new(
                                [
                                    (left - bx, y.min(foot) - by),
                                    (left + bar_width - 1 - bx, y.max(foot) - by),
                                ],
                                c.filled(),
                            ))
                        })
                    }
                }
                .map_err(text)?;
            }
        }
        Ok(())
    }};
}

/// The pixel width of one bar: the bar series of a panel share 70 % of the narrowest
/// gap between neighbouring x values (at most 40 px for the group, at least 1 each).
fn bar_width(series: &[Series], bars: &[usize], column: &dyn Fn(&(f64, f64)) -> i32) -> i32 {
    let mut xs: Vec<i32> = bars
        .iter()
        .flat_map(|&i| series[i].points.iter())
        .filter(|q| q.0.is_finite() && q.1.is_finite())
        .map(column)
        .collect();
    xs.sort_unstable();
    xs.dedup();
    let gap = xs.windows(2).map(|w| w[1] - w[0]).min().unwrap_or(40);
    let group = (gap * 7 / 10).clamp(1, 40);
    (group / bars.len().max(1) as i32).max(1)
}

/// A trace against time (x never decreasing) with more than two samples per pixel
/// column on average: too dense for a line. A path (the arm's tip in x, y) is not one.
fn is_dense(pixels: &[(i32, i32)]) -> bool {
    let (Some(first), Some(last)) = (pixels.first(), pixels.last()) else {
        return false;
    };
    pixels.windows(2).all(|w| w[0].0 <= w[1].0)
        && pixels.len() > 2 * (last.0.saturating_sub(first.0).max(0) as usize + 1)
}

/// Per pixel column (in the order the trace visits them), the lowest and highest pixel
/// row the trace reaches there, counting the step from the column before, so that the
/// band stays joined where the trace jumps.
fn envelope(pixels: &[(i32, i32)]) -> Vec<(i32, i32, i32)> {
    let mut out: Vec<(i32, i32, i32)> = Vec::new();
    let mut last_y: Option<i32> = None;
    for &(x, y) in pixels {
        match out.last_mut() {
            Some(col) if col.0 == x => {
                col.1 = col.1.min(y);
                col.2 = col.2.max(y);
            }
            _ => {
                let from = last_y.unwrap_or(y);
                out.push((x, y.min(from), y.max(from)));
            }
        }
        last_y = Some(y);
    }
    out
}

fn colour(s: &Series, i: usize) -> RGBColor {
    PALETTE[s.colour.unwrap_or(i) % PALETTE.len()]
}

/// The runs of finite points of `s` that an axis can show, split where a point is not:
/// a NaN in a log (a dropout, a stall) is a gap, not a vertical stroke.
fn segments(s: &Series, log_x: bool, log_y: bool) -> Vec<Vec<(f64, f64)>> {
    let mut out = vec![Vec::new()];
    for &(x, y) in &s.points {
        let shown = x.is_finite() && y.is_finite() && (!log_x || x > 0.0) && (!log_y || y > 0.0);
        if shown {
            if let Some(v) = out.last_mut() {
                v.push((x, y));
            }
        } else if out.last().is_some_and(|v| !v.is_empty()) {
            out.push(Vec::new());
        }
    }
    out.retain(|v| !v.is_empty());
    out
}

/// Width of the legend column beside the axes (0 without labels): the legend never
/// sits on the data.
fn legend_width(p: &Panel, area_width: u32) -> u32 {
    let longest = p
        .series
        .iter()
        .map(|s| s.label.chars().count())
        .max()
        .unwrap_or(0);
    if longest == 0 {
        return 0;
    }
    ((longest as u32) * 7 + 44).min(area_width * 2 / 5)
}

/// The legend in its own column: a sample of each labelled series' stroke and its label.
fn draw_legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, p: &Panel) -> Result<(), String> {
    let font = (FONT, 13).into_font();
    let mut y = 40;
    for (i, s) in p
        .series
        .iter()
        .enumerate()
        .filter(|(_, s)| !s.label.is_empty())
    {
        let c = colour(s, i);
        let style = c.stroke_width(2);
        match s.stroke {
            Stroke::Solid => area.draw(&PathElement::new(vec![(4, y), (28, y)], style)),
            Stroke::Dashed => area
                .draw(&PathElement::new(vec![(4, y), (11, y)], style))
                .and_then(|_| area.draw(&PathElement::new(vec![(16, y), (23, y)], style))),
            Stroke::Marked => area
                .draw(&PathElement::new(vec![(4, y), (28, y)], style))
                .and_then(|_| area.draw(&Circle::new((16, y), 3, c.filled()))),
            Stroke::Points => area.draw(&Circle::new((16, y), 3, c.filled())),
            Stroke::Bars => area.draw(&Rectangle::new([(10, y - 5), (22, y + 5)], c.filled())),
        }
        .map_err(text)?;
        area.draw(&Text::new(s.label.clone(), (34, y - 8), font.clone()))
            .map_err(text)?;
        y += 20;
    }
    Ok(())
}

/// A log axis over less than a decade has no decade to label: such a range is drawn
/// linear, so that every axis has tick labels.
fn spans_decade(lo: f64, hi: f64) -> bool {
    lo > 0.0 && hi / lo >= 10.0
}

fn draw_panel(area: &DrawingArea<BitMapBackend<'_>, Shift>, p: &Panel) -> Result<(), String> {
    let mut p = p.clone();
    let all = |p: &Panel| -> Vec<Vec<Vec<(f64, f64)>>> {
        p.series
            .iter()
            .map(|s| segments(s, p.log_x, p.log_y))
            .collect()
    };
    let first = all(&p);
    let (x0, x1) = range(first.iter().flatten().flatten().map(|q| q.0), p.log_x);
    let (y0, y1) = range(first.iter().flatten().flatten().map(|q| q.1), p.log_y);
    let (log_x, log_y) = (
        p.log_x && spans_decade(x0, x1),
        p.log_y && spans_decade(y0, y1),
    );
    // Only an axis that turned linear changes which points show and the range.
    let (pts, (x0, x1), (y0, y1)) = if (log_x, log_y) == (p.log_x, p.log_y) {
        (first, (x0, x1), (y0, y1))
    } else {
        (p.log_x, p.log_y) = (log_x, log_y);
        let pts = all(&p);
        let xr = range(pts.iter().flatten().flatten().map(|q| q.0), p.log_x);
        let yr = range(pts.iter().flatten().flatten().map(|q| q.1), p.log_y);
        (pts, xr, yr)
    };
    let has_bars = p.series.iter().any(|s| s.stroke == Stroke::Bars);
    // A bar's length is its count: a linear axis under bars starts at zero.
    let y0 = if has_bars && !p.log_y && y0 > 0.0 {
        0.0
    } else {
        y0
    };
    // Bars are centred on their x: the outermost need half a gap more room each side.
    let (x0, x1) = if has_bars {
        if p.log_x {
            (x0 / 1.5, x1 * 1.5)
        } else {
            let mut xs: Vec<f64> = p
                .series
                .iter()
                .filter(|s| s.stroke == Stroke::Bars)
                .flat_map(|s| s.points.iter().map(|q| q.0))
                .filter(|x| x.is_finite())
                .collect();
            xs.sort_by(f64::total_cmp);
            let gap = xs
                .windows(2)
                .map(|w| w[1] - w[0])
                .filter(|g| *g > 0.0)
                .fold(f64::INFINITY, f64::min);
            let half = if gap.is_finite() { gap / 2.0 } else { 0.5 };
            (x0 - half, x1 + half)
        }
    } else {
        (x0, x1)
    };
    let (w, _) = area.dim_in_pixel();
    let lw = legend_width(&p, w);
    let (area, side) = area.split_horizontally(w - lw);
    if lw > 0 {
        draw_legend(&side, &p)?;
    }
    let p = &p;
    let mut b = ChartBuilder::on(&area);
    b.caption(&p.title, (FONT, 16).into_font())
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70);
    let label = (FONT, 13).into_font();
    let legend = !p.series.iter().all(|s| s.label.is_empty());
    match (p.log_x, p.log_y) {
        (true, true) => panel_body!(
            b.build_cartesian_2d(log_axis(x0, x1), log_axis(y0, y1))
                .map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
        (true, false) => panel_body!(
            b.build_cartesian_2d(log_axis(x0, x1), y0..y1)
                .map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
        (false, true) => panel_body!(
            b.build_cartesian_2d(x0..x1, log_axis(y0, y1))
                .map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
        (false, false) => panel_body!(
            b.build_cartesian_2d(x0..x1, y0..y1).map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
    }
}

/// A log axis over `lo..hi` with its own ticks. plotters' log axis ticks only from the
/// first whole decade up (an axis from 0.15 to 15 got two labels) and, asked for more,
/// labels every 1…9 multiple. Here: over three decades or fewer, a labelled grid line at
/// 1, 2 and 5 of each decade and light lines at the other multiples; over more, the
/// decades labelled and the multiples light.
fn log_axis(lo: f64, hi: f64) -> WithKeyPoints<LogCoord<f64>> {
    let (bold, light) = log_ticks(lo, hi);
    (lo..hi)
        .log_scale()
        .with_key_points(bold)
        .with_light_points(light)
}

/// The labelled and the light ticks of [`log_axis`], in `lo..=hi`.
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let labelled: &[f64] = if (hi / lo).log10() <= 3.0 {
        &[1.0, 2.0, 5.0]
    } else {
        &[1.0]
    };
    let (mut bold, mut light) = (Vec::new(), Vec::new());
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return (bold, light);
    }
    for k in lo.log10().floor() as i32..=hi.log10().ceil() as i32 {
        let decade = 10f64.powi(k);
        for m in 1..=9 {
            let v = f64::from(m) * decade;
            if v < lo || v > hi {
                continue;
            }
            if labelled.contains(&f64::from(m)) {
                bold.push(v);
            } else {
                light.push(v);
            }
        }
    }
    (bold, light)
}

/// `v` to two significant digits, as a plain decimal (a log axis's tick labels).
fn two_digits(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return format!("{v}");
    }
    let k = 1 - v.log10().floor() as i32;
    let scale = 10f64.powi(k);
    format!("{}", (v * scale).round() / scale)
}

/// plotters' errors carry the backend's lifetime; they are reported as text.
fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The PNG at `path` as rows of RGB pixels.
    fn pixels(path: &Path) -> (usize, usize, Vec<[u8; 3]>) {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        let step = info.color_type.samples();
        let px = buf[..info.buffer_size()]
            .chunks(step)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        (info.width as usize, info.height as usize, px)
    }

    #[test]
    fn a_gap_breaks_the_line_strokes_stay_in_the_axes_and_the_legend_beside_them() {
        // A trace with a dropout from t = 4 to 6 and an outlier-free range, one panel.
        let trace: Vec<(f64, f64)> = (0..=200)
            .map(|i| {
                let t = i as f64 * 0.05;
                (
                    t,
                    if (4.0..6.0).contains(&t) {
                        f64::NAN
                    } else {
                        (3.0 * t).sin()
                    },
                )
            })
            .collect();
        let panel = Panel::new("a trace with a dropout", "t (s)", "y (rad)")
            .with(Series::line("measured", trace))
            .with(Series::line("bound", vec![(0.0, 0.9), (10.0, 0.9)]).stroked(Stroke::Dashed));
        // The width the renderer gives the legend column.
        let lw = legend_width(&panel, 900) as usize;
        let fig = Figure::stacked("gap", vec![panel]);
        let path = std::env::temp_dir().join(format!("evompc-figure-{}.png", std::process::id()));
        fig.save(&path).unwrap();
        let (w, h, px) = pixels(&path);
        let at = |x: usize, y: usize| px[y * w + x];
        let series = |c: [u8; 3]| {
            let d = |a: [u8; 3], b: RGBColor| {
                (a[0] as i32 - b.0 as i32).abs()
                    + (a[1] as i32 - b.1 as i32).abs()
                    + (a[2] as i32 - b.2 as i32).abs()
            };
            d(c, PALETTE[0]) < 60 || d(c, PALETTE[1]) < 60
        };
        // Nothing of a series above the panel's caption: no stroke escapes through titles.
        for y in 0..60 {
            for x in 0..w {
                assert!(
                    !series(at(x, y)),
                    "a series pixel at ({x}, {y}) in the titles"
                );
            }
        }
        // The legend is a column of its own, right of the axes: its samples are there,
        // and the axes end before it.
        let legend_px = (h / 10..h / 2)
            .flat_map(|y| (w - lw..w).map(move |x| (x, y)))
            .filter(|&(x, y)| series(at(x, y)))
            .count();
        assert!(
            legend_px > 20,
            "no legend beside the axes ({legend_px} pixels)"
        );
        // The plotting area spans x from 70 + 10 (label area and margin) to w - lw - 10;
        // the data's x range is padded by 5 % each side.
        let (left, right) = (80.0, (w - lw - 10) as f64);
        let (x0, x1) = (-0.5, 10.5);
        let col = |v: f64| (left + (v - x0) / (x1 - x0) * (right - left)) as usize;
        let in_gap = (col(4.6)..col(5.4))
            .flat_map(|x| (60..h - 60).map(move |y| (x, y)))
            .filter(|&(x, y)| at(x, y) == [PALETTE[0].0, PALETTE[0].1, PALETTE[0].2])
            .count();
        assert_eq!(in_gap, 0, "the dropout is bridged");
        // Tick labels on both axes: dark text left of the axes and below them.
        let dark = |(x, y): (usize, usize)| at(x, y).iter().all(|c| *c < 90);
        let left_labels = (60..h - 60)
            .flat_map(|y| (20..75).map(move |x| (x, y)))
            .filter(|&p| dark(p))
            .count();
        let bottom_labels = (h - 60..h - 25)
            .flat_map(|y| (90..w - lw).map(move |x| (x, y)))
            .filter(|&p| dark(p))
            .count();
        assert!(left_labels > 30, "no y tick labels ({left_labels})");
        assert!(bottom_labels > 30, "no x tick labels ({bottom_labels})");
        if let Some(keep) = std::env::var_os("EVOMPC_KEEP_FIGURE") {
            let _ = std::fs::copy(&path, keep);
        }
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn a_dense_trace_is_drawn_as_a_filled_band_not_a_hatched_outline() {
        // 40 000 samples flipping between -1 and 1: about 50 per pixel column.
        let trace: Vec<(f64, f64)> = (0..40_000)
            .map(|i| (i as f64 * 0.00025, if i % 2 == 0 { 1.0 } else { -1.0 }))
            .collect();
        let fig = Figure::stacked(
            "dense",
            vec![Panel::new("noise", "t (s)", "y").with(Series::line("", trace))],
        );
        let path = std::env::temp_dir().join(format!("evompc-dense-{}.png", std::process::id()));
        fig.save(&path).unwrap();
        let (w, h, px) = pixels(&path);
        let _ = std::fs::remove_file(&path);
        let blue = [PALETTE[0].0, PALETTE[0].1, PALETTE[0].2];
        // No legend: the plotting area spans x from 80 to w - 10, the data 0 to 10 padded
        // by 5 %. Every column between t = 1 and 9 is one unbroken run of the series'
        // colour over most of the height.
        let col = |v: f64| (80.0 + (v + 0.5) / 11.0 * (w as f64 - 90.0)) as usize;
        for x in col(1.0)..col(9.0) {
            let rows: Vec<usize> = (0..h).filter(|&y| px[y * w + x] == blue).collect();
            let (first, last) = (rows[0], rows[rows.len() - 1]);
            assert_eq!(
                rows.len(),
                last - first + 1,
                "column {x} is broken ({} of {} rows)",
                rows.len(),
                last - first + 1
            );
            assert!(rows.len() > h / 2, "column {x} covers {} rows", rows.len());
        }
    }

    #[test]
    fn bars_rise_from_zero_in_proportion_and_stay_inside_the_axes() {
        let counts = vec![(1.0, 10.0), (2.0, 20.0), (3.0, 40.0)];
        let fig = Figure::stacked(
            "bars",
            vec![Panel::new("histogram", "bucket", "count")
                .with(Series::line("", counts).stroked(Stroke::Bars))],
        );
        let path = std::env::temp_dir().join(format!("evompc-bars-{}.png", std::process::id()));
        fig.save(&path).unwrap();
        let (w, h, px) = pixels(&path);
        let _ = std::fs::remove_file(&path);
        let blue = [PALETTE[0].0, PALETTE[0].1, PALETTE[0].2];
        let column = |x: usize| (0..h).filter(|&y| px[y * w + x] == blue).count();
        // Bars at 1, 2, 3 on a range widened by half a gap and padded by 5 %: 0.4 to 3.6.
        let col = |v: f64| (80.0 + (v - 0.4) / 3.2 * (w as f64 - 90.0)) as usize;
        let heights: Vec<usize> = [1.0, 2.0, 3.0].iter().map(|&v| column(col(v))).collect();
        assert!(heights[0] > 10, "no bar at 1: {heights:?}");
        for (k, ratio) in [(1, 2.0), (2, 4.0)] {
            let r = heights[k] as f64 / heights[0] as f64;
            assert!((r - ratio).abs() < 0.1 * ratio, "bar heights {heights:?}");
        }
        // Nothing of a bar left of the y axis or between the bars.
        assert_eq!(
            (0..78).map(column).sum::<usize>(),
            0,
            "a bar left of the axes"
        );
        assert_eq!(column((col(1.0) + col(2.0)) / 2), 0, "bars touch");
    }

    #[test]
    fn a_log_axis_labels_1_2_5_over_few_decades_and_the_partial_decade_at_its_foot() {
        let (bold, light) = log_ticks(0.15, 15.0);
        let near = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9 * y)
        };
        assert!(near(&bold, &[0.2, 0.5, 1.0, 2.0, 5.0, 10.0]), "{bold:?}");
        assert_eq!(light.len(), 6 + 6, "{light:?}");
        let (bold, light) = log_ticks(0.002, 50.0);
        assert!(near(&bold, &[0.01, 0.1, 1.0, 10.0]), "{bold:?}");
        assert!(light.iter().all(|v| !bold.contains(v)));
        assert_eq!(log_ticks(f64::NAN, 1.0), (vec![], vec![]));
    }

    #[test]
    fn a_log_axis_inside_one_decade_is_drawn_linear_to_keep_its_labels() {
        assert!(!spans_decade(0.02, 0.05));
        assert!(spans_decade(0.01, 0.5));
        let s = Series::line(
            "",
            vec![(1.0, 1.0), (2.0, f64::NAN), (3.0, 2.0), (4.0, 3.0)],
        );
        assert_eq!(
            segments(&s, false, false),
            vec![vec![(1.0, 1.0)], vec![(3.0, 2.0), (4.0, 3.0)]]
        );
    }
}
