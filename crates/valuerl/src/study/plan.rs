//! The study's units of work, laid out from the config alone: what each stage makes, where
//! it lives under the run directory, and what it reads. The stages ([`super::stages`]) run
//! these units; the results ([`super::results`]) read them back. Nothing here runs anything.

use super::config::{policy_data, Estimator, History, StudyConfig};
use std::path::{Path, PathBuf};
use valuerl_online::OnlineVariant;
use valuerl_policy::Variant;
use valuerl_sim::task::Task;

/// A stage of the study, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    /// Datasets per task and size, and the held-out set.
    Generate,
    /// One value estimator per history variant (and the image-only reference).
    Value,
    /// Annotated and labelled copies of the datasets.
    Annotate,
    /// Reliability metrics of each estimator.
    Metrics,
    /// Policies per data size, variant and training seed.
    Policy,
    /// Evaluation of every policy and of the references.
    Eval,
    /// Online rounds.
    Online,
    /// The report (always rewritten).
    Report,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 8] = [
        Stage::Generate,
        Stage::Value,
        Stage::Annotate,
        Stage::Metrics,
        Stage::Policy,
        Stage::Eval,
        Stage::Online,
        Stage::Report,
    ];

    /// The name on the command line (`--from`) and in the report.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Generate => "generate",
            Stage::Value => "value",
            Stage::Annotate => "annotate",
            Stage::Metrics => "metrics",
            Stage::Policy => "policy",
            Stage::Eval => "eval",
            Stage::Online => "online",
            Stage::Report => "report",
        }
    }

    /// Whether the stage's units run `--jobs` at a time, each on its own share of the cores
    /// (the others run one after another on all cores).
    pub fn parallel(self) -> bool {
        matches!(
            self,
            Stage::Value | Stage::Annotate | Stage::Policy | Stage::Online
        )
    }
}

impl std::str::FromStr for Stage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Stage::ALL
            .into_iter()
            .find(|x| x.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Stage::ALL.iter().map(|x| x.name()).collect();
                format!("{s:?}: expected one of {names:?}")
            })
    }
}

/// Which demonstrations a dataset holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Data {
    /// `n` training episodes.
    Train(usize),
    /// The held-out episodes the metrics are scored on.
    Heldout,
}

/// A generated dataset.
#[derive(Debug, Clone)]
pub struct DataUnit {
    /// Which.
    pub data: Data,
    /// Episodes.
    pub episodes: usize,
    /// Its run seed.
    pub seed: u64,
    /// The unit directory (the dataset is `dir/dataset`).
    pub dir: PathBuf,
}

/// A trained value estimator.
#[derive(Debug, Clone)]
pub struct ValueUnit {
    /// Which.
    pub estimator: Estimator,
    /// The unit directory (the run is `dir/model`).
    pub dir: PathBuf,
}

/// An annotated and labelled copy of a dataset.
#[derive(Debug, Clone)]
pub struct CopyUnit {
    /// The estimator that annotated it.
    pub estimator: Estimator,
    /// The dataset it copies.
    pub data: Data,
    /// `n{n}-{history}` or `heldout-{estimator}`.
    pub name: String,
    /// The unit directory (the dataset is `dir/dataset`).
    pub dir: PathBuf,
}

/// One estimator's reliability metrics.
#[derive(Debug, Clone)]
pub struct MetricsUnit {
    /// Which.
    pub estimator: Estimator,
    /// The copy it scores (held-out, or the largest training set without one).
    pub scored: String,
    /// The unit directory.
    pub dir: PathBuf,
}

/// A trained policy (one replicate).
#[derive(Debug, Clone)]
pub struct PolicyUnit {
    /// Training episodes.
    pub episodes: usize,
    /// Variant.
    pub variant: Variant,
    /// Replicate index.
    pub replicate: usize,
    /// Training seed.
    pub seed: u64,
    /// The copy it trains on.
    pub copy: String,
    /// Its label column.
    pub column: &'static str,
    /// The unit directory (the run is `dir/model`).
    pub dir: PathBuf,
    /// Its evaluation's unit directory.
    pub eval_dir: PathBuf,
}

/// A reference evaluated beside the policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reference {
    /// Uniformly random actions.
    Random,
    /// The scripted expert operator.
    ScriptedExpert,
}

impl Reference {
    /// Both, in report order.
    pub const ALL: [Reference; 2] = [Reference::Random, Reference::ScriptedExpert];

