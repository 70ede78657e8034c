//! Putting the metrics together over a data set: [`compute`], the report, the table.

use serde::{Deserialize, Serialize};

use crate::fluency::{bump_magnitude, bump_ratio};
use crate::input::{EpisodeValues, MetricsInput};
use crate::params::MetricParams;
use crate::progress::{midpoints, mor_from_midpoints, stage_voc, Midpoint, STAGE_VOC_MIN_FRAMES};
use crate::savgol::smooth;
use crate::segments::{analyze_error_segment, ReferenceUsed, SegmentAnalysis};
use crate::stats::{auroc, kendall_tau_b, mean, mean_defined, pearson, spearman, wilson_interval};
use crate::MetricsError;

/// `z` of a two-sided 95 % normal interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// Error-segment numbers of one segment, without the per-frame arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentReport {
    /// Segment start frame (inclusive).
    pub start: usize,
    /// Segment end frame (exclusive).
    pub end: usize,
    /// The reference actually used (`nominal` or `extrapolate`).
    pub reference: ReferenceUsed,
    /// `S = max delta_i`, value units.
    pub error_sensitivity: f64,
    /// `S · T_max`, frames.
    pub error_sensitivity_frames: f64,
    /// Least-squares slope of `delta_i` against `i`, value units per frame.
    pub error_slope: f64,
    /// Slope `· T_max`, frames of deficit per frame.
    pub error_slope_frames: f64,
}

impl SegmentReport {
    fn from_analysis(a: &SegmentAnalysis, t_max: f64) -> Self {
        SegmentReport {
            start: a.start,
            end: a.end,
            reference: a.reference_used,
            error_sensitivity: a.sensitivity,
            error_sensitivity_frames: a.sensitivity * t_max,
            error_slope: a.slope,
            error_slope_frames: a.slope * t_max,
        }
    }
}

/// Metrics of one episode. Bump and VOC numbers are given for every episode
/// with at least two frames, although the data-set values average successful
/// episodes only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    /// Position of the episode in the input (0-based).
    pub index: usize,
    /// The episode's `id` (or `episode_index N`), if it had one.
    pub id: Option<String>,
    /// Whether the episode succeeded.
    pub success: bool,
    /// Number of frames `T`.
    pub n_frames: usize,
    /// Number of subgoal intervals `K`.
    pub n_intervals: usize,
    /// Midpoint Ordering Rate (`null` when `K < 2`), fraction in `[0, 1]`.
    pub mor: Option<f64>,
    /// Bump Ratio, fraction of steps (`null` when `T < 2`).
    pub bump_ratio: Option<f64>,
    /// Bump Magnitude, value units per step.
    pub bump_magnitude: Option<f64>,
    /// Bump Magnitude `· T_max`, frames per step.
    pub bump_magnitude_frames: Option<f64>,
    /// Mean Error Sensitivity of this episode's segments, value units.
    pub error_sensitivity: Option<f64>,
    /// The same in frames.
    pub error_sensitivity_frames: Option<f64>,
    /// Mean Error Slope of this episode's segments, value units per frame.
    pub error_slope: Option<f64>,
    /// The same in frames per frame.
    pub error_slope_frames: Option<f64>,
    /// Spearman correlation of `v_t` with `t` (`null` for constant values or `T < 2`).
    pub voc_spearman: Option<f64>,
    /// Pearson correlation of `v_t` with `t`.
    pub voc_pearson: Option<f64>,
    /// Within-stage VOC ([`crate::stage_voc`], stages of at least
    /// [`crate::STAGE_VOC_MIN_FRAMES`] frames; `null` when no stage has a defined one).
    #[serde(default)]
    pub stage_voc: Option<f64>,
    /// The episode's last value `v_{T-1}` (the score of Kendall tau and AUROC).
    pub last_value: f64,
    /// One entry per error segment.
    pub segments: Vec<SegmentReport>,
}

