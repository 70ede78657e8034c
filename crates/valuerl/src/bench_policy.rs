//! Policy benchmarks, optionally against the PyTorch twin `bench/policy_torch.py` run in the
//! same command on the same widths:
//!
//! - inference ([`run`]): batch-1 action-chunk latency (median and p99) of valuerl's
//!   consistency policy (low-dim preset, chip-insertion widths) for one-step consistency
//!   sampling and k-step DDIM of the same network, the twin on one thread. Weights are the
//!   untrained seeded initialisation (latency does not depend on their values);
//! - training ([`run_train`]): steps/s of `valuerl_policy::train` itself (the study's entry
//!   point) on a synthetic in-memory dataset of chip-insertion widths, against the twin's
//!   training step on random tensors of the same shapes with the same thread count.

use anyhow::{anyhow, Result};
use rand::Rng;
use std::path::PathBuf;
use std::time::Instant;
use valuerl_core::rng::stream_rng;
use valuerl_core::{EpisodeMeta, Observation};
use valuerl_policy::data::{Normalizer, PolicyData, PolicyEpisode, ZScore};
use valuerl_policy::policy::{build, Dims, PolicyMeta};
use valuerl_policy::{Control, Event, Policy, PolicyConfig, Quality, Sampler, Variant};

/// A benchmark row: `(name, value, unit)`.
type Row = (String, f64, &'static str);

const INSTRUCTION: &str = "Insert the chip into the slot of the PCB.";

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted.get(i).copied().unwrap_or(f64::NAN)
}

/// Median and p99 latency of `calls` chunk predictions, run on a worker thread of a rayon
/// pool of the configured size: candle hands every CPU op to the rayon pool, so a caller
/// outside it pays a thread hand-off (wake-up and wait) per op, which at these tensor sizes
/// costs more than the op itself. A deployment loop should call the policy the same way.
fn time_ms(p: &mut Policy, obs: &Observation, calls: usize) -> Result<(f64, f64)> {
    let threads = valuerl_nn::backend::utils::get_num_threads();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    pool.install(|| time_ms_here(p, obs, calls))
}

fn time_ms_here(p: &mut Policy, obs: &Observation, calls: usize) -> Result<(f64, f64)> {
    for _ in 0..10 {
        p.predict_action_chunk(obs, INSTRUCTION)?;
    }
    let mut t = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t0 = Instant::now();
        std::hint::black_box(p.predict_action_chunk(obs, INSTRUCTION)?);
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok((percentile(&t, 0.5), percentile(&t, 0.99)))
}

/// Chip-insertion widths: 6-d action and robot state, the object state, no camera.
fn chip_dims() -> Dims {
    Dims {
        action: 6,
        state: 6,
        env: valuerl_sim::chip::ENV_STATE_NAMES.len(),
        views: 0,
    }
}

/// A value-guided policy of `preset` with chip-insertion widths, seeded initial weights and
/// identity normalisation (for timing: cost does not depend on the weights' values).
pub fn random_policy(preset: &str) -> Result<Policy> {
    let mut cfg = PolicyConfig::preset(preset)?;
    cfg.variant = Variant::VgStrict;
    let dims = chip_dims();
    let (net, store) = build(&cfg, dims, &valuerl_nn::Device::Cpu)?;
    let z = |d: usize| ZScore {
        mean: vec![0.0; d],
        std: vec![1.0; d],
        symlog: false,
    };
    let norm = Normalizer {
        state: z(dims.state),
        environment_state: z(dims.env),
        action: z(dims.action),
    };
    let meta = PolicyMeta {
        config: cfg,
        dims,
        datasets: Vec::new(),
        instructions: vec![INSTRUCTION.into()],
        binary_actions: Vec::new(),
    };
    Ok(Policy::from_parts(net, store, meta, norm))
}

