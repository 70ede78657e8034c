//! `valuerl policy train` and `valuerl eval`: stage 3, the quality-conditioned consistency
//! policy and its baselines, and their evaluation in simulation.

use crate::common::{bar, with_json_override};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use valuerl_core::OperatorProfile;
use valuerl_policy::eval::format_table;
use valuerl_policy::{
    evaluate, Control, EvalConfig, EvalReport, EvalSubject, Event, ModeChoice, PolicyConfig,
    Sampler, Variant,
};
use valuerl_sim::Task;

#[derive(Subcommand, Debug)]
pub enum PolicyCmd {
    /// Train a consistency policy (BC or value-guided) on one or more datasets.
    Train(TrainArgs),
    /// Learning curves: every snapshot of each run (trained with `train.snapshot_every`)
    /// evaluated on the same layouts, plotted beside its training loss and validation error.
    Curve(CurveArgs),
}

#[derive(Args, Debug)]
pub struct CurveArgs {
    /// Run directory of a policy trained with `train.snapshot_every` (repeat to compare runs).
    #[arg(long, required = true)]
    pub run: Vec<PathBuf>,
    /// Task: chip-insertion or block-disassembly.
    #[arg(long, default_value = "chip-insertion")]
    pub task: String,
    /// Evaluation episodes (layouts) per snapshot; every snapshot of every run gets the same.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of the layouts and the policies' noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Output directory: `curve.json`, `success.png`, `training.png`.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset directory (repeat to concatenate several).
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    /// Variant: bc, vg-soft, vg-strict, vg-nh.
    #[arg(long, default_value = "vg-strict")]
    pub variant: String,
    /// Per-frame label column of value-guided variants (written by `valuerl quality label`).
    #[arg(long)]
    pub quality_column: Option<String>,
    /// Preset: paper, reference-code, low-dim, tiny.
    #[arg(long, default_value = "low-dim")]
    pub preset: String,
    /// A JSON config overriding the preset (any subset of fields).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override the number of training steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Override the seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue an interrupted run from its last checkpoint (with the run's own settings:
    /// a changed flag, config or dataset is refused, naming it).
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Replace a run already in --out (without it, a fresh training there is refused).
    #[arg(long)]
    pub overwrite: bool,
}

/// How a policy turns an observation into an action chunk (`valuerl eval` and `valuerl serve`).
#[derive(Args, Debug, Clone)]
pub struct SamplingArgs {
    /// Sampler: consistency, consistency:K or ddim:K.
    #[arg(long, default_value = "consistency")]
    pub sampler: String,
    /// Quality prompt of value-guided policies (the paper deploys high).
    #[arg(long, default_value = "high")]
    pub quality: String,
    /// Classifier-free guidance weight over the quality prompt of value-guided policies
    /// (chunk = Medium + W (quality - Medium), same noise and action mode; 1 = plain
    /// conditioning).
    #[arg(long, default_value_t = 1.0)]
    pub guidance: f64,
    /// How a policy with several action modes picks its candidate chunk: sample (from the
    /// mode classifier) or argmax (its most probable mode).
    #[arg(long, default_value = "sample")]
    pub mode_choice: String,
}

/// [`SamplingArgs`] parsed.
#[derive(Debug, Clone, Copy)]
pub struct Sampling {
    /// `--sampler`.
    pub sampler: Sampler,
    /// `--quality`.
    pub quality: valuerl_policy::policy::Quality,
    /// `--guidance`.
    pub guidance: f64,
    /// `--mode-choice`.
    pub mode_choice: ModeChoice,
}

impl SamplingArgs {
    /// The typed settings; each error names its flag.
    pub fn parse(&self) -> Result<Sampling> {
        if !self.guidance.is_finite() {
            bail!("--guidance {}: must be a finite number", self.guidance);
        }
        Ok(Sampling {
            sampler: Sampler::from_str(&self.sampler).context("--sampler")?,
            quality: valuerl_policy::policy::parse_quality(&self.quality).context("--quality")?,
            guidance: self.guidance,
            mode_choice: ModeChoice::from_str(&self.mode_choice).context("--mode-choice")?,
        })
    }
}

