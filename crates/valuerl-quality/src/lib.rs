//! Action-quality labels for robot demonstrations (Robo-ValueRL section 3.1, "Action
//! Quality Indicator"): from per-episode value curves `v_t` (predicted task progress in
//! `[0, 1]`) it computes `delta_v_t = v_{t+D} - v_t` (`t + D` clamped to the last frame), the
//! released code's score `A_t = T_max * delta_v_t - D` (frames), and a label per frame,
//! 0 = Low, 1 = Medium, 2 = High, either by the paper's margins `delta_+` / `delta_-` or by a
//! global percentile rank over all frames (the paper's `strict` / `soft` presets of section
//! 5.1 and the released code's rule with its human-intervention overrides and run-length
//! downgrade). It also counts labels ([`Histogram`]), grouped by a key such as the operator.
//!
//! The crate is pure numerics on `f64` slices. It must not know about datasets on disk,
//! tensors, models, policies or the command line: callers hand it one `Vec<f64>` of values
//! (and optionally one `Vec<bool>` of intervention flags) per episode. Library code never
//! panics on user input. Rules and presets are described in `docs/quality.md`.

mod config;
mod error;
mod histogram;
mod label;

pub use config::{
    InterventionRule, PercentileRule, Preset, QualityConfig, Rule, UnknownPreset, DEFAULT_T_MAX,
};
pub use error::QualityError;
pub use histogram::{histograms_by_key, Histogram};
pub use label::{
    apply_interventions, downgrade_short_runs, label, score, value_deltas, Labels, Quality,
    Thresholds, SCORE_RESOLUTION,
};
