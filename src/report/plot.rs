//! Figures 1a and 1b with plotters, each drawn once as SVG and once as PNG from one description.
use super::{fig1a_lines, fig1b_lines, fmt_lambda, fmt_percent, fmt_ratio, Line, View};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::{Path, PathBuf};

const WIDTH: u32 = 1280;
const HEIGHT: u32 = 680;
/// Width of the legend panel right of the plot, so the legend never covers data.
const LEGEND_W: u32 = 380;
const FONT: &str = "sans-serif";

/// Colours per line style (a method's index in its experiment's fixed order): blue, orange,
/// green, red, purple, then dark grey (a reference curve); reference lines are black and grey.
const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(230, 115, 0),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(70, 70, 70),
];
/// Colours of the dashed reference lines, in order.
const REF_COLORS: [RGBColor; 3] = [BLACK, RGBColor(120, 120, 120), RGBColor(150, 90, 40)];
const BAND_ALPHA: f64 = 0.18;

fn color(style: usize) -> RGBColor {
    COLORS[style % COLORS.len()]
}

fn pe<E: std::fmt::Debug>(e: E) -> String {
    format!("plotting: {e:?}")
}

/// A figure, independent of the backend it is drawn on (shared by the experiments' reports).
pub(crate) struct Figure {
    pub title: String,
    pub x_label: &'static str,
    pub y_label: &'static str,
    pub x_log: bool,
    /// Tick labels of the x axis as percentages (the values are already in percent).
    pub x_percent: bool,
    pub markers: bool,
    pub lines: Vec<Line>,
    /// Dashed horizontal reference lines: (y, legend label).
    pub hlines: Vec<(f64, String)>,
    /// What the lines and bands are, for the legend panel.
    pub band_note: String,
    /// Skipped values and the like, printed under the legend.
    pub notes: Vec<String>,
}

/// Draw Figures 1a and 1b of one state dimension into `out_dir`; returns the paths written and
/// the notes (skipped values, cut curves) for the summary.
pub(super) fn figures(
    view: &View,
    dim: usize,
    out_dir: &Path,
) -> Result<(Vec<PathBuf>, Vec<String>), String> {
    let mut paths = Vec::new();
    let mut all_notes = Vec::new();
    let ratios = view.ratios(dim);
    let seeds = view.n_seeds(dim);

    // Figure 1a: validation curves at the smallest labelled ratio.
    let ratio = ratios.first().copied().unwrap_or(f64::NAN);
    let (lines, notes, curve_seeds) = fig1a_lines(view, dim, ratio);
    let band_note = if curve_seeds <= 1 {
        "Lines: one seed (no band).".to_string()
    } else {
        format!("Lines: mean over {curve_seeds} seeds at each evaluated iteration. Shaded: mean ± 1 s.d. over seeds.")
    };
    let fig = Figure {
        title: format!(
            "Fig. 1a: validation RMSE during training (state dim {dim}, {} labelled)",
            fmt_ratio(ratio)
        ),
        x_label: "training iteration",
        y_label: "validation RMSE (state units)",
        x_log: false,
        x_percent: false,
        markers: false,
        lines,
        hlines: vec![],
        band_note,
        notes: notes.clone(),
    };
    all_notes.extend(notes.into_iter().map(|n| format!("Fig. 1a: {n}")));
    paths.extend(draw_both(&fig, out_dir, &format!("fig1a_d{dim}"))?);

    // Figure 1b: test RMSE against labelled ratio.
    let (lines, mut notes) = fig1b_lines(view, dim);
    let kalman = view.kalman(dim);
    if let Some(k) = &kalman {
        if k.skipped > 0 {
            notes.push(format!(
                "Kalman filter: {} non-finite value(s) skipped",
                k.skipped
            ));
        }
    } else {
        notes.push("Kalman filter: no finite test RMSE".to_string());
    }
    let band_note = if seeds <= 1 {
        "Markers: test RMSE of one seed at the λ chosen by validation RMSE (no band).".to_string()
    } else {
        format!("Markers: mean test RMSE over {seeds} seeds at the λ chosen by validation RMSE. Shaded: mean ± 1 s.d. over seeds.")
    };
    let lambdas: Vec<String> = view
        .methods(dim)
        .into_iter()
        .filter(|m| m.uses_lambda())
        .map(|m| {
            let per: Vec<String> = ratios
                .iter()
                .filter_map(|&r| {
                    view.selected(dim, m, r)
                        .map(|s| format!("{}: {}", fmt_ratio(r), fmt_lambda(s.lambda)))
                })
                .collect();
            format!("{} chosen λ: {}", m.name(), per.join(", "))
        })
        .collect();
    let fig = Figure {
        title: format!("Fig. 1b: test RMSE against labelled ratio (state dim {dim})"),
        x_label: "labelled ratio (% of time steps, log scale)",
        y_label: "test RMSE (state units)",
        x_log: true,
        x_percent: true,
        markers: true,
        lines,
        hlines: kalman
            .map(|k| (k.mean, "Kalman filter (true parameters)".to_string()))
            .into_iter()
            .collect(),
        band_note,
        notes: lambdas.into_iter().chain(notes.iter().cloned()).collect(),
    };
    all_notes.extend(notes.into_iter().map(|n| format!("Fig. 1b: {n}")));
    paths.extend(draw_both(&fig, out_dir, &format!("fig1b_d{dim}"))?);
    Ok((paths, all_notes))
}