/// The flags of `bench/policy_torch.py` that build the network of `cfg` for `dims`.
fn model_args(cfg: &PolicyConfig, dims: Dims) -> Vec<String> {
    let (m, k) = (&cfg.model, &cfg.consistency);
    let parameterization = match k.parameterization {
        valuerl_policy::Parameterization::Preconditioned => "preconditioned",
        valuerl_policy::Parameterization::RawX0 => "raw-x0",
    };
    let pairs = [
        ("--width", m.width.to_string()),
        ("--heads", m.heads.to_string()),
        ("--context-layers", m.context_layers.to_string()),
        ("--head-layers", m.head_layers.to_string()),
        ("--mlp-ratio", m.mlp_ratio.to_string()),
        ("--text-dim", m.text.dim.to_string()),
        ("--text-depth", m.text.depth.to_string()),
        ("--text-heads", m.text.heads.to_string()),
        ("--text-max-len", m.text.max_len.to_string()),
        ("--horizon", m.horizon.to_string()),
        ("--action-dim", dims.action.to_string()),
        ("--state-dim", dims.state.to_string()),
        (
            "--env-dim",
            if m.use_environment_state { dims.env } else { 0 }.to_string(),
        ),
        ("--sigma-features", m.sigma_features.to_string()),
        (
            "--context-to-actions",
            u8::from(m.context_to_actions).to_string(),
        ),
        ("--modes", m.modes.to_string()),
        ("--mode-relax", m.mode_relax.to_string()),
        ("--mode-loss-weight", m.mode_loss_weight.to_string()),
        ("--parameterization", parameterization.to_string()),
        ("--sigma-min", k.sigma_min.to_string()),
        ("--sigma-max", k.sigma_max.to_string()),
        ("--sigma-data", k.sigma_data.to_string()),
        ("--rho", k.rho.to_string()),
    ];
    let mut args: Vec<String> = pairs
        .into_iter()
        .flat_map(|(k, v)| [k.to_string(), v])
        .collect();
    args.push(
        if m.pool_text {
            "--pool-text"
        } else {
            "--no-pool-text"
        }
        .into(),
    );
    args
}

/// The JSON of `bench/policy_torch.py` run with `args`, its network checked to have
/// `params` parameters (an error when not: the architectures differ).
fn twin(py: &str, args: &[String], params: usize) -> Result<serde_json::Value> {
    let v = crate::bench_value::run_reference(py, "policy_torch.py", args)?;
    let py_params = v["params"].as_f64().unwrap_or(f64::NAN);
    if py_params != params as f64 {
        return Err(anyhow!(
            "bench/policy_torch.py built {py_params} parameters, valuerl {params}: \
             the architectures differ"
        ));
    }
    Ok(v)
}

/// Rows `(name, value, unit)`; with `python`, also the PyTorch twin's and the ratios.
pub fn run(calls: usize, ddim_steps: usize, python: Option<&str>) -> Result<Vec<Row>> {
    let mut p = random_policy("low-dim")?;
    let cfg = p.meta().config.clone();
    let dims = p.meta().dims;
    let params = p.store().num_trainable_params();
    let obs = Observation {
        state: vec![0.1; dims.state],
        environment_state: vec![0.2; dims.env],
        images: Vec::new(),
    };
    let threads = valuerl_nn::backend::utils::get_num_threads();
    p.sampler = Sampler::Consistency { steps: 1 };
    let (one_med, one_p99) = time_ms(&mut p, &obs, calls)?;
    p.sampler = Sampler::Ddim { steps: ddim_steps };
    let (ddim_med, ddim_p99) = time_ms(&mut p, &obs, calls)?;
    let what =
        format!("policy chunk latency (low-dim, {params} params, batch 1, {threads} threads)");
    let mut rows: Vec<Row> = vec![
        (format!("{what}, one-step, valuerl, median"), one_med, "ms"),
        (format!("{what}, one-step, valuerl, p99"), one_p99, "ms"),
        (
            format!("{what}, DDIM {ddim_steps}, valuerl, median"),
            ddim_med,
            "ms",
        ),
        (
            format!("{what}, DDIM {ddim_steps}, valuerl, p99"),
            ddim_p99,
            "ms",
        ),
        (
            "policy one-step speed-up over DDIM, valuerl".into(),
            ddim_med / one_med,
            "x",
        ),
    ];
    if let Some(py) = python {
        let mut args = model_args(&cfg, dims);
        for (k, v) in [
            ("--calls", calls.to_string()),
            ("--ddim-steps", ddim_steps.to_string()),
            ("--prompt", format!("{INSTRUCTION} Quality: High")),
        ] {
            args.extend([k.to_string(), v]);
        }
        let v = twin(py, &args, params)?;
        let f = |a: &str, b: &str| v[a][b].as_f64().unwrap_or(f64::NAN);
        let theirs = format!(
            "PyTorch {}, 1 thread",
            v["torch_version"].as_str().unwrap_or("?")
        );
        rows.push((
            format!("{what}, one-step, {theirs}, median"),
            f("one_step_ms", "median"),
            "ms",
        ));
        rows.push((
            format!("{what}, one-step, {theirs}, p99"),
            f("one_step_ms", "p99"),
            "ms",
        ));
        rows.push((
            format!("{what}, DDIM {ddim_steps}, {theirs}, median"),
            f("ddim_ms", "median"),
            "ms",
        ));
        rows.push((
            "policy one-step latency speed-up, valuerl / PyTorch (median)".into(),
            f("one_step_ms", "median") / one_med,
            "x",
        ));
        rows.push((
            format!("policy DDIM {ddim_steps} latency speed-up, valuerl / PyTorch (median)"),
            f("ddim_ms", "median") / ddim_med,
            "x",
        ));
    }
    Ok(rows)
}

