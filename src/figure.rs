//! Figures as PNG: a small description of panels and series ([`Figure`]) rendered with
//! plotters, for the experiments' figures and `evompc plot`.
//!
//! Invariant: text is drawn with the DejaVu Sans font compiled into the binary, so a
//! figure renders the same on a machine without any system font, and the same input
//! gives the same PNG bytes.

use std::path::{Path, PathBuf};
use std::sync::Once;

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
}

/// One curve.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Points; non-finite ones are left out.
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
        let (p, pts, label, legend): (&Panel, Vec<Vec<(f64, f64)>>, _, bool) =
            ($p, $pts, $label, $legend);
        let ((x0, x1), (y0, y1)): ((f64, f64), (f64, f64)) = ($xr, $yr);
        let mut chart = $chart;
        // A log axis labels every minor tick by default, and they overlap: a log axis
        // gets fewer, plainly formatted labels; a linear one keeps plotters' own.
        // Whole numbers (cycles, rollouts) as such; below 1 (milliseconds) two digits.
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
            mesh.x_labels(6).x_label_formatter(&decades);
        } else {
            mesh.x_labels(6).x_label_formatter(&x_ticks);
        }
        if p.log_y {
            mesh.y_labels(6).y_label_formatter(&two);
        } else {
            mesh.y_labels(6).y_label_formatter(&y_ticks);
        }
        mesh.draw().map_err(text)?;
        for (i, (s, pts)) in p.series.iter().zip(pts).enumerate() {
            let c = PALETTE[s.colour.unwrap_or(i) % PALETTE.len()];
            let style = c.stroke_width(2);
            let drawn = match s.stroke {
                Stroke::Solid => chart.draw_series(LineSeries::new(pts, style)),
                Stroke::Dashed => chart.draw_series(DashedLineSeries::new(pts, 8, 5, style)),
                Stroke::Marked => {
                    chart
                        .draw_series(pts.iter().map(|&q| Circle::new(q, 3, c.filled())))
                        .map_err(text)?;
                    chart.draw_series(LineSeries::new(pts, style))
                }
            }
            .map_err(text)?;
            if !s.label.is_empty() {
                drawn.label(&s.label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            }
        }
        if legend {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(label.clone())
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(150, 150, 150))
                .draw()
                .map_err(text)?;
        }
        Ok(())
    }};
}

fn draw_panel(area: &DrawingArea<BitMapBackend<'_>, Shift>, p: &Panel) -> Result<(), String> {
    let finite = |s: &Series| {
        s.points
            .iter()
            .copied()
            .filter(|(x, y)| {
                x.is_finite() && y.is_finite() && (!p.log_x || *x > 0.0) && (!p.log_y || *y > 0.0)
            })
            .collect::<Vec<_>>()
    };
    let pts: Vec<Vec<(f64, f64)>> = p.series.iter().map(finite).collect();
    let (x0, x1) = range(pts.iter().flatten().map(|q| q.0), p.log_x);
    let (y0, y1) = range(pts.iter().flatten().map(|q| q.1), p.log_y);
    let mut b = ChartBuilder::on(area);
    b.caption(&p.title, (FONT, 16).into_font())
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70);
    let label = (FONT, 13).into_font();
    let legend = !p.series.iter().all(|s| s.label.is_empty());
    match (p.log_x, p.log_y) {
        (true, true) => panel_body!(
            b.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
                .map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
        (true, false) => panel_body!(
            b.build_cartesian_2d((x0..x1).log_scale(), y0..y1)
                .map_err(text)?,
            p,
            pts,
            label,
            legend,
            (x0, x1),
            (y0, y1)
        ),
        (false, true) => panel_body!(
            b.build_cartesian_2d(x0..x1, (y0..y1).log_scale())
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
