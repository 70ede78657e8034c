//! Generic line charts: named series, shaded x-ranges, vertical markers, bands.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::font::{ensure_font, FAMILY};
use crate::output::{write_rgb_png, MAX_SIDE};
use crate::{PlotError, Rgb};

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SeriesStyle {
    /// A solid polyline.
    #[default]
    Line,
    /// A dashed polyline.
    Dashed,
    /// Filled circles only, no line.
    Markers,
}

/// One named series of `(x, y)` points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry; an empty name leaves the series out of the legend.
    pub name: String,
    /// The points, drawn in order. Non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// Colour; `None` takes the next palette colour.
    pub color: Option<Rgb>,
    /// Line or marker style.
    pub style: SeriesStyle,
    /// Line width or marker radius in pixels (0 means the default: 2 px lines, 4 px markers).
    pub width: u32,
    /// Error bars `(x, low, high)`, drawn as capped vertical lines in the series' colour.
    pub errors: Vec<(f64, f64, f64)>,
}

impl Series {
    /// A solid line with a palette colour.
    pub fn line(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            name: name.into(),
            points,
            color: None,
            style: SeriesStyle::Line,
            width: 0,
            errors: Vec::new(),
        }
    }

    /// A series from `y` values at `x = 0, 1, 2, ...`.
    pub fn from_values(name: impl Into<String>, ys: &[f64]) -> Self {
        Series::line(
            name,
            ys.iter().enumerate().map(|(i, &y)| (i as f64, y)).collect(),
        )
    }

    /// The same series with a fixed colour.
    pub fn with_color(mut self, c: Rgb) -> Self {
        self.color = Some(c);
        self
    }

    /// The same series with another style.
    pub fn with_style(mut self, s: SeriesStyle) -> Self {
        self.style = s;
        self
    }

    /// Its colour as series `i` of a chart: its own, else the palette's `i`-th.
    pub(crate) fn color_at(&self, i: usize) -> Rgb {
        self.color.unwrap_or_else(|| Rgb::palette(i))
    }

    /// The same series with error bars `(x, low, high)`.
    pub fn with_errors(mut self, errors: Vec<(f64, f64, f64)>) -> Self {
        self.errors = errors;
        self
    }
}

/// A shaded range `[start, end)` along x across the whole plot height.
#[derive(Debug, Clone, PartialEq)]
pub struct ShadedRange {
    /// Left edge (x units).
    pub start: f64,
    /// Right edge (x units).
    pub end: f64,
    /// Legend entry; ranges sharing a label share one legend entry.
    pub label: Option<String>,
    /// Colour (drawn at 18 % opacity); `None` means red.
    pub color: Option<Rgb>,
}

/// A vertical line at `x` with an optional text at the top of the plot.
#[derive(Debug, Clone, PartialEq)]
pub struct VerticalLine {
    /// Position (x units).
    pub x: f64,
    /// Text drawn at the top, just right of the line.
    pub label: Option<String>,
    /// Colour; `None` means grey.
    pub color: Option<Rgb>,
}

/// A filled area between two curves (e.g. the value deficit between `v_ref` and `v~`).
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// Legend entry; bands sharing a name share one legend entry; empty means none.
    pub name: String,
    /// Upper (or first) curve.
    pub upper: Vec<(f64, f64)>,
    /// Lower (or second) curve, same x positions in the same order.
    pub lower: Vec<(f64, f64)>,
    /// Colour (drawn at 35 % opacity).
    pub color: Rgb,
}

/// A text placed at a data coordinate (its top-left corner).
#[derive(Debug, Clone, PartialEq)]
pub struct Annotation {
    /// x (data units).
    pub x: f64,
    /// y (data units).
    pub y: f64,
    /// The text.
    pub text: String,
    /// Colour.
    pub color: Rgb,
}

/// Where the legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LegendPosition {
    /// Top left corner.
    UpperLeft,
    /// Top right corner.
    UpperRight,
    /// Bottom left corner.
    LowerLeft,
    /// Bottom right corner.
    #[default]
    LowerRight,
    /// To the right of the plot, off the data.
    Outside,
    /// No legend.
    Hidden,
}