    /// The name in reports and directories.
    pub fn name(self) -> &'static str {
        match self {
            Reference::Random => "random",
            Reference::ScriptedExpert => "scripted-expert",
        }
    }
}

/// One online run (a replicate of a variant).
#[derive(Debug, Clone)]
pub struct OnlineUnit {
    /// Variant.
    pub variant: OnlineVariant,
    /// Replicate index (it starts from VG-Strict's replicate of the same index).
    pub replicate: usize,
    /// The run's seed.
    pub seed: u64,
    /// The estimator it fine-tunes (none for DAgger).
    pub estimator: Option<History>,
    /// The unit directory (the run is `dir/run`).
    pub dir: PathBuf,
}

/// Every unit of one task.
#[derive(Debug, Clone)]
pub struct TaskPlan {
    /// The task.
    pub task: Task,
    /// Training datasets, then the held-out one.
    pub data: Vec<DataUnit>,
    /// Value estimators.
    pub values: Vec<ValueUnit>,
    /// Annotated copies.
    pub copies: Vec<CopyUnit>,
    /// Metrics.
    pub metrics: Vec<MetricsUnit>,
    /// Policies.
    pub policies: Vec<PolicyUnit>,
    /// References' evaluation unit directories.
    pub references: Vec<(Reference, PathBuf)>,
    /// Online runs.
    pub online: Vec<OnlineUnit>,
}

/// The directory name of replicate `k` of `name`: `name` for the first (so a single-seed run
/// keeps its layout), `name-s{k}` after.
pub fn replicate(name: &str, k: usize) -> String {
    if k == 0 {
        name.to_string()
    } else {
        format!("{name}-s{k}")
    }
}

/// The run seed of the held-out dataset: its own stream of the study seed, so its layouts
/// share no seed with the training datasets'.
pub fn heldout_seed(seed: u64) -> u64 {
    seed_for(seed, "value-heldout")
}

/// A seed for one named draw of the run (`what` names it).
pub fn seed_for(seed: u64, what: &str) -> u64 {
    valuerl_core::rng::mix64(seed ^ valuerl_core::rng::fnv1a(what))
}

impl TaskPlan {
    /// The units of `task` under `root`.
    pub fn new(cfg: &StudyConfig, task: Task, root: &Path) -> Self {
        let t = task.name();
        let largest = cfg.largest();
        let mut data: Vec<DataUnit> = cfg
            .episodes
            .iter()
            .map(|&n| DataUnit {
                data: Data::Train(n),
                episodes: n,
                seed: cfg.seed,
                dir: root.join(format!("data/{t}-{n}")),
            })
            .collect();
        if cfg.value_eval_episodes > 0 {
            data.push(DataUnit {
                data: Data::Heldout,
                episodes: cfg.value_eval_episodes,
                seed: heldout_seed(cfg.seed),
                dir: root.join(format!("data/{t}-heldout")),
            });
        }
        let heldout = cfg.value_eval_episodes > 0;
        let values = cfg
            .value_estimators()
            .into_iter()
            .map(|e| ValueUnit {
                estimator: e,
                dir: root.join(format!("value/{t}/{e}")),
            })
            .collect();
        let copies = copies(cfg, t, root, heldout);
        let metrics = cfg
            .value_estimators()
            .into_iter()
            .map(|e| MetricsUnit {
                estimator: e,
                scored: if heldout {
                    format!("heldout-{e}")
                } else {
                    format!("n{largest}-{e}")
                },
                dir: root.join(format!("metrics/{t}/{e}")),
            })
            .collect();
        TaskPlan {
            task,
            data,
            values,
            copies,
            metrics,
            policies: policies(cfg, t, root),
            references: Reference::ALL
                .into_iter()
                .map(|r| (r, root.join(format!("eval/{t}/{}", r.name()))))
                .collect(),
            online: online(cfg, t, root),
        }
    }

    /// The largest training dataset.
    pub fn largest_data(&self, cfg: &StudyConfig) -> Option<&DataUnit> {
        self.data
            .iter()
            .find(|d| d.data == Data::Train(cfg.largest()))
    }

    /// The copy named `name`.
    pub fn copy(&self, name: &str) -> Option<&CopyUnit> {
        self.copies.iter().find(|c| c.name == name)
    }

    /// The estimator `e`'s unit.
    pub fn value(&self, e: Estimator) -> Option<&ValueUnit> {
        self.values.iter().find(|v| v.estimator == e)
    }