/// Untimed training steps before the timed ones (first-step allocations and caches).
pub const TRAIN_WARMUP: u64 = 3;
/// Episodes and frames per episode of the synthetic training data.
const SYNTH_EPISODES: usize = 20;
const SYNTH_FRAMES: usize = 200;

/// `SYNTH_EPISODES` episodes of `SYNTH_FRAMES` frames with `dims`' widths, uniform random
/// state, object state and actions and per-frame quality labels uniform over Low / Medium /
/// High (so a batch has up to three distinct prompts, as labelled data has).
pub fn synthetic_policy_data(dims: Dims) -> PolicyData {
    fn rows(rng: &mut impl Rng, d: usize) -> Vec<Vec<f32>> {
        (0..SYNTH_FRAMES)
            .map(|_| (0..d).map(|_| rng.gen_range(-1.0..1.0)).collect())
            .collect()
    }
    let mut rng = stream_rng(0x0070_6f6c_6963_7974);
    let mut episodes = Vec::with_capacity(SYNTH_EPISODES);
    for e in 0..SYNTH_EPISODES {
        let state = rows(&mut rng, dims.state);
        let environment_state = rows(&mut rng, dims.env);
        let action = rows(&mut rng, dims.action);
        let quality = (0..SYNTH_FRAMES)
            .map(|_| Quality::ALL[rng.gen_range(0..Quality::ALL.len())])
            .collect();
        let meta = EpisodeMeta {
            episode_index: e,
            task: "chip-insertion".into(),
            instruction: INSTRUCTION.into(),
            operator: None,
            success: false,
            success_frame: None,
            subgoal_boundaries: vec![0],
            stage_names: vec!["all".into()],
            error_segments: Vec::new(),
            seeds: None,
            length: SYNTH_FRAMES,
            intervention_frames: 0,
        };
        episodes.push(PolicyEpisode {
            meta,
            state,
            environment_state,
            action,
            quality: Some(quality),
            views: Vec::new(),
        });
    }
    PolicyData {
        roots: vec![PathBuf::from("synthetic")],
        episodes,
        skipped: 0,
        action_dim: dims.action,
        state_dim: dims.state,
        env_dim: dims.env,
        cameras: Vec::new(),
        image_size: 0,
    }
}

/// What one timed policy-training run measured.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainTiming {
    /// Timed steps per second.
    pub steps_per_s: f64,
    /// Median wall time of one timed step.
    pub ms_median: f64,
    /// The loss of the first step.
    pub first_loss: f64,
}

