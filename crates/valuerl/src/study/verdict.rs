//! The report's verdicts and the statistics behind them: the typed [`Verdict`] of every
//! [`Finding`], and bootstrap intervals of the reliability metrics (the policies' pooled
//! intervals are in [`super::pool`]).

use serde::{Deserialize, Serialize};

/// What the measurements say about one claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    /// The claim's interval clears zero in the paper's direction.
    Holds,
    /// It clears zero the other way, or the claim's precondition fails.
    DoesNotHold,
    /// The interval spans zero.
    Inconclusive,
    /// The run lacks what the claim needs (a variant, a data size, enough variants).
    NotTested,
}

impl Verdict {
    /// Every verdict, in the order the summary counts them.
    pub const ALL: [Verdict; 4] = [
        Verdict::Holds,
        Verdict::DoesNotHold,
        Verdict::Inconclusive,
        Verdict::NotTested,
    ];
}

/// A verdict with the text that states it and its evidence (which begins with the verdict's
/// words, as the report prints it: `holds, difference +9 [+3, +15]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Judged {
    /// The verdict.
    pub verdict: Verdict,
    /// The verdict as printed, with its evidence.
    pub text: String,
}

impl Judged {
    /// A verdict and its text.
    pub fn new(verdict: Verdict, text: impl Into<String>) -> Self {
        Judged {
            verdict,
            text: text.into(),
        }
    }
}

/// One of the paper's claims tested on one task: the report's Findings list and
/// `report.json`'s `findings`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Finding {
    /// The task's name (`chip-insertion`).
    pub task: String,
    /// The claim, as the paper makes it, with the comparison that tests it.
    pub claim: String,
    /// The verdict.
    pub verdict: Verdict,
    /// The verdict with its evidence: differences, intervals, detectable difference.
    pub text: String,
}

impl Finding {
    /// The finding `claim` on `task` judged `judged`.
    pub fn new(task: &str, claim: impl Into<String>, judged: Judged) -> Self {
        Finding {
            task: task.to_string(),
            claim: claim.into(),
            verdict: judged.verdict,
            text: judged.text,
        }
    }
}

impl std::fmt::Display for Finding {
    /// `task: claim: verdict and evidence`, one line of the report's Findings.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}: {}", self.task, self.claim, self.text)
    }
}

/// 95% percentile-bootstrap intervals (episodes resampled with replacement) of the headline
/// reliability metrics; a metric undefined in a resample is left out of that resample.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricCi {
    /// Resamples drawn.
    pub resamples: usize,
    /// MOR (fraction).
    pub mor: Option<(f64, f64)>,
    /// Bump Ratio.
    pub bump_ratio: Option<(f64, f64)>,
    /// Bump Magnitude (frames).
    pub bump_magnitude_frames: Option<(f64, f64)>,
    /// Error Sensitivity (frames).
    pub error_sensitivity_frames: Option<(f64, f64)>,
    /// Error Slope (frames per frame).
    pub error_slope_frames: Option<(f64, f64)>,
    /// Spearman VOC.
    pub voc_spearman: Option<(f64, f64)>,
    /// Within-stage VOC.
    #[serde(default)]
    pub stage_voc: Option<(f64, f64)>,
}

/// See [`MetricCi`].
pub fn bootstrap_ci(
    input: &valuerl_metrics::MetricsInput,
    params: &valuerl_metrics::MetricParams,
    seed: u64,
    resamples: usize,
) -> MetricCi {
    use rand::Rng;
    let n = input.episodes.len();
    let mut rng = valuerl_core::rng::stream_rng(seed);
    let mut cols: [Vec<f64>; 7] = Default::default();
    for _ in 0..resamples {
        let eps = (0..n)
            .map(|_| input.episodes[rng.gen_range(0..n.max(1))].clone())
            .collect();
        let Ok(r) =
            valuerl_metrics::compute(&valuerl_metrics::MetricsInput { episodes: eps }, params)
        else {
            continue;
        };
        for (c, v) in cols.iter_mut().zip([
            r.mor,
            r.bump_ratio,
            r.bump_magnitude_frames,
            r.error_sensitivity_frames,
            r.error_slope_frames,
            r.voc_spearman,
            r.stage_voc,
        ]) {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                c.push(v);
            }
        }
    }
    let ci = |mut v: Vec<f64>| -> Option<(f64, f64)> {
        if v.len() < 20 {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Some((at(0.025), at(0.975)))
    };
    let [a, b, c, d, e, f, g] = cols;
    MetricCi {
        resamples,
        mor: ci(a),
        bump_ratio: ci(b),
        bump_magnitude_frames: ci(c),
        error_sensitivity_frames: ci(d),
        error_slope_frames: ci(e),
        voc_spearman: ci(f),
        stage_voc: ci(g),
    }
}
