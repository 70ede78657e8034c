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
//! The loop itself is the shared [`valuerl_nn::trainer`]; this module supplies the policy's
//! step loss, its target and average updates, validation and weights (`PolicyStage`).
//!
//! An ensemble (`model.members` M > 1) trains its members one after another, each a complete
//! one-network run directory `members/m/` of the layout above (member m's seed from
//! [`member_seed`], every member on the run's validation split), under `policy.json` of the
//! whole policy (written when every member is trained); the run directory's lock is held
//! throughout, and a resume continues the member that was interrupted after the finished
//! ones.

use crate::config::PolicyConfig;
use crate::data::{batch, draw_samples, split, Normalizer, PolicyData, Sample};
use crate::error::PolicyError;
use crate::karras::{curriculum_n, karras_sigmas};
use crate::model::ConsistencyNet;
use crate::policy::{build, sample_chunk, write_normalizer, Dims, PolicyMeta, Quality};
use rand::Rng;
use serde::Serialize;
use std::path::Path;
use valuerl_nn::trainer::{Event as TrainEvent, Fields};
use valuerl_nn::{
    named_rng, normal_tensor, AdamW, DType, Device, LoopConfig, LrSchedule, ParamStore, Stage,
    StepLoss, Tensor, Trainer,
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
    /// Member `index` of an ensemble of `members` networks starts (or resumes) training; the
    /// steps that follow count from 0 again. Not sent for a one-network policy.
    Member {
        /// Which member (from 0).
        index: usize,
        /// Members of the policy (`model.members`).
        members: usize,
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

/// Whether to go on after an event (the shared loop's).
pub use valuerl_nn::Control;

/// The outcome of [`train`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOutcome {
    /// Steps done.
    pub steps: u64,
    /// Whether every configured step is done.
    pub finished: bool,
    /// Last validation error (an ensemble's: the mean over its members).
    pub val_action_mse: Option<f64>,
}

/// The seed of ensemble member `m` of a run seeded `seed` (`model.members`): member 0 trains
/// from `seed` itself, so a one-network policy is member 0 of any ensemble of its seed, and
/// member `m > 0` from a SplitMix64 mix of `seed` and `m`.
pub fn member_seed(seed: u64, m: usize) -> u64 {
    if m == 0 {
        seed
    } else {
        valuerl_core::rng::mix64(seed ^ (m as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
    }
}

/// The run directory of ensemble member `m` under the run directory `out`.
pub fn member_dir(out: &Path, m: usize) -> std::path::PathBuf {
    out.join("members").join(m.to_string())
}

/// The one-network configuration of ensemble member `m` of `cfg`: its own seed
/// ([`member_seed`]), the run's validation split.
pub fn member_config(cfg: &PolicyConfig, m: usize) -> PolicyConfig {
    let mut c = cfg.clone();
    c.model.members = 1;
    c.train.split_seed = Some(cfg.train.split_seed());
    c.train.seed = member_seed(cfg.train.seed, m);
    c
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
    Ok(valuerl_fs::write(path, bytes)?)
}

/// Masked mean squared error. Shapes: `a, b: [n, H, A]`, `mask: [n, H, 1]` -> scalar.
pub fn masked_mse(a: &Tensor, b: &Tensor, mask: &Tensor) -> Result<Tensor, PolicyError> {
    let d = (a - b)?.sqr()?.broadcast_mul(mask)?;
    let dims = a.dims3()?.2 as f64;
    let n = (mask.sum_all()?.to_scalar::<f32>()? as f64 * dims).max(1.0);
    Ok((d.sum_all()? / n)?)
}

/// Relaxed winner-take-all action loss over `K` candidate chunks (multiple-choice learning):
/// per sample, `(1 - relax)` times the masked squared error of the nearest candidate plus
/// `relax` times the mean over all candidates, averaged over the batch. Shapes: `all [b, K,
/// H, A]`, `target [b, H, A]`, `mask [b, H, 1]` -> (scalar, each sample's winning mode).
pub fn winner_take_all(
    all: &Tensor,
    target: &Tensor,
    mask: &Tensor,
    relax: f64,
) -> Result<(Tensor, Vec<usize>), PolicyError> {
    let (b, k, _, a) = all.dims4()?;
    let d = all
        .broadcast_sub(&target.unsqueeze(1)?)?
        .sqr()?
        .broadcast_mul(&mask.unsqueeze(1)?)?;
    let per = d.sum(3)?.sum(2)?; // [b, K]
    let valid = (mask.sum(2)?.sum(1)? * a as f64)?.clamp(1.0, f64::INFINITY)?; // [b]
    let per = per.broadcast_div(&valid.unsqueeze(1)?)?;
    let rows = per.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let winners: Vec<usize> = rows
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .fold(
                    (0, f32::INFINITY),
                    |best, (i, &e)| if e < best.1 { (i, e) } else { best },
                )
                .0
        })
        .collect();
    let mut w = vec![(relax / k as f64) as f32; b * k];
    for (i, &m) in winners.iter().enumerate() {
        w[i * k + m] += (1.0 - relax) as f32;
    }
    let w = Tensor::from_vec(w, (b, k), all.device())?.to_dtype(all.dtype())?;
    let loss = (per.mul(&w)?.sum_all()? / b as f64)?;
    Ok((loss, winners))
}

/// Cross-entropy of the mode logits `[b, K]` against each sample's winning mode, averaged.
pub fn mode_cross_entropy(logits: &Tensor, winners: &[usize]) -> Result<Tensor, PolicyError> {
    let (b, k) = logits.dims2()?;
    let top = logits.max_keepdim(1)?.detach();
    let shifted = logits.broadcast_sub(&top)?;
    let lse = shifted.exp()?.sum_keepdim(1)?.log()?; // [b, 1]
    let log_p = shifted.broadcast_sub(&lse)?;
    let mut onehot = vec![0f32; b * k];
    for (i, &m) in winners.iter().enumerate() {
        onehot[i * k + m] = 1.0;
    }
    let onehot = Tensor::from_vec(onehot, (b, k), logits.device())?.to_dtype(logits.dtype())?;
    Ok((log_p.mul(&onehot)?.sum_all()?.neg()? / b as f64)?)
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
    if cfg.model.members > 1 {
        let members = (0..cfg.model.members)
            .map(|m| initial_policy(&member_config(cfg, m), data))
            .collect::<Result<Vec<_>, _>>()?;
        return crate::Policy::ensemble(meta_of(cfg, data), members);
    }
    let device = Device::Cpu;
    let (net, store) = build(cfg, dims_of(data), &device)?;
    let (train_eps, _) = split(
        data.episodes.len(),
        cfg.train.split_seed(),
        cfg.train.val_fraction,
    );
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
/// initialisation and statistics fitted to `data`. `init` must have the same architecture,
/// members and data widths as `cfg` and `data`; member m starts from `init`'s member m.
pub fn train_from(
    cfg: &PolicyConfig,
    data: &PolicyData,
    out: &Path,
    resume: bool,
    init: Option<&crate::Policy>,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, PolicyError> {
    cfg.validate()?;
    let members = cfg.model.members;
    if let Some(p) = init {
        if p.members() != members {
            return Err(PolicyError::config(
                "init",
                format!(
                    "the initial policy has {} members, model.members is {members}",
                    p.members()
                ),
            ));
        }
    }
    // A run directory holds one kind of policy: neither run may clear or bury the other.
    let ensemble_there = out.join("members").exists();
    let network_there = valuerl_nn::run_dir::holds_run(out, "state.json")?;
    if members == 1 && ensemble_there || members > 1 && network_there {
        let (now, was) = if members == 1 {
            ("one network", "an ensemble (members/)")
        } else {
            ("an ensemble", "a one-network run")
        };
        return Err(PolicyError::config(
            "model.members",
            format!(
                "{} holds {was}; this run trains {now} (--overwrite starts afresh)",
                out.display()
            ),
        ));
    }
    if members == 1 {
        return train_network(cfg, data, out, resume, init, on_event);
    }
    train_ensemble(cfg, data, out, resume, init, on_event)
}

/// The members of an ensemble one after another (module documentation), under the run
/// directory's lock.
fn train_ensemble(
    cfg: &PolicyConfig,
    data: &PolicyData,
    out: &Path,
    resume: bool,
    init: Option<&crate::Policy>,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, PolicyError> {
    let members = cfg.model.members;
    std::fs::create_dir_all(out).map_err(PolicyError::io(out))?;
    let _lock = valuerl_nn::run_dir::lock_and_tidy(out)?;
    if !resume {
        let started =
            (0..members).map(|m| valuerl_nn::run_dir::holds_run(&member_dir(out, m), "state.json"));
        for held in started {
            if held? {
                return Err(valuerl_nn::NnError::RunExists {
                    path: out.to_path_buf(),
                }
                .into());
            }
        }
        valuerl_nn::run_dir::clear(out, &[])?;
    }
    let mut outcome = TrainOutcome {
        steps: 0,
        finished: true,
        val_action_mse: None,
    };
    let mut vals = Vec::with_capacity(members);
    for m in 0..members {
        if on_event(&Event::Member { index: m, members }) == Control::Stop {
            outcome.finished = false;
            return Ok(outcome);
        }
        let start = match init {
            Some(p) => Some(p.member(m)?),
            None => None,
        };
        let dir = member_dir(out, m);
        let o = train_network(
            &member_config(cfg, m),
            data,
            &dir,
            resume,
            start.as_ref(),
            on_event,
        )?;
        outcome.steps = o.steps;
        if !o.finished {
            outcome.finished = false;
            return Ok(outcome);
        }
        vals.extend(o.val_action_mse);
    }
    if !vals.is_empty() {
        outcome.val_action_mse = Some(vals.iter().sum::<f64>() / vals.len() as f64);
    }
    // Last, so a directory with it holds every member.
    let meta = meta_of(cfg, data);
    write_atomic(
        &out.join("policy.json"),
        &serde_json::to_vec_pretty(&meta).map_err(|e| PolicyError::data(out, e.to_string()))?,
    )?;
    Ok(outcome)
}

/// One network's run in `out` ([`train_from`] with `model.members` 1).
fn train_network(
    cfg: &PolicyConfig,
    data: &PolicyData,
    out: &Path,
    resume: bool,
    init: Option<&crate::Policy>,
    on_event: &mut dyn FnMut(&Event) -> Control,
) -> Result<TrainOutcome, PolicyError> {
    let trainer = Trainer::open(out, resume, &[])?;
    let identity = run_identity(cfg, data, init.is_some());
    let device = Device::Cpu;
    let dims = dims_of(data);
    let (net, store) = build(cfg, dims, &device)?;
    // The target network starts as an exact copy (same seed, same names).
    let (ema_net, ema_store) = build(cfg, dims, &device)?;
    let tr = &cfg.train;
    // The deployed weights: a Polyak average of the student (`train.average_decay`), or the
    // student itself.
    let average = if tr.average_decay > 0.0 {
        Some(build(cfg, dims, &device)?)
    } else {
        None
    };
    let (train_eps, val_eps) = split(data.episodes.len(), tr.split_seed(), tr.val_fraction);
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
    let meta = meta_of(cfg, data);
    let config =
        serde_json::to_vec_pretty(&meta).map_err(|e| PolicyError::data(out, e.to_string()))?;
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
    let mut stage = PolicyStage {
        cfg,
        data,
        norm,
        train_eps,
        val_eps,
        net,
        store,
        ema_net,
        ema_store,
        average,
        meta,
        device,
    };
    let outcome = trainer.run(
        &schedule,
        &identity,
        ("policy.json", &config),
        &mut stage,
        &mut opt,
        &mut |e| match e {
            TrainEvent::Step { step, loss, lr, .. } => on_event(&Event::Step { step, loss, lr }),
            TrainEvent::Val(&(step, action_mse)) => on_event(&Event::Val { step, action_mse }),
        },
    )?;
    Ok(TrainOutcome {
        steps: outcome.steps,
        finished: outcome.finished,
        val_action_mse: outcome.val.map(|v| v.1),
    })
}

/// The policy's part of the shared training loop ([`valuerl_nn::trainer`]): the consistency
/// loss of the step's batch and noise, the target network's and the average's updates,
/// validation of the deployed weights, and the three stores in checkpoints, snapshots and
/// the final run.
struct PolicyStage<'a> {
    cfg: &'a PolicyConfig,
    data: &'a PolicyData,
    norm: Normalizer,
    train_eps: Vec<usize>,
    val_eps: Vec<usize>,
    /// The student.
    net: ConsistencyNet,
    store: ParamStore,
    /// The consistency target (an EMA of the student; same architecture as `net`).
    ema_net: ConsistencyNet,
    ema_store: ParamStore,
    /// The deployed weights' Polyak average of the student, with `train.average_decay`.
    average: Option<(ConsistencyNet, ParamStore)>,
    meta: PolicyMeta,
    device: Device,
}

impl Stage for PolicyStage<'_> {
    type Error = PolicyError;
    type Report = ();
    /// `(step, validation action error)`.
    type Val = (u64, f64);

    /// `L = L_act + lambda_cons L_cons` (§3.2) on the batch, noise levels and noise of step
    /// `done`, all drawn from one generator seeded by `(seed, done)`. With `model.modes > 1`,
    /// `L_act` is the relaxed winner-take-all loss over the candidates plus
    /// `mode_loss_weight` times the mode classifier's cross-entropy, and `L_cons` compares the
    /// winning candidate with the EMA target's same candidate.
    fn loss(&mut self, done: u64) -> Result<StepLoss<()>, PolicyError> {
        let (cfg, tr, k, device) = (
            self.cfg,
            &self.cfg.train,
            &self.cfg.consistency,
            &self.device,
        );
        let net = &self.net;
        let tok = |p: &[&str]| net.tokenize(p);
        let mut rng = named_rng(tr.seed, &format!("policy/train/step-{done}"));
        let samples = draw_samples(&mut rng, self.data, &self.train_eps, tr.batch_size);
        let qualities = prompt_qualities(self.data, &samples, cfg, &mut rng);
        let b = batch(
            self.data, &samples, &qualities, &self.norm, cfg, &tok, device,
        )?;
        // Adjacent noise levels on the descending Karras grid of the curriculum's size.
        let n = curriculum_n(k, done);
        let grid = karras_sigmas(n, k.train_sigma_min, k.sigma_max, k.rho);
        let mut s_i = Vec::with_capacity(samples.len());
        let mut s_next = Vec::with_capacity(samples.len());
        for _ in 0..samples.len() {
            let i = rng.gen_range(0..n - 1);
            s_i.push(grid[i]);
            s_next.push(grid[i + 1]);
        }
        let shape = b.actions.dims().to_vec();
        let eps = normal_tensor(&mut rng, &shape, device, b.actions.dtype())?;
        let col = |v: &[f64]| -> Result<Tensor, PolicyError> {
            Ok(Tensor::from_vec(
                v.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                (v.len(), 1, 1),
                device,
            )?)
        };
        let x = (&b.actions + eps.broadcast_mul(&col(&s_i)?)?)?;
        let (ctx, mask) = net.context(&b.context)?;
        let all = net.denoise_modes(&x, &s_i, &ctx, &mask)?;
        let (x0, loss_act, winners, loss_mode) = if cfg.model.modes > 1 {
            let (loss_act, winners) =
                winner_take_all(&all, &b.actions, &b.mask, cfg.model.mode_relax)?;
            let x0 = crate::model::pick_modes(&all, Some(&winners))?;
            let logits = net
                .mode_logits(&ctx, &mask)?
                .ok_or_else(|| PolicyError::config("model.modes", "no mode head"))?;
            let ce = mode_cross_entropy(&logits, &winners)?;
            (x0, loss_act, Some(winners), Some(ce))
        } else {
            let x0 = all.squeeze(1)?;
            let l = masked_mse(&x0, &b.actions, &b.mask)?;
            (x0, l, None, None)
        };
        let supervised = match &loss_mode {
            Some(ce) => (&loss_act + (ce * cfg.model.mode_loss_weight)?)?,
            None => loss_act.clone(),
        };
        let (loss, loss_cons) = if k.lambda_cons > 0.0 {
            // Euler step of the detached estimate to sigma_{i+1}, then the EMA target there.
            let x0d = x0.detach();
            let ratio: Vec<f64> = s_next.iter().zip(&s_i).map(|(a, b)| a / b).collect();
            let x_next = (&x0d + (&x - &x0d)?.broadcast_mul(&col(&ratio)?)?)?;
            let target = {
                let (ectx, emask) = self.ema_net.context(&b.context)?;
                self.ema_net
                    .denoise(&x_next, &s_next, &ectx, &emask, winners.as_deref())?
                    .detach()
            };
            let lc = consistency_loss(&x0, &target, &b.mask)?;
            ((&supervised + (&lc * k.lambda_cons)?)?, Some(lc))
        } else {
            (supervised, None)
        };
        let value = f64::from(loss.to_scalar::<f32>()?);
        let lc = match &loss_cons {
            Some(t) => Some(f64::from(t.to_scalar::<f32>()?)),
            None => None,
        };
        let mut fields = Fields::new();
        fields.insert("loss".into(), value.into());
        fields.insert(
            "loss/act".into(),
            f64::from(loss_act.to_scalar::<f32>()?).into(),
        );
        fields.insert("loss/cons".into(), serde_json::json!(lc));
        fields.insert("n_grid".into(), n.into());
        if let Some(ce) = &loss_mode {
            fields.insert("loss/mode".into(), f64::from(ce.to_scalar::<f32>()?).into());
        }
        Ok(StepLoss {
            loss,
            value,
            fields,
            report: (),
        })
    }

    /// The target network's EMA, then the deployed average (its decay warming up with the
    /// steps done).
    fn after_update(&mut self, done: u64) -> Result<(), PolicyError> {
        ema_update(&self.ema_store, &self.store, self.cfg.consistency.ema_decay)?;
        if let Some((_, a)) = &self.average {
            ema_update(
                a,
                &self.store,
                average_decay_at(self.cfg.train.average_decay, done),
            )?;
        }
        Ok(())
    }

    fn validate(&mut self, done: u64) -> Result<Option<((u64, f64), Fields)>, PolicyError> {
        if self.val_eps.is_empty() {
            return Ok(None);
        }
        let deployed = self.average.as_ref().map_or(&self.net, |(n, _)| n);
        let mse = validate(
            deployed,
            self.data,
            &self.val_eps,
            &self.norm,
            self.cfg,
            &self.device,
            done,
        )?;
        let mut fields = Fields::new();
        fields.insert("val/action_mse".into(), mse.into());
        Ok(Some(((done, mse), fields)))
    }

    fn stores(&self) -> Vec<&ParamStore> {
        let mut stores = vec![&self.store, &self.ema_store];
        stores.extend(self.average.as_ref().map(|a| &a.1));
        stores
    }

    fn save_checkpoint(&self, dir: &Path) -> Result<(), PolicyError> {
        valuerl_nn::save(&self.store, &dir.join("model.safetensors"))?;
        valuerl_nn::save(&self.ema_store, &dir.join("ema.safetensors"))?;
        if let Some((_, a)) = &self.average {
            valuerl_nn::save(a, &dir.join("average.safetensors"))?;
        }
        Ok(())
    }

    fn load_checkpoint(&mut self, dir: &Path) -> Result<(), PolicyError> {
        valuerl_nn::load(&mut self.store, &dir.join("model.safetensors"))?;
        valuerl_nn::load(&mut self.ema_store, &dir.join("ema.safetensors"))?;
        if let Some((_, a)) = &mut self.average {
            valuerl_nn::load(a, &dir.join("average.safetensors"))?;
        }
        Ok(())
    }

    /// A self-contained snapshot every `train.snapshot_every` steps.
    fn after_step(&mut self, out: &Path, done: u64) -> Result<(), PolicyError> {
        let every = self.cfg.train.snapshot_every;
        if every > 0 && done.is_multiple_of(every) {
            write_snapshot(
                out,
                done,
                &self.meta,
                &self.store,
                &self.ema_store,
                self.average.as_ref().map(|a| &a.1),
            )?;
        }
        Ok(())
    }

    fn save_final(&self, out: &Path) -> Result<(), PolicyError> {
        write_weights(
            out,
            &self.store,
            &self.ema_store,
            self.average.as_ref().map(|a| &a.1),
        )
    }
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
                crate::policy::ModeChoice::default(),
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
    fn winner_take_all_trains_the_nearest_candidate() {
        let d = Device::Cpu;
        // Two samples, three candidates of one step of two actions each.
        let all = Tensor::from_vec(
            vec![
                1f32, 1.0, 0.0, 0.0, 5.0, 5.0, // sample 0: candidate 1 matches its target
                0.0, 0.0, 2.0, 2.0, -1.0, -1.0, // sample 1: candidate 2 is nearest
            ],
            (2, 3, 1, 2),
            &d,
        )
        .unwrap();
        let target = Tensor::from_vec(vec![0f32, 0.0, -1.0, -2.0], (2, 1, 2), &d).unwrap();
        let mask = Tensor::ones((2, 1, 1), DType::F32, &d).unwrap();
        let (loss, winners) = winner_take_all(&all, &target, &mask, 0.3).unwrap();
        assert_eq!(winners, vec![1, 2]);
        // Per-candidate mean squared errors: sample 0 [1, 0, 25], sample 1 [2.5, 12.5, 0.5].
        let want = (0.7 * 0.0
            + 0.3 * (1.0 + 0.0 + 25.0) / 3.0
            + 0.7 * 0.5
            + 0.3 * (2.5 + 12.5 + 0.5) / 3.0)
            / 2.0;
        let got = f64::from(loss.to_scalar::<f32>().unwrap());
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // A masked-out step counts for nothing.
        let half = Tensor::from_vec(vec![1f32, 0.0], (2, 1, 1), &d).unwrap();
        let (masked, _) = winner_take_all(&all, &target, &half, 0.0).unwrap();
        assert!(masked.to_scalar::<f32>().unwrap().abs() < 1e-6);
    }

    #[test]
    fn mode_cross_entropy_is_the_negative_log_softmax_of_the_winner() {
        let d = Device::Cpu;
        let logits = Tensor::from_vec(vec![1f32, 2.0, 3.0, 0.0, 0.0, 0.0], (2, 3), &d).unwrap();
        let ce = mode_cross_entropy(&logits, &[2, 0]).unwrap();
        let lse0 = (1f64.exp() + 2f64.exp() + 3f64.exp()).ln();
        let want = ((lse0 - 3.0) + 3f64.ln()) / 2.0;
        let got = f64::from(ce.to_scalar::<f32>().unwrap());
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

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