/// Times `valuerl_policy::train` (the study's call) for `cfg` on `data`: [`TRAIN_WARMUP`]
/// untimed steps, then `steps` timed ones, measured between the trainer's step events. A
/// step is all of `PolicyStage::loss` (drawing the batch from the in-memory episodes,
/// z-scoring, tokenising its distinct prompts, the noise, the student's forward, the EMA
/// target's forward, the loss), backward, gradient-norm clipping, the AdamW update at the
/// scheduled learning rate and the EMA update. Bookkeeping is kept out of the timed window:
/// validation is off (`val_fraction` 0), the metrics line and the checkpoint come only after
/// the last step (and after its event), no snapshots.
pub fn time_training(cfg: &PolicyConfig, data: &PolicyData, steps: u64) -> Result<TrainTiming> {
    let steps = steps.max(1);
    let total = TRAIN_WARMUP + steps;
    let mut cfg = cfg.clone();
    // One network (an ensemble trains its members one after another, each like this one).
    cfg.model.members = 1;
    let tr = &mut cfg.train;
    tr.steps = total;
    tr.val_fraction = 0.0;
    tr.val_every = total;
    tr.log_every = total;
    tr.checkpoint_every = total;
    tr.snapshot_every = 0;
    cfg.validate()?;
    let tmp = tempfile::tempdir()?;
    let mut marks: Vec<Instant> = Vec::with_capacity(total as usize);
    let mut first_loss = f64::NAN;
    let outcome = valuerl_policy::train(&cfg, data, tmp.path(), false, &mut |e| {
        if let Event::Step { step, loss, .. } = e {
            marks.push(Instant::now());
            if *step == 1 {
                first_loss = *loss;
            }
        }
        Control::Continue
    })?;
    if !outcome.finished || marks.len() as u64 != total {
        return Err(anyhow!(
            "policy training stopped after {} of {total} steps",
            outcome.steps
        ));
    }
    let timed = &marks[TRAIN_WARMUP as usize - 1..];
    let secs = timed[timed.len() - 1]
        .duration_since(timed[0])
        .as_secs_f64();
    let mut ms: Vec<f64> = timed
        .windows(2)
        .map(|w| w[1].duration_since(w[0]).as_secs_f64() * 1e3)
        .collect();
    ms.sort_by(f64::total_cmp);
    Ok(TrainTiming {
        steps_per_s: steps as f64 / secs.max(1e-9),
        ms_median: percentile(&ms, 0.5),
        first_loss,
    })
}

/// The flags of `bench/policy_torch.py --train-steps` for `cfg`'s training step and
/// schedule, `steps` timed steps after [`TRAIN_WARMUP`] on `threads` threads.
fn train_args(cfg: &PolicyConfig, steps: u64, threads: usize) -> Vec<(&'static str, String)> {
    let (k, t) = (&cfg.consistency, &cfg.train);
    vec![
        ("--train-steps", steps.to_string()),
        ("--warmup", TRAIN_WARMUP.to_string()),
        ("--threads", threads.to_string()),
        ("--batch", t.batch_size.to_string()),
        ("--lr", t.lr.to_string()),
        ("--final-lr", t.final_lr.to_string()),
        ("--lr-warmup-steps", t.warmup_steps.to_string()),
        // time_training runs exactly the warm-up and the timed steps, so its cosine ends there.
        ("--decay-steps", (TRAIN_WARMUP + steps).to_string()),
        ("--beta2", t.beta2.to_string()),
        ("--weight-decay", t.weight_decay.to_string()),
        ("--grad-clip", t.grad_clip.to_string()),
        ("--average-decay", t.average_decay.to_string()),
        ("--train-sigma-min", k.train_sigma_min.to_string()),
        ("--n-start", k.n_start.to_string()),
        ("--n-end", k.n_end.to_string()),
        ("--curriculum-steps", k.curriculum_steps.to_string()),
        ("--ema-decay", k.ema_decay.to_string()),
        ("--lambda-cons", k.lambda_cons.to_string()),
        ("--quality-dropout", k.quality_dropout.to_string()),
        ("--episode-len", SYNTH_FRAMES.to_string()),
        ("--instruction", INSTRUCTION.to_string()),
        // valuerl's AdamW updates each parameter in one fused pass; PyTorch's CPU equivalent.
        ("--adamw", "fused".to_string()),
    ]
}

