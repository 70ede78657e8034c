//! Using a trained policy: LeRobot-style `reset()`, `select_action(obs)` with an action
//! queue (receding horizon) and `predict_action_chunk(obs)`; one-step consistency sampling
//! (§3.2: `x ~ N(0, sigma_max^2 I)`, one network call), optional k-step chaining, and DDIM
//! over the same network for the comparison. An ensemble's chunk comes from one member,
//! drawn per chunk.

use crate::config::PolicyConfig;
use crate::data::{prompt_slot, push_chw, Normalizer, ZScore};
use crate::error::PolicyError;
use crate::karras::{euler_step, karras_sigmas};
use crate::model::{ConsistencyNet, ContextInputs};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use valuerl_core::{ActionChunk, Agent, Env, Observation, StepInfo};
use valuerl_nn::{normal_tensor, ChaCha8Rng, DType, Device, Init, ParamStore, Tensor};

pub use crate::prompt::{parse_quality, prompt, quality_of_label, Quality};

/// How a chunk is sampled from the network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Sampler {
    /// Consistency sampling: one call at `sigma_max`; `steps > 1` chains further calls at
    /// decreasing noise levels of the Karras grid, re-noising the estimate each time.
    Consistency {
        /// Network calls (1 = the paper's one-step generation).
        steps: usize,
    },
    /// Deterministic DDIM (Euler steps of the probability-flow ODE) on a Karras grid of
    /// `steps` levels from `sigma_max` to `sigma_min`, one call per level.
    Ddim {
        /// Network calls.
        steps: usize,
    },
}

impl Default for Sampler {
    fn default() -> Self {
        Sampler::Consistency { steps: 1 }
    }
}

impl std::str::FromStr for Sampler {
    type Err = PolicyError;
    /// `consistency`, `consistency:K`, `ddim:K`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (kind, n) = s.split_once(':').unwrap_or((s, "1"));
        let steps: usize = n.parse().ok().filter(|&k| k >= 1).ok_or_else(|| {
            PolicyError::config(
                "sampler",
                format!("{s:?}: steps must be a positive integer"),
            )
        })?;
        match kind {
            "consistency" => Ok(Sampler::Consistency { steps }),
            "ddim" => Ok(Sampler::Ddim { steps }),
            _ => Err(PolicyError::config(
                "sampler",
                format!("{s:?} (expected consistency[:K] or ddim:K)"),
            )),
        }
    }
}

impl std::fmt::Display for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Sampler::Consistency { steps } => write!(f, "consistency:{steps}"),
            Sampler::Ddim { steps } => write!(f, "ddim:{steps}"),
        }
    }
}

/// How a policy with several action modes (`model.modes > 1`) picks the candidate chunk it
/// executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModeChoice {
    /// Draw a candidate from the mode classifier's distribution (the operators' frequencies).
    #[default]
    Sample,
    /// Take the classifier's most probable candidate (no draw from the noise generator).
    Argmax,
}

impl std::str::FromStr for ModeChoice {
    type Err = PolicyError;
    /// `sample` or `argmax`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "sample" => Ok(ModeChoice::Sample),
            "argmax" => Ok(ModeChoice::Argmax),
            _ => Err(PolicyError::config(
                "mode choice",
                format!("{s:?} (expected sample or argmax)"),
            )),
        }
    }
}

impl std::fmt::Display for ModeChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ModeChoice::Sample => "sample",
            ModeChoice::Argmax => "argmax",
        })
    }
}

/// Widths of the data a policy is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Action width.
    pub action: usize,
    /// Robot-state width.
    pub state: usize,
    /// Object-state width.
    pub env: usize,
    /// Camera views.
    pub views: usize,
}

/// Everything saved beside the weights (`policy.json` in a run directory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    /// The resolved configuration (cameras filled in).
    pub config: PolicyConfig,
    /// Data widths.
    pub dims: Dims,
    /// Training datasets.
    pub datasets: Vec<PathBuf>,
    /// Instruction of each training task.
    pub instructions: Vec<String>,
    /// Two-valued action dimensions of the training data, snapped at inference (absent in
    /// checkpoints written before they were recorded: nothing is snapped).
    #[serde(default)]
    pub binary_actions: Vec<crate::data::BinaryAction>,
}

