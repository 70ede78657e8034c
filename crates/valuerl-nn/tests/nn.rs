//! Integration tests: gradients reach every parameter, finite differences agree with
//! autograd, seeding is bit-exact, checkpoints round-trip, optimiser state resumes exactly.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use valuerl_nn::attention::{CrossBlock, TransformerBlock};
use valuerl_nn::checkpoint::{self, write_tensors};
use valuerl_nn::layers::{Activation, LayerNorm, Mlp};
use valuerl_nn::perceiver::{PerceiverConfig, PerceiverResampler, PerceiverVariant};
use valuerl_nn::text::{masked_mean_pool, TextConfig, TextEncoder};
use valuerl_nn::vit::{VisionEncoder, VitConfig};
use valuerl_nn::{
    named_rng, normal_tensor, uniform_tensor, AdamW, AdamWConfig, DType, Device, NnError,
    ParamStore, Result, Tensor,
};

const DEV: Device = Device::Cpu;

fn randn(name: &str, shape: &[usize], dtype: DType) -> Tensor {
    normal_tensor(&mut named_rng(99, name), shape, &DEV, dtype).unwrap()
}

/// A loss that is not invariant under a final layer norm: `sum(R*y) + 0.5 sum((R*y)^2)`.
/// (Plain `sum(y^2)` of a layer-normed `y` is constant, so its gradient upstream is 0.)
fn proj_loss(y: &Tensor) -> Result<Tensor> {
    let r = randn(&format!("proj{:?}", y.dims()), y.dims(), y.dtype());
    let ry = (y * r)?;
    Ok((ry.sum_all()? + (ry.sqr()?.sum_all()? * 0.5)?)?)
}

fn loss_value(f: &dyn Fn() -> Result<Tensor>) -> f64 {
    f().unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// Parameters whose gradient is exactly zero by construction: a key bias adds the same
/// `q . b_k` to every score of a query row, which softmax ignores.
fn structurally_zero(name: &str) -> bool {
    name.ends_with("k_proj.bias")
}

/// Every parameter gets a non-zero gradient, and for a few entries of every parameter
/// the central finite difference (f64, h = 1e-5) matches autograd.
fn check_module(store: &ParamStore, f: &dyn Fn() -> Result<Tensor>) {
    assert_eq!(store.dtype(), DType::F64);
    let loss = f().unwrap();
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (name, var) in store.named() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let gv: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let norm: f64 = gv.iter().map(|x| x.abs()).sum();
        if structurally_zero(&name) {
            assert!(
                norm < 1e-8,
                "{name} should have a zero gradient, got {norm}"
            );
        } else {
            assert!(norm > 0.0, "zero gradient for {name}");
        }
        let orig: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let n = orig.len();
        let mut idx = vec![0, n / 2, n - 1];
        // Also check the entry with the largest gradient.
        let imax = (0..n)
            .max_by(|&a, &b| gv[a].abs().total_cmp(&gv[b].abs()))
            .unwrap_or(0);
        idx.push(imax);
        idx.dedup();
        let h = 1e-5;
        for &i in &idx {
            let mut p = orig.clone();
            p[i] = orig[i] + h;
            var.set(&Tensor::from_vec(p.clone(), var.dims(), &DEV).unwrap())
                .unwrap();
            let lp = loss_value(f);
            p[i] = orig[i] - h;
            var.set(&Tensor::from_vec(p, var.dims(), &DEV).unwrap())
                .unwrap();
            let lm = loss_value(f);
            var.set(&Tensor::from_vec(orig.clone(), var.dims(), &DEV).unwrap())
                .unwrap();
            let fd = (lp - lm) / (2.0 * h);
            let an = gv[i];
            let tol = 1e-6 + 2e-4 * fd.abs().max(an.abs());
            assert!(
                (fd - an).abs() <= tol,
                "{name}[{i}]: finite difference {fd} vs autograd {an}"
            );
            checked += 1;
        }
    }
    assert!(checked > 0);
}

fn f64_store(seed: u64) -> ParamStore {
    ParamStore::with_dtype(seed, &DEV, DType::F64).unwrap()
}

fn small_vit() -> VitConfig {
    VitConfig {
        image_size: 8,
        patch: 4,
        channels: 3,
        dim: 8,
        depth: 2,
        heads: 2,
        mlp_ratio: 2.0,
        activation: Activation::GeluTanh,
    }
}

