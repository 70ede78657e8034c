//! Rounds of online improvement (paper §3.3 and §4.3): in each round the current policy
//! collects rollouts with human intervention; the value-guided variants fine-tune the value
//! estimator on the rollouts mixed with offline data, re-annotate every rollout so far, label
//! action quality and train the residual adapter on the frozen base; DAgger instead
//! retrains the policy on the offline data plus every human-corrected rollout, each frame
//! taken as positive supervision. Every round ends with an evaluation.
//!
//! Run directory layout (`out/`):
//! - `online.json`: the resolved configuration and inputs (a different run in the same
//!   directory is refused, so nothing is overwritten by mistake);
//! - `round-0/eval.json`: the base policy;
//! - `round-k/rollouts/` (LeRobot v3.0), `round-k/value/`, `round-k/adapter/` or
//!   `round-k/policy/` (DAgger), `round-k/eval.json`;
//! - `round-k/done-<unit>.json` once a unit has finished; `summary.json` after each round.
//!
//! Rerunning skips finished units and resumes an interrupted training from its checkpoint;
//! an interrupted collection is collected again identically (seeded), so no rollout is
//! duplicated or lost.

use crate::adapter::AdapterConfig;
use crate::agent::OnlinePolicy;
use crate::collect::{collect, CollectConfig, CollectSummary};
use crate::error::OnlineError;
use crate::loss::AdapterLossConfig;
use crate::train::{load_adapter, train_adapter, AdapterData, AdapterTrainConfig, Control};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use valuerl_core::rng::episode_seeds;
use valuerl_core::runner::{run_indexed, RolloutMeta};
use valuerl_core::Episode;
use valuerl_data::{add_frame_columns, ColumnValues, Dataset};
use valuerl_policy::data::load as load_policy_data;
use valuerl_policy::{EvalConfig, EvalReport, Policy, Variant};
use valuerl_quality::{Preset, Quality};
use valuerl_sim::task::rollout_with;
use valuerl_sim::{SimOptions, Task};

/// The online variants of the paper's Table 2 / Figure 6.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnlineVariant {
    /// Value fine-tuning, strict labels, residual adapter (the paper's Online-Strict).
    OnlineStrict,
    /// The same with soft labels (Online-Soft).
    OnlineSoft,
    /// Strict labels from the no-history estimator (Online-NH): pass that estimator as the
    /// value model.
    OnlineNh,
    /// Dataset aggregation: retrain the policy on offline data plus every corrected rollout.
    Dagger,
}

impl OnlineVariant {
    /// Every variant.
    pub const ALL: [OnlineVariant; 4] = [
        OnlineVariant::OnlineStrict,
        OnlineVariant::OnlineSoft,
        OnlineVariant::OnlineNh,
        OnlineVariant::Dagger,
    ];

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            OnlineVariant::OnlineStrict => "online-strict",
            OnlineVariant::OnlineSoft => "online-soft",
            OnlineVariant::OnlineNh => "online-nh",
            OnlineVariant::Dagger => "dagger",
        }
    }

    /// The quality-label preset of a value-guided variant (none for DAgger).
    pub fn label_preset(self) -> Option<Preset> {
        match self {
            OnlineVariant::OnlineStrict | OnlineVariant::OnlineNh => Some(Preset::Strict),
            OnlineVariant::OnlineSoft => Some(Preset::Soft),
            OnlineVariant::Dagger => None,
        }
    }
}

impl std::str::FromStr for OnlineVariant {
    type Err = OnlineError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        OnlineVariant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| {
                OnlineError::config(
                    "variant",
                    format!(
                        "unknown variant {s:?} (online-strict, online-soft, online-nh, dagger)"
                    ),
                )
            })
    }
}

