//! Configuration of the value stage. Defaults are the paper's values where it gives them
//! (appendix A); the released code's choices are the `reference-code` preset.

use crate::backbone::Backbone;
use crate::error::ValueError;
use crate::targets::Sigma;
use serde::{Deserialize, Serialize};
use valuerl_metrics::Smoothing;
use valuerl_nn::{PerceiverConfig, PerceiverVariant, TextConfig, VitConfig};

/// Which past frames of the history camera the estimator sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HistoryMode {
    /// No history.
    None,
    /// One past frame `k` frames back (the released code).
    Offset(usize),
    /// The last `k` frames before the current one.
    Stack(usize),
}

impl HistoryMode {
    /// Frame offsets (frames back from `t`) of the history frames, oldest first.
    pub fn offsets(self) -> Vec<usize> {
        match self {
            HistoryMode::None => Vec::new(),
            HistoryMode::Offset(k) => vec![k],
            HistoryMode::Stack(k) => (1..=k).rev().collect(),
        }
    }
    /// Number of history frames.
    pub fn len(self) -> usize {
        self.offsets().len()
    }
    /// Whether there is no history.
    pub fn is_empty(self) -> bool {
        self.len() == 0
    }
}

impl std::fmt::Display for HistoryMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HistoryMode::None => write!(f, "none"),
            HistoryMode::Offset(k) => write!(f, "offset:{k}"),
            HistoryMode::Stack(k) => write!(f, "stack:{k}"),
        }
    }
}

impl std::str::FromStr for HistoryMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("history {s:?}: expected none, offset:K or stack:K with K >= 1");
        if s == "none" {
            return Ok(HistoryMode::None);
        }
        let (kind, k) = s.split_once(':').ok_or_else(bad)?;
        let k: usize = k.parse().map_err(|_| bad())?;
        if k == 0 {
            return Err(bad());
        }
        match kind {
            "offset" => Ok(HistoryMode::Offset(k)),
            "stack" => Ok(HistoryMode::Stack(k)),
            _ => Err(bad()),
        }
    }
}

impl Serialize for HistoryMode {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for HistoryMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The estimator's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Cameras forming the current observation (empty: all cameras of the dataset).
    pub cameras: Vec<String>,
    /// Camera whose past frames form the history (empty: the first camera; the release uses
    /// the head camera).
    pub history_camera: String,
    /// History mode (paper section 4.1: none / short = 5 frames / long = 30 frames).
    pub history: HistoryMode,
    /// Image encoder (small SigLIP-style ViT trained from scratch). With a pretrained
    /// `backbone` only three of its fields apply: `dim` (the model width, which the tower's
    /// features are projected to), `image_size` (the dataset's frame size, resized to the
    /// tower's) and `mlp_ratio` / `activation` (the value head's MLPs); the tower's own shape
    /// comes from its checkpoint.
    pub vit: VitConfig,
    /// Where the image encoder comes from: `scratch` (default, `vit` above, trained), or the
    /// frozen vision tower of a local SigLIP / PaliGemma checkpoint with cached features
    /// ([`crate::backbone`]). Omitted from serialised configs when `scratch`, so existing
    /// configs and fingerprints are unchanged.
    #[serde(skip_serializing_if = "Backbone::is_scratch")]
    pub backbone: Backbone,
    /// Text encoder of the instruction.
    pub text: TextConfig,
    /// Perceiver resampler summarising the history into `num_queries` tokens.
    pub perceiver: PerceiverConfig,
    /// Transformer layers of the value head.
    pub head_depth: usize,
    /// Attention heads of the value head.
    pub head_heads: usize,
    /// Number of value bins `K` (appendix A: 256).
    pub bins: usize,
    /// Low-dimensional observation features (per-frame float vectors such as
    /// `observation.state` and `observation.environment_state`) given to the value head as
    /// extra context tokens, one token per feature. Not in the paper, whose estimator is
    /// image-only (section 3.1); empty by default. Omitted from serialised configs when empty,
    /// so existing configs and fingerprints are unchanged.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub state_features: Vec<String>,
    /// Z-score statistics of each of `state_features`, in the same order, taken from the
    /// first training dataset when training starts (so annotation and fine-tuning use the
    /// training data's normalisation). Empty until resolved.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub state_norm: Vec<StateNorm>,
    /// How `state_features` become context tokens: one linear token per feature (default), or
    /// one token from an MLP over all of them together. Omitted from serialised configs when
    /// the default, so existing configs and fingerprints are unchanged.
    #[serde(skip_serializing_if = "StateEncoder::is_per_feature")]
    pub state_encoder: StateEncoder,
    /// Pass every state dimension through `symlog(x) = sign(x) ln(1 + |x|)` before its
    /// z-score (as the policy's `symlog`): relative features such as the PCB's offset from the
    /// fixture matter to a millimetre near zero but span hundreds of millimetres, and a plain
    /// z-score leaves that millimetre at a few thousandths of a unit. Omitted when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub state_symlog: bool,
}

