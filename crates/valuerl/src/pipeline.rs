//! `valuerl run`: the whole study in one command (issue 7). Stages, in order: `generate`
//! (datasets per task and data size), `value` (one estimator per history variant, trained on
//! the largest dataset), `annotate` (copies of each dataset annotated by the estimators the
//! policy variants need, then labelled strict and soft), `metrics` (reliability metrics of each
//! history variant), `policy` (BC, VG-Soft, VG-Strict, VG-NH per data size and training
//! seed), `eval` (every policy plus random and scripted-expert references), `online` (rounds
//! of online improvement from the VG-Strict policies of the largest data size for each online
//! variant and online seed, then the gate trace of Online-Strict) and `report`.
//!
//! Each unit of work lives in its own directory under the run with a `done.json` holding the
//! fingerprint of its resolved inputs (config section + upstream fingerprints) and its wall
//! time; a rerun skips units whose fingerprint matches and resumes an interrupted one (the
//! online runs at their round units), and `--from STAGE` redoes that stage and every later
//! one from empty directories. The policy trainings run `--jobs` at a time, each on its own
//! rayon pool (two small trainings on one core each beat one on two cores).

use crate::policy::{eval_subject, TrainArgs as PolicyTrainArgs};
use crate::quality::{LabelArgs, QualityCmd};
use crate::value::{AnnotateArgs, TrainArgs as ValueTrainArgs, ValueCmd};
use anyhow::{bail, Context, Result};
use clap::Args;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use valuerl_core::OperatorProfile;
use valuerl_policy::{EvalConfig, EvalReport, EvalSubject};

/// Stage names, in order.
pub const STAGES: [&str; 8] = [
    "generate", "value", "annotate", "metrics", "policy", "eval", "online", "report",
];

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
    /// `valuerl report`: only rewrite the report; a unit that is not finished (never run, or
    /// its inputs changed) is an error instead of being run.
    #[arg(skip)]
    pub report_only: bool,
}

/// The study's configuration (`configs/*.toml`); every field documented, defaults = `quick`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StudyConfig {
    /// Run seed: every random draw of every stage derives from it.
    pub seed: u64,
    /// Tasks (chip-insertion, block-disassembly).
    pub tasks: Vec<String>,
    /// Demonstration episodes per dataset size (offline scaling); the largest trains the
    /// value estimators.
    pub episodes: Vec<usize>,
    /// Operator mix of the demonstrations.
    pub mix: String,
    /// Chip insertion's arm tracking error while the demonstrations are recorded (`None`: the
    /// task's own, 0.1). A larger one gives DART-style perturbed demonstrations (Laskey et al.
    /// 2017): the operators' commands are recorded while the executed motion strays, so the
    /// data cover the states a learned policy drifts into and show the way back. Evaluation and
    /// the online rounds always run the task's own dynamics.
    pub demo_actuation_noise: Option<f32>,
    /// Value-estimator preset (`tiny`, `short-history`, ...); the history mode is set per variant.
    pub value_preset: String,
    /// Value training steps.
    pub value_steps: u64,
    /// T_max (frames) of value targets and metrics (sim episodes are hundreds of frames).
    pub t_max: f64,
    /// C_fail (frames).
    pub c_fail: f64,
    /// History variants of the ablation: `none`, `short` and `long`, the paper's 5-frame and
    /// 30-frame visual histories (Table 1), as `stack:k` (the last k frames) with k set by
    /// `history_timing`. The released code's single frame 5 back is the value preset
    /// `reference-code`.
    pub histories: Vec<String>,
    /// How the paper's 5- and 30-frame histories (frames at 30 Hz) map to the dataset's
    /// frames: `paper-time` spans the same time (0.17 s and 1 s: 2 and 10 frames at 10 Hz),
    /// `consecutive` takes 5 and 30 frames at the dataset's rate (0.5 s and 3 s at 10 Hz).
    pub history_timing: HistoryTiming,
    /// Held-out episodes on which the reliability metrics and the label separation are
    /// scored: a dataset of the same task and mix generated with its own seed (never trained
    /// on; its layouts share no seed with the training data). 0 scores the largest training
    /// dataset instead.
    pub value_eval_episodes: usize,
    /// An image-only value preset trained with the short history and scored beside the
    /// study's estimators on the held-out episodes (the paper's estimator is image-only,
    /// the study's may also read the low-dimensional observation); `None`: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_image_only_preset: Option<String>,
    /// Policy preset (`tiny`, `low-dim`, `paper`).
    pub policy_preset: String,
    /// Policy training steps.
    pub policy_steps: u64,
    /// Training seeds per policy (replicates; default 2): replicate `k` trains with `seed + k` (its
    /// directory gets a `-s{k}` suffix from `k = 1` on), every replicate is evaluated on the
    /// same layouts and the report pools them, its intervals then covering the seeds' spread
    /// as well as the evaluation's (see `pool.rs`). The online runs start from VG-Strict's
    /// replicates (`online_seeds`).
    pub policy_seeds: usize,
    /// Policy variants (bc, vg-soft, vg-strict, vg-nh, vg-lh), trained at the largest data
    /// size (Table 1's downstream column and the offline comparison read them there).
    pub variants: Vec<String>,
    /// The variants also trained at the smaller data sizes (Figure 5's scaling curves), a
    /// subset of `variants`; left out of a config file (unlike the other fields, which take
    /// `quick`'s values): every variant at every size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scaling_variants: Option<Vec<String>>,
    /// Evaluation episodes per policy.
    pub eval_episodes: usize,
    /// Online variants (online-strict, online-soft, online-nh, dagger); empty skips stage 4.
    pub online_variants: Vec<String>,
    /// Online rounds per variant (paper: 3).
    pub online_rounds: usize,
    /// Rollouts per round (paper: 500 on the real robot).
    pub online_rollouts: usize,
    /// Adapter (or DAgger retraining) gradient steps per round (paper: at most 900).
    pub online_steps: u64,
    /// Value fine-tuning steps per round.
    pub online_value_steps: u64,
    /// Online runs per variant (replicates, at most `policy_seeds`): replicate `k` starts from
    /// VG-Strict's replicate `k` with seed `seed + k` (directory suffix `-s{k}` from `k = 1` on);
    /// the report pools them per round as it pools the offline policies.
    pub online_seeds: usize,
}

