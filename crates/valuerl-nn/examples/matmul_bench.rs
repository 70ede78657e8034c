//! Matmul and elementwise throughput of the tensor backend on this CPU (profiling aid):
//! `cargo run --release -p valuerl-nn --example matmul_bench`.
use std::time::Instant;
use valuerl_nn::{Device, Tensor};
fn main() -> valuerl_nn::Result<()> {
    let dev = Device::Cpu;
    for (m, k, n, reps) in [
        (4096usize, 128usize, 384usize, 50usize),
        (512, 128, 128, 500),
        (64, 64, 64, 5000),
    ] {
        let a = Tensor::ones((m, k), valuerl_nn::DType::F32, &dev)?;
        let b = Tensor::ones((k, n), valuerl_nn::DType::F32, &dev)?;
        let _ = a.matmul(&b)?;
        let t0 = Instant::now();
        for _ in 0..reps {
            let _ = a.matmul(&b)?;
        }
        let s = t0.elapsed().as_secs_f64();
        println!(
            "matmul {m}x{k}x{n}: {:.1} GFLOP/s, {:.1} us/call",
            2.0 * (m * k * n * reps) as f64 / s / 1e9,
            s / reps as f64 * 1e6
        );
    }
    let x = Tensor::ones((4096, 128), valuerl_nn::DType::F32, &dev)?;
    let t0 = Instant::now();
    for _ in 0..200 {
        let _ = (x.exp()? + 1.0)?;
    }
    println!(
        "exp + add on 512k floats: {:.1} us/call",
        t0.elapsed().as_secs_f64() / 200.0 * 1e6
    );
    Ok(())
}