impl Sampling {
    /// Sets `policy` to sample this way.
    pub fn apply(&self, policy: &mut valuerl_policy::Policy) {
        policy.sampler = self.sampler;
        policy.quality = self.quality;
        policy.guidance = self.guidance;
        policy.mode_choice = self.mode_choice;
    }
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run directory of a trained policy.
    #[arg(long, conflicts_with = "baseline")]
    pub policy: Option<PathBuf>,
    /// A reference instead of a policy: random, expert, average or novice.
    #[arg(long)]
    pub baseline: Option<String>,
    /// Task: chip-insertion or block-disassembly.
    #[arg(long, default_value = "chip-insertion")]
    pub task: String,
    /// Episodes (layouts).
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Seed of the layouts and the policy's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[command(flatten)]
    pub sampling: SamplingArgs,
    /// Write contact sheets of the first K rollouts, and the rollouts as a LeRobot dataset
    /// (`<out>.rollouts/dataset`, or `rollouts/dataset` without `--out`).
    #[arg(long, default_value_t = 0)]
    pub record: usize,
    /// Write the report as JSON here (default: print a table only).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: PolicyCmd) -> Result<()> {
    match cmd {
        PolicyCmd::Train(a) => train(&a).map(|_| ()),
        PolicyCmd::Curve(a) => curve(&a),
    }
}

