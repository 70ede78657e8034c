//! Value-estimator throughput: training samples/s and annotation frames/s of valuerl's
//! `ValueEstimator` (candle, CPU), optionally against the same architecture and training
//! step in PyTorch (`bench/value_torch.py`) run in the same command.
//!
//! Inputs are random tensors of the shapes of a real batch: three current cameras
//! (`scene`, `wrist`, `closeup`), the preset's history frames of `scene`, and the
//! chip-insertion instruction. A training step is forward, soft cross-entropy, backward,
//! gradient-norm clipping and an AdamW step (batch 16, 2 warm-up steps, then `steps` timed
//! ones); an annotation pass is `ValueEstimator::infer`, forward + decode as annotation runs it
//! (batch 32 in two row blocks run at once; one warm-up pass, then `steps`
//! timed ones).

use anyhow::{anyhow, Context, Result};
use rand::Rng;
use std::time::Instant;
use valuerl_core::rng::stream_rng;
use valuerl_nn::{clip_grad_norm, AdamW, Device, Tensor};
use valuerl_value::config::ValueConfig;
use valuerl_value::model::{soft_cross_entropy, Inputs};

/// Samples per training step.
pub const TRAIN_BATCH: usize = 16;
/// Frames per annotation forward pass.
pub const INFER_BATCH: usize = 32;
const INSTRUCTION: &str = "Insert the chip into the slot of the PCB.";

/// Runs the reference script `bench/<script>` with `py` (offline) and flags `--name value`,
/// and returns the JSON object it prints as its last stdout line.
pub fn reference_json(
    py: &str,
    script: &str,
    args: &[(&str, String)],
) -> Result<serde_json::Value> {
    let flat: Vec<String> = args
        .iter()
        .flat_map(|(k, v)| [k.to_string(), v.clone()])
        .collect();
    run_reference(py, script, &flat)
}

/// Runs the reference script `bench/<script>` with `py` (offline) and `args` as given, and
/// returns the JSON object it prints as its last stdout line.
pub fn run_reference(py: &str, script: &str, args: &[String]) -> Result<serde_json::Value> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../bench")
        .join(script);
    let o = std::process::Command::new(py)
        .arg(&path)
        .args(args)
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .with_context(|| format!("running {py} {}", path.display()))?;
    let line = String::from_utf8_lossy(&o.stdout)
        .lines()
        .last()
        .unwrap_or("")
        .to_string();
    serde_json::from_str(&line).map_err(|e| {
        anyhow!(
            "bench/{script} printed no result ({e}): {}",
            String::from_utf8_lossy(&o.stderr)
        )
    })
}

