//! Figures as PNG: a small description of panels and series ([`Figure`]) rendered with
//! plotters, for the experiments' figures and `evompc plot`.
//!
//! Invariant: text is drawn with the DejaVu Sans font compiled into the binary, so a
//! figure renders the same on a machine without any system font, and the same input
//! gives the same PNG bytes.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

mod draw;

use draw::draw_panel;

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

#[cfg(test)]
mod tests {
    use super::draw::{legend_width, log_ticks, segments, spans_decade};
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