/// How the low-dimensional observation enters the value head.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateEncoder {
    /// One token per feature, `Linear(width_f, d)` of the feature alone.
    #[default]
    PerFeature,
    /// One token `fc2(gelu(fc1(s)))` of every feature concatenated (`S -> hidden -> d`, hidden
    /// `d * vit.mlp_ratio`), so the token can hold nonlinear functions of several features at
    /// once (a gripper-to-object distance reads two features), which a linear token per
    /// feature leaves to the head's attention.
    Mlp,
}

impl StateEncoder {
    /// Whether this is the default (for `skip_serializing_if`).
    pub fn is_per_feature(&self) -> bool {
        *self == StateEncoder::PerFeature
    }
}

impl ModelConfig {
    /// Whether `state_norm` holds the statistics of exactly `state_features`, in order.
    pub fn state_norm_matches(&self) -> bool {
        self.state_norm.len() == self.state_features.len()
            && self
                .state_norm
                .iter()
                .zip(&self.state_features)
                .all(|(n, f)| &n.feature == f && n.symlog == self.state_symlog)
    }

    /// [`ModelConfig::state_norm_matches`], as an error naming both lists when it does not
    /// (statistics are resolved from the training data by `data::resolve_cameras`).
    pub fn check_state_norm(&self) -> Result<(), ValueError> {
        if self.state_norm_matches() {
            return Ok(());
        }
        let have: Vec<String> = self
            .state_norm
            .iter()
            .map(|n| {
                let how = if n.symlog { " (of symlog)" } else { "" };
                format!("{}{how}", n.feature)
            })
            .collect();
        Err(ValueError::config(
            "model.state_norm",
            format!(
                "statistics for {have:?} but the state features are {:?}{} (resolve them from \
                 the training data with data::resolve_cameras)",
                self.state_features,
                if self.state_symlog {
                    " (of symlog)"
                } else {
                    ""
                }
            ),
        ))
    }
}

/// Z-score statistics of one low-dimensional feature: `(x - mean) / std` per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateNorm {
    /// Feature name (`observation.state`, ...).
    pub feature: String,
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation (at least `1e-3`; a constant dimension gets 1).
    pub std: Vec<f32>,
    /// The statistics are of `symlog(x)`, and `x` passes through it before the z-score
    /// (`model.state_symlog`). Omitted when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub symlog: bool,
}

impl StateNorm {
    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Appends the z-scored `x` (of `symlog(x)` with [`StateNorm::symlog`]) to `out`; a
    /// non-finite entry becomes 0 (the mean).
    pub fn push_normalized(&self, x: &[f32], out: &mut Vec<f32>) {
        for ((&v, m), s) in x.iter().zip(&self.mean).zip(&self.std) {
            let v = if self.symlog {
                valuerl_core::stats::symlog(v)
            } else {
                v
            };
            let z = (v - m) / s;
            out.push(if z.is_finite() { z } else { 0.0 });
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            cameras: Vec::new(),
            history_camera: String::new(),
            history: HistoryMode::Stack(5),
            vit: VitConfig::default(),
            backbone: Backbone::Scratch,
            text: TextConfig::default(),
            perceiver: PerceiverConfig::default(),
            head_depth: 2,
            head_heads: 4,
            bins: 256,
            state_features: Vec::new(),
            state_norm: Vec::new(),
            state_encoder: StateEncoder::PerFeature,
            state_symlog: false,
        }
    }
}

