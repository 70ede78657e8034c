//! Policy configuration: serde structs whose defaults are the paper's values (§3.2,
//! appendix B), with the released code's settings as the `reference-code` preset.

use crate::error::PolicyError;
use serde::{Deserialize, Serialize};
use valuerl_nn::{Activation, TextConfig, VitConfig};

/// The policy variants of the paper's offline study (§4.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Quality-agnostic behaviour cloning: the same network, no quality prompt, every sample equal.
    Bc,
    /// Value-guided, soft labels (D = 60, top 50% High).
    VgSoft,
    /// Value-guided, strict labels (D = 20, top 30% High).
    VgStrict,
    /// Value-guided, strict labels from the no-history value estimator.
    VgNh,
    /// Value-guided, strict labels from the long-history value estimator (not in the paper's
    /// offline table; it completes Table 1's downstream column for the long-history row).
    VgLh,
}

impl Variant {
    /// Every variant, in the paper's table order.
    pub const ALL: [Variant; 5] = [
        Variant::Bc,
        Variant::VgSoft,
        Variant::VgStrict,
        Variant::VgNh,
        Variant::VgLh,
    ];
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Bc => "bc",
            Variant::VgSoft => "vg-soft",
            Variant::VgStrict => "vg-strict",
            Variant::VgNh => "vg-nh",
            Variant::VgLh => "vg-lh",
        }
    }
    /// The name the paper's tables use (`VG-Strict`).
    pub fn paper_name(self) -> &'static str {
        match self {
            Variant::Bc => "BC",
            Variant::VgSoft => "VG-Soft",
            Variant::VgStrict => "VG-Strict",
            Variant::VgNh => "VG-NH",
            Variant::VgLh => "VG-LH",
        }
    }
    /// Whether the variant conditions on the quality prompt.
    pub fn quality_conditioned(self) -> bool {
        self != Variant::Bc
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Variant {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| {
                PolicyError::config(
                    "variant",
                    format!(
                        "unknown variant {s:?} (expected bc, vg-soft, vg-strict, vg-nh or vg-lh)"
                    ),
                )
            })
    }
}

/// How the network output becomes the clean action chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Parameterization {
    /// The network predicts `x0` directly from the unscaled noisy chunk (the released code).
    RawX0,
    /// Consistency Policy's boundary-condition preconditioning (Prasad et al. 2024):
    /// `x0 = c_skip(s) x + c_out(s) F(c_in(s) x, s)`, exact identity at `s = sigma_min`.
    Preconditioned,
}

