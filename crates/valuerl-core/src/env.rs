//! The gymnasium-like environment interface.
//!
//! `reset(seed) -> (obs, info)` and `step(action) -> (obs, reward, terminated, truncated, info)`,
//! as in gymnasium; [`StepInfo`] carries the ground truth a real robot never gives: the stage,
//! error events, success and whether a human intervened.

use serde::{Deserialize, Serialize};

/// An RGB8 image, row-major, `height * width * 3` bytes (channel-last, as LeRobot stores frames).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes, row-major RGB.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Self {
        Image {
            width,
            height,
            rgb: vec![0; (width * height * 3) as usize],
        }
    }
}

/// What the robot sees at one time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Proprioceptive state, layout documented per task in its [`EnvSpec::state_names`].
    pub state: Vec<f32>,
    /// Low-dimensional object state (LeRobot's `observation.environment_state`, as in PushT's
    /// keypoints), layout per task in [`EnvSpec::environment_state_names`]; empty when the task
    /// has none. It is what robomimic calls the `low_dim` observation: a policy may use it in
    /// place of, or beside, the camera views.
    pub environment_state: Vec<f32>,
    /// One image per camera in [`EnvSpec::cameras`] order; empty when rendering is off.
    pub images: Vec<Image>,
}

/// An error that started at this step (ground truth).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorEvent {
    /// Task-specific error type, e.g. `jam-on-rim`, `missed-grasp`.
    pub kind: String,
}

/// Ground truth after a reset or a step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StepInfo {
    /// Index into [`EnvSpec::stage_names`] of the subgoal being worked on.
    pub stage: usize,
    /// Number of subgoals of this episode (the layout decides it for some tasks).
    pub n_stages: usize,
    /// Errors that started at this step.
    pub error_events: Vec<ErrorEvent>,
    /// True while an error is unresolved (the frame lies in an error segment).
    pub in_error: bool,
    /// True once the task is complete.
    pub success: bool,
    /// True when a human (the scripted intervener) chose this step's action.
    pub intervention: bool,
}

/// The result of [`Env::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// The observation after the action.
    pub obs: Observation,
    /// Reward: 1 at the step that completes the task, 0 otherwise (sparse, as `next.reward`).
    pub reward: f32,
    /// The episode ended in the task's terminal state (success).
    pub terminated: bool,
    /// The episode ran out of time.
    pub truncated: bool,
    /// Ground truth after the step.
    pub info: StepInfo,
}

/// Static description of an environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Task name as given on the command line, e.g. `chip-insertion`.
    pub task: String,
    /// The language instruction.
    pub instruction: String,
    /// Robot type written to LeRobot's `info.json`.
    pub robot_type: String,
    /// Control rate in Hz.
    pub fps: u32,
    /// Names of the action dimensions (units in the name).
    pub action_names: Vec<String>,
    /// Names of the state dimensions (units in the name).
    pub state_names: Vec<String>,
    /// Names of the `observation.environment_state` dimensions (empty: the task has none).
    #[serde(default)]
    pub environment_state_names: Vec<String>,
    /// Camera names, used as `observation.images.<camera>`.
    pub cameras: Vec<String>,
    /// Image size (square) in pixels.
    pub image_size: u32,
    /// Names of the subgoal stages (the longest plan for tasks whose plan depends on the layout).
    pub stage_names: Vec<String>,
    /// Time limit in steps; the episode is truncated after it.
    pub max_steps: usize,
}

impl EnvSpec {
    /// Number of action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_names.len()
    }
    /// Number of state dimensions.
    pub fn state_dim(&self) -> usize {
        self.state_names.len()
    }
    /// Number of `observation.environment_state` dimensions (0 when the task has none).
    pub fn environment_state_dim(&self) -> usize {
        self.environment_state_names.len()
    }
}

/// A gymnasium-like environment.
pub trait Env: Send {
    /// The environment's static description.
    fn spec(&self) -> &EnvSpec;
    /// Start a new episode whose layout and world events derive from `seed`.
    fn reset(&mut self, seed: u64) -> (Observation, StepInfo);
    /// Apply one action (length [`EnvSpec::action_dim`]; out-of-range values are clipped).
    fn step(&mut self, action: &[f32]) -> StepResult;
    /// Stage names of the current episode's plan (length `StepInfo::n_stages`).
    fn episode_stage_names(&self) -> Vec<String> {
        self.spec().stage_names.clone()
    }
}

/// A sequence of actions to execute one per step (a policy's action chunk of horizon `H`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ActionChunk {
    /// `H` actions, each of length [`EnvSpec::action_dim`].
    pub actions: Vec<Vec<f32>>,
}

/// Anything that chooses actions in an environment of type `E`: a scripted operator (which may
/// read `E`'s privileged state, as a human sees the scene), a learned policy, or a policy
/// wrapped by the scripted human intervener.
pub trait Agent<E: Env + ?Sized> {
    /// Start a new episode; `seed` drives the agent's own randomness.
    fn reset(&mut self, seed: u64);
    /// The next action chunk (at least one action), or `None` to give up the episode.
    fn act(&mut self, env: &E, obs: &Observation, info: &StepInfo) -> Option<ActionChunk>;
    /// Whether the last chunk returned by [`Agent::act`] was chosen by a human intervener.
    fn intervening(&self) -> bool {
        false
    }
    /// Whether the last chunk returned by [`Agent::act`] was a flawed action of a scripted
    /// operator: a hesitation pause, or part of a careless attempt (a premature grasp, a
    /// rushed alignment, a misplacement). Policies and ideal controllers are never flagged.
    fn suboptimal(&self) -> bool {
        false
    }
}