/// A complete line chart.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// x axis label.
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// The series, drawn in order over the shading.
    pub series: Vec<Series>,
    /// Shaded x-ranges, drawn first.
    pub shaded: Vec<ShadedRange>,
    /// Vertical lines.
    pub vlines: Vec<VerticalLine>,
    /// Filled bands between curves.
    pub bands: Vec<Band>,
    /// Texts at data coordinates.
    pub annotations: Vec<Annotation>,
    /// Fixed x range; `None` fits the data.
    pub x_range: Option<(f64, f64)>,
    /// Fixed y range; `None` fits the data with 5 % padding.
    pub y_range: Option<(f64, f64)>,
    /// Image size in pixels (width, height).
    pub size: (u32, u32),
    /// Legend placement.
    pub legend: LegendPosition,
    /// x ticks only at whole numbers (rounds, counts), labelled without decimals.
    pub integer_x: bool,
}

impl LineChart {
    /// An empty 1000x500 chart with a title and axis labels.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            shaded: Vec::new(),
            vlines: Vec::new(),
            bands: Vec::new(),
            annotations: Vec::new(),
            x_range: None,
            y_range: None,
            size: (1000, 500),
            legend: LegendPosition::default(),
            integer_x: false,
        }
    }
}

fn finite(p: &(f64, f64)) -> bool {
    p.0.is_finite() && p.1.is_finite()
}

fn span(mut lo: f64, mut hi: f64, pad: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        lo -= 0.5;
        hi += 0.5;
    }
    let d = (hi - lo) * pad;
    (lo - d, hi + d)
}

/// The axis ranges a chart will use.
pub(crate) fn ranges(chart: &LineChart) -> (f64, f64, f64, f64) {
    let bars: Vec<(f64, f64)> = chart
        .series
        .iter()
        .flat_map(|s| s.errors.iter())
        .flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)])
        .collect();
    let pts = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter())
        .chain(
            chart
                .bands
                .iter()
                .flat_map(|b| b.upper.iter().chain(b.lower.iter())),
        )
        .chain(bars.iter())
        .filter(|p| finite(p));
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    for r in &chart.shaded {
        if r.start.is_finite() && r.end.is_finite() {
            x0 = x0.min(r.start);
            x1 = x1.max(r.end);
        }
    }
    for v in chart.vlines.iter().filter(|v| v.x.is_finite()) {
        x0 = x0.min(v.x);
        x1 = x1.max(v.x);
    }
    let (x0, x1) = match chart.x_range {
        Some((a, b)) if a.is_finite() && b.is_finite() && b > a => (a, b),
        _ => span(x0, x1, 0.0),
    };
    let (y0, y1) = match chart.y_range {
        Some((a, b)) if a.is_finite() && b.is_finite() && b > a => (a, b),
        _ => span(y0, y1, 0.05),
    };
    (x0, x1, y0, y1)
}

fn draw_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Decimals for tick labels over an axis spanning `span` (0 for frame counts).
fn axis_decimals(span: f64) -> usize {
    if span >= 20.0 {
        0
    } else if span >= 2.0 {
        1
    } else if span >= 0.2 {
        2
    } else {
        4
    }
}

/// Checks a figure size and returns a white RGB buffer for it.
pub(crate) fn canvas(path: &Path, size: (u32, u32)) -> Result<Vec<u8>, PlotError> {
    let (w, h) = size;
    if w < 100 || h < 100 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(PlotError::InvalidFigure {
            path: path.to_path_buf(),
            reason: format!("figure size {w}x{h} is outside 100..={MAX_SIDE} pixels per side"),
        });
    }
    Ok(vec![255u8; w as usize * h as usize * 3])
}

/// Renders a chart into an RGB buffer of `chart.size`.
pub(crate) fn render(path: &Path, chart: &LineChart) -> Result<Vec<u8>, PlotError> {
    ensure_font(path)?;
    let mut buf = canvas(path, chart.size)?;
    if chart.series.iter().all(|s| !s.points.iter().any(finite)) && chart.bands.is_empty() {
        return Err(PlotError::InvalidFigure {
            path: path.to_path_buf(),
            reason: "the chart has no finite data point".to_string(),
        });
    }
    {
        let root = BitMapBackend::with_buffer(&mut buf, chart.size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(path))?;
        if chart.legend == LegendPosition::Outside {
            let (plot, legend) =
                root.split_horizontally(chart.size.0.saturating_sub(outside_legend_width(chart)));
            draw_chart(path, &plot, chart)?;
            draw_outside_legend(path, &legend, chart)?;
        } else {
            draw_chart(path, &root, chart)?;
        }
        root.present().map_err(draw_err(path))?;
    }
    Ok(buf)
}

