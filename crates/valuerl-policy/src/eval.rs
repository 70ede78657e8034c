//! Evaluation in simulation (§4.2): roll a subject out for `episodes` seeded layouts in
//! parallel and report the success rate with a 95% Wilson interval, episode lengths and the
//! failure breakdown by stage (for chip insertion also grouped as the paper's Figure 5b: grasp,
//! adjust and insert errors). Layouts derive from `(seed, task, episode)` only, so every
//! subject meets the same layouts, and results do not depend on the thread count.

use crate::error::PolicyError;
use crate::policy::{ModeChoice, Policy, PolicyAgent, Quality, Sampler};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use valuerl_core::rng::{episode_seeds, stream_rng};
use valuerl_core::runner::{run_indexed, RolloutMeta};
use valuerl_core::{
    ActionChunk, Agent, Env, Episode, Observation, OperatorProfile, Shard, StepInfo,
};
use valuerl_sim::task::{action_bounds, rollout_with};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

/// What is evaluated.
#[derive(Debug, Clone, PartialEq)]
pub enum EvalSubject {
    /// A trained policy (run directory).
    Policy(PathBuf),
    /// A scripted operator (the data's teleoperators, as references).
    Scripted(OperatorProfile),
    /// Uniformly random actions within the task's bounds.
    Random,
}

impl EvalSubject {
    /// A short name for reports.
    pub fn name(&self) -> String {
        match self {
            EvalSubject::Policy(p) => p.display().to_string(),
            EvalSubject::Scripted(p) => format!("scripted-{}", p.name()),
            EvalSubject::Random => "random".into(),
        }
    }
}

/// Evaluation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// The task.
    pub task: Task,
    /// Episodes (layouts).
    pub episodes: usize,
    /// Seed of the layouts and of the policy's noise.
    pub seed: u64,
    /// Worker threads (0 = all cores).
    pub threads: usize,
    /// Sampler of a learned policy.
    pub sampler: Sampler,
    /// Quality prompt of a value-guided policy (the paper deploys High).
    pub quality: Quality,
    /// Keep the frames (with images) of the first `record` episodes.
    pub record: usize,
    /// Camera image size of recorded rollouts (a policy that uses images gets its own size).
    pub image_size: u32,
    /// Classifier-free guidance weight over the quality prompt ([`Policy::guidance`]);
    /// 1 (the paper's plain conditioning) is left out of the serialised config.
    #[serde(skip_serializing_if = "is_one")]
    pub guidance: f64,
    /// How a policy with several action modes picks its candidate ([`Policy::mode_choice`]);
    /// the default (sample) is left out of the serialised config.
    #[serde(default, skip_serializing_if = "is_sample")]
    pub mode_choice: ModeChoice,
}

fn is_sample(c: &ModeChoice) -> bool {
    *c == ModeChoice::Sample
}

fn is_one(w: &f64) -> bool {
    *w == 1.0
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            task: Task::ChipInsertion,
            episodes: 50,
            seed: 0,
            threads: 0,
            sampler: Sampler::default(),
            quality: Quality::High,
            record: 0,
            image_size: 64,
            guidance: 1.0,
            mode_choice: ModeChoice::Sample,
        }
    }
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Episode (layout) index.
    pub index: usize,
    /// Whether the task was completed.
    pub success: bool,
    /// Steps.
    pub length: usize,
    /// Furthest stage reached (the one not completed, for a failure).
    pub final_stage: usize,
    /// Its name.
    pub final_stage_name: String,
    /// An error that stopped the policy (an observation it could not use).
    pub error: Option<String>,
}

/// The evaluation summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// What was evaluated.
    pub subject: String,
    /// Task name.
    pub task: String,
    /// Sampler (learned policies).
    pub sampler: Option<String>,
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// 95% Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean episode length (steps).
    pub mean_length: f64,
    /// Mean length of successful episodes.
    pub mean_success_length: Option<f64>,
    /// Failed episodes by the furthest stage they reached.
    pub failures_by_stage: BTreeMap<String, usize>,
    /// Failed episodes by error group (chip insertion: grasp / adjust / insert error, as the
    /// paper's Figure 5b; block disassembly: the kind of subgoal: grasp / pull / place).
    pub failure_groups: BTreeMap<String, usize>,
    /// Seed of the layouts.
    pub seed: u64,
    /// Per-episode results.
    pub per_episode: Vec<EpisodeResult>,
}

impl EvalReport {
    /// Subgoals completed: the mean over episodes of the furthest stage reached (0: the first
    /// subgoal never completed; a success ends at the last stage), with its 95% normal
    /// interval `mean +- 1.96 sd / sqrt(n)`. A finer measure than success that still ranks
    /// policies when few succeed. `None` without episodes.
    pub fn subgoals_completed(&self) -> Option<(f64, (f64, f64))> {
        let stages: Vec<f64> = self
            .per_episode
            .iter()
            .map(|e| e.final_stage as f64)
            .collect();
        valuerl_metrics::mean_normal_interval(&stages, 1.96)
    }
}

