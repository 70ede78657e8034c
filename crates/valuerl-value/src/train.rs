//! Training (appendix A): AdamW, linear warm-up then cosine decay, gradient-norm clipping,
//! several datasets mixed at given ratios, an episode-level validation split, validation loss
//! and VOC logged as JSON lines, atomic checkpoints and exact resume.
//!
//! Run directory:
//! - `config.json`: the resolved [`ValueConfig`] (cameras filled in) and the datasets used;
//! - `metrics.jsonl`: one JSON object per line with `step` and namespaced keys
//!   (`loss/value`, `lr`, `grad_norm`, `samples_per_s`, `val/loss`, `val/voc`);
//! - `checkpoint/`: `model.safetensors`, `optimizer.safetensors`, `state.json` (`step`);
//! - `model.safetensors`: the final weights;
//! - with a pretrained backbone: `feature_cache/` (unless `model.backbone.cache_dir` puts it
//!   elsewhere, see [`crate::features`]). The frozen tower is not in the run's
//!   safetensors files (only trainable parameters are); it is reloaded from its checkpoint,
//!   whose weight fingerprint `config.json` records (`backbone_fingerprint`) and
//!   [`load_model`] checks.
//!
//! Batches at step `s` are drawn from a generator seeded by `(seed, s)`, so a resumed run
//! draws exactly the batches the uninterrupted run would have.

use crate::config::ValueConfig;
use crate::data::{batch_with, draw_samples, split, LoadedDataset, Sample};
use crate::error::ValueError;
use crate::features::{CacheStats, FeatureTable, FrozenTower};
use crate::model::{decode, soft_cross_entropy, ValueEstimator};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use valuerl_core::rng::{mix64, stream_rng};
use valuerl_nn::{clip_grad_norm, AdamW, Device, LrSchedule, ParamStore};

/// What the trainer reports as it goes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Event {
    /// A training step finished.
    Step {
        /// Steps done.
        step: u64,
        /// Training loss of the step.
        loss: f64,
        /// Learning rate used.
        lr: f64,
    },
    /// A validation finished.
    Val(ValMetrics),
}

/// Validation results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValMetrics {
    /// Steps done.
    pub step: u64,
    /// Cross-entropy on the validation frames.
    pub loss: Option<f64>,
    /// Mean Spearman correlation of value with time over successful validation episodes.
    pub voc: Option<f64>,
}

/// Whether to go on after an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Continue.
    Continue,
    /// Stop now (as if interrupted); a later `resume` continues from the last checkpoint.
    Stop,
}

/// The outcome of [`train`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOutcome {
    /// Steps done in total.
    pub steps: u64,
    /// Whether all configured steps are done.
    pub finished: bool,
    /// Last validation.
    pub val: Option<ValMetrics>,
    /// What the feature cache did (pretrained backbones only).
    pub features: Option<CacheStats>,
}

#[derive(Debug, Serialize, Deserialize)]
struct State {
    step: u64,
    /// What the run was started with (`RunConfig` and the data's size), which a resume must
    /// match; absent in checkpoints written before the field (their resume is not checked).
    #[serde(default)]
    run: Option<serde_json::Value>,
}

#[derive(Debug, Serialize, Deserialize)]
struct RunConfig {
    value: ValueConfig,
    datasets: Vec<PathBuf>,
    ratios: Vec<f64>,
    /// Weight fingerprint of the frozen pretrained tower (absent when trained from scratch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    backbone_fingerprint: Option<String>,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ValueError> {
    Ok(valuerl_nn::write_atomic(path, bytes)?)
}

