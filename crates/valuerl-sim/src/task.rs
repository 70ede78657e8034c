//! Task registry: build a task's environment and operators by name, and record one
//! demonstration episode from seeds alone.

use crate::block::{BlockConfig, BlockEnv, BlockOperator};
use crate::chip::{ChipConfig, ChipEnv, ChipOperator};
use crate::intervener::{InterveneParams, Intervener};
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use valuerl_core::rng::{episode_seeds, stream_rng};
use valuerl_core::runner::{rollout, RolloutMeta};
use valuerl_core::{Agent, Env, EnvSpec, Episode, OperatorProfile};

/// The simulated tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Precise single-arm chip insertion.
    ChipInsertion,
    /// Bimanual block disassembly and sorting.
    BlockDisassembly,
}

/// Errors naming the bad value.
#[derive(Debug, Error, PartialEq)]
pub enum TaskError {
    /// An unknown task name.
    #[error("unknown task {0:?} (expected chip-insertion or block-disassembly)")]
    UnknownTask(String),
    /// An unsupported image size.
    #[error("image size {0} is not supported (expected 64, 96 or 128)")]
    ImageSize(u32),
    /// An actuation noise outside `[0, 2]` or not finite.
    #[error("actuation noise {0}: expected a finite value in [0, 2]")]
    ActuationNoise(f32),
    /// A bad operator mix.
    #[error("operator mix {0:?}: {1}")]
    Mix(String, String),
}

impl std::str::FromStr for Task {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "chip-insertion" | "chip" => Ok(Task::ChipInsertion),
            "block-disassembly" | "block" => Ok(Task::BlockDisassembly),
            other => Err(TaskError::UnknownTask(other.to_string())),
        }
    }
}

impl Task {
    /// The name used on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            Task::ChipInsertion => "chip-insertion",
            Task::BlockDisassembly => "block-disassembly",
        }
    }
    /// All tasks.
    pub const ALL: [Task; 2] = [Task::ChipInsertion, Task::BlockDisassembly];
}

/// Shared simulation options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimOptions {
    /// Camera image size (64, 96 or 128).
    pub image_size: u32,
    /// Render camera views.
    pub render: bool,
    /// Chip insertion's arm tracking error ([`ChipConfig::actuation_noise`]) instead of the
    /// task's default: demonstrations recorded under a larger one are DART-style perturbed
    /// demonstrations (Laskey et al. 2017), where the operator's commands are recorded while
    /// the executed motion strays, so the data show recoveries from the states a learned
    /// policy drifts into. `None`: the task's own. Block disassembly's arms execute commands
    /// exactly and ignore it.
    pub actuation_noise: Option<f32>,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            image_size: 64,
            render: true,
            actuation_noise: None,
        }
    }
}

impl SimOptions {
    /// Check the options.
    pub fn validate(&self) -> Result<(), TaskError> {
        if ![64, 96, 128].contains(&self.image_size) {
            return Err(TaskError::ImageSize(self.image_size));
        }
        if let Some(k) = self.actuation_noise {
            if !(k.is_finite() && (0.0..=2.0).contains(&k)) {
                return Err(TaskError::ActuationNoise(k));
            }
        }
        Ok(())
    }
}

/// Fractions of episodes per operator profile, e.g. `expert=0.2,average=0.5,novice=0.3`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorMix(pub Vec<(OperatorProfile, f64)>);

impl Default for OperatorMix {
    fn default() -> Self {
        OperatorMix(vec![
            (OperatorProfile::Expert, 0.2),
            (OperatorProfile::Average, 0.5),
            (OperatorProfile::Novice, 0.3),
        ])
    }
}

impl std::str::FromStr for OperatorMix {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut out = Vec::new();
        for part in s.split(',').filter(|p| !p.trim().is_empty()) {
            let (name, frac) = part.split_once('=').ok_or_else(|| {
                TaskError::Mix(s.into(), format!("{part:?} is not name=fraction"))
            })?;
            let p: OperatorProfile = name
                .trim()
                .parse()
                .map_err(|e: String| TaskError::Mix(s.into(), e))?;
            let f: f64 = frac
                .trim()
                .parse()
                .map_err(|_| TaskError::Mix(s.into(), format!("{frac:?} is not a number")))?;
            if !(f.is_finite() && f >= 0.0) {
                return Err(TaskError::Mix(
                    s.into(),
                    format!("fraction {f} must be >= 0"),
                ));
            }
            out.push((p, f));
        }
        let total: f64 = out.iter().map(|x| x.1).sum();
        if out.is_empty() || total <= 0.0 {
            return Err(TaskError::Mix(
                s.into(),
                "fractions must sum to more than 0".into(),
            ));
        }
        Ok(OperatorMix(
            out.into_iter().map(|(p, f)| (p, f / total)).collect(),
        ))
    }
}

impl OperatorMix {
    /// The profile of an episode, drawn from its profile stream.
    pub fn draw(&self, profile_seed: u64) -> OperatorProfile {
        let u: f64 = stream_rng(profile_seed).gen();
        let mut acc = 0.0;
        for (p, f) in &self.0 {
            acc += f;
            if u < acc {
                return *p;
            }
        }
        self.0
            .last()
            .map(|x| x.0)
            .unwrap_or(OperatorProfile::Expert)
    }
}

/// The environment spec of `task` under `opts`.
pub fn spec(task: Task, opts: &SimOptions) -> EnvSpec {
    match task {
        Task::ChipInsertion => ChipEnv::new(chip_cfg(opts)).spec().clone(),
        Task::BlockDisassembly => BlockEnv::new(block_cfg(opts)).spec().clone(),
    }
}