/// Uniform random actions within bounds; chunks of one action.
#[derive(Debug, Clone)]
pub struct RandomAgent {
    bounds: Vec<(f32, f32)>,
    rng: rand_chacha::ChaCha8Rng,
}

impl RandomAgent {
    /// An agent for `task`.
    pub fn new(task: Task) -> Self {
        RandomAgent {
            bounds: action_bounds(task),
            rng: stream_rng(0),
        }
    }
}

impl<E: Env> Agent<E> for RandomAgent {
    fn reset(&mut self, seed: u64) {
        self.rng = stream_rng(seed);
    }
    fn act(&mut self, _env: &E, _obs: &Observation, _info: &StepInfo) -> Option<ActionChunk> {
        let a = self
            .bounds
            .iter()
            .map(|&(lo, hi)| self.rng.gen_range(lo..=hi))
            .collect();
        Some(ActionChunk { actions: vec![a] })
    }
}

/// The failure group of a stage name (see [`EvalReport::failure_groups`]).
pub fn failure_group(task: Task, stage: usize, stage_name: &str) -> String {
    match task {
        Task::ChipInsertion => match stage {
            0 | 2 => "grasp error".into(),
            1 => "adjust error".into(),
            _ => "insert error".into(),
        },
        Task::BlockDisassembly => stage_name
            .split_whitespace()
            .next()
            .unwrap_or("unknown")
            .to_string(),
    }
}

/// Evaluate `subject`; returns the report and the recorded episodes (the first
/// `cfg.record`, with images). `on_done` is called once per finished episode (progress).
pub fn evaluate(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    on_done: &(dyn Fn(bool) + Sync),
) -> Result<(EvalReport, Vec<Episode>), PolicyError> {
    if cfg.episodes == 0 {
        return Err(PolicyError::config("episodes", "must be at least 1"));
    }
    let (results, is_policy) = rollouts(subject, cfg, Shard::all(), on_done)?;
    let results = results.into_iter().map(|(_, ep, e)| (ep, e)).collect();
    summarize(&subject.name(), is_policy, cfg, results)
}

/// The per-episode results of the episodes (layouts) of `shard` among the `cfg.episodes`,
/// by index: each episode's layout and noise come from its own index, so the shards of a
/// split together give exactly the episodes of [`evaluate`]; [`EvalReport::from_results`]
/// makes the report from them. Nothing is recorded.
pub fn evaluate_shard(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    shard: Shard,
    on_done: &(dyn Fn(bool) + Sync),
) -> Result<Vec<EpisodeResult>, PolicyError> {
    let cfg = EvalConfig {
        record: 0,
        ..cfg.clone()
    };
    let (results, _) = rollouts(subject, &cfg, shard, on_done)?;
    Ok(results
        .into_iter()
        .map(|(i, ep, error)| episode_result(i, &ep, error))
        .collect())
}

/// The rollouts `(index, episode, error that ended it)` of the episodes of `shard`, in index
/// order, and whether the subject is a learned policy.
#[allow(clippy::type_complexity)]
fn rollouts(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    shard: Shard,
    on_done: &(dyn Fn(bool) + Sync),
) -> Result<(Vec<(usize, Episode, Option<String>)>, bool), PolicyError> {
    enum Loaded {
        Policy(Box<Policy>),
        Scripted(OperatorProfile),
        Random,
    }
    let loaded = match subject {
        EvalSubject::Policy(dir) => {
            let mut p = Policy::load(dir)?;
            p.sampler = cfg.sampler;
            p.quality = cfg.quality;
            p.guidance = cfg.guidance;
            p.mode_choice = cfg.mode_choice;
            Loaded::Policy(Box::new(p))
        }
        EvalSubject::Scripted(p) => Loaded::Scripted(*p),
        EvalSubject::Random => Loaded::Random,
    };
    let uses_images = matches!(&loaded, Loaded::Policy(p) if p.meta().config.model.use_images);
    // A policy that sees images gets them at the size it was trained on.
    let image_size = match &loaded {
        Loaded::Policy(p) if uses_images => p.meta().config.model.vit.image_size as u32,
        _ => cfg.image_size,
    };
    let is_policy = matches!(&loaded, Loaded::Policy(_));
    let task = cfg.task;
    let run = |i: usize| -> (Episode, Option<String>) {
        let opts = SimOptions {
            image_size,
            render: uses_images || i < cfg.record,
            actuation_noise: None,
        };
        let seeds = episode_seeds(cfg.seed, task.name(), i as u64);
        let meta = |op: &str| RolloutMeta {
            episode_index: i,
            operator: Some(op.to_string()),
            seeds,
        };
        match &loaded {
            Loaded::Scripted(profile) => (
                demonstration(
                    task,
                    &opts,
                    cfg.seed,
                    i,
                    &OperatorMix::default(),
                    Some(*profile),
                ),
                None,
            ),
            Loaded::Random => {
                let mut a = RandomAgent::new(task);
                (rollout_with(task, &opts, meta("random"), &mut a), None)
            }
            Loaded::Policy(p) => {
                let mut a = PolicyAgent::new((**p).clone());
                let ep = rollout_with(task, &opts, meta("policy"), &mut a);
                (ep, a.last_error)
            }
        }
    };
    let indices: Vec<usize> = shard.positions(cfg.episodes).collect();
    let results = run_indexed(
        indices.len(),
        cfg.threads,
        |k| {
            let (ep, error) = run(indices[k]);
            (indices[k], ep, error)
        },
        |(_, ep, _)| on_done(ep.meta.success),
    );
    Ok((results, is_policy))
}