#[test]
fn layer_norm_gradients_and_matches_candle_forward() {
    let mut s = f64_store(1);
    let ln = LayerNorm::new(s.pp("ln"), 6).unwrap();
    let x = randn("x", &[2, 3, 6], DType::F64);
    check_module(&s, &|| proj_loss(&ln.forward(&x)?));
    // Same forward values as candle's fused layer_norm (which has no backward; f32 only).
    let mut s32 = ParamStore::new(1, &DEV);
    let ln32 = LayerNorm::new(s32.pp("ln"), 6).unwrap();
    let x = x.to_dtype(DType::F32).unwrap();
    let w = Tensor::ones(6, DType::F32, &DEV).unwrap();
    let b = Tensor::zeros(6, DType::F32, &DEV).unwrap();
    let fused = candle_nn::ops::layer_norm(&x, &w, &b, 1e-6).unwrap();
    let d: f32 = (ln32.forward(&x).unwrap() - fused)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(d < 1e-5, "{d}");
}

#[test]
fn mlp_gradients_all_activations() {
    for act in [Activation::GeluErf, Activation::GeluTanh, Activation::Relu] {
        let mut s = f64_store(2);
        let mlp = Mlp::new(s.pp("mlp"), 5, 7, act).unwrap();
        let x = randn("x", &[3, 5], DType::F64);
        check_module(&s, &|| proj_loss(&mlp.forward(&x)?));
    }
}

#[test]
fn transformer_block_gradients_with_mask() {
    let mut s = f64_store(3);
    let blk = TransformerBlock::new(s.pp("blk"), 8, 2, 16, Activation::GeluTanh).unwrap();
    let x = randn("x", &[2, 4, 8], DType::F64);
    let mask = Tensor::new(&[[1f64, 1., 1., 0.], [1., 1., 1., 1.]], &DEV).unwrap();
    assert_eq!(blk.forward(&x, Some(&mask)).unwrap().dims(), &[2, 4, 8]);
    check_module(&s, &|| proj_loss(&blk.forward(&x, Some(&mask))?));
}

#[test]
fn cross_block_gradients() {
    let mut s = f64_store(4);
    let blk = CrossBlock::new(s.pp("cb"), 8, 2, 12, Activation::GeluErf).unwrap();
    let x = randn("x", &[2, 3, 8], DType::F64);
    let ctx = randn("ctx", &[2, 5, 8], DType::F64);
    let cmask = Tensor::new(&[[1f64, 1., 0., 0., 0.], [1., 1., 1., 1., 1.]], &DEV).unwrap();
    assert_eq!(
        blk.forward(&x, &ctx, None, Some(&cmask)).unwrap().dims(),
        &[2, 3, 8]
    );
    check_module(&s, &|| {
        proj_loss(&blk.forward(&x, &ctx, None, Some(&cmask))?)
    });
}

#[test]
fn vit_gradients() {
    let mut s = f64_store(5);
    let vit = VisionEncoder::new(s.pp("vision"), &small_vit()).unwrap();
    let img = uniform_tensor(
        &mut named_rng(5, "img"),
        &[2, 3, 8, 8],
        0.0,
        1.0,
        &DEV,
        DType::F64,
    )
    .unwrap();
    assert_eq!(vit.forward(&img).unwrap().dims(), &[2, 4, 8]);
    check_module(&s, &|| proj_loss(&vit.forward(&img)?));
}

#[test]
fn text_encoder_gradients() {
    let mut s = f64_store(6);
    let cfg = TextConfig {
        max_len: 12,
        dim: 8,
        depth: 1,
        heads: 2,
        mlp_ratio: 2.0,
        activation: Activation::GeluTanh,
    };
    let enc = TextEncoder::new(s.pp("text"), &cfg).unwrap();
    let (ids, mask) = enc
        .tokenize(&["pick up", "put the block down now"])
        .unwrap();
    assert_eq!(ids.dims(), &[2, 12]);
    assert_eq!(enc.forward(&ids, Some(&mask)).unwrap().dims(), &[2, 12, 8]);
    check_module(&s, &|| {
        let h = enc.forward(&ids, Some(&mask))?;
        proj_loss(&(masked_mean_pool(&h, &mask)? + h.mean(1)?)?)
    });
}

