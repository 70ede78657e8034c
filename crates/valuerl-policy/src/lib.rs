//! Stage 3 of Robo-ValueRL (paper §3.2, appendix B): the quality-conditioned consistency
//! policy. Multi-view images and/or the low-dimensional object state, the robot state and
//! the instruction with its action-quality prompt ("Quality: Low|Medium|High") become a
//! context; a consistency action head maps a noisy action chunk straight to the clean chunk,
//! so inference is one network call. The same network trained without a quality prompt is
//! the paper's BC baseline, and [`Sampler::Ddim`] runs it as a multi-step sampler for the
//! speed comparison. A policy can be an ensemble of such networks (`model.members`), each
//! chunk drawn from one of them. [`eval`] rolls policies out in the simulated tasks.
//!
//! Modules, in the paper's order: [`karras`] (noise grid, curriculum, preconditioning,
//! solver steps), [`model`] (the network), [`data`] (action chunks and normalisation),
//! [`train`] (the joint loss with an EMA target, resumable), [`policy`] (LeRobot-style
//! `reset` / `select_action` / `predict_action_chunk`), [`eval`] (success rate with Wilson
//! intervals and the failure breakdown by stage).
//!
//! This crate must not know how quality labels are computed (it reads a label column) or
//! how the value estimator works; the tensor backend is reached only through `valuerl-nn`.

pub mod config;
pub mod data;
pub mod error;
pub mod eval;
pub mod karras;
pub mod model;
pub mod policy;
pub mod prompt;
pub mod train;

pub use config::{
    ConsistencyConfig, Parameterization, PolicyConfig, PolicyModelConfig, PolicyTrainConfig,
    Variant,
};
pub use error::PolicyError;
pub use eval::{
    evaluate, evaluate_shard, summarize, EpisodeResult, EvalConfig, EvalReport, EvalSubject,
};
pub use model::ConsistencyNet;
pub use policy::{BaseOutput, ModeChoice, Policy, PolicyAgent, Quality, Sampler};
pub use train::{train, train_from, Control, Event, TrainOutcome};
