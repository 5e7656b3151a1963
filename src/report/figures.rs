//! The report's figures, drawn with `plotters` to SVG and PNG. Text in
//! the PNGs is rasterised with DejaVu Sans, embedded in the binary
//! (assets/fonts, Bitstream Vera licence), so no system font library is
//! needed and the same data give the same bytes on every run.

use anyhow::{Context, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::sync::OnceLock;

/// DejaVu Sans (assets/fonts/LICENSE-DejaVu.txt).
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
/// The font family name the figures ask for.
const FAMILY: &str = "sans-serif";

/// Figure size in pixels.
pub const WIDTH: u32 = 900;
pub const HEIGHT: u32 = 540;

fn register_font() -> Result<()> {
    static OK: OnceLock<bool> = OnceLock::new();
    if *OK.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok()) {
        Ok(())
    } else {
        Err(anyhow!("the embedded font could not be loaded"))
    }
}

/// One line of a curve figure: `(x, mean, low, high)` points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// One set of bars (one colour), one value per category.
#[derive(Debug, Clone, PartialEq)]
pub struct BarSet {
    pub label: String,
    /// `(value, error)` per category; None draws nothing.
    pub values: Vec<Option<(f64, Option<f64>)>>,
}

/// A labelled point with a vertical error bar.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub label: String,
    pub x: f64,
    pub y: f64,
    pub err: Option<f64>,
}

/// One row of an interval plot: a group's seeds, their mean and the
/// mean's interval.
#[derive(Debug, Clone, PartialEq)]
pub struct IntervalRow {
    pub label: String,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    /// Each seed's value, drawn as small open circles.
    pub seeds: Vec<f64>,
}

/// What a figure shows.
#[derive(Debug, Clone, PartialEq)]
pub enum Kind {
    /// Mean lines with a shaded band.
    Curves { series: Vec<Series> },
    /// Grouped bars per category.
    Bars {
        categories: Vec<String>,
        sets: Vec<BarSet>,
    },
    /// Points with error bars, one series per group.
    Points { groups: Vec<(String, Vec<Point>)> },
    /// Panels stacked over one shared x axis (time), each with lines
    /// coloured along a sequential map by their order (platoon position)
    /// and dashed horizontal reference lines.
    Panels { panels: Vec<Panel> },
    /// A heatmap: one row per name, one column per x value.
    Heatmap {
        rows: Vec<String>,
        x: Vec<f64>,
        /// `values[row][column]`.
        values: Vec<Vec<f64>>,
        /// What the colour means (its legend).
        value_label: String,
    },
    /// Horizontal intervals, one row per group (top first), with dashed
    /// vertical reference lines `(label, x)` (the paper's values).
    Intervals {
        rows: Vec<IntervalRow>,
        refs: Vec<(String, f64)>,
    },
}

/// One panel of [`Kind::Panels`].
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub y_label: String,
    /// `(label, points)`, in order (the first dark, the last light).
    pub lines: Vec<(String, Vec<(f64, f64)>)>,
    /// `(label, y)` of horizontal reference lines.
    pub refs: Vec<(String, f64)>,
}

/// A figure of the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// File stem (`train-catchup`, ...).
    pub id: String,
    pub title: String,
    pub caption: String,
    pub x_label: String,
    pub y_label: String,
    pub kind: Kind,
}