impl PolicyMeta {
    /// The metadata of the run directory `dir` (its `policy.json`), without the weights.
    pub fn read(dir: &Path) -> Result<PolicyMeta, PolicyError> {
        let path = dir.join("policy.json");
        let text = std::fs::read_to_string(&path).map_err(PolicyError::io(&path))?;
        serde_json::from_str(&text).map_err(|e| PolicyError::data(&path, e.to_string()))
    }
}

/// The network plus its normalisation buffers (frozen parameters under `normalizer.*`, so
/// a checkpoint carries them, as LeRobot's policies do).
pub fn build(
    cfg: &PolicyConfig,
    dims: Dims,
    device: &Device,
) -> Result<(ConsistencyNet, ParamStore), PolicyError> {
    let mut store = ParamStore::new(cfg.train.seed, device);
    let net = ConsistencyNet::new(
        store.pp("policy"),
        cfg,
        dims.action,
        dims.state,
        dims.env,
        dims.views,
    )?;
    for (name, d) in [
        ("state", dims.state),
        ("environment_state", dims.env),
        ("action", dims.action),
    ] {
        store.var(&format!("normalizer.{name}.mean"), &[d], Init::Zeros)?;
        store.var(&format!("normalizer.{name}.std"), &[d], Init::Ones)?;
    }
    store.freeze("normalizer");
    Ok((net, store))
}

/// Store the normalisation statistics in the frozen `normalizer.*` parameters.
pub fn write_normalizer(store: &ParamStore, n: &Normalizer) -> Result<(), PolicyError> {
    for (name, z) in [
        ("state", &n.state),
        ("environment_state", &n.environment_state),
        ("action", &n.action),
    ] {
        let d = z.mean.len();
        store.set(
            &format!("normalizer.{name}.mean"),
            &Tensor::from_vec(z.mean.clone(), d, store.device())?,
        )?;
        store.set(
            &format!("normalizer.{name}.std"),
            &Tensor::from_vec(z.std.clone(), d, store.device())?,
        )?;
    }
    Ok(())
}

/// Read the statistics back (the checkpoint stores no [`ZScore::symlog`] flag: it comes
/// from the model configuration, [`crate::config::PolicyModelConfig::symlog`]).
pub fn read_normalizer(store: &ParamStore) -> Result<Normalizer, PolicyError> {
    let get = |name: &str| -> Result<Vec<f32>, PolicyError> {
        let v = store
            .get(name)
            .ok_or_else(|| PolicyError::config("checkpoint", format!("missing {name}")))?;
        Ok(v.as_tensor().to_dtype(DType::F32)?.to_vec1::<f32>()?)
    };
    let z = |name: &str| -> Result<ZScore, PolicyError> {
        Ok(ZScore {
            mean: get(&format!("normalizer.{name}.mean"))?,
            std: get(&format!("normalizer.{name}.std"))?,
            symlog: false,
        })
    };
    Ok(Normalizer {
        state: z("state")?,
        environment_state: z("environment_state")?,
        action: z("action")?,
    })
}

/// One action mode per sample from the network's mode distribution (`model.modes > 1`):
/// drawn from it, or its most probable mode (first on ties), as `choice` says; `None`, and
/// no draw from `rng`, with one mode or with [`ModeChoice::Argmax`].
pub fn sample_modes(
    net: &ConsistencyNet,
    context: &Tensor,
    mask: &Tensor,
    choice: ModeChoice,
    rng: &mut ChaCha8Rng,
) -> Result<Option<Vec<usize>>, PolicyError> {
    match net.mode_logits(context, mask)? {
        Some(logits) => Ok(Some(modes_from_logits(&logits, choice, rng)?)),
        None => Ok(None),
    }
}

