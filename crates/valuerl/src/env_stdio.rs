//! `valuerl env`: a simulated task driven over stdin / stdout, one JSON object per line, so
//! that a Python program (a policy client such as `scripts/openpi/run_policy.py`, an RL loop)
//! steps the same environments that `valuerl eval` rolls out.
//!
//! Requests and replies (one line each):
//! - `{"cmd": "spec"}` -> `{"spec": {task, instruction, fps, action_names, state_names,
//!   environment_state_names, cameras, image_size, stage_names, max_steps, ...}}`
//! - `{"cmd": "reset", "episode": I}` -> `{"obs": OBS, "info": INFO}`: the layout of episode
//!   `I` of `valuerl eval --seed S` (S = `--seed`)
//! - `{"cmd": "step", "action": [..]}` -> `{"obs", "reward", "terminated", "truncated", "info"}`
//! - `{"cmd": "close"}` ends the process (so does the end of stdin)
//!
//! `OBS` is keyed by LeRobot feature name: `observation.state` and
//! `observation.environment_state` as lists, `observation.images.<camera>` as
//! `{"shape": [H, W, 3], "rgb_base64": ..}` (row-major RGB8). `INFO` holds `stage` (index),
//! `stage_name`, `success` and `in_error`. A request that cannot be carried out gets
//! `{"error": ".."}` and the process goes on.

use anyhow::{Context, Result};
use base64::Engine as _;
use clap::Args;
use serde_json::{json, Value};
use std::io::{BufRead, Write};
use std::str::FromStr;
use valuerl_core::{Env, Observation, StepInfo};
use valuerl_sim::{make_env, SimOptions, Task};

/// Longest request line accepted (an action is a few hundred bytes).
const MAX_LINE: u64 = 1 << 20;

#[derive(Args, Debug)]
pub struct EnvArgs {
    /// Task: chip-insertion or block-disassembly.
    #[arg(long, default_value = "chip-insertion")]
    pub task: String,
    /// Seed of the layouts (as `valuerl eval --seed`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera image size: 64, 96 or 128.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Do not render the cameras (low-dimensional observations only).
    #[arg(long)]
    pub no_render: bool,
}

pub fn run(a: EnvArgs) -> Result<()> {
    let task = Task::from_str(&a.task)?;
    let opts = SimOptions {
        image_size: a.image_size,
        render: !a.no_render,
        actuation_noise: None,
    };
    opts.validate()?;
    let mut env = make_env(task, &opts);
    let stdin = std::io::stdin();
    let mut input = stdin.lock();
    let mut out = std::io::stdout().lock();
    let mut started = false;
    loop {
        let mut line = String::new();
        let n = std::io::Read::take(&mut input, MAX_LINE + 1)
            .read_line(&mut line)
            .context("reading a request from stdin")?;
        if n == 0 {
            return Ok(());
        }
        if n as u64 > MAX_LINE {
            anyhow::bail!("a request line is longer than {MAX_LINE} bytes");
        }
        if line.trim().is_empty() {
            continue;
        }
        let reply = match serde_json::from_str::<Value>(&line) {
            Err(e) => json!({"error": format!("not JSON: {e}")}),
            Ok(req) => match req.get("cmd").and_then(Value::as_str) {
                Some("close") => return Ok(()),
                Some("spec") => json!({"spec": env.spec()}),
                Some("reset") => match req.get("episode").and_then(Value::as_u64) {
                    None => json!({"error": "reset needs \"episode\": a non-negative integer"}),
                    Some(i) => {
                        let seeds = valuerl_core::rng::episode_seeds(a.seed, task.name(), i);
                        let (obs, info) = env.reset(seeds.layout);
                        started = true;
                        json!({"obs": obs_json(&obs, env.as_ref()), "info": info_json(&info, env.as_ref())})
                    }
                },
                Some("step") => step(env.as_mut(), &req, started),
                _ => json!({"error": "\"cmd\" must be spec, reset, step or close"}),
            },
        };
        serde_json::to_writer(&mut out, &reply)?;
        out.write_all(b"\n")?;
        out.flush()?;
    }
}

fn step(env: &mut dyn Env, req: &Value, started: bool) -> Value {
    if !started {
        return json!({"error": "reset before the first step"});
    }
    let dim = env.spec().action_dim();
    let action: Option<Vec<f32>> = req.get("action").and_then(Value::as_array).and_then(|a| {
        a.iter()
            .map(|v| v.as_f64().map(|x| x as f32).filter(|x| x.is_finite()))
            .collect()
    });
    match action {
        Some(a) if a.len() == dim => {
            let r = env.step(&a);
            json!({
                "obs": obs_json(&r.obs, env),
                "reward": r.reward,
                "terminated": r.terminated,
                "truncated": r.truncated,
                "info": info_json(&r.info, env),
            })
        }
        _ => json!({"error": format!("step needs \"action\": a list of {dim} finite numbers")}),
    }
}

fn obs_json(obs: &Observation, env: &dyn Env) -> Value {
    let mut m = serde_json::Map::new();
    m.insert("observation.state".into(), json!(obs.state));
    if !obs.environment_state.is_empty() {
        m.insert(
            "observation.environment_state".into(),
            json!(obs.environment_state),
        );
    }
    for (cam, img) in env.spec().cameras.iter().zip(&obs.images) {
        m.insert(
            format!("observation.images.{cam}"),
            json!({
                "shape": [img.height, img.width, 3],
                "rgb_base64": base64::engine::general_purpose::STANDARD.encode(&img.rgb),
            }),
        );
    }
    Value::Object(m)
}

fn info_json(info: &StepInfo, env: &dyn Env) -> Value {
    let names = env.episode_stage_names();
    json!({
        "stage": info.stage,
        "stage_name": names.get(info.stage),
        "success": info.success,
        "in_error": info.in_error,
    })
}
