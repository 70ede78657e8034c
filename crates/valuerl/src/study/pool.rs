//! One subject's evaluations pooled over its training seeds (`policy_seeds` replicates of a
//! policy, each evaluated on the same layouts), with 95% intervals that cover both sources of
//! variation: which training seed one happened to draw, and which evaluation episodes.
//!
//! With one seed the intervals are the evaluation's own (Wilson for the success rate, normal
//! for subgoals completed), so a single-seed report reads as before. With several, they are
//! two-level percentile-bootstrap intervals: each resample draws the seeds with replacement,
//! then each drawn seed's episodes with replacement, and takes the pooled mean (the stratified
//! bootstrap over runs of Agarwal et al. 2021, "Deep RL at the edge of the statistical
//! precipice", with episodes resampled inside each run). With few seeds it still understates
//! seed-to-seed variation, which the report says next to the per-seed rates.

use rand::Rng;
use valuerl_policy::EvalReport;

/// Bootstrap resamples for several seeds.
pub const RESAMPLES: usize = 2000;

/// A subject's evaluations over its training seeds; see the module documentation.
#[derive(Debug, Clone, PartialEq)]
pub struct Pooled {
    /// `(training seed, success rate)` per replicate (`None`: a scripted reference).
    pub per_seed: Vec<(Option<u64>, f64)>,
    /// Successful episodes over every replicate.
    pub successes: usize,
    /// Evaluation episodes over every replicate.
    pub episodes: usize,
    /// `successes / episodes`.
    pub rate: f64,
    /// Its 95% interval.
    pub ci: (f64, f64),
    /// The variance of `rate` (binomial for one seed, the bootstrap's for several), for
    /// normal-approximation comparisons such as the gap growth.
    pub var: f64,
    /// Subgoals completed: the mean furthest stage over every episode, its 95% interval and
    /// its variance (`None` without episodes).
    pub subgoals: Option<(f64, (f64, f64), f64)>,
}

impl Pooled {
    /// Pools `reports` (one per training seed, any order: they are put in seed order, so the
    /// bootstrap draws them alike); `seed` seeds the bootstrap. `None` when `reports` is
    /// empty.
    pub fn of(mut reports: Vec<(Option<u64>, &EvalReport)>, seed: u64) -> Option<Pooled> {
        reports.sort_by_key(|r| r.0);
        let reports = reports.as_slice();
        let per_seed: Vec<(Option<u64>, f64)> =
            reports.iter().map(|(s, r)| (*s, r.success_rate)).collect();
        let successes: usize = reports.iter().map(|(_, r)| r.successes).sum();
        let episodes: usize = reports.iter().map(|(_, r)| r.episodes).sum();
        match reports {
            [] => None,
            [(_, r)] => {
                let p = r.success_rate;
                let subgoals = r.subgoals_completed().map(|(m, (lo, hi))| {
                    // The variance behind the 95% normal interval `m +- 1.96 sd / sqrt(n)`.
                    (m, (lo, hi), ((hi - lo) / (2.0 * 1.96)).powi(2))
                });
                Some(Pooled {
                    per_seed,
                    successes,
                    episodes,
                    rate: p,
                    ci: r.success_ci95,
                    var: p * (1.0 - p) / r.episodes.max(1) as f64,
                    subgoals,
                })
            }
            _ => {
                let runs: Vec<Vec<(f64, f64)>> = reports
                    .iter()
                    .map(|(_, r)| {
                        r.per_episode
                            .iter()
                            .map(|e| (f64::from(u8::from(e.success)), e.final_stage as f64))
                            .collect()
                    })
                    .collect();
                let n: usize = runs.iter().map(Vec::len).sum();
                let rate = if episodes == 0 {
                    0.0
                } else {
                    successes as f64 / episodes as f64
                };
                let mean_stage =
                    (n > 0).then(|| runs.iter().flatten().map(|x| x.1).sum::<f64>() / n as f64);
                let (rates, stages) = bootstrap(&runs, seed);
                let subgoals = match (mean_stage, summary(&stages)) {
                    (Some(m), Some((ci, var))) => Some((m, ci, var)),
                    _ => None,
                };
                let (ci, var) = summary(&rates).unwrap_or(((rate, rate), 0.0));
                Some(Pooled {
                    per_seed,
                    successes,
                    episodes,
                    rate,
                    ci,
                    var,
                    subgoals,
                })
            }
        }
    }

    /// Whether more than one training seed is pooled.
    pub fn seeded(&self) -> bool {
        self.per_seed.len() > 1
    }

    /// The training seeds pooled (scripted references have none).
    pub fn seeds(&self) -> Vec<u64> {
        self.per_seed.iter().filter_map(|s| s.0).collect()
    }

