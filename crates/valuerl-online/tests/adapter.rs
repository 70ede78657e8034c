//! Integration tests of the residual adapter and its loss (§3.3, appendix C.3): parameter
//! count, a gradient for every parameter, a finite-difference check of forward + loss, a
//! short training run on a synthetic problem (the correction is learned, the gate opens on
//! online High samples and stays closed on offline ones) and a frozen base policy that
//! training leaves bit-identical.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use valuerl_nn::{
    named_rng, normal_tensor, AdamW, AdamWConfig, DType, Device, Linear, ParamStore, Tensor,
};
use valuerl_online::{
    adapter_loss, AdapterConfig, AdapterLossConfig, AdapterOutput, ResidualAdapter, SampleKind,
};

const WC: usize = 8;
const S: usize = 3;
const A: usize = 2;
const H: usize = 4;
const T: usize = 3;

fn randn(seed: u64, name: &str, shape: &[usize], dtype: DType) -> Tensor {
    normal_tensor(&mut named_rng(seed, name), shape, &Device::Cpu, dtype).unwrap()
}

fn tiny(store: &mut ParamStore) -> ResidualAdapter {
    let cfg = AdapterConfig::preset("tiny").unwrap();
    ResidualAdapter::new(store.root(), &cfg, WC, S, A, H).unwrap()
}

/// Replaces the zero-initialised heads by random values, so that gradients reach every
/// parameter upstream of them.
fn perturb_heads(store: &ParamStore, width: usize) {
    let dt = store.dtype();
    let set = |name: &str, shape: &[usize], scale: f64| {
        let v = (randn(77, name, shape, dt) * scale).unwrap();
        store.set(name, &v).unwrap();
    };
    set("residual_head.weight", &[A, width], 0.5);
    set("residual_head.bias", &[A], 0.5);
    set("gate_head.weight", &[1, width], 0.5);
}

/// A batch of 6 samples with every category and some padding.
struct Batch {
    context: Tensor,
    context_mask: Tensor,
    state: Tensor,
    base: Tensor,
    target: Tensor,
    kinds: Vec<SampleKind>,
    step_mask: Tensor,
}

