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
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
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
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(n, x, u)| serde_json::json!({"name": n, "value": x, "unit": u}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (n, x, u) in &rows {
            println!("{n:<50} {x:>14.0} {u}");
        }
    }
    Ok(())
}