/// The network (§3.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyModelConfig {
    /// Action-chunk horizon H (steps; 16 at 10 Hz).
    pub horizon: usize,
    /// Actions of each chunk executed before the policy is asked again (receding horizon).
    pub n_action_steps: usize,
    /// Encode the camera views (a SigLIP-style ViT shared across views).
    pub use_images: bool,
    /// Cameras to use, in model order; empty = every camera of the dataset.
    pub cameras: Vec<String>,
    /// The image encoder.
    pub vit: VitConfig,
    /// Use `observation.environment_state` (object poses) as a context token.
    pub use_environment_state: bool,
    /// The text encoder of the instruction and quality prompt.
    pub text: TextConfig,
    /// Hand the context one mean-pooled prompt token instead of every prompt token (much
    /// cheaper on a CPU; the quality word still changes the token).
    pub pool_text: bool,
    /// Width of the context and the action head.
    pub width: usize,
    /// Attention heads.
    pub heads: usize,
    /// Self-attention blocks over the context tokens.
    pub context_layers: usize,
    /// Cross-attention blocks of the action head.
    pub head_layers: usize,
    /// MLP hidden width as a multiple of `width`.
    pub mlp_ratio: f64,
    /// Sinusoidal features of the noise level.
    pub sigma_features: usize,
    /// Pass the object state and the actions through `symlog(x) = sign(x) ln(1 + |x|)`
    /// before z-scoring them (DreamerV3's treatment of inputs and targets of widely varying
    /// scale, Hafner et al. 2023). A z-score over the whole workspace leaves a 0.3 mm chip
    /// correction at about 0.05 of an action's standard deviation and a 1 mm alignment error
    /// at a few hundredths of an object coordinate's, below what a small network resolves;
    /// symlog keeps millimetres near the goal about as far apart as centimetres far from it.
    /// Off (plain z-score) in the paper's preset and in checkpoints written before the field.
    pub symlog: bool,
    /// Add the masked mean of the context tokens to every action token of the head (as the
    /// noise-level embedding is added), a direct path from the prompt and the state to the
    /// actions besides cross-attention. With the small low-dimensional networks, the quality
    /// prompt reached the actions too weakly through attention alone: on 200 chip
    /// demonstrations (100 expert, 100 average / novice, ideal labels, `tiny`, 6000 steps)
    /// VG-Strict succeeded 0/30 without it, 2/30 with it (4/30 adding the prompt token
    /// alone), BC 0/30 either way. Off in the paper's preset and in checkpoints written before
    /// the field.
    pub context_to_actions: bool,
    /// Action modes K: the head outputs K candidate chunks and a distribution over them
    /// (multiple-choice learning, Guzman-Rivera et al. 2012; relaxed winner-take-all, Rupprecht
    /// et al. 2017): `L_act` is taken on the candidate nearest the demonstrated chunk (plus
    /// `mode_relax` of the mean over all), a classifier on the pooled context learns which
    /// candidate wins, and inference samples a candidate from it. 1 (the paper's single
    /// chunk) regresses the demonstrations' mean chunk, which on mixed operators is a move no
    /// operator makes (docs/policy.md).
    pub modes: usize,
    /// Weight of the mean over every candidate in the relaxed winner-take-all `L_act`
    /// (keeps losing candidates trained), with `modes > 1`.
    pub mode_relax: f64,
    /// Weight of the mode classifier's cross-entropy, with `modes > 1`.
    pub mode_loss_weight: f64,
    /// With `modes > 1` and a value-guided variant, let the quality prompt choose among the
    /// candidates instead of shaping them: the candidate chunks read a context built from the
    /// bare instruction (the same for every label, so each candidate learns one operator's
    /// move from every demonstration, as BC's do), and only the mode classifier reads the
    /// context with the quality prompt (one extra token, masked from the action head).
    /// Without it a value-guided policy's High candidates learn from the High frames alone,
    /// about a third of the data (docs/policy.md). No effect on BC, whose prompt has no
    /// quality, or with one mode. Off in checkpoints written before the field.
    pub quality_picks_mode: bool,
    /// Networks M of the policy (a deep ensemble, Lakshminarayanan et al. 2017): M copies of
    /// the network, trained one after another on the same split from their own initial
    /// weights, batches and noise (member 0 from `train.seed`, member m from
    /// [`crate::train::member_seed`]), and at inference every chunk is drawn from one member
    /// chosen uniformly at random: a mixture of the members' action distributions, never an
    /// average of their actions. Training costs M times one network's; a chunk costs one
    /// network call, as with one member. One network's closed-loop success moves by several
    /// points with its seed (a trap one network falls into at the fixture or the slot is
    /// where another acts differently), and the mixture escapes what one member repeats:
    /// BC on the default study's data, nine seeds of one network 52-93.5%, three mixtures
    /// of three of them 95.5-98% (docs/policy.md). 1 is the paper's single network.
    pub members: usize,
}

impl Default for PolicyModelConfig {
    fn default() -> Self {
        Self {
            horizon: 16,
            n_action_steps: 8,
            use_images: true,
            cameras: Vec::new(),
            vit: VitConfig::default(),
            use_environment_state: false,
            text: TextConfig {
                max_len: 96,
                dim: 128,
                depth: 1,
                heads: 4,
                mlp_ratio: 2.0,
                activation: Activation::GeluTanh,
            },
            pool_text: false,
            width: 128,
            heads: 4,
            context_layers: 1,
            head_layers: 3,
            mlp_ratio: 2.0,
            sigma_features: 32,
            symlog: false,
            context_to_actions: false,
            modes: 1,
            mode_relax: 0.05,
            mode_loss_weight: 0.1,
            quality_picks_mode: false,
            members: 1,
        }
    }
}

/// Consistency training (§3.2, appendix B; the release's recipe in the notes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencyConfig {
    /// Smallest noise level: the boundary of the preconditioning (`f(x, sigma_min) = x`) and
    /// the end of the DDIM / multistep grids.
    pub sigma_min: f64,
    /// Smallest noise level of the training grid. Appendix B samples sigma from [2, 80]; the
    /// released code trains on the full grid down to `sigma_min` (0.002).
    pub train_sigma_min: f64,
    /// Largest noise level; inference starts from `N(0, sigma_max^2 I)`.
    pub sigma_max: f64,
    /// Karras grid exponent rho.
    pub rho: f64,
    /// Discretisation points at step 0 of the curriculum.
    pub n_start: usize,
    /// Discretisation points at the end of the curriculum.
    pub n_end: usize,
    /// Steps over which N grows linearly from `n_start` to `n_end`.
    pub curriculum_steps: u64,
    /// EMA decay of the target network.
    pub ema_decay: f64,
    /// Weight of the self-consistency loss, lambda_cons.
    pub lambda_cons: f64,
    /// Output parameterisation.
    pub parameterization: Parameterization,
    /// sigma_data of the preconditioning (actions are z-scored, Consistency Policy uses 0.5).
    pub sigma_data: f64,
    /// Probability of replacing the quality prompt by "Medium" during training.
    pub quality_dropout: f64,
}