/// The report of finished evaluation rollouts `(episode, error that ended it)` in episode
/// order, and the first `cfg.record` episodes (for agents evaluated outside [`evaluate`],
/// such as an adapted online policy). `is_policy` records `cfg.sampler` in the report.
pub fn summarize(
    subject: &str,
    is_policy: bool,
    cfg: &EvalConfig,
    results: Vec<(Episode, Option<String>)>,
) -> Result<(EvalReport, Vec<Episode>), PolicyError> {
    let mut per_episode = Vec::with_capacity(results.len());
    let mut recorded = Vec::new();
    for (i, (ep, error)) in results.into_iter().enumerate() {
        per_episode.push(episode_result(i, &ep, error));
        if i < cfg.record {
            recorded.push(ep);
        }
    }
    Ok((
        EvalReport::from_results(subject, is_policy, cfg, per_episode)?,
        recorded,
    ))
}

/// What the report keeps of episode `index`.
fn episode_result(index: usize, ep: &Episode, error: Option<String>) -> EpisodeResult {
    // The furthest subgoal reached is the one the episode failed to complete (a drop can
    // send the world back to an earlier stage; that is not where progress stopped).
    let stage = ep.frames.iter().map(|f| f.stage).max().unwrap_or(0);
    let name = ep
        .meta
        .stage_names
        .get(stage)
        .cloned()
        .unwrap_or_else(|| format!("stage {stage}"));
    EpisodeResult {
        index,
        success: ep.meta.success,
        length: ep.frames.len(),
        final_stage: stage,
        final_stage_name: name,
        error,
    }
}

impl EvalReport {
    /// The report of the per-episode results of `subject` (indices `0..n`, each once, in any
    /// order: the results of [`evaluate_shard`] over every shard of a split, concatenated);
    /// `is_policy` records `cfg.sampler`.
    pub fn from_results(
        subject: &str,
        is_policy: bool,
        cfg: &EvalConfig,
        mut per_episode: Vec<EpisodeResult>,
    ) -> Result<EvalReport, PolicyError> {
        let task = cfg.task;
        per_episode.sort_by_key(|e| e.index);
        let n = per_episode.len();
        if n == 0 {
            return Err(PolicyError::config("episodes", "must be at least 1"));
        }
        if let Some((k, e)) = per_episode.iter().enumerate().find(|(k, e)| e.index != *k) {
            return Err(PolicyError::config(
                "episodes",
                format!(
                    "the results of {n} episodes must have the indices 0..{n} once each, but \
                     position {k} holds episode {}",
                    e.index
                ),
            ));
        }
        let mut failures_by_stage = BTreeMap::new();
        let mut failure_groups = BTreeMap::new();
        for e in per_episode.iter().filter(|e| !e.success) {
            *failures_by_stage
                .entry(e.final_stage_name.clone())
                .or_insert(0) += 1;
            *failure_groups
                .entry(failure_group(task, e.final_stage, &e.final_stage_name))
                .or_insert(0) += 1;
        }
        let successes = per_episode.iter().filter(|e| e.success).count();
        let ci =
            valuerl_metrics::wilson_interval(successes as u64, n as u64, 1.959_963_984_540_054)?;
        let lens: Vec<f64> = per_episode
            .iter()
            .filter(|e| e.success)
            .map(|e| e.length as f64)
            .collect();
        Ok(EvalReport {
            subject: subject.to_string(),
            task: task.name().to_string(),
            sampler: is_policy.then(|| cfg.sampler.to_string()),
            episodes: n,
            successes,
            success_rate: successes as f64 / n as f64,
            success_ci95: ci,
            mean_length: per_episode.iter().map(|e| e.length as f64).sum::<f64>() / n as f64,
            mean_success_length: (!lens.is_empty())
                .then(|| lens.iter().sum::<f64>() / lens.len() as f64),
            failures_by_stage,
            failure_groups,
            seed: cfg.seed,
            per_episode,
        })
    }
}

/// A text table of reports (one row each).
pub fn format_table(reports: &[EvalReport]) -> String {
    let mut s = format!(
        "{:<40} {:>8} {:>10} {:>17} {:>9}  failures\n",
        "subject", "episodes", "success", "95% CI", "mean len"
    );
    for r in reports {
        let groups: Vec<String> = r
            .failure_groups
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect();
        s.push_str(&format!(
            "{:<40} {:>8} {:>9.1}% {:>7.1}%-{:>6.1}% {:>9.1}  {}\n",
            r.subject,
            r.episodes,
            100.0 * r.success_rate,
            100.0 * r.success_ci95.0,
            100.0 * r.success_ci95.1,
            r.mean_length,
            groups.join(", ")
        ));
    }
    s
}