/// The corner of a curves plot whose box (the outer 40% of each axis)
/// holds the fewest of the curves' points (means and band ends), so the
/// legend hides as little as possible; ties keep the first of lower
/// right, upper left, upper right, lower left.
fn legend_corner(
    series: &[Series],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let (w, h) = (
        (x1 - x0).max(f64::MIN_POSITIVE),
        (y1 - y0).max(f64::MIN_POSITIVE),
    );
    // (position, on the right, at the top)
    let corners = [
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let count = |right: bool, upper: bool| {
        let mut n = 0usize;
        for s in series {
            for &(x, m, lo, hi) in &s.points {
                let fx = (x - x0) / w;
                let in_x = if right { fx >= 0.6 } else { fx <= 0.4 };
                for y in [m, lo, hi] {
                    let fy = (y - y0) / h;
                    let in_y = if upper { fy >= 0.6 } else { fy <= 0.4 };
                    n += usize::from(in_x && in_y);
                }
            }
        }
        n
    };
    let mut best = (usize::MAX, SeriesLabelPosition::LowerRight);
    for (pos, right, upper) in corners {
        let n = count(right, upper);
        if n < best.0 {
            best = (n, pos);
        }
    }
    best.1
}

/// Colours of the series, in order (colour-blind-safe Okabe-Ito without its
/// pale yellow; the seventh, MACACC in the paper's order, is black).
const PALETTE: [RGBColor; 8] = [
    RGBColor(0, 114, 178),
    RGBColor(230, 159, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(213, 94, 0),
    RGBColor(0, 0, 0),
    RGBColor(153, 153, 153),
];

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// A range padded by 5% (and widened when empty).
fn padded(lo: f64, hi: f64) -> (f64, f64) {
    let (lo, hi) = if lo.is_finite() && hi.is_finite() {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let span = hi - lo;
    let pad = if span > 0.0 {
        0.05 * span
    } else {
        lo.abs().max(1.0) * 0.1
    };
    (lo - pad, hi + pad)
}

type DrawResult<T> = Result<T, Box<dyn std::error::Error>>;

fn draw_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e}")
}

/// One figure on a drawing area: the kind's own drawing, on white.
fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, f: &Figure) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    match &f.kind {
        Kind::Curves { series } => draw_curves(root, f, series)?,
        Kind::Bars { categories, sets } => draw_bars(root, f, categories, sets)?,
        Kind::Points { groups } => draw_points(root, f, groups)?,
        Kind::Panels { panels } => draw_panels(root, f, panels)?,
        Kind::Heatmap {
            rows,
            x,
            values,
            value_label,
        } => draw_heatmap(root, f, rows, x, values, value_label)?,
        Kind::Intervals { rows, refs } => draw_intervals(root, f, rows, refs)?,
    }
    root.present()?;
    Ok(())
}

/// Mean lines over training steps, each with its shaded band.
fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    series: &[Series],
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 15).into_font();
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for s in series {
        for &(x, _, lo, hi) in &s.points {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(lo);
            y1 = y1.max(hi);
        }
    }
    let (x0, x1) = if x0.is_finite() {
        (x0.min(0.0), x1)
    } else {
        (0.0, 1.0)
    };
    let (y0, y1) = padded(y0, y1);
    let mut chart = ChartBuilder::on(root)
        .caption(&f.title, title_font)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(&f.x_label)
        .y_desc(&f.y_label)
        .label_style(label_font.clone())
        .x_label_formatter(&|x| human(*x))
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .y_label_formatter(&|y| axis_number(*y))
        .draw()?;
    for (i, s) in series.iter().enumerate() {
        let c = colour(i);
        let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.0, p.3)).collect();
        band.extend(s.points.iter().rev().map(|p| (p.0, p.2)));
        if band.len() >= 3 {
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.18).filled())))?;
        }
        chart
            .draw_series(LineSeries::new(
                s.points.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))?
            .label(&s.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(legend_corner(series, (x0, x1), (y0, y1)))
        .label_font(label_font)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// Grouped bars with error bars, category names under each group.
fn draw_bars<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    categories: &[String],
    sets: &[BarSet],
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 15).into_font();
    let n = categories.len().max(1);
    let (mut lo, mut hi) = (0.0f64, 0.0f64);
    for s in sets {
        for (v, e) in s.values.iter().flatten() {
            let e = e.unwrap_or(0.0);
            lo = lo.min(v - e);
            hi = hi.max(v + e);
        }
    }
    let (lo, hi) = padded(lo, hi);
    let (lo, hi) = (
        if lo > 0.0 { 0.0 } else { lo },
        if hi < 0.0 { 0.0 } else { hi },
    );
    let mut chart = ChartBuilder::on(root)
        .caption(&f.title, title_font)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(0.0..n as f64, lo..hi)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .x_desc(&f.x_label)
        .y_desc(&f.y_label)
        .label_style(label_font.clone())
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .y_label_formatter(&|y| axis_number(*y))
        .draw()?;
    let k = sets.len().max(1) as f64;
    let width = 0.8 / k;
    for (si, s) in sets.iter().enumerate() {
        let c = colour(si);
        let mut first = true;
        for (ci, v) in s.values.iter().enumerate() {
            let Some((v, e)) = v else { continue };
            let left = ci as f64 + 0.1 + si as f64 * width;
            let right = left + width * 0.92;
            let rect = Rectangle::new([(left, 0.0), (right, *v)], c.filled());
            let ann = chart.draw_series(std::iter::once(rect))?;
            if first {
                ann.label(&s.label).legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled())
                });
                first = false;
            }
            if let Some(e) = e {
                let mid = (left + right) / 2.0;
                chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                    mid,
                    v - e,
                    *v,
                    v + e,
                    BLACK.stroke_width(1),
                    8,
                )))?;
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .label_font(label_font.clone())
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    // Category names under the plot area, at each group's centre.
    for (ci, name) in categories.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(ci as f64 + 0.5, lo));
        root.draw(&Text::new(
            name.clone(),
            (px, py + 6),
            TextStyle::from(label_font.clone()).pos(Pos::new(HPos::Center, VPos::Top)),
        ))?;
    }
    Ok(())
}