impl Default for ConsistencyConfig {
    fn default() -> Self {
        Self {
            sigma_min: 0.002,
            train_sigma_min: 2.0,
            sigma_max: 80.0,
            rho: 7.0,
            n_start: 2,
            n_end: 80,
            curriculum_steps: 10_000,
            ema_decay: 0.95,
            lambda_cons: 0.1,
            parameterization: Parameterization::Preconditioned,
            sigma_data: 0.5,
            quality_dropout: 0.1,
        }
    }
}

/// The most networks a policy holds (`model.members`).
pub const MAX_MEMBERS: usize = 16;

/// Optimisation and bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyTrainConfig {
    /// Gradient steps (the paper: 50 000 on 32 GPUs).
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate (appendix B: 2e-4).
    pub lr: f64,
    /// Final learning rate of the cosine (appendix B: 5e-6).
    pub final_lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: u64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// AdamW beta2.
    pub beta2: f64,
    /// Gradient-norm clip.
    pub grad_clip: f32,
    /// Decay of a Polyak (exponential moving) average of the weights, kept beside the student
    /// and deployed in its place (`model.safetensors`; the student is `online.safetensors`):
    /// 0.999 averages about the last thousand steps, as diffusion and consistency policies
    /// are usually deployed. 0 deploys the student's last weights (the paper and the release
    /// name no such average). The first steps use `min(decay, (1 + s) / (10 + s))`.
    pub average_decay: f64,
    /// Seed of initial weights, batches, noise and dropout.
    pub seed: u64,
    /// Seed of the validation split (which episodes are held out); `None` takes `seed`.
    /// Fixing it compares seeds on the same training episodes; an ensemble's members share
    /// the run's split (`model.members`).
    pub split_seed: Option<u64>,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Log every this many steps.
    pub log_every: u64,
    /// Validate every this many steps.
    pub val_every: u64,
    /// Checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Keep a copy of the weights every this many steps in `snapshots/step-NNNNNN/` (each a
    /// policy directory that `valuerl eval --policy` loads), for learning curves
    /// (`valuerl policy curve`); 0 keeps none. Bookkeeping only: training is the same.
    pub snapshot_every: u64,
}

impl PolicyTrainConfig {
    /// The seed of the validation split: `split_seed`, else `seed`.
    pub fn split_seed(&self) -> u64 {
        self.split_seed.unwrap_or(self.seed)
    }
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        Self {
            steps: 50_000,
            batch_size: 64,
            lr: 2e-4,
            final_lr: 5e-6,
            warmup_steps: 500,
            weight_decay: 1e-4,
            beta2: 0.95,
            grad_clip: 1.0,
            average_decay: 0.0,
            seed: 0,
            split_seed: None,
            val_fraction: 0.1,
            log_every: 50,
            val_every: 1000,
            checkpoint_every: 500,
            snapshot_every: 0,
        }
    }
}

/// Everything that defines a policy run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Which variant (BC or value-guided).
    pub variant: Variant,
    /// Per-frame label column (0 Low, 1 Medium, 2 High) read for value-guided variants.
    pub quality_column: String,
    /// The network.
    pub model: PolicyModelConfig,
    /// The consistency objective.
    pub consistency: ConsistencyConfig,
    /// Optimisation.
    pub train: PolicyTrainConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            variant: Variant::VgStrict,
            quality_column: "quality".into(),
            model: PolicyModelConfig::default(),
            consistency: ConsistencyConfig::default(),
            train: PolicyTrainConfig::default(),
        }
    }
}