/// Policy training throughput of `preset` (value-guided, chip-insertion widths; `tiny` is
/// the study's): valuerl's steps/s and median ms per step over `steps` timed steps of
/// [`time_training`], and its first-step loss; with `python` (an interpreter with torch),
/// also the twin's `bench/policy_torch.py --train-steps` on the same network (parameter
/// counts checked equal), batch, loss, optimiser, schedule and thread count, its first-step
/// loss and the ratio valuerl / PyTorch. The twin's first-step loss must lie within a factor
/// of 10 of valuerl's (both start from random weights on unit-variance inputs, so they agree
/// only roughly; a factor beyond that means a different loss).
pub fn run_train(preset: &str, steps: u64, python: Option<&str>) -> Result<Vec<Row>> {
    let mut cfg = PolicyConfig::preset(preset)?;
    cfg.variant = Variant::VgStrict;
    let dims = chip_dims();
    let params = build(&cfg, dims, &valuerl_nn::Device::Cpu)?
        .1
        .num_trainable_params();
    let data = synthetic_policy_data(dims);
    let ours = time_training(&cfg, &data, steps)?;
    let threads = valuerl_nn::backend::utils::get_num_threads();
    let batch = cfg.train.batch_size;
    let what =
        format!("policy training ({preset}, {params} params, batch {batch}, {threads} threads)");
    let mut rows: Vec<Row> = vec![
        (format!("{what}, valuerl"), ours.steps_per_s, "steps/s"),
        (format!("{what}, valuerl, median"), ours.ms_median, "ms"),
        (
            format!("policy training ({preset}) first-step loss, valuerl"),
            ours.first_loss,
            "loss",
        ),
    ];
    if let Some(py) = python {
        let mut args = model_args(&cfg, dims);
        for (k, v) in train_args(&cfg, steps.max(1), threads) {
            args.extend([k.to_string(), v]);
        }
        let v = twin(py, &args, params)?;
        let theirs_rate = v["steps_per_s"].as_f64().unwrap_or(f64::NAN);
        let theirs_loss = v["loss_first"].as_f64().unwrap_or(f64::NAN);
        let ratio = theirs_loss / ours.first_loss;
        if !(0.1..=10.0).contains(&ratio) {
            return Err(anyhow!(
                "bench/policy_torch.py's first training loss is {theirs_loss}, valuerl's {}: \
                 the training steps differ",
                ours.first_loss
            ));
        }
        let theirs = format!(
            "PyTorch {}, {} AdamW, {} threads",
            v["torch_version"].as_str().unwrap_or("?"),
            v["adamw"].as_str().unwrap_or("?"),
            v["threads"].as_u64().map_or("?".into(), |t| t.to_string())
        );
        rows.push((format!("{what}, {theirs}"), theirs_rate, "steps/s"));
        rows.push((
            format!("{what}, {theirs}, median"),
            v["ms_per_step"]["median"].as_f64().unwrap_or(f64::NAN),
            "ms",
        ));
        rows.push((
            format!("policy training ({preset}) first-step loss, PyTorch"),
            theirs_loss,
            "loss",
        ));
        rows.push((
            format!("policy training ({preset}) speed-up, valuerl / PyTorch"),
            ours.steps_per_s / theirs_rate,
            "x",
        ));
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The training benchmark runs the real training (two timed steps of `tiny`) and its first
    /// loss is of the order a random network gives on unit-variance actions.
    #[test]
    fn training_bench_times_real_steps() {
        let mut cfg = PolicyConfig::preset("tiny").unwrap();
        cfg.variant = Variant::VgStrict;
        let data = synthetic_policy_data(chip_dims());
        let t = time_training(&cfg, &data, 2).unwrap();
        assert!(t.steps_per_s.is_finite() && t.steps_per_s > 0.0, "{t:?}");
        assert!(t.ms_median > 0.0, "{t:?}");
        assert!((0.1..10.0).contains(&t.first_loss), "{t:?}");
    }

    /// Every flag the benchmarks pass exists in `bench/policy_torch.py` (no Python needed).
    #[test]
    fn twin_flags_exist_in_the_script() {
        let script = include_str!("../../../bench/policy_torch.py");
        let cfg = PolicyConfig::preset("tiny").unwrap();
        let mut flags: Vec<String> = model_args(&cfg, chip_dims())
            .into_iter()
            .filter(|a| a.starts_with("--"))
            .collect();
        flags.extend(train_args(&cfg, 5, 1).iter().map(|(k, _)| k.to_string()));
        for flag in flags {
            let name = flag.trim_start_matches("--").trim_start_matches("no-");
            assert!(
                script.contains(&format!("(\"{name}\","))
                    || script.contains(&format!("\"--{name}\"")),
                "bench/policy_torch.py has no option {flag}"
            );
        }
    }
}
