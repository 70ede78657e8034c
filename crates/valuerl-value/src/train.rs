//! Training (appendix A): AdamW, linear warm-up then cosine decay, gradient-norm clipping,
//! several datasets mixed at given ratios, an episode-level validation split, validation loss
//! and VOC logged as JSON lines, atomic checkpoints and exact resume. The loop itself is the
//! shared [`valuerl_nn::trainer`]; this module supplies the estimator's step loss, its
//! validation and its weights (`ValueStage`).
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
use std::path::{Path, PathBuf};
use valuerl_core::rng::{mix64, stream_rng};
use valuerl_nn::trainer::{Event as TrainEvent, Fields};
use valuerl_nn::{AdamW, Device, LoopConfig, LrSchedule, ParamStore, Stage, StepLoss, Trainer};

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

/// Whether to go on after an event (the shared loop's).
pub use valuerl_nn::Control;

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
struct RunConfig {
    value: ValueConfig,
    datasets: Vec<PathBuf>,
    ratios: Vec<f64>,
    /// Weight fingerprint of the frozen pretrained tower (absent when trained from scratch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    backbone_fingerprint: Option<String>,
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
    let (rc, cpath) = read_run_config(dir)?;
    let (mut model, mut store) = build(&rc.value, device)?;
    check_tower(&model, rc.backbone_fingerprint.as_deref(), &cpath)?;
    use_cache(&mut model, &rc.value, dir);
    valuerl_nn::load_trainable(&mut store, &run_weights(dir))?;
    Ok((model, store, rc.value))
}

/// The resolved config of the trained estimator in run directory `dir` (its `config.json`),
/// without building the model.
pub fn load_config(dir: &Path) -> Result<ValueConfig, ValueError> {
    Ok(read_run_config(dir)?.0.value)
}

fn read_run_config(dir: &Path) -> Result<(RunConfig, PathBuf), ValueError> {
    let cpath = dir.join("config.json");
    let text = std::fs::read_to_string(&cpath).map_err(ValueError::io(&cpath))?;
    let rc = serde_json::from_str(&text).map_err(|e| ValueError::Data {
        path: cpath.clone(),
        message: e.to_string(),
    })?;
    Ok((rc, cpath))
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
    let trainer = Trainer::open(out, resume, &["feature_cache"])?;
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
    let (train_eps, val_eps): (Vec<Vec<usize>>, Vec<Vec<usize>>) = data
        .iter()
        .enumerate()
        .map(|(d, ds)| split(ds.episodes.len(), d, tr.seed, tr.val_fraction))
        .unzip();
    if train_eps.iter().all(|t| t.is_empty()) {
        return Err(ValueError::Data {
            path: out.to_path_buf(),
            message: "no training episodes after the validation split".into(),
        });
    }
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
    let config = serde_json::to_vec_pretty(&rc).map_err(|e| ValueError::Data {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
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
        val_every: Some(tr.val_every),
        checkpoint_every: tr.checkpoint_every,
    };
    let mut stage = ValueStage {
        cfg,
        data,
        ratios,
        model,
        store,
        features: None,
        train_eps,
        val_eps,
        device,
    };
    let outcome = trainer.run(
        &schedule,
        &identity,
        ("config.json", &config),
        &mut stage,
        &mut opt,
        &mut |e| match e {
            TrainEvent::Step { step, loss, lr, .. } => on_event(&Event::Step { step, loss, lr }),
            TrainEvent::Val(v) => on_event(&Event::Val(v.clone())),
        },
    )?;
    Ok(TrainOutcome {
        steps: outcome.steps,
        finished: outcome.finished,
        val: outcome.val,
        features: stage.model.frozen().map(FrozenTower::stats),
    })
}

/// The estimator's part of the shared training loop ([`valuerl_nn::trainer`]): the
/// cross-entropy of a batch drawn by the step's own generator, validation, and the trainable
/// weights in checkpoints and the final file.
struct ValueStage<'a> {
    cfg: &'a ValueConfig,
    data: &'a [LoadedDataset],
    ratios: &'a [f64],
    model: ValueEstimator,
    store: ParamStore,
    /// The frozen tower's features of every frame, computed before the first step (the cache
    /// makes a rerun skip the tower entirely); `None` until then, or without a frozen tower.
    features: Option<FeatureTable>,
    train_eps: Vec<Vec<usize>>,
    val_eps: Vec<Vec<usize>>,
    device: Device,
}

impl ValueStage<'_> {
    /// Computes the frozen tower's features once, when the model has one.
    fn ensure_features(&mut self) -> Result<(), ValueError> {
        if self.features.is_none() && self.model.frozen().is_some() {
            self.features = Some(FeatureTable::compute(&self.model, self.data, None)?);
        }
        Ok(())
    }
}

impl Stage for ValueStage<'_> {
    type Error = ValueError;
    type Report = ();
    type Val = ValMetrics;

    /// Soft cross-entropy (appendix A) of the batch of step `done`, drawn from a generator
    /// seeded by `(seed, done)`.
    fn loss(&mut self, done: u64) -> Result<StepLoss<()>, ValueError> {
        self.ensure_features()?;
        let tr = &self.cfg.train;
        let mut rng = stream_rng(mix64(tr.seed ^ 0x7472_6169_6e00) ^ done);
        let samples = draw_samples(
            &mut rng,
            self.data,
            &self.train_eps,
            self.ratios,
            tr.batch_size,
        );
        let model = &self.model;
        let (x, targets, _) = batch_with(
            self.data,
            self.features.as_ref(),
            &samples,
            self.cfg,
            &|t| model.tokenize(t),
            &self.device,
        )?;
        let loss = soft_cross_entropy(&model.forward(&x)?, &targets)?;
        let value = f64::from(loss.to_scalar::<f32>()?);
        let mut fields = Fields::new();
        fields.insert("loss/value".into(), value.into());
        Ok(StepLoss {
            loss,
            value,
            fields,
            report: (),
        })
    }

    fn validate(&mut self, done: u64) -> Result<Option<(ValMetrics, Fields)>, ValueError> {
        self.ensure_features()?;
        let v = validate(
            &self.model,
            self.data,
            self.features.as_ref(),
            &self.val_eps,
            self.cfg,
            &self.device,
            done,
        )?;
        let mut fields = Fields::new();
        fields.insert("val/loss".into(), serde_json::json!(v.loss));
        fields.insert("val/voc".into(), serde_json::json!(v.voc));
        Ok(Some((v, fields)))
    }

    fn stores(&self) -> Vec<&ParamStore> {
        vec![&self.store]
    }

    fn save_checkpoint(&self, dir: &Path) -> Result<(), ValueError> {
        Ok(valuerl_nn::save_trainable(
            &self.store,
            &dir.join("model.safetensors"),
        )?)
    }

    fn load_checkpoint(&mut self, dir: &Path) -> Result<(), ValueError> {
        valuerl_nn::load_trainable(&mut self.store, &dir.join("model.safetensors"))?;
        Ok(())
    }

    fn save_final(&self, out: &Path) -> Result<(), ValueError> {
        Ok(valuerl_nn::save_trainable(
            &self.store,
            &out.join("model.safetensors"),
        )?)
    }
}
