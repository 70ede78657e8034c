//! Training the residual adapter on a frozen base policy (paper §3.3 "Training Recipe",
//! appendix C.3): each batch mixes online rollout frames and offline demonstration frames at
//! `online_ratio : 1` (paper 3:1); online frames labelled High are `D_on+`, the other online
//! frames `D_on-`, offline frames `D_off`. The frozen base computes the context and its
//! one-step chunk for every frame; only the adapter's parameters are in the optimiser.
//!
//! A run directory holds `adapter.json` (configuration and widths), `metrics.jsonl`,
//! `checkpoint/` (weights, optimiser, step) and, once finished, `model.safetensors`. Batches
//! of step `s` come from a generator seeded by `(seed, s)`, so a resumed run is identical to
//! an uninterrupted one.

use crate::adapter::{AdapterConfig, ResidualAdapter};
use crate::agent::TrainedAdapter;
use crate::error::OnlineError;
use crate::loss::{adapter_loss, AdapterLossConfig, SampleKind};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use valuerl_nn::{clip_grad_norm, named_rng, AdamW, AdamWConfig, Device, LrSchedule, ParamStore};
use valuerl_policy::data::{batch, draw_samples, PolicyData, Sample};
use valuerl_policy::policy::sample_chunk;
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

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OnlineError> {
    Ok(valuerl_nn::write_atomic(path, bytes)?)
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

/// Whether to go on after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Continue.
    Continue,
    /// Stop now (as if interrupted); a later resume continues from the last checkpoint.
    Stop,
}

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
    std::fs::create_dir_all(out).map_err(OnlineError::io(out))?;
    let _lock = valuerl_nn::run_dir::lock_and_tidy(out)?;
    let checkpoint = if resume {
        valuerl_nn::run_dir::complete_checkpoint(out, "state.json")?
    } else {
        None
    };
    if checkpoint.is_none() {
        valuerl_nn::run_dir::start_fresh(out, "state.json", &[])?;
    }
    let device = Device::Cpu;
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
    let sched = LrSchedule {
        peak_lr: tr.lr,
        warmup_steps: tr.warmup_steps,
        decay_steps: tr.steps,
        final_lr: tr.final_lr,
    };
    let meta = AdapterMeta {
        adapter: adapter_cfg.clone(),
        loss: loss_cfg.clone(),
        train: tr.clone(),
        dims,
    };
    write_atomic(
        &out.join("adapter.json"),
        &serde_json::to_vec_pretty(&meta).map_err(|e| OnlineError::data(out, e.to_string()))?,
    )?;
    let log_path = out.join("metrics.jsonl");
    let mut start = 0u64;
    if let Some(ck) = &checkpoint {
        let sp = ck.join("state.json");
        let text = std::fs::read_to_string(&sp).map_err(OnlineError::io(&sp))?;
        let st: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| OnlineError::data(&sp, e.to_string()))?;
        start = st["step"]
            .as_u64()
            .ok_or_else(|| OnlineError::data(&sp, "no step"))?;
        if let Some(run) = st.get("run") {
            let now =
                serde_json::to_value(&meta).map_err(|e| OnlineError::data(&sp, e.to_string()))?;
            valuerl_nn::run_dir::check_resume(run, &now, &sp)?;
        }
        let mut s = store;
        valuerl_nn::load(&mut s, &ck.join("model.safetensors"))?;
        opt.load_state(&ck.join("optimizer.safetensors"))?;
        return run_steps(
            base, data, &net, s, opt, sched, loss_cfg, tr, out, start, on_step,
        );
    }
    let _ = std::fs::remove_file(&log_path);
    let _ = device;
    run_steps(
        base, data, &net, store, opt, sched, loss_cfg, tr, out, start, on_step,
    )
}

