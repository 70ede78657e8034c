//! An episode's value curve with subgoals, midpoints, error segments, `v_ref` and the deficit.

use std::path::Path;

use valuerl_metrics::{
    analyze_episode, EpisodeAnalysis, EpisodeValues, MetricParams, ReferenceUsed,
};

use crate::chart::{
    render, Annotation, Band, LegendPosition, LineChart, Series, SeriesStyle, ShadedRange,
    VerticalLine,
};
use crate::output::write_rgb_png;
use crate::{PlotError, Rgb};

/// Everything a value-curve figure shows (as the paper's Figure 3): the value
/// curve, an optional second curve, subgoal boundaries with stage names and the
/// MOR midpoints, error segments shaded with their reference `v_ref` and the
/// deficit `delta = v_ref - v~` between it and the smoothed curve.
///
/// Midpoints, `v~`, `v_ref` and `delta` come from
/// [`valuerl_metrics::analyze_episode`], so the figure shows exactly what the
/// metrics computed.
#[derive(Debug, Clone, PartialEq)]
pub struct ValueCurveFigure {
    /// Title above the plot.
    pub title: String,
    /// The value per frame.
    pub values: Vec<f64>,
    /// Legend name of the value curve.
    pub values_name: String,
    /// An optional second curve (name, value per frame), e.g. the ground truth.
    pub secondary: Option<(String, Vec<f64>)>,
    /// Draw the smoothed curve `v~` (dashed) as well.
    pub show_smoothed: bool,
    /// Mark the subgoal midpoints used by MOR.
    pub show_midpoints: bool,
    /// Subgoal start frames (same convention as the metrics: `b_0` first, `T` implied).
    pub subgoal_boundaries: Vec<usize>,
    /// Stage names, one per boundary (or empty: "stage 1", "stage 2", ...).
    pub subgoal_names: Vec<String>,
    /// Error segments `[start, end)`.
    pub error_segments: Vec<[usize; 2]>,
    /// Smoothing, reference and `T_max` for the segment analysis.
    pub params: MetricParams,
    /// Image size in pixels.
    pub size: (u32, u32),
}

impl ValueCurveFigure {
    /// A 1200x560 figure of one curve with default metric parameters and no annotations.
    pub fn new(title: impl Into<String>, values: Vec<f64>) -> Self {
        ValueCurveFigure {
            title: title.into(),
            values,
            values_name: "predicted value".to_string(),
            secondary: None,
            show_smoothed: true,
            show_midpoints: true,
            subgoal_boundaries: Vec::new(),
            subgoal_names: Vec::new(),
            error_segments: Vec::new(),
            params: MetricParams::default(),
            size: (1200, 560),
        }
    }

    /// A figure of one metrics-input episode with its annotations.
    pub fn from_episode(
        title: impl Into<String>,
        ep: &EpisodeValues,
        params: &MetricParams,
    ) -> Self {
        let mut f = ValueCurveFigure::new(title, ep.values.clone());
        f.subgoal_boundaries = ep.subgoal_boundaries.clone();
        f.subgoal_names = ep.subgoal_names.clone();
        f.error_segments = ep.error_segments.clone();
        f.params = *params;
        f
    }

    fn episode(&self) -> EpisodeValues {
        let mut ep = EpisodeValues::new(self.values.clone(), true);
        ep.subgoal_boundaries = self.subgoal_boundaries.clone();
        ep.subgoal_names = self.subgoal_names.clone();
        ep.error_segments = self.error_segments.clone();
        ep
    }

    /// The metrics analysis the figure draws (midpoints, `v~`, per-segment `v_ref` and `delta`).
    pub fn analysis(&self) -> Result<EpisodeAnalysis, valuerl_metrics::MetricsError> {
        analyze_episode(&self.episode(), 0, &self.params)
    }