/// The resolved configuration of `a`.
pub fn train_config(a: &TrainArgs) -> Result<PolicyConfig> {
    let mut cfg = PolicyConfig::preset(&a.preset)?;
    if let Some(p) = &a.config {
        cfg = with_json_override(cfg, p)?;
    }
    cfg.variant = Variant::from_str(&a.variant)?;
    if let Some(c) = &a.quality_column {
        cfg.quality_column = c.clone();
    }
    if let Some(s) = a.steps {
        cfg.train.steps = s;
    }
    if let Some(s) = a.seed {
        cfg.train.seed = s;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Train as `policy train` asks.
pub fn train(a: &TrainArgs) -> Result<valuerl_policy::TrainOutcome> {
    let cfg = train_config(a)?;
    if a.overwrite {
        let _lock = valuerl_nn::run_dir::lock(&a.out)?;
        valuerl_nn::run_dir::clear(&a.out, &[])?;
    }
    train_with(cfg, &a.dataset, &a.out, a.resume)
}

/// Train the resolved `cfg` on `datasets` into the run directory `out` (resuming its
/// checkpoint when `resume`), with a progress bar. Shared by `policy train` and the study.
pub fn train_with(
    mut cfg: PolicyConfig,
    datasets: &[PathBuf],
    out: &Path,
    resume: bool,
) -> Result<valuerl_policy::TrainOutcome> {
    let data = valuerl_policy::data::load(datasets, &mut cfg)?;
    let frames: usize = data.episodes.iter().map(|e| e.action.len()).sum();
    crate::common::note(format!(
        "policy {}: {} episodes, {frames} frames; action {} / state {} / object state {} / {} cameras",
        cfg.variant,
        data.episodes.len(),
        data.action_dim,
        data.state_dim,
        data.env_dim,
        data.cameras.len()
    ));
    let pb = bar(cfg.train.steps, "train policy");
    pb.set_message("samples/s in log");
    let mut on_event = |e: &Event| {
        match e {
            Event::Step { step, loss, .. } => {
                pb.set_position(*step);
                if step % 10 == 0 {
                    pb.set_message(format!("loss {loss:.4}"));
                }
            }
            Event::Val { step, action_mse } => {
                pb.println(format!(
                    "step {step}: val one-step action MSE {action_mse:.4}"
                ));
            }
            Event::Member { index, members } => {
                pb.set_position(0);
                crate::common::note(format!(
                    "policy {}: network {} of {members} -> {}",
                    cfg.variant,
                    index + 1,
                    valuerl_policy::train::member_dir(out, *index).display()
                ));
            }
        }
        Control::Continue
    };
    let outcome = valuerl_policy::train(&cfg, &data, out, resume, &mut on_event)?;
    pb.finish_and_clear();
    crate::common::note(format!(
        "trained {} steps -> {}{}",
        outcome.steps,
        out.display(),
        outcome
            .val_action_mse
            .map(|m| format!(" (val one-step action MSE {m:.4})"))
            .unwrap_or_default()
    ));
    Ok(outcome)
}

/// Parse `--baseline`.
pub fn baseline(s: &str) -> Result<EvalSubject> {
    Ok(match s {
        "random" => EvalSubject::Random,
        other => EvalSubject::Scripted(OperatorProfile::from_str(other).map_err(|_| {
            anyhow::anyhow!("--baseline {other:?}: expected random, expert, average or novice")
        })?),
    })
}

/// Evaluate one subject with a progress bar.
pub fn eval_subject(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    record_dir: Option<&Path>,
) -> Result<EvalReport> {
    let pb = bar(cfg.episodes as u64, &format!("eval {}", cfg.task.name()));
    let done = |_ok: bool| pb.inc(1);
    let (report, recorded) = evaluate(subject, cfg, &done)?;
    pb.finish_and_clear();
    if let Some(dir) = record_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        for ep in &recorded {
            let path = dir.join(format!("rollout_{:03}.png", ep.meta.episode_index));
            let sheet = crate::dataset::episode_sheet(ep, 10, 0);
            valuerl_plot::contact_sheet_png(&path, &sheet)?;
            eprintln!("wrote {}", path.display());
        }
        let data = write_rollouts(cfg, recorded, &dir.join("dataset"))?;
        eprintln!("wrote {}", data.display());
    }
    if let Some(e) = report.per_episode.iter().find_map(|e| e.error.clone()) {
        bail!("the policy could not act: {e}");
    }
    Ok(report)
}

/// The recorded rollouts as a LeRobot dataset at `out` (replaced when it exists): every frame's
/// state, object state, action and camera views as the policy met them, so a rollout can be
/// inspected, plotted or annotated like any demonstration.
fn write_rollouts(
    cfg: &EvalConfig,
    recorded: Vec<valuerl_core::Episode>,
    out: &Path,
) -> Result<PathBuf> {
    let opts = valuerl_sim::SimOptions {
        image_size: recorded
            .first()
            .and_then(|ep| ep.frames.first())
            .and_then(|f| f.images.first())
            .map_or(cfg.image_size, |im| im.width),
        render: true,
        actuation_noise: None,
    };
    let spec = valuerl_sim::task::spec(cfg.task, &opts);
    let mut writer = valuerl_data::DatasetWriter::create(out, &spec, true)?;
    for ep in recorded {
        let index = ep.meta.episode_index;
        let ep = valuerl_data::encode_episode_as(ep, valuerl_data::ImageStorage::Png, spec.fps)?;
        writer
            .append(&ep)
            .with_context(|| format!("writing rollout {index}"))?;
    }
    Ok(writer.finish()?.root)
}

/// The per-episode results of the episodes of `shard` (the study's sharded evaluation
/// units), with a progress bar.
pub fn eval_shard(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    shard: valuerl_core::Shard,
) -> Result<Vec<valuerl_policy::EpisodeResult>> {
    let n = shard.positions(cfg.episodes).count();
    let pb = bar(n as u64, &format!("eval {} {shard}", cfg.task.name()));
    let done = |_ok: bool| pb.inc(1);
    let results = valuerl_policy::evaluate_shard(subject, cfg, shard, &done)?;
    pb.finish_and_clear();
    Ok(results)
}

/// The report of [`eval_subject`] from the results of every episode (merged over the shards
/// of [`eval_shard`]): every one of the `cfg.episodes` must be there once.
pub fn eval_from_results(
    subject: &EvalSubject,
    cfg: &EvalConfig,
    results: Vec<valuerl_policy::EpisodeResult>,
) -> Result<EvalReport> {
    if results.len() != cfg.episodes {
        bail!(
            "{} evaluated episodes, but the evaluation has {}",
            results.len(),
            cfg.episodes
        );
    }
    let is_policy = matches!(subject, EvalSubject::Policy(_));
    let report = EvalReport::from_results(&subject.name(), is_policy, cfg, results)?;
    if let Some(e) = report.per_episode.iter().find_map(|e| e.error.clone()) {
        bail!("the policy could not act: {e}");
    }
    Ok(report)
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let subject = match (&a.policy, &a.baseline) {
        (Some(p), None) => EvalSubject::Policy(p.clone()),
        (None, Some(b)) => baseline(b)?,
        _ => bail!("give --policy DIR or --baseline random|expert|average|novice"),
    };
    let sampling = a.sampling.parse()?;
    let cfg = EvalConfig {
        task: Task::from_str(&a.task)?,
        episodes: a.episodes,
        seed: a.seed,
        threads: a.threads,
        sampler: sampling.sampler,
        quality: sampling.quality,
        record: a.record,
        image_size: 64,
        guidance: sampling.guidance,
        mode_choice: sampling.mode_choice,
    };
    let record_dir = a.out.as_ref().map(|o| o.with_extension("rollouts"));
    let record_dir = if a.record > 0 {
        Some(record_dir.unwrap_or_else(|| PathBuf::from("rollouts")))
    } else {
        None
    };
    let report = eval_subject(&subject, &cfg, record_dir.as_deref())?;
    if let Some(out) = &a.out {
        valuerl_fs::write(out, &serde_json::to_vec_pretty(&report)?)?;
        eprintln!("wrote {}", out.display());
    }
    if a.json {
        crate::stdout::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        crate::stdout::out!("{}", format_table(std::slice::from_ref(&report)))?;
    }
    Ok(())
}

/// One point of a learning curve: a run's weights at `step`, evaluated.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CurvePoint {
    /// The run directory.
    pub run: PathBuf,
    /// Training steps done.
    pub step: u64,
    /// Success rate on the evaluation layouts.
    pub success_rate: f64,
    /// Its 95% Wilson interval.
    pub success_ci95: (f64, f64),
}