#[test]
fn perceiver_gradients_both_variants() {
    for variant in [PerceiverVariant::Full, PerceiverVariant::Bare] {
        let mut s = f64_store(7);
        let cfg = PerceiverConfig {
            num_queries: 3,
            dim: 8,
            heads: 2,
            depth: 2,
            variant,
            ..PerceiverConfig::default()
        };
        let p = PerceiverResampler::new(s.pp("perceiver"), &cfg).unwrap();
        let x = randn("x", &[2, 5, 8], DType::F64);
        let mask = Tensor::new(&[[1f64, 1., 1., 0., 0.], [1., 1., 1., 1., 1.]], &DEV).unwrap();
        assert_eq!(p.forward(&x, Some(&mask)).unwrap().dims(), &[2, 3, 8]);
        check_module(&s, &|| proj_loss(&p.forward(&x, Some(&mask))?));
    }
}

#[test]
fn f32_gradients_reach_every_vit_and_perceiver_param() {
    // The production dtype: gradient presence and non-zero in f32 too.
    let mut s = ParamStore::new(8, &DEV);
    let vit = VisionEncoder::new(s.pp("vision"), &small_vit()).unwrap();
    let per = PerceiverResampler::new(
        s.pp("perceiver"),
        &PerceiverConfig {
            num_queries: 4,
            dim: 8,
            heads: 2,
            ..PerceiverConfig::default()
        },
    )
    .unwrap();
    let img = uniform_tensor(
        &mut named_rng(1, "img"),
        &[2, 3, 8, 8],
        0.0,
        1.0,
        &DEV,
        DType::F32,
    )
    .unwrap();
    let loss = proj_loss(&per.forward(&vit.forward(&img).unwrap(), None).unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    for (name, var) in s.named() {
        let g = grads.get(var.as_tensor()).unwrap();
        let n: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(
            structurally_zero(&name) || n > 0.0,
            "zero gradient for {name}"
        );
    }
}

fn build_model(seed: u64) -> (ParamStore, VisionEncoder, PerceiverResampler) {
    let mut s = ParamStore::new(seed, &DEV);
    let vit = VisionEncoder::new(s.pp("vision"), &small_vit()).unwrap();
    let per = PerceiverResampler::new(
        s.pp("perceiver"),
        &PerceiverConfig {
            num_queries: 4,
            dim: 8,
            heads: 2,
            ..PerceiverConfig::default()
        },
    )
    .unwrap();
    (s, vit, per)
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

fn store_bits(s: &ParamStore) -> Vec<(String, Vec<u32>)> {
    s.named()
        .into_iter()
        .map(|(n, v)| (n, bits(v.as_tensor())))
        .collect()
}

fn test_images() -> Tensor {
    uniform_tensor(
        &mut named_rng(3, "img"),
        &[2, 3, 8, 8],
        0.0,
        1.0,
        &DEV,
        DType::F32,
    )
    .unwrap()
}

#[test]
fn same_seed_bit_identical_weights_and_outputs() {
    let (a, va, pa) = build_model(42);
    let (b, vb, pb) = build_model(42);
    let (c, _, _) = build_model(43);
    assert_eq!(store_bits(&a), store_bits(&b));
    assert_ne!(store_bits(&a), store_bits(&c));
    let img = test_images();
    let ya = pa.forward(&va.forward(&img).unwrap(), None).unwrap();
    let yb = pb.forward(&vb.forward(&img).unwrap(), None).unwrap();
    assert_eq!(bits(&ya), bits(&yb));
}

#[test]
fn checkpoint_round_trip_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let (a, va, pa) = build_model(1);
    checkpoint::save(&a, &path).unwrap();
    let (mut b, vb, pb) = build_model(2);
    assert_ne!(store_bits(&a), store_bits(&b));
    let rep = checkpoint::load(&mut b, &path).unwrap();
    assert_eq!(rep.loaded.len(), a.len());
    assert!(rep.unused_keys.is_empty());
    assert_eq!(store_bits(&a), store_bits(&b));
    let img = test_images();
    let ya = pa.forward(&va.forward(&img).unwrap(), None).unwrap();
    let yb = pb.forward(&vb.forward(&img).unwrap(), None).unwrap();
    assert_eq!(bits(&ya), bits(&yb));
}

#[test]
fn checkpoint_errors_name_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("small.safetensors");
    let mut s = ParamStore::new(0, &DEV);
    s.var("a.weight", &[2, 3], valuerl_nn::Init::Zeros).unwrap();
    checkpoint::save(&s, &path).unwrap();

    let mut missing = ParamStore::new(0, &DEV);
    missing
        .var("a.weight", &[2, 3], valuerl_nn::Init::Ones)
        .unwrap();
    missing.var("b.bias", &[3], valuerl_nn::Init::Ones).unwrap();
    let err = checkpoint::load(&mut missing, &path).unwrap_err();
    assert!(matches!(err, NnError::MissingKey { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("b.bias") && msg.contains("small.safetensors"),
        "{msg}"
    );
    // Nothing was changed by the failed load.
    let a: Vec<f32> = missing
        .get("a.weight")
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(a.iter().all(|&x| x == 1.0));

    let mut wrong = ParamStore::new(0, &DEV);
    wrong
        .var("a.weight", &[3, 2], valuerl_nn::Init::Ones)
        .unwrap();
    let err = checkpoint::load(&mut wrong, &path).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("a.weight")
            && msg.contains("small.safetensors")
            && msg.contains("[2, 3]")
            && msg.contains("[3, 2]"),
        "{msg}"
    );
}

#[test]
fn load_external_weights_with_key_map_and_freeze() {
    // An "upstream" file: SigLIP-style names, conv patch weight [dim, c, p, p], bf16 data.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("siglip.safetensors");
    let (src, _, _) = build_model(11);
    let mut upstream = Vec::new();
    for (name, var) in src.named() {
        let Some(rest) = name.strip_prefix("vision.") else {
            continue;
        };
        let mut t = var.as_tensor().clone();
        if rest == "embeddings.patch_embedding.weight" {
            t = t.reshape((8, 3, 4, 4)).unwrap();
        }
        upstream.push((format!("vision_model.{rest}"), t));
    }
    upstream.push((
        "text_model.unused".to_string(),
        Tensor::zeros(2, DType::F32, &DEV).unwrap(),
    ));
    write_tensors(&path, &upstream, Default::default()).unwrap();

    // Reshape the conv weight into the linear layout, as a SigLIP loader would.
    let (mut tensors, _) = checkpoint::read_tensors(&path).unwrap();
    for (n, t) in &mut tensors {
        if n.ends_with("patch_embedding.weight") {
            *t = checkpoint::conv_patch_weight_to_linear(t).unwrap();
        }
    }
    let fixed = dir.path().join("siglip-linear.safetensors");
    write_tensors(&fixed, &tensors, Default::default()).unwrap();

    let (mut dst, vit, per) = build_model(12);
    let rep = checkpoint::load_frozen(&mut dst, &fixed, "vision", |n| {
        n.replacen("vision.", "vision_model.", 1)
    })
    .unwrap();
    assert_eq!(rep.unused_keys, vec!["text_model.unused".to_string()]);
    for (name, var) in src.named() {
        let got = bits(dst.get(&name).unwrap().as_tensor());
        if name.starts_with("vision.") {
            assert_eq!(got, bits(var.as_tensor()), "{name}");
            assert!(dst.is_frozen(&name));
        } else {
            assert!(!dst.is_frozen(&name));
        }
    }
    // Only the perceiver stays trainable.
    assert!(dst
        .named_trainable()
        .iter()
        .all(|(n, _)| n.starts_with("perceiver.")));
    let _ = per
        .forward(&vit.forward(&test_images()).unwrap(), None)
        .unwrap();
}

#[test]
fn optimizer_resume_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let img = test_images();
    let cfg = AdamWConfig {
        lr: 1e-2,
        beta1: 0.9,
        beta2: 0.95,
        eps: 1e-8,
        weight_decay: 0.1,
    };
    let train =
        |s: &ParamStore, opt: &mut AdamW, vit: &VisionEncoder, per: &PerceiverResampler, n| {
            for _ in 0..n {
                let y = per.forward(&vit.forward(&img).unwrap(), None).unwrap();
                let loss = proj_loss(&y).unwrap();
                let mut g = loss.backward().unwrap();
                valuerl_nn::clip_grad_norm(&mut g, &s.trainable_vars(), 1.0).unwrap();
                opt.step(&g).unwrap();
            }
        };
    let (a, va, pa) = build_model(5);
    let mut oa = AdamW::new(&a, cfg.clone()).unwrap();
    let before = store_bits(&a);
    train(&a, &mut oa, &va, &pa, 3);
    assert_ne!(before, store_bits(&a));
    let pp = dir.path().join("p.safetensors");
    let op = dir.path().join("o.safetensors");
    checkpoint::save(&a, &pp).unwrap();
    oa.save_state(&op).unwrap();
    train(&a, &mut oa, &va, &pa, 2);

    let (mut b, vb, pb) = build_model(6);
    checkpoint::load(&mut b, &pp).unwrap();
    let mut ob = AdamW::new(&b, AdamWConfig::default()).unwrap();
    ob.load_state(&op).unwrap();
    assert_eq!(ob.step_count(), 3);
    assert_eq!(ob.config(), &cfg);
    train(&b, &mut ob, &vb, &pb, 2);
    assert_eq!(store_bits(&a), store_bits(&b));
}