/// Points with error bars on a log x axis (bits per parameter).
fn draw_points<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    groups: &[(String, Vec<Point>)],
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 15).into_font();
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (_, pts) in groups {
        for p in pts {
            let e = p.err.unwrap_or(0.0);
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            y0 = y0.min(p.y - e);
            y1 = y1.max(p.y + e);
        }
    }
    // Bits per parameter span 1 to 32: a log axis keeps the
    // quantized levels apart.
    let (x0, x1) = if x0.is_finite() && x0 > 0.0 {
        (x0 / 1.5, x1 * 1.5)
    } else {
        (0.5, 64.0)
    };
    let (y0, y1) = padded(y0, y1);
    let mut chart = ChartBuilder::on(root)
        .caption(&f.title, title_font)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d((x0..x1).log_scale(), y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(&f.x_label)
        .x_label_formatter(&|x| power_of_two(*x))
        .y_desc(&f.y_label)
        .label_style(label_font.clone())
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .y_label_formatter(&|y| axis_number(*y))
        .draw()?;
    for (gi, (name, pts)) in groups.iter().enumerate() {
        let c = colour(gi);
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.x, p.y)),
                c.stroke_width(1),
            ))?
            .label(name)
            .legend(move |(x, y)| Circle::new((x + 8, y), 5, c.filled()));
        for p in pts {
            if let Some(e) = p.err {
                chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                    p.x,
                    p.y - e,
                    p.y,
                    p.y + e,
                    c.stroke_width(1),
                    8,
                )))?;
            }
            chart.draw_series(std::iter::once(Circle::new((p.x, p.y), 5, c.filled())))?;
            let label = EmptyElement::at((p.x, p.y))
                + Text::new(
                    p.label.clone(),
                    (8, -6),
                    TextStyle::from(label_font.clone()).pos(Pos::new(HPos::Left, VPos::Bottom)),
                );
            chart.draw_series(std::iter::once(label))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(label_font)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// A sequential colour map (viridis' end points and middle, linearly