/// Measures valuerl's value estimator for `preset` (`short-history`, the default model, or
/// any other preset name) over `steps` timed training steps and annotation passes; with
/// `python` (an interpreter with torch), also runs `bench/value_torch.py` on the same
/// architecture, shapes, steps and thread count, and adds its rows and the ratios
/// valuerl / PyTorch. Rows are `(name, value, unit)`; ratios have unit `"x"`.
pub fn run(
    preset: &str,
    steps: usize,
    python: Option<&str>,
) -> Result<Vec<(String, f64, &'static str)>> {
    let steps = steps.max(1);
    let mut cfg = ValueConfig::preset(preset)?;
    cfg.model.cameras = vec!["scene".into(), "wrist".into(), "closeup".into()];
    cfg.model.history_camera = "scene".into();
    cfg.validate()?;
    let threads = valuerl_nn::backend::utils::get_num_threads();
    let (model, store) = valuerl_value::train::build(&cfg, &Device::Cpu)?;
    let params = store.num_params();
    let tr = &cfg.train;
    let mut opt = AdamW::new(&store, tr.adamw())?;
    let vars = store.trainable_vars();
    let mut rng = stream_rng(0x0062_656e_6368);
    let x = Inputs::random(&model, &cfg.model, TRAIN_BATCH, INSTRUCTION, &mut rng)?;
    let bins = cfg.model.bins;
    let mut t: Vec<f32> = (0..TRAIN_BATCH * bins).map(|_| rng.gen::<f32>()).collect();
    for row in t.chunks_mut(bins) {
        let s: f32 = row.iter().sum();
        row.iter_mut().for_each(|p| *p /= s);
    }
    let targets = Tensor::from_vec(t, (TRAIN_BATCH, bins), &Device::Cpu)?;
    let mut train_step = || -> Result<f32> {
        let loss = soft_cross_entropy(&model.forward(&x)?, &targets)?;
        let mut grads = loss.backward()?;
        clip_grad_norm(&mut grads, &vars, tr.grad_clip)?;
        opt.step(&grads)?;
        Ok(loss.to_scalar::<f32>()?)
    };
    for _ in 0..2 {
        train_step()?;
    }
    let t0 = Instant::now();
    let mut loss = 0.0;
    for _ in 0..steps {
        loss = train_step()?;
    }
    let train_rate = (steps * TRAIN_BATCH) as f64 / t0.elapsed().as_secs_f64();
    if !loss.is_finite() {
        return Err(anyhow!("training loss became {loss}"));
    }
    let xi = Inputs::random(&model, &cfg.model, INFER_BATCH, INSTRUCTION, &mut rng)?;
    std::hint::black_box(model.infer(&xi)?);
    let t0 = Instant::now();
    for _ in 0..steps {
        let v = model.infer(&xi)?;
        debug_assert_eq!(v.len(), INFER_BATCH);
        std::hint::black_box(v);
    }
    let infer_rate = (steps * INFER_BATCH) as f64 / t0.elapsed().as_secs_f64();

    let what = format!("value estimator ({preset}, {params} params, {threads} threads)");
    let mut rows: Vec<(String, f64, &'static str)> = vec![
        (
            format!("{what} parameters, valuerl"),
            params as f64,
            "params",
        ),
        (
            format!("{what} training, batch {TRAIN_BATCH}, valuerl"),
            train_rate,
            "samples/s",
        ),
        (
            format!("{what} annotation, batch {INFER_BATCH}, valuerl"),
            infer_rate,
            "frames/s",
        ),
    ];
    if let Some(py) = python {
        let model_json = serde_json::to_string(&cfg.model)?;
        let v = reference_json(
            py,
            "value_torch.py",
            &[
                ("--preset", preset.to_string()),
                ("--steps", steps.to_string()),
                ("--threads", threads.to_string()),
                ("--batch", TRAIN_BATCH.to_string()),
                ("--infer-batch", INFER_BATCH.to_string()),
                ("--lr", tr.lr.to_string()),
                ("--beta1", tr.beta1.to_string()),
                ("--beta2", tr.beta2.to_string()),
                ("--weight-decay", tr.weight_decay.to_string()),
                ("--grad-clip", tr.grad_clip.to_string()),
                ("--model-json", model_json),
            ],
        )?;
        let field = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let (py_train, py_infer, py_params) = (
            field("train_samples_per_s"),
            field("infer_frames_per_s"),
            field("params"),
        );
        if py_params != params as f64 {
            return Err(anyhow!(
                "bench/value_torch.py built {py_params} parameters, valuerl {params}: \
                 the architectures differ"
            ));
        }
        let torch = v["torch"].as_str().unwrap_or("?");
        let py_threads = field("threads");
        let theirs = format!("PyTorch {torch}, {py_threads} threads");
        rows.push((
            format!("{what} training, batch {TRAIN_BATCH}, {theirs}"),
            py_train,
            "samples/s",
        ));
        rows.push((
            format!("{what} annotation, batch {INFER_BATCH}, {theirs}"),
            py_infer,
            "frames/s",
        ));
        rows.push((
            format!("value training ({preset}) speed-up, valuerl / PyTorch"),
            train_rate / py_train,
            "x",
        ));
        rows.push((
            format!("value annotation ({preset}) speed-up, valuerl / PyTorch"),
            infer_rate / py_infer,
            "x",
        ));
    }
    Ok(rows)
}
