//! Shared neural-network building blocks for valuerl: seeded parameter initialisation
//! ([`ParamStore`]), safetensors checkpoints (including loading external weights under
//! upstream key names), layers composed from differentiable primitives (linear, layer
//! norm, MLP, embeddings, multi-head attention, transformer blocks), a SigLIP-style vision
//! encoder, a byte-level text encoder, a Perceiver resampler, and a resumable AdamW with
//! gradient clipping and a warm-up/cosine learning-rate schedule, and the one training loop
//! the stages share ([`trainer`]: steps, clipping, the stop on non-finite values, the metrics
//! log, validations, atomic checkpoints and exact resume).
//!
//! This is the only crate of the project that names the tensor backend (candle); the
//! types stage crates need are re-exported here ([`Tensor`], [`Var`], [`Device`],
//! [`DType`], [`D`], [`GradStore`]) so they can be written against `valuerl-nn` alone.
//! It must not know about datasets, the CLI, file layouts of episodes, or any specific
//! task, loss or robot: those belong to the stage crates that use it.
//!
//! Two rules hold throughout (and `unsafe` code lives only in [`gemm`]):
//! * every trainable computation has a backward pass: on f32 CPU tensors the layers run
//!   our fused [`kernels`] (layer norm, softmax, attention, linear, GELU, each with its own
//!   backward registered with candle's autograd and tested against the composed
//!   primitives); elsewhere they are composed from primitive candle ops (candle's fused
//!   `layer_norm`, `rms_norm` and `softmax_last_dim` silently drop gradients, so they are
//!   never used in training; see [`ops`]);
//! * every random number (initial weights, noise) comes from a ChaCha8 stream seeded by
//!   a `u64`, never from candle's unseedable RNG, so the same seed gives bit-identical
//!   weights and outputs.

pub mod attention;
pub mod checkpoint;
pub mod error;
pub mod gemm;
pub mod init;
pub mod kernels;
pub mod layers;
pub mod machine;
pub mod mode;
pub mod ops;
pub mod optim;
pub mod perceiver;
pub mod run_dir;
pub mod text;
pub mod trainer;
pub mod vit;

pub use candle_core::backprop::GradStore;
pub use candle_core::{DType, Device, IndexOp, Module, Shape, Tensor, Var, D};

/// The tensor backend itself, for the rare operation not wrapped here.
pub use candle_core as backend;

pub use attention::{CrossBlock, MultiHeadAttention, TransformerBlock};
pub use checkpoint::{
    load, load_frozen, load_frozen_mapped, load_into, load_trainable, save, save_trainable,
    tensor_shapes, trim_log_to_step, LoadReport, UpstreamKey,
};
pub use error::{NnError, Result};
pub use init::{named_rng, normal_tensor, uniform_tensor, Init, ParamBuilder, ParamStore};
pub use layers::{Activation, Embedding, LayerNorm, Linear, Mlp};
pub use machine::Machine;
pub use mode::{in_inference, inference};
pub use optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
pub use perceiver::{PerceiverConfig, PerceiverResampler, PerceiverVariant};
pub use rand_chacha::ChaCha8Rng;
pub use text::{ByteTokenizer, TextConfig, TextEncoder};
pub use trainer::{Control, LoopConfig, Outcome, Stage, StepLoss, Trainer};
pub use vit::{load_siglip_vision, siglip_vision_config, VisionEncoder, VitConfig};

/// Helpers shared by the unit tests of this crate.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod test_util {
    use candle_core::Tensor;

    /// `max |a - b|` over every entry (same shapes).
    pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }
}