/// Draw `fig` as `{stem}.svg` and `{stem}.png` in `out_dir`.
pub(crate) fn draw_both(fig: &Figure, out_dir: &Path, stem: &str) -> Result<Vec<PathBuf>, String> {
    let svg = out_dir.join(format!("{stem}.svg"));
    render(
        SVGBackend::new(&svg, (WIDTH, HEIGHT)).into_drawing_area(),
        fig,
    )
    .map_err(|e| format!("{}: {e}", svg.display()))?;
    let png = out_dir.join(format!("{stem}.png"));
    render(
        BitMapBackend::new(&png, (WIDTH, HEIGHT)).into_drawing_area(),
        fig,
    )
    .map_err(|e| format!("{}: {e}", png.display()))?;
    Ok(vec![svg, png])
}

fn points(fig: &Figure) -> impl Iterator<Item = &super::Pt> {
    fig.lines.iter().flat_map(|l| l.segments.iter().flatten())
}

fn x_range(fig: &Figure) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points(fig).filter(|p| p.x.is_finite() && (!fig.x_log || p.x > 0.0)) {
        lo = lo.min(p.x);
        hi = hi.max(p.x);
    }
    if fig.x_log {
        if !lo.is_finite() {
            return (0.1, 100.0);
        }
        (lo / 1.4, hi * 1.4)
    } else {
        if !lo.is_finite() {
            return (0.0, 1.0);
        }
        if hi - lo < 1e-9 {
            return (lo - 1.0, hi + 1.0);
        }
        (lo, hi)
    }
}

/// The y range and whether it is logarithmic (when the data span more than a factor of 10).
fn y_range(fig: &Figure) -> (f64, f64, bool) {
    let mut vals: Vec<f64> = points(fig)
        .flat_map(|p| [p.lo, p.mean, p.hi])
        .filter(|v| v.is_finite())
        .collect();
    for &(y, _) in &fig.hlines {
        if y.is_finite() {
            vals.push(y);
        }
    }
    if vals.is_empty() {
        return (0.0, 1.0, false);
    }
    let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let means: Vec<f64> = points(fig)
        .map(|p| p.mean)
        .chain(fig.hlines.iter().map(|h| h.0))
        .filter(|v| v.is_finite())
        .collect();
    let min_mean = means.iter().copied().fold(f64::INFINITY, f64::min);
    if min_mean > 0.0 && hi / min_mean > 10.0 {
        let lo_pos = vals
            .iter()
            .copied()
            .filter(|&v| v > 0.0)
            .fold(f64::INFINITY, f64::min);
        return (lo_pos / 1.15, hi * 1.15, true);
    }
    let span = hi - lo;
    let pad = if span > 0.0 {
        0.06 * span
    } else {
        0.1 * hi.abs().max(1e-3)
    };
    let mut y0 = lo - pad;
    if lo >= 0.0 && y0 < 0.0 {
        y0 = 0.0;
    }
    (y0, hi + pad, false)
}

/// A tick value, rounded to six significant digits so float noise does not show.
fn fmt_tick(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let scale = 10f64.powi(5 - v.abs().log10().floor() as i32);
    format!("{}", (v * scale).round() / scale)
}