impl Default for StudyConfig {
    fn default() -> Self {
        StudyConfig {
            seed: 0,
            tasks: vec!["chip-insertion".into()],
            episodes: vec![100, 400],
            mix: "expert=0.4,average=0.4,novice=0.2".into(),
            demo_actuation_noise: Some(0.6),
            value_preset: "sim".into(),
            value_steps: 3000,
            t_max: 1000.0,
            c_fail: 500.0,
            histories: vec!["none".into(), "short".into(), "long".into()],
            history_timing: HistoryTiming::PaperTime,
            value_eval_episodes: 100,
            value_image_only_preset: Some("sim-image-only".into()),
            policy_preset: "tiny".into(),
            policy_steps: 20000,
            policy_seeds: 2,
            variants: ["bc", "vg-strict", "vg-nh", "vg-lh"]
                .map(String::from)
                .to_vec(),
            scaling_variants: Some(["bc", "vg-strict"].map(String::from).to_vec()),
            eval_episodes: 200,
            online_variants: ["online-strict", "online-soft", "online-nh", "dagger"]
                .map(String::from)
                .to_vec(),
            online_rounds: 2,
            online_rollouts: 20,
            online_steps: 600,
            online_value_steps: 200,
            online_seeds: 2,
        }
    }
}

impl StudyConfig {
    /// The value estimators trained: every history, then the image-only reference.
    pub fn value_variants(&self) -> Vec<String> {
        let mut v = self.histories.clone();
        if self.value_image_only_preset.is_some() {
            v.push(IMAGE_ONLY.to_string());
        }
        v
    }

    /// The value preset of estimator `h` ([`StudyConfig::value_variants`]).
    pub fn value_preset_of(&self, h: &str) -> &str {
        match (&self.value_image_only_preset, h) {
            (Some(p), IMAGE_ONLY) => p,
            _ => &self.value_preset,
        }
    }

    /// The seeds of `n` replicates: replicate `k` runs with `seed + k`.
    pub fn replicate_seeds(&self, n: usize) -> Vec<u64> {
        (0..n as u64).map(|k| self.seed.wrapping_add(k)).collect()
    }
}

/// How the paper's 5- and 30-frame histories map to a dataset's frames (`history_timing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HistoryTiming {
    /// The same time span as the paper's frames at 30 Hz (5 frames = 0.17 s, 30 = 1 s),
    /// converted with the dataset's fps.
    PaperTime,
    /// 5 and 30 consecutive frames at the dataset's own rate.
    Consecutive,
}

/// The image-only reference estimator's name among the histories (trained with `short`).
pub const IMAGE_ONLY: &str = "short-image-only";

/// The history mode of variant `h` on a dataset at `fps`: `none`, or the last k frames.
fn history_mode(h: &str, timing: HistoryTiming, fps: u32) -> Result<String> {
    let paper_frames = match h {
        "none" => return Ok("none".into()),
        "short" | IMAGE_ONLY => 5,
        "long" => 30,
        other => bail!("histories: {other:?} (expected none, short or long)"),
    };
    let k = match timing {
        HistoryTiming::Consecutive => paper_frames,
        HistoryTiming::PaperTime => {
            let rate = valuerl_core::time::Fps::new(f64::from(fps))
                .with_context(|| format!("fps {fps}"))?;
            valuerl_core::time::frames_at(paper_frames, rate)
        }
    };
    Ok(format!("stack:{k}"))
}

/// The bytes of an output of a unit marked done, with an error naming the file and what to
/// do when it is missing (deleted by hand, or a disk problem).
fn read_output(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| {
        format!(
            "{}: an output of a finished unit is missing or unreadable; rerun with --from the \
             stage that writes it",
            path.display()
        )
    })
}

/// [`read_output`] as text.
fn read_output_text(path: &Path) -> Result<String> {
    String::from_utf8(read_output(path)?).with_context(|| format!("{}: not UTF-8", path.display()))
}

fn fingerprint(v: &impl Serialize) -> String {
    let s = serde_json::to_string(v).unwrap_or_default();
    format!("{:016x}", valuerl_core::rng::fnv1a(&s))
}

#[derive(Debug, Serialize, Deserialize)]
struct Done {
    fingerprint: String,
    seconds: f64,
}

/// Bookkeeping of one run: which stages are forced, and the time spent per stage.
struct Runner {
    root: PathBuf,
    force_from: usize,
    /// Refuse to run units (`valuerl report`).
    report_only: bool,
    timings: std::collections::BTreeMap<String, f64>,
}

/// The work of a pending unit, to run on another thread.
type Job<'a> = Box<dyn FnOnce() -> Result<()> + Send + 'a>;

/// A unit of work that [`Runner::prepare`] found still to do.
struct Pending {
    stage: &'static str,
    dir: PathBuf,
    fingerprint: String,
}

impl Runner {
    /// Run `f` in `dir` unless it is done with the same fingerprint (and its stage is not
    /// forced). Returns the fingerprint.
    fn unit(
        &mut self,
        stage: &'static str,
        dir: &Path,
        inputs: &impl Serialize,
        f: impl FnOnce() -> Result<()>,
    ) -> Result<String> {
        match self.prepare(stage, dir, inputs)? {
            Ok(fp) => Ok(fp),
            Err(p) => {
                let t0 = Instant::now();
                f()?;
                let seconds = t0.elapsed().as_secs_f64();
                *self.timings.entry(stage.into()).or_insert(0.0) += seconds;
                self.finish(&p, seconds)?;
                Ok(p.fingerprint)
            }
        }
    }

