//! Value differences, scores and labels (paper section 3.1, "Action Quality Indicator").

use crate::{InterventionRule, PercentileRule, QualityConfig, QualityError, Rule};
use serde::{Deserialize, Serialize};
use std::fmt;

/// An action-quality label `q_t^act` (section 3.1): 0 = Low, 1 = Medium (neutral), 2 = High.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    /// Low-quality action (0).
    Low,
    /// Neutral action (1).
    Medium,
    /// High-quality action (2).
    High,
}

impl Quality {
    /// All labels, Low first.
    pub const ALL: [Quality; 3] = [Quality::Low, Quality::Medium, Quality::High];

    /// The integer stored in datasets: 0, 1, 2.
    pub fn index(self) -> u8 {
        match self {
            Quality::Low => 0,
            Quality::Medium => 1,
            Quality::High => 2,
        }
    }

    /// The label of a stored integer, `None` outside `0..=2`.
    pub fn from_index(i: i64) -> Option<Quality> {
        match i {
            0 => Some(Quality::Low),
            1 => Some(Quality::Medium),
            2 => Some(Quality::High),
            _ => None,
        }
    }

    /// The prompt word (section 3.2: "Quality: Low|Medium|High").
    pub fn name(self) -> &'static str {
        match self {
            Quality::Low => "Low",
            Quality::Medium => "Medium",
            Quality::High => "High",
        }
    }

    /// One level down (High -> Medium -> Low; Low stays Low).
    pub fn downgrade(self) -> Quality {
        match self {
            Quality::High => Quality::Medium,
            Quality::Medium | Quality::Low => Quality::Low,
        }
    }
}

impl fmt::Display for Quality {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The cut-offs the rule used, in score units (frames: `A = T_max * delta_v - D`), before the
/// intervention overrides and the run-length downgrade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    /// Frames ranked (all frames of all episodes).
    pub frames: usize,
    /// Margins: `T_max * delta_plus - D` (High iff `score >= high_score`). Percentile: the lowest
    /// score in the top band, raised to `high_min_score`; frames tied at the band edge fall on
    /// either side by rank. `None`: no frame can be High.
    pub high_score: Option<f64>,
    /// Margins: `-T_max * delta_minus - D` (Low iff `score <= low_score`). Percentile: the
    /// highest score in the bottom band. `None`: no rank- or margin-based Low.
    pub low_score: Option<f64>,
    /// Percentile rule with `fall_margin`: frames that are not High and score strictly below
    /// this (`-T_max * fall_margin - D`) are Low.
    pub fall_below_score: Option<f64>,
    /// Percentile rule with `middle_low_below`: frames neither High nor in the bottom band
    /// (the middle band, including top-band frames below `high_min_score`) scoring below it
    /// are Low.
    pub middle_low_below: Option<f64>,
    /// Frames in the top band (percentile rule; 0 for margins).
    pub top_frames: usize,
    /// Frames in the bottom band (percentile rule; 0 for margins).
    pub bottom_frames: usize,
}

/// Labels of every episode, with the per-frame `delta_v` and scores they came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Labels {
    /// Per episode (input order), one label per frame.
    pub labels: Vec<Vec<Quality>>,
    /// Per episode, `delta_v_t = v_{min(t+D, T-1)} - v_t`.
    pub delta_v: Vec<Vec<f64>>,
    /// Per episode, the score `A_t = T_max * delta_v_t - D` in frames.
    pub scores: Vec<Vec<f64>>,
    /// The cut-offs used.
    pub thresholds: Thresholds,
}

/// `delta_v_t = v_{t+D} - v_t` with `t + D` clamped to the last frame (so the last frame's is 0).
pub fn value_deltas(values: &[f64], delta: usize) -> Vec<f64> {
    let last = values.len().saturating_sub(1);
    values
        .iter()
        .enumerate()
        .map(|(t, v)| values[t.saturating_add(delta).min(last)] - v)
        .collect()
}

/// Resolution of scores in frames: scores are rounded to a multiple of this, so that rounding
/// noise in `v_{t+D} - v_t` (e.g. `1e-13` on a ground-truth ramp) does not order frames whose
/// scores are equal in exact arithmetic; the tie rule (episode, then frame) orders them.
pub const SCORE_RESOLUTION: f64 = 1e-6;

