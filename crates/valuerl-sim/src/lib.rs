//! Simulated manipulation tasks for valuerl: `chip-insertion` (precise, single arm) and
//! `block-disassembly` (bimanual), each a deterministic analytic simulation (kinematics plus
//! projection-based contact; millimetres, degrees and seconds) rendered by a small CPU z-buffer
//! rasteriser into three RGB camera views; scripted teleoperators of mixed quality that record
//! heterogeneous demonstrations; and a scripted human intervener for online rollouts.
//!
//! This crate must not know about tensors or datasets on disk: it produces
//! [`valuerl_core::Episode`]s in memory.

pub mod block;
pub mod chip;
pub mod intervener;
pub mod math;
pub mod profile;
pub mod render;
pub mod task;

pub use intervener::InterveneParams;
pub use task::{
    demonstration, make_env, rollout_intervened, Intervened, OperatorMix, SimOptions, Task,
    TaskError,
};