    /// `Ok(fingerprint)` when the unit in `dir` is done with these inputs (its recorded time
    /// is added to the stage's); otherwise the unit's directory is made ready to run (emptied
    /// when its inputs changed, kept to resume from when they did not) and `Err(Pending)`.
    fn prepare(
        &mut self,
        stage: &'static str,
        dir: &Path,
        inputs: &impl Serialize,
    ) -> Result<std::result::Result<String, Pending>> {
        let fp = fingerprint(inputs);
        let done_path = dir.join("done.json");
        let forced = STAGES.iter().position(|s| *s == stage).unwrap_or(0) >= self.force_from;
        if !forced {
            if let Ok(text) = std::fs::read_to_string(&done_path) {
                if let Ok(d) = serde_json::from_str::<Done>(&text) {
                    if d.fingerprint == fp {
                        *self.timings.entry(stage.into()).or_insert(0.0) += d.seconds;
                        return Ok(Ok(fp));
                    }
                }
            }
        }
        if self.report_only {
            bail!(
                "{} is not finished with this run's config (never run, interrupted, or its \
                 inputs changed): `valuerl report` only rewrites the report; finish the run \
                 with `valuerl run --out {}` first",
                dir.display(),
                self.root.display()
            );
        }
        let _ = std::fs::remove_file(&done_path);
        // An interrupted unit with the same inputs resumes from what it left (training
        // checkpoints); one whose inputs changed, or that `--from` forces, starts from an
        // empty directory (resuming a finished training would redo nothing).
        let started = dir.join("started.json");
        let same = std::fs::read_to_string(&started).ok().as_deref() == Some(fp.as_str());
        if (forced || !same) && dir.exists() {
            std::fs::remove_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        }
        std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        valuerl_fs::write(&started, fp.as_bytes())?;
        crate::common::note(format!(
            "[{stage}] {}",
            dir.strip_prefix(&self.root).unwrap_or(dir).display()
        ));
        Ok(Err(Pending {
            stage,
            dir: dir.to_path_buf(),
            fingerprint: fp,
        }))
    }

    /// Mark `p` done, `seconds` being its share of the stage's wall time.
    fn finish(&mut self, p: &Pending, seconds: f64) -> Result<()> {
        let done_path = p.dir.join("done.json");
        valuerl_fs::write(
            &done_path,
            &serde_json::to_vec(&Done {
                fingerprint: p.fingerprint.clone(),
                seconds,
            })?,
        )?;
        Ok(())
    }

    /// Run independent pending units `jobs` at a time, each on its own rayon pool sharing the
    /// cores evenly (results do not depend on the thread count: the tensor kernels split
    /// work, never reductions, across threads). Every unit runs even when another fails; the
    /// finished ones are marked done (so a rerun resumes at the failed ones) and the first
    /// error is returned. The stage's time is the wall time; each unit records its share of
    /// it, proportional to its own duration, so a rerun that skips them all reports the same
    /// stage time.
    fn run_parallel(&mut self, units: Vec<(Pending, Job<'_>)>, jobs: usize) -> Result<()> {
        let Some(stage) = units.first().map(|(p, _)| p.stage) else {
            return Ok(());
        };
        let workers = jobs.clamp(1, units.len());
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = (cores / workers).max(1);
        let t0 = Instant::now();
        let (pending, work): (Vec<Pending>, Vec<_>) = units.into_iter().unzip();
        // Each job times itself, for its share of the wall time.
        let timed: Vec<valuerl_core::PoolJob<'_, (f64, Result<()>)>> = work
            .into_iter()
            .map(|f| {
                Box::new(move || {
                    let t = Instant::now();
                    let r = f();
                    (t.elapsed().as_secs_f64(), r)
                }) as valuerl_core::PoolJob<'_, _>
            })
            .collect();
        let Ok(results) = valuerl_core::run_on_pools(timed, workers, threads) else {
            bail!("a {stage} worker thread panicked");
        };
        let wall = t0.elapsed().as_secs_f64();
        let busy: f64 = results.iter().map(|(s, _)| s).sum::<f64>().max(1e-9);
        *self.timings.entry(stage.into()).or_insert(0.0) += wall;
        let mut first_err = None;
        for (i, (secs, r)) in results.into_iter().enumerate() {
            match r {
                Ok(()) => self.finish(&pending[i], wall * secs / busy)?,
                Err(e) => {
                    first_err.get_or_insert(e.context(format!("{}", pending[i].dir.display())));
                }
            }
        }
        first_err.map_or(Ok(()), Err)
    }
}

/// Copy a dataset directory (the annotation stage writes columns into its own copy).
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    if to.exists() {
        std::fs::remove_dir_all(to)?;
    }
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from).with_context(|| format!("{}", from.display()))? {
        let e = e?;
        let dst = to.join(e.file_name());
        if e.file_type()?.is_dir() {
            copy_dir(&e.path(), &dst)?;
        } else {
            std::fs::copy(e.path(), &dst)?;
        }
    }
    Ok(())
}