/// One mode per row of `logits` `[b, K]`, as `choice` says (see [`sample_modes`]).
pub fn modes_from_logits(
    logits: &Tensor,
    choice: ModeChoice,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<usize>, PolicyError> {
    let rows = logits.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut modes = Vec::with_capacity(rows.len());
    for row in rows {
        let top = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if choice == ModeChoice::Argmax {
            modes.push(row.iter().position(|&l| l == top).unwrap_or(0));
            continue;
        }
        let p: Vec<f64> = row.iter().map(|&l| f64::from(l - top).exp()).collect();
        let total: f64 = p.iter().sum();
        let mut u = rng.gen::<f64>() * total;
        let mut pick = p.len() - 1;
        for (i, &pi) in p.iter().enumerate() {
            if u < pi {
                pick = i;
                break;
            }
            u -= pi;
        }
        modes.push(pick);
    }
    Ok(modes)
}

/// Sample clean normalised chunks `[b, H, A]` for a computed context (with several action
/// modes, each sample's mode is chosen first, as `choice` says, then denoised like a single
/// chunk).
pub fn sample_chunk(
    net: &ConsistencyNet,
    context: &Tensor,
    mask: &Tensor,
    sampler: Sampler,
    choice: ModeChoice,
    rng: &mut ChaCha8Rng,
) -> Result<Tensor, PolicyError> {
    let modes = sample_modes(net, context, mask, choice, rng)?;
    denoise_chunk(net, context, mask, sampler, modes.as_deref(), rng)
}

/// Classifier-free guidance with weight `w` between a conditional and an unconditional
/// context (`[conditional, unconditional]`, each `(context, mask)`): with several action
/// modes the mode is drawn once, from the guided logits `l_u + w (l_c - l_u)` (guidance of a
/// discrete choice, `p_c^w p_u^(1-w)` renormalised), and both chunks are denoised under it
/// from the same noise, so the chunk `x_u + w (x_c - x_u)` extrapolates along one operator's
/// move rather than between two. `w = 0` is the unconditional policy's own sample.
pub fn guided_chunk(
    net: &ConsistencyNet,
    contexts: [(&Tensor, &Tensor); 2],
    w: f64,
    sampler: Sampler,
    choice: ModeChoice,
    rng: &mut ChaCha8Rng,
) -> Result<Tensor, PolicyError> {
    let [(cc, mc), (cu, mu)] = contexts;
    let modes = match (net.mode_logits(cc, mc)?, net.mode_logits(cu, mu)?) {
        (Some(lc), Some(lu)) => {
            let guided = (&lu + ((&lc - &lu)? * w)?)?;
            Some(modes_from_logits(&guided, choice, rng)?)
        }
        _ => None,
    };
    let mut same_noise = rng.clone();
    let conditional = denoise_chunk(net, cc, mc, sampler, modes.as_deref(), rng)?;
    let base = denoise_chunk(net, cu, mu, sampler, modes.as_deref(), &mut same_noise)?;
    Ok((&base + ((&conditional - &base)? * w)?)?)
}

/// Denoise clean normalised chunks `[b, H, A]` for a computed context under given action
/// modes (`None` with one mode): the sampler's noise is drawn from `rng`.
pub fn denoise_chunk(
    net: &ConsistencyNet,
    context: &Tensor,
    mask: &Tensor,
    sampler: Sampler,
    modes: Option<&[usize]>,
    rng: &mut ChaCha8Rng,
) -> Result<Tensor, PolicyError> {
    let k = &net.config().consistency;
    let b = context.dims3()?.0;
    let shape = [b, net.config().model.horizon, net.action_dim()];
    let device = context.device();
    let dtype = context.dtype();
    let noise = |rng: &mut ChaCha8Rng| normal_tensor(rng, &shape, device, dtype);
    match sampler {
        Sampler::Consistency { steps } => {
            let x = (noise(rng)? * k.sigma_max)?;
            let mut x0 = net.denoise(&x, &vec![k.sigma_max; b], context, mask, modes)?;
            if steps > 1 {
                // Multistep consistency sampling (Song et al. 2023, alg. 1) on the Karras grid.
                let grid = karras_sigmas(steps + 1, k.sigma_min, k.sigma_max, k.rho);
                for &s in &grid[1..steps] {
                    let std = (s * s - k.sigma_min * k.sigma_min).max(0.0).sqrt();
                    let x = (&x0 + (noise(rng)? * std)?)?;
                    x0 = net.denoise(&x, &vec![s; b], context, mask, modes)?;
                }
            }
            Ok(x0)
        }
        Sampler::Ddim { steps } => {
            let grid = karras_sigmas(steps, k.sigma_min, k.sigma_max, k.rho);
            let mut x = (noise(rng)? * k.sigma_max)?;
            let mut x0 = x.clone();
            for (i, &s) in grid.iter().enumerate() {
                x0 = net.denoise(&x, &vec![s; b], context, mask, modes)?;
                let next = grid.get(i + 1).copied().unwrap_or(0.0);
                let xv = x.flatten_all()?.to_vec1::<f32>()?;
                let cv = x0.flatten_all()?.to_vec1::<f32>()?;
                x = Tensor::from_vec(euler_step(&xv, &cv, s, next), &shape, device)?;
            }
            Ok(x0)
        }
    }
}

/// The frozen policy's computation for one observation (batch 1, normalised units).
#[derive(Debug, Clone)]
pub struct BaseOutput {
    /// Context tokens `[1, T, width]` of member 0 (an ensemble's reference network, whose
    /// context a residual adapter reads whichever member drew the chunk).
    pub context: Tensor,
    /// Context mask `[1, T]` (1 = token).
    pub mask: Tensor,
    /// Normalised robot state `[1, S]`.
    pub state: Tensor,
    /// Normalised action chunk `[1, H, A]` of the member drawn for this chunk.
    pub chunk: Tensor,
}

/// One network of a policy (an ensemble has `model.members` of them).
#[derive(Debug, Clone)]
struct Member {
    net: ConsistencyNet,
    store: std::sync::Arc<ParamStore>,
    /// The member's own `policy.json` (its seed; the run's for a one-network policy).
    meta: PolicyMeta,
    /// The encoding of the last prompt (the prompt is the same every step of an episode).
    prompt_cache: Option<(String, Tensor, Tensor)>,
}

/// A trained policy ready to act (see the module documentation).
///
/// With `model.members` M > 1 the policy is an ensemble: every chunk comes from one member
/// drawn uniformly at random (from its own seeded generator), so a chunk costs one network
/// call; the members share the normalisation statistics (one validation split).
///
/// Latency: the tensor backend runs CPU kernels through rayon, so on a latency-critical path
/// call the policy from a rayon worker (`rayon::ThreadPool::install`); called from a thread
/// outside any pool, every op pays a thread hand-off (measured: 3.8 ms instead of 1.2 ms per
/// one-step chunk on one core, see BENCHMARKS.md).
#[derive(Debug, Clone)]
pub struct Policy {
    /// The networks, member 0 first (never empty).
    members: Vec<Member>,
    meta: PolicyMeta,
    norm: Normalizer,
    /// Sampler used by [`Policy::predict_action_chunk`].
    pub sampler: Sampler,
    /// Quality prompt asked for at deployment (always High in the paper).
    pub quality: Quality,
    /// Classifier-free guidance weight `w` over the quality prompt (Ho & Salimans 2022; as a
    /// policy-improvement operator, Frans et al. 2025): a value-guided policy's chunk becomes
    /// `x_Medium + w (x_quality - x_Medium)`, both sampled from the same noise (and, with
    /// several action modes, under one mode drawn from the guided mode logits:
    /// [`guided_chunk`]), Medium being the prompt that quality dropout trains as the
    /// unconditional one. `1` (the default) is
    /// the paper's plain conditioning, one network call; any other `w` costs a second call. Ignored
    /// by policies without a quality prompt.
    pub guidance: f64,
    /// How a policy with several action modes picks its candidate chunk ([`ModeChoice`]);
    /// ignored with one mode.
    pub mode_choice: ModeChoice,
    queue: VecDeque<Vec<f32>>,
    rng: ChaCha8Rng,
    /// Draws the member of each chunk (unused with one member).
    member_rng: ChaCha8Rng,
    device: Device,
}

/// One network's run directory as a policy: its metadata and the deployed weights (the final
/// ones, else the last checkpoint's, its weight average when the run keeps one).
fn load_network(dir: &Path) -> Result<Policy, PolicyError> {
    let meta = PolicyMeta::read(dir)?;
    let device = Device::Cpu;
    let (net, mut store) = build(&meta.config, meta.dims, &device)?;
    let final_path = dir.join("model.safetensors");
    let average = dir.join("checkpoint/average.safetensors");
    let path = if final_path.exists() {
        final_path
    } else if meta.config.train.average_decay > 0.0 && average.exists() {
        average
    } else {
        dir.join("checkpoint/model.safetensors")
    };
    valuerl_nn::load(&mut store, &path)?;
    let norm = read_normalizer(&store)?;
    Ok(Policy::from_parts(net, store, meta, norm))
}

impl Policy {
    /// Load from a run directory (`policy.json` + `model.safetensors`, or the latest
    /// checkpoint of an unfinished run; an ensemble's members from `members/m/`).
    pub fn load(dir: &Path) -> Result<Policy, PolicyError> {
        let meta = PolicyMeta::read(dir)?;
        let m = meta.config.model.members;
        if m <= 1 {
            return load_network(dir);
        }
        if m > crate::config::MAX_MEMBERS {
            return Err(PolicyError::data(
                dir.join("policy.json"),
                format!(
                    "config.model.members is {m}, at most {}",
                    crate::config::MAX_MEMBERS
                ),
            ));
        }
        let members = (0..m)
            .map(|k| load_network(&crate::train::member_dir(dir, k)))
            .collect::<Result<Vec<_>, _>>()?;
        Policy::ensemble(meta, members)
    }

    /// A policy from its parts (used by training and tests); the normaliser's symlog flags
    /// are set from the model configuration.
    pub fn from_parts(
        net: ConsistencyNet,
        store: ParamStore,
        meta: PolicyMeta,
        mut norm: Normalizer,
    ) -> Policy {
        norm.environment_state.symlog = meta.config.model.symlog;
        norm.action.symlog = meta.config.model.symlog;
        let device = store.device().clone();
        Policy {
            members: vec![Member {
                net,
                store: std::sync::Arc::new(store),
                meta: meta.clone(),
                prompt_cache: None,
            }],
            meta,
            norm,
            sampler: Sampler::default(),
            quality: Quality::High,
            guidance: 1.0,
            mode_choice: ModeChoice::default(),
            queue: VecDeque::new(),
            rng: valuerl_nn::named_rng(0, "policy/noise"),
            member_rng: valuerl_nn::named_rng(0, "policy/member"),
            device,
        }
    }

    /// The ensemble of one-network `members` (member 0 first) under `meta` (whose
    /// `model.members` is their number): each must have `meta`'s data widths and the same
    /// normalisation statistics as member 0.
    pub fn ensemble(meta: PolicyMeta, mut members: Vec<Policy>) -> Result<Policy, PolicyError> {
        if members.len() != meta.config.model.members || members.is_empty() {
            return Err(PolicyError::config(
                "model.members",
                format!(
                    "{} member networks for model.members = {}",
                    members.len(),
                    meta.config.model.members
                ),
            ));
        }
        let mut nets = Vec::with_capacity(members.len());
        for (k, p) in members.iter().enumerate() {
            if p.members.len() != 1 || p.meta.dims != meta.dims {
                return Err(PolicyError::config(
                    "model.members",
                    format!("member {k} is not one network of the policy's data widths"),
                ));
            }
            if p.norm != members[0].norm {
                return Err(PolicyError::config(
                    "model.members",
                    format!(
                        "member {k} has other normalisation statistics than member 0 \
                         (the members of an ensemble share one validation split)"
                    ),
                ));
            }
            nets.extend(p.members.iter().cloned());
        }
        let mut policy = members.swap_remove(0);
        policy.members = nets;
        policy.meta = meta;
        Ok(policy)
    }

    /// Training metadata.
    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    /// The networks of the policy (`model.members`; 1 for the paper's single network).
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// Member `k` as a one-network policy of its own (its seed's metadata, the same
    /// normalisation and settings).
    pub fn member(&self, k: usize) -> Result<Policy, PolicyError> {
        let Some(m) = self.members.get(k) else {
            return Err(PolicyError::config(
                "model.members",
                format!("no member {k} in a policy of {}", self.members.len()),
            ));
        };
        let mut p = self.clone();
        p.members = vec![m.clone()];
        p.meta = m.meta.clone();
        Ok(p)
    }

    /// The network (member 0's).
    pub fn net(&self) -> &ConsistencyNet {
        &self.members[0].net
    }

    /// The parameters (member 0's).
    pub fn store(&self) -> &ParamStore {
        &self.members[0].store
    }

    /// Every member's parameters, member 0 first.
    pub fn stores(&self) -> impl Iterator<Item = &ParamStore> {
        self.members.iter().map(|m| m.store.as_ref())
    }

    /// Normalisation statistics.
    pub fn normalizer(&self) -> &Normalizer {
        &self.norm
    }

    /// Clear the action queue and reseed the sampling noise and the draw of ensemble members
    /// (call at every episode start).
    pub fn reset(&mut self, seed: u64) {
        self.queue.clear();
        self.rng = valuerl_nn::named_rng(seed, "policy/noise");
        self.member_rng = valuerl_nn::named_rng(seed, "policy/member");
    }

    /// The prompt the policy is conditioned on for `instruction`.
    pub fn prompt_for(&self, instruction: &str, quality: Quality) -> String {
        prompt(
            instruction,
            self.meta
                .config
                .variant
                .quality_conditioned()
                .then_some(quality),
        )
    }

    /// The context inputs of one observation.
    pub fn context_inputs(
        &self,
        obs: &Observation,
        instruction: &str,
        quality: Quality,
    ) -> Result<ContextInputs, PolicyError> {
        let d = self.meta.dims;
        let m = &self.meta.config.model;
        if obs.state.len() != d.state {
            return Err(PolicyError::Observation(format!(
                "state has {} values, the policy expects {}",
                obs.state.len(),
                d.state
            )));
        }
        if obs.state.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::Observation(
                "state contains NaN or infinity".into(),
            ));
        }
        let state = Tensor::from_vec(
            self.norm.state.normalize(&obs.state),
            (1, d.state),
            &self.device,
        )?;
        let environment_state = if m.use_environment_state {
            if obs.environment_state.len() != d.env
                || obs.environment_state.iter().any(|v| !v.is_finite())
            {
                return Err(PolicyError::Observation(format!(
                    "environment_state has {} values (finite ones expected), the policy expects {}",
                    obs.environment_state.len(),
                    d.env
                )));
            }
            Some(Tensor::from_vec(
                self.norm
                    .environment_state
                    .normalize(&obs.environment_state),
                (1, d.env),
                &self.device,
            )?)
        } else {
            None
        };
        let images = if m.use_images {
            let s = m.vit.image_size;
            if obs.images.len() != d.views {
                return Err(PolicyError::Observation(format!(
                    "{} images, the policy expects {} views ({:?})",
                    obs.images.len(),
                    d.views,
                    m.cameras
                )));
            }
            let mut v = Vec::with_capacity(d.views * 3 * s * s);
            for img in &obs.images {
                if img.width as usize != s || img.height as usize != s {
                    return Err(PolicyError::Observation(format!(
                        "image is {}x{}, the policy expects {s}x{s}",
                        img.width, img.height
                    )));
                }
                push_chw(&mut v, &img.rgb, s);
            }
            Some(Tensor::from_vec(v, (1, d.views, 3, s, s), &self.device)?)
        } else {
            None
        };
        // The prompt, then under `model.quality_picks_mode` the bare instruction (when it
        // differs); the prompt cache of `base_output` is keyed by the prompt, which contains
        // the instruction.
        let mut prompts = Vec::with_capacity(2);
        let prompt_index = prompt_slot(&mut prompts, self.prompt_for(instruction, quality));
        let instruction_index = if self.meta.config.quality_picks_mode() {
            prompt_slot(&mut prompts, prompt(instruction, None))
        } else {
            prompt_index
        };
        let refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
        let (prompt_ids, prompt_mask) = self.net().tokenize(&refs)?;
        Ok(ContextInputs {
            state,
            environment_state,
            images,
            prompt_ids,
            prompt_mask,
            prompt_index: Tensor::from_vec(vec![prompt_index], 1, &self.device)?,
            instruction_index: Tensor::from_vec(vec![instruction_index], 1, &self.device)?,
        })
    }

    /// The context, the normalised state and a sampled normalised chunk for `obs` (what a
    /// residual adapter on this frozen policy reads, paper §3.3), under [`Policy::sampler`]
    /// and the prompt [`Policy::quality`]; an ensemble draws the chunk's member first and
    /// returns member 0's context (see [`BaseOutput`]).
    pub fn base_output(
        &mut self,
        obs: &Observation,
        instruction: &str,
    ) -> Result<BaseOutput, PolicyError> {
        self.sample(obs, instruction, true)
    }

    /// The member drawn for the next chunk (0 with one member, without a draw).
    fn draw_member(&mut self) -> usize {
        match self.members.len() {
            1 => 0,
            n => self.member_rng.gen_range(0..n),
        }
    }

    /// The encoded prompt of member `k` for the inputs `x` (cached per member).
    fn encoded_prompt(
        &mut self,
        k: usize,
        x: &ContextInputs,
        prompt: &str,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let m = &mut self.members[k];
        if let Some((p, t, mask)) = &m.prompt_cache {
            if p == prompt {
                return Ok((t.clone(), mask.clone()));
            }
        }
        let net = &m.net;
        let (t, mask) =
            valuerl_nn::inference(|| net.encode_prompts(&x.prompt_ids, &x.prompt_mask))?;
        m.prompt_cache = Some((prompt.to_string(), t.clone(), mask.clone()));
        Ok((t, mask))
    }

    /// [`Policy::base_output`]; with `reference_context` false an ensemble's context is the
    /// drawing member's (no second context for a plain rollout).
    fn sample(
        &mut self,
        obs: &Observation,
        instruction: &str,
        reference_context: bool,
    ) -> Result<BaseOutput, PolicyError> {
        let x = self.context_inputs(obs, instruction, self.quality)?;
        let p = self.prompt_for(instruction, self.quality);
        let k = self.draw_member();
        let (text, text_mask) = self.encoded_prompt(k, &x, &p)?;
        let reference = if reference_context && k != 0 {
            Some(self.encoded_prompt(0, &x, &p)?)
        } else {
            None
        };
        let sampler = self.sampler;
        let choice = self.mode_choice;
        let guided = self.guidance != 1.0
            && self.quality != Quality::Medium
            && self.meta.config.variant.quality_conditioned();
        let unconditional = if guided {
            Some(self.context_inputs(obs, instruction, Quality::Medium)?)
        } else {
            None
        };
        let w = self.guidance;
        let net = &self.members[k].net;
        let net0 = &self.members[0].net;
        let rng = &mut self.rng;
        valuerl_nn::inference(|| -> Result<BaseOutput, PolicyError> {
            let (context, mask) = net.context_with_prompts(&x, &text, &text_mask)?;
            let chunk = match &unconditional {
                None => sample_chunk(net, &context, &mask, sampler, choice, rng)?,
                Some(xu) => {
                    let (cu, mu) = net.context(xu)?;
                    guided_chunk(
                        net,
                        [(&context, &mask), (&cu, &mu)],
                        w,
                        sampler,
                        choice,
                        rng,
                    )?
                }
            };
            let (context, mask) = match &reference {
                Some((t0, m0)) => net0.context_with_prompts(&x, t0, m0)?,
                None => (context, mask),
            };
            Ok(BaseOutput {
                context,
                mask,
                state: x.state.clone(),
                chunk,
            })
        })
    }

    /// The frozen base of a residual adapter on a batch (paper §3.3), in normalised units:
    /// member 0's context `[b, T, width]` and mask `[b, T]`, and one sampled chunk
    /// `[b, H, A]` per sample, each from a member drawn uniformly at random from `rng` (with
    /// one member: member 0's chunk, no draw), as [`Policy::base_output`] gives one at a time.
    /// Runs every member on the whole batch.
    pub fn batch_base(
        &self,
        x: &ContextInputs,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, Tensor, Tensor), PolicyError> {
        let (sampler, choice) = (self.sampler, self.mode_choice);
        valuerl_nn::inference(|| {
            let net0 = &self.members[0].net;
            let (ctx, mask) = net0.context(x)?;
            let chunk0 = sample_chunk(net0, &ctx, &mask, sampler, choice, rng)?;
            let n = self.members.len();
            if n == 1 {
                return Ok((ctx, mask, chunk0));
            }
            let b = chunk0.dim(0)?;
            let picks: Vec<usize> = (0..b).map(|_| rng.gen_range(0..n)).collect();
            // Member k's chunk on the rows that drew k, zero elsewhere.
            let rows_of = |k: usize, ck: &Tensor| -> Result<Tensor, PolicyError> {
                let sel: Vec<f32> = picks.iter().map(|&p| f32::from(p == k)).collect();
                let sel = Tensor::from_vec(sel, (b, 1, 1), &self.device)?.to_dtype(ck.dtype())?;
                Ok(ck.broadcast_mul(&sel)?)
            };
            let mut chunk = rows_of(0, &chunk0)?;
            for (k, m) in self.members.iter().enumerate().skip(1) {
                let (c, mk) = m.net.context(x)?;
                let ck = sample_chunk(&m.net, &c, &mk, sampler, choice, rng)?;
                chunk = (chunk + rows_of(k, &ck)?)?;
            }
            Ok((ctx, mask, chunk))
        })
    }

    /// A normalised chunk `[1, H, A]` in dataset units, one row per step.
    pub fn unnormalize_chunk(&self, chunk: &Tensor) -> Result<Vec<Vec<f32>>, PolicyError> {
        let rows = chunk.squeeze(0)?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        Ok(rows
            .iter()
            .map(|r| {
                let mut a = self.norm.action.unnormalize(r);
                for b in &self.meta.binary_actions {
                    if let Some(v) = a.get_mut(b.dim) {
                        *v = b.snap(*v);
                    }
                }
                a
            })
            .collect())
    }

    /// A whole action chunk (`H` actions in dataset units) for `obs`, sampled with
    /// [`Policy::sampler`] under the prompt [`Policy::quality`].
    pub fn predict_action_chunk(
        &mut self,
        obs: &Observation,
        instruction: &str,
    ) -> Result<Vec<Vec<f32>>, PolicyError> {
        let out = self.sample(obs, instruction, false)?;
        self.unnormalize_chunk(&out.chunk)
    }

    /// The next action: pops the queue, refilled with the first `n_action_steps` actions of a
    /// new chunk when empty (LeRobot's `select_action`).
    pub fn select_action(
        &mut self,
        obs: &Observation,
        instruction: &str,
    ) -> Result<Vec<f32>, PolicyError> {
        if self.queue.is_empty() {
            let n = self.meta.config.model.n_action_steps;
            let chunk = self.predict_action_chunk(obs, instruction)?;
            self.queue.extend(chunk.into_iter().take(n));
        }
        self.queue
            .pop_front()
            .ok_or_else(|| PolicyError::Observation("the policy produced an empty chunk".into()))
    }
}

