//! One function per stage: each turns its [`TaskPlan`] units into [`Unit`]s (the fingerprint
//! of their inputs and the work that makes them, calling the library and CLI-shared
//! functions directly), runs them through the [`Runner`], and returns their fingerprints for
//! the stages downstream.

use super::config::{Estimator, StudyConfig};
use super::plan::{seed_for, Data, Reference, Stage, TaskPlan};
use super::shards;
use super::units::{Runner, Unit};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::Path;
use valuerl_core::{EnvSpec, OperatorProfile};
use valuerl_online::{OnlineConfig, OnlineInputs};
use valuerl_policy::{EpisodeResult, EvalConfig, EvalSubject, PolicyConfig};
use valuerl_quality::Preset;
use valuerl_value::ValueConfig;

/// One task's study: its config, units, environment and evaluation settings.
pub struct TaskStudy<'a> {
    /// The study's config.
    pub cfg: &'a StudyConfig,
    /// The task's units.
    pub plan: &'a TaskPlan,
    /// The task's observation layout (part of the data's inputs: a change of it invalidates
    /// the data and everything downstream).
    pub spec: EnvSpec,
    /// Every subject is evaluated with these settings (the same layouts for all).
    pub eval: EvalConfig,
}

impl<'a> TaskStudy<'a> {
    /// The study of `plan`'s task.
    pub fn new(cfg: &'a StudyConfig, plan: &'a TaskPlan) -> Self {
        TaskStudy {
            cfg,
            plan,
            spec: valuerl_sim::task::spec(plan.task, &valuerl_sim::SimOptions::default()),
            eval: EvalConfig {
                task: plan.task,
                episodes: cfg.eval_episodes,
                seed: cfg.seed ^ 0x6576_616c,
                threads: 0,
                ..EvalConfig::default()
            },
        }
    }
}

/// Fingerprints of the units made so far, by what downstream stages look them up by.
#[derive(Debug, Default)]
pub struct Fingerprints {
    data: Vec<(Data, String)>,
    value: BTreeMap<Estimator, String>,
    copies: BTreeMap<String, String>,
    policies: Vec<String>,
}

impl Fingerprints {
    fn data(&self, d: Data) -> Result<&String> {
        self.data
            .iter()
            .find(|x| x.0 == d)
            .map(|x| &x.1)
            .with_context(|| format!("no dataset {d:?} in the plan"))
    }
    fn value(&self, e: Estimator) -> Result<&String> {
        self.value
            .get(&e)
            .with_context(|| format!("no value estimator {e} in the plan"))
    }
    fn copy(&self, name: &str) -> Result<&String> {
        self.copies
            .get(name)
            .with_context(|| format!("no annotated copy {name} in the plan"))
    }
}

/// Stage 1: Datasets: one per size, and the held-out set the metrics are scored on.
pub fn generate(r: &Runner, s: &TaskStudy<'_>, fp: &mut Fingerprints) -> Result<()> {
    let cfg = s.cfg;
    let mut units = Vec::new();
    for d in &s.plan.data {
        let inputs = (
            s.plan.task,
            d.episodes,
            &cfg.mix,
            d.seed,
            &s.spec,
            cfg.demo_actuation_noise,
        );
        let g = crate::dataset::Generation {
            task: s.plan.task,
            opts: valuerl_sim::SimOptions {
                image_size: 64,
                render: true,
                actuation_noise: cfg.demo_actuation_noise,
            },
            mix: cfg.mix.mix.clone(),
            seed: d.seed,
            episodes: Some(d.episodes),
            target_frames: None,
            out: d.dataset(),
            overwrite: true,
            storage: valuerl_data::ImageStorage::Png,
            threads: 0,
        };
        let unit = Unit::new(Stage::Generate, &d.dir, &inputs, move || {
            g.opts.validate()?;
            crate::dataset::write_generation(&g, true).map(|_| ())
        });
        fp.data.push((d.data, unit.fingerprint.clone()));
        units.push(unit);
    }
    r.run(units)
}