/// Configuration of an online run; defaults follow the paper scaled to a laptop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineConfig {
    /// The variant.
    pub variant: OnlineVariant,
    /// The task.
    pub task: Task,
    /// Rounds (paper: 3).
    pub rounds: usize,
    /// Seed of rollouts, training batches and initial weights.
    pub seed: u64,
    /// Rollout collection (rollouts per round, the human, the intervention rule).
    pub collect: CollectConfig,
    /// Evaluation episodes after each round.
    pub eval_episodes: usize,
    /// Seed of the evaluation layouts (the same for every round and variant).
    pub eval_seed: u64,
    /// Value fine-tuning steps per round (value-guided variants).
    pub value_steps: u64,
    /// Online : offline episodes in value fine-tuning batches (paper 3:1).
    pub value_online_ratio: f64,
    /// The adapter network.
    pub adapter: AdapterConfig,
    /// The adapter objective.
    pub loss: AdapterLossConfig,
    /// Adapter optimisation (steps per round, batch, online : offline ratio).
    pub train: AdapterTrainConfig,
    /// DAgger: policy retraining steps per round.
    pub dagger_steps: u64,
    /// DAgger: peak learning rate of the retraining (fine-tuning, so below pretraining's).
    pub dagger_lr: f64,
}

impl Default for OnlineConfig {
    fn default() -> Self {
        OnlineConfig {
            variant: OnlineVariant::OnlineStrict,
            task: Task::ChipInsertion,
            rounds: 3,
            seed: 0,
            collect: CollectConfig::default(),
            eval_episodes: 20,
            eval_seed: 1,
            value_steps: 300,
            value_online_ratio: 3.0,
            adapter: AdapterConfig::default(),
            loss: AdapterLossConfig::default(),
            train: AdapterTrainConfig::default(),
            dagger_steps: 900,
            dagger_lr: 2e-4,
        }
    }
}

impl OnlineConfig {
    /// The defaults with the adapter and loss of preset `name` (`paper`, `reference-code`,
    /// `tiny`; see [`AdapterConfig::preset`]); `reference-code` also mixes offline : online
    /// frames 1 : 2 as the release does (the paper: 1 : 3).
    pub fn preset(name: &str) -> Result<Self, OnlineError> {
        let mut cfg = OnlineConfig {
            adapter: AdapterConfig::preset(name)?,
            loss: AdapterLossConfig::preset(name)?,
            ..OnlineConfig::default()
        };
        if name == "reference-code" {
            cfg.train.online_ratio = 2.0;
        }
        Ok(cfg)
    }

    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), OnlineError> {
        if self.rounds == 0 {
            return Err(OnlineError::config("rounds", "must be at least 1"));
        }
        if self.collect.rollouts == 0 {
            return Err(OnlineError::config(
                "collect.rollouts",
                "must be at least 1",
            ));
        }
        if self.collect.human == valuerl_core::OperatorProfile::Policy {
            return Err(OnlineError::config(
                "collect.human",
                "must be a human profile: expert, average or novice",
            ));
        }
        if self.eval_episodes == 0 {
            return Err(OnlineError::config("eval_episodes", "must be at least 1"));
        }
        if !(self.value_online_ratio.is_finite() && self.value_online_ratio > 0.0) {
            return Err(OnlineError::config(
                "value_online_ratio",
                "must be a positive number",
            ));
        }
        if !(self.dagger_lr.is_finite() && self.dagger_lr > 0.0) {
            return Err(OnlineError::config(
                "dagger_lr",
                "must be a positive number",
            ));
        }
        self.adapter.validate()?;
        self.loss.validate()?;
        self.train.validate()
    }
}

/// What an online run starts from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnlineInputs {
    /// The frozen base policy (run directory).
    pub policy: PathBuf,
    /// The value estimator (run directory); required by the value-guided variants.
    pub value: Option<PathBuf>,
    /// Offline datasets (`D_off`); empty: the base policy's training datasets.
    pub offline: Vec<PathBuf>,
    /// An evaluation report (`eval.json`) of this base policy made with this run's
    /// evaluation settings (task, episodes, evaluation seed), such as the offline study's:
    /// taken as round 0 instead of evaluating the base policy again. Round 0 is then the
    /// same report (the rollouts are deterministic in the policy and the seed), so this is
    /// not part of the run's record and changes no result.
    #[serde(skip)]
    pub base_eval: Option<PathBuf>,
}

