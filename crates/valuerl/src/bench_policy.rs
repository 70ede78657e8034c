//! Policy inference latency: batch-1 action-chunk latency (median and p99) of valuerl's
//! consistency policy (low-dim preset, chip-insertion widths) for one-step consistency
//! sampling and k-step DDIM of the same network, optionally against the PyTorch twin
//! `bench/policy_torch.py` run in the same command on one thread. Weights are the untrained
//! seeded initialisation (latency does not depend on their values).

use anyhow::{anyhow, Result};
use std::time::Instant;
use valuerl_core::Observation;
use valuerl_policy::data::{Normalizer, ZScore};
use valuerl_policy::policy::{build, Dims, PolicyMeta};
use valuerl_policy::{Policy, PolicyConfig, Sampler, Variant};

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

/// A value-guided policy of `preset` with chip-insertion widths, seeded initial weights and
/// identity normalisation (for timing: cost does not depend on the weights' values).
pub fn random_policy(preset: &str) -> Result<Policy> {
    let mut cfg = PolicyConfig::preset(preset)?;
    cfg.variant = Variant::VgStrict;
    let dims = Dims {
        action: 6,
        state: 6,
        env: valuerl_sim::chip::ENV_STATE_NAMES.len(),
        views: 0,
    };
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

/// Rows `(name, value, unit)`; with `python`, also the PyTorch twin's and the ratios.
pub fn run(
    calls: usize,
    ddim_steps: usize,
    python: Option<&str>,
) -> Result<Vec<(String, f64, &'static str)>> {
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
    let mut rows: Vec<(String, f64, &'static str)> = vec![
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
        let m = &cfg.model;
        let v = crate::bench_value::reference_json(
            py,
            "policy_torch.py",
            &[
                ("--calls", calls.to_string()),
                ("--ddim-steps", ddim_steps.to_string()),
                ("--width", m.width.to_string()),
                ("--heads", m.heads.to_string()),
                ("--context-layers", m.context_layers.to_string()),
                ("--head-layers", m.head_layers.to_string()),
                ("--text-dim", m.text.dim.to_string()),
                ("--text-depth", m.text.depth.to_string()),
                ("--text-heads", m.text.heads.to_string()),
                ("--text-max-len", m.text.max_len.to_string()),
                ("--horizon", m.horizon.to_string()),
                ("--env-dim", dims.env.to_string()),
                (
                    "--context-to-actions",
                    u8::from(m.context_to_actions).to_string(),
                ),
                ("--prompt", format!("{INSTRUCTION} Quality: High")),
            ],
        )?;
        let f = |a: &str, b: &str| v[a][b].as_f64().unwrap_or(f64::NAN);
        let py_params = v["params"].as_f64().unwrap_or(f64::NAN);
        if py_params != params as f64 {
            return Err(anyhow!(
                "bench/policy_torch.py built {py_params} parameters, valuerl {params}: the architectures differ"
            ));
        }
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