/// Read a study config (TOML); `None` gives the default.
pub fn read_config(path: Option<&Path>) -> Result<StudyConfig> {
    let (cfg, name): (StudyConfig, String) = match path {
        // The built-in default is configs/quick.toml, compiled in.
        None => (
            toml::from_str(include_str!("../../../configs/quick.toml"))
                .context("built-in configs/quick.toml")?,
            "built-in configs/quick.toml".into(),
        ),
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            (
                toml::from_str(&text).with_context(|| format!("{}", p.display()))?,
                p.display().to_string(),
            )
        }
    };
    if cfg.episodes.is_empty() || cfg.tasks.is_empty() || cfg.histories.is_empty() {
        bail!("{name}: tasks, episodes and histories must not be empty");
    }
    if cfg.policy_seeds == 0 {
        bail!("{name}: policy_seeds must be at least 1");
    }
    if cfg.online_seeds == 0 || cfg.online_seeds > cfg.policy_seeds {
        bail!(
            "{name}: online_seeds is {} but must be from 1 to policy_seeds ({}): each online \
             replicate starts from its own VG-Strict replicate",
            cfg.online_seeds,
            cfg.policy_seeds
        );
    }
    if let Some(bad) = cfg
        .scaling_variants
        .iter()
        .flatten()
        .find(|v| !cfg.variants.contains(v))
    {
        bail!("{name}: scaling_variants names {bad:?}, which is not in variants");
    }
    check_config(&cfg).with_context(|| name.clone())?;
    Ok(cfg)
}

/// Every name, list and size of `cfg` checked before any stage runs, so a typo fails in a
/// second rather than after an hour of training: each list free of duplicates (two entries
/// would share one unit directory), each name known, each count at least 1.
fn check_config(cfg: &StudyConfig) -> Result<()> {
    fn unique<T: PartialEq + std::fmt::Debug>(field: &str, v: &[T]) -> Result<()> {
        for (i, x) in v.iter().enumerate() {
            if v[..i].contains(x) {
                bail!("{field}: {x:?} is listed twice");
            }
        }
        Ok(())
    }
    unique("tasks", &cfg.tasks)?;
    unique("episodes", &cfg.episodes)?;
    unique("histories", &cfg.histories)?;
    unique("variants", &cfg.variants)?;
    unique(
        "scaling_variants",
        cfg.scaling_variants.as_deref().unwrap_or_default(),
    )?;
    unique("online_variants", &cfg.online_variants)?;
    for t in &cfg.tasks {
        t.parse::<valuerl_sim::task::Task>()
            .map_err(|e| anyhow::anyhow!("tasks: {e}"))?;
    }
    cfg.mix
        .parse::<valuerl_sim::task::OperatorMix>()
        .map_err(|e| anyhow::anyhow!("mix: {e}"))?;
    for h in &cfg.histories {
        history_mode(h, cfg.history_timing, 10)?;
    }
    for v in &cfg.variants {
        v.parse::<valuerl_policy::Variant>()
            .map_err(|e| anyhow::anyhow!("variants: {e}"))?;
    }
    for v in &cfg.online_variants {
        v.parse::<valuerl_online::OnlineVariant>()
            .map_err(|e| anyhow::anyhow!("online_variants: {e}"))?;
    }
    valuerl_value::ValueConfig::preset(&cfg.value_preset)
        .map_err(|e| anyhow::anyhow!("value_preset: {e}"))?;
    if let Some(p) = &cfg.value_image_only_preset {
        valuerl_value::ValueConfig::preset(p)
            .map_err(|e| anyhow::anyhow!("value_image_only_preset: {e}"))?;
    }
    valuerl_policy::PolicyConfig::preset(&cfg.policy_preset)
        .map_err(|e| anyhow::anyhow!("policy_preset: {e}"))?;
    let mut sizes = vec![
        ("value_steps", cfg.value_steps as usize),
        ("value_eval_episodes", cfg.value_eval_episodes),
        ("policy_steps", cfg.policy_steps as usize),
        ("eval_episodes", cfg.eval_episodes),
    ];
    sizes.extend(cfg.episodes.iter().map(|&n| ("episodes", n)));
    if !cfg.online_variants.is_empty() {
        sizes.extend([
            ("online_rounds", cfg.online_rounds),
            ("online_rollouts", cfg.online_rollouts),
            ("online_steps", cfg.online_steps as usize),
        ]);
    }
    if let Some((field, _)) = sizes.iter().find(|(_, n)| *n == 0) {
        bail!("{field}: must be at least 1");
    }
    if !(cfg.t_max.is_finite() && cfg.t_max > 0.0 && cfg.c_fail.is_finite() && cfg.c_fail >= 0.0) {
        bail!(
            "t_max {} / c_fail {}: t_max must be above 0 and c_fail at least 0",
            cfg.t_max,
            cfg.c_fail
        );
    }
    Ok(())
}

/// `(task, history, operator profile, [Low, Medium, High] frame counts)`.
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