#[test]
fn frozen_params_are_not_updated() {
    let (mut s, vit, per) = build_model(9);
    s.freeze("vision");
    let before = store_bits(&s);
    let mut opt = AdamW::new(&s, AdamWConfig::default()).unwrap();
    let y = per
        .forward(&vit.forward(&test_images()).unwrap(), None)
        .unwrap();
    opt.backward_step(&proj_loss(&y).unwrap()).unwrap();
    for ((n, b0), (_, b1)) in before.iter().zip(store_bits(&s)) {
        if n.starts_with("vision.") {
            assert_eq!(b0, &b1, "{n} changed");
        } else if !structurally_zero(n) {
            assert_ne!(b0, &b1, "{n} did not change");
        }
    }
}

#[test]
fn resumed_log_keeps_the_lines_up_to_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("metrics.jsonl");
    valuerl_nn::trim_log_to_step(&log, 3).unwrap(); // no log yet: nothing to do
    let lines: String = (1..=6)
        .map(|s| format!("{{\"step\":{s},\"loss\":0.5}}\n"))
        .chain(["not json\n".to_string()])
        .collect();
    std::fs::write(&log, lines).unwrap();
    valuerl_nn::trim_log_to_step(&log, 3).unwrap();
    let kept = std::fs::read_to_string(&log).unwrap();
    assert_eq!(
        kept,
        "{\"step\":1,\"loss\":0.5}\n{\"step\":2,\"loss\":0.5}\n{\"step\":3,\"loss\":0.5}\n"
    );
    assert!(
        !dir.path().join("metrics.tmp").exists(),
        "the write is atomic"
    );
}