/// Stage 2: Value estimators of the history ablation (and the image-only reference), trained on
/// the largest dataset, `jobs` at a time (each holds the dataset's images still encoded and
/// decodes only the frames its batches draw).
pub fn value(r: &Runner, s: &TaskStudy<'_>, fp: &mut Fingerprints) -> Result<()> {
    let cfg = s.cfg;
    let big = s
        .plan
        .largest_data(cfg)
        .context("the largest dataset")?
        .dataset();
    let data_fp = fp.data(Data::Train(cfg.largest()))?.clone();
    let mut units = Vec::new();
    for v in &s.plan.values {
        let preset = cfg.value_preset_of(v.estimator).to_string();
        let mode = v.estimator.history().mode(cfg.history_timing, s.spec.fps)?;
        let mut vc = ValueConfig::preset(&preset).map_err(|e| anyhow::anyhow!("{e}"))?;
        vc.target.t_max = cfg.t_max;
        vc.target.c_fail = cfg.c_fail;
        vc.model.history = mode;
        vc.train.steps = cfg.value_steps;
        vc.train.seed = cfg.seed;
        // The resolved configuration, not the preset's name: a preset changed by an upgrade
        // retrains the estimator instead of reusing one trained to the old preset.
        let inputs = (&data_fp, vc.clone());
        let (datasets, out) = (vec![big.clone()], v.dir.join("model"));
        let name = preset.clone();
        let unit = Unit::new(Stage::Value, &v.dir, &inputs, move || {
            crate::value::train_with(vc, &datasets, &[1.0], &out, true, &name).map(|_| ())
        });
        fp.value.insert(v.estimator, unit.fingerprint.clone());
        units.push(unit);
    }
    r.run(units)
}

/// Stage 3: Annotated and labelled copies (strict into `quality`, soft into `quality_soft`).
pub fn annotate(r: &Runner, s: &TaskStudy<'_>, fp: &mut Fingerprints) -> Result<()> {
    let mut units = Vec::new();
    // The label presets as resolved (at the reference frame rate), so a changed preset
    // relabels.
    let labels =
        [Preset::Strict, Preset::Soft].map(|p| p.config_at(valuerl_core::time::Fps::REFERENCE));
    for c in &s.plan.copies {
        let inputs = (
            fp.data(c.data)?,
            fp.value(c.estimator)?,
            labels,
            s.cfg.t_max,
        );
        let src = s
            .plan
            .data
            .iter()
            .find(|d| d.data == c.data)
            .context("the copied dataset")?
            .dataset();
        let model = s
            .plan
            .value(c.estimator)
            .context("the annotating estimator")?
            .dir
            .join("model");
        let (dir, ds, t_max) = (c.dir.clone(), c.dir.join("dataset"), s.cfg.t_max);
        let (shard_src, shard_model, shard_dir) = (src.clone(), model.clone(), dir.clone());
        let unit = Unit::new(Stage::Annotate, &c.dir, &inputs, move || {
            copy_dir(&src, &ds)?;
            match shards::read_complete(&dir)? {
                Some(parts) => {
                    let raw = shards::Predictions::merge(parts)?;
                    crate::value::annotate_from(&model, &ds, &raw, Default::default())?
                }
                None => crate::value::annotate_with(&model, &ds, Default::default())?,
            };
            crate::quality::label_values(&ds, Preset::Strict, "quality", t_max)?;
            crate::quality::label_values(&ds, Preset::Soft, "quality_soft", t_max)
        })
        .with_shards(move |shard| {
            let raw =
                crate::value::predict_shard(&shard_model, &shard_src, shard, Default::default())?;
            shards::write(&shard_dir, shard, &shards::Predictions::new(&raw))
        });
        fp.copies.insert(c.name.clone(), unit.fingerprint.clone());
        units.push(unit);
    }
    r.run(units)
}

/// Stage 4: Reliability metrics of each estimator on the held-out episodes (or the largest dataset
/// without them), from the raw per-frame predictions, with bootstrap intervals and a plot.
pub fn metrics(r: &Runner, s: &TaskStudy<'_>, fp: &Fingerprints) -> Result<()> {
    let mut units = Vec::new();
    for m in &s.plan.metrics {
        let inputs = (fp.copy(&m.scored)?, "bootstrap-200", "value_raw");
        let ds = s
            .plan
            .copy(&m.scored)
            .context("the scored copy")?
            .dir
            .join("dataset");
        let (dir, cfg, task) = (m.dir.clone(), s.cfg, s.plan.task);
        let name = m.estimator.name();
        units.push(Unit::new(Stage::Metrics, &m.dir, &inputs, move || {
            score(
                &ds,
                &dir,
                cfg,
                seed_for(cfg.seed, &format!("{}/{name}", task.name())),
            )
        }));
    }
    r.run(units)
}