    /// Subgoals completed as `(mean, 95% interval)`.
    pub fn subgoals_ci(&self) -> Option<(f64, (f64, f64))> {
        self.subgoals.map(|(m, ci, _)| (m, ci))
    }
}

/// [`RESAMPLES`] two-level resamples of `runs` (per seed, per episode: `(success, stage)`):
/// the pooled success rate and mean stage of each. Resamples without episodes are left out.
fn bootstrap(runs: &[Vec<(f64, f64)>], seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = valuerl_core::rng::stream_rng(seed);
    let mut rates = Vec::with_capacity(RESAMPLES);
    let mut stages = Vec::with_capacity(RESAMPLES);
    for _ in 0..RESAMPLES {
        let (mut s, mut g, mut n) = (0.0, 0.0, 0usize);
        for _ in 0..runs.len() {
            let run = &runs[rng.gen_range(0..runs.len())];
            for _ in 0..run.len() {
                let e = run[rng.gen_range(0..run.len())];
                s += e.0;
                g += e.1;
                n += 1;
            }
        }
        if n > 0 {
            rates.push(s / n as f64);
            stages.push(g / n as f64);
        }
    }
    (rates, stages)
}

/// The 2.5th / 97.5th percentiles (nearest rank) and the variance of `xs`.
fn summary(xs: &[f64]) -> Option<((f64, f64), f64)> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len().max(2) - 1) as f64;
    Some(((at(0.025), at(0.975)), var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use valuerl_policy::eval::EpisodeResult;

    /// An evaluation with `successes` of `n` episodes succeeding (at stage 3; failures stop
    /// at stage 1).
    fn report(successes: usize, n: usize) -> EvalReport {
        let per_episode: Vec<EpisodeResult> = (0..n)
            .map(|i| EpisodeResult {
                index: i,
                success: i < successes,
                length: 10,
                final_stage: if i < successes { 3 } else { 1 },
                final_stage_name: String::new(),
                error: None,
            })
            .collect();
        let p = successes as f64 / n as f64;
        EvalReport {
            subject: "policy".into(),
            task: "chip-insertion".into(),
            sampler: None,
            episodes: n,
            successes,
            success_rate: p,
            success_ci95: valuerl_metrics::wilson_interval(successes as u64, n as u64, 1.96)
                .unwrap(),
            mean_length: 10.0,
            mean_success_length: None,
            failures_by_stage: BTreeMap::new(),
            failure_groups: BTreeMap::new(),
            seed: 7,
            per_episode,
        }
    }

    #[test]
    fn one_seed_keeps_the_evaluations_own_intervals() {
        let r = report(20, 100);
        let p = Pooled::of(vec![(Some(0), &r)], 1).unwrap();
        assert_eq!(
            (p.rate, p.ci, p.successes, p.episodes),
            (0.2, r.success_ci95, 20, 100)
        );
        assert!((p.var - 0.2 * 0.8 / 100.0).abs() < 1e-15);
        assert_eq!(p.subgoals_ci(), r.subgoals_completed());
        assert!(!p.seeded());
        assert!(Pooled::of(Vec::new(), 1).is_none());
    }

    #[test]
    fn several_seeds_widen_the_interval_by_their_spread() {
        // Two seeds that agree: the interval is about the pooled binomial one (400 trials,
        // p = 0.2: sd 0.02, so roughly +-0.04).
        let (a, b) = (report(40, 200), report(40, 200));
        let same = Pooled::of(vec![(Some(0), &a), (Some(1), &b)], 3).unwrap();
        assert_eq!((same.successes, same.episodes, same.rate), (80, 400, 0.2));
        assert!(same.ci.0 < 0.2 && same.ci.1 > 0.2);
        assert!(same.ci.1 - same.ci.0 < 0.12, "{:?}", same.ci);
        assert_eq!(same.seeds(), vec![0, 1]);
        // Two seeds 30 points apart at the same pooled rate: a much wider interval that
        // reaches towards each seed's own rate, and a larger variance.
        let (c, d) = (report(10, 200), report(70, 200));
        let apart = Pooled::of(vec![(Some(0), &c), (Some(1), &d)], 3).unwrap();
        assert_eq!(apart.rate, 0.2);
        assert!(apart.ci.0 < 0.1 && apart.ci.1 > 0.3, "{:?}", apart.ci);
        assert!(apart.var > 4.0 * same.var);
        // Subgoals completed: stage 3 for successes, 1 otherwise, so the pooled mean is 1.4.
        let (m, (lo, hi), _) = apart.subgoals.unwrap();
        assert!(
            (m - 1.4).abs() < 1e-12 && lo < 1.2 && hi > 1.6,
            "{m} {lo} {hi}"
        );
        // Seeded: the same inputs give the same interval.
        assert_eq!(
            Pooled::of(vec![(Some(0), &c), (Some(1), &d)], 3).unwrap(),
            apart
        );
    }
}
