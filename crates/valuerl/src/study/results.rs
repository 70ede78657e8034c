//! What a finished study found, read back from its units' outputs
//! ([`StudyResults::collect`]); written as `report/report.json`, and the report's only input.

use super::config::{Estimator, StudyConfig};
use super::plan::{Data, TaskPlan};
use super::units::{done, read_json};
use super::verdict::MetricCi;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;
use valuerl_policy::EvalReport;

pub type LabelRow = (String, String, String, [usize; 3]);

/// Strict label counts of one subgoal stage and operator profile (largest dataset).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageOperatorRow {
    /// Task.
    pub task: String,
    /// History variant of the value estimator that labelled the data.
    pub history: String,
    /// `"{index} {name}"` of the stage.
    pub stage: String,
    /// Operator profile.
    pub operator: String,
    /// `[Low, Medium, High]` frames.
    pub counts: [usize; 3],
}

/// The evaluation of one round of one online run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OnlineEvalRow {
    /// Task.
    pub task: String,
    /// Online variant.
    pub variant: String,
    /// The run's seed (`seed + k` for replicate `k`).
    pub seed: u64,
    /// Round (0: the base policy).
    pub round: usize,
    /// The evaluation.
    pub report: EvalReport,
}

/// One evaluation of the study.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalRow {
    /// Task.
    pub task: String,
    /// Demonstration episodes the policy was trained on (0 for the scripted references).
    pub episodes: usize,
    /// Policy variant, or `random` / `scripted-expert`.
    pub subject: String,
    /// The policy's training seed (`None` for the references).
    pub policy_seed: Option<u64>,
    /// The evaluation.
    pub report: EvalReport,
}

/// Everything the report needs, written as `report/report.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyResults {
    /// The resolved config.
    pub config: StudyConfig,
    /// Per task: which episodes the reliability metrics and label separation were scored on.
    #[serde(default)]
    pub scored_on: Vec<(String, String)>,
    /// Per task, estimator: strict label histogram of the scored (held-out) episodes.
    #[serde(default)]
    pub scored_labels: Vec<LabelRow>,
    /// The same per subgoal stage and operator profile.
    #[serde(default)]
    pub scored_labels_by_stage_operator: Vec<StageOperatorRow>,
    /// Per task: history variant -> reliability metrics.
    pub metrics: Vec<(String, String, valuerl_metrics::MetricsReport)>,
    /// Per task: history variant -> 95% bootstrap intervals of the headline metrics.
    pub metric_ci: Vec<(String, String, MetricCi)>,
    /// Every evaluation: per task, data size, subject and training seed.
    pub evals: Vec<EvalRow>,
    /// Per task, history variant: label histogram of the largest dataset (strict), per profile.
    pub labels: Vec<LabelRow>,
    /// The same histograms per subgoal stage (`"{index} {name}"` in the third field).
    #[serde(default)]
    pub labels_by_stage: Vec<LabelRow>,
    /// The same per subgoal stage and operator profile.
    #[serde(default)]
    pub labels_by_stage_operator: Vec<StageOperatorRow>,
    /// Per task, online variant and replicate: the run's summary.
    #[serde(default)]
    pub online: Vec<(String, valuerl_online::OnlineSummary)>,
    /// Every online round's evaluation, with its episodes (for pooling replicates).
    #[serde(default)]
    pub online_evals: Vec<OnlineEvalRow>,
    /// Seconds per stage.
    pub timings: std::collections::BTreeMap<String, f64>,
    /// The CPU and matmul path the run computed with (what decides its rounding).
    #[serde(default)]
    pub machine: Option<valuerl_nn::Machine>,
}

impl StudyResults {
    /// Read every finished unit of the study `cfg` under `root` (each must be finished:
    /// `valuerl report` checks that first).
    pub fn collect(root: &Path, cfg: &StudyConfig) -> Result<Self> {
        let mut res = StudyResults {
            config: cfg.clone(),
            scored_on: Vec::new(),
            scored_labels: Vec::new(),
            scored_labels_by_stage_operator: Vec::new(),
            metrics: Vec::new(),
            metric_ci: Vec::new(),
            evals: Vec::new(),
            labels: Vec::new(),
            labels_by_stage: Vec::new(),
            labels_by_stage_operator: Vec::new(),
            online_evals: Vec::new(),
            online: Vec::new(),
            timings: Default::default(),
            machine: Some(valuerl_nn::Machine::current()),
        };
        for &task in &cfg.tasks {
            let plan = TaskPlan::new(cfg, task, root);
            res.collect_values(cfg, &plan)?;
            res.collect_evals(cfg, &plan)?;
            res.collect_online(&plan)?;
            for (stage, dir) in plan.unit_dirs() {
                if let Some(d) = done(dir) {
                    *res.timings.entry(stage.name().to_string()).or_insert(0.0) += d.seconds;
                }
            }
        }
        Ok(res)
    }