/// interpolated): `t` in [0, 1] from dark purple over teal to yellow.
pub fn sequential(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 3] = [
        (68.0, 1.0, 84.0),
        (33.0, 145.0, 140.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (a, b, u) = if t < 0.5 {
        (STOPS[0], STOPS[1], t * 2.0)
    } else {
        (STOPS[1], STOPS[2], t * 2.0 - 1.0)
    };
    let mix = |x: f64, y: f64| (x + (y - x) * u).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The position of line `i` of `n` on the sequential map (the last line
/// stops short of the palest yellow, which is hard to see on white).
fn line_colour(i: usize, n: usize) -> RGBColor {
    sequential(if n > 1 {
        0.85 * i as f64 / (n - 1) as f64
    } else {
        0.0
    })
}

/// Stacked panels over a shared x axis; the legend (lines by order, then
/// the reference lines) in the first panel.
fn draw_panels<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    panels: &[Panel],
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 14).into_font();
    let root = root.titled(&f.title, title_font)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in panels {
        for (_, pts) in &p.lines {
            for &(x, _) in pts {
                x0 = x0.min(x);
                x1 = x1.max(x);
            }
        }
    }
    let (x0, x1) = if x0.is_finite() {
        (x0, x1.max(x0 + 1e-9))
    } else {
        (0.0, 1.0)
    };
    for (k, (p, area)) in panels.iter().zip(&areas).enumerate() {
        let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
        for (_, pts) in &p.lines {
            for &(_, y) in pts {
                if y.is_finite() {
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
        }
        for &(_, y) in &p.refs {
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        let (y0, y1) = padded(y0, y1);
        let last = k + 1 == panels.len();
        let mut chart = ChartBuilder::on(area)
            .margin(8)
            .margin_right(28)
            .x_label_area_size(if last { 40 } else { 18 })
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        let (xs, ys) = (x1 - x0, y1 - y0);
        let x_fmt = move |x: &f64| span_number(*x, xs);
        let y_fmt = move |y: &f64| span_number(*y, ys);
        let mut mesh = chart.configure_mesh();
        mesh.y_desc(&p.y_label)
            .label_style(label_font.clone())
            .max_light_lines(1)
            .light_line_style(RGBColor(240, 240, 240))
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt);
        if last {
            mesh.x_desc(&f.x_label);
        }
        mesh.draw()?;
        let n = p.lines.len();
        for (i, (label, pts)) in p.lines.iter().enumerate() {
            let c = line_colour(i, n);
            let s = chart.draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?;
            if k == 0 {
                s.label(label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3))
                });
            }
        }
        for (label, y) in &p.refs {
            let grey = RGBColor(120, 120, 120);
            let s = chart.draw_series(DashedLineSeries::new(
                [(x0, *y), (x1, *y)],
                8,
                5,
                grey.stroke_width(2),
            ))?;
            s.label(label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], grey.stroke_width(2))
            });
        }
        if k == 0 || !p.refs.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(label_font.clone())
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()?;
        }
    }
    Ok(())
}

/// A heatmap, rows top to bottom in order, with a colour bar on the right.
fn draw_heatmap<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    rows: &[String],
    x: &[f64],
    values: &[Vec<f64>],
    value_label: &str,
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 13).into_font();
    let root = root.titled(&f.title, title_font)?;
    let (main, bar) = root.split_horizontally(root.dim_in_pixel().0.saturating_sub(110));
    let hi = values
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let hi = if hi > 0.0 { hi } else { 1.0 };
    let nx = x.len().max(1);
    let ny = rows.len().max(1);
    // Column k spans [x_k, x_{k+1}); the last one as wide as the one before.
    let step = if x.len() > 1 {
        x[x.len() - 1] - x[x.len() - 2]
    } else {
        1.0
    };
    let (x0, x1) = match (x.first(), x.last()) {
        (Some(a), Some(b)) => (*a, *b + step),
        _ => (0.0, 1.0),
    };
    let mut chart = ChartBuilder::on(&main)
        .margin(8)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, 0.0..ny as f64)?;
    let names = rows.to_vec();
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(&f.x_label)
        .y_desc(&f.y_label)
        .label_style(label_font.clone())
        .y_labels(ny.min(30))
        .y_label_formatter(&move |y| {
            // Row r is drawn on [ny-1-r, ny-r): top row first.
            let r = ny as f64 - 0.5 - *y;
            let i = r.floor();
            if (r - i - 0.5).abs() < 0.26 && i >= 0.0 && (i as usize) < names.len() {
                names[i as usize].clone()
            } else {
                String::new()
            }
        })
        .draw()?;
    for (r, row) in values.iter().enumerate() {
        let top = (ny - r) as f64;
        for (k, v) in row.iter().enumerate().take(nx) {
            let left = x[k];
            let right = x.get(k + 1).copied().unwrap_or(x1);
            let c = sequential(if v.is_finite() { v / hi } else { 0.0 });
            chart.draw_series(std::iter::once(Rectangle::new(
                [(left, top - 1.0), (right, top)],
                c.filled(),
            )))?;
        }
    }
    // The colour bar: 0 at the bottom, the largest value at the top.
    let mut cb = ChartBuilder::on(&bar)
        .margin_top(8)
        .margin_bottom(48)
        .margin_right(50)
        .y_label_area_size(0)
        .right_y_label_area_size(45)
        .build_cartesian_2d(0.0..1.0, 0.0..hi)?;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(value_label)
        .label_style(label_font)
        .y_label_formatter(&|y| axis_number(*y))
        .draw()?;
    let steps = 100;
    for k in 0..steps {
        let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
        cb.draw_series(std::iter::once(Rectangle::new(
            [(0.0, a * hi), (1.0, b * hi)],
            sequential(a).filled(),
        )))?;
    }
    Ok(())
}

