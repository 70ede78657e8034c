//! Where the value estimator's annotation forward spends its time (profiling aid): the
//! default model (`short-history`, or the preset named by `VALUE_PRESET`) on random inputs of
//! a real batch's shapes (three cameras, the preset's history frames, the chip instruction),
//! timed in inference mode. `infer` runs only the timed loop (`VALUE_PASSES` passes, for
//! `perf record`).
//! `cargo run --release -p valuerl-value --example value_profile [infer]`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::time::Instant;
use valuerl_core::rng::stream_rng;
use valuerl_nn::Device;
use valuerl_value::config::ValueConfig;
use valuerl_value::model::Inputs;

fn main() {
    let preset = std::env::var("VALUE_PRESET").unwrap_or_else(|_| "short-history".into());
    let b: usize = std::env::var("VALUE_BATCH")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(32);
    let mut cfg = ValueConfig::preset(&preset).unwrap();
    cfg.model.cameras = vec!["scene".into(), "wrist".into(), "closeup".into()];
    cfg.model.history_camera = "scene".into();
    let (model, _store) = valuerl_value::train::build(&cfg, &Device::Cpu).unwrap();
    let mut rng = stream_rng(1);
    let x = Inputs::random(
        &model,
        &cfg.model,
        b,
        "Insert the chip into the slot of the PCB.",
        &mut rng,
    )
    .unwrap();
    let pass = || model.infer(&x).unwrap();
    let n = if std::env::args().nth(1).as_deref() == Some("infer") {
        std::env::var("VALUE_PASSES")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(60)
    } else {
        pass();
        10
    };
    let t0 = Instant::now();
    for _ in 0..n {
        std::hint::black_box(pass());
    }
    let dt = t0.elapsed().as_secs_f64() / n as f64;
    println!(
        "{preset}: {:.1} ms per batch of {b} ({:.0} frames/s)",
        dt * 1e3,
        b as f64 / dt
    );
}