/// One round's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundSummary {
    /// Round (0 = the base policy before any online data).
    pub round: usize,
    /// Evaluation of the policy at the end of the round.
    pub success_rate: f64,
    /// Its 95% Wilson interval.
    pub success_ci95: (f64, f64),
    /// Successes / episodes of that evaluation.
    pub successes: usize,
    /// Evaluation episodes.
    pub episodes: usize,
    /// Subgoals completed in that evaluation, mean and 95% interval
    /// ([`EvalReport::subgoals_completed`]); absent in summaries written before the field.
    #[serde(default)]
    pub subgoals_completed: Option<(f64, (f64, f64))>,
    /// The round's rollout collection (none for round 0).
    pub collected: Option<CollectSummary>,
    /// Fraction of the labelled online frames that are High (`D_on+`), value-guided variants.
    pub online_high_fraction: Option<f64>,
    /// Mean gate on `D_on+` / `D_on-` / `D_off` samples at the adapter's last logged step.
    pub gate_means: Option<[Option<f64>; 3]>,
}

/// `summary.json` of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnlineSummary {
    /// The variant.
    pub variant: OnlineVariant,
    /// The task.
    pub task: String,
    /// Seeds: run and evaluation.
    pub seed: u64,
    /// Seed of the evaluation layouts.
    pub eval_seed: u64,
    /// Round 0 (the base) and every finished round.
    pub rounds: Vec<RoundSummary>,
}