pub fn run(a: RunArgs) -> Result<()> {
    let cfg = read_config(a.config.as_deref())?;
    let force_from = match &a.from {
        Some(s) => STAGES
            .iter()
            .position(|x| x == s)
            .with_context(|| format!("--from {s:?}: expected one of {STAGES:?}"))?,
        None => STAGES.len(),
    };
    let root = a.out.clone();
    std::fs::create_dir_all(&root).with_context(|| format!("{}", root.display()))?;
    // One `valuerl run` per run directory: a second fails at once, naming the first's pid.
    let _lock = valuerl_nn::run_dir::lock(&root)?;
    // The resolved config, so `valuerl report RUN` and reruns see exactly what ran.
    if !a.report_only {
        valuerl_fs::write(&root.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    }
    let mut r = Runner {
        report_only: a.report_only,
        root: root.clone(),
        force_from,
        timings: Default::default(),
    };
    let largest = cfg.episodes.iter().copied().max().unwrap_or(0);
    let jobs = match a.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        j => j,
    };
    let mut results = StudyResults {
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
    for task in &cfg.tasks {
        // 1. Datasets: one per size, and the held-out set the metrics are scored on.
        let mut data_fp = std::collections::BTreeMap::new();
        // The env spec is part of the inputs: a change of the task's observation layout
        // (e.g. new object-state fields) invalidates the data and everything downstream.
        let spec = valuerl_sim::task::spec(task.parse()?, &valuerl_sim::SimOptions::default());
        for &n in &cfg.episodes {
            let dir = root.join(format!("data/{task}-{n}"));
            let fp = generate_unit(&mut r, &cfg, task, &spec, n, cfg.seed, &dir)?;
            data_fp.insert(n, fp);
        }
        let heldout = if cfg.value_eval_episodes > 0 {
            let dir = root.join(format!("data/{task}-heldout"));
            let seed = heldout_seed(cfg.seed);
            let fp = generate_unit(
                &mut r,
                &cfg,
                task,
                &spec,
                cfg.value_eval_episodes,
                seed,
                &dir,
            )?;
            Some(fp)
        } else {
            None
        };
        let big = root.join(format!("data/{task}-{largest}/dataset"));
        // 2. Value estimators of the history ablation (and the image-only reference).
        let mut value_fp = std::collections::BTreeMap::new();
        // `jobs` at a time: each holds the largest dataset's images still encoded (about
        // 0.1 GB at 400 episodes) and decodes only the frames its batches draw.
        let mut trainings = Vec::new();
        for h in cfg.value_variants() {
            let dir = root.join(format!("value/{task}/{h}"));
            let preset = cfg.value_preset_of(&h).to_string();
            let mode = history_mode(&h, cfg.history_timing, spec.fps)?;
            let inputs = (
                &data_fp[&largest],
                &mode,
                &preset,
                cfg.value_steps,
                cfg.t_max,
                cfg.c_fail,
                cfg.seed,
            );
            match r.prepare("value", &dir, &inputs)? {
                Ok(fp) => {
                    value_fp.insert(h.clone(), fp);
                }
                Err(pending) => {
                    value_fp.insert(h.clone(), pending.fingerprint.clone());
                    let big = big.clone();
                    let target =
                        serde_json::json!({"target": {"t_max": cfg.t_max, "c_fail": cfg.c_fail}});
                    let (steps, seed) = (cfg.value_steps, cfg.seed);
                    let job: Job = Box::new(move || {
                        let over = dir.join("override.json");
                        valuerl_fs::write(&over, &serde_json::to_vec(&target)?)?;
                        crate::value::run(ValueCmd::Train(ValueTrainArgs {
                            dataset: vec![big],
                            ratio: None,
                            preset,
                            config: Some(over),
                            history: Some(mode),
                            backbone: None,
                            steps: Some(steps),
                            seed: Some(seed),
                            out: dir.join("model"),
                            resume: true,
                            overwrite: false,
                            success: Default::default(),
                        }))
                    });
                    trainings.push((pending, job));
                }
            }
        }
        r.run_parallel(trainings, jobs)?;
        // 3. Annotated + labelled copies: every size for the histories the policies use
        //    (short for VG-Soft / VG-Strict / BC's data, none for VG-NH), the largest for all,
        //    and the held-out set for every estimator.
        let mut ann_fp = std::collections::BTreeMap::new();
        let mut annotations = Vec::new();
        let mut copies: Vec<(String, String, Option<usize>, String)> = Vec::new();
        for h in cfg.value_variants() {
            for &n in &cfg.episodes {
                let used = |v: &str| cfg.variants.iter().any(|x| x == v);
                let needed = h != IMAGE_ONLY
                    && (n == largest
                        || h == "short"
                        || (h == "none" && used("vg-nh"))
                        || (h == "long" && used("vg-lh")));
                if needed {
                    copies.push((
                        h.clone(),
                        format!("n{n}-{h}"),
                        Some(n),
                        format!("{task}-{n}"),
                    ));
                }
            }
            if heldout.is_some() {
                copies.push((
                    h.clone(),
                    format!("heldout-{h}"),
                    None,
                    format!("{task}-heldout"),
                ));
            }
        }
        for (h, name, n, data) in copies {
            let dir = root.join(format!("annotated/{task}/{name}"));
            let dfp = match n {
                Some(n) => &data_fp[&n],
                None => heldout.as_ref().context("held-out data")?,
            };
            let inputs = (dfp, &value_fp[&h]);
            let fp = match r.prepare("annotate", &dir, &inputs)? {
                Ok(fp) => fp,
                Err(pending) => {
                    let fp = pending.fingerprint.clone();
                    let src = root.join(format!("data/{data}/dataset"));
                    let model = root.join(format!("value/{task}/{h}/model"));
                    let t_max = cfg.t_max;
                    let job: Job = Box::new(move || {
                        let ds = dir.join("dataset");
                        copy_dir(&src, &ds)?;
                        crate::value::run(ValueCmd::Annotate(AnnotateArgs {
                            model,
                            dataset: ds.clone(),
                            every: None,
                            smooth: None,
                        }))?;
                        for (preset, column) in [("strict", "quality"), ("soft", "quality_soft")] {
                            crate::quality::run(QualityCmd::Label(label_args(
                                &ds, preset, column, t_max,
                            )))?;
                        }
                        Ok(())
                    });
                    annotations.push((pending, job));
                    fp
                }
            };
            ann_fp.insert(name, fp);
        }
        r.run_parallel(annotations, jobs)?;
        // 4. Reliability metrics of each estimator, on the held-out episodes (or the largest
        //    dataset without them), from the raw per-frame predictions.
        for h in cfg.value_variants() {
            let dir = root.join(format!("metrics/{task}/{h}"));
            let scored = match heldout {
                Some(_) => format!("heldout-{h}"),
                None => format!("n{largest}-{h}"),
            };
            let ds = root.join(format!("annotated/{task}/{scored}/dataset"));
            let inputs = (&ann_fp[&scored], "bootstrap-200", "value_raw");
            let t_max = cfg.t_max;
            let c_fail = cfg.c_fail;
            r.unit("metrics", &dir, &inputs, || {
                let source = crate::metrics::Source {
                    input: None,
                    dataset: Some(ds.clone()),
                    value_column: "value_raw".into(),
                    c_fail,
                    success: Default::default(),
                };
                let (input, fps) = crate::metrics::load(&source, t_max as u32)?;
                let fps = fps.context("a dataset has an fps")?;
                let params = valuerl_metrics::MetricParams {
                    t_max: t_max as u32,
                    ..Default::default()
                }
                .at_fps(f64::from(fps))?;
                let report = valuerl_metrics::compute(&input, &params)?;
                valuerl_fs::write(
                    &dir.join("metrics.json"),
                    &serde_json::to_vec_pretty(&report)?,
                )?;
                let seed = seed_for(cfg.seed, &format!("{task}/{h}"));
                let ci = bootstrap_ci(&input, &params, seed, 200);
                valuerl_fs::write(
                    &dir.join("metrics_ci.json"),
                    &serde_json::to_vec_pretty(&ci)?,
                )?;
                let ep = input.episodes.iter().position(|e| e.success).unwrap_or(0);
                crate::metrics::plot_input(
                    &input,
                    &source,
                    &params,
                    ep,
                    &dir.join("value_curve.png"),
                )
            })?;
            let text = read_output_text(&dir.join("metrics.json"))?;
            results
                .metrics
                .push((task.clone(), h.clone(), serde_json::from_str(&text)?));
            let text = read_output_text(&dir.join("metrics_ci.json"))?;
            results
                .metric_ci
                .push((task.clone(), h.clone(), serde_json::from_str(&text)?));
            if h != IMAGE_ONLY {
                let counts = label_histogram(
                    task,
                    &h,
                    &root.join(format!("annotated/{task}/n{largest}-{h}/dataset")),
                )?;
                results.labels.extend(counts.by_operator);
                results.labels_by_stage.extend(counts.by_stage);
                results
                    .labels_by_stage_operator
                    .extend(counts.by_stage_operator);
            }
            let counts = label_histogram(task, &h, &ds)?;
            results.scored_labels.extend(counts.by_operator);
            results
                .scored_labels_by_stage_operator
                .extend(counts.by_stage_operator);
        }
        results.scored_on.push((
            task.clone(),
            match heldout {
                Some(_) => format!(
                    "{} held-out episodes (data/{task}-heldout, seed {}), never trained on",
                    cfg.value_eval_episodes,
                    heldout_seed(cfg.seed)
                ),
                None => format!("the {largest} training episodes (no held-out set configured)"),
            },
        ));
        // 5-6. Policies per data size and variant, and their evaluation.
        let ecfg = EvalConfig {
            task: task.parse()?,
            episodes: cfg.eval_episodes,
            seed: cfg.seed ^ 0x6576_616c,
            threads: 0,
            ..EvalConfig::default()
        };
        // The trainings are independent: run them `jobs` at a time (each on its own threads).
        let mut trainings = Vec::new();
        let mut policies = Vec::new();
        for &n in &cfg.episodes {
            for v in &cfg.variants {
                let scaled = cfg.scaling_variants.as_ref().is_none_or(|s| s.contains(v));
                if n != largest && !scaled {
                    continue;
                }
                let (h, column) = match v.as_str() {
                    "bc" | "vg-strict" => ("short", "quality"),
                    "vg-soft" => ("short", "quality_soft"),
                    "vg-nh" => ("none", "quality"),
                    "vg-lh" => ("long", "quality"),
                    other => bail!("variants: unknown {other:?}"),
                };
                let Some(afp) = ann_fp.get(&format!("n{n}-{h}")) else {
                    bail!("variant {v} needs the {h:?} history variant in `histories`");
                };
                for (k, seed) in cfg
                    .replicate_seeds(cfg.policy_seeds)
                    .into_iter()
                    .enumerate()
                {
                    let name = replicate_name(n, v, k);
                    let dir = root.join(format!("policy/{task}/{name}"));
                    let inputs = (afp, v, &cfg.policy_preset, cfg.policy_steps, seed);
                    let pfp = match r.prepare("policy", &dir, &inputs)? {
                        Ok(fp) => fp,
                        Err(pending) => {
                            let fp = pending.fingerprint.clone();
                            let args = PolicyTrainArgs {
                                dataset: vec![
                                    root.join(format!("annotated/{task}/n{n}-{h}/dataset"))
                                ],
                                variant: v.clone(),
                                quality_column: Some(column.into()),
                                preset: cfg.policy_preset.clone(),
                                config: None,
                                steps: Some(cfg.policy_steps),
                                seed: Some(seed),
                                out: dir.join("model"),
                                resume: true,
                                overwrite: false,
                            };
                            let job: Job =
                                Box::new(move || crate::policy::train(&args).map(|_| ()));
                            trainings.push((pending, job));
                            fp
                        }
                    };
                    policies.push((n, v.clone(), seed, name, dir, pfp));
                }
            }
        }
        r.run_parallel(trainings, jobs)?;
        for (n, v, seed, name, dir, pfp) in policies {
            let edir = root.join(format!("eval/{task}/{name}"));
            let model = dir.join("model");
            r.unit("eval", &edir, &(pfp, &ecfg), || {
                let rep = eval_subject(&EvalSubject::Policy(model.clone()), &ecfg, None)?;
                valuerl_fs::write(&edir.join("eval.json"), &serde_json::to_vec_pretty(&rep)?)?;
                Ok(())
            })?;
            let rep: EvalReport = serde_json::from_slice(&read_output(&edir.join("eval.json"))?)?;
            results.evals.push(EvalRow {
                task: task.clone(),
                episodes: n,
                subject: v,
                policy_seed: Some(seed),
                report: rep,
            });
        }
        for (name, subject) in [
            ("random", EvalSubject::Random),
            (
                "scripted-expert",
                EvalSubject::Scripted(OperatorProfile::Expert),
            ),
        ] {
            let edir = root.join(format!("eval/{task}/{name}"));
            r.unit("eval", &edir, &(name, &ecfg), || {
                let rep = eval_subject(&subject, &ecfg, None)?;
                valuerl_fs::write(&edir.join("eval.json"), &serde_json::to_vec_pretty(&rep)?)?;
                Ok(())
            })?;
            let rep: EvalReport = serde_json::from_slice(&read_output(&edir.join("eval.json"))?)?;
            results.evals.push(EvalRow {
                task: task.clone(),
                episodes: 0,
                subject: name.into(),
                policy_seed: None,
                report: rep,
            });
        }
        // 7. Online rounds from VG-Strict at the largest size (the paper starts from it), one
        // run per variant and online replicate, each from its own VG-Strict replicate.
        if !cfg.online_variants.is_empty() {
            let offline = root.join(format!("annotated/{task}/n{largest}-short/dataset"));
            // `jobs` at a time, like the value stage (each holds the offline dataset's images
            // encoded for value fine-tuning).
            let mut runs = Vec::new();
            let mut dirs = Vec::new();
            for (k, seed) in cfg
                .replicate_seeds(cfg.online_seeds)
                .into_iter()
                .enumerate()
            {
                let base_dir = root.join(format!(
                    "policy/{task}/{}",
                    replicate_name(largest, "vg-strict", k)
                ));
                let base = base_dir.join("model");
                if !base.join("policy.json").exists() {
                    bail!("online_variants need the vg-strict policy variant");
                }
                let pfp = std::fs::read_to_string(base_dir.join("done.json")).unwrap_or_default();
                // Round 0 of every online run is this replicate's offline evaluation (same
                // policy, layouts and episodes), taken from the eval stage.
                let base_eval = root.join(format!(
                    "eval/{task}/{}/eval.json",
                    replicate_name(largest, "vg-strict", k)
                ));
                for v in &cfg.online_variants {
                    let value = match v.as_str() {
                        "online-strict" | "online-soft" => Some("short"),
                        "online-nh" => Some("none"),
                        "dagger" => None,
                        other => bail!("online_variants: unknown {other:?}"),
                    };
                    let value_dir = match value {
                        Some(h) => {
                            if !cfg.histories.iter().any(|x| x == h) {
                                bail!("online variant {v} needs the {h:?} history variant");
                            }
                            Some(root.join(format!("value/{task}/{h}/model")))
                        }
                        None => None,
                    };
                    let vfp = value.map(|h| value_fp[h].clone());
                    let dir = root.join(format!("online/{task}/{}", replicate(v, k)));
                    let inputs = (
                        &pfp,
                        &vfp,
                        v,
                        cfg.online_rounds,
                        cfg.online_rollouts,
                        cfg.online_steps,
                        cfg.online_value_steps,
                        cfg.eval_episodes,
                        seed,
                    );
                    let args = crate::online::RunArgs {
                        policy: base.clone(),
                        value: value_dir,
                        offline: vec![offline.clone()],
                        task: task.clone(),
                        rounds: Some(cfg.online_rounds),
                        rollouts_per_round: Some(cfg.online_rollouts),
                        variant: v.clone(),
                        eval_episodes: Some(cfg.eval_episodes),
                        adapter_steps: Some(cfg.online_steps),
                        seed: Some(seed),
                        // Set to the job's share of the cores when it runs.
                        threads: None,
                        preset: "paper".into(),
                        config: None,
                        base_eval: Some(base_eval.clone()),
                        out: dir.join("run"),
                    };
                    let steps = cfg.online_steps;
                    let vsteps = cfg.online_value_steps;
                    let eval_seed = ecfg.seed;
                    // The gate trace of Online-Strict's first replicate.
                    let gate = v == "online-strict" && k == 0;
                    if let Err(pending) = r.prepare("online", &dir, &inputs)? {
                        let dir = dir.clone();
                        let job: Job = Box::new(move || {
                            let over = dir.join("override.json");
                            valuerl_fs::write(
                                &over,
                                &serde_json::to_vec(&serde_json::json!({
                                    "dagger_steps": steps,
                                    "value_steps": vsteps,
                                    "eval_seed": eval_seed,
                                }))?,
                            )?;
                            let mut a = args;
                            a.config = Some(over);
                            a.threads = Some(rayon::current_num_threads());
                            if crate::online::online_run(&a)?.is_none() {
                                bail!("online run {} stopped early", a.out.display());
                            }
                            if gate {
                                crate::online::gate_plot(&crate::online::GatePlotArgs {
                                    run: a.out.clone(),
                                    round: None,
                                    episode: 0,
                                    out: dir.join("gate.png"),
                                })?;
                            }
                            Ok(())
                        });
                        runs.push((pending, job));
                    }
                    dirs.push(dir);
                }
            }
            r.run_parallel(runs, jobs)?;
            for dir in dirs {
                let run = dir.join("run");
                let s: valuerl_online::OnlineSummary =
                    serde_json::from_slice(&read_output(&run.join("summary.json"))?)?;
                for round in &s.rounds {
                    let path = run.join(format!("round-{}/eval.json", round.round));
                    let report: EvalReport = serde_json::from_slice(
                        &std::fs::read(&path).with_context(|| format!("{}", path.display()))?,
                    )
                    .with_context(|| format!("{}", path.display()))?;
                    results.online_evals.push(OnlineEvalRow {
                        task: task.clone(),
                        variant: s.variant.name().to_string(),
                        seed: s.seed,
                        round: round.round,
                        report,
                    });
                }
                results.online.push((task.clone(), s));
            }
        }
    }
    // 7. Report (always rewritten).
    results.timings = r.timings.clone();
    crate::report::write(&root, &mut results)?;
    eprintln!("report: {}", root.join("report/report.md").display());
    Ok(())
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

/// The directory name of replicate `k` of variant `v` at `n` episodes: `n{n}-{v}` for the
/// first (so a single-seed run keeps its layout), `n{n}-{v}-s{k}` after.
fn replicate_name(n: usize, v: &str, k: usize) -> String {
    format!("n{n}-{}", replicate(v, k))
}

/// `name` for replicate 0, `name-s{k}` for replicate `k`.
fn replicate(name: &str, k: usize) -> String {
    if k == 0 {
        name.to_string()
    } else {
        format!("{name}-s{k}")
    }
}

/// A seed for one named draw of the run (`what` names it).
/// The run seed of the held-out dataset: its own stream of the study seed, so its layouts
/// share no seed with the training datasets'.
pub fn heldout_seed(seed: u64) -> u64 {
    seed_for(seed, "value-heldout")
}

/// Generate `n` episodes of `task` with run seed `seed` into `dir/dataset` (a unit).
fn generate_unit(
    r: &mut Runner,
    cfg: &StudyConfig,
    task: &str,
    spec: &valuerl_core::EnvSpec,
    n: usize,
    seed: u64,
    dir: &Path,
) -> Result<String> {
    let inputs = (task, n, &cfg.mix, seed, spec, cfg.demo_actuation_noise);
    let ds = dir.join("dataset");
    r.unit("generate", dir, &inputs, || {
        let g = crate::dataset::GenerateArgs {
            task: task.to_string(),
            episodes: Some(n),
            hours: None,
            mix: cfg.mix.clone(),
            seed,
            out: ds.clone(),
            threads: 0,
            image_size: 64,
            overwrite: true,
            video: None,
            actuation_noise: cfg.demo_actuation_noise,
        };
        crate::dataset::generate(&g, true).map(|_| ())
    })
}

pub(crate) fn seed_for(seed: u64, what: &str) -> u64 {
    valuerl_core::rng::mix64(seed ^ valuerl_core::rng::fnv1a(what))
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

fn label_args(ds: &Path, preset: &str, column: &str, t_max: f64) -> LabelArgs {
    LabelArgs {
        dataset: ds.to_path_buf(),
        preset: preset.into(),
        value_column: "value".into(),
        column: column.into(),
        delta: None,
        top: None,
        c_fail: 2500.0,
        success: Default::default(),
        t_max: Some(t_max),
        json: true,
    }
}

/// Strict-label counts of an annotated dataset per operator profile, and per subgoal stage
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The held-out set's layouts share no seed with any training dataset's (the largest
    /// holds every smaller one: episodes are functions of the run seed and their index).
    #[test]
    fn heldout_layouts_share_no_seed_with_the_training_data() {
        let cfg = StudyConfig::default();
        let n = cfg.episodes.iter().copied().max().unwrap() as u64;
        let task = "chip-insertion";
        let train: std::collections::HashSet<u64> = (0..n)
            .map(|i| valuerl_core::rng::episode_seeds(cfg.seed, task, i).layout)
            .collect();
        assert_ne!(heldout_seed(cfg.seed), cfg.seed);
        for i in 0..cfg.value_eval_episodes as u64 {
            let s = valuerl_core::rng::episode_seeds(heldout_seed(cfg.seed), task, i);
            assert!(!train.contains(&s.layout), "held-out episode {i}");
        }
    }

    /// The paper's histories: 5 and 30 frames at 30 Hz span 2 and 10 frames at 10 Hz, or
    /// 5 and 30 consecutive frames.
    #[test]
    fn history_modes_follow_the_timing() {
        let h = |name, t| history_mode(name, t, 10).unwrap();
        assert_eq!(h("none", HistoryTiming::PaperTime), "none");
        assert_eq!(h("short", HistoryTiming::PaperTime), "stack:2");
        assert_eq!(h("long", HistoryTiming::PaperTime), "stack:10");
        assert_eq!(h("short", HistoryTiming::Consecutive), "stack:5");
        assert_eq!(h("long", HistoryTiming::Consecutive), "stack:30");
        assert_eq!(
            history_mode("long", HistoryTiming::PaperTime, 30).unwrap(),
            "stack:30"
        );
        assert!(history_mode("medium", HistoryTiming::PaperTime, 10).is_err());
    }

    #[test]
    fn built_in_default_is_configs_quick_and_every_preset_parses() {
        assert_eq!(read_config(None).unwrap(), StudyConfig::default());
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in ["smoke", "quick", "paper"] {
            let c = read_config(Some(&dir.join(format!("{name}.toml")))).unwrap();
            assert!(!c.episodes.is_empty(), "{name}");
        }
        // scaling_variants must name trained variants.
        let p = std::env::temp_dir().join(format!("valuerl-scaling-{}.toml", std::process::id()));
        std::fs::write(
            &p,
            "variants = [\"bc\"]\nscaling_variants = [\"vg-strict\"]\n",
        )
        .unwrap();
        let err = read_config(Some(&p)).unwrap_err().to_string();
        assert!(
            err.contains("scaling_variants") && err.contains("vg-strict"),
            "{err}"
        );
        std::fs::write(&p, "policy_seeds = 0\n").unwrap();
        let err = read_config(Some(&p)).unwrap_err().to_string();
        let _ = std::fs::remove_file(&p);
        assert!(err.contains("policy_seeds"), "{err}");
    }
}