/// `valuerl policy curve`: evaluate every snapshot of every run on the same layouts, then
/// write `curve.json` and plot success, training loss and validation error against steps.
pub fn curve(a: &CurveArgs) -> Result<()> {
    let cfg = EvalConfig {
        task: Task::from_str(&a.task)?,
        episodes: a.episodes,
        seed: a.seed,
        threads: a.threads,
        ..EvalConfig::default()
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let mut points = Vec::new();
    for run in &a.run {
        let snaps = valuerl_policy::train::snapshots(run)?;
        let members = valuerl_policy::policy::PolicyMeta::read(run)
            .map(|m| m.config.model.members)
            .unwrap_or(1);
        if snaps.is_empty() && members > 1 {
            bail!(
                "{}: an ensemble of {members} networks keeps its snapshots in its members' run \
                 directories: --run {}",
                run.display(),
                valuerl_policy::train::member_dir(run, 0).display()
            );
        }
        if snaps.is_empty() {
            bail!(
                "{}: no snapshots (train with a config setting train.snapshot_every, e.g. \
                 --config with {{\"train\": {{\"snapshot_every\": 5000}}}})",
                run.display()
            );
        }
        for (step, dir) in snaps {
            let r = eval_subject(&EvalSubject::Policy(dir), &cfg, None)?;
            crate::common::note(format!(
                "{} step {step}: success {:.1}% [{:.1}, {:.1}]",
                run.display(),
                100.0 * r.success_rate,
                100.0 * r.success_ci95.0,
                100.0 * r.success_ci95.1
            ));
            points.push(CurvePoint {
                run: run.clone(),
                step,
                success_rate: r.success_rate,
                success_ci95: r.success_ci95,
            });
        }
    }
    let logs = a
        .run
        .iter()
        .map(|r| read_training_log(r))
        .collect::<Result<Vec<_>>>()?;
    let json = serde_json::json!({
        "task": a.task, "episodes": a.episodes, "seed": a.seed, "points": points,
    });
    valuerl_fs::write(
        &a.out.join("curve.json"),
        &serde_json::to_vec_pretty(&json)?,
    )?;
    let label = |r: &Path| {
        r.file_name().map_or_else(
            || r.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        )
    };
    let mut success = valuerl_plot::LineChart::new(
        format!(
            "success on {} layouts (seed {}) during training",
            a.episodes, a.seed
        ),
        "training step",
        "success (%)",
    );
    success.y_range = Some((0.0, 100.0));
    let last = points.iter().map(|p| p.step).max().unwrap_or(1) as f64;
    success.x_range = Some((0.0, last));
    success.legend = valuerl_plot::LegendPosition::UpperLeft;
    let mut training = valuerl_plot::LineChart::new(
        "training loss (solid, mean of 10 log points) and validation one-step action MSE (dashed)",
        "training step",
        "normalised squared error",
    );
    training.legend = valuerl_plot::LegendPosition::UpperRight;
    for (i, (run, log)) in a.run.iter().zip(&logs).enumerate() {
        let color = valuerl_plot::Rgb::palette(i);
        let pts: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| &p.run == run)
            .map(|p| (p.step as f64, 100.0 * p.success_rate))
            .collect();
        success
            .series
            .push(valuerl_plot::Series::line(label(run), pts).with_color(color));
        training.series.push(
            valuerl_plot::Series::line(label(run), running_mean(&log.loss, 10)).with_color(color),
        );
        training.series.push(
            valuerl_plot::Series::line("", log.val.clone())
                .with_color(color)
                .with_style(valuerl_plot::SeriesStyle::Dashed),
        );
    }
    valuerl_plot::line_chart_png(&a.out.join("success.png"), &success)?;
    valuerl_plot::line_chart_png(&a.out.join("training.png"), &training)?;
    crate::common::note(format!(
        "wrote {}/curve.json, success.png, training.png",
        a.out.display()
    ));
    Ok(())
}

/// A run's `metrics.jsonl`: `(step, loss)` and `(step, val/action_mse)` points.
struct TrainingLog {
    loss: Vec<(f64, f64)>,
    val: Vec<(f64, f64)>,
}

fn read_training_log(run: &Path) -> Result<TrainingLog> {
    let path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?;
    let mut log = TrainingLog {
        loss: Vec::new(),
        val: Vec::new(),
    };
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}", path.display(), i + 1))?;
        let Some(step) = v["step"].as_f64() else {
            continue;
        };
        if let Some(l) = v["loss"].as_f64() {
            log.loss.push((step, l));
        }
        if let Some(m) = v["val/action_mse"].as_f64() {
            log.val.push((step, m));
        }
    }
    Ok(log)
}

/// The mean of each point and the `k - 1` before it.
fn running_mean(points: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    (0..points.len())
        .map(|i| {
            let w = &points[i.saturating_sub(k.max(1) - 1)..=i];
            (
                points[i].0,
                w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
            )
        })
        .collect()
}