/// Width of a 13 px label character, an upper bound for the bundled font (pixels).
const LABEL_CHAR_PX: i32 = 7;
/// Height of a row of vertical-line labels (pixels).
const LABEL_ROW_PX: i32 = 15;

/// Width of the legend column of [`LegendPosition::Outside`]: its longest entry, at most a
/// third of the figure (pixels).
fn outside_legend_width(chart: &LineChart) -> u32 {
    let chars = legend_entries(chart)
        .iter()
        .map(|(n, _, _)| n.chars().count())
        .max()
        .unwrap_or(0) as u32;
    (40 + 8 * chars).min(chart.size.0 / 3)
}

/// The chart's legend entries in drawing order: `(name, colour, kind)` with kind 0 a line,
/// 1 a marker, 2 a filled patch.
fn legend_entries(chart: &LineChart) -> Vec<(String, RGBColor, u8)> {
    let mut out: Vec<(String, RGBColor, u8)> = Vec::new();
    let mut push = |name: &str, color: RGBColor, kind: u8| {
        if !name.is_empty() && !out.iter().any(|(n, _, _)| n == name) {
            out.push((name.to_string(), color, kind));
        }
    };
    for r in &chart.shaded {
        if let Some(l) = &r.label {
            push(l, r.color.unwrap_or(Rgb::RED).into(), 2);
        }
    }
    for b in &chart.bands {
        push(&b.name, b.color.into(), 2);
    }
    for (i, s) in chart.series.iter().enumerate() {
        let kind = u8::from(s.style == SeriesStyle::Markers);
        push(&s.name, s.color_at(i).into(), kind);
    }
    out
}

/// The legend of [`LegendPosition::Outside`], one entry per row down the right column.
fn draw_outside_legend(
    path: &Path,
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    chart: &LineChart,
) -> Result<(), PlotError> {
    let e = draw_err(path);
    for (k, (name, color, kind)) in legend_entries(chart).into_iter().enumerate() {
        let y = 60 + 22 * k as i32;
        match kind {
            0 => area.draw(&PathElement::new(
                vec![(4, y), (24, y)],
                color.stroke_width(2),
            )),
            1 => area.draw(&Circle::new((14, y), 4, color.filled())),
            _ => area.draw(&Rectangle::new(
                [(4, y - 6), (24, y + 6)],
                color.mix(0.4).filled(),
            )),
        }
        .map_err(&e)?;
        area.draw(&Text::new(name, (30, y - 8), (FAMILY, 14).into_font()))
            .map_err(&e)?;
    }
    Ok(())
}