impl PolicyConfig {
    /// Named presets: `paper` (the defaults), `reference-code` (raw x0, 30% quality dropout,
    /// as released), `low-dim` (object state instead of images, a size that trains on a
    /// laptop CPU in minutes), `tiny` (for tests).
    pub fn preset(name: &str) -> Result<Self, PolicyError> {
        let mut c = PolicyConfig::default();
        match name {
            "paper" => {}
            "reference-code" => {
                c.consistency.parameterization = Parameterization::RawX0;
                c.consistency.quality_dropout = 0.3;
                c.consistency.train_sigma_min = c.consistency.sigma_min;
            }
            "low-dim" => {
                c.model.use_images = false;
                c.model.use_environment_state = true;
                c.model.pool_text = true;
                c.model.context_to_actions = true;
                c.model.text.depth = 1;
                c.model.text.dim = 64;
                c.model.text.heads = 2;
                c.train.steps = 3000;
                c.train.batch_size = 64;
                c.train.lr = 1e-3;
                c.train.final_lr = 1e-5;
                c.train.warmup_steps = 100;
                c.train.val_every = 500;
                c.consistency.curriculum_steps = 1500;
            }
            "tiny" => {
                c.model.use_images = false;
                c.model.use_environment_state = true;
                c.model.pool_text = true;
                c.model.width = 64;
                c.model.heads = 2;
                c.model.head_layers = 2;
                c.model.text.dim = 32;
                c.model.text.heads = 2;
                c.model.text.depth = 1;
                // Short chunks: with this small a network, 16-step chunks fit the expert's
                // actions poorly (validation MSE 0.13 vs 0.05 with H = 4 on 300 expert chip
                // episodes) and the policy never mounts the PCB; H = 4 re-planned every 2
                // steps is the first setting that completes chip insertion at all.
                c.model.horizon = 4;
                c.model.n_action_steps = 2;
                c.model.symlog = true;
                c.model.context_to_actions = true;
                // Four action modes: one chunk regresses the mixed operators' mean, which
                // freezes over the fixture (BC, 400 episodes of the study's mix, 20000 steps,
                // seeds 0 / 1 / 2 on 100 layouts: 31 / 0 / 13% with one mode, 81 / 67 / 77%
                // with four; docs/policy.md).
                c.model.modes = 4;
                // The quality prompt picks among the four candidates, which learn from every
                // demonstration: VG-Strict on the default study's labels, 30000 steps, seven
                // seeds on 200 layouts, 45.1% on average without it, 63.8% with it
                // (docs/policy.md; BC is unchanged, its prompt has no quality).
                c.model.quality_picks_mode = true;
                // Three networks, one drawn per chunk: BC on the default study's data, 20000
                // steps, 200 of its layouts: nine seeds of one network succeed 52-93.5%
                // (spread 41.5), three ensembles of three of them 95.5 / 97.5 / 98%
                // (docs/policy.md). Training costs three networks'.
                c.model.members = 3;
                c.train.steps = 600;
                c.train.batch_size = 32;
                // Peak 1e-3: with four modes, BC on the same data, seeds 0 / 1 / 2 on 200
                // layouts succeed 85 / 63.5 / 64% at 2e-3 and 79.5 / 82.5 / 72.5% at 1e-3
                // (docs/policy.md).
                c.train.lr = 1e-3;
                c.train.final_lr = 1e-5;
                c.train.warmup_steps = 50;
                c.train.val_every = 200;
                c.train.checkpoint_every = 100;
                c.consistency.curriculum_steps = 300;
            }
            other => {
                return Err(PolicyError::config(
                    "preset",
                    format!(
                        "unknown preset {other:?} (expected paper, reference-code, low-dim or tiny)"
                    ),
                ))
            }
        }
        Ok(c)
    }

    /// Whether the quality prompt only picks the action mode: `model.quality_picks_mode` with
    /// several modes on a quality-conditioned variant (BC's prompt has no quality and one
    /// mode has no choice to make, so either computes what it computes without the option).
    pub fn quality_picks_mode(&self) -> bool {
        self.model.quality_picks_mode && self.model.modes > 1 && self.variant.quality_conditioned()
    }