/// Build the estimator and its parameters for `cfg` (cameras resolved). With a pretrained
/// backbone the tower is read from its checkpoint and frozen (errors name the missing or
/// mismatched key and the file); its features are not cached until a cache directory is set
/// ([`crate::features::FrozenTower::cache_dir`]; [`train`] and [`load_model`] set the run's).
pub fn build(
    cfg: &ValueConfig,
    device: &Device,
) -> Result<(ValueEstimator, ParamStore), ValueError> {
    let mut store = ParamStore::new(cfg.train.seed, device);
    let tower = crate::backbone::resolve(&cfg.model.backbone)?;
    let mut model = ValueEstimator::with_tower(
        store.root(),
        &cfg.model,
        cfg.model.cameras.len(),
        tower.as_ref(),
    )?;
    if let (Some(t), Some(p)) = (tower, cfg.model.backbone.pretrained()) {
        let weights = crate::backbone::load_tower(&mut store, &t)?;
        model.set_frozen(FrozenTower::new(
            t,
            weights,
            cfg.model.vit.image_size,
            p.encode_batch,
        ));
    }
    Ok((model, store))
}

/// Point a frozen tower's feature cache at the run directory `dir` (or the configured one).
fn use_cache(model: &mut ValueEstimator, cfg: &ValueConfig, dir: &Path) {
    let p = cfg.model.backbone.pretrained();
    if let (Some(f), Some(p)) = (model.frozen_mut(), p) {
        f.cache_dir = p.cache.then(|| {
            p.cache_dir
                .clone()
                .unwrap_or_else(|| dir.join("feature_cache"))
        });
    }
}

/// The weights file of a run directory: the final one, else the latest checkpoint's.
fn run_weights(dir: &Path) -> PathBuf {
    let final_path = dir.join("model.safetensors");
    if final_path.exists() {
        final_path
    } else {
        dir.join("checkpoint/model.safetensors")
    }
}

/// Load a trained estimator from a run directory (its `config.json` and `model.safetensors`,
/// or the latest checkpoint when the run has not finished). With a pretrained backbone the
/// tower is reloaded from its checkpoint and must have the weights the run was trained with;
/// the model's feature cache is the run's.
pub fn load_model(
    dir: &Path,
    device: &Device,
) -> Result<(ValueEstimator, ParamStore, ValueConfig), ValueError> {
    let cpath = dir.join("config.json");
    let text = std::fs::read_to_string(&cpath).map_err(ValueError::io(&cpath))?;
    let rc: RunConfig = serde_json::from_str(&text).map_err(|e| ValueError::Data {
        path: cpath.clone(),
        message: e.to_string(),
    })?;
    let (mut model, mut store) = build(&rc.value, device)?;
    check_tower(&model, rc.backbone_fingerprint.as_deref(), &cpath)?;
    use_cache(&mut model, &rc.value, dir);
    valuerl_nn::load_trainable(&mut store, &run_weights(dir))?;
    Ok((model, store, rc.value))
}

/// The loaded tower must be the one recorded in `recorded_in`.
fn check_tower(
    model: &ValueEstimator,
    recorded: Option<&str>,
    recorded_in: &Path,
) -> Result<(), ValueError> {
    let have = model.frozen().map(|f| f.weights.as_str());
    if let (Some(want), Some(have)) = (recorded, have) {
        if want != have {
            let ckpt = model
                .frozen()
                .map(|f| f.tower.checkpoint.display().to_string())
                .unwrap_or_default();
            return Err(ValueError::Data {
                path: recorded_in.to_path_buf(),
                message: format!(
                    "backbone_fingerprint {want} but the tower in {ckpt} now has weights {have} \
                     (the checkpoint changed since this run was trained)"
                ),
            });
        }
    }
    Ok(())
}

/// Score `samples` with the model: decoded values. With a frozen pretrained backbone, the
/// tower features of the episodes the samples touch come from the model's feature cache
/// (computed and cached when absent).
pub fn predict(
    model: &ValueEstimator,
    data: &[LoadedDataset],
    samples: &[Sample],
    cfg: &ValueConfig,
    device: &Device,
) -> Result<Vec<f64>, ValueError> {
    let feats = match model.frozen() {
        Some(_) => Some(FeatureTable::compute(model, data, Some(samples))?),
        None => None,
    };
    predict_with(model, data, feats.as_ref(), samples, cfg, device)
}