fn draw_chart(
    path: &Path,
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    chart: &LineChart,
) -> Result<(), PlotError> {
    let (x0, x1, y0, y1) = ranges(chart);
    let e = draw_err(path);
    let mut cc = ChartBuilder::on(root)
        .caption(&chart.title, (FAMILY, 22))
        .margin(14)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(&e)?;
    let integer_x = chart.integer_x && x1 - x0 <= 20.0;
    let x_decimals = if integer_x { 0 } else { axis_decimals(x1 - x0) };
    let y_decimals = axis_decimals(y1 - y0);
    let fx = move |v: &f64| format!("{:.*}", x_decimals, v);
    let fy = move |v: &f64| format!("{:.*}", y_decimals, v);
    // At most one tick per whole number: the tick finder then picks a whole-number step.
    let x_ticks = if integer_x {
        (x1.floor() - x0.ceil()).max(0.0) as usize + 1
    } else {
        10
    };
    cc.configure_mesh()
        .x_labels(x_ticks)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .light_line_style(RGBColor(238, 238, 238))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(&e)?;

    // Shaded ranges, grouped by label so each label has one legend entry.
    let mut labels: Vec<Option<&String>> = Vec::new();
    for r in &chart.shaded {
        if !labels.contains(&r.label.as_ref()) {
            labels.push(r.label.as_ref());
        }
    }
    for label in labels {
        let group: Vec<&ShadedRange> = chart
            .shaded
            .iter()
            .filter(|r| r.label.as_ref() == label)
            .collect();
        let color: RGBColor = group
            .first()
            .and_then(|r| r.color)
            .unwrap_or(Rgb::RED)
            .into();
        let anno = cc
            .draw_series(
                group
                    .iter()
                    .filter(|r| r.start.is_finite() && r.end.is_finite())
                    .map(|r| {
                        Rectangle::new([(r.start, y0), (r.end, y1)], color.mix(0.18).filled())
                    }),
            )
            .map_err(&e)?;
        if let Some(l) = label {
            anno.label(l.as_str()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 6), (x + 18, y + 6)], color.mix(0.35).filled())
            });
        }
    }

    // Bands.
    let mut band_names: Vec<&str> = Vec::new();
    for b in &chart.bands {
        let color: RGBColor = b.color.into();
        let mut poly: Vec<(f64, f64)> = b.upper.iter().copied().filter(finite).collect();
        poly.extend(b.lower.iter().rev().copied().filter(finite));
        if poly.len() < 3 {
            continue;
        }
        let anno = cc
            .draw_series(std::iter::once(Polygon::new(
                poly,
                color.mix(0.35).filled(),
            )))
            .map_err(&e)?;
        if !b.name.is_empty() && !band_names.contains(&b.name.as_str()) {
            band_names.push(b.name.as_str());
            anno.label(b.name.as_str()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 6), (x + 18, y + 6)], color.mix(0.5).filled())
            });
        }
    }

    // Vertical lines with labels at the top; a label that would run into the previous one
    // on its row goes down a row.
    let mut row_ends: Vec<i32> = Vec::new();
    for v in chart.vlines.iter().filter(|v| v.x.is_finite()) {
        let color: RGBColor = v.color.unwrap_or(Rgb::GREY).into();
        cc.draw_series(std::iter::once(PathElement::new(
            vec![(v.x, y0), (v.x, y1)],
            color.stroke_width(1),
        )))
        .map_err(&e)?;
        if let Some(text) = &v.label {
            let left = cc.backend_coord(&(v.x, y1)).0 + 4;
            let right = left + LABEL_CHAR_PX * text.chars().count() as i32 + 6;
            let row = match row_ends.iter().position(|&end| end < left) {
                Some(r) => r,
                None => {
                    row_ends.push(i32::MIN);
                    row_ends.len() - 1
                }
            };
            row_ends[row] = right;
            let style = TextStyle::from((FAMILY, 13).into_font()).color(&color);
            cc.draw_series(std::iter::once(
                EmptyElement::at((v.x, y1))
                    + Text::new(text.clone(), (4, 4 + LABEL_ROW_PX * row as i32), style),
            ))
            .map_err(&e)?;
        }
    }

    // Series.
    for (i, s) in chart.series.iter().enumerate() {
        let color: RGBColor = s.color_at(i).into();
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(finite).collect();
        let anno = match s.style {
            SeriesStyle::Line => {
                let w = if s.width == 0 { 2 } else { s.width };
                cc.draw_series(LineSeries::new(pts, color.stroke_width(w)))
                    .map_err(&e)?
            }
            SeriesStyle::Dashed => {
                let w = if s.width == 0 { 2 } else { s.width };
                cc.draw_series(DashedLineSeries::new(pts, 7, 5, color.stroke_width(w)))
                    .map_err(&e)?
            }
            SeriesStyle::Markers => {
                let r = if s.width == 0 { 4 } else { s.width };
                cc.draw_series(pts.into_iter().map(|p| Circle::new(p, r, color.filled())))
                    .map_err(&e)?
            }
        };
        if !s.name.is_empty() {
            let style = s.style;
            anno.label(s.name.as_str()).legend(
                move |(x, y)| -> DynElement<'static, BitMapBackend<'_>, (i32, i32)> {
                    match style {
                        SeriesStyle::Markers => {
                            Circle::new((x + 9, y), 4, color.filled()).into_dyn()
                        }
                        _ => PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                            .into_dyn(),
                    }
                },
            );
        }
    }

    // Error bars, in their series' colours.
    for (i, s) in chart.series.iter().enumerate() {
        let color: RGBColor = s.color_at(i).into();
        let cap = 0.008 * (x1 - x0);
        for &(x, lo, hi) in s
            .errors
            .iter()
            .filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite())
        {
            let lines = [
                vec![(x, lo), (x, hi)],
                vec![(x - cap, lo), (x + cap, lo)],
                vec![(x - cap, hi), (x + cap, hi)],
            ];
            cc.draw_series(
                lines
                    .into_iter()
                    .map(|l| PathElement::new(l, color.stroke_width(2))),
            )
            .map_err(&e)?;
        }
    }

    // Annotations; one that would overlap an earlier one moves down a row (at most twelve).
    let mut boxes: Vec<(i32, i32, i32)> = Vec::new();
    for a in &chart.annotations {
        if a.x.is_finite() && a.y.is_finite() {
            let (left, top) = cc.backend_coord(&(a.x, a.y));
            let right = left + LABEL_CHAR_PX * a.text.chars().count() as i32;
            let mut row = 0;
            while row < 12
                && boxes.iter().any(|&(l, r, t)| {
                    left < r && l < right && (t - (top + LABEL_ROW_PX * row)).abs() < LABEL_ROW_PX
                })
            {
                row += 1;
            }
            boxes.push((left, right, top + LABEL_ROW_PX * row));
            let color: RGBColor = a.color.into();
            let style = TextStyle::from((FAMILY, 13).into_font()).color(&color);
            cc.draw_series(std::iter::once(
                EmptyElement::at((a.x, a.y))
                    + Text::new(a.text.clone(), (0, LABEL_ROW_PX * row), style),
            ))
            .map_err(&e)?;
        }
    }

    let pos = match chart.legend {
        LegendPosition::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
        LegendPosition::UpperRight => Some(SeriesLabelPosition::UpperRight),
        LegendPosition::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
        LegendPosition::LowerRight => Some(SeriesLabelPosition::LowerRight),
        LegendPosition::Outside | LegendPosition::Hidden => None,
    };
    let has_labels = chart.series.iter().any(|s| !s.name.is_empty())
        || chart.shaded.iter().any(|r| r.label.is_some())
        || chart.bands.iter().any(|b| !b.name.is_empty());
    if let (Some(pos), true) = (pos, has_labels) {
        cc.configure_series_labels()
            .position(pos)
            .background_style(WHITE.mix(0.88))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FAMILY, 14))
            .draw()
            .map_err(&e)?;
    }
    Ok(())
}