    /// Checks every field that could make training meaningless or panic.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let m = &self.model;
        let k = &self.consistency;
        let t = &self.train;
        let check = |ok: bool, field: &str, msg: &str| {
            if ok {
                Ok(())
            } else {
                Err(PolicyError::config(field, msg))
            }
        };
        check(m.horizon >= 1, "model.horizon", "must be at least 1")?;
        check(
            (1..=m.horizon).contains(&m.n_action_steps),
            "model.n_action_steps",
            "must be in 1..=horizon",
        )?;
        check(
            m.width > 0 && m.heads > 0 && m.width.is_multiple_of(m.heads),
            "model.heads",
            "must divide model.width",
        )?;
        check(
            (1..=64).contains(&m.modes),
            "model.modes",
            "must be in 1..=64",
        )?;
        check(
            (1..=MAX_MEMBERS).contains(&m.members),
            "model.members",
            "must be in 1..=16",
        )?;
        check(
            (0.0..=1.0).contains(&m.mode_relax),
            "model.mode_relax",
            "must be in [0, 1]",
        )?;
        check(
            m.mode_loss_weight >= 0.0 && m.mode_loss_weight.is_finite(),
            "model.mode_loss_weight",
            "must be finite and non-negative",
        )?;
        check(
            m.sigma_features >= 2 && m.sigma_features.is_multiple_of(2),
            "model.sigma_features",
            "must be even and at least 2",
        )?;
        check(
            k.sigma_min > 0.0 && k.sigma_max > k.sigma_min,
            "consistency.sigma_max",
            "need 0 < sigma_min < sigma_max",
        )?;
        check(
            k.train_sigma_min >= k.sigma_min && k.train_sigma_min < k.sigma_max,
            "consistency.train_sigma_min",
            "need sigma_min <= train_sigma_min < sigma_max",
        )?;
        check(k.rho > 0.0, "consistency.rho", "must be positive")?;
        check(
            (0.0..1.0).contains(&t.average_decay),
            "train.average_decay",
            "must be in [0, 1)",
        )?;
        check(
            k.n_start >= 2 && k.n_end >= k.n_start,
            "consistency.n_end",
            "need 2 <= n_start <= n_end",
        )?;
        check(
            (0.0..=1.0).contains(&k.ema_decay),
            "consistency.ema_decay",
            "must be in [0, 1]",
        )?;
        check(
            k.lambda_cons >= 0.0 && k.lambda_cons.is_finite(),
            "consistency.lambda_cons",
            "must be a finite non-negative number",
        )?;
        check(
            (0.0..=1.0).contains(&k.quality_dropout),
            "consistency.quality_dropout",
            "must be in [0, 1]",
        )?;
        check(
            k.sigma_data > 0.0,
            "consistency.sigma_data",
            "must be positive",
        )?;
        check(t.batch_size >= 1, "train.batch_size", "must be at least 1")?;
        check(
            t.lr > 0.0 && t.lr.is_finite(),
            "train.lr",
            "must be a positive number",
        )?;
        check(
            (0.0..1.0).contains(&t.val_fraction),
            "train.val_fraction",
            "must be in [0, 1)",
        )?;
        check(
            t.final_lr >= 0.0 && t.final_lr.is_finite(),
            "train.final_lr",
            "must be a finite number of at least 0",
        )?;
        self.adamw()
            .validate()
            .map_err(|e| PolicyError::config("train", e.to_string()))?;
        valuerl_nn::optim::validate_grad_clip(t.grad_clip)
            .map_err(|e| PolicyError::config("train.grad_clip", e.to_string()))?;
        Ok(())
    }

    /// AdamW settings of the run.
    pub fn adamw(&self) -> valuerl_nn::AdamWConfig {
        valuerl_nn::AdamWConfig {
            lr: self.train.lr,
            beta1: 0.9,
            beta2: self.train.beta2,
            eps: 1e-8,
            weight_decay: self.train.weight_decay,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for p in ["paper", "reference-code", "low-dim", "tiny"] {
            let c = PolicyConfig::preset(p).unwrap();
            c.validate().unwrap();
            let back: PolicyConfig =
                serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
            assert_eq!(back, c);
        }
        assert!(PolicyConfig::preset("nope").is_err());
        assert_eq!("vg-nh".parse::<Variant>().unwrap(), Variant::VgNh);
        assert!("vg".parse::<Variant>().is_err());
        let mut c = PolicyConfig::default();
        c.model.n_action_steps = 17;
        assert!(c.validate().is_err());
    }

    /// Optimiser settings outside their domain are refused, naming the field (beta2 = 1 gave
    /// NaN weights, a negative clip turned descent into ascent).
    #[test]
    fn optimiser_settings_are_checked() {
        type Bad = fn(&mut PolicyTrainConfig);
        let cases: [(Bad, &str); 5] = [
            (|t| t.beta2 = 1.0, "beta2"),
            (|t| t.beta2 = -0.1, "beta2"),
            (|t| t.grad_clip = -1.0, "grad_clip"),
            (|t| t.weight_decay = f64::NAN, "weight_decay"),
            (|t| t.final_lr = -1e-5, "final_lr"),
        ];
        for (f, field) in cases {
            let mut c = PolicyConfig::preset("tiny").unwrap();
            f(&mut c.train);
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
    }
}