/// The released code's score `A_t = T_max * delta_v_t - D` (frames of progress beyond nominal:
/// an N-step advantage with reward -1 per frame, `D` steps ahead), rounded to
/// [`SCORE_RESOLUTION`].
pub fn score(delta_v: f64, t_max: f64, delta: usize) -> f64 {
    let a = t_max * delta_v - delta as f64;
    let r = (a / SCORE_RESOLUTION).round() * SCORE_RESOLUTION;
    // Keep -0.0 out of reports.
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

/// Label every frame of every episode. `values[e]` is episode `e`'s value curve (progress,
/// normally in `[0, 1]`); `interventions`, when given, holds one flag per frame per episode
/// (true: a human chose the action) and is used only when `cfg.intervention` is set.
///
/// Order: rule (margins or global percentile), then the intervention overrides, then the
/// run-length downgrade.
pub fn label(
    values: &[Vec<f64>],
    interventions: Option<&[Vec<bool>]>,
    cfg: &QualityConfig,
) -> Result<Labels, QualityError> {
    cfg.validate()?;
    let frames: usize = values.iter().map(Vec::len).sum();
    if frames == 0 {
        return Err(QualityError::Empty {
            episodes: values.len(),
        });
    }
    for (episode, v) in values.iter().enumerate() {
        if let Some((frame, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(QualityError::NonFinite {
                episode,
                frame,
                value,
            });
        }
    }
    if let Some(flags) = interventions {
        if flags.len() != values.len() {
            return Err(QualityError::InterventionEpisodes {
                expected: values.len(),
                found: flags.len(),
            });
        }
        for (episode, (f, v)) in flags.iter().zip(values).enumerate() {
            if f.len() != v.len() {
                return Err(QualityError::InterventionLength {
                    episode,
                    expected: v.len(),
                    found: f.len(),
                });
            }
        }
    }
    let delta_v: Vec<Vec<f64>> = values.iter().map(|v| value_deltas(v, cfg.delta)).collect();
    let scores: Vec<Vec<f64>> = delta_v
        .iter()
        .map(|d| d.iter().map(|&x| score(x, cfg.t_max, cfg.delta)).collect())
        .collect();
    let (mut labels, thresholds) = match cfg.rule {
        Rule::Margins {
            delta_plus,
            delta_minus,
        } => {
            let labels = delta_v
                .iter()
                .map(|d| {
                    d.iter()
                        .map(|&x| {
                            if x >= delta_plus {
                                Quality::High
                            } else if x <= -delta_minus {
                                Quality::Low
                            } else {
                                Quality::Medium
                            }
                        })
                        .collect()
                })
                .collect();
            let t = Thresholds {
                frames,
                high_score: Some(score(delta_plus, cfg.t_max, cfg.delta)),
                low_score: Some(score(-delta_minus, cfg.t_max, cfg.delta)),
                fall_below_score: None,
                middle_low_below: None,
                top_frames: 0,
                bottom_frames: 0,
            };
            (labels, t)
        }
        Rule::Percentile(p) => percentile_labels(&delta_v, &scores, &p, cfg, frames),
    };
    if let (Some(rule), Some(flags)) = (cfg.intervention, interventions) {
        for (l, f) in labels.iter_mut().zip(flags) {
            apply_interventions(l, f, &rule);
        }
    }
    for l in &mut labels {
        downgrade_short_runs(l, cfg.min_run);
    }
    Ok(Labels {
        labels,
        delta_v,
        scores,
        thresholds,
    })
}

/// Number of frames in a band of fraction `p` of `n` frames: `round(p * n)`, at most `n`.
fn band(p: f64, n: usize) -> usize {
    ((p * n as f64).round() as usize).min(n)
}

fn percentile_labels(
    delta_v: &[Vec<f64>],
    scores: &[Vec<f64>],
    p: &PercentileRule,
    cfg: &QualityConfig,
    frames: usize,
) -> (Vec<Vec<Quality>>, Thresholds) {
    // Rank: score descending; ties by (episode, frame) ascending, which the stable sort of
    // the (episode, frame)-ordered list keeps.
    let mut order: Vec<(usize, usize)> = scores
        .iter()
        .enumerate()
        .flat_map(|(e, s)| (0..s.len()).map(move |t| (e, t)))
        .collect();
    order.sort_by(|a, b| scores[b.0][b.1].total_cmp(&scores[a.0][a.1]));
    let top = band(p.top, frames);
    let bottom = band(p.bottom, frames);
    // rank[e][t]: position of the frame in `order`.
    let mut rank: Vec<Vec<usize>> = scores.iter().map(|s| vec![0; s.len()]).collect();
    for (r, &(e, t)) in order.iter().enumerate() {
        rank[e][t] = r;
    }
    let fall = p.fall_margin.map(|m| score(-m, cfg.t_max, cfg.delta));
    let labels = scores
        .iter()
        .enumerate()
        .map(|(e, s)| {
            s.iter()
                .enumerate()
                .map(|(t, &a)| {
                    let r = rank[e][t];
                    let in_top = r < top;
                    let in_bottom = r >= frames - bottom;
                    if in_top && p.high_min_score.is_none_or(|m| a >= m) {
                        Quality::High
                    } else if in_bottom
                        || p.fall_margin.is_some_and(|m| delta_v[e][t] < -m)
                        || p.middle_low_below.is_some_and(|m| a < m)
                    {
                        Quality::Low
                    } else {
                        Quality::Medium
                    }
                })
                .collect()
        })
        .collect();
    let at = |r: usize| order.get(r).map(|&(e, t)| scores[e][t]);
    let top_min = if top > 0 { at(top - 1) } else { None };
    let high_score = match (top_min, p.high_min_score) {
        (Some(a), Some(m)) => Some(a.max(m)),
        (a, _) => a,
    };
    let t = Thresholds {
        frames,
        high_score,
        low_score: if bottom > 0 {
            at(frames - bottom)
        } else {
            None
        },
        fall_below_score: fall,
        middle_low_below: p.middle_low_below,
        top_frames: top,
        bottom_frames: bottom,
    };
    (labels, t)
}

/// The released code's overrides: the `before` frames preceding each intervention's start are
/// Low, then every intervention frame after the first `skip` of its run is High (High wins
/// where a pre-window reaches into an earlier intervention). `flags` must be as long as
/// `labels`; extra flags or labels are ignored.
pub fn apply_interventions(labels: &mut [Quality], flags: &[bool], rule: &InterventionRule) {
    let n = labels.len().min(flags.len());
    let runs = true_runs(&flags[..n]);
    for &(s, _) in &runs {
        for l in &mut labels[s.saturating_sub(rule.before)..s] {
            *l = Quality::Low;
        }
    }
    for &(s, e) in &runs {
        for l in &mut labels[s.saturating_add(rule.skip).min(e)..e] {
            *l = Quality::High;
        }
    }
}

/// `[start, end)` of every run of `true`.
fn true_runs(flags: &[bool]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut t = 0;
    while t < flags.len() {
        if flags[t] {
            let s = t;
            while t < flags.len() && flags[t] {
                t += 1;
            }
            out.push((s, t));
        } else {
            t += 1;
        }
    }
    out
}

/// The released code's smoothing: every run of one label shorter than `min_run` frames is
/// downgraded one level (High -> Medium, Medium -> Low). Runs are those of the input (one
/// pass; a downgraded run is not merged and downgraded again). `min_run <= 1` changes nothing.
pub fn downgrade_short_runs(labels: &mut [Quality], min_run: usize) {
    let mut s = 0;
    while s < labels.len() {
        let mut e = s;
        while e < labels.len() && labels[e] == labels[s] {
            e += 1;
        }
        if e - s < min_run {
            for l in &mut labels[s..e] {
                *l = l.downgrade();
            }
        }
        s = e;
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::Preset;
    use Quality::{High as H, Low as L, Medium as M};

    // Values below are multiples of 1/8 so every difference is exact in f64.

    /// values [0, 0.25, 0.5, 0.875], D = 2: t = 0 -> v2 - v0 = 0.5; t = 1 -> v3 - v1 = 0.625;
    /// t = 2 -> t + D = 4 clamps to 3: 0.875 - 0.5 = 0.375; t = 3 -> clamps to itself: 0.
    /// Scores with T_max = 8: 8 * dv - 2 = [2, 3, 1, -2].
    #[test]
    fn deltas_clamp_at_episode_end() {
        let v = [0.0, 0.25, 0.5, 0.875];
        assert_eq!(value_deltas(&v, 2), vec![0.5, 0.625, 0.375, 0.0]);
        // D longer than the episode: every frame looks at the last one.
        assert_eq!(value_deltas(&v, 100), vec![0.875, 0.625, 0.375, 0.0]);
        assert_eq!(value_deltas(&[], 3), Vec::<f64>::new());
        let cfg = QualityConfig {
            t_max: 8.0,
            ..QualityConfig::margins(2, 1.0, 1.0)
        };
        let out = label(&[v.to_vec()], None, &cfg).unwrap();
        assert_eq!(out.scores[0], vec![2.0, 3.0, 1.0, -2.0]);
        assert_eq!(out.delta_v[0], vec![0.5, 0.625, 0.375, 0.0]);
    }

    /// values [0, 0.25, 0.25, 0.125, 0.5], D = 1 -> dv [0.25, 0, -0.125, 0.375, 0];
    /// delta_+ = 0.25, delta_- = 0.125: 0.25 >= 0.25 High, 0 Medium, -0.125 <= -0.125 Low,
    /// 0.375 High, 0 (last frame) Medium. Cut-offs with T_max 5000: 5000 * 0.25 - 1 = 1249,
    /// -5000 * 0.125 - 1 = -626.
    #[test]
    fn margins_rule_is_inclusive_at_both_margins() {
        let v = vec![0.0, 0.25, 0.25, 0.125, 0.5];
        let out = label(&[v], None, &QualityConfig::margins(1, 0.25, 0.125)).unwrap();
        assert_eq!(out.labels[0], vec![H, M, L, H, M]);
        assert_eq!(out.thresholds.high_score, Some(1249.0));
        assert_eq!(out.thresholds.low_score, Some(-626.0));
        assert_eq!(out.thresholds.frames, 5);
    }

    /// Two episodes, D = 1, T_max = 8 (A = 8 dv - 1):
    /// ep0 [0, 0.25, 0.5, 0.5] -> dv [0.25, 0.25, 0, 0] -> A [1, 1, -1, -1];
    /// ep1 [0.5, 0.75, 0.625] -> dv [0.25, -0.125, 0] -> A [1, -2, -1].
    /// Rank (A desc, then episode, frame): (0,0) (0,1) (1,0) | (0,2) (0,3) (1,2) | (1,1).
    fn tie_episodes() -> Vec<Vec<f64>> {
        vec![vec![0.0, 0.25, 0.5, 0.5], vec![0.5, 0.75, 0.625]]
    }

    fn with_t_max_8(mut c: QualityConfig) -> QualityConfig {
        c.t_max = 8.0;
        c
    }

    /// Top 30% of 7 = round(2.1) = 2 frames: (0,0), (0,1) High; (1,0) ties at A = 1 but ranks
    /// third -> Medium. Low where the value fell: (1,1). Top 50% = round(3.5) = 4 frames: the
    /// three A = 1 frames and (0,2), first of the A = -1 ties; (0,3), (1,2) stay Medium.
    #[test]
    fn percentile_cutoffs_break_ties_by_episode_then_frame() {
        let eps = tie_episodes();
        let out = label(&eps, None, &with_t_max_8(QualityConfig::percentile(1, 0.3))).unwrap();
        assert_eq!(out.labels, vec![vec![H, H, M, M], vec![M, L, M]]);
        assert_eq!(
            out.scores,
            vec![vec![1.0, 1.0, -1.0, -1.0], vec![1.0, -2.0, -1.0]]
        );
        let t = out.thresholds;
        assert_eq!((t.top_frames, t.bottom_frames, t.frames), (2, 0, 7));
        assert_eq!(t.high_score, Some(1.0));
        assert_eq!(t.low_score, None);
        // fall_margin 0: Low iff dv < 0 iff A < 8 * 0 - 1 = -1.
        assert_eq!(t.fall_below_score, Some(-1.0));

        let out = label(&eps, None, &with_t_max_8(QualityConfig::percentile(1, 0.5))).unwrap();
        assert_eq!(out.labels, vec![vec![H, H, H, M], vec![H, L, M]]);
        assert_eq!(out.thresholds.high_score, Some(-1.0));
        // Deterministic: the same input gives the same labels.
        let again = label(&eps, None, &with_t_max_8(QualityConfig::percentile(1, 0.5))).unwrap();
        assert_eq!(out, again);
    }

    /// The released rule on the same data, D = 1, T_max = 8, no overrides or downgrade:
    /// top 50% = 4 frames, all with A >= -10 -> High: (0,0) (0,1) (1,0) (0,2). Bottom 30% =
    /// round(2.1) = 2 last-ranked frames -> Low: (1,2), (1,1). Middle band: (0,3), A = -1 < 0
    /// -> Low. With high_min_score = 0 the top-band frame (0,2) (A = -1) is not High, and as a
    /// middle-band frame with A < 0 it is Low.
    #[test]
    fn reference_rule_bands() {
        let mut cfg = with_t_max_8(Preset::ReferenceCode.config());
        cfg.delta = 1;
        cfg.min_run = 0;
        let out = label(&tie_episodes(), None, &cfg).unwrap();
        assert_eq!(out.labels, vec![vec![H, H, H, L], vec![H, L, L]]);
        assert_eq!(out.thresholds.low_score, Some(-1.0));
        assert_eq!(out.thresholds.bottom_frames, 2);
        if let Rule::Percentile(p) = &mut cfg.rule {
            p.high_min_score = Some(0.0);
        }
        let out = label(&tie_episodes(), None, &cfg).unwrap();
        assert_eq!(out.labels, vec![vec![H, H, L, L], vec![H, L, L]]);
        assert_eq!(out.thresholds.high_score, Some(0.0));
    }

    /// Runs [H H | M M M | L | H] with min_run 3: the H pair -> M, the M triple stays, the L
    /// stays L (already lowest), the lone H -> M. One pass: the new M run is not re-downgraded.
    #[test]
    fn short_runs_are_downgraded_once() {
        let mut l = vec![H, H, M, M, M, L, H];
        downgrade_short_runs(&mut l, 3);
        assert_eq!(l, vec![M, M, M, M, M, L, M]);
        let mut l = vec![H, M, L];
        downgrade_short_runs(&mut l, 0);
        assert_eq!(l, vec![H, M, L]);
        downgrade_short_runs(&mut l, 1);
        assert_eq!(l, vec![H, M, L]);
        let mut empty: Vec<Quality> = Vec::new();
        downgrade_short_runs(&mut empty, 30);
        assert!(empty.is_empty());
    }

    /// Ten Medium frames, intervention on frames 5..9, before 3, skip 2: frames 2, 3, 4 -> Low;
    /// frames 5, 6 (the first two of the intervention) keep Medium; 7, 8 -> High; 9 Medium.
    /// An intervention starting at frame 1 makes only frame 0 Low (the window is cut at 0); a
    /// pre-window reaching into an earlier intervention leaves its High frames High.
    #[test]
    fn intervention_overrides() {
        let rule = InterventionRule { before: 3, skip: 2 };
        let mut l = vec![M; 10];
        let mut f = vec![false; 10];
        f[5..9].fill(true);
        apply_interventions(&mut l, &f, &rule);
        assert_eq!(l, vec![M, M, L, L, L, M, M, H, H, M]);

        let mut l = vec![M; 4];
        apply_interventions(&mut l, &[false, true, false, false], &rule);
        assert_eq!(l, vec![L, M, M, M]);

        // Interventions 0..4 and 5..6: the second's pre-window 2..5 covers frames 2, 3 of the
        // first (High after skip 2) and frame 4 (not an intervention) -> only frame 4 is Low.
        let mut l = vec![M; 7];
        apply_interventions(&mut l, &[true, true, true, true, false, true, false], &rule);
        assert_eq!(l, vec![M, M, H, H, L, M, M]);
    }

    /// `label` applies the overrides, then the downgrade. Values rise by 1/8 per frame over 6
    /// frames (D = 1, margins 0.125 / 0.125): frames 0..4 High, frame 5 (last, dv 0) Medium.
    /// Intervention at frame 3..5 with before 2, skip 1: frames 1, 2 Low, frame 4 High (frame 3
    /// keeps High, frame 5 is past the run). Labels [H L L H H M]; min_run 2 downgrades the lone
    /// H at 0 -> M and the lone M at 5 -> L.
    #[test]
    fn overrides_then_downgrade_in_label() {
        let v: Vec<f64> = (0..6).map(|t| f64::from(t) / 8.0).collect();
        let mut cfg = QualityConfig::margins(1, 0.125, 0.125);
        cfg.intervention = Some(InterventionRule { before: 2, skip: 1 });
        cfg.min_run = 2;
        let flags = vec![vec![false, false, false, true, true, false]];
        let out = label(std::slice::from_ref(&v), Some(&flags), &cfg).unwrap();
        assert_eq!(out.labels[0], vec![M, L, L, H, H, L]);
        // Without flags the overrides do nothing: [H H H H H M] -> lone M at 5 -> L.
        let out = label(std::slice::from_ref(&v), None, &cfg).unwrap();
        assert_eq!(out.labels[0], vec![H, H, H, H, H, L]);
        // A config without an intervention rule ignores the flags.
        cfg.intervention = None;
        let out = label(&[v], Some(&flags), &cfg).unwrap();
        assert_eq!(out.labels[0], vec![H, H, H, H, H, L]);
    }

    #[test]
    fn errors_name_what_is_wrong() {
        let cfg = QualityConfig::default();
        assert_eq!(
            label(&[], None, &cfg),
            Err(QualityError::Empty { episodes: 0 })
        );
        assert_eq!(
            label(&[vec![], vec![]], None, &cfg),
            Err(QualityError::Empty { episodes: 2 })
        );
        let e = label(&[vec![0.1], vec![0.1, 0.2, f64::NAN]], None, &cfg).unwrap_err();
        assert!(
            matches!(
                e,
                QualityError::NonFinite {
                    episode: 1,
                    frame: 2,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("episode 1 frame 2"), "{e}");
        let e = label(&[vec![f64::INFINITY]], None, &cfg).unwrap_err();
        assert!(matches!(
            e,
            QualityError::NonFinite {
                episode: 0,
                frame: 0,
                ..
            }
        ));

        let ok = [vec![0.0, 0.5, 1.0]];
        let bad_top = QualityConfig::percentile(20, 1.5);
        assert_eq!(
            label(&ok, None, &bad_top),
            Err(QualityError::Fraction {
                field: "rule.top",
                value: 1.5
            })
        );
        let mut bad_bottom = Preset::ReferenceCode.config();
        if let Rule::Percentile(p) = &mut bad_bottom.rule {
            p.bottom = -0.1;
        }
        let e = label(&ok, None, &bad_bottom).unwrap_err();
        assert!(e.to_string().contains("rule.bottom"), "{e}");
        let nan_top = QualityConfig::percentile(20, f64::NAN);
        assert!(matches!(
            label(&ok, None, &nan_top),
            Err(QualityError::Fraction { .. })
        ));
        assert_eq!(
            label(&ok, None, &QualityConfig::percentile(0, 0.3)),
            Err(QualityError::ZeroDelta)
        );
        let mut bad_t = cfg;
        bad_t.t_max = 0.0;
        assert!(label(&ok, None, &bad_t)
            .unwrap_err()
            .to_string()
            .contains("t_max"));
        let e = label(&ok, None, &QualityConfig::margins(1, -0.1, 0.0)).unwrap_err();
        assert!(e.to_string().contains("delta_plus"), "{e}");

        assert_eq!(
            label(&ok, Some(&[vec![false, true]]), &cfg),
            Err(QualityError::InterventionLength {
                episode: 0,
                expected: 3,
                found: 2
            })
        );
        assert_eq!(
            label(&ok, Some(&[]), &cfg),
            Err(QualityError::InterventionEpisodes {
                expected: 1,
                found: 0
            })
        );
    }

    #[test]
    fn quality_indices_round_trip() {
        for q in Quality::ALL {
            assert_eq!(Quality::from_index(i64::from(q.index())), Some(q));
        }
        assert_eq!(Quality::from_index(3), None);
        assert_eq!(Quality::from_index(-1), None);
        assert_eq!(H.to_string(), "High");
        assert_eq!(L.downgrade(), L);
    }
}