/// The x range an interval plot needs: every seed, interval end and
/// reference line, padded.
fn interval_range(rows: &[IntervalRow], refs: &[(String, f64)]) -> (f64, f64) {
    let xs = rows
        .iter()
        .flat_map(|r| {
            [r.lo, r.hi, r.mean]
                .into_iter()
                .chain(r.seeds.iter().copied())
        })
        .chain(refs.iter().map(|r| r.1))
        .filter(|x| x.is_finite());
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    padded(lo, hi)
}

/// Left margin for row labels of `n` characters (about 8 px each at the
/// label font's size).
fn label_width(rows: &[IntervalRow]) -> u32 {
    let n = rows
        .iter()
        .map(|r| r.label.chars().count())
        .max()
        .unwrap_or(0) as u32;
    (8 * n + 24).clamp(90, 420)
}

/// One row per group: the seeds as open circles, the mean as a filled
/// one, its interval as a capped horizontal bar; reference values as
/// dashed vertical lines named in the legend.
fn draw_intervals<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Figure,
    rows: &[IntervalRow],
    refs: &[(String, f64)],
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let title_font = (FAMILY, 22).into_font();
    let label_font = (FAMILY, 15).into_font();
    let (x0, x1) = interval_range(rows, refs);
    let ny = rows.len().max(1);
    let mut chart = ChartBuilder::on(root)
        .caption(&f.title, title_font)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(label_width(rows))
        .build_cartesian_2d(x0..x1, 0.0..ny as f64)?;
    let names: Vec<String> = rows.iter().map(|r| r.label.clone()).collect();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc(&f.x_label)
        .y_desc(&f.y_label)
        .label_style(label_font.clone())
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .x_label_formatter(&|x| axis_number(*x))
        .y_labels(2 * ny + 1)
        .y_label_formatter(&move |y| {
            // Row r is centred at ny - r - 0.5: top row first.
            let r = ny as f64 - 0.5 - *y;
            let i = r.round();
            if (r - i).abs() < 0.2 && i >= 0.0 && (i as usize) < names.len() {
                names[i as usize].clone()
            } else {
                String::new()
            }
        })
        .draw()?;
    for (i, (name, x)) in refs.iter().enumerate() {
        let c = colour(i + 5);
        let dashes = (0..ny * 6).map(|k| {
            let y = k as f64 / 6.0;
            PathElement::new(vec![(*x, y), (*x, y + 1.0 / 12.0)], c.stroke_width(2))
        });
        chart
            .draw_series(dashes)?
            .label(name)
            .legend(move |(px, py)| {
                PathElement::new(vec![(px, py), (px + 18, py)], c.stroke_width(2))
            });
    }
    for (r, row) in rows.iter().enumerate() {
        let y = ny as f64 - r as f64 - 0.5;
        chart.draw_series(std::iter::once(ErrorBar::new_horizontal(
            y,
            row.lo,
            row.mean,
            row.hi,
            BLACK.stroke_width(2),
            10,
        )))?;
        chart.draw_series(
            row.seeds
                .iter()
                .map(|&s| Circle::new((s, y - 0.25), 4, RGBColor(120, 120, 120).stroke_width(1))),
        )?;
        chart.draw_series(std::iter::once(Circle::new(
            (row.mean, y),
            6,
            BLACK.filled(),
        )))?;
    }
    if !refs.is_empty() {
        // The legend goes where the fewest rows' marks are.
        let marks = [Series {
            label: String::new(),
            points: rows
                .iter()
                .enumerate()
                .flat_map(|(r, row)| {
                    let y = ny as f64 - r as f64 - 0.5;
                    [row.lo, row.mean, row.hi]
                        .into_iter()
                        .chain(row.seeds.iter().copied())
                        .map(move |x| (x, y, y, y))
                })
                .collect(),
        }];
        chart
            .configure_series_labels()
            .position(legend_corner(&marks, (x0, x1), (0.0, ny as f64)))
            .label_font(label_font)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
    }
    Ok(())
}

