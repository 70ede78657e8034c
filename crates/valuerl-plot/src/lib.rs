//! PNG figures for valuerl: an episode's value curve annotated as in the paper's
//! Figure 3 (subgoal boundaries and MOR midpoints, error segments with the
//! reference `v_ref` and the deficit `delta`), a generic line chart for traces
//! (e.g. the gate of the residual adapter), and contact sheets of RGB frames
//! with captions and highlight borders.
//!
//! The crate draws what it is given: it knows nothing about datasets on disk,
//! tensors, models or the command line. Value-curve annotations are computed by
//! `valuerl-metrics`, so figures and reported numbers cannot disagree. Text is
//! rendered with an embedded DejaVu Sans (see `assets/LICENSE-DejaVu.txt`), so
//! figures look the same on machines without fonts. Every figure is written
//! atomically (temporary file in the same directory, then rename) and every
//! error names the output path.

mod chart;
mod color;
mod contact_sheet;
mod error;
mod font;
mod output;
mod value_curve;

pub use chart::{
    line_chart_png, Annotation, Band, LegendPosition, LineChart, Series, SeriesStyle, ShadedRange,
    VerticalLine,
};
pub use color::Rgb;
pub use contact_sheet::{contact_sheet_png, ContactSheet, FrameImage, Tile};
pub use error::PlotError;
pub use output::{write_rgb_png, MAX_SIDE};
pub use value_curve::{value_curve_png, ValueCurveFigure};
