//! Training the residual adapter on a frozen base policy (paper §3.3 "Training Recipe",
//! appendix C.3): each batch mixes online rollout frames and offline demonstration frames at
//! `online_ratio : 1` (paper 3:1); online frames labelled High are `D_on+`, the other online
//! frames `D_on-`, offline frames `D_off`. The frozen base computes the context and its
//! one-step chunk for every frame; only the adapter's parameters are in the optimiser.
//!
//! A run directory holds `adapter.json` (configuration and widths), `metrics.jsonl`,
//! `checkpoint/` (weights, optimiser, step) and, once finished, `model.safetensors`. Batches
//! of step `s` come from a generator seeded by `(seed, s)`, so a resumed run is identical to
//! an uninterrupted one. The loop itself is the shared [`valuerl_nn::trainer`]; this module
//! supplies the adapter's step loss and weights (`AdapterStage`).

use crate::adapter::{AdapterConfig, ResidualAdapter};
use crate::agent::TrainedAdapter;
use crate::error::OnlineError;
use crate::loss::{adapter_loss, AdapterLossConfig, LossParts, SampleKind};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;
use valuerl_nn::trainer::{Event as TrainEvent, Fields};
use valuerl_nn::{
    named_rng, AdamW, AdamWConfig, Device, LoopConfig, LrSchedule, ParamStore, Stage, StepLoss,
    Trainer,
};
use valuerl_policy::data::{batch, draw_samples, PolicyData, Sample};
use valuerl_policy::{Policy, Quality};

/// Optimisation of the adapter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdapterTrainConfig {
    /// Gradient steps per round (paper: at most 900).
    pub steps: u64,
    /// Samples per batch.
    pub batch_size: usize,
    /// Online : offline frames in a batch (paper 3:1, so 3.0).
    pub online_ratio: f64,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// Final learning rate of the cosine decay.
    pub final_lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: u64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub grad_clip: f32,
    /// Seed of batches and initial weights.
    pub seed: u64,
    /// Log every this many steps.
    pub log_every: u64,
    /// Checkpoint every this many steps.
    pub checkpoint_every: u64,
}

impl Default for AdapterTrainConfig {
    fn default() -> Self {
        AdapterTrainConfig {
            steps: 900,
            batch_size: 32,
            online_ratio: 3.0,
            lr: 3e-4,
            final_lr: 1e-5,
            warmup_steps: 50,
            weight_decay: 1e-4,
            grad_clip: 1.0,
            seed: 0,
            log_every: 50,
            checkpoint_every: 100,
        }
    }
}

impl AdapterTrainConfig {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), OnlineError> {
        if self.batch_size < 2 {
            return Err(OnlineError::config(
                "train.batch_size",
                "must be at least 2 (online and offline samples)",
            ));
        }
        if !(self.online_ratio.is_finite() && self.online_ratio > 0.0) {
            return Err(OnlineError::config(
                "train.online_ratio",
                "must be a positive number",
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(OnlineError::config("train.lr", "must be a positive number"));
        }
        if !(self.grad_clip.is_finite() && self.grad_clip > 0.0) {
            return Err(OnlineError::config(
                "train.grad_clip",
                "must be a positive number",
            ));
        }
        Ok(())
    }
}

/// Widths an adapter is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AdapterDims {
    /// Width of the base policy's context tokens.
    pub context: usize,
    /// Robot-state width.
    pub state: usize,
    /// Action width.
    pub action: usize,
    /// Chunk length `H`.
    pub horizon: usize,
}

/// `adapter.json`: what a trained adapter was built with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterMeta {
    /// Network configuration.
    pub adapter: AdapterConfig,
    /// Loss configuration.
    pub loss: AdapterLossConfig,
    /// Optimisation.
    pub train: AdapterTrainConfig,
    /// Widths.
    pub dims: AdapterDims,
}

/// The adapter widths for a base policy.
pub fn dims_for(base: &Policy) -> AdapterDims {
    let m = &base.meta();
    AdapterDims {
        context: m.config.model.width,
        state: m.dims.state,
        action: m.dims.action,
        horizon: m.config.model.horizon,
    }
}

fn build(
    cfg: &AdapterConfig,
    dims: AdapterDims,
    seed: u64,
) -> Result<(ResidualAdapter, ParamStore), OnlineError> {
    let mut store = ParamStore::new(seed, &Device::Cpu);
    let net = ResidualAdapter::new(
        store.pp("adapter"),
        cfg,
        dims.context,
        dims.state,
        dims.action,
        dims.horizon,
    )?;
    Ok((net, store))
}

fn read_meta(dir: &Path) -> Result<AdapterMeta, OnlineError> {
    let p = dir.join("adapter.json");
    let text = std::fs::read_to_string(&p).map_err(OnlineError::io(&p))?;
    serde_json::from_str(&text).map_err(|e| OnlineError::data(&p, e.to_string()))
}