/// Data-set metrics, serialised with exactly these keys; undefined metrics are `null`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsReport {
    /// The parameters used.
    pub params: MetricParams,
    /// Number of episodes.
    pub n_episodes: usize,
    /// Number of successful episodes.
    pub n_successful: usize,
    /// Number of episodes that contributed to MOR (at least two subgoal intervals).
    pub n_mor_episodes: usize,
    /// Number of error segments over all episodes.
    pub n_error_segments: usize,
    /// Mean per-episode MOR, fraction in `[0, 1]` (the paper prints percent).
    pub mor: Option<f64>,
    /// Mean Bump Ratio over successful episodes.
    pub bump_ratio: Option<f64>,
    /// Mean Bump Magnitude over successful episodes, value units.
    pub bump_magnitude: Option<f64>,
    /// The same in frames (`· T_max`).
    pub bump_magnitude_frames: Option<f64>,
    /// Mean Error Sensitivity over all error segments, value units.
    pub error_sensitivity: Option<f64>,
    /// The same in frames.
    pub error_sensitivity_frames: Option<f64>,
    /// Mean Error Slope over all error segments, value units per frame.
    pub error_slope: Option<f64>,
    /// The same in frames per frame.
    pub error_slope_frames: Option<f64>,
    /// Mean Spearman VOC over successful episodes.
    pub voc_spearman: Option<f64>,
    /// Mean Pearson VOC over successful episodes.
    pub voc_pearson: Option<f64>,
    /// Mean within-stage VOC ([`crate::stage_voc`]) over successful episodes.
    #[serde(default)]
    pub stage_voc: Option<f64>,
    /// Kendall tau-b between each episode's last value and its success (0/1).
    pub kendall_tau_outcome: Option<f64>,
    /// AUROC of the last value for success against failure.
    pub auroc_success: Option<f64>,
    /// Fraction of successful episodes.
    pub success_rate: f64,
    /// Wilson 95 % interval `[low, high]` of the success rate.
    pub success_rate_ci95: [f64; 2],
    /// One entry per input episode, in input order.
    pub per_episode: Vec<EpisodeReport>,
}

/// Everything computed for one episode, including the per-frame arrays that
/// figures draw (smoothed curve, midpoints, each segment's `v_ref` and `delta`).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeAnalysis {
    /// The smoothed curve `v~` (same length as the values).
    pub smoothed: Vec<f64>,
    /// The midpoint of every subgoal interval.
    pub midpoints: Vec<Midpoint>,
    /// One analysis per error segment, in input order.
    pub segments: Vec<SegmentAnalysis>,
    /// The per-episode numbers.
    pub report: EpisodeReport,
}

fn with_episode(e: MetricsError, index: usize, ep: &EpisodeValues, field: &str) -> MetricsError {
    match e {
        MetricsError::InvalidArgument { reason, .. } => MetricsError::InvalidEpisode {
            episode: index,
            id: ep.label(),
            field: field.to_string(),
            reason,
        },
        other => other,
    }
}

