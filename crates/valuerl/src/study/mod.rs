//! The study (`valuerl run`, `valuerl report`): the paper's experiments end to end on the
//! simulated tasks. Stages, in order: `generate` (datasets per task and data size, and a
//! held-out set), `value` (one estimator per history variant, trained on the largest
//! dataset), `annotate` (copies of the datasets annotated by the estimators the policy
//! variants need, then labelled strict and soft), `metrics` (reliability metrics of each
//! estimator), `policy` (each variant per data size and training seed), `eval` (every policy
//! plus random and scripted-expert references), `online` (rounds of online improvement from
//! the VG-Strict policies of the largest size) and `report`.
//!
//! [`config`] parses and checks the config once; [`plan`] lays out every unit from it;
//! [`stages`] runs them through [`units`] (fingerprinted, resumable, `--jobs` at a time);
//! [`results`] reads the finished units back and [`report`] writes the report from them
//! alone, with the statistics in [`verdict`] and [`pool`] and the paper's own numbers from
//! [`paper`].

pub mod config;
pub mod paper;
pub mod plan;
pub mod pool;
pub mod report;
pub mod results;
pub mod shards;
pub mod stages;
pub mod units;
pub mod verdict;

use anyhow::{Context, Result};
use clap::Args;
use config::read_config;
use plan::{Stage, TaskPlan};
use results::StudyResults;
use stages::{Fingerprints, TaskStudy};
use std::path::{Path, PathBuf};
use units::{Mode, Runner};

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Study config (TOML); default: the built-in `quick` config (configs/quick.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory.
    #[arg(long, default_value = "runs/quick")]
    pub out: PathBuf,
    /// Redo this stage and every later one (generate, value, annotate, metrics, policy, eval,
    /// online, report).
    #[arg(long)]
    pub from: Option<String>,
    /// Value trainings, policy trainings and online runs run this many at once, each on
    /// cores / jobs threads (0 = one per core). The results do not depend on it.
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Print every unit of the study, one `STAGE NAME` line each in run order, and exit.
    #[arg(long, conflicts_with_all = ["from", "unit"])]
    pub list_units: bool,
    /// Run only this unit (a NAME from `--list-units`), for a cluster job array: every unit
    /// of the earlier stages must be finished; units of one stage may run at once. Write the
    /// report afterwards with `valuerl report`.
    #[arg(long, value_name = "NAME", conflicts_with = "from")]
    pub unit: Option<String>,
    /// With --unit: compute only part I of N of the unit's episodes (annotation and
    /// evaluation units; parts count from 0), into the unit's `shards/`. The unit run without
    /// --shard afterwards merges a complete set (byte-identical to running it whole).
    #[arg(long, value_name = "I/N", requires = "unit")]
    pub shard: Option<valuerl_core::Shard>,
}

/// `valuerl run`: every stage of every task, then the report.
pub fn run(a: RunArgs) -> Result<()> {
    let cfg = read_config(a.config.as_deref())?;
    let force_from = match &a.from {
        Some(s) => s
            .parse::<Stage>()
            .map_err(|e| anyhow::anyhow!("--from {e}"))?,
        None => Stage::Report,
    };
    let root = a.out.clone();
    let plans: Vec<TaskPlan> = cfg
        .tasks
        .iter()
        .map(|&t| TaskPlan::new(&cfg, t, &root))
        .collect();
    let units: Vec<(Stage, PathBuf)> = plans
        .iter()
        .flat_map(|p| p.unit_dirs().into_iter().map(|(s, d)| (s, d.to_path_buf())))
        .collect();
    if a.list_units {
        for (stage, dir) in &units {
            crate::stdout::outln!("{} {}", stage.name(), unit_name(&root, dir))?;
        }
        return Ok(());
    }
    std::fs::create_dir_all(&root).with_context(|| format!("{}", root.display()))?;
    let jobs = match a.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        j => j,
    };
    let all: Vec<Stage> = units.iter().map(|(s, _)| *s).collect();
    if let Some(name) = &a.unit {
        return run_unit(&cfg, &plans, &units, &root, name, a.shard, jobs);
    }
    // One `valuerl run` per run directory: a second fails at once, naming the first's pid.
    let _lock = valuerl_nn::run_dir::lock(&root)?;
    // The resolved config, so `valuerl report RUN` and reruns see exactly what ran.
    valuerl_fs::write(&root.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    let r = Runner::new(&root, force_from, Mode::Run, jobs, &all);
    for plan in &plans {
        run_task(&r, &TaskStudy::new(&cfg, plan))?;
    }
    let results = StudyResults::collect(&root, &cfg)?;
    let summary = report::write(&root, &results)?;
    crate::common::note(summary);
    Ok(())
}