/// Load a trained adapter from its run directory (the final weights, or the latest
/// checkpoint of an unfinished run).
pub fn load_adapter(dir: &Path) -> Result<TrainedAdapter, OnlineError> {
    let meta = read_meta(dir)?;
    let (net, mut store) = build(&meta.adapter, meta.dims, meta.train.seed)?;
    let fin = dir.join("model.safetensors");
    let path = if fin.exists() {
        fin
    } else {
        dir.join("checkpoint/model.safetensors")
    };
    valuerl_nn::load(&mut store, &path)?;
    Ok(TrainedAdapter {
        net,
        store: Arc::new(store),
    })
}

/// Whether to go on after a step (the shared loop's).
pub use valuerl_nn::Control;

/// What [`train_adapter`] did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterOutcome {
    /// Steps done.
    pub steps: u64,
    /// Whether every configured step is done.
    pub finished: bool,
    /// Loss terms of the last logged step.
    pub last: Option<crate::loss::LossParts>,
}

/// The data of one adapter training run.
#[derive(Debug, Clone)]
pub struct AdapterData {
    /// Offline demonstrations followed by the online rollouts (one [`PolicyData`], so one
    /// batch can mix them).
    pub data: PolicyData,
    /// Indices into `data.episodes` of the offline episodes (`D_off`).
    pub offline: Vec<usize>,
    /// Indices of the online episodes; their per-frame `quality` splits `D_on+` (High)
    /// from `D_on-`.
    pub online: Vec<usize>,
}

impl AdapterData {
    /// Join offline and online data (same widths) into one set.
    pub fn join(offline: PolicyData, online: PolicyData) -> Result<Self, OnlineError> {
        if (offline.action_dim, offline.state_dim, offline.env_dim)
            != (online.action_dim, online.state_dim, online.env_dim)
        {
            return Err(OnlineError::config(
                "datasets",
                format!(
                    "online rollouts have action/state/environment widths {}/{}/{} but the offline data {}/{}/{}",
                    online.action_dim, online.state_dim, online.env_dim,
                    offline.action_dim, offline.state_dim, offline.env_dim
                ),
            ));
        }
        let n_off = offline.episodes.len();
        let n_on = online.episodes.len();
        if online.episodes.iter().any(|e| e.quality.is_none()) {
            return Err(OnlineError::config(
                "online",
                "online rollouts need a per-frame quality label column",
            ));
        }
        let mut data = offline;
        data.roots.extend(online.roots);
        data.episodes.extend(online.episodes);
        Ok(AdapterData {
            data,
            offline: (0..n_off).collect(),
            online: (n_off..n_off + n_on).collect(),
        })
    }
}

/// Train the adapter for the frozen `base` on `data` into `out` (with `resume`, continue an
/// interrupted run; with `init`, start from a previous round's adapter instead of the
/// zero-initialised identity). `on_step` sees each finished step and its loss terms.
#[allow(clippy::too_many_arguments)]
pub fn train_adapter(
    base: &Policy,
    data: &AdapterData,
    adapter_cfg: &AdapterConfig,
    loss_cfg: &AdapterLossConfig,
    tr: &AdapterTrainConfig,
    out: &Path,
    resume: bool,
    init: Option<&TrainedAdapter>,
    on_step: &mut dyn FnMut(u64, &crate::loss::LossParts) -> Control,
) -> Result<AdapterOutcome, OnlineError> {
    adapter_cfg.validate()?;
    loss_cfg.validate()?;
    tr.validate()?;
    if data.online.is_empty() || data.offline.is_empty() {
        return Err(OnlineError::config(
            "datasets",
            "adapter training needs both online rollouts and offline demonstrations",
        ));
    }
    let trainer = Trainer::open(out, resume, &[])?;
    let dims = dims_for(base);
    let (net, store) = build(adapter_cfg, dims, tr.seed)?;
    if let Some(a) = init {
        for (name, var) in a.store.named() {
            store.set(&name, var.as_tensor())?;
        }
    }
    let mut opt = AdamW::new(
        &store,
        AdamWConfig {
            lr: tr.lr,
            weight_decay: tr.weight_decay,
            ..AdamWConfig::default()
        },
    )?;
    let meta = AdapterMeta {
        adapter: adapter_cfg.clone(),
        loss: loss_cfg.clone(),
        train: tr.clone(),
        dims,
    };
    let identity =
        serde_json::to_value(&meta).map_err(|e| OnlineError::data(out, e.to_string()))?;
    let config =
        serde_json::to_vec_pretty(&meta).map_err(|e| OnlineError::data(out, e.to_string()))?;
    let schedule = LoopConfig {
        steps: tr.steps,
        schedule: LrSchedule {
            peak_lr: tr.lr,
            warmup_steps: tr.warmup_steps,
            decay_steps: tr.steps,
            final_lr: tr.final_lr,
        },
        grad_clip: tr.grad_clip,
        batch_size: tr.batch_size,
        log_every: tr.log_every,
        val_every: None,
        checkpoint_every: tr.checkpoint_every,
    };
    let n_on = ((tr.batch_size as f64) * tr.online_ratio / (tr.online_ratio + 1.0))
        .round()
        .clamp(1.0, (tr.batch_size - 1) as f64) as usize;
    let mut stage = AdapterStage {
        base,
        data,
        net,
        store,
        loss_cfg,
        seed: tr.seed,
        n_on,
        n_off: tr.batch_size - n_on,
    };
    let outcome = trainer.run(
        &schedule,
        &identity,
        ("adapter.json", &config),
        &mut stage,
        &mut opt,
        &mut |e| match e {
            TrainEvent::Step { step, report, .. } => on_step(step, report),
            TrainEvent::Val(_) => Control::Continue,
        },
    )?;
    Ok(AdapterOutcome {
        steps: outcome.steps,
        finished: outcome.finished,
        last: outcome.last,
    })
}