/// An axis number with as many decimals as an axis spanning `span` needs
/// to tell its ticks apart (a speed axis of 15.0 to 15.3 is not all "15").
fn span_number(y: f64, span: f64) -> String {
    let d = if span >= 20.0 {
        0
    } else if span >= 2.0 {
        1
    } else if span >= 0.2 {
        2
    } else {
        3
    };
    format!("{y:.d$}")
}

/// Axis numbers in k / M for training steps.
fn human(x: f64) -> String {
    let a = x.abs();
    if a >= 1e6 {
        format!("{:.1}M", x / 1e6)
    } else if a >= 1e3 {
        format!("{:.0}k", x / 1e3)
    } else {
        format!("{x:.0}")
    }
}

/// Log-axis labels: only powers of two below 10 and multiples of ten
/// (the log ticks plotters puts between them would overlap).
fn power_of_two(x: f64) -> String {
    let l = x.log2();
    let pow2 = x > 0.0 && x < 10.0 && (l - l.round()).abs() < 1e-9;
    let tens = x >= 10.0 && ((x / 10.0) - (x / 10.0).round()).abs() < 1e-9;
    if pow2 || tens {
        format!("{x:.0}")
    } else {
        String::new()
    }
}

/// Axis numbers: no decimals on wide ranges, two on narrow ones.
fn axis_number(y: f64) -> String {
    if y.abs() >= 10.0 || y == 0.0 {
        format!("{y:.0}")
    } else {
        format!("{y:.2}")
    }
}

/// A figure's size in pixels: stacked panels and heatmaps are taller.
pub fn size(f: &Figure) -> (u32, u32) {
    match &f.kind {
        Kind::Panels { panels } => (WIDTH, (280 * panels.len() as u32 + 60).max(HEIGHT)),
        Kind::Heatmap { rows, .. } => (WIDTH, (22 * rows.len() as u32 + 140).clamp(HEIGHT, 4000)),
        Kind::Intervals { rows, .. } => (WIDTH, (44 * rows.len() as u32 + 150).clamp(300, 4000)),
        _ => (WIDTH, HEIGHT),
    }
}

/// The figure as an SVG document.
pub fn svg(f: &Figure) -> Result<String> {
    register_font()?;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, size(f)).into_drawing_area();
        draw(&root, f).map_err(draw_err)?;
    }
    Ok(out)
}

/// The figure as PNG bytes (RGB, 8 bits).
pub fn png(f: &Figure) -> Result<Vec<u8>> {
    register_font()?;
    let (w, h) = size(f);
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        draw(&root, f).map_err(draw_err)?;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().context("cannot encode PNG")?;
        w.write_image_data(&rgb).context("cannot encode PNG")?;
        w.finish().context("cannot encode PNG")?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(points: &[(f64, f64)]) -> Series {
        Series {
            label: "s".into(),
            points: points.iter().map(|&(x, y)| (x, y, y, y)).collect(),
        }
    }

    #[test]
    fn the_legend_goes_to_the_emptiest_corner() {
        // A rising curve fills lower left and upper right: lower right is
        // empty, the default.
        let rising = [line(&[(0.0, 0.0), (5.0, 5.0), (10.0, 10.0)])];
        let p = legend_corner(&rising, (0.0, 10.0), (0.0, 10.0));
        assert!(matches!(p, SeriesLabelPosition::LowerRight));
        // Ratios near 1 from x = 2 to 8 on a 0..3.5 axis (the
        // string-stability plot): the right half's lower box is full, the
        // upper left box is empty.
        let flat = [
            line(&[(2.0, 1.0), (5.0, 1.1), (8.0, 1.0)]),
            line(&[(6.0, 0.9), (8.0, 0.8)]),
        ];
        let p = legend_corner(&flat, (0.0, 8.0), (0.0, 3.5));
        assert!(matches!(p, SeriesLabelPosition::UpperLeft));
        // A falling curve fills upper left and lower right: upper right.
        let falling = [
            line(&[(0.0, 10.0), (5.0, 5.0), (10.0, 0.0)]),
            line(&[(0.0, 0.0)]),
        ];
        let p = legend_corner(&falling, (0.0, 10.0), (0.0, 10.0));
        assert!(matches!(p, SeriesLabelPosition::UpperRight));
    }
}