    /// Metrics, their intervals and the label histograms of each estimator.
    fn collect_values(&mut self, cfg: &StudyConfig, plan: &TaskPlan) -> Result<()> {
        let task = plan.task.name();
        let largest = cfg.largest();
        for m in &plan.metrics {
            let h = m.estimator.name();
            let report: valuerl_metrics::MetricsReport = read_json(&m.dir.join("metrics.json"))?;
            self.metrics.push((task.to_string(), h.to_string(), report));
            let ci: MetricCi = read_json(&m.dir.join("metrics_ci.json"))?;
            self.metric_ci.push((task.to_string(), h.to_string(), ci));
            if m.estimator != Estimator::ImageOnly {
                let name = format!("n{largest}-{h}");
                if let Some(c) = plan.copy(&name) {
                    let counts = label_histogram(task, h, &c.dir.join("dataset"))?;
                    self.labels.extend(counts.by_operator);
                    self.labels_by_stage.extend(counts.by_stage);
                    self.labels_by_stage_operator
                        .extend(counts.by_stage_operator);
                }
            }
            if let Some(c) = plan.copy(&m.scored) {
                let counts = label_histogram(task, h, &c.dir.join("dataset"))?;
                self.scored_labels.extend(counts.by_operator);
                self.scored_labels_by_stage_operator
                    .extend(counts.by_stage_operator);
            }
        }
        let heldout = plan.data.iter().find(|d| d.data == Data::Heldout);
        self.scored_on.push((
            task.to_string(),
            match heldout {
                Some(d) => format!(
                    "{} held-out episodes (data/{task}-heldout, seed {}), never trained on",
                    d.episodes, d.seed
                ),
                None => format!("the {largest} training episodes (no held-out set configured)"),
            },
        ));
        Ok(())
    }

    /// Every policy's evaluation, then the references'.
    fn collect_evals(&mut self, _cfg: &StudyConfig, plan: &TaskPlan) -> Result<()> {
        let task = plan.task.name();
        for p in &plan.policies {
            self.evals.push(EvalRow {
                task: task.to_string(),
                episodes: p.episodes,
                subject: p.variant.name().to_string(),
                policy_seed: Some(p.seed),
                report: read_json(&p.eval_dir.join("eval.json"))?,
            });
        }
        for (reference, dir) in &plan.references {
            self.evals.push(EvalRow {
                task: task.to_string(),
                episodes: 0,
                subject: reference.name().to_string(),
                policy_seed: None,
                report: read_json(&dir.join("eval.json"))?,
            });
        }
        Ok(())
    }

    /// Every online run's summary and its rounds' evaluations.
    fn collect_online(&mut self, plan: &TaskPlan) -> Result<()> {
        let task = plan.task.name();
        for o in &plan.online {
            let run = o.dir.join("run");
            let s: valuerl_online::OnlineSummary = read_json(&run.join("summary.json"))?;
            for round in &s.rounds {
                let report: EvalReport =
                    read_json(&run.join(format!("round-{}/eval.json", round.round)))?;
                self.online_evals.push(OnlineEvalRow {
                    task: task.to_string(),
                    variant: s.variant.name().to_string(),
                    seed: s.seed,
                    round: round.round,
                    report,
                });
            }
            self.online.push((task.to_string(), s));
        }
        Ok(())
    }
}

/// (`"{index} {name}"`, from the frames' `subgoal_index` and the episodes' stage names).
/// The strict label counts of an annotated dataset: per operator profile, per subgoal stage,
/// and per stage and operator.
fn label_histogram(task: &str, h: &str, ds: &Path) -> Result<LabelCounts> {
    use std::collections::BTreeMap;
    let d = valuerl_data::Dataset::open(ds)?;
    let mut by: BTreeMap<String, [usize; 3]> = Default::default();
    // Counts per (stage, operator); the per-stage counts are their sums. A stage is named
    // `"{index} {name}"` after the first episode that reaches it.
    let mut by_both: BTreeMap<(usize, String), [usize; 3]> = Default::default();
    let mut names: BTreeMap<usize, String> = Default::default();
    let add = |to: &mut [usize; 3], c: &[usize; 3]| to.iter_mut().zip(c).for_each(|(t, c)| *t += c);
    for m in &d.episodes {
        let q = d.frame_column_f64(m.episode_index, "quality")?;
        let stage = d.frame_column_f64(m.episode_index, "subgoal_index")?;
        let operator = m.operator.clone().unwrap_or_else(|| "unknown".into());
        let e = by.entry(operator.clone()).or_default();
        let mut stages: BTreeMap<usize, [usize; 3]> = Default::default();
        for (&v, &s) in q.iter().zip(&stage) {
            if !(0.0..=2.0).contains(&v) {
                continue;
            }
            e[v as usize] += 1;
            if s >= 0.0 && s.fract() == 0.0 {
                stages.entry(s as usize).or_default()[v as usize] += 1;
            }
        }
        for (s, c) in stages {
            names.entry(s).or_insert_with(|| {
                let name = m.stage_names.get(s).map_or("", String::as_str);
                format!("{s} {name}").trim_end().to_string()
            });
            add(by_both.entry((s, operator.clone())).or_default(), &c);
        }
    }
    let mut by_stage: BTreeMap<usize, [usize; 3]> = Default::default();
    for ((s, _), c) in &by_both {
        add(by_stage.entry(*s).or_default(), c);
    }
    let stage_name = |s: usize| names.get(&s).cloned().unwrap_or_default();
    let row = |g: String, c: [usize; 3]| (task.to_string(), h.to_string(), g, c);
    let both = by_both
        .into_iter()
        .map(|((s, operator), counts)| StageOperatorRow {
            task: task.to_string(),
            history: h.to_string(),
            stage: stage_name(s),
            operator,
            counts,
        })
        .collect();
    Ok(LabelCounts {
        by_operator: by.into_iter().map(|(p, c)| row(p, c)).collect(),
        by_stage: by_stage
            .into_iter()
            .map(|(s, c)| row(stage_name(s), c))
            .collect(),
        by_stage_operator: both,
    })
}

/// What [`label_histogram`] counts.
struct LabelCounts {
    by_operator: Vec<LabelRow>,
    by_stage: Vec<LabelRow>,
    by_stage_operator: Vec<StageOperatorRow>,
}