/// The metrics of `ds`'s `value_raw` into `dir` (`metrics.json`, `metrics_ci.json`,
/// `value_curve.png` of the first successful episode).
fn score(ds: &Path, dir: &Path, cfg: &StudyConfig, seed: u64) -> Result<()> {
    let source = crate::metrics::Source {
        input: None,
        dataset: Some(ds.to_path_buf()),
        value_column: "value_raw".into(),
        c_fail: cfg.c_fail,
        success: Default::default(),
    };
    let (input, fps) = crate::metrics::load(&source, cfg.t_max as u32)?;
    let fps = fps.context("a dataset has an fps")?;
    let params = valuerl_metrics::MetricParams {
        t_max: cfg.t_max as u32,
        ..Default::default()
    }
    .at_fps(f64::from(fps))?;
    let report = valuerl_metrics::compute(&input, &params)?;
    valuerl_fs::write(
        &dir.join("metrics.json"),
        &serde_json::to_vec_pretty(&report)?,
    )?;
    let ci = super::verdict::bootstrap_ci(&input, &params, seed, 200);
    valuerl_fs::write(
        &dir.join("metrics_ci.json"),
        &serde_json::to_vec_pretty(&ci)?,
    )?;
    let ep = input.episodes.iter().position(|e| e.success).unwrap_or(0);
    crate::metrics::plot_input(&input, &source, &params, ep, &dir.join("value_curve.png"))
}

/// Stage 5: Policies per data size, variant and training seed, `jobs` at a time.
pub fn policy(r: &Runner, s: &TaskStudy<'_>, fp: &mut Fingerprints) -> Result<()> {
    let cfg = s.cfg;
    let mut units = Vec::new();
    for p in &s.plan.policies {
        let afp = fp.copy(&p.copy)?;
        let steps = cfg.policy_steps_of(p.variant);
        let mut pc = PolicyConfig::preset(&cfg.policy_preset)?;
        pc.variant = p.variant;
        pc.quality_column = p.column.to_string();
        pc.train.steps = steps;
        pc.train.seed = p.seed;
        pc.validate()?;
        // The resolved configuration, not the preset's name (as for the estimators).
        let inputs = (afp, pc.clone());
        let data = vec![s
            .plan
            .copy(&p.copy)
            .context("the policy's training copy")?
            .dir
            .join("dataset")];
        let out = p.dir.join("model");
        let unit = Unit::new(Stage::Policy, &p.dir, &inputs, move || {
            crate::policy::train_with(pc, &data, &out, true).map(|_| ())
        });
        fp.policies.push(unit.fingerprint.clone());
        units.push(unit);
    }
    r.run(units)
}

/// Stage 6: Every policy, then the random and scripted-expert references, on the same layouts.
pub fn eval(r: &Runner, s: &TaskStudy<'_>, fp: &Fingerprints) -> Result<()> {
    let mut units = Vec::new();
    for (p, pfp) in s.plan.policies.iter().zip(&fp.policies) {
        let subject = EvalSubject::Policy(p.dir.join("model"));
        units.push(eval_unit(&p.eval_dir, &(pfp, &s.eval), subject, &s.eval));
    }
    for (reference, dir) in &s.plan.references {
        let subject = match reference {
            Reference::Random => EvalSubject::Random,
            Reference::ScriptedExpert => EvalSubject::Scripted(OperatorProfile::Expert),
        };
        units.push(eval_unit(
            dir,
            &(reference.name(), &s.eval),
            subject,
            &s.eval,
        ));
    }
    r.run(units)
}

