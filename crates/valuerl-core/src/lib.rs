//! The vocabulary every valuerl crate shares: episodes and their ground-truth annotations
//! (stages, subgoal boundaries, error segments, human interventions), the gymnasium-like
//! [`Env`] trait with [`Agent`]s that act in it, seeded random streams derived from one run
//! seed, a deterministic parallel episode runner, shards of episode lists for cluster job
//! arrays ([`Shard`]), layered configuration ([`config`]: presets overridden by JSON),
//! normalisation statistics, and the
//! conversion of windows given in frames at 30 Hz to a dataset's frame rate ([`time`]).
//!
//! This crate must not know about tensors, files or any specific task: simulated tasks live in
//! `valuerl-sim`, datasets on disk in `valuerl-data`.

pub mod config;
pub mod env;
pub mod episode;
pub mod rng;
pub mod runner;
pub mod shard;
pub mod stats;
pub mod time;

pub use env::{
    ActionChunk, Agent, Env, EnvSpec, ErrorEvent, Image, Observation, StepInfo, StepResult,
};
pub use episode::{AnnotationError, Episode, EpisodeMeta, ErrorSegment, Frame, OperatorProfile};
pub use rng::{episode_seeds, stream_rng, EpisodeSeeds, Stream};
pub use runner::{rollout, run_indexed, run_on_pools, PoolJob, RolloutMeta};
pub use shard::{Shard, ShardError};
pub use stats::FeatureStats;