/// Targets (appendix A).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// Failure penalty `C_fail` in frames (the paper gives none; the release uses 2500).
    pub c_fail: f64,
    /// `T_max` in frames (appendix A: 5000).
    pub t_max: f64,
    /// HL-Gauss sigma (appendix A: one bin width, `1 / (K - 1)`).
    pub sigma: Sigma,
    /// A per-frame column marking success (true on the frames where the task succeeded),
    /// for datasets whose success valuerl cannot find itself; none (the default) takes the
    /// dataset's own signal ([`valuerl_data::SuccessSource`]). Targets need success: a
    /// dataset without any signal is refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_column: Option<String>,
}

impl Default for TargetConfig {
    fn default() -> Self {
        TargetConfig {
            c_fail: 2500.0,
            t_max: 5000.0,
            sigma: Sigma::Value(1.0 / 255.0),
            success_column: None,
        }
    }
}

/// Training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Seed of every random draw (initial weights, split, batches).
    pub seed: u64,
    /// Gradient steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate (appendix A: 1e-4).
    pub lr: f64,
    /// Final learning rate of the cosine decay (appendix A: 5e-6).
    pub final_lr: f64,
    /// Linear warm-up steps (the release: 500).
    pub warmup_steps: u64,
    /// AdamW beta1 (the release: 0.9).
    pub beta1: f64,
    /// AdamW beta2 (the release: 0.95).
    pub beta2: f64,
    /// AdamW decoupled weight decay (the release: 0.1).
    pub weight_decay: f64,
    /// Gradient-norm clipping (the release: 3.0).
    pub grad_clip: f32,
    /// Fraction of episodes held out for validation (split by episode).
    pub val_fraction: f64,
    /// Validate every this many steps (and at the end).
    pub val_every: u64,
    /// Validation: frames per episode scored for VOC (evenly spaced).
    pub val_frames_per_episode: usize,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Log the training loss every this many steps.
    pub log_every: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            steps: 2000,
            batch_size: 16,
            lr: 1e-4,
            final_lr: 5e-6,
            warmup_steps: 100,
            beta1: 0.9,
            beta2: 0.95,
            weight_decay: 0.1,
            grad_clip: 3.0,
            val_fraction: 0.1,
            val_every: 250,
            val_frames_per_episode: 16,
            checkpoint_every: 250,
            log_every: 10,
        }
    }
}

impl TrainConfig {
    /// The AdamW settings of this config (peak learning rate; the schedule sets it per step).
    pub fn adamw(&self) -> valuerl_nn::AdamWConfig {
        valuerl_nn::AdamWConfig {
            lr: self.lr,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: 1e-8,
            weight_decay: self.weight_decay,
        }
    }
}

/// Annotation of datasets with the trained estimator. `every` and the smoothing window are
/// frames at the release's 30 Hz ([`valuerl_core::time::REFERENCE_FPS`]); annotation
/// converts them to the dataset's rate ([`AnnotateConfig::at_fps`]: at 10 Hz every 3rd frame
/// and a window of 7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnnotateConfig {
    /// Take every n-th frame (plus the last) of the prediction and fill in by cubic spline
    /// (the release: 10 at 30 Hz, i.e. every 0.33 s).
    pub every: usize,
    /// Smoothing of the filled-in curve (the release: Savitzky-Golay, window 21 at 30 Hz,
    /// i.e. 0.7 s, order 3).
    pub smoothing: Smoothing,
    /// Frames per forward pass.
    pub batch_size: usize,
}