fn render<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, fig: &Figure) -> Result<(), String> {
    root.fill(&WHITE).map_err(pe)?;
    let body = root.titled(&fig.title, (FONT, 26)).map_err(pe)?;
    let (w, _) = body.dim_in_pixel();
    let (plot_area, legend_area) = body.split_horizontally(w.saturating_sub(LEGEND_W));
    let xr = x_range(fig);
    let (y0, y1, y_log) = y_range(fig);
    let yr = (y0, y1);
    match (fig.x_log, y_log) {
        (false, false) => draw_plot(&plot_area, fig, xr.0..xr.1, y0..y1, xr, yr, y_log)?,
        (false, true) => draw_plot(
            &plot_area,
            fig,
            xr.0..xr.1,
            (y0..y1).log_scale(),
            xr,
            yr,
            y_log,
        )?,
        (true, false) => draw_plot(
            &plot_area,
            fig,
            (xr.0..xr.1).log_scale(),
            y0..y1,
            xr,
            yr,
            y_log,
        )?,
        (true, true) => draw_plot(
            &plot_area,
            fig,
            (xr.0..xr.1).log_scale(),
            (y0..y1).log_scale(),
            xr,
            yr,
            y_log,
        )?,
    }
    draw_legend(&legend_area, fig)?;
    root.present().map_err(pe)
}

/// Draw a method's marker (circle, triangle, square by method) centred at `c`.
fn marker<DB: DrawingBackend, C: Copy>(
    area: &DrawingArea<DB, impl CoordTranslate<From = C>>,
    c: C,
    m: usize,
    size: i32,
) -> Result<(), String> {
    let style = color(m).filled();
    match m % 3 {
        0 => area.draw(&Circle::new(c, size, style)).map_err(pe),
        1 => area
            .draw(&TriangleMarker::new(c, size + 2, style))
            .map_err(pe),
        _ => area
            .draw(&(EmptyElement::at(c) + Rectangle::new([(-size, -size), (size, size)], style)))
            .map_err(pe),
    }
}

fn draw_plot<DB, XS, YS>(
    area: &DrawingArea<DB, Shift>,
    fig: &Figure,
    xs: XS,
    ys: YS,
    xr: (f64, f64),
    yr: (f64, f64),
    y_log: bool,
) -> Result<(), String>
where
    DB: DrawingBackend,
    XS: AsRangedCoord<Value = f64>,
    YS: AsRangedCoord<Value = f64>,
    XS::CoordDescType: ValueFormatter<f64>,
    YS::CoordDescType: ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(area)
        .margin(14)
        .margin_right(24)
        .x_label_area_size(62)
        .y_label_area_size(88)
        .build_cartesian_2d(xs, ys)
        .map_err(pe)?;
    let xfmt = |v: &f64| {
        if fig.x_percent {
            fmt_percent(*v)
        } else {
            fmt_tick(*v)
        }
    };
    // On a log axis the ticks fall at every 1..9 x 10^k; label only 1, 2 and 5 x 10^k.
    // plotters gives 10^k twice (end of one decade, start of the next): label it once.
    let last_label = std::cell::Cell::new(f64::NAN);
    let yfmt = |v: &f64| {
        if y_log && *v > 0.0 {
            if ((v - last_label.get()) / v).abs() < 1e-9 {
                return String::new();
            }
            last_label.set(*v);
            let mantissa = (v / 10f64.powf(v.log10().floor())).round();
            if ![1.0, 2.0, 5.0, 10.0].contains(&mantissa) {
                return String::new();
            }
        }
        fmt_tick(*v)
    };
    chart
        .configure_mesh()
        .x_desc(fig.x_label)
        .y_desc(fig.y_label)
        .axis_desc_style((FONT, 20))
        .label_style((FONT, 18))
        .x_label_formatter(&xfmt)
        .y_label_formatter(&yfmt)
        .x_labels(10)
        .y_labels(if y_log { 30 } else { 8 })
        .light_line_style(RGBColor(0, 0, 0).mix(0.04))
        .bold_line_style(RGBColor(0, 0, 0).mix(0.12))
        .draw()
        .map_err(pe)?;
    let clamp = |y: f64| y.clamp(yr.0, yr.1);

    // Bands first, so that every line is drawn over every band.
    for line in &fig.lines {
        let band = color(line.style).mix(BAND_ALPHA).filled();
        for seg in &line.segments {
            if !seg.iter().any(|p| p.hi > p.lo) {
                continue;
            }
            if seg.len() == 1 {
                let p = seg[0];
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(p.x, clamp(p.lo)), (p.x, clamp(p.hi))],
                        color(line.style).mix(0.5).stroke_width(6),
                    )))
                    .map_err(pe)?;
                continue;
            }
            let poly: Vec<(f64, f64)> = seg
                .iter()
                .map(|p| (p.x, clamp(p.hi)))
                .chain(seg.iter().rev().map(|p| (p.x, clamp(p.lo))))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(poly, band)))
                .map_err(pe)?;
        }
    }
    for (k, (y, _)) in fig.hlines.iter().enumerate() {
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                vec![(xr.0, *y), (xr.1, *y)],
                12,
                7,
                REF_COLORS[k % REF_COLORS.len()].stroke_width(2),
            )))
            .map_err(pe)?;
    }
    for line in &fig.lines {
        let c = color(line.style);
        for seg in &line.segments {
            chart
                .draw_series(LineSeries::new(
                    seg.iter().map(|p| (p.x, p.mean)),
                    c.stroke_width(3),
                ))
                .map_err(pe)?;
            if fig.markers {
                for p in seg {
                    marker(chart.plotting_area(), (p.x, p.mean), line.style, 6)?;
                }
            } else if seg.len() == 1 {
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (seg[0].x, seg[0].mean),
                        4,
                        c.filled(),
                    )))
                    .map_err(pe)?;
            }
        }
    }
    if fig.lines.iter().all(|l| l.segments.is_empty()) {
        let (w, h) = chart.plotting_area().dim_in_pixel();
        let style =
            TextStyle::from((FONT, 22).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
        chart
            .plotting_area()
            .strip_coord_spec()
            .draw(&Text::new(
                "no finite values to plot",
                (w as i32 / 2, h as i32 / 2),
                style,
            ))
            .map_err(pe)?;
    }
    Ok(())
}

