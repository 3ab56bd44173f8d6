//! Drawing one panel with plotters: its axes (linear or log, each with its own ticks),
//! its series in their strokes (a dense trace as a filled band, bars grouped), its
//! legend.

use plotters::coord::combinators::{LogCoord, WithKeyPoints};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::{Panel, Series, Stroke, FONT, PALETTE};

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
pub(super) fn segments(s: &Series, log_x: bool, log_y: bool) -> Vec<Vec<(f64, f64)>> {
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
pub(super) fn legend_width(p: &Panel, area_width: u32) -> u32 {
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
pub(super) fn spans_decade(lo: f64, hi: f64) -> bool {
    lo > 0.0 && hi / lo >= 10.0
}

pub(super) fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    p: &Panel,
) -> Result<(), String> {
    let mut p = p.clone();
    let (pts, (x0, x1), (y0, y1)) = axes(&mut p);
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
pub(super) fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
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

/// The panel's points and ranges: a log axis that spans no decade turns linear (`p`
/// says so after), and bars get room beside their outermost x and a foot at zero.
#[allow(clippy::type_complexity)]
fn axes(p: &mut Panel) -> (Vec<Vec<Vec<(f64, f64)>>>, (f64, f64), (f64, f64)) {
    let all = |p: &Panel| -> Vec<Vec<Vec<(f64, f64)>>> {
        p.series
            .iter()
            .map(|s| segments(s, p.log_x, p.log_y))
            .collect()
    };
    let first = all(p);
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
        let pts = all(p);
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
    (pts, (x0, x1), (y0, y1))
}
