//! `valuerl bench`: throughput of the simulation, the renderer and dataset generation.

use anyhow::Result;
use clap::Args;
use std::time::Instant;
use valuerl_core::rng::stream_rng;
use valuerl_core::Env;
use valuerl_sim::block::{BlockConfig, BlockEnv};
use valuerl_sim::chip::{ChipConfig, ChipEnv};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Simulation steps per task (without rendering).
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: usize,
    /// Rendered observations per task.
    #[arg(long, default_value_t = 3_000)]
    pub renders: usize,
    /// Episodes per task for end-to-end generation.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Image size.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Print JSON: `{"machine": {...}, "figures": [{"name", "value", "unit"}, ...]}`, the
    /// ratios to the reference stack among the figures (unit `x`).
    #[arg(long)]
    pub json: bool,
    /// Python with lerobot 0.4.4: also time `bench/lerobot_write.py` on the same data shape
    /// and report the ratio (defaults to $VALUERL_LEROBOT_PYTHON).
    #[arg(long, env = "VALUERL_LEROBOT_PYTHON")]
    pub lerobot_python: Option<String>,
    /// Python with torch (no lerobot needed) for the PyTorch twins of the value-estimator and
    /// policy benchmarks (`bench/value_torch.py`, `bench/policy_torch.py`); defaults to
    /// $VALUERL_TORCH_PYTHON, then to the lerobot Python.
    #[arg(long, env = "VALUERL_TORCH_PYTHON")]
    pub torch_python: Option<String>,
    /// Value-estimator preset to time (training samples/s, annotation frames/s), against
    /// `bench/value_torch.py` when a Python is given.
    #[arg(long, default_value = "short-history")]
    pub value_preset: String,
    /// Timed steps of the value-estimator benchmark (0 skips it).
    #[arg(long, default_value_t = 5)]
    pub value_steps: usize,
    /// Timed chunk predictions of the policy-latency benchmark (0 skips it); run with
    /// RAYON_NUM_THREADS=1 for the one-core figure.
    #[arg(long, default_value_t = 200)]
    pub policy_calls: usize,
    /// DDIM steps of the policy-latency comparison.
    #[arg(long, default_value_t = 10)]
    pub ddim_steps: usize,
    /// Timed steps of the policy-training benchmark per preset, after a few untimed ones (0
    /// skips it): `valuerl_policy::train` on synthetic chip-insertion data, against
    /// `bench/policy_torch.py --train-steps` when a torch Python is given.
    #[arg(long, default_value_t = 30)]
    pub policy_train_steps: u64,
    /// Policy presets of the training benchmark (comma-separated; `tiny` is the study's).
    #[arg(long, value_delimiter = ',', default_value = "tiny,low-dim")]
    pub policy_train_presets: Vec<String>,
    /// Rollouts of the online-collection benchmark (0 skips stage 4's benchmark).
    #[arg(long, default_value_t = 8)]
    pub online_rollouts: usize,
    /// Timed adapter training steps of the online benchmark.
    #[arg(long, default_value_t = 100)]
    pub adapter_steps: u64,
    /// Frames of the video-decode comparison (224 px AV1 and H.264 files that
    /// `bench/video_decode.py` encodes with lerobot's encoder; needs the lerobot Python; 0
    /// skips it).
    #[arg(long, default_value_t = 300)]
    pub video_frames: usize,
}