fn eval_unit<'a>(
    dir: &Path,
    inputs: &impl serde::Serialize,
    subject: EvalSubject,
    ecfg: &'a EvalConfig,
) -> Unit<'a> {
    let (unit_dir, out) = (dir.to_path_buf(), dir.join("eval.json"));
    let (shard_subject, shard_dir) = (subject.clone(), dir.to_path_buf());
    Unit::new(Stage::Eval, dir, inputs, move || {
        let rep = match shards::read_complete::<Vec<EpisodeResult>>(&unit_dir)? {
            Some(parts) => {
                let results = parts.into_iter().flatten().collect();
                crate::policy::eval_from_results(&subject, ecfg, results)?
            }
            None => crate::policy::eval_subject(&subject, ecfg, None)?,
        };
        valuerl_fs::write(&out, &serde_json::to_vec_pretty(&rep)?)?;
        Ok(())
    })
    .with_shards(move |shard| {
        let results = crate::policy::eval_shard(&shard_subject, ecfg, shard)?;
        shards::write(&shard_dir, shard, &results)
    })
}

/// Stage 7: Online rounds from VG-Strict at the largest size (the paper starts from it): one run
/// per variant and online replicate, each from its own VG-Strict replicate, `jobs` at a time;
/// then the gate trace of Online-Strict's first replicate.
pub fn online(r: &Runner, s: &TaskStudy<'_>, fp: &Fingerprints) -> Result<()> {
    let cfg = s.cfg;
    if s.plan.online.is_empty() {
        return Ok(());
    }
    // The offline data of every online run: the largest dataset labelled by the short-history
    // estimator (what VG-Strict trained on).
    let offline = s
        .plan
        .copy(&format!("n{}-short", cfg.largest()))
        .context("the online runs need the short history's annotated copy")?
        .dir
        .join("dataset");
    let mut units = Vec::new();
    for o in &s.plan.online {
        let base = s
            .plan
            .online_base(cfg, o.replicate)
            .context("online_variants need the vg-strict policy variant")?;
        // The base policy's record (its fingerprint and training time) is the input.
        let pfp = std::fs::read_to_string(base.dir.join("done.json")).unwrap_or_default();
        let vfp = o
            .estimator
            .map(|h| fp.value(Estimator::History(h)).cloned())
            .transpose()?;
        let mut oc = OnlineConfig {
            variant: o.variant,
            task: s.plan.task,
            ..OnlineConfig::preset("paper")?
        };
        oc.dagger_steps = cfg.online_steps;
        oc.value_steps = cfg.online_value_steps;
        oc.eval_seed = s.eval.seed;
        oc.rounds = cfg.online_rounds;
        oc.collect.rollouts = cfg.online_rollouts;
        oc.collect.human = cfg.online_human;
        oc.eval_episodes = cfg.eval_episodes;
        oc.train.steps = cfg.online_steps;
        oc.seed = o.seed;
        // The resolved configuration (it holds the human operator, the rounds and the
        // preset's values), as for the estimators and policies.
        let inputs = (&pfp, &vfp, oc.clone());
        let inputs_of_run = OnlineInputs {
            policy: base.dir.join("model"),
            value: o
                .estimator
                .and_then(|h| s.plan.value(Estimator::History(h)))
                .map(|v| v.dir.join("model")),
            offline: vec![offline.clone()],
            // Round 0 is this replicate's offline evaluation (same policy, layouts and
            // episodes), taken from the eval stage.
            base_eval: Some(base.eval_dir.join("eval.json")),
        };
        let gate = o.variant == valuerl_online::OnlineVariant::OnlineStrict && o.replicate == 0;
        let dir = o.dir.clone();
        units.push(Unit::new(Stage::Online, &o.dir, &inputs, move || {
            online_job(oc, &inputs_of_run, &dir, gate)
        }));
    }
    r.run(units)
}

/// Run one online unit on the current pool's threads, and its gate trace when `gate`.
fn online_job(mut oc: OnlineConfig, inputs: &OnlineInputs, dir: &Path, gate: bool) -> Result<()> {
    oc.collect.threads = rayon::current_num_threads();
    oc.validate()?;
    let out = dir.join("run");
    if crate::online::run_with(&oc, inputs, &out)?.is_none() {
        bail!("online run {} stopped early", out.display());
    }
    if gate {
        crate::online::gate_plot(&crate::online::GatePlotArgs {
            run: out,
            round: None,
            episode: 0,
            out: dir.join("gate.png"),
        })?;
    }
    Ok(())
}

/// Copy a dataset directory (the annotation stage writes columns into its own copy).
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    if to.exists() {
        std::fs::remove_dir_all(to)?;
    }
    Ok(valuerl_fs::copy_tree(from, to)?)
}