#[allow(clippy::too_many_arguments)]
fn run_steps(
    base: &Policy,
    data: &AdapterData,
    net: &ResidualAdapter,
    store: ParamStore,
    mut opt: AdamW,
    sched: LrSchedule,
    loss_cfg: &AdapterLossConfig,
    tr: &AdapterTrainConfig,
    out: &Path,
    start: u64,
    on_step: &mut dyn FnMut(u64, &crate::loss::LossParts) -> Control,
) -> Result<AdapterOutcome, OnlineError> {
    let device = Device::Cpu;
    let log_path = out.join("metrics.jsonl");
    if start > 0 {
        valuerl_nn::trim_log_to_step(&log_path, start)?;
    }
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(OnlineError::io(&log_path))?;
    let vars = store.trainable_vars();
    let bnet = base.net();
    let bcfg = &base.meta().config;
    let norm = base.normalizer();
    let tok = |p: &[&str]| bnet.tokenize(p);
    let prompt_q = bcfg.variant.quality_conditioned().then_some(Quality::High);
    let n_on = ((tr.batch_size as f64) * tr.online_ratio / (tr.online_ratio + 1.0))
        .round()
        .clamp(1.0, (tr.batch_size - 1) as f64) as usize;
    let n_off = tr.batch_size - n_on;
    let t0 = Instant::now();
    let mut last = None;
    let mut step = start;
    while step < tr.steps {
        let mut rng = named_rng(tr.seed, &format!("online/adapter/step-{step}"));
        let mut samples: Vec<Sample> = draw_samples(&mut rng, &data.data, &data.online, n_on);
        samples.extend(draw_samples(&mut rng, &data.data, &data.offline, n_off));
        let kinds: Vec<SampleKind> = samples
            .iter()
            .map(|s| {
                if s.episode < data.offline.len() {
                    SampleKind::Offline
                } else {
                    let q = data.data.episodes[s.episode]
                        .quality
                        .as_ref()
                        .and_then(|q| q.get(s.t).copied());
                    if q == Some(Quality::High) {
                        SampleKind::OnlineHigh
                    } else {
                        SampleKind::OnlineOther
                    }
                }
            })
            .collect();
        let qualities = vec![prompt_q; samples.len()];
        let b = batch(&data.data, &samples, &qualities, norm, bcfg, &tok, &device)?;
        // The frozen base: its context and its one-step chunk, outside autograd.
        let (ctx, mask, base_chunk) = valuerl_nn::inference(|| {
            let (ctx, mask) = bnet.context(&b.context)?;
            let chunk = sample_chunk(bnet, &ctx, &mask, base.sampler, &mut rng)?;
            Ok::<_, valuerl_policy::PolicyError>((ctx, mask, chunk))
        })?;
        let y = net.forward(&ctx, Some(&mask), &b.context.state, &base_chunk)?;
        let step_mask = b.mask.squeeze(2)?;
        let (loss, parts) =
            adapter_loss(&y, &base_chunk, &b.actions, &kinds, &step_mask, loss_cfg)?;
        if !parts.total.is_finite() {
            return Err(OnlineError::data(
                out,
                format!("adapter loss became {} at step {step}", parts.total),
            ));
        }
        let mut grads = loss.backward()?;
        let grad_norm = clip_grad_norm(&mut grads, &vars, tr.grad_clip)?;
        let lr = sched.lr(step);
        opt.set_lr(lr);
        opt.step(&grads)?;
        step += 1;
        if step.is_multiple_of(tr.log_every.max(1)) || step == tr.steps {
            let sps = ((step - start) as f64 * tr.batch_size as f64)
                / t0.elapsed().as_secs_f64().max(1e-9);
            let mut v = serde_json::to_value(parts).unwrap_or_default();
            v["step"] = step.into();
            v["lr"] = lr.into();
            v["grad_norm"] = f64::from(grad_norm).into();
            v["samples_per_s"] = sps.into();
            writeln!(log, "{v}").map_err(OnlineError::io(&log_path))?;
        }
        let control = on_step(step, &parts);
        last = Some(parts);
        if step.is_multiple_of(tr.checkpoint_every.max(1)) || step == tr.steps {
            valuerl_nn::run_dir::ensure_finite_weights(step, &store)?;
            let meta = read_meta(out)?;
            let run =
                serde_json::to_value(&meta).map_err(|e| OnlineError::data(out, e.to_string()))?;
            valuerl_nn::run_dir::save_checkpoint(out, |dir| -> Result<(), OnlineError> {
                valuerl_nn::save(&store, &dir.join("model.safetensors"))?;
                opt.save_state(&dir.join("optimizer.safetensors"))?;
                write_atomic(
                    &dir.join("state.json"),
                    serde_json::json!({ "step": step, "run": run })
                        .to_string()
                        .as_bytes(),
                )
            })?;
        }
        if control == Control::Stop && step < tr.steps {
            return Ok(AdapterOutcome {
                steps: step,
                finished: false,
                last,
            });
        }
    }
    valuerl_nn::run_dir::ensure_finite_weights(step, &store)?;
    valuerl_nn::save(&store, &out.join("model.safetensors"))?;
    Ok(AdapterOutcome {
        steps: step,
        finished: true,
        last,
    })
}