/// Progress of a run.
#[derive(Debug, Clone, PartialEq)]
pub enum RunEvent<'a> {
    /// A unit of a round starts (`collect`, `value`, `label`, `adapter`, `policy`, `eval`),
    /// with its amount of work (rollouts, steps or episodes).
    Start {
        /// Round.
        round: usize,
        /// Unit.
        unit: &'a str,
        /// Items of work.
        total: u64,
    },
    /// One item of work finished.
    Tick,
    /// A unit finished.
    Done {
        /// Round.
        round: usize,
        /// Unit.
        unit: &'a str,
    },
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct RunRecord {
    config: OnlineConfig,
    inputs: OnlineInputs,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OnlineError> {
    Ok(valuerl_fs::write(path, bytes)?)
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<(), OnlineError> {
    let bytes = serde_json::to_vec_pretty(v).map_err(|e| OnlineError::data(path, e.to_string()))?;
    write_atomic(path, &bytes)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, OnlineError> {
    let text = std::fs::read_to_string(path).map_err(OnlineError::io(path))?;
    serde_json::from_str(&text).map_err(|e| OnlineError::data(path, e.to_string()))
}

/// The round directory.
pub fn round_dir(out: &Path, round: usize) -> PathBuf {
    out.join(format!("round-{round}"))
}

fn done_path(out: &Path, round: usize, unit: &str) -> PathBuf {
    round_dir(out, round).join(format!("done-{unit}.json"))
}

/// A recorded evaluation episode and the gate of each of its steps (empty without adapter).
pub type TracedEpisode = (Episode, Vec<f32>);

/// Evaluate `policy` on `cfg.eval_episodes` seeded layouts (the offline evaluation's
/// protocol, so numbers are comparable across rounds and variants). `record` keeps the
/// first episodes with the gate trace of each (for the gate plot).
pub fn evaluate_online(
    policy: &OnlinePolicy,
    task: Task,
    episodes: usize,
    eval_seed: u64,
    threads: usize,
    record: usize,
    on_done: &(dyn Fn(bool) + Sync),
) -> Result<(EvalReport, Vec<TracedEpisode>), OnlineError> {
    let uses_images = policy.base.meta().config.model.use_images;
    let image_size = if uses_images {
        policy.base.meta().config.model.vit.image_size as u32
    } else {
        SimOptions::default().image_size
    };
    let run = |i: usize| -> (Episode, Option<String>, Vec<f32>) {
        let opts = SimOptions {
            image_size,
            render: uses_images || i < record,
            actuation_noise: None,
        };
        let meta = RolloutMeta {
            episode_index: i,
            operator: Some("policy".into()),
            seeds: episode_seeds(eval_seed, task.name(), i as u64),
        };
        let mut a = policy.clone();
        let ep = rollout_with(task, &opts, meta, &mut a);
        let mut trace = a.gate_trace;
        trace.truncate(ep.frames.len());
        (ep, a.last_error, trace)
    };
    let results = run_indexed(episodes, threads, run, |(ep, _, _)| {
        on_done(ep.meta.success)
    });
    let mut traces = Vec::new();
    let mut eps = Vec::with_capacity(results.len());
    for (i, (ep, err, trace)) in results.into_iter().enumerate() {
        if i < record {
            traces.push((ep.clone(), trace));
        }
        eps.push((ep, err));
    }
    let ecfg = EvalConfig {
        task,
        episodes,
        seed: eval_seed,
        threads,
        sampler: policy.base.sampler,
        quality: policy.base.quality,
        record: 0,
        image_size,
        guidance: policy.base.guidance,
        mode_choice: policy.base.mode_choice,
    };
    let (report, _) = valuerl_policy::summarize("online", true, &ecfg, eps)?;
    Ok((report, traces))
}

/// Labels every rollout dataset in `roots` jointly (global percentiles over all of them) with
/// `preset` from their `value` column and intervention flags, writing `column`; returns the
/// fraction of High frames.
pub fn label_rollouts(roots: &[PathBuf], preset: Preset, column: &str) -> Result<f64, OnlineError> {
    let cfg = preset.config();
    let mut values = Vec::new();
    let mut flags = Vec::new();
    let mut index = Vec::new();
    let sets: Vec<Dataset> = roots
        .iter()
        .map(|r| Dataset::open(r))
        .collect::<Result<_, _>>()?;
    for (d, ds) in sets.iter().enumerate() {
        for m in &ds.episodes {
            values.push(ds.frame_column_f64(m.episode_index, "value")?);
            let ep = ds.episode(m.episode_index, false)?;
            flags.push(ep.frames.iter().map(|f| f.intervention).collect::<Vec<_>>());
            index.push((d, m.episode_index));
        }
    }
    let out = valuerl_quality::label(&values, Some(&flags), &cfg)?;
    let mut per_set: Vec<BTreeMap<usize, Vec<i64>>> = vec![BTreeMap::new(); sets.len()];
    let (mut high, mut total) = (0usize, 0usize);
    for ((d, e), labels) in index.into_iter().zip(&out.labels) {
        high += labels.iter().filter(|q| **q == Quality::High).count();
        total += labels.len();
        per_set[d].insert(e, labels.iter().map(|q| i64::from(q.index())).collect());
    }
    for (ds, col) in sets.iter().zip(per_set) {
        add_frame_columns(ds, &[(column.to_string(), ColumnValues::I64(col))])?;
    }
    Ok(high as f64 / total.max(1) as f64)
}

/// Every frame of every rollout labelled High (DAgger's positive supervision).
fn label_all_high(roots: &[PathBuf], column: &str) -> Result<(), OnlineError> {
    for r in roots {
        let ds = Dataset::open(r)?;
        let col: BTreeMap<usize, Vec<i64>> = ds
            .episodes
            .iter()
            .map(|m| {
                (
                    m.episode_index,
                    vec![i64::from(Quality::High.index()); m.length],
                )
            })
            .collect();
        add_frame_columns(&ds, &[(column.to_string(), ColumnValues::I64(col))])?;
    }
    Ok(())
}

/// Run (or resume) the online rounds of `cfg` from `inputs` into `out`. `on_event` sees
/// progress and may stop the run (as an interruption would) by returning
/// [`Control::Stop`]; a later call resumes.
///
/// `tick` is called once per finished rollout or evaluation episode, from worker threads.
/// Returns `None` when stopped before the last round finished.
pub fn run_online(
    cfg: &OnlineConfig,
    inputs: &OnlineInputs,
    out: &Path,
    on_event: &mut dyn FnMut(&RunEvent<'_>) -> Control,
    tick: &(dyn Fn() + Sync),
) -> Result<Option<OnlineSummary>, OnlineError> {
    cfg.validate()?;
    let vg = cfg.variant.label_preset();
    if vg.is_some() && inputs.value.is_none() {
        return Err(OnlineError::config(
            "value",
            format!("variant {} needs a value estimator", cfg.variant.name()),
        ));
    }
    std::fs::create_dir_all(out).map_err(OnlineError::io(out))?;
    let base = Policy::load(&inputs.policy)?;
    let mut inputs = inputs.clone();
    if inputs.offline.is_empty() {
        inputs.offline = base.meta().datasets.clone();
    }
    let record = RunRecord {
        config: cfg.clone(),
        inputs: OnlineInputs {
            base_eval: None,
            ..inputs.clone()
        },
    };
    let rp = out.join("online.json");
    if rp.exists() {
        let old: RunRecord = read_json(&rp)?;
        if old != record {
            return Err(OnlineError::data(
                &rp,
                "this directory holds an online run with another configuration or inputs; \
                 use a new --out (nothing was changed)",
            ));
        }
    } else {
        write_json(&rp, &record)?;
    }
    let threads = cfg.collect.threads;
    let mut summary = OnlineSummary {
        variant: cfg.variant,
        task: cfg.task.name().to_string(),
        seed: cfg.seed,
        eval_seed: cfg.eval_seed,
        rounds: Vec::new(),
    };
    // Round 0: the base policy (its given evaluation, or evaluated here).
    if let Some(p) = &inputs.base_eval {
        seed_round0(cfg, out, p)?;
    }
    let base_agent = OnlinePolicy::new(base.clone(), None);
    let r0 = eval_unit(cfg, out, 0, &base_agent, threads, on_event, tick)?;
    summary.rounds.push(RoundSummary {
        round: 0,
        success_rate: r0.success_rate,
        success_ci95: r0.success_ci95,
        successes: r0.successes,
        episodes: r0.episodes,
        subgoals_completed: r0.subgoals_completed(),
        collected: None,
        online_high_fraction: None,
        gate_means: None,
    });
    write_json(&out.join("summary.json"), &summary)?;
    let mut current = base_agent;
    let mut value_dir = inputs.value.clone();
    let mut rollouts: Vec<PathBuf> = Vec::new();
    let quality_column = base.meta().config.quality_column.clone();
    for round in 1..=cfg.rounds {
        let rd = round_dir(out, round);
        std::fs::create_dir_all(&rd).map_err(OnlineError::io(&rd))?;
        // 1. Rollouts with intervention by the current policy.
        let ro = rd.join("rollouts");
        let dp = done_path(out, round, "collect");
        let collected: CollectSummary = if dp.exists() {
            read_json(&dp)?
        } else {
            if stop(on_event(&RunEvent::Start {
                round,
                unit: "collect",
                total: cfg.collect.rollouts as u64,
            })) {
                return Ok(None);
            }
            let mut ccfg = cfg.collect.clone();
            ccfg.threads = threads;
            let s = collect(&current, cfg.task, &ccfg, cfg.seed, round, &ro, &|_| tick())?;
            write_json(&dp, &s)?;
            if stop(on_event(&RunEvent::Done {
                round,
                unit: "collect",
            })) {
                return Ok(None);
            }
            s
        };
        rollouts.push(ro);
        let mut high_fraction = None;
        let mut gate_means = None;
        match vg {
            Some(preset) => {
                // 2. Value fine-tuning on online : offline at value_online_ratio : 1.
                let vd = rd.join("value");
                let prev = value_dir
                    .clone()
                    .ok_or_else(|| OnlineError::config("value", "missing"))?;
                let dp = done_path(out, round, "value");
                if !dp.exists() {
                    let (_, _, mut vcfg) =
                        valuerl_value::train::load_model(&prev, &valuerl_nn::Device::Cpu)?;
                    vcfg.train.steps = cfg.value_steps;
                    vcfg.train.warmup_steps = vcfg.train.warmup_steps.min(cfg.value_steps / 10);
                    vcfg.train.seed = cfg.seed ^ (round as u64);
                    if stop(on_event(&RunEvent::Start {
                        round,
                        unit: "value",
                        total: cfg.value_steps,
                    })) {
                        return Ok(None);
                    }
                    let mut data = Vec::new();
                    let mut ratios = Vec::new();
                    for r in &rollouts {
                        data.push(valuerl_value::data::load_dataset(r, &vcfg)?);
                        ratios.push(cfg.value_online_ratio / rollouts.len() as f64);
                    }
                    for r in &inputs.offline {
                        data.push(valuerl_value::data::load_dataset(r, &vcfg)?);
                        ratios.push(1.0 / inputs.offline.len() as f64);
                    }
                    let mut stopped = false;
                    let o = valuerl_value::train::train_from(
                        &vcfg,
                        &data,
                        &ratios,
                        &vd,
                        true,
                        Some(&prev),
                        &mut |e| {
                            if matches!(e, valuerl_value::train::Event::Step { .. })
                                && stop(on_event(&RunEvent::Tick))
                            {
                                stopped = true;
                                return valuerl_value::train::Control::Stop;
                            }
                            valuerl_value::train::Control::Continue
                        },
                    )?;
                    if stopped || !o.finished {
                        return Ok(None);
                    }
                    write_json(&dp, &serde_json::json!({"steps": o.steps}))?;
                    on_event(&RunEvent::Done {
                        round,
                        unit: "value",
                    });
                }
                value_dir = Some(vd.clone());
                // 3. Re-annotate every rollout so far and label quality jointly.
                let dp = done_path(out, round, "label");
                if dp.exists() {
                    let v: serde_json::Value = read_json(&dp)?;
                    high_fraction = v["high_fraction"].as_f64();
                } else {
                    on_event(&RunEvent::Start {
                        round,
                        unit: "label",
                        total: rollouts.len() as u64,
                    });
                    let (model, _store, vcfg) =
                        valuerl_value::train::load_model(&vd, &valuerl_nn::Device::Cpu)?;
                    for r in &rollouts {
                        valuerl_value::annotate::annotate_dataset(
                            &model,
                            &vcfg,
                            r,
                            Default::default(),
                            &mut |_, _| {},
                        )?;
                        on_event(&RunEvent::Tick);
                    }
                    let f = label_rollouts(&rollouts, preset, "quality")?;
                    high_fraction = Some(f);
                    write_json(&dp, &serde_json::json!({"high_fraction": f}))?;
                    on_event(&RunEvent::Done {
                        round,
                        unit: "label",
                    });
                }
                // 4. The residual adapter on the frozen base.
                let ad = rd.join("adapter");
                let dp = done_path(out, round, "adapter");
                if !dp.exists() {
                    if stop(on_event(&RunEvent::Start {
                        round,
                        unit: "adapter",
                        total: cfg.train.steps,
                    })) {
                        return Ok(None);
                    }
                    let mut offcfg = base.meta().config.clone();
                    offcfg.variant = Variant::Bc;
                    let offline = load_policy_data(&inputs.offline, &mut offcfg)?;
                    let mut oncfg = base.meta().config.clone();
                    oncfg.variant = Variant::VgStrict;
                    oncfg.quality_column = "quality".into();
                    let online = load_policy_data(&rollouts, &mut oncfg)?;
                    let data = AdapterData::join(offline, online)?;
                    let init = current.adapter.clone();
                    let mut tr = cfg.train.clone();
                    tr.seed = cfg.seed ^ ((round as u64) << 8);
                    let o = train_adapter(
                        &base,
                        &data,
                        &cfg.adapter,
                        &cfg.loss,
                        &tr,
                        &ad,
                        true,
                        init.as_ref(),
                        &mut |_, _| {
                            if stop(on_event(&RunEvent::Tick)) {
                                Control::Stop
                            } else {
                                Control::Continue
                            }
                        },
                    )?;
                    if !o.finished {
                        return Ok(None);
                    }
                    let gm = o.last.map(|p| {
                        [
                            p.gate_mean_online_high,
                            p.gate_mean_online_other,
                            p.gate_mean_offline,
                        ]
                    });
                    write_json(
                        &dp,
                        &serde_json::json!({"steps": o.steps, "gate_means": gm}),
                    )?;
                    on_event(&RunEvent::Done {
                        round,
                        unit: "adapter",
                    });
                }
                let v: serde_json::Value = read_json(&dp)?;
                gate_means = serde_json::from_value(v["gate_means"].clone()).ok();
                current = OnlinePolicy::new(base.clone(), Some(load_adapter(&ad)?));
            }
            None => {
                // DAgger: every rollout frame is positive supervision; retrain the policy.
                let pd = rd.join("policy");
                let dp = done_path(out, round, "policy");
                if !dp.exists() {
                    if stop(on_event(&RunEvent::Start {
                        round,
                        unit: "policy",
                        total: cfg.dagger_steps,
                    })) {
                        return Ok(None);
                    }
                    let mut pcfg = base.meta().config.clone();
                    if pcfg.variant.quality_conditioned() {
                        label_all_high(&rollouts, &quality_column)?;
                    }
                    pcfg.train.steps = cfg.dagger_steps;
                    pcfg.train.lr = cfg.dagger_lr;
                    pcfg.train.warmup_steps = pcfg.train.warmup_steps.min(cfg.dagger_steps / 10);
                    pcfg.train.seed = cfg.seed ^ ((round as u64) << 8);
                    let mut roots = inputs.offline.clone();
                    roots.extend(rollouts.iter().cloned());
                    let data = load_policy_data(&roots, &mut pcfg)?;
                    let mut stopped = false;
                    let o = valuerl_policy::train_from(
                        &pcfg,
                        &data,
                        &pd,
                        true,
                        Some(&current.base),
                        &mut |e| {
                            if matches!(e, valuerl_policy::Event::Step { .. })
                                && stop(on_event(&RunEvent::Tick))
                            {
                                stopped = true;
                                return valuerl_policy::Control::Stop;
                            }
                            valuerl_policy::Control::Continue
                        },
                    )?;
                    if stopped || !o.finished {
                        return Ok(None);
                    }
                    write_json(&dp, &serde_json::json!({"steps": o.steps}))?;
                    on_event(&RunEvent::Done {
                        round,
                        unit: "policy",
                    });
                }
                current = OnlinePolicy::new(Policy::load(&pd)?, None);
            }
        }
        // 5. Evaluation of the round's policy.
        let r = eval_unit(cfg, out, round, &current, threads, on_event, tick)?;
        summary.rounds.push(RoundSummary {
            round,
            success_rate: r.success_rate,
            success_ci95: r.success_ci95,
            successes: r.successes,
            episodes: r.episodes,
            subgoals_completed: r.subgoals_completed(),
            collected: Some(collected),
            online_high_fraction: high_fraction,
            gate_means,
        });
        write_json(&out.join("summary.json"), &summary)?;
    }
    Ok(Some(summary))
}

/// Write the given evaluation of the base policy as round 0's (unless round 0 is already
/// there), after checking that it was made with this run's evaluation settings.
fn seed_round0(cfg: &OnlineConfig, out: &Path, report: &Path) -> Result<(), OnlineError> {
    let rd = round_dir(out, 0);
    let path = rd.join("eval.json");
    if path.exists() {
        return Ok(());
    }
    let mut r: EvalReport = read_json(report)?;
    let mismatch = if r.task != cfg.task.name() {
        Some(("task", r.task.clone(), cfg.task.name().to_string()))
    } else if r.episodes != cfg.eval_episodes {
        Some((
            "episodes",
            r.episodes.to_string(),
            cfg.eval_episodes.to_string(),
        ))
    } else if r.seed != cfg.eval_seed {
        Some(("seed", r.seed.to_string(), cfg.eval_seed.to_string()))
    } else {
        None
    };
    if let Some((field, got, want)) = mismatch {
        return Err(OnlineError::data(
            report,
            format!("base evaluation: {field} is {got} but this run evaluates with {want}"),
        ));
    }
    r.subject = format!("{} round 0", cfg.variant.name());
    std::fs::create_dir_all(&rd).map_err(OnlineError::io(&rd))?;
    write_json(&path, &r)
}

fn stop(c: Control) -> bool {
    c == Control::Stop
}

fn eval_unit(
    cfg: &OnlineConfig,
    out: &Path,
    round: usize,
    policy: &OnlinePolicy,
    threads: usize,
    on_event: &mut dyn FnMut(&RunEvent<'_>) -> Control,
    tick: &(dyn Fn() + Sync),
) -> Result<EvalReport, OnlineError> {
    let rd = round_dir(out, round);
    std::fs::create_dir_all(&rd).map_err(OnlineError::io(&rd))?;
    let path = rd.join("eval.json");
    if path.exists() {
        return read_json(&path);
    }
    on_event(&RunEvent::Start {
        round,
        unit: "eval",
        total: cfg.eval_episodes as u64,
    });
    let (mut report, _) = evaluate_online(
        policy,
        cfg.task,
        cfg.eval_episodes,
        cfg.eval_seed,
        threads,
        0,
        &|_| tick(),
    )?;
    report.subject = format!("{} round {round}", cfg.variant.name());
    write_json(&path, &report)?;
    on_event(&RunEvent::Done {
        round,
        unit: "eval",
    });
    Ok(report)
}