/// The adapter's part of the shared training loop ([`valuerl_nn::trainer`]): batches mixing
/// online and offline frames at `online_ratio : 1`, the frozen base's context and chunk
/// outside autograd, the adapter loss (§3.3), and the adapter's weights.
struct AdapterStage<'a> {
    base: &'a Policy,
    data: &'a AdapterData,
    net: ResidualAdapter,
    store: ParamStore,
    loss_cfg: &'a AdapterLossConfig,
    seed: u64,
    /// Online and offline samples per batch.
    n_on: usize,
    n_off: usize,
}

impl AdapterStage<'_> {
    /// Which part of the data sample `s` comes from: `D_off`, `D_on+` (High) or `D_on-`.
    fn kind(&self, s: &Sample) -> SampleKind {
        if s.episode < self.data.offline.len() {
            return SampleKind::Offline;
        }
        let q = self.data.data.episodes[s.episode]
            .quality
            .as_ref()
            .and_then(|q| q.get(s.t).copied());
        if q == Some(Quality::High) {
            SampleKind::OnlineHigh
        } else {
            SampleKind::OnlineOther
        }
    }
}

impl Stage for AdapterStage<'_> {
    type Error = OnlineError;
    type Report = LossParts;
    type Val = ();

    /// The adapter loss on the batch of step `done` (drawn, with the base's sampling noise,
    /// from a generator seeded by `(seed, done)`).
    fn loss(&mut self, done: u64) -> Result<StepLoss<LossParts>, OnlineError> {
        let data = self.data;
        let (bnet, bcfg) = (self.base.net(), &self.base.meta().config);
        let tok = |p: &[&str]| bnet.tokenize(p);
        let prompt_q = bcfg.variant.quality_conditioned().then_some(Quality::High);
        let mut rng = named_rng(self.seed, &format!("online/adapter/step-{done}"));
        let mut samples: Vec<Sample> = draw_samples(&mut rng, &data.data, &data.online, self.n_on);
        samples.extend(draw_samples(
            &mut rng,
            &data.data,
            &data.offline,
            self.n_off,
        ));
        let kinds: Vec<SampleKind> = samples.iter().map(|s| self.kind(s)).collect();
        let qualities = vec![prompt_q; samples.len()];
        let norm = self.base.normalizer();
        let b = batch(
            &data.data,
            &samples,
            &qualities,
            norm,
            bcfg,
            &tok,
            &Device::Cpu,
        )?;
        // The frozen base: its context and its one-step chunk, outside autograd.
        // (An ensemble's chunks come from members drawn per sample, its context from member 0,
        // as the deployed base gives them.)
        let (ctx, mask, base_chunk) = self.base.batch_base(&b.context, &mut rng)?;
        let y = self
            .net
            .forward(&ctx, Some(&mask), &b.context.state, &base_chunk)?;
        let step_mask = b.mask.squeeze(2)?;
        let (loss, parts) = adapter_loss(
            &y,
            &base_chunk,
            &b.actions,
            &kinds,
            &step_mask,
            self.loss_cfg,
        )?;
        let fields = match serde_json::to_value(parts) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => Fields::new(),
        };
        Ok(StepLoss {
            loss,
            value: parts.total,
            fields,
            report: parts,
        })
    }

    fn stores(&self) -> Vec<&ParamStore> {
        vec![&self.store]
    }

    fn save_checkpoint(&self, dir: &Path) -> Result<(), OnlineError> {
        Ok(valuerl_nn::save(
            &self.store,
            &dir.join("model.safetensors"),
        )?)
    }

    fn load_checkpoint(&mut self, dir: &Path) -> Result<(), OnlineError> {
        valuerl_nn::load(&mut self.store, &dir.join("model.safetensors"))?;
        Ok(())
    }

    fn save_final(&self, out: &Path) -> Result<(), OnlineError> {
        Ok(valuerl_nn::save(
            &self.store,
            &out.join("model.safetensors"),
        )?)
    }
}