/// Per-dimension `(low, high)` bounds of `task`'s actions (the env clips to them), e.g. for a
/// random-action baseline.
pub fn action_bounds(task: Task) -> Vec<(f32, f32)> {
    use crate::{block, chip};
    match task {
        Task::ChipInsertion => vec![
            (-chip::MAX_STEP_MM, chip::MAX_STEP_MM),
            (-chip::MAX_STEP_MM, chip::MAX_STEP_MM),
            (-chip::MAX_STEP_MM, chip::MAX_STEP_MM),
            (-chip::MAX_YAW_DEG, chip::MAX_YAW_DEG),
            (-chip::MAX_TILT_DEG, chip::MAX_TILT_DEG),
            (0.0, 1.0),
        ],
        Task::BlockDisassembly => {
            let m = block::MAX_STEP_MM;
            let arm = [(-m, m), (-m, m), (-m, m), (0.0, 1.0)];
            arm.iter().chain(arm.iter()).copied().collect()
        }
    }
}

fn chip_cfg(o: &SimOptions) -> ChipConfig {
    let d = ChipConfig::default();
    ChipConfig {
        image_size: o.image_size,
        render: o.render,
        actuation_noise: o.actuation_noise.unwrap_or(d.actuation_noise),
        ..d
    }
}

fn block_cfg(o: &SimOptions) -> BlockConfig {
    BlockConfig {
        image_size: o.image_size,
        render: o.render,
        ..BlockConfig::default()
    }
}

/// A fresh environment of `task` with `opts` (for drivers outside this crate's rollouts,
/// such as `valuerl env`); reset it with an episode's layout seed.
pub fn make_env(task: Task, opts: &SimOptions) -> Box<dyn Env> {
    match task {
        Task::ChipInsertion => Box::new(ChipEnv::new(chip_cfg(opts))),
        Task::BlockDisassembly => Box::new(BlockEnv::new(block_cfg(opts))),
    }
}

/// Roll out any agent that can act in both tasks (a learned policy, a random baseline) in
/// `task` for one episode: the layout comes from `meta.seeds.layout`, the agent is reset with
/// `meta.seeds.operator`.
pub fn rollout_with<A>(task: Task, opts: &SimOptions, meta: RolloutMeta, agent: &mut A) -> Episode
where
    A: Agent<ChipEnv> + Agent<BlockEnv>,
{
    match task {
        Task::ChipInsertion => rollout(&mut ChipEnv::new(chip_cfg(opts)), agent, meta),
        Task::BlockDisassembly => rollout(&mut BlockEnv::new(block_cfg(opts)), agent, meta),
    }
}

/// Record demonstration `index` of `task` in the run seeded `run_seed`: the operator profile
/// comes from `mix` (or `profile` when given), layout and operator from their own streams.
/// A pure function of its arguments.
pub fn demonstration(
    task: Task,
    opts: &SimOptions,
    run_seed: u64,
    index: usize,
    mix: &OperatorMix,
    profile: Option<OperatorProfile>,
) -> Episode {
    let seeds = episode_seeds(run_seed, task.name(), index as u64);
    let profile = profile.unwrap_or_else(|| mix.draw(seeds.profile));
    let meta = RolloutMeta {
        episode_index: index,
        operator: Some(profile.name().to_string()),
        seeds,
    };
    match task {
        Task::ChipInsertion => rollout(
            &mut ChipEnv::new(chip_cfg(opts)),
            &mut ChipOperator::new(profile),
            meta,
        ),
        Task::BlockDisassembly => rollout(
            &mut BlockEnv::new(block_cfg(opts)),
            &mut BlockOperator::new(profile),
            meta,
        ),
    }
}

/// Roll out `policy` in `task` watched by the scripted human intervener (paper §3.3): a
/// `human` operator of that profile takes over when the robot errs or is stuck and hands back
/// after the next subgoal. Frames the human chose are flagged `intervention`. The layout comes
/// from `meta.seeds.layout`; the intervener (and through it the policy and the human) is
/// reset with `meta.seeds.intervener`.
pub fn rollout_intervened<P>(
    task: Task,
    opts: &SimOptions,
    meta: RolloutMeta,
    policy: P,
    human: OperatorProfile,
    params: InterveneParams,
) -> Intervened<P>
where
    P: Agent<ChipEnv> + Agent<BlockEnv>,
{
    let mut meta = meta;
    meta.seeds.operator = meta.seeds.intervener;
    match task {
        Task::ChipInsertion => {
            let mut a = Intervener::new(policy, ChipOperator::new(human), params);
            let episode = rollout(&mut ChipEnv::new(chip_cfg(opts)), &mut a, meta);
            Intervened {
                episode,
                suboptimal_frames: a.suboptimal_frames(),
                policy: a.policy,
            }
        }
        Task::BlockDisassembly => {
            let mut a = Intervener::new(policy, BlockOperator::new(human), params);
            let episode = rollout(&mut BlockEnv::new(block_cfg(opts)), &mut a, meta);
            Intervened {
                episode,
                suboptimal_frames: a.suboptimal_frames(),
                policy: a.policy,
            }
        }
    }
}

/// What [`rollout_intervened`] returns.
#[derive(Debug, Clone)]
pub struct Intervened<P> {
    /// The episode (frames the human chose are flagged `intervention`).
    pub episode: Episode,
    /// The policy, for its state after the episode.
    pub policy: P,
    /// Human frames whose action was flawed (hesitation, a careless attempt).
    pub suboptimal_frames: usize,
}