/// [`predict`] with precomputed tower features (`None`: from pixels).
pub fn predict_with(
    model: &ValueEstimator,
    data: &[LoadedDataset],
    features: Option<&FeatureTable>,
    samples: &[Sample],
    cfg: &ValueConfig,
    device: &Device,
) -> Result<Vec<f64>, ValueError> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(cfg.annotate.batch_size.max(1)) {
        let (x, _, _) = batch_with(data, features, chunk, cfg, &|t| model.tokenize(t), device)?;
        // No gradients needed: fused kernels, one row block per thread.
        out.extend(model.infer(&x)?);
    }
    Ok(out)
}

fn validate(
    model: &ValueEstimator,
    data: &[LoadedDataset],
    features: Option<&FeatureTable>,
    val: &[Vec<usize>],
    cfg: &ValueConfig,
    device: &Device,
    step: u64,
) -> Result<ValMetrics, ValueError> {
    let mut losses = Vec::new();
    let mut vocs = Vec::new();
    for (d, eps) in val.iter().enumerate() {
        for &e in eps {
            let ep = &data[d].episodes[e];
            let n = ep.views.len();
            let k = cfg.train.val_frames_per_episode.max(2).min(n);
            let frames: Vec<usize> = (0..k)
                .map(|i| if k == 1 { 0 } else { i * (n - 1) / (k - 1) })
                .collect();
            let samples: Vec<Sample> = frames
                .iter()
                .map(|&t| Sample {
                    dataset: d,
                    episode: e,
                    frame: t,
                })
                .collect();
            let (x, targets, _) = batch_with(
                data,
                features,
                &samples,
                cfg,
                &|t| model.tokenize(t),
                device,
            )?;
            let logits = valuerl_nn::inference(|| model.forward(&x))?;
            losses.push(soft_cross_entropy(&logits, &targets)?.to_scalar::<f32>()? as f64);
            if ep.meta.success {
                let v = decode(&logits)?;
                let t: Vec<f64> = frames.iter().map(|&f| f as f64).collect();
                if let Some(r) = valuerl_metrics::spearman(&v, &t) {
                    vocs.push(r);
                }
            }
        }
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            None
        } else {
            Some(v.iter().sum::<f64>() / v.len() as f64)
        }
    };
    Ok(ValMetrics {
        step,
        loss: mean(&losses),
        voc: mean(&vocs),
    })
}

fn save_checkpoint(
    out: &Path,
    store: &ParamStore,
    opt: &AdamW,
    state: &State,
) -> Result<(), ValueError> {
    valuerl_nn::run_dir::ensure_finite_weights(state.step, store)?;
    valuerl_nn::run_dir::save_checkpoint(out, |dir| -> Result<(), ValueError> {
        valuerl_nn::save_trainable(store, &dir.join("model.safetensors"))?;
        opt.save_state(&dir.join("optimizer.safetensors"))?;
        let sp = dir.join("state.json");
        let bytes = serde_json::to_vec(state).map_err(|e| ValueError::Data {
            path: sp.clone(),
            message: e.to_string(),
        })?;
        write_atomic(&sp, &bytes)
    })
}