/// A [`Policy`] acting in an [`Env`]: each call returns the first `n_action_steps` actions of
/// a fresh chunk (the rollout executes them open-loop, which is `select_action`'s queue).
/// An error (an observation that does not fit) ends the episode and is kept in `last_error`.
#[derive(Debug, Clone)]
pub struct PolicyAgent {
    /// The policy.
    pub policy: Policy,
    /// The error that ended the last episode, if any.
    pub last_error: Option<String>,
}

impl PolicyAgent {
    /// Wrap a policy.
    pub fn new(policy: Policy) -> Self {
        PolicyAgent {
            policy,
            last_error: None,
        }
    }
}

impl<E: Env> Agent<E> for PolicyAgent {
    fn reset(&mut self, seed: u64) {
        self.policy.reset(seed);
        self.last_error = None;
    }
    fn act(&mut self, env: &E, obs: &Observation, _info: &StepInfo) -> Option<ActionChunk> {
        let n = self.policy.meta.config.model.n_action_steps;
        match self
            .policy
            .predict_action_chunk(obs, &env.spec().instruction)
        {
            Ok(chunk) => Some(ActionChunk {
                actions: chunk.into_iter().take(n).collect(),
            }),
            Err(e) => {
                self.last_error = Some(e.to_string());
                None
            }
        }
    }
}