/// A unit's name: its directory relative to the run.
fn unit_name(root: &Path, dir: &Path) -> String {
    dir.strip_prefix(root).unwrap_or(dir).display().to_string()
}

/// `valuerl run --unit NAME [--shard I/N]`: that unit (or that shard of it) alone, under its
/// own lock (the shard's), once every unit of the earlier stages is finished.
fn run_unit(
    cfg: &config::StudyConfig,
    plans: &[TaskPlan],
    units: &[(Stage, PathBuf)],
    root: &Path,
    name: &str,
    shard: Option<valuerl_core::Shard>,
    jobs: usize,
) -> Result<()> {
    let Some((stage, dir)) = units.iter().find(|(_, d)| unit_name(root, d) == name) else {
        anyhow::bail!("--unit {name:?}: no such unit (`valuerl run --list-units` lists them)");
    };
    if let Some((_, missing)) = units
        .iter()
        .find(|(s, d)| s < stage && units::done(d).is_none())
    {
        anyhow::bail!(
            "--unit {name}: {} (an earlier stage's unit) is not finished; run the earlier \
             stages' units first",
            unit_name(root, missing)
        );
    }
    if let Some(parent) = dir.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("{}", parent.display()))?;
    }
    let (_lock, mode) = match shard {
        Some(s) => (
            valuerl_fs::Lock::try_exclusive(&shards::lock_path(dir, s))?,
            Mode::Shard(dir.clone(), s),
        ),
        None => (valuerl_nn::run_dir::lock(dir)?, Mode::Only(dir.clone())),
    };
    // Every job of the array writes the same resolved config.
    valuerl_fs::write(&root.join("config.toml"), toml::to_string(cfg)?.as_bytes())?;
    let r = Runner::new(root, Stage::Report, mode, jobs, &[*stage]);
    for plan in plans {
        run_task(&r, &TaskStudy::new(cfg, plan))?;
    }
    Ok(())
}

/// The stages of one task, in order.
fn run_task(r: &Runner, s: &TaskStudy<'_>) -> Result<()> {
    let mut fp = Fingerprints::default();
    stages::generate(r, s, &mut fp)?;
    stages::value(r, s, &mut fp)?;
    stages::annotate(r, s, &mut fp)?;
    stages::metrics(r, s, &fp)?;
    stages::policy(r, s, &mut fp)?;
    stages::eval(r, s, &fp)?;
    stages::online(r, s, &fp)
}

/// `valuerl report RUN`: check that every unit is finished under the run's config (the same
/// fingerprints a rerun would compare), then collect and write the report. Never trains.
pub fn report(run_dir: &Path) -> Result<()> {
    let config = run_dir.join("config.toml");
    let cfg = read_config(config.exists().then_some(config.as_path()))?;
    let _lock = valuerl_nn::run_dir::lock(run_dir)?;
    let plans: Vec<TaskPlan> = cfg
        .tasks
        .iter()
        .map(|&t| TaskPlan::new(&cfg, t, run_dir))
        .collect();
    let r = Runner::new(run_dir, Stage::Report, Mode::Check, 1, &[]);
    for plan in &plans {
        run_task(&r, &TaskStudy::new(&cfg, plan))?;
    }
    let results = StudyResults::collect(run_dir, &cfg)?;
    let summary = report::write(run_dir, &results)?;
    crate::common::note(summary);
    Ok(())
}