/// Validates one episode and computes all its metrics; `index` names it in errors.
pub fn analyze_episode(
    ep: &EpisodeValues,
    index: usize,
    params: &MetricParams,
) -> Result<EpisodeAnalysis, MetricsError> {
    params.validate()?;
    ep.validate(index)?;
    let v = &ep.values;
    let t_max = f64::from(params.t_max);
    let mids = midpoints(v, &ep.subgoal_boundaries)
        .map_err(|e| with_episode(e, index, ep, "\"subgoal_boundaries\""))?;
    let smoothed = smooth(v, &params.smoothing)?;
    let mut segments = Vec::with_capacity(ep.error_segments.len());
    for (k, &[s, e]) in ep.error_segments.iter().enumerate() {
        let a = analyze_error_segment(&smoothed, s, e, params.vref, params.t_max)
            .map_err(|err| with_episode(err, index, ep, &format!("\"error_segments\"[{k}]")))?;
        segments.push(a);
    }
    let t: Vec<f64> = (0..v.len()).map(|i| i as f64).collect();
    let bm = bump_magnitude(v);
    let sens = mean(&segments.iter().map(|s| s.sensitivity).collect::<Vec<_>>());
    let slope = mean(&segments.iter().map(|s| s.slope).collect::<Vec<_>>());
    let report = EpisodeReport {
        index,
        id: ep.label(),
        success: ep.success,
        n_frames: v.len(),
        n_intervals: mids.len(),
        mor: mor_from_midpoints(&mids),
        bump_ratio: bump_ratio(v, params.eps_v),
        bump_magnitude: bm,
        bump_magnitude_frames: bm.map(|x| x * t_max),
        error_sensitivity: sens,
        error_sensitivity_frames: sens.map(|x| x * t_max),
        error_slope: slope,
        error_slope_frames: slope.map(|x| x * t_max),
        voc_spearman: spearman(&t, v),
        voc_pearson: pearson(&t, v),
        stage_voc: stage_voc(v, &ep.subgoal_boundaries, STAGE_VOC_MIN_FRAMES)
            .map_err(|e| with_episode(e, index, ep, "\"subgoal_boundaries\""))?,
        last_value: v.last().copied().unwrap_or(0.0),
        segments: segments
            .iter()
            .map(|s| SegmentReport::from_analysis(s, t_max))
            .collect(),
    };
    Ok(EpisodeAnalysis {
        smoothed,
        midpoints: mids,
        segments,
        report,
    })
}

/// Computes every metric over a data set.
///
/// * `mor`: mean of per-episode MOR over episodes with at least two intervals.
/// * `bump_ratio`, `bump_magnitude`, `voc_spearman`, `voc_pearson`: mean over
///   successful episodes (with a defined value).
/// * `error_sensitivity`, `error_slope`: mean over all error segments of all episodes.
/// * `kendall_tau_outcome`, `auroc_success`: across episodes, score = last value.
///
/// Errors (naming episode and field) on invalid input or parameters.
pub fn compute(input: &MetricsInput, params: &MetricParams) -> Result<MetricsReport, MetricsError> {
    params.validate()?;
    input.validate()?;
    let t_max = f64::from(params.t_max);
    let mut per_episode = Vec::with_capacity(input.episodes.len());
    let mut sens = Vec::new();
    let mut slopes = Vec::new();
    for (i, ep) in input.episodes.iter().enumerate() {
        let a = analyze_episode(ep, i, params)?;
        sens.extend(a.segments.iter().map(|s| s.sensitivity));
        slopes.extend(a.segments.iter().map(|s| s.slope));
        per_episode.push(a.report);
    }
    let succ = || per_episode.iter().filter(|e| e.success);
    let n_successful = succ().count();
    let last: Vec<f64> = per_episode.iter().map(|e| e.last_value).collect();
    let labels: Vec<bool> = per_episode.iter().map(|e| e.success).collect();
    let outcome: Vec<f64> = labels.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect();
    let bm = mean_defined(succ().map(|e| e.bump_magnitude));
    let es = mean(&sens);
    let sl = mean(&slopes);
    let n = per_episode.len();
    let (lo, hi) = wilson_interval(n_successful as u64, n as u64, Z_95)?;
    Ok(MetricsReport {
        params: *params,
        n_episodes: n,
        n_successful,
        n_mor_episodes: per_episode.iter().filter(|e| e.mor.is_some()).count(),
        n_error_segments: sens.len(),
        mor: mean_defined(per_episode.iter().map(|e| e.mor)),
        bump_ratio: mean_defined(succ().map(|e| e.bump_ratio)),
        bump_magnitude: bm,
        bump_magnitude_frames: bm.map(|x| x * t_max),
        error_sensitivity: es,
        error_sensitivity_frames: es.map(|x| x * t_max),
        error_slope: sl,
        error_slope_frames: sl.map(|x| x * t_max),
        voc_spearman: mean_defined(succ().map(|e| e.voc_spearman)),
        voc_pearson: mean_defined(succ().map(|e| e.voc_pearson)),
        stage_voc: mean_defined(succ().map(|e| e.stage_voc)),
        kendall_tau_outcome: kendall_tau_b(&last, &outcome),
        auroc_success: auroc(&last, &labels),
        success_rate: n_successful as f64 / n as f64,
        success_rate_ci95: [lo, hi],
        per_episode,
    })
}

