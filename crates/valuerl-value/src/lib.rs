//! Stage 1 of Robo-ValueRL (paper section 3.1, appendix A): a history-conditioned
//! distributional value estimator. The current multi-view observation and the language
//! instruction form a vision-language context; the visual history is encoded by the same
//! image encoder and summarised by a Perceiver resampler; a learnable value query, appended
//! to the history tokens, attends to the context in a small transformer head that outputs
//! `K = 256` logits over value bins. Targets are remaining time with a failure penalty,
//! HL-Gauss soft targets, cross-entropy; values decode by expectation. Also: training with
//! AdamW, warm-up + cosine, clipping, exact resume; and annotation of whole datasets.
//! The image encoder is a small ViT trained from scratch by default, or the frozen vision
//! tower of a local SigLIP / PaliGemma checkpoint with an on-disk feature cache
//! ([`backbone`], [`features`]).
//!
//! This crate must not know about policies, the CLI or specific tasks; it reads episodes
//! through `valuerl-data` and tensors through `valuerl-nn`.

pub mod annotate;
pub mod backbone;
pub mod config;
pub mod data;
mod error;
pub mod features;
pub mod live;
pub mod loaded;
pub mod model;
pub mod spline;
pub mod targets;
pub mod tower;
pub mod train;

pub use backbone::{Backbone, Pretrained};
pub use config::{HistoryMode, ValueConfig};
pub use error::ValueError;
pub use model::ValueEstimator;