impl Default for AnnotateConfig {
    fn default() -> Self {
        AnnotateConfig {
            every: 10,
            smoothing: Smoothing::SavGol {
                window: 21,
                order: 3,
            },
            batch_size: 32,
        }
    }
}

impl AnnotateConfig {
    /// This config with `every` and the Savitzky-Golay window converted from 30 Hz frames to
    /// frames at `fps` (`every` rounded, at least 1; the window rounded up to odd, at least
    /// order + 2; see `valuerl_core::time`).
    pub fn at_fps(&self, fps: valuerl_core::time::Fps) -> AnnotateConfig {
        use valuerl_core::time::{frames_at, odd_window_at};
        let smoothing = match self.smoothing {
            Smoothing::SavGol { window, order } => Smoothing::SavGol {
                window: odd_window_at(window, fps, order),
                order,
            },
            other => other,
        };
        AnnotateConfig {
            every: frames_at(self.every, fps).max(1),
            smoothing,
            batch_size: self.batch_size,
        }
    }
}

/// The whole value stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ValueConfig {
    /// Architecture.
    pub model: ModelConfig,
    /// Targets.
    pub target: TargetConfig,
    /// Training.
    pub train: TrainConfig,
    /// Annotation.
    pub annotate: AnnotateConfig,
}

/// Names of the built-in presets.
pub const PRESETS: [&str; 7] = [
    "no-history",
    "short-history",
    "long-history",
    "reference-code",
    "tiny",
    "sim",
    "sim-image-only",
];

/// The low-dimensional features the `sim` preset reads besides the images.
pub const SIM_STATE_FEATURES: [&str; 2] = ["observation.state", "observation.environment_state"];

impl ValueConfig {
    /// A named preset: `no-history`, `short-history` (5 frames, the default), `long-history`
    /// (30 frames), `reference-code` (the release: one frame 5 back, bare single-head
    /// Perceiver, sigma 3 frames, peak lr 2e-4 with 500 warm-up steps and a 2e-6 floor), or
    /// `tiny` (a very small model for tests and smoke runs), `sim` (the default study's
    /// estimator for the simulated tasks: `tiny`'s network reading the low-dimensional
    /// observation as two extra context tokens, the last 2 frames as history, targets for
    /// episodes of a few hundred frames: `T_max` 1000, `C_fail` 500) or `sim-image-only` (`sim`
    /// without the low-dimensional tokens: image-only, as the paper's estimator).
    pub fn preset(name: &str) -> Result<Self, ValueError> {
        let mut c = ValueConfig::default();
        match name {
            "sim" | "sim-image-only" => {
                c = ValueConfig::preset("tiny")?;
                c.model.history = HistoryMode::Stack(2);
                c.target.t_max = 1000.0;
                c.target.c_fail = 500.0;
                c.train.steps = 3000;
                c.train.batch_size = 16;
                c.train.warmup_steps = 100;
                c.train.val_every = 500;
                c.train.checkpoint_every = 500;
                if name == "sim" {
                    c.model.state_features =
                        SIM_STATE_FEATURES.iter().map(|s| s.to_string()).collect();
                }
            }
            "no-history" => c.model.history = HistoryMode::None,
            "short-history" => c.model.history = HistoryMode::Stack(5),
            "long-history" => c.model.history = HistoryMode::Stack(30),
            "reference-code" => {
                c.model.history = HistoryMode::Offset(5);
                c.model.perceiver.variant = PerceiverVariant::Bare;
                c.target.sigma = Sigma::Frames(3.0);
                c.train.lr = 2e-4;
                c.train.final_lr = 2e-6;
                c.train.warmup_steps = 500;
            }
            "tiny" => {
                let d = 32;
                c.model.vit = VitConfig {
                    patch: 16,
                    dim: d,
                    depth: 1,
                    heads: 2,
                    ..VitConfig::default()
                };
                c.model.text = TextConfig {
                    dim: d,
                    depth: 1,
                    heads: 2,
                    max_len: 48,
                    ..TextConfig::default()
                };
                c.model.perceiver = PerceiverConfig {
                    dim: d,
                    heads: 2,
                    num_queries: 4,
                    ..PerceiverConfig::default()
                };
                c.model.head_depth = 1;
                c.model.head_heads = 2;
                c.model.history = HistoryMode::Offset(5);
                c.train.batch_size = 8;
                c.train.steps = 200;
                c.train.warmup_steps = 10;
                c.train.lr = 1e-3;
                c.train.final_lr = 1e-4;
                c.train.val_every = 100;
                c.train.checkpoint_every = 100;
            }
            other => {
                return Err(ValueError::config(
                    "preset",
                    format!("unknown preset {other:?} (expected one of {PRESETS:?})"),
                ))
            }
        }
        Ok(c)
    }

