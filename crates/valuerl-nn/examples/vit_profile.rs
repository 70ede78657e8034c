//! Where a ViT forward spends its time (profiling aid): the full encoder against its
//! matmuls alone, in training mode (forward, and forward + backward) and in inference mode.
//! `cargo run --release -p valuerl-nn --example vit_profile`.
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use valuerl_nn::{DType, Device, ParamStore, Tensor, VisionEncoder, VitConfig};
fn main() -> valuerl_nn::Result<()> {
    let dev = Device::Cpu;
    let cfg = VitConfig::default();
    let mut store = ParamStore::new(0, &dev);
    let vit = VisionEncoder::new(store.root(), &cfg)?;
    let b: usize = std::env::var("VIT_BATCH")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(64);
    let x = Tensor::ones((b, 3, 64, 64), DType::F32, &dev)?;
    let time = |label: &str, f: &dyn Fn() -> valuerl_nn::Result<()>| -> valuerl_nn::Result<()> {
        f()?;
        let t0 = Instant::now();
        for _ in 0..5 {
            f()?;
        }
        println!(
            "{label}: {:.1} ms per {b} images",
            t0.elapsed().as_secs_f64() / 5.0 * 1e3
        );
        Ok(())
    };
    // `vit_profile train` times only forward + backward (for `perf record`).
    if std::env::args().nth(1).as_deref() == Some("train") {
        for _ in 0..20 {
            vit.forward(&x)?.sqr()?.sum_all()?.backward()?;
        }
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("infer") {
        for _ in 0..40 {
            valuerl_nn::inference(|| vit.forward(&x))?;
        }
        return Ok(());
    }
    time("vit forward, training mode", &|| {
        vit.forward(&x).map(|_| ())
    })?;
    time("vit forward + backward, training mode", &|| {
        let y = vit.forward(&x)?;
        y.sqr()?.sum_all()?.backward()?;
        Ok(())
    })?;
    time("vit forward, inference mode", &|| {
        valuerl_nn::inference(|| vit.forward(&x)).map(|_| ())
    })?;
    // The matmuls of one forward: per layer q, k, v, o (t x d x d), scores and weighted sum
    // (t x t x d per head-batch), MLP (t x d x 2d twice), plus the patch embedding.
    let (t, d, h) = (cfg.num_patches(), cfg.dim, cfg.mlp_hidden());
    let tok = Tensor::ones((b * t, d), DType::F32, &dev)?;
    let wdd = Tensor::ones((d, d), DType::F32, &dev)?;
    let wdh = Tensor::ones((d, h), DType::F32, &dev)?;
    let whd = Tensor::ones((h, d), DType::F32, &dev)?;
    let hid = Tensor::ones((b * t, h), DType::F32, &dev)?;
    let heads = cfg.heads;
    let q = Tensor::ones((b * heads, t, d / heads), DType::F32, &dev)?;
    let kt = Tensor::ones((b * heads, d / heads, t), DType::F32, &dev)?;
    let att = Tensor::ones((b * heads, t, t), DType::F32, &dev)?;
    let patches = Tensor::ones((b * t, 3 * cfg.patch * cfg.patch), DType::F32, &dev)?;
    let wp = Tensor::ones((3 * cfg.patch * cfg.patch, d), DType::F32, &dev)?;
    time("matmuls alone", &|| {
        patches.matmul(&wp)?;
        for _ in 0..cfg.depth {
            for _ in 0..4 {
                tok.matmul(&wdd)?;
            }
            q.matmul(&kt)?;
            att.matmul(&q)?;
            tok.matmul(&wdh)?;
            hid.matmul(&whd)?;
        }
        Ok(())
    })?;
    Ok(())
}