/// Decode frames/s of valuerl and lerobot's decoder (PyAV) on the same lerobot-encoded
/// files: every frame in order, through the dataset reader's cache (each GOP decoded once),
/// against `decode_video_frames` asked for 10 consecutive frames at a time.
fn video_decode(python: &str, frames: usize) -> Result<Vec<(String, f64, &'static str)>> {
    let dir = std::env::temp_dir().join(format!("valuerl-bench-video-{}", std::process::id()));
    let v = crate::bench_value::run_reference(
        python,
        "video_decode.py",
        &[dir.display().to_string(), frames.to_string()],
    )?;
    let mut rows = Vec::new();
    for codec in ["av1", "h264"] {
        let cache = valuerl_data::video::VideoCache::default();
        let file = cache.file(&dir.join(format!("{codec}.mp4")))?;
        let t0 = Instant::now();
        for k in 0..frames {
            let f = file.frame_at(k as f64 / 30.0, "bench")?;
            std::hint::black_box(f.decode()?);
        }
        let ours = frames as f64 / t0.elapsed().as_secs_f64();
        let theirs = v[codec].as_f64().unwrap_or(f64::NAN);
        let size = v["size"].as_u64().unwrap_or(0);
        rows.push((
            format!("{codec} {size}px video decode, valuerl"),
            ours,
            "frames/s",
        ));
        rows.push((
            format!("{codec} {size}px video decode, lerobot 0.4.4 (pyav)"),
            theirs,
            "frames/s",
        ));
        rows.push((
            format!("{codec} video decode speed-up, valuerl / lerobot"),
            ours / theirs,
            "x",
        ));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(rows)
}

/// Episodes shaped like `bench/lerobot_write.py` writes: flat-shaded 64x64 frames in three
/// cameras, 6-d state and action, one task.
fn synthetic_episodes(
    episodes: usize,
    frames: usize,
) -> (valuerl_core::EnvSpec, Vec<valuerl_core::Episode>) {
    use rand::Rng;
    let size = 64u32;
    let spec = valuerl_core::EnvSpec {
        task: "bench".into(),
        instruction: "Insert the chip into the slot of the PCB.".into(),
        robot_type: "bench".into(),
        fps: 10,
        action_names: (0..6).map(|i| format!("a{i}")).collect(),
        state_names: (0..6).map(|i| format!("s{i}")).collect(),
        environment_state_names: Vec::new(),
        cameras: vec!["scene".into(), "wrist".into(), "closeup".into()],
        image_size: size,
        stage_names: vec!["all".into()],
        max_steps: frames,
    };
    let mut rng = stream_rng(0);
    let mut out = Vec::new();
    for e in 0..episodes {
        let mut fs = Vec::new();
        for t in 0..frames {
            let mut img = valuerl_core::Image::new(size, size);
            for (i, px) in img.rgb.chunks_exact_mut(3).enumerate() {
                let (y, x) = (i / size as usize, i % size as usize);
                let xo = (t * 3 + e * 7) % (size as usize - 12);
                let c: [u8; 3] = if (20..32).contains(&y) && (xo..xo + 12).contains(&x) {
                    [210, 175, 40]
                } else if y >= size as usize / 2 {
                    [150, 140, 125]
                } else {
                    [52, 58, 70]
                };
                px.copy_from_slice(&c);
            }
            fs.push(valuerl_core::Frame {
                state: (0..6).map(|_| rng.gen::<f32>()).collect(),
                environment_state: Vec::new(),
                action: (0..6).map(|_| rng.gen::<f32>()).collect(),
                images: vec![img.clone(), img.clone(), img],
                reward: 0.0,
                done: t + 1 == frames,
                stage: 0,
                is_error: false,
                intervention: false,
            });
        }
        let meta = valuerl_core::EpisodeMeta {
            episode_index: e,
            task: "bench".into(),
            instruction: spec.instruction.clone(),
            operator: None,
            success: false,
            success_frame: None,
            subgoal_boundaries: vec![0],
            stage_names: vec!["all".into()],
            error_segments: vec![],
            seeds: None,
            length: frames,
            intervention_frames: 0,
        };
        out.push(valuerl_core::Episode { meta, frames: fs });
    }
    (spec, out)
}

/// Frames/s of encoding and writing `eps` with valuerl's writer, on one thread.
fn write_rate(spec: &valuerl_core::EnvSpec, eps: Vec<valuerl_core::Episode>) -> Result<f64> {
    let dir = std::env::temp_dir().join(format!("valuerl-bench-write-{}", std::process::id()));
    let n: usize = eps.iter().map(|e| e.frames.len()).sum();
    let t0 = Instant::now();
    let mut w = valuerl_data::DatasetWriter::create(&dir, spec, true)?;
    for ep in eps {
        w.append(&valuerl_data::encode_episode(ep)?)?;
    }
    w.finish()?;
    let secs = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(n as f64 / secs)
}

fn steps_per_s<E: Env>(env: &mut E, steps: usize) -> f64 {
    use rand::Rng;
    let mut rng = stream_rng(7);
    let dim = env.spec().action_dim();
    let actions: Vec<Vec<f32>> = (0..1024)
        .map(|_| (0..dim).map(|_| rng.gen_range(-5.0..5.0)).collect())
        .collect();
    env.reset(1);
    let t0 = Instant::now();
    let mut seed = 1;
    for i in 0..steps {
        let r = env.step(&actions[i % actions.len()]);
        if r.terminated || r.truncated {
            seed += 1;
            env.reset(seed);
        }
    }
    steps as f64 / t0.elapsed().as_secs_f64()
}

pub fn run(a: BenchArgs) -> Result<()> {
    let mut rows: Vec<(String, f64, &str)> = Vec::new();
    let size = a.image_size;
    let mut chip = ChipEnv::new(ChipConfig {
        render: false,
        image_size: size,
        ..Default::default()
    });
    rows.push((
        "chip-insertion simulation (no render)".into(),
        steps_per_s(&mut chip, a.steps),
        "steps/s",
    ));
    let mut block = BlockEnv::new(BlockConfig {
        render: false,
        image_size: size,
        ..Default::default()
    });
    rows.push((
        "block-disassembly simulation (no render)".into(),
        steps_per_s(&mut block, a.steps),
        "steps/s",
    ));
    let mut chip = ChipEnv::new(ChipConfig {
        render: true,
        image_size: size,
        ..Default::default()
    });
    chip.reset(3);
    let t0 = Instant::now();
    for _ in 0..a.renders {
        std::hint::black_box(chip.observe());
    }
    rows.push((
        format!("chip-insertion three-view {size}px render"),
        a.renders as f64 / t0.elapsed().as_secs_f64(),
        "obs/s",
    ));
    let mut block = BlockEnv::new(BlockConfig {
        render: true,
        image_size: size,
        ..Default::default()
    });
    block.reset(3);
    let t0 = Instant::now();
    for _ in 0..a.renders {
        std::hint::black_box(block.observe());
    }
    rows.push((
        format!("block-disassembly three-view {size}px render"),
        a.renders as f64 / t0.elapsed().as_secs_f64(),
        "obs/s",
    ));
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    for task in ["chip-insertion", "block-disassembly"] {
        for threads in [1, cores] {
            let dir = std::env::temp_dir().join(format!(
                "valuerl-bench-{}-{task}-{threads}",
                std::process::id()
            ));
            let args = crate::dataset::GenerateArgs {
                task: task.into(),
                episodes: Some(a.episodes),
                hours: None,
                mix: "expert=0.2,average=0.5,novice=0.3".into(),
                seed: 0,
                out: dir.clone(),
                threads,
                image_size: size,
                overwrite: true,
                video: None,
                actuation_noise: None,
            };
            let t0 = Instant::now();
            let root = crate::dataset::generate(&args, false)?;
            let secs = t0.elapsed().as_secs_f64();
            let frames = valuerl_data::Dataset::open(&root)?.total_frames();
            let _ = std::fs::remove_dir_all(&root);
            rows.push((
                format!("{task} dataset generation, {threads} thread(s)"),
                frames as f64 / secs,
                "frames/s",
            ));
        }
    }
    let (spec, eps) = synthetic_episodes(10, 200);
    let ours = write_rate(&spec, eps)?;
    rows.push((
        "dataset write (encode PNG + parquet), 1 thread, valuerl".into(),
        ours,
        "frames/s",
    ));
    if let Some(py) = &a.lerobot_python {
        let dir =
            std::env::temp_dir().join(format!("valuerl-bench-lerobot-{}", std::process::id()));
        let v = crate::bench_value::run_reference(
            py,
            "lerobot_write.py",
            &[dir.display().to_string(), "10".into(), "200".into()],
        );
        let _ = std::fs::remove_dir_all(&dir);
        let v = v?;
        let theirs = v["frames_per_s"].as_f64().unwrap_or(f64::NAN);
        rows.push((
            "dataset write, lerobot 0.4.4 (same data)".into(),
            theirs,
            "frames/s",
        ));
        rows.push((
            "dataset write speed-up, valuerl / lerobot".into(),
            ours / theirs,
            "x",
        ));
    }
    if let (Some(py), true) = (&a.lerobot_python, a.video_frames > 0) {
        rows.extend(video_decode(py, a.video_frames)?);
    }
    let torch_python = a.torch_python.as_deref().or(a.lerobot_python.as_deref());
    if a.value_steps > 0 {
        rows.extend(crate::bench_value::run(
            &a.value_preset,
            a.value_steps,
            torch_python,
        )?);
    }
    if a.policy_calls > 0 {
        rows.extend(crate::bench_policy::run(
            a.policy_calls,
            a.ddim_steps,
            torch_python,
        )?);
    }
    if a.policy_train_steps > 0 {
        for preset in &a.policy_train_presets {
            rows.extend(crate::bench_policy::run_train(
                preset,
                a.policy_train_steps,
                torch_python,
            )?);
        }
    }
    if a.online_rollouts > 0 {
        rows.extend(crate::bench_online::run(
            a.online_rollouts,
            a.adapter_steps,
        )?);
    }
    // The CPU and the matmul kernels decide both the speed and the rounding of the figures.
    let machine = valuerl_nn::Machine::current();
    if a.json {
        let figures: Vec<_> = rows
            .iter()
            .map(|(n, x, u)| serde_json::json!({"name": n, "value": x, "unit": u}))
            .collect();
        let v = serde_json::json!({"machine": machine, "figures": figures});
        crate::stdout::outln!("{}", serde_json::to_string_pretty(&v)?)?;
    } else {
        crate::stdout::outln!("machine: {machine}")?;
        for (n, x, u) in &rows {
            if *u == "x" || *u == "ms" || *u == "loss" {
                crate::stdout::outln!("{n:<56} {x:>14.2} {u}")?;
            } else {
                crate::stdout::outln!("{n:<56} {x:>14.0} {u}")?;
            }
        }
    }
    Ok(())
}