    /// Check every field's domain, naming the field and value rejected.
    pub fn validate(&self) -> Result<(), ValueError> {
        let m = &self.model;
        if m.bins < 2 {
            return Err(ValueError::config(
                "model.bins",
                format!("{} (need at least 2)", m.bins),
            ));
        }
        m.vit
            .validate()
            .map_err(|e| ValueError::config("model.vit", e.to_string()))?;
        m.backbone.validate()?;
        if m.text.dim != m.vit.dim || m.perceiver.dim != m.vit.dim {
            return Err(ValueError::config(
                "model.text.dim",
                format!(
                    "text ({}) and perceiver ({}) widths must equal the image encoder's ({})",
                    m.text.dim, m.perceiver.dim, m.vit.dim
                ),
            ));
        }
        if m.head_heads == 0 || !m.vit.dim.is_multiple_of(m.head_heads) {
            return Err(ValueError::config(
                "model.head_heads",
                format!("{} must divide the width {}", m.head_heads, m.vit.dim),
            ));
        }
        let t = &self.target;
        if !(t.t_max > 0.0 && t.t_max.is_finite()) {
            return Err(ValueError::config(
                "target.t_max",
                format!("{} (must be > 0)", t.t_max),
            ));
        }
        if !(t.c_fail >= 0.0 && t.c_fail.is_finite()) {
            return Err(ValueError::config(
                "target.c_fail",
                format!("{} (must be >= 0)", t.c_fail),
            ));
        }
        let s = t.sigma.in_value_units(m.bins, t.t_max);
        // Far below a bin width, every bin but one gets an erf difference of exactly 0 and
        // a target on a bin edge gets none at all: 0 / 0, NaN targets.
        let min_sigma = 0.01 / (m.bins as f64 - 1.0);
        if !(s >= min_sigma && s.is_finite()) {
            return Err(ValueError::config(
                "target.sigma",
                format!(
                    "{s} in value units (must be finite and at least {min_sigma:.3e}, a hundredth of a bin)"
                ),
            ));
        }
        let tr = &self.train;
        tr.adamw()
            .validate()
            .map_err(|e| ValueError::config("train", e.to_string()))?;
        valuerl_nn::optim::validate_grad_clip(tr.grad_clip)
            .map_err(|e| ValueError::config("train.grad_clip", e.to_string()))?;
        if tr.batch_size == 0 {
            return Err(ValueError::config("train.batch_size", "0 (must be >= 1)"));
        }
        if !(0.0..1.0).contains(&tr.val_fraction) {
            return Err(ValueError::config(
                "train.val_fraction",
                format!("{} (must be in [0, 1))", tr.val_fraction),
            ));
        }
        if tr.lr.is_nan() || tr.lr <= 0.0 || tr.final_lr.is_nan() || tr.final_lr < 0.0 {
            return Err(ValueError::config(
                "train.lr",
                format!("lr {} / final_lr {} (must be positive)", tr.lr, tr.final_lr),
            ));
        }
        if self.annotate.every == 0 {
            return Err(ValueError::config("annotate.every", "0 (must be >= 1)"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backbone::Pretrained;

    #[test]
    fn backbone_config_round_trips_and_parses() {
        let mut c = ValueConfig::preset("tiny").unwrap();
        c.model.backbone = "siglip:/m/model.safetensors".parse().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        assert!(
            s.contains(r#""backbone":{"kind":"siglip","checkpoint":"/m/model.safetensors""#),
            "{s}"
        );
        assert_eq!(serde_json::from_str::<ValueConfig>(&s).unwrap(), c);
        let b: Backbone = serde_json::from_str(
            r#"{"kind": "paligemma", "checkpoint": "p.safetensors", "heads": 16, "cache": false}"#,
        )
        .unwrap();
        let Backbone::Paligemma(p) = &b else {
            panic!("{b:?}")
        };
        assert_eq!(p.heads, Some(16));
        assert!(!p.cache && p.encode_batch == 32);
        assert_eq!(b.prefix().as_deref(), Some("vision_tower.vision_model."));
        assert!(serde_json::from_str::<Backbone>(
            r#"{"kind": "siglip", "checkpoint": "p", "hedas": 16}"#
        )
        .is_err());
        assert!(
            serde_json::from_str::<Backbone>(r#"{"kind": "clip", "checkpoint": "p"}"#).is_err()
        );
        assert_eq!(
            serde_json::from_str::<Backbone>(r#"{"kind": "scratch"}"#).unwrap(),
            Backbone::Scratch
        );
        assert_eq!("scratch".parse::<Backbone>().unwrap(), Backbone::Scratch);
        assert!("siglip:".parse::<Backbone>().is_err());
        assert!("clip:/x".parse::<Backbone>().is_err());
        let mut p = Pretrained::new("x");
        p.prefix = Some("tower".into());
        assert_eq!(
            Backbone::Siglip(p.clone()).prefix().as_deref(),
            Some("tower.")
        );
        p.heads = Some(0);
        c.model.backbone = Backbone::Siglip(p);
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("model.backbone.heads"));
    }

    #[test]
    fn history_modes_parse_and_offsets() {
        assert_eq!("none".parse::<HistoryMode>().unwrap(), HistoryMode::None);
        assert_eq!(
            "offset:5".parse::<HistoryMode>().unwrap().offsets(),
            vec![5]
        );
        assert_eq!(
            "stack:3".parse::<HistoryMode>().unwrap().offsets(),
            vec![3, 2, 1]
        );
        assert!("stack:0".parse::<HistoryMode>().is_err());
        assert!("window:3".parse::<HistoryMode>().is_err());
    }

    #[test]
    fn presets_validate_and_round_trip() {
        for p in PRESETS {
            let c = ValueConfig::preset(p).unwrap();
            c.validate().unwrap();
            let s = serde_json::to_string(&c).unwrap();
            let back: ValueConfig = serde_json::from_str(&s).unwrap();
            assert_eq!(c, back);
        }
        assert!(ValueConfig::preset("huge").is_err());
        // The default backbone is not serialised (configs and fingerprints unchanged).
        let v = serde_json::to_value(ValueConfig::default()).unwrap();
        assert!(v["model"].get("backbone").is_none());
        let mut c = ValueConfig::default();
        c.train.batch_size = 0;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("train.batch_size"));
    }

    /// Optimiser settings and a sigma too small to give finite HL-Gauss targets are refused,
    /// naming the field.
    #[test]
    fn optimiser_settings_and_sigma_are_checked() {
        let check = |f: &dyn Fn(&mut ValueConfig), field: &str| {
            let mut c = ValueConfig::default();
            f(&mut c);
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        };
        check(&|c| c.train.beta2 = 1.0, "beta2");
        check(&|c| c.train.beta1 = 1.5, "beta1");
        check(&|c| c.train.grad_clip = -1.0, "grad_clip");
        check(&|c| c.train.weight_decay = -1.0, "weight_decay");
        check(&|c| c.target.sigma = Sigma::Value(1e-12), "target.sigma");
    }
}
