//! Training (§3.2, appendix B): `L = L_act + lambda_cons L_cons` with
//! `L_act = ||f(x_sigma_i, sigma_i) - x0||^2` and
//! `L_cons = w(sigma_i) ||f(x_sigma_i, sigma_i) - sg[f_ema(x~_sigma_{i+1}, sigma_{i+1})]||^2`,
//! where `x_sigma_i = x0 + sigma_i eps`, `x~_sigma_{i+1}` is the Euler step of the student's
//! own (detached) estimate from `sigma_i` to the adjacent, lower level `sigma_{i+1}` of a Karras
//! grid over `[train_sigma_min, sigma_max]` (appendix B: [2, 80]) whose size N follows the
//! curriculum, `w = 1`, and the target network is an EMA of the
//! student. Quality prompts are replaced by "Medium" with probability `quality_dropout`.
//!
//! Run directory: `policy.json` (resolved config, data widths, datasets), `metrics.jsonl`
//! (`loss`, `loss/act`, `loss/cons`, `lr`, `grad_norm`, `n_grid`, `samples_per_s`,
//! `val/action_mse`), `checkpoint/` (`model`, `ema`, `optimizer` safetensors and `state.json`)
//! and the final `model.safetensors` / `ema.safetensors`. Batches, noise and dropout at step `s`
//! come from generators seeded by `(seed, s)`, so `resume` continues a killed run exactly.

use crate::config::PolicyConfig;
use crate::data::{batch, draw_samples, split, Normalizer, PolicyData, Sample};
use crate::error::PolicyError;
use crate::karras::{curriculum_n, karras_sigmas};
use crate::model::ConsistencyNet;
use crate::policy::{build, sample_chunk, write_normalizer, Dims, PolicyMeta, Quality};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::time::Instant;
use valuerl_nn::{
    clip_grad_norm, named_rng, normal_tensor, AdamW, Device, LrSchedule, ParamStore, Tensor,
};

/// What the trainer reports as it goes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Event {
    /// A step finished.
    Step {
        /// Steps done.
        step: u64,
        /// Total loss.
        loss: f64,
        /// Learning rate used.
        lr: f64,
    },
    /// A validation finished: mean squared error (normalised units, real steps only) of
    /// one-step chunks against the recorded ones.
    Val {
        /// Steps done.
        step: u64,
        /// The error.
        action_mse: f64,
    },
}

/// Whether to go on after an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Continue.
    Continue,
    /// Stop now (as if interrupted); `resume` continues from the last checkpoint.
    Stop,
}

/// The outcome of [`train`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOutcome {
    /// Steps done.
    pub steps: u64,
    /// Whether every configured step is done.
    pub finished: bool,
    /// Last validation error.
    pub val_action_mse: Option<f64>,
}

/// `checkpoint/state.json`: the step the checkpoint was taken after, and what the run was
/// started with (config, data), which a resume must match.
#[derive(Debug, Serialize, Deserialize)]
struct State {
    step: u64,
    /// Absent in checkpoints written before the field (their resume is not checked).
    #[serde(default)]
    run: Option<serde_json::Value>,
}

/// What a resume of a run of `cfg` on `data` must match: every setting, the datasets and
/// their size, and whether it started from a given policy.
fn run_identity(cfg: &PolicyConfig, data: &PolicyData, init: bool) -> serde_json::Value {
    serde_json::json!({
        "config": cfg,
        "datasets": data.roots,
        "episodes": data.episodes.len(),
        "frames": data.episodes.iter().map(|e| e.action.len()).sum::<usize>(),
        "content": content_fingerprint(data),
        "initial_policy": init,
    })
}

/// FNV-1a over every action and quality label of `data` (hex): a dataset replaced or
/// relabelled under the same path is not the run's data.
fn content_fingerprint(data: &PolicyData) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for e in &data.episodes {
        for a in &e.action {
            for x in a {
                eat(&x.to_le_bytes());
            }
        }
        for q in e.quality.iter().flatten() {
            eat(&[*q as u8]);
        }
    }
    format!("{h:016x}")
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PolicyError> {
    Ok(valuerl_nn::write_atomic(path, bytes)?)
}

