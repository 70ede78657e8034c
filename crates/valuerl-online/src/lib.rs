//! Stage 4 of Robo-ValueRL (paper §3.3 "Online Residual Policy Adaptation", appendix C.3
//! "Online Adapter"): the gated residual adapter `h_phi` that refines the action chunk of a
//! frozen, offline-trained base policy, and the adapter objective
//! `L_adapter = L_corr + lambda_keep L_keep + lambda_gate L_gate`.
//!
//! [`adapter`] holds the network: the base policy's action context is compressed by a
//! Perceiver into a few latent tokens, joined with a robot-state token and one token per
//! base action step, and a small transformer predicts a bounded residual
//! `r = r_max tanh(r~)` and a per-step gate `g = sigmoid(g~)`; the adapted chunk is
//! `x_adapt = x_base + g ⊙ r`. The output heads are zero-initialised, so at the start of
//! online training the adapted chunk equals the base chunk exactly. [`loss`] holds the
//! losses over the three sample categories of §3.3 (`D_on+`, `D_on-`, `D_off`), with the
//! paper's objective as the default and the released code's as the `reference-code` preset.
//!
//! This crate must not know how rollouts are collected, how online and offline samples
//! are mixed, or how quality labels are computed: callers hand it tensors and a
//! [`SampleKind`] per sample. The base policy is only seen through the tensors it produced
//! (its context and action chunk); the adapter never updates it. The tensor backend is
//! reached only through `valuerl-nn`.

pub mod adapter;
pub mod error;
pub mod loss;

pub use adapter::{sigmoid, AdapterConfig, AdapterOutput, ResidualAdapter};
pub use error::OnlineError;
pub use loss::{
    adapter_loss, bce_with_logits, gate_target, softplus, AdapterLossConfig, LossParts, SampleKind,
};