    /// The VG-Strict policy at the largest size where online replicate `k` starts: VG-Strict's
    /// replicate `k`, or with fewer policy replicates `k` modulo their number (the online
    /// replicates then differ in their own seed only).
    pub fn online_base(&self, cfg: &StudyConfig, k: usize) -> Option<&PolicyUnit> {
        self.policies.iter().find(|p| {
            p.variant == Variant::VgStrict
                && p.episodes == cfg.largest()
                && p.replicate == k % cfg.policy_seeds.max(1)
        })
    }

    /// Every unit directory with its stage.
    pub fn unit_dirs(&self) -> Vec<(Stage, &Path)> {
        let mut out: Vec<(Stage, &Path)> = Vec::new();
        out.extend(self.data.iter().map(|u| (Stage::Generate, u.dir.as_path())));
        out.extend(self.values.iter().map(|u| (Stage::Value, u.dir.as_path())));
        out.extend(
            self.copies
                .iter()
                .map(|u| (Stage::Annotate, u.dir.as_path())),
        );
        out.extend(
            self.metrics
                .iter()
                .map(|u| (Stage::Metrics, u.dir.as_path())),
        );
        out.extend(
            self.policies
                .iter()
                .map(|u| (Stage::Policy, u.dir.as_path())),
        );
        out.extend(
            self.policies
                .iter()
                .map(|u| (Stage::Eval, u.eval_dir.as_path())),
        );
        out.extend(
            self.references
                .iter()
                .map(|(_, d)| (Stage::Eval, d.as_path())),
        );
        out.extend(self.online.iter().map(|u| (Stage::Online, u.dir.as_path())));
        out
    }
}

/// The annotated copies: every size for the histories the policies use (short for VG-Soft /
/// VG-Strict / BC's data, none for VG-NH, long for VG-LH), the largest for every history, and
/// the held-out set for every estimator.
fn copies(cfg: &StudyConfig, t: &str, root: &Path, heldout: bool) -> Vec<CopyUnit> {
    let largest = cfg.largest();
    let used = |v: Variant| cfg.variants.contains(&v);
    let mut out = Vec::new();
    for e in cfg.value_estimators() {
        if let Estimator::History(h) = e {
            for &n in &cfg.episodes {
                let needed = n == largest
                    || h == History::Short
                    || (h == History::None && used(Variant::VgNh))
                    || (h == History::Long && used(Variant::VgLh));
                if needed {
                    out.push(copy_unit(e, Data::Train(n), format!("n{n}-{e}"), t, root));
                }
            }
        }
        if heldout {
            out.push(copy_unit(e, Data::Heldout, format!("heldout-{e}"), t, root));
        }
    }
    out
}

fn copy_unit(estimator: Estimator, data: Data, name: String, t: &str, root: &Path) -> CopyUnit {
    CopyUnit {
        estimator,
        data,
        dir: root.join(format!("annotated/{t}/{name}")),
        name,
    }
}

/// Policies per data size and variant (the scaling variants at every size, the others at
/// the largest), each replicate.
fn policies(cfg: &StudyConfig, t: &str, root: &Path) -> Vec<PolicyUnit> {
    let mut out = Vec::new();
    for &n in &cfg.episodes {
        for &v in &cfg.variants {
            if !cfg.trains(v, n) {
                continue;
            }
            let (h, column) = policy_data(v);
            for (k, seed) in cfg
                .replicate_seeds(cfg.policy_seeds)
                .into_iter()
                .enumerate()
            {
                let name = format!("n{n}-{}", replicate(v.name(), k));
                out.push(PolicyUnit {
                    episodes: n,
                    variant: v,
                    replicate: k,
                    seed,
                    copy: format!("n{n}-{h}"),
                    column,
                    dir: root.join(format!("policy/{t}/{name}")),
                    eval_dir: root.join(format!("eval/{t}/{name}")),
                });
            }
        }
    }
    out
}

/// Online runs from VG-Strict at the largest size: per online replicate, per variant.
fn online(cfg: &StudyConfig, t: &str, root: &Path) -> Vec<OnlineUnit> {
    let mut out = Vec::new();
    for (k, seed) in cfg
        .replicate_seeds(cfg.online_seeds)
        .into_iter()
        .enumerate()
    {
        for &v in &cfg.online_variants {
            out.push(OnlineUnit {
                variant: v,
                replicate: k,
                seed,
                estimator: super::config::online_estimator(v),
                dir: root.join(format!("online/{t}/{}", replicate(v.name(), k))),
            });
        }
    }
    out
}

impl DataUnit {
    /// The dataset.
    pub fn dataset(&self) -> PathBuf {
        self.dir.join("dataset")
    }
}