fn mixed_batch(dtype: DType) -> Batch {
    let d = Device::Cpu;
    let b = 6;
    let context_mask = Tensor::new(
        &[
            [1f32, 1., 1.],
            [1., 1., 0.],
            [1., 0., 0.],
            [1., 1., 1.],
            [1., 1., 0.],
            [1., 1., 1.],
        ],
        &d,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap();
    let step_mask = Tensor::new(
        &[
            [1f32, 1., 1., 1.],
            [1., 1., 1., 0.],
            [1., 1., 1., 1.],
            [1., 1., 0., 0.],
            [1., 1., 1., 1.],
            [1., 1., 1., 1.],
        ],
        &d,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap();
    let base = randn(1, "base", &[b, H, A], dtype);
    Batch {
        context: randn(1, "context", &[b, T, WC], dtype),
        context_mask,
        state: randn(1, "state", &[b, S], dtype),
        target: (&base + (randn(1, "target", &[b, H, A], dtype) * 0.1).unwrap()).unwrap(),
        base,
        kinds: vec![
            SampleKind::OnlineHigh,
            SampleKind::OnlineOther,
            SampleKind::Offline,
            SampleKind::OnlineHigh,
            SampleKind::Offline,
            SampleKind::OnlineOther,
        ],
        step_mask,
    }
}

fn forward(net: &ResidualAdapter, x: &Batch) -> AdapterOutput {
    net.forward(&x.context, Some(&x.context_mask), &x.state, &x.base)
        .unwrap()
}

fn loss(net: &ResidualAdapter, x: &Batch, cfg: &AdapterLossConfig) -> Tensor {
    let out = forward(net, x);
    adapter_loss(&out, &x.base, &x.target, &x.kinds, &x.step_mask, cfg)
        .unwrap()
        .0
}

fn bits(store: &ParamStore) -> Vec<(String, Vec<u32>)> {
    store
        .named()
        .into_iter()
        .map(|(n, v)| {
            let b = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (n, b)
        })
        .collect()
}

#[test]
fn parameter_count_of_the_default_config() {
    // Default config (width W = 64, 8 latents, 2 heads, 1 layer, MLP 128, Perceiver depth 1),
    // Wc = 64, S = 6, A = 6, H = 16, counted by hand:
    //   context_proj 64*64 + 64 = 4160
    //   perceiver: queries 8*64 = 512; ln_q, ln_kv, ln_mlp, final 4 * 128 = 512;
    //              cross_attn 4 * (64*64 + 64) = 16640; mlp (64*128 + 128) + (128*64 + 64) = 16576
    //              -> 34240
    //   state_proj 6*64 + 64 = 448; action_in 6*64 + 64 = 448; step_pos 16*64 = 1024
    //   block: 2 layer norms 256 + attention 16640 + mlp 16576 = 33472
    //   out_norm 128; residual_head 64*6 + 6 = 390; gate_head 64 + 1 = 65
    //   total 74375
    let mut store = ParamStore::new(0, &Device::Cpu);
    ResidualAdapter::new(store.root(), &AdapterConfig::default(), 64, 6, 6, 16).unwrap();
    assert_eq!(store.num_params(), 74_375);
    assert_eq!(store.num_trainable_params(), 74_375);
}

#[test]
fn every_parameter_gets_a_gradient_once_the_heads_are_perturbed() {
    for preset in ["paper", "reference-code"] {
        let mut store = ParamStore::new(3, &Device::Cpu);
        let net = tiny(&mut store);
        perturb_heads(&store, net.config().width);
        let x = mixed_batch(DType::F32);
        let cfg = AdapterLossConfig::preset(preset).unwrap();
        let grads = loss(&net, &x, &cfg).backward().unwrap();
        for (name, var) in store.named_trainable() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{preset}: {name}: no gradient"));
            let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(
                n > 0.0 && n.is_finite(),
                "{preset}: {name}: gradient norm² {n}"
            );
        }
    }
}

#[test]
fn finite_difference_check_of_forward_and_loss() {
    // d loss / d p by autograd against a central difference, in f64, for one entry of a
    // parameter in every part of the network; the reference-code loss has every term.
    let mut store = ParamStore::with_dtype(5, &Device::Cpu, DType::F64).unwrap();
    let net = tiny(&mut store);
    perturb_heads(&store, net.config().width);
    let x = mixed_batch(DType::F64);
    let cfg = AdapterLossConfig::preset("reference-code").unwrap();
    let grads = loss(&net, &x, &cfg).backward().unwrap();
    for (name, entry) in [
        ("context_proj.weight", 3),
        ("perceiver.queries", 5),
        ("perceiver.layers.0.cross_attn.k_proj.weight", 7),
        ("state_proj.weight", 1),
        ("action_in.bias", 2),
        ("step_pos", 9),
        ("blocks.0.mlp.fc1.weight", 11),
        ("out_norm.weight", 4),
        ("residual_head.weight", 6),
        ("gate_head.weight", 8),
        ("gate_head.bias", 0),
    ] {
        let var = store.get(name).unwrap().clone();
        let analytic = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[entry];
        let w0 = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let h = 1e-5;
        let eval_at = |delta: f64| {
            let mut w = w0.clone();
            w[entry] += delta;
            store
                .set(
                    name,
                    &Tensor::from_vec(w, var.dims(), &Device::Cpu).unwrap(),
                )
                .unwrap();
            loss(&net, &x, &cfg).to_scalar::<f64>().unwrap()
        };
        let numeric = (eval_at(h) - eval_at(-h)) / (2.0 * h);
        eval_at(0.0);
        assert!(
            (analytic - numeric).abs() < 1e-6 * (1.0 + numeric.abs()),
            "{name}[{entry}]: autograd {analytic} vs finite difference {numeric}"
        );
        assert!(analytic != 0.0, "{name}[{entry}]: zero gradient");
    }
}

/// The synthetic problem: `n` online High samples (state feature 0 = +1) whose executed
/// action is the base action plus a fixed offset, and `n` offline samples (feature 0 = -1).
/// The last step of every other sample is padding with a garbage target.
fn synthetic(n: usize) -> Batch {
    let d = Device::Cpu;
    let b = 2 * n;
    let mut state = randn(2, "state", &[b, S], DType::F32)
        .to_vec2::<f32>()
        .unwrap();
    for (i, row) in state.iter_mut().enumerate() {
        row[0] = if i < n { 1.0 } else { -1.0 };
    }
    let state = Tensor::new(state, &d).unwrap();
    let base = randn(2, "base", &[b, H, A], DType::F32);
    let offset = Tensor::new(&[0.1f32, -0.08], &d).unwrap();
    let online = Tensor::from_vec(
        (0..b).map(|i| f32::from(u8::from(i < n))).collect(),
        (b, 1, 1),
        &d,
    )
    .unwrap();
    let mut target = base
        .broadcast_add(&online.broadcast_mul(&offset).unwrap())
        .unwrap();
    let mut mask = vec![1f32; b * H];
    for i in (0..b).step_by(2) {
        mask[i * H + H - 1] = 0.0;
        let junk = Tensor::new(&[[[5.0f32, -5.0]]], &d).unwrap();
        target = target
            .slice_assign(&[i..i + 1, H - 1..H, 0..A], &junk)
            .unwrap();
    }
    let mut kinds = vec![SampleKind::OnlineHigh; n];
    kinds.extend(vec![SampleKind::Offline; n]);
    Batch {
        context: randn(2, "context", &[b, T, WC], DType::F32),
        context_mask: Tensor::ones((b, T), DType::F32, &d).unwrap(),
        state,
        base,
        target,
        kinds,
        step_mask: Tensor::from_vec(mask, (b, H), &d).unwrap(),
    }
}

#[test]
fn training_learns_the_correction_and_opens_the_gate_only_online() {
    let mut store = ParamStore::new(21, &Device::Cpu);
    let net = tiny(&mut store);
    let x = synthetic(8);
    let cfg = AdapterLossConfig::default();
    let mut opt = AdamW::new(
        &store,
        AdamWConfig {
            lr: 3e-3,
            weight_decay: 0.0,
            ..AdamWConfig::default()
        },
    )
    .unwrap();
    let eval = |net: &ResidualAdapter| {
        let out = forward(net, &x);
        adapter_loss(&out, &x.base, &x.target, &x.kinds, &x.step_mask, &cfg)
            .unwrap()
            .1
    };
    let first = eval(&net);
    // At init the correction is 0: corr = mean(offset^2) = (0.01 + 0.0064) / 2 = 0.0082.
    assert!((first.corr - 0.0082).abs() < 1e-6, "{first:?}");
    for _ in 0..300 {
        let out = forward(&net, &x);
        let (l, _) = adapter_loss(&out, &x.base, &x.target, &x.kinds, &x.step_mask, &cfg).unwrap();
        opt.backward_step(&l).unwrap();
    }
    let last = eval(&net);
    let (g_on, g_off) = (
        last.gate_mean_online_high.unwrap(),
        last.gate_mean_offline.unwrap(),
    );
    assert!(
        last.corr < 0.1 * first.corr,
        "corr {} -> {}",
        first.corr,
        last.corr
    );
    assert!(g_on > 0.7, "gate on online High: {g_on} ({last:?})");
    assert!(g_off < 0.1, "gate on offline: {g_off} ({last:?})");
    assert!(last.keep < 1e-4, "keep {}", last.keep);
}

#[test]
fn training_the_adapter_leaves_a_frozen_base_bit_identical() {
    let d = Device::Cpu;
    // Stand-in base policy in its own store: context tokens and the action chunk are linear
    // functions of the state, computed with autograd on every step.
    let mut base_store = ParamStore::new(99, &d);
    let ctx_head = Linear::new(base_store.pp("ctx"), S, T * WC).unwrap();
    let act_head = Linear::new(base_store.pp("act"), S, H * A).unwrap();
    base_store.freeze("");
    let before = bits(&base_store);

    let mut store = ParamStore::new(4, &d);
    let net = tiny(&mut store);
    let x = synthetic(4);
    let b = x.kinds.len();
    let cfg = AdapterLossConfig::preset("reference-code").unwrap();
    let mut opt = AdamW::new(&store, AdamWConfig::default()).unwrap();
    let adapter_before = bits(&store);
    for _ in 0..5 {
        let context = ctx_head
            .forward(&x.state)
            .unwrap()
            .reshape((b, T, WC))
            .unwrap();
        let base = act_head
            .forward(&x.state)
            .unwrap()
            .reshape((b, H, A))
            .unwrap();
        let target = (&base + 0.05).unwrap();
        let out = net.forward(&context, None, &x.state, &base).unwrap();
        let (l, _) = adapter_loss(&out, &base, &target, &x.kinds, &x.step_mask, &cfg).unwrap();
        let grads = l.backward().unwrap();
        // The adapter detaches its inputs: nothing flows back into the base policy.
        for (name, var) in base_store.named() {
            assert!(
                grads.get(var.as_tensor()).is_none(),
                "{name} got a gradient"
            );
        }
        opt.step(&grads).unwrap();
    }
    assert_eq!(bits(&base_store), before, "the frozen base changed");
    assert_ne!(bits(&store), adapter_before, "the adapter did not train");
    // The optimiser holds only the adapter's parameters.
    assert_eq!(opt.vars().len(), store.len());
}
