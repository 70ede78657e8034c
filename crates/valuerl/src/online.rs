//! `valuerl online ...`: rounds of online improvement with human intervention (paper §3.3),
//! and the gate trace of an adapted policy (the paper's Figure 7).

use crate::common::bar;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use valuerl_online::run::{evaluate_online, round_dir};
use valuerl_online::{
    load_adapter, run_online, Control, OnlineConfig, OnlineInputs, OnlinePolicy, OnlineSummary,
    OnlineVariant, RunEvent,
};
use valuerl_plot::{line_chart_png, LineChart, Rgb, Series, ShadedRange, VerticalLine};
use valuerl_policy::Policy;
use valuerl_sim::Task;

#[derive(Subcommand, Debug)]
#[allow(clippy::large_enum_variant)] // parsed once per process
pub enum OnlineCmd {
    /// Rounds of rollouts with intervention, value fine-tuning, labels and adapter (or
    /// DAgger) training, each evaluated; rerun the same command to resume.
    Run(RunArgs),
    /// Plot the adapter's gate over one evaluation episode with its stages shaded.
    GatePlot(GatePlotArgs),
}

#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// The frozen base policy (a `valuerl policy train` run directory).
    #[arg(long)]
    pub policy: PathBuf,
    /// The value estimator (a `valuerl value train` run directory); value-guided variants.
    #[arg(long)]
    pub value: Option<PathBuf>,
    /// Offline datasets D_off (repeat); default: the base policy's training datasets.
    #[arg(long)]
    pub offline: Vec<PathBuf>,
    /// Task: chip-insertion or block-disassembly.
    #[arg(long, default_value = "chip-insertion")]
    pub task: String,
    /// Rounds.
    #[arg(long)]
    pub rounds: Option<usize>,
    /// Rollouts collected per round.
    #[arg(long)]
    pub rollouts_per_round: Option<usize>,
    /// Skill of the scripted human who intervenes: average (the default; corrections with
    /// hesitation and careless attempts), expert or novice.
    #[arg(long)]
    pub human: Option<String>,
    /// online-strict, online-soft, online-nh or dagger.
    #[arg(long, default_value = "online-strict")]
    pub variant: String,
    /// Evaluation episodes after each round.
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Adapter gradient steps per round (paper: at most 900).
    #[arg(long)]
    pub adapter_steps: Option<u64>,
    /// Run seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Worker threads for rollouts (0 = all cores); results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Adapter and loss preset: `paper` (corr + keep + gate, online:offline 3:1) or
    /// `reference-code` (the release: 32 latents x 512 wide, zero-residual and gate-sparsity
    /// terms, soft gate target 0.7, online:offline 2:1).
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// A JSON file overriding any subset of the online configuration.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// An `eval.json` of the base policy with this run's evaluation settings (`valuerl eval`
    /// with the same task, episodes and seed): used as round 0 instead of evaluating again.
    #[arg(long)]
    pub base_eval: Option<PathBuf>,
    /// Run directory.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct GatePlotArgs {
    /// An online run directory.
    #[arg(long)]
    pub run: PathBuf,
    /// Round whose adapter to trace (default: the last one trained).
    #[arg(long)]
    pub round: Option<usize>,
    /// Evaluation episode (layout) to roll out.
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(cmd: OnlineCmd) -> Result<()> {
    match cmd {
        OnlineCmd::Run(a) => {
            let s = online_run(&a)?;
            match s {
                Some(s) => crate::stdout::out!("{}", table(&s))?,
                None => crate::stdout::outln!("stopped; rerun the same command to resume")?,
            }
            Ok(())
        }
        OnlineCmd::GatePlot(a) => gate_plot(&a),
    }
}

