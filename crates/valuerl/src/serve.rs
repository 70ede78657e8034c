//! `valuerl serve`: a trained policy (with its adapter and value estimator) behind openpi's
//! websocket protocol, until SIGINT or SIGTERM.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::net::IpAddr;
use std::path::PathBuf;
use valuerl_serve::msgpack::Item;
use valuerl_serve::{Engine, ServeConfig, Server};

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Policy run directory (`valuerl policy train --out`).
    #[arg(long)]
    pub policy: PathBuf,
    /// Residual adapter run directory trained on this policy (`valuerl online run`'s
    /// `round-K/adapter`): replies carry the adapted chunk and the gate.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// Value estimator run directory (`valuerl value train --out`): replies carry the value
    /// and the remaining time of each observation, from the connection's history.
    #[arg(long)]
    pub value: Option<PathBuf>,
    /// Address to bind. Anything but loopback needs --api-key.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Port (0: any free one; the chosen port is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Key clients send as `Authorization: Api-Key KEY` (openpi_client's `api_key`).
    #[arg(long, env = "VALUERL_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Inference workers (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
    /// Connections served at once.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Largest request in MiB.
    #[arg(long, default_value_t = 16)]
    pub max_message_mib: usize,
    /// Seed of the sampling noise (request K of a connection uses a noise seed derived from
    /// it and K).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Control rate in Hz for the remaining time in seconds (default: the policy's first
    /// training dataset's fps).
    #[arg(long)]
    pub fps: Option<f64>,
    #[command(flatten)]
    pub sampling: crate::policy::SamplingArgs,
}

pub fn run(a: ServeArgs) -> Result<()> {
    let sampling = a.sampling.parse()?;
    let fps = match a.fps {
        Some(f) if f > 0.0 && f.is_finite() => f,
        Some(f) => bail!("--fps {f}: must be a positive number"),
        None => dataset_fps(&a.policy).with_context(|| {
            format!(
                "reading the control rate of {}'s training data (give --fps)",
                a.policy.display()
            )
        })?,
    };
    let mut engine = Engine::load(
        &a.policy,
        a.adapter.as_deref(),
        a.value.as_deref(),
        fps,
        a.seed,
    )
    .with_context(|| format!("loading the models to serve from {}", a.policy.display()))?;
    sampling.apply(&mut engine.policy.base);
    let meta = engine.policy.base.meta().clone();
    let cfg = ServeConfig {
        host: a.host,
        port: a.port,
        api_key: a.api_key,
        max_message_bytes: a.max_message_mib.saturating_mul(1 << 20),
        max_connections: a.max_connections,
        workers: a.workers,
        metadata: vec![
            ("fps".into(), Item::Float(fps)),
            (
                "task".into(),
                Item::Str(meta.instructions.first().cloned().unwrap_or_default()),
            ),
            ("variant".into(), Item::Str(meta.config.variant.to_string())),
            ("preset".into(), Item::Str(preset_of(&meta.config).into())),
            (
                "n_action_steps".into(),
                Item::Int(meta.config.model.n_action_steps as i64),
            ),
            (
                "sampler".into(),
                Item::Str(engine.policy.base.sampler.to_string()),
            ),
            (
                "quality".into(),
                Item::Str(engine.policy.base.quality.name().to_lowercase()),
            ),
            ("guidance".into(), Item::Float(engine.policy.base.guidance)),
            (
                "mode_choice".into(),
                Item::Str(engine.policy.base.mode_choice.to_string()),
            ),
            ("adapter".into(), Item::Bool(a.adapter.is_some())),
            ("value".into(), Item::Bool(a.value.is_some())),
            (
                "valuerl_version".into(),
                Item::Str(env!("CARGO_PKG_VERSION").into()),
            ),
        ],
    };
    let server = Server::bind(engine, cfg)?;
    let stop = server.shutdown_handle();
    ctrlc::set_handler(move || stop.trigger())
        .context("installing the SIGINT / SIGTERM handler")?;
    let addr = server.local_addr()?;
    let keys: Vec<String> = server
        .spec()
        .features()
        .into_iter()
        .map(|f| f.key)
        .collect();
    crate::stdout::outln!(
        "serving {} on ws://{addr} (health: http://{addr}/healthz); observation keys {keys:?}; \
         Ctrl-C stops",
        a.policy.display()
    )?;
    server.run()?;
    crate::stdout::outln!("server stopped")?;
    Ok(())
}

/// The named preset whose network the policy has (cameras aside, which training fills in),
/// or `custom`.
fn preset_of(cfg: &valuerl_policy::PolicyConfig) -> &'static str {
    ["paper", "reference-code", "low-dim", "tiny"]
        .into_iter()
        .find(|name| {
            valuerl_policy::PolicyConfig::preset(name).is_ok_and(|mut p| {
                p.model.cameras.clone_from(&cfg.model.cameras);
                p.model == cfg.model && p.consistency == cfg.consistency
            })
        })
        .unwrap_or("custom")
}

fn dataset_fps(policy: &std::path::Path) -> Result<f64> {
    let meta = valuerl_policy::policy::PolicyMeta::read(policy)?;
    let root = meta
        .datasets
        .first()
        .context("the policy records no training dataset")?;
    Ok(f64::from(valuerl_data::Info::read(root)?.fps))
}