#[test]
fn fast_inference_gelu_matches_candles_gelu() {
    let x = (randn("gelu", &[4, 257], DType::F32) * 6.0).unwrap();
    let extreme = Tensor::new(
        &[-100f32, -20.0, -1e-4, 0.0, 1e-4, 20.0, 100.0],
        &Device::Cpu,
    )
    .unwrap()
    .unsqueeze(0)
    .unwrap();
    for t in [x, extreme] {
        let slow = t
            .gelu()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let fast = valuerl_nn::inference(|| Activation::GeluTanh.apply(&t))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (a, b) in slow.iter().zip(&fast) {
            assert!(b.is_finite());
            assert!((a - b).abs() <= 2e-6 * (1.0 + a.abs()), "{a} vs {b}");
        }
    }
}

/// Byte-flip fuzzing of the checkpoint loader: 300 seeded corruptions (1 to 8 random bytes
/// overwritten, or the file truncated) of a real checkpoint; loading must return a result,
/// never panic.
#[test]
fn corrupted_checkpoints_never_panic_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let dev = Device::Cpu;
    let mut s = ParamStore::new(3, &dev);
    s.var(
        "layer.weight",
        &[4, 3],
        valuerl_nn::Init::Normal { std: 1.0 },
    )
    .unwrap();
    s.var("layer.bias", &[4], valuerl_nn::Init::Zeros).unwrap();
    valuerl_nn::save(&s, &path).unwrap();
    let original = std::fs::read(&path).unwrap();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut loaded, mut refused) = (0, 0);
    for case in 0..300 {
        let mut bytes = original.clone();
        if next().is_multiple_of(5) {
            let keep = (next() % bytes.len() as u64) as usize;
            bytes.truncate(keep);
        } else {
            for _ in 0..1 + next() % 8 {
                let i = (next() % bytes.len() as u64) as usize;
                bytes[i] = next() as u8;
            }
        }
        std::fs::write(&path, &bytes).unwrap();
        let mut target = ParamStore::new(3, &dev);
        target
            .var(
                "layer.weight",
                &[4, 3],
                valuerl_nn::Init::Normal { std: 1.0 },
            )
            .unwrap();
        target
            .var("layer.bias", &[4], valuerl_nn::Init::Zeros)
            .unwrap();
        let p = path.clone();
        let load = std::panic::AssertUnwindSafe(move || valuerl_nn::load(&mut target, &p).is_ok());
        match std::panic::catch_unwind(load) {
            Ok(true) => loaded += 1,
            Ok(false) => refused += 1,
            Err(_) => panic!("case {case}: a corrupted checkpoint panicked the loader"),
        }
    }
    eprintln!("300 corrupted checkpoints: {loaded} loaded, {refused} refused, 0 panics");
}