/// Masked mean squared error. Shapes: `a, b: [n, H, A]`, `mask: [n, H, 1]` -> scalar.
pub fn masked_mse(a: &Tensor, b: &Tensor, mask: &Tensor) -> Result<Tensor, PolicyError> {
    let d = (a - b)?.sqr()?.broadcast_mul(mask)?;
    let dims = a.dims3()?.2 as f64;
    let n = (mask.sum_all()?.to_scalar::<f32>()? as f64 * dims).max(1.0);
    Ok((d.sum_all()? / n)?)
}

/// The self-consistency term `||student - sg[target]||^2` (masked); zero when they agree.
pub fn consistency_loss(
    student: &Tensor,
    target: &Tensor,
    mask: &Tensor,
) -> Result<Tensor, PolicyError> {
    masked_mse(student, &target.detach(), mask)
}

/// `ema = decay * ema + (1 - decay) * student` for every trainable parameter of `student`.
pub fn ema_update(ema: &ParamStore, student: &ParamStore, decay: f64) -> Result<(), PolicyError> {
    for (name, var) in student.named_trainable() {
        if let Some(e) = ema.get(&name) {
            valuerl_nn::optim::ema_into(e, var.as_tensor(), decay)?;
        }
    }
    Ok(())
}

/// The prompt qualities of a batch: the sample's label (Medium with probability
/// `quality_dropout`), or `None` for BC (no prompt, every sample equal).
pub fn prompt_qualities(
    data: &PolicyData,
    samples: &[Sample],
    cfg: &PolicyConfig,
    rng: &mut impl Rng,
) -> Vec<Option<Quality>> {
    samples
        .iter()
        .map(|s| {
            let q = data.episodes[s.episode]
                .quality
                .as_ref()?
                .get(s.t)
                .copied()?;
            let drop = rng.gen::<f64>() < cfg.consistency.quality_dropout;
            Some(if drop { Quality::Medium } else { q })
        })
        .collect()
}

fn dims_of(data: &PolicyData) -> Dims {
    Dims {
        action: data.action_dim,
        state: data.state_dim,
        env: data.env_dim,
        views: data.cameras.len(),
    }
}

/// What `policy.json` records of a run of `cfg` on `data`.
fn meta_of(cfg: &PolicyConfig, data: &PolicyData) -> PolicyMeta {
    let mut instructions: Vec<String> = data
        .episodes
        .iter()
        .map(|e| e.meta.instruction.clone())
        .collect();
    instructions.sort();
    instructions.dedup();
    PolicyMeta {
        config: cfg.clone(),
        dims: dims_of(data),
        datasets: data.roots.clone(),
        instructions,
        binary_actions: crate::data::binary_actions(data),
    }
}

/// The policy [`train`] starts from: the seeded initial weights and the normalisation
/// statistics of the training split. `train_from(cfg, data, out, false, Some(&p), ..)` with
/// this `p` trains exactly as `train` does, so a caller can change the start (for instance the
/// last bit of every weight, to see what a change of float rounding does to the outcome).
pub fn initial_policy(cfg: &PolicyConfig, data: &PolicyData) -> Result<crate::Policy, PolicyError> {
    cfg.validate()?;
    let device = Device::Cpu;
    let (net, store) = build(cfg, dims_of(data), &device)?;
    let (train_eps, _) = split(data.episodes.len(), cfg.train.seed, cfg.train.val_fraction);
    let norm = Normalizer::fit(data, &train_eps, cfg.model.symlog);
    write_normalizer(&store, &norm)?;
    Ok(crate::Policy::from_parts(
        net,
        store,
        meta_of(cfg, data),
        norm,
    ))
}

