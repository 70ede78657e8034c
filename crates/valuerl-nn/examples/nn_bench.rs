//! Micro-benchmark: forward + backward samples/s of a ViT (64 px, patch 8, dim 128,
//! depth 2) followed by a Perceiver resampler (8 queries), batch 32, on the CPU.
//!
//! Run with `cargo run --release -p valuerl-nn --example nn_bench [iters]`.

use std::time::Instant;

use valuerl_nn::{
    named_rng, uniform_tensor, AdamW, AdamWConfig, DType, Device, ParamStore, PerceiverConfig,
    PerceiverResampler, Result, VisionEncoder, VitConfig,
};

fn main() -> Result<()> {
    let iters: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let dev = Device::Cpu;
    let batch = 32;
    let mut store = ParamStore::new(0, &dev);
    let vit_cfg = VitConfig::default();
    let vit = VisionEncoder::new(store.pp("vision"), &vit_cfg)?;
    let per = PerceiverResampler::new(store.pp("perceiver"), &PerceiverConfig::default())?;
    let mut opt = AdamW::new(&store, AdamWConfig::default())?;
    let images = uniform_tensor(
        &mut named_rng(1, "bench"),
        &[batch, 3, vit_cfg.image_size, vit_cfg.image_size],
        0.0,
        1.0,
        &dev,
        DType::F32,
    )?;
    println!(
        "params: {} ({} tensors); batch {batch}; threads {}",
        store.num_params(),
        store.len(),
        candle_core::utils::get_num_threads()
    );
    let step = |opt: &mut AdamW, with_opt: bool| -> Result<(f64, f64)> {
        let t0 = Instant::now();
        let y = per.forward(&vit.forward(&images)?, None)?;
        let loss = y.sqr()?.mean_all()?;
        let _ = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        if with_opt {
            opt.step(&grads)?;
        }
        let t2 = Instant::now();
        Ok(((t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64()))
    };
    step(&mut opt, false)?; // warm-up
    let (mut fwd, mut bwd) = (0.0, 0.0);
    for _ in 0..iters {
        let (f, b) = step(&mut opt, false)?;
        fwd += f;
        bwd += b;
    }
    let total = fwd + bwd;
    println!(
        "forward {:.1} ms, backward {:.1} ms per batch; forward+backward {:.1} samples/s",
        1e3 * fwd / iters as f64,
        1e3 * bwd / iters as f64,
        (iters * batch) as f64 / total
    );
    let t0 = Instant::now();
    for _ in 0..iters {
        step(&mut opt, true)?;
    }
    println!(
        "with AdamW step: {:.1} samples/s",
        (iters * batch) as f64 / t0.elapsed().as_secs_f64()
    );
    Ok(())
}