    /// Builds the line chart this figure is drawn as (useful to add elements before drawing).
    pub fn to_chart(&self, path: &Path) -> Result<LineChart, PlotError> {
        let a = self.analysis().map_err(|source| PlotError::Metrics {
            path: path.to_path_buf(),
            source,
        })?;
        if let Some((name, s)) = &self.secondary {
            if s.len() != self.values.len() {
                return Err(PlotError::InvalidFigure {
                    path: path.to_path_buf(),
                    reason: format!(
                        "second curve {name:?} has {} frames, the value curve {}",
                        s.len(),
                        self.values.len()
                    ),
                });
            }
        }
        let t_max = f64::from(self.params.t_max);
        let mut c = LineChart::new(self.title.clone(), "frame", "value");
        c.size = self.size;
        c.legend = LegendPosition::Outside;
        let n = self.values.len();
        c.x_range = Some((0.0, (n.max(2) - 1) as f64));

        for (j, &b) in self.subgoal_boundaries.iter().enumerate() {
            let name = self
                .subgoal_names
                .get(j)
                .cloned()
                .unwrap_or_else(|| format!("stage {}", j + 1));
            c.vlines.push(VerticalLine {
                x: b as f64,
                label: Some(name),
                color: Some(Rgb(90, 90, 90)),
            });
        }
        for &[s, e] in &self.error_segments {
            c.shaded.push(ShadedRange {
                start: s as f64,
                end: e as f64,
                label: Some("error segment".to_string()),
                color: Some(Rgb::RED),
            });
        }

        // The second curve goes first so the value curve is drawn over it.
        if let Some((name, s)) = &self.secondary {
            c.series
                .push(Series::from_values(name.clone(), s).with_color(Rgb::GREEN));
        }
        c.series.push(
            Series::from_values(self.values_name.clone(), &self.values).with_color(Rgb::BLUE),
        );
        if self.show_smoothed {
            let mut s =
                Series::from_values(format!("smoothed ({})", self.params.smoothing), &a.smoothed)
                    .with_color(Rgb(110, 110, 110))
                    .with_style(SeriesStyle::Dashed);
            s.width = 1;
            c.series.push(s);
        }

        for (k, seg) in a.segments.iter().enumerate() {
            let xs = seg.start..seg.end;
            let upper: Vec<(f64, f64)> = xs
                .clone()
                .zip(&seg.reference)
                .map(|(i, &r)| (i as f64, r))
                .collect();
            let lower: Vec<(f64, f64)> = xs
                .clone()
                .zip(&seg.smoothed)
                .map(|(i, &v)| (i as f64, v))
                .collect();
            c.bands.push(Band {
                name: "deficit δ = v_ref − smoothed".to_string(),
                upper: upper.clone(),
                lower,
                color: Rgb::ORANGE,
            });
            // v_ref, extended back over the fitted window for extrapolation.
            let ref_name = match seg.reference_used {
                ReferenceUsed::Nominal => "v_ref (nominal progress)".to_string(),
                ReferenceUsed::Extrapolate => "v_ref (extrapolated)".to_string(),
            };
            let mut ref_pts = Vec::new();
            if let (Some(fs), Some(&r0), Some(&r1)) =
                (seg.fit_start, seg.reference.first(), seg.reference.get(1))
            {
                // the reference is a line: extend it with its own slope
                let b = r1 - r0;
                ref_pts
                    .extend((fs..seg.start).map(|i| (i as f64, r0 - b * (seg.start - i) as f64)));
            }
            ref_pts.extend(upper);
            let mut rs = Series::line(if k == 0 { ref_name } else { String::new() }, ref_pts)
                .with_color(Rgb::PURPLE)
                .with_style(SeriesStyle::Dashed);
            rs.width = 2;
            c.series.push(rs);
            // The peak deficit S as a vertical red bar.
            if let Some((imax, _)) = seg
                .delta
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.total_cmp(y.1))
            {
                let x = (seg.start + imax) as f64;
                let mut sb = Series::line(
                    if k == 0 {
                        "S = max δ".to_string()
                    } else {
                        String::new()
                    },
                    vec![(x, seg.smoothed[imax]), (x, seg.reference[imax])],
                )
                .with_color(Rgb::RED);
                sb.width = 3;
                c.series.push(sb);
                let top = seg
                    .reference
                    .iter()
                    .chain(&seg.smoothed)
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max);
                c.annotations.push(Annotation {
                    x: seg.start as f64,
                    y: top + 0.08,
                    text: format!(
                        "S={:.1} fr, slope={:.2}",
                        seg.sensitivity * t_max,
                        seg.slope * t_max
                    ),
                    color: Rgb::RED,
                });
            }
        }

        if self.show_midpoints && !a.midpoints.is_empty() {
            let name = match a.report.mor {
                Some(m) => format!("subgoal midpoints (MOR {:.0}%)", m * 100.0),
                None => "subgoal midpoints".to_string(),
            };
            let mut ms = Series::line(
                name,
                a.midpoints
                    .iter()
                    .map(|m| (m.frame as f64, m.value))
                    .collect(),
            )
            .with_color(Rgb::BLACK)
            .with_style(SeriesStyle::Markers);
            ms.width = 5;
            c.series.push(ms);
        }

        // y range: include [0, 1] and leave headroom at the top for stage names and notes.
        let all = c
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .filter(|y| y.is_finite());
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for y in all {
            lo = lo.min(y);
            hi = hi.max(y);
        }
        let span = hi - lo;
        c.y_range = Some((lo - 0.03 * span, hi + 0.14 * span));
        Ok(c)
    }
}

/// Draws a [`ValueCurveFigure`] and writes it as a PNG at `path` (atomically).
///
/// Errors (naming `path`) when the annotations are invalid for the curve (the
/// metrics' validation message is included), the second curve has another
/// length, or the file cannot be written.
pub fn value_curve_png(path: &Path, fig: &ValueCurveFigure) -> Result<(), PlotError> {
    let chart = fig.to_chart(path)?;
    let buf = render(path, &chart)?;
    write_rgb_png(path, chart.size.0, chart.size.1, &buf)
}