/// Draws a [`LineChart`] and writes it as a PNG at `path` (atomically).
///
/// Errors (naming `path`) when the chart has no finite point, its size is
/// outside 100..=16384 pixels per side, or the file cannot be written.
pub fn line_chart_png(path: &Path, chart: &LineChart) -> Result<(), PlotError> {
    let buf = render(path, chart)?;
    write_rgb_png(path, chart.size.0, chart.size.1, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_fit_data_shading_and_lines() {
        let mut c = LineChart::new("t", "x", "y");
        c.series.push(Series::line(
            "a",
            vec![(1.0, 0.0), (3.0, 2.0), (f64::NAN, 9.0)],
        ));
        c.shaded.push(ShadedRange {
            start: 0.0,
            end: 2.0,
            label: None,
            color: None,
        });
        c.vlines.push(VerticalLine {
            x: 5.0,
            label: None,
            color: None,
        });
        // x: data 1..3, shading from 0, line at 5 -> [0, 5]; y: [0, 2] padded by 5 % of 2 = 0.1
        let (x0, x1, y0, y1) = ranges(&c);
        assert_eq!((x0, x1), (0.0, 5.0));
        assert!((y0 + 0.1).abs() < 1e-12 && (y1 - 2.1).abs() < 1e-12);
        // a constant series gets a unit-wide y range around it: [0.5, 1.5] padded by 0.05
        let mut c = LineChart::new("t", "x", "y");
        c.series.push(Series::from_values("a", &[1.0, 1.0]));
        let (_, _, y0, y1) = ranges(&c);
        assert!((y0 - 0.45).abs() < 1e-12 && (y1 - 1.55).abs() < 1e-12);
        c.y_range = Some((0.0, 10.0));
        assert_eq!(ranges(&c).3, 10.0);
        // Error bars count: a bar up to 4 widens [0.45, 1.55] to hold it.
        let mut c = LineChart::new("t", "x", "y");
        c.series
            .push(Series::from_values("a", &[1.0, 1.0]).with_errors(vec![(1.0, 0.5, 4.0)]));
        let (_, _, y0, y1) = ranges(&c);
        assert!(y0 < 0.5 && y1 > 4.0, "{y0} {y1}");
    }

    #[test]
    fn tick_decimals() {
        assert_eq!(axis_decimals(300.0), 0);
        assert_eq!(axis_decimals(5.0), 1);
        assert_eq!(axis_decimals(1.0), 2);
        assert_eq!(axis_decimals(0.01), 4);
    }

    #[test]
    fn too_small_figure_is_refused() {
        let mut c = LineChart::new("t", "x", "y");
        c.series.push(Series::from_values("a", &[1.0, 2.0]));
        c.size = (50, 50);
        let e = render(Path::new("/tmp/x.png"), &c).unwrap_err().to_string();
        assert!(e.contains("/tmp/x.png") && e.contains("50x50"), "{e}");
    }
}