/// Greedy word wrap to about `width` characters.
fn wrap(s: &str, width: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for word in s.split_whitespace() {
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > width {
            out.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    fig: &Figure,
) -> Result<(), String> {
    let label = TextStyle::from((FONT, 18).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    let small = TextStyle::from((FONT, 15).into_font()).color(&RGBColor(60, 60, 60));
    let (x0, x1, xt) = (12, 62, 74);
    let mut y = 40;
    for line in &fig.lines {
        let c = color(line.style);
        if line.segments.iter().flatten().any(|p| p.hi > p.lo) {
            area.draw(&Rectangle::new(
                [(x0, y - 10), (x1, y + 10)],
                c.mix(BAND_ALPHA).filled(),
            ))
            .map_err(pe)?;
        }
        area.draw(&PathElement::new(vec![(x0, y), (x1, y)], c.stroke_width(3)))
            .map_err(pe)?;
        if fig.markers {
            marker(area, ((x0 + x1) / 2, y), line.style, 6)?;
        }
        area.draw(&Text::new(line.label.clone(), (xt, y), label.clone()))
            .map_err(pe)?;
        y += 34;
    }
    for (k, (_, l)) in fig.hlines.iter().enumerate() {
        area.draw(&DashedPathElement::new(
            vec![(x0, y), (x1, y)],
            12,
            7,
            REF_COLORS[k % REF_COLORS.len()].stroke_width(2),
        ))
        .map_err(pe)?;
        let mut lines = wrap(l, 34).into_iter();
        if let Some(first) = lines.next() {
            area.draw(&Text::new(first, (xt, y), label.clone()))
                .map_err(pe)?;
        }
        for more in lines {
            y += 22;
            area.draw(&Text::new(more, (xt, y), label.clone()))
                .map_err(pe)?;
        }
        y += 34;
    }
    y += 6;
    for para in std::iter::once(&fig.band_note).chain(fig.notes.iter()) {
        for l in wrap(para, 40) {
            area.draw(&Text::new(l, (x0, y), small.clone()))
                .map_err(pe)?;
            y += 19;
        }
        y += 8;
    }
    Ok(())
}