/// Train on `data` mixed at `ratios` into the run directory `out`. With `resume`, continue
/// from `out/checkpoint` (the metrics log is cut back to the checkpoint's step).
pub fn train(
    cfg: &ValueConfig,
    data: &[LoadedDataset],
    ratios: &[f64],
    out: &Path,
    resume: bool,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, ValueError> {
    train_from(cfg, data, ratios, out, resume, None, on_event)
}

/// [`train`], starting from the weights of the trained estimator in the run directory `init`
/// (fine-tuning on online rollouts, paper §3.3) instead of a fresh initialisation. `init`
/// must have the architecture of `cfg`; a tensor it lacks is named in the error.
///
/// With a pretrained backbone (`model.backbone`), the tower is loaded frozen, every frame's
/// features are computed once (or read from the feature cache) before the first step, and
/// every step, validation and checkpoint touches only the trainable head.
pub fn train_from(
    cfg: &ValueConfig,
    data: &[LoadedDataset],
    ratios: &[f64],
    out: &Path,
    resume: bool,
    init: Option<&Path>,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, ValueError> {
    cfg.validate()?;
    if data.is_empty()
        || ratios.len() != data.len()
        || ratios.iter().any(|r| !(r.is_finite() && *r >= 0.0))
        || ratios.iter().sum::<f64>() <= 0.0
    {
        return Err(ValueError::config(
            "ratios",
            format!(
                "{ratios:?} for {} datasets (one non-negative ratio per dataset, not all zero)",
                data.len()
            ),
        ));
    }
    std::fs::create_dir_all(out).map_err(ValueError::io(out))?;
    let _lock = valuerl_nn::run_dir::lock_and_tidy(out)?;
    let checkpoint = if resume {
        valuerl_nn::run_dir::complete_checkpoint(out, "state.json")?
    } else {
        None
    };
    if checkpoint.is_none() {
        valuerl_nn::run_dir::start_fresh(out, "state.json", &["feature_cache"])?;
    }
    let device = Device::Cpu;
    let (mut model, mut store) = build(cfg, &device)?;
    use_cache(&mut model, cfg, out);
    if let Some(dir) = init {
        if model.frozen().is_some() {
            let ip = dir.join("config.json");
            if let Ok(text) = std::fs::read_to_string(&ip) {
                if let Ok(rc) = serde_json::from_str::<RunConfig>(&text) {
                    check_tower(&model, rc.backbone_fingerprint.as_deref(), &ip)?;
                }
            }
        }
        valuerl_nn::load_trainable(&mut store, &run_weights(dir))?;
    }
    let tr = &cfg.train;
    let mut opt = AdamW::new(&store, tr.adamw())?;
    let sched = LrSchedule {
        peak_lr: tr.lr,
        warmup_steps: tr.warmup_steps,
        decay_steps: tr.steps,
        final_lr: tr.final_lr,
    };
    let splits: Vec<(Vec<usize>, Vec<usize>)> = data
        .iter()
        .enumerate()
        .map(|(d, ds)| split(ds.episodes.len(), d, tr.seed, tr.val_fraction))
        .collect();
    let train_eps: Vec<Vec<usize>> = splits.iter().map(|s| s.0.clone()).collect();
    let val_eps: Vec<Vec<usize>> = splits.iter().map(|s| s.1.clone()).collect();
    if train_eps.iter().all(|t| t.is_empty()) {
        return Err(ValueError::Data {
            path: out.to_path_buf(),
            message: "no training episodes after the validation split".into(),
        });
    }
    let log_path = out.join("metrics.jsonl");
    let rc = RunConfig {
        value: cfg.clone(),
        datasets: data.iter().map(|d| d.root.clone()).collect(),
        ratios: ratios.to_vec(),
        backbone_fingerprint: model.frozen().map(|f| f.weights.clone()),
    };
    let identity = serde_json::json!({
        "run": &rc,
        "episodes": data.iter().map(|d| d.episodes.len()).collect::<Vec<_>>(),
        "frames": data
            .iter()
            .map(|d| d.episodes.iter().map(|e| e.views.len()).sum::<usize>())
            .collect::<Vec<_>>(),
        "initial_estimator": init,
    });
    let mut start = 0u64;
    if let Some(ck) = &checkpoint {
        let sp = ck.join("state.json");
        let st: State = serde_json::from_slice(&std::fs::read(&sp).map_err(ValueError::io(&sp))?)
            .map_err(|e| ValueError::Data {
            path: sp.clone(),
            message: e.to_string(),
        })?;
        if let Some(run) = &st.run {
            valuerl_nn::run_dir::check_resume(run, &identity, &sp)?;
        }
        valuerl_nn::load_trainable(&mut store, &ck.join("model.safetensors"))?;
        opt.load_state(&ck.join("optimizer.safetensors"))?;
        start = st.step;
        valuerl_nn::trim_log_to_step(&log_path, start)?;
    }
    write_atomic(
        &out.join("config.json"),
        &serde_json::to_vec_pretty(&rc).map_err(|e| ValueError::Data {
            path: out.to_path_buf(),
            message: e.to_string(),
        })?,
    )?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(ValueError::io(&log_path))?;
    let mut log_line = |v: serde_json::Value| -> Result<(), ValueError> {
        writeln!(log, "{v}").map_err(ValueError::io(&log_path))
    };
    // Frozen tower: every frame's features once, before the first step (the cache makes a
    // rerun skip the tower entirely).
    let feats = match model.frozen() {
        Some(_) => Some(FeatureTable::compute(&model, data, None)?),
        None => None,
    };
    let feats = feats.as_ref();
    let vars = store.trainable_vars();
    let mut last_val = None;
    let t0 = Instant::now();
    let mut step = start;
    while step < tr.steps {
        let mut rng = stream_rng(mix64(tr.seed ^ 0x7472_6169_6e00) ^ step);
        let samples = draw_samples(&mut rng, data, &train_eps, ratios, tr.batch_size);
        let (x, targets, _) =
            batch_with(data, feats, &samples, cfg, &|t| model.tokenize(t), &device)?;
        let loss = soft_cross_entropy(&model.forward(&x)?, &targets)?;
        let loss_v = f64::from(loss.to_scalar::<f32>()?);
        valuerl_nn::run_dir::ensure_finite(step + 1, "training loss", loss_v)?;
        let mut grads = loss.backward()?;
        let grad_norm = clip_grad_norm(&mut grads, &vars, tr.grad_clip)?;
        valuerl_nn::run_dir::ensure_finite(step + 1, "gradient norm", f64::from(grad_norm))?;
        let lr = sched.lr(step);
        opt.set_lr(lr);
        opt.step(&grads)?;
        step += 1;
        if step.is_multiple_of(tr.log_every.max(1)) || step == tr.steps {
            let sps = ((step - start) as f64 * tr.batch_size as f64)
                / t0.elapsed().as_secs_f64().max(1e-9);
            log_line(
                serde_json::json!({"step": step, "loss/value": loss_v, "lr": lr, "grad_norm": grad_norm, "samples_per_s": sps}),
            )?;
        }
        let mut control = on_event(&Event::Step {
            step,
            loss: loss_v,
            lr,
        });
        if step.is_multiple_of(tr.val_every.max(1)) || step == tr.steps {
            let v = validate(&model, data, feats, &val_eps, cfg, &device, step)?;
            log_line(serde_json::json!({"step": step, "val/loss": v.loss, "val/voc": v.voc}))?;
            if on_event(&Event::Val(v.clone())) == Control::Stop {
                control = Control::Stop;
            }
            last_val = Some(v);
        }
        if step.is_multiple_of(tr.checkpoint_every.max(1)) || step == tr.steps {
            let state = State {
                step,
                run: Some(identity.clone()),
            };
            save_checkpoint(out, &store, &opt, &state)?;
        }
        if control == Control::Stop && step < tr.steps {
            return Ok(TrainOutcome {
                steps: step,
                finished: false,
                val: last_val,
                features: model.frozen().map(FrozenTower::stats),
            });
        }
    }
    valuerl_nn::run_dir::ensure_finite_weights(step, &store)?;
    valuerl_nn::save_trainable(&store, &out.join("model.safetensors"))?;
    Ok(TrainOutcome {
        steps: step,
        finished: true,
        val: last_val,
        features: model.frozen().map(FrozenTower::stats),
    })
}
