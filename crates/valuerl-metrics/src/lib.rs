//! Value-reliability metrics for learned robot value functions (paper section 3.4):
//! the Midpoint Ordering Rate (MOR) for global task progress, Bump Ratio and Bump
//! Magnitude for local fluency on successful episodes, Error Sensitivity and Error
//! Slope for temporal error discrimination, and peers' metrics (GVL's Value-Order
//! Correlation in Spearman and Pearson form, Kendall tau-b of the last value
//! against outcome, success AUROC), plus a Wilson interval for success rates.
//!
//! The crate is pure numerics on `f64` slices and a small serde input/report
//! format. It must not know about datasets on disk (LeRobot, parquet, video),
//! models, tensors, plotting or the command line: callers turn whatever they
//! have into a [`MetricsInput`] of per-episode value sequences with annotations.
//! Library code never panics on user input; undefined metrics are `None`
//! (JSON `null`), never NaN. Every value-unit metric has a `_frames` twin equal
//! to it times `T_max`. Definitions, conventions and units are in `docs/metrics.md`.

mod error;
mod fluency;
mod input;
mod params;
mod progress;
mod report;
mod savgol;
mod segments;
mod stats;

pub use error::MetricsError;
pub use fluency::{bump_magnitude, bump_ratio};
pub use input::{EpisodeValues, MetricsInput};
pub use params::{
    MetricParams, Smoothing, VRef, DEFAULT_EPS_V, DEFAULT_EXTRAPOLATE_WINDOW, DEFAULT_SAVGOL_ORDER,
    DEFAULT_SAVGOL_WINDOW, DEFAULT_T_MAX,
};
pub use progress::{midpoints, mor, stage_voc, Midpoint, STAGE_VOC_MIN_FRAMES};
pub use report::{
    analyze_episode, compute, format_table, EpisodeAnalysis, EpisodeReport, MetricsReport,
    SegmentReport, Z_95,
};
pub use savgol::{savgol_filter, smooth};
pub use segments::{analyze_error_segment, ReferenceUsed, SegmentAnalysis};
pub use stats::{
    auroc, average_ranks, kendall_tau_b, least_squares_line, least_squares_slope, mean,
    mean_normal_interval, pearson, spearman, wilson_interval,
};

/// Value-Order Correlation (GVL) of one curve: Spearman rank correlation of
/// `v_t` with `t` (average ranks for ties); `None` for constant curves or `T < 2`.
pub fn voc_spearman(values: &[f64]) -> Option<f64> {
    let t: Vec<f64> = (0..values.len()).map(|i| i as f64).collect();
    spearman(&t, values)
}

/// Pearson variant of [`voc_spearman`]: linear correlation of `v_t` with `t`.
pub fn voc_pearson(values: &[f64]) -> Option<f64> {
    let t: Vec<f64> = (0..values.len()).map(|i| i as f64).collect();
    pearson(&t, values)
}
