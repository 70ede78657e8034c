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
//! Around them: [`collect`] rolls the deployed policy out with the scripted human intervener
//! into per-round LeRobot datasets; [`train`] trains the adapter on batches mixing online
//! and offline frames; [`agent`] deploys base + adapter; [`run`] chains rounds (collect,
//! value fine-tuning, re-annotation and labels, adapter or DAgger retraining, evaluation)
//! with resume at unit boundaries.
//!
//! [`adapter`] and [`loss`] must not know how rollouts are collected, mixed or labelled:
//! callers hand them tensors and a [`SampleKind`] per sample, and the base policy is seen
//! only through the tensors it produced; the adapter never updates it. This crate must not
//! know how the value estimator or the policy work inside (it uses their crates' public
//! training and inference functions); the tensor backend is reached only through
//! `valuerl-nn`.

pub mod adapter;
pub mod agent;
pub mod collect;
pub mod error;
pub mod loss;
pub mod run;
pub mod train;

pub use adapter::{sigmoid, AdapterConfig, AdapterOutput, ResidualAdapter};
pub use agent::{OnlinePolicy, TrainedAdapter};
pub use collect::{collect, CollectConfig, CollectSummary, POLICY_ACTION};
pub use error::OnlineError;
pub use loss::{
    adapter_loss, bce_with_logits, gate_target, softplus, AdapterLossConfig, LossParts, SampleKind,
};
pub use run::{run_online, OnlineConfig, OnlineInputs, OnlineSummary, OnlineVariant, RunEvent};
pub use train::{load_adapter, train_adapter, AdapterData, AdapterTrainConfig, Control};