/// Train (or with `resume`, continue) a policy on `data`, writing the run to `out`.
pub fn train(
    cfg: &PolicyConfig,
    data: &PolicyData,
    out: &Path,
    resume: bool,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, PolicyError> {
    train_from(cfg, data, out, resume, None, on_event)
}

/// [`train`], starting from the weights and the normalisation statistics of `init` (fine-tuning,
/// as DAgger retrains the pretrained policy on aggregated data) instead of a fresh
/// initialisation and statistics fitted to `data`. `init` must have the same architecture and
/// data widths as `cfg` and `data`.
pub fn train_from(
    cfg: &PolicyConfig,
    data: &PolicyData,
    out: &Path,
    resume: bool,
    init: Option<&crate::Policy>,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, PolicyError> {
    cfg.validate()?;
    std::fs::create_dir_all(out).map_err(PolicyError::io(out))?;
    let _lock = valuerl_nn::run_dir::lock_and_tidy(out)?;
    let checkpoint = if resume {
        valuerl_nn::run_dir::complete_checkpoint(out, "state.json")?
    } else {
        None
    };
    if checkpoint.is_none() {
        valuerl_nn::run_dir::start_fresh(out, "state.json", &[])?;
    }
    let identity = run_identity(cfg, data, init.is_some());
    let device = Device::Cpu;
    let dims = dims_of(data);
    let (net, mut store) = build(cfg, dims, &device)?;
    // The target network starts as an exact copy (same seed, same names).
    let (ema_net, mut ema_store) = build(cfg, dims, &device)?;
    let tr = &cfg.train;
    // The deployed weights: a Polyak average of the student (`train.average_decay`), or the
    // student itself.
    let mut average = if tr.average_decay > 0.0 {
        Some(build(cfg, dims, &device)?)
    } else {
        None
    };
    let (train_eps, val_eps) = split(data.episodes.len(), tr.seed, tr.val_fraction);
    if train_eps.is_empty() {
        return Err(PolicyError::data(
            out,
            "no training episodes after the validation split",
        ));
    }
    let norm = match init {
        Some(p) => {
            if p.meta().dims != dims {
                return Err(PolicyError::config(
                    "init",
                    format!(
                        "the initial policy has widths {:?} but the data has {:?}",
                        p.meta().dims,
                        dims
                    ),
                ));
            }
            for (name, var) in p.store().named() {
                if !store.contains(&name) {
                    return Err(PolicyError::config(
                        "init",
                        format!("the initial policy's tensor {name} is not in this architecture"),
                    ));
                }
                store.set(&name, var.as_tensor())?;
                ema_store.set(&name, var.as_tensor())?;
                if let Some((_, a)) = &average {
                    a.set(&name, var.as_tensor())?;
                }
            }
            p.normalizer().clone()
        }
        None => Normalizer::fit(data, &train_eps, cfg.model.symlog),
    };
    write_normalizer(&store, &norm)?;
    write_normalizer(&ema_store, &norm)?;
    if let Some((_, a)) = &average {
        write_normalizer(a, &norm)?;
    }
    let mut opt = AdamW::new(&store, cfg.adamw())?;
    let sched = LrSchedule {
        peak_lr: tr.lr,
        warmup_steps: tr.warmup_steps,
        decay_steps: tr.steps,
        final_lr: tr.final_lr,
    };
    let log_path = out.join("metrics.jsonl");
    let mut start = 0u64;
    if let Some(ck) = &checkpoint {
        let sp = ck.join("state.json");
        let st: State = serde_json::from_slice(&std::fs::read(&sp).map_err(PolicyError::io(&sp))?)
            .map_err(|e| PolicyError::data(&sp, e.to_string()))?;
        if let Some(run) = &st.run {
            valuerl_nn::run_dir::check_resume(run, &identity, &sp)?;
        }
        valuerl_nn::load(&mut store, &ck.join("model.safetensors"))?;
        valuerl_nn::load(&mut ema_store, &ck.join("ema.safetensors"))?;
        if let Some((_, a)) = &mut average {
            valuerl_nn::load(a, &ck.join("average.safetensors"))?;
        }
        opt.load_state(&ck.join("optimizer.safetensors"))?;
        start = st.step;
        valuerl_nn::trim_log_to_step(&log_path, start)?;
    }
    let meta = meta_of(cfg, data);
    write_atomic(
        &out.join("policy.json"),
        &serde_json::to_vec_pretty(&meta).map_err(|e| PolicyError::data(out, e.to_string()))?,
    )?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(PolicyError::io(&log_path))?;
    let mut log_line = |v: serde_json::Value| -> Result<(), PolicyError> {
        writeln!(log, "{v}").map_err(PolicyError::io(&log_path))
    };
    let vars = store.trainable_vars();
    let k = &cfg.consistency;
    let tok = |p: &[&str]| net.tokenize(p);
    let t0 = Instant::now();
    let mut last_val = None;
    let mut step = start;
    while step < tr.steps {
        let mut rng = named_rng(tr.seed, &format!("policy/train/step-{step}"));
        let samples = draw_samples(&mut rng, data, &train_eps, tr.batch_size);
        let qualities = prompt_qualities(data, &samples, cfg, &mut rng);
        let b = batch(data, &samples, &qualities, &norm, cfg, &tok, &device)?;
        // Adjacent noise levels on the descending Karras grid of the curriculum's size.
        let n = curriculum_n(k, step);
        let grid = karras_sigmas(n, k.train_sigma_min, k.sigma_max, k.rho);
        let mut s_i = Vec::with_capacity(samples.len());
        let mut s_next = Vec::with_capacity(samples.len());
        for _ in 0..samples.len() {
            let i = rng.gen_range(0..n - 1);
            s_i.push(grid[i]);
            s_next.push(grid[i + 1]);
        }
        let shape = b.actions.dims().to_vec();
        let eps = normal_tensor(&mut rng, &shape, &device, b.actions.dtype())?;
        let col = |v: &[f64]| -> Result<Tensor, PolicyError> {
            Ok(Tensor::from_vec(
                v.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                (v.len(), 1, 1),
                &device,
            )?)
        };
        let x = (&b.actions + eps.broadcast_mul(&col(&s_i)?)?)?;
        let (ctx, mask) = net.context(&b.context)?;
        let x0 = net.denoise(&x, &s_i, &ctx, &mask)?;
        let loss_act = masked_mse(&x0, &b.actions, &b.mask)?;
        let (loss, loss_cons) = if k.lambda_cons > 0.0 {
            // Euler step of the detached estimate to sigma_{i+1}, then the EMA target there.
            let x0d = x0.detach();
            let ratio: Vec<f64> = s_next.iter().zip(&s_i).map(|(a, b)| a / b).collect();
            let x_next = (&x0d + (&x - &x0d)?.broadcast_mul(&col(&ratio)?)?)?;
            let target = {
                let (ectx, emask) = ema_net.context(&b.context)?;
                ema_net.denoise(&x_next, &s_next, &ectx, &emask)?.detach()
            };
            let lc = consistency_loss(&x0, &target, &b.mask)?;
            ((&loss_act + (&lc * k.lambda_cons)?)?, Some(lc))
        } else {
            (loss_act.clone(), None)
        };
        let loss_v = f64::from(loss.to_scalar::<f32>()?);
        valuerl_nn::run_dir::ensure_finite(step + 1, "training loss", loss_v)?;
        let mut grads = loss.backward()?;
        let grad_norm = clip_grad_norm(&mut grads, &vars, tr.grad_clip)?;
        valuerl_nn::run_dir::ensure_finite(step + 1, "gradient norm", f64::from(grad_norm))?;
        let lr = sched.lr(step);
        opt.set_lr(lr);
        opt.step(&grads)?;
        ema_update(&ema_store, &store, k.ema_decay)?;
        step += 1;
        if let Some((_, a)) = &average {
            ema_update(a, &store, average_decay_at(tr.average_decay, step))?;
        }
        if step.is_multiple_of(tr.log_every.max(1)) || step == tr.steps {
            let sps = ((step - start) as f64 * tr.batch_size as f64)
                / t0.elapsed().as_secs_f64().max(1e-9);
            let lc = match &loss_cons {
                Some(t) => Some(f64::from(t.to_scalar::<f32>()?)),
                None => None,
            };
            log_line(serde_json::json!({
                "step": step, "loss": loss_v, "loss/act": f64::from(loss_act.to_scalar::<f32>()?),
                "loss/cons": lc, "lr": lr, "grad_norm": grad_norm, "n_grid": n, "samples_per_s": sps
            }))?;
        }
        let mut control = on_event(&Event::Step {
            step,
            loss: loss_v,
            lr,
        });
        if (step.is_multiple_of(tr.val_every.max(1)) || step == tr.steps) && !val_eps.is_empty() {
            let deployed = average.as_ref().map_or(&net, |(n, _)| n);
            let mse = validate(deployed, data, &val_eps, &norm, cfg, &device, step)?;
            log_line(serde_json::json!({"step": step, "val/action_mse": mse}))?;
            if on_event(&Event::Val {
                step,
                action_mse: mse,
            }) == Control::Stop
            {
                control = Control::Stop;
            }
            last_val = Some(mse);
        }
        if step.is_multiple_of(tr.checkpoint_every.max(1)) || step == tr.steps {
            ensure_finite_stores(step, &store, &ema_store, average.as_ref().map(|a| &a.1))?;
            let state = State {
                step,
                run: Some(identity.clone()),
            };
            valuerl_nn::run_dir::save_checkpoint(out, |dir| -> Result<(), PolicyError> {
                valuerl_nn::save(&store, &dir.join("model.safetensors"))?;
                valuerl_nn::save(&ema_store, &dir.join("ema.safetensors"))?;
                if let Some((_, a)) = &average {
                    valuerl_nn::save(a, &dir.join("average.safetensors"))?;
                }
                opt.save_state(&dir.join("optimizer.safetensors"))?;
                let sp = dir.join("state.json");
                write_atomic(
                    &sp,
                    &serde_json::to_vec(&state)
                        .map_err(|e| PolicyError::data(&sp, e.to_string()))?,
                )
            })?;
        }
        if tr.snapshot_every > 0 && step.is_multiple_of(tr.snapshot_every) {
            write_snapshot(
                out,
                step,
                &meta,
                &store,
                &ema_store,
                average.as_ref().map(|a| &a.1),
            )?;
        }
        if control == Control::Stop && step < tr.steps {
            return Ok(TrainOutcome {
                steps: step,
                finished: false,
                val_action_mse: last_val,
            });
        }
    }
    ensure_finite_stores(step, &store, &ema_store, average.as_ref().map(|a| &a.1))?;
    write_weights(out, &store, &ema_store, average.as_ref().map(|a| &a.1))?;
    Ok(TrainOutcome {
        steps: step,
        finished: true,
        val_action_mse: last_val,
    })
}

/// Every weight of the student, the target and the average finite at `step`.
fn ensure_finite_stores(
    step: u64,
    store: &ParamStore,
    ema: &ParamStore,
    average: Option<&ParamStore>,
) -> Result<(), PolicyError> {
    for s in [Some(store), Some(ema), average].into_iter().flatten() {
        valuerl_nn::run_dir::ensure_finite_weights(step, s)?;
    }
    Ok(())
}

/// The directory of the snapshot at `step` under run directory `out`.
pub fn snapshot_dir(out: &Path, step: u64) -> std::path::PathBuf {
    out.join("snapshots").join(format!("step-{step:06}"))
}

/// Every snapshot of run `out` (`train.snapshot_every`), by step.
pub fn snapshots(out: &Path) -> Result<Vec<(u64, std::path::PathBuf)>, PolicyError> {
    let dir = out.join("snapshots");
    let mut found = Vec::new();
    let entries = match std::fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(PolicyError::io(&dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(PolicyError::io(&dir))?;
        let name = entry.file_name();
        let step = name
            .to_str()
            .and_then(|n| n.strip_prefix("step-"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(step) = step {
            if entry.path().join("model.safetensors").exists() {
                found.push((step, entry.path()));
            }
        }
    }
    found.sort();
    Ok(found)
}

/// The decay of the weight average after `step` steps: `min(decay, (1 + step) / (10 +
/// step))`, so the first steps do not leave the initialisation in the average.
pub fn average_decay_at(decay: f64, step: u64) -> f64 {
    decay.min((1.0 + step as f64) / (10.0 + step as f64))
}

/// The weights of a policy directory: `model.safetensors` (the deployed weights: the average
/// when there is one, else the student), `ema.safetensors` (the consistency target) and, with
/// an average, `online.safetensors` (the student). `model.safetensors` goes last, so a
/// directory holding it is complete.
fn write_weights(
    dir: &Path,
    store: &ParamStore,
    ema: &ParamStore,
    average: Option<&ParamStore>,
) -> Result<(), PolicyError> {
    valuerl_nn::save(ema, &dir.join("ema.safetensors"))?;
    match average {
        Some(a) => {
            valuerl_nn::save(store, &dir.join("online.safetensors"))?;
            valuerl_nn::save(a, &dir.join("model.safetensors"))?;
        }
        None => valuerl_nn::save(store, &dir.join("model.safetensors"))?,
    }
    Ok(())
}

/// A self-contained policy directory (`policy.json` and the weights of [`write_weights`])
/// holding the weights at `step`.
fn write_snapshot(
    out: &Path,
    step: u64,
    meta: &PolicyMeta,
    store: &ParamStore,
    ema: &ParamStore,
    average: Option<&ParamStore>,
) -> Result<(), PolicyError> {
    let dir = snapshot_dir(out, step);
    std::fs::create_dir_all(&dir).map_err(PolicyError::io(&dir))?;
    write_atomic(
        &dir.join("policy.json"),
        &serde_json::to_vec_pretty(meta).map_err(|e| PolicyError::data(&dir, e.to_string()))?,
    )?;
    write_weights(&dir, store, ema, average)
}

/// One-step chunk error on a fixed set of validation frames (seeded by the run seed), with the
/// deployment prompt High for value-guided variants.
fn validate(
    net: &ConsistencyNet,
    data: &PolicyData,
    val_eps: &[usize],
    norm: &Normalizer,
    cfg: &PolicyConfig,
    device: &Device,
    step: u64,
) -> Result<f64, PolicyError> {
    let mut rng = named_rng(cfg.train.seed, "policy/val");
    let samples = draw_samples(&mut rng, data, val_eps, 256);
    let q: Vec<Option<Quality>> = samples
        .iter()
        .map(|_| cfg.variant.quality_conditioned().then_some(Quality::High))
        .collect();
    let tok = |p: &[&str]| net.tokenize(p);
    let mut total = 0.0;
    let mut count = 0.0;
    for (chunk, qs) in samples.chunks(64).zip(q.chunks(64)) {
        let b = batch(data, chunk, qs, norm, cfg, &tok, device)?;
        let mut noise = named_rng(cfg.train.seed, &format!("policy/val-noise/{step}"));
        let mse = valuerl_nn::inference(|| -> Result<f64, PolicyError> {
            let (ctx, mask) = net.context(&b.context)?;
            let x0 = sample_chunk(
                net,
                &ctx,
                &mask,
                crate::policy::Sampler::default(),
                &mut noise,
            )?;
            Ok(f64::from(
                masked_mse(&x0, &b.actions, &b.mask)?.to_scalar::<f32>()?,
            ))
        })?;
        total += mse * chunk.len() as f64;
        count += chunk.len() as f64;
    }
    Ok(total / count.max(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use valuerl_nn::Init;

    #[test]
    fn consistency_loss_is_zero_when_student_and_target_agree() {
        let d = Device::Cpu;
        let a = Tensor::from_vec(vec![0.5f32, -1.0, 2.0, 3.0], (1, 2, 2), &d).unwrap();
        let m = Tensor::ones((1, 2, 1), valuerl_nn::DType::F32, &d).unwrap();
        assert_eq!(
            consistency_loss(&a, &a, &m)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
        let b = (&a + 1.0).unwrap();
        assert_eq!(
            consistency_loss(&a, &b, &m)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            1.0
        );
        // A masked-out step does not count.
        let m = Tensor::from_vec(vec![1f32, 0.0], (1, 2, 1), &d).unwrap();
        let mut c = a.to_vec3::<f32>().unwrap();
        c[0][1] = vec![9.0, 9.0];
        let c = Tensor::new(c, &d).unwrap();
        assert_eq!(
            consistency_loss(&a, &c, &m)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
    }

    #[test]
    fn ema_update_matches_its_formula() {
        let d = Device::Cpu;
        let mut s = ParamStore::new(1, &d);
        s.var("w", &[3], Init::Const(1.0)).unwrap();
        let mut e = ParamStore::new(1, &d);
        e.var("w", &[3], Init::Const(3.0)).unwrap();
        ema_update(&e, &s, 0.95).unwrap();
        // 0.95 * 3 + 0.05 * 1 = 2.9
        for v in e.get("w").unwrap().as_tensor().to_vec1::<f32>().unwrap() {
            assert!((v - 2.9).abs() < 1e-6);
        }
    }
}