fn cell(x: Option<f64>, scale: f64, decimals: usize) -> String {
    match x {
        Some(v) => format!("{:.*}", decimals, v * scale),
        None => "n/a".to_string(),
    }
}

/// Formats the paper's Table 1 columns for one or several named reports, as
/// a Markdown pipe table: MOR in percent, Bump Ratio as a fraction, Bump
/// Magnitude, Sensitivity and Slope in frame units (value units × `T_max`),
/// `n/a` where a metric is undefined. A last line states the units and `T_max`.
pub fn format_table(rows: &[(&str, &MetricsReport)]) -> String {
    let header = [
        "Variant".to_string(),
        "MOR (%) ↑".to_string(),
        "Bump Ratio ↓".to_string(),
        "Bump Mag. (frames) ↓".to_string(),
        "Sensitivity (frames) ↑".to_string(),
        "Slope (frames/frame) ↑".to_string(),
    ];
    let mut table: Vec<[String; 6]> = vec![header];
    for (name, r) in rows {
        table.push([
            (*name).to_string(),
            cell(r.mor, 100.0, 1),
            cell(r.bump_ratio, 1.0, 3),
            cell(r.bump_magnitude_frames, 1.0, 2),
            cell(r.error_sensitivity_frames, 1.0, 1),
            cell(r.error_slope_frames, 1.0, 2),
        ]);
    }
    let mut widths = [0usize; 6];
    for row in &table {
        for (w, c) in widths.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |row: &[String; 6]| -> String {
        let cells: Vec<String> = row
            .iter()
            .zip(widths)
            .enumerate()
            .map(|(i, (c, w))| {
                let pad = w - c.chars().count();
                if i == 0 {
                    format!("{c}{}", " ".repeat(pad))
                } else {
                    format!("{}{c}", " ".repeat(pad))
                }
            })
            .collect();
        format!("| {} |", cells.join(" | "))
    };
    let mut out = String::new();
    for (i, row) in table.iter().enumerate() {
        out.push_str(&line(row));
        out.push('\n');
        if i == 0 {
            let sep: Vec<String> = widths
                .iter()
                .enumerate()
                .map(|(j, &w)| {
                    if j == 0 {
                        "-".repeat(w)
                    } else {
                        format!("{}:", "-".repeat(w.saturating_sub(1)))
                    }
                })
                .collect();
            out.push_str(&format!("| {} |\n", sep.join(" | ")));
        }
    }
    let mut tmaxes: Vec<u32> = rows.iter().map(|(_, r)| r.params.t_max).collect();
    tmaxes.sort_unstable();
    tmaxes.dedup();
    let tm: Vec<String> = tmaxes.iter().map(|t| t.to_string()).collect();
    out.push_str(&format!(
        "Units: MOR in percent; Bump Ratio a fraction of steps; Bump Mag., Sensitivity and Slope in frames (value units x T_max, T_max = {}).\n",
        if tm.is_empty() { "n/a".to_string() } else { tm.join(", ") }
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{Smoothing, VRef};

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    fn two_episodes() -> (MetricsInput, MetricParams) {
        let mut a = EpisodeValues::new(vec![0.0, 0.2, 0.1, 0.4, 0.5, 0.6], true);
        a.subgoal_boundaries = vec![0, 3];
        a.error_segments = vec![[2, 4]];
        let mut b = EpisodeValues::new(vec![0.3, 0.3, 0.2], false);
        b.error_segments = vec![[0, 3]];
        let params = MetricParams {
            t_max: 10,
            smoothing: Smoothing::None,
            vref: VRef::Nominal,
            ..MetricParams::default()
        };
        (
            MetricsInput {
                episodes: vec![a, b],
            },
            params,
        )
    }

    #[test]
    fn compute_hand_computed_data_set() {
        let (input, params) = two_episodes();
        let r = compute(&input, &params).unwrap();
        // A: intervals [0,3) [3,6), midpoints 1 (0.2) and 4 (0.5): ordered -> MOR 1; B has no subgoals.
        assert!(close(r.mor, 1.0));
        assert_eq!(r.n_mor_episodes, 1);
        // A's steps +.2 -.1 +.3 +.1 +.1: one drop of 5 -> 0.2; magnitude 0.1/5 = 0.02 (x T_max 10 = 0.2).
        // B failed, so it does not count.
        assert!(close(r.bump_ratio, 0.2));
        assert!(close(r.bump_magnitude, 0.02));
        assert!(close(r.bump_magnitude_frames, 0.2));
        // A's segment [2,4): v_ref = 0.1, 0.2 (step 1/10), v = 0.1, 0.4 -> delta 0, -0.2: S 0, slope -0.2.
        // B's segment [0,3): v_ref = .3,.4,.5, v = .3,.3,.2 -> delta 0,.1,.3: S .3, slope .15.
        // means: S (0 + .3)/2 = .15 (1.5 frames); slope (-.2 + .15)/2 = -.025 (-.25 frames).
        assert_eq!(r.n_error_segments, 2);
        assert!(close(r.error_sensitivity, 0.15));
        assert!(close(r.error_sensitivity_frames, 1.5));
        assert!(close(r.error_slope, -0.025));
        assert!(close(r.error_slope_frames, -0.25));
        // VOC over the successful episode only: value ranks 1,3,2,4,5,6, d² sum 2
        // -> rho = 1 - 6·2/(6·35) = 0.942857...; Pearson 2.1 / sqrt(17.5·0.28).
        assert!(close(r.voc_spearman, 1.0 - 12.0 / 210.0));
        assert!(close(r.voc_pearson, 2.1 / (17.5f64 * 0.28).sqrt()));
        // last values .6 (success) and .2 (failure): perfectly separated.
        assert!(close(r.kendall_tau_outcome, 1.0));
        assert!(close(r.auroc_success, 1.0));
        assert_eq!(r.success_rate, 0.5);
        assert_eq!(r.per_episode[1].mor, None);
        assert!(close(r.per_episode[1].error_slope, 0.15));
        assert_eq!(
            r.per_episode[0].segments[0].reference,
            ReferenceUsed::Nominal
        );
    }

    #[test]
    fn format_table_prints_paper_columns_in_frame_units() {
        let (input, params) = two_episodes();
        let r = compute(&input, &params).unwrap();
        let t = format_table(&[("Short History", &r)]);
        let lines: Vec<&str> = t.lines().collect();
        assert!(
            lines[0].contains("MOR (%)") && lines[0].contains("Sensitivity (frames)"),
            "{t}"
        );
        assert!(lines[1].starts_with("| ---"), "{t}");
        // values from compute_hand_computed_data_set: 100 %, 0.2, 0.2 frames, 1.5 frames, -0.25 frames/frame
        let row: Vec<&str> = lines[2].split('|').map(str::trim).collect();
        assert_eq!(
            row[1..7],
            ["Short History", "100.0", "0.200", "0.20", "1.5", "-0.25"],
            "{t}"
        );
        assert!(t.contains("T_max = 10"), "{t}");
    }

    #[test]
    fn undefined_metrics_are_null_in_json() {
        // A single failed constant episode: nothing defined except the counts.
        let input = MetricsInput {
            episodes: vec![EpisodeValues::new(vec![0.5, 0.5], false)],
        };
        let r = compute(&input, &MetricParams::default()).unwrap();
        let j = serde_json::to_value(&r).unwrap();
        for k in [
            "mor",
            "bump_ratio",
            "error_sensitivity",
            "voc_spearman",
            "stage_voc",
            "kendall_tau_outcome",
            "auroc_success",
        ] {
            assert!(j[k].is_null(), "{k}: {}", j[k]);
        }
        assert!(j["per_episode"][0]["voc_spearman"].is_null());
        assert!(format_table(&[("x", &r)]).contains("n/a"));
    }
}