/// The configuration `a` asks for.
pub fn config_of(a: &RunArgs) -> Result<OnlineConfig> {
    let mut cfg = OnlineConfig {
        variant: a.variant.parse::<OnlineVariant>()?,
        task: a.task.parse::<Task>()?,
        ..OnlineConfig::preset(&a.preset)?
    };
    if let Some(p) = &a.config {
        cfg = crate::common::with_json_override(cfg, p)?;
    }
    if let Some(r) = a.rounds {
        cfg.rounds = r;
    }
    if let Some(n) = a.rollouts_per_round {
        cfg.collect.rollouts = n;
    }
    if let Some(h) = &a.human {
        cfg.collect.human = h
            .parse::<valuerl_core::OperatorProfile>()
            .map_err(|e| anyhow::anyhow!("--human: {e}"))?;
    }
    if let Some(n) = a.eval_episodes {
        cfg.eval_episodes = n;
    }
    if let Some(n) = a.adapter_steps {
        cfg.train.steps = n;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(t) = a.threads {
        cfg.collect.threads = t;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Run (or resume) `a` with progress bars; `None` when stopped early.
pub fn online_run(a: &RunArgs) -> Result<Option<OnlineSummary>> {
    let cfg = config_of(a)?;
    let inputs = OnlineInputs {
        policy: a.policy.clone(),
        value: a.value.clone(),
        offline: a.offline.clone(),
        base_eval: a.base_eval.clone(),
    };
    run_with(&cfg, &inputs, &a.out)
}

/// Run (or resume) the online run `cfg` from `inputs` into `out`, with progress bars; `None`
/// when stopped early. Shared by `online run` and the study.
pub fn run_with(
    cfg: &OnlineConfig,
    inputs: &OnlineInputs,
    out: &Path,
) -> Result<Option<OnlineSummary>> {
    let current: RefCell<Option<indicatif::ProgressBar>> = RefCell::new(None);
    let shared = std::sync::Mutex::new(None::<indicatif::ProgressBar>);
    let s = run_online(
        cfg,
        inputs,
        out,
        &mut |e| {
            match e {
                RunEvent::Start { round, unit, total } => {
                    let b = bar(
                        *total,
                        &format!("{} round {round}: {unit}", cfg.variant.name()),
                    );
                    if let Ok(mut g) = shared.lock() {
                        *g = Some(b.clone());
                    }
                    *current.borrow_mut() = Some(b);
                }
                RunEvent::Tick => {
                    if let Some(b) = current.borrow().as_ref() {
                        b.inc(1);
                    }
                }
                RunEvent::Done { .. } => {
                    if let Some(b) = current.borrow_mut().take() {
                        b.finish();
                    }
                }
            }
            Control::Continue
        },
        &|| {
            if let Ok(g) = shared.lock() {
                if let Some(b) = g.as_ref() {
                    b.inc(1);
                }
            }
        },
    )
    .with_context(|| format!("online run {}", out.display()))?;
    Ok(s)
}

fn table(s: &OnlineSummary) -> String {
    let mut out = format!(
        "{:<14} {:>5} {:>9} {:>17} {:>9} {:>11} {:>8} {:>8}\n",
        "variant", "round", "success", "95% CI", "rollouts", "human frac", "flawed", "High"
    );
    for r in &s.rounds {
        let (n, human, flawed) = match &r.collected {
            Some(c) => (
                c.rollouts.to_string(),
                format!(
                    "{:.1}%",
                    100.0 * c.intervention_frames as f64 / c.frames.max(1) as f64
                ),
                c.suboptimal_share()
                    .map_or("-".into(), |f| format!("{:.1}%", 100.0 * f)),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        out += &format!(
            "{:<14} {:>5} {:>8.1}% {:>7.1}%-{:>6.1}% {:>9} {:>11} {:>8} {:>8}\n",
            s.variant.name(),
            r.round,
            100.0 * r.success_rate,
            100.0 * r.success_ci95.0,
            100.0 * r.success_ci95.1,
            n,
            human,
            flawed,
            r.online_high_fraction
                .map(|f| format!("{:.1}%", 100.0 * f))
                .unwrap_or_else(|| "-".into())
        );
    }
    out
}

#[derive(serde::Deserialize)]
struct Record {
    config: OnlineConfig,
    inputs: OnlineInputs,
}

/// The gate trace of `a.run`'s adapter over evaluation episode `a.episode`, as a PNG.
pub fn gate_plot(a: &GatePlotArgs) -> Result<()> {
    let rp = a.run.join("online.json");
    let text = std::fs::read_to_string(&rp).with_context(|| format!("{}", rp.display()))?;
    let rec: Record = serde_json::from_str(&text).with_context(|| format!("{}", rp.display()))?;
    let round = match a.round {
        Some(r) => r,
        None => (1..=rec.config.rounds)
            .rev()
            .find(|&r| {
                round_dir(&a.run, r)
                    .join("adapter/model.safetensors")
                    .exists()
            })
            .with_context(|| {
                format!(
                    "{}: no trained adapter (gate traces need a value-guided online variant)",
                    a.run.display()
                )
            })?,
    };
    let ad = round_dir(&a.run, round).join("adapter");
    if !ad.join("model.safetensors").exists() {
        bail!("{}: no trained adapter for round {round}", ad.display());
    }
    let base = Policy::load(&rec.inputs.policy)?;
    let policy = OnlinePolicy::new(base, Some(load_adapter(&ad)?));
    let (_, traced) = evaluate_online(
        &policy,
        rec.config.task,
        a.episode + 1,
        rec.config.eval_seed,
        0,
        a.episode + 1,
        &|_| {},
    )?;
    let (ep, gate) = traced
        .into_iter()
        .nth(a.episode)
        .context("the episode was not recorded")?;
    let chart = gate_chart(&ep, &gate, round, a.episode);
    line_chart_png(&a.out, &chart)?;
    crate::stdout::outln!(
        "wrote {} (round {round}, episode {}, {} steps, {}, mean gate {:.3})",
        a.out.display(),
        a.episode,
        ep.frames.len(),
        if ep.meta.success {
            "success"
        } else {
            "failure"
        },
        gate.iter().map(|&g| f64::from(g)).sum::<f64>() / gate.len().max(1) as f64
    )?;
    Ok(())
}

/// The gate over time with each stage shaded in its own colour and error segments in red.
fn gate_chart(ep: &valuerl_core::Episode, gate: &[f32], round: usize, episode: usize) -> LineChart {
    let mut c = LineChart::new(
        format!(
            "adapter gate, round {round}, evaluation episode {episode} ({})",
            if ep.meta.success {
                "success"
            } else {
                "failure"
            }
        ),
        "step",
        "gate g_t",
    );
    c.y_range = Some((0.0, 1.0));
    let n = ep.frames.len();
    c.x_range = Some((0.0, n.max(2) as f64 - 1.0));
    // Stage spans from the per-frame stage index.
    let mut start = 0;
    for t in 1..=n {
        if t == n || ep.frames[t].stage != ep.frames[start].stage {
            let s = ep.frames[start].stage;
            let name = ep
                .meta
                .stage_names
                .get(s)
                .cloned()
                .unwrap_or_else(|| format!("stage {s}"));
            c.shaded.push(ShadedRange {
                start: start as f64,
                end: t as f64,
                label: Some(name),
                color: Some(Rgb::palette(s + 2)),
            });
            start = t;
        }
    }
    for seg in &ep.meta.error_segments {
        c.vlines.push(VerticalLine {
            x: seg.start as f64,
            label: Some(seg.kind.clone()),
            color: Some(Rgb::RED),
        });
    }
    c.series.push(
        Series::from_values(
            "gate",
            &gate.iter().map(|&g| f64::from(g)).collect::<Vec<_>>(),
        )
        .with_color(Rgb::BLACK),
    );
    c
}
