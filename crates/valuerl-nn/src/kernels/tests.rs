//! Tests of the fused kernels against the composed primitives: values, gradients (with
//! masks), finite differences in f64, thread-count independence and bad shapes.

use super::*;
use crate::test_util::max_abs_diff;
use candle_core::{Device, Var};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = crate::init::named_rng(seed, "kernels-test");
    crate::init::normal_tensor(&mut rng, shape, &Device::Cpu, DType::F32).unwrap()
}

/// A loss with a non-uniform upstream gradient: `sum(y * r)` for a fixed random `r`.
fn weighted(y: &Tensor, r: &Tensor) -> Tensor {
    (y * r).unwrap().sum_all().unwrap()
}

/// Fused and composed paths agree on values and on every gradient.
fn check_against_composed(
    inputs: &[Tensor],
    fused: &dyn Fn(&[Tensor]) -> Tensor,
    composed: &dyn Fn(&[Tensor]) -> Tensor,
    tol: f32,
) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fused(&ts);
    let yc = composed(&ts);
    assert_eq!(yf.dims(), yc.dims());
    assert!(
        max_abs_diff(&yf, &yc) < tol,
        "values {}",
        max_abs_diff(&yf, &yc)
    );
    let r = randn(yf.dims(), 99);
    let gf = weighted(&yf, &r).backward().unwrap();
    let gc = weighted(&yc, &r).backward().unwrap();
    for (i, t) in ts.iter().enumerate() {
        let a = gf.get(t).expect("fused gradient");
        let b = gc.get(t).expect("composed gradient");
        let d = max_abs_diff(a, b);
        assert!(d < tol, "input {i}: gradient differs by {d}");
        let n: f32 = a.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(n > 0.0, "input {i}: zero gradient");
    }
}

/// Central finite differences of `sum(f(x) * r)` against the analytic gradient at a few
/// coordinates of input 0.
fn finite_difference(x: &Tensor, f: &dyn Fn(&Tensor) -> Tensor, tol: f32) {
    let v = Var::from_tensor(x).unwrap();
    let y = f(v.as_tensor());
    let r = randn(y.dims(), 7);
    let g = weighted(&y, &r).backward().unwrap();
    let g: Vec<f32> = g
        .get(v.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let base: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    let h = 1e-2f32;
    for idx in [0, base.len() / 3, base.len() - 1] {
        let eval = |delta: f32| -> f64 {
            let mut p = base.clone();
            p[idx] += delta;
            let t = Tensor::from_vec(p, x.shape(), &Device::Cpu).unwrap();
            let t = t.to_dtype(DType::F64).unwrap();
            // Evaluate in f64 through the composed fallback path for a clean difference.
            let y = f(&t);
            let r64 = r.to_dtype(DType::F64).unwrap();
            (y * r64)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd = ((eval(h) - eval(-h)) / (2.0 * h as f64)) as f32;
        assert!(
            (fd - g[idx]).abs() < tol * (1.0 + fd.abs()),
            "coordinate {idx}: finite difference {fd}, analytic {}",
            g[idx]
        );
    }
}

#[test]
fn layer_norm_matches_composed_values_and_gradients() {
    let x = randn(&[70, 24], 1);
    let w = (randn(&[24], 2) + 1.0).unwrap();
    let b = randn(&[24], 3);
    check_against_composed(
        &[x, w, b],
        &|t| layer_norm(&t[0], &t[1], &t[2], 1e-6).unwrap(),
        &|t| layer_norm_composed(&t[0], &t[1], &t[2], 1e-6).unwrap(),
        1e-4,
    );
}

#[test]
fn layer_norm_finite_difference() {
    let x = randn(&[5, 7], 4);
    let w = (randn(&[7], 5) + 1.0).unwrap();
    let b = randn(&[7], 6);
    finite_difference(
        &x,
        &|x| {
            let (w, b) = (
                w.to_dtype(x.dtype()).unwrap(),
                b.to_dtype(x.dtype()).unwrap(),
            );
            layer_norm(x, &w, &b, 1e-6).unwrap()
        },
        2e-3,
    );
}

#[test]
fn softmax_matches_composed_values_and_gradients() {
    let x = randn(&[3, 5, 40], 8);
    check_against_composed(
        &[x],
        &|t| softmax_last_dim(&t[0]).unwrap(),
        &|t| crate::ops::softmax_composed(&t[0], D::Minus1).unwrap(),
        1e-5,
    );
}

#[test]
fn attention_softmax_with_bias_matches_composed() {
    let (b, h, tq, tk) = (3, 2, 5, 6);
    let scores = randn(&[b, h, tq, tk], 9);
    let mask = Tensor::new(
        &[
            [1f32, 1., 1., 1., 0., 0.],
            [1., 1., 1., 1., 1., 1.],
            [1., 0., 0., 0., 0., 0.],
        ],
        &Device::Cpu,
    )
    .unwrap();
    let bias = crate::ops::mask_to_bias(&mask, DType::F32)
        .unwrap()
        .reshape((b, tk))
        .unwrap();
    let composed = |s: &Tensor| {
        let s = (s * 0.3).unwrap();
        let s = s
            .broadcast_add(&bias.reshape((b, 1, 1, tk)).unwrap())
            .unwrap();
        crate::ops::softmax_composed(&s, D::Minus1).unwrap()
    };
    check_against_composed(
        std::slice::from_ref(&scores),
        &|t| attention_softmax(&t[0], 0.3, Some(&bias)).unwrap(),
        &|t| composed(&t[0]),
        1e-5,
    );
    // Masked keys get zero weight; the unmasked ones sum to one.
    let a = attention_softmax(&scores, 0.3, Some(&bias)).unwrap();
    let row: Vec<f32> = a
        .get(0)
        .unwrap()
        .get(1)
        .unwrap()
        .get(2)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(row[4] == 0.0 && row[5] == 0.0);
    assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    // A bias of the wrong shape is an error, not a panic.
    assert!(attention_softmax(&scores, 1.0, Some(&mask.narrow(1, 0, 3).unwrap())).is_err());
    finite_difference(
        &scores,
        &|s| {
            if s.dtype() == DType::F32 {
                attention_softmax(s, 0.3, Some(&bias)).unwrap()
            } else {
                let bias = bias.to_dtype(DType::F64).unwrap();
                attention_softmax(s, 0.3, Some(&bias)).unwrap()
            }
        },
        2e-3,
    );
}

#[test]
fn gelu_matches_candle_values_and_gradients() {
    let x = (randn(&[40_000], 10) * 3.0).unwrap();
    check_against_composed(
        std::slice::from_ref(&x),
        &|t| gelu_tanh(&t[0]).unwrap(),
        &|t| t[0].gelu().unwrap(),
        2e-5,
    );
    finite_difference(
        &x.narrow(0, 0, 50).unwrap(),
        &|x| gelu_tanh(x).unwrap(),
        2e-3,
    );
    // Saturation: no NaN at the extremes.
    let big = Tensor::new(&[-100f32, -30.0, 30.0, 100.0], &Device::Cpu).unwrap();
    let y: Vec<f32> = gelu_tanh(&big).unwrap().to_vec1().unwrap();
    assert_eq!(y, vec![-0.0, -0.0, 30.0, 100.0]);
}

#[test]
fn linear_matches_composed_values_and_gradients() {
    let x = randn(&[3, 37, 24], 20);
    let w = randn(&[40, 24], 21);
    let b = randn(&[40], 22);
    let composed = |t: &[Tensor], bias: bool| {
        let y = t[0]
            .reshape((3 * 37, 24))
            .unwrap()
            .matmul(&t[1].t().unwrap())
            .unwrap();
        let y = if bias {
            y.broadcast_add(&t[2]).unwrap()
        } else {
            y
        };
        y.reshape((3, 37, 40)).unwrap()
    };
    check_against_composed(
        &[x.clone(), w.clone(), b],
        &|t| linear(&t[0], &t[1], Some(&t[2])).unwrap(),
        &|t| composed(t, true),
        1e-4,
    );
    check_against_composed(
        &[x.clone(), w.clone()],
        &|t| linear(&t[0], &t[1], None).unwrap(),
        &|t| composed(t, false),
        1e-4,
    );
    finite_difference(
        &x.narrow(1, 0, 4).unwrap(),
        &|x| linear(x, &w.to_dtype(x.dtype()).unwrap(), None).unwrap(),
        2e-3,
    );
    assert!(linear(&x, &w.t().unwrap(), None).is_err());
}

fn composed_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    bias: Option<&Tensor>,
) -> Tensor {
    let (b, tq, d) = q.dims3().unwrap();
    let tk = k.dim(1).unwrap();
    let split = |x: &Tensor, t: usize| {
        x.reshape((b, t, heads, d / heads))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let s = split(q, tq)
        .matmul(&split(k, tk).transpose(2, 3).unwrap().contiguous().unwrap())
        .unwrap();
    let s = (s / ((d / heads) as f64).sqrt()).unwrap();
    let s = match bias {
        Some(m) => s.broadcast_add(&m.reshape((b, 1, 1, tk)).unwrap()).unwrap(),
        None => s,
    };
    let a = crate::ops::softmax_composed(&s, D::Minus1).unwrap();
    a.matmul(&split(v, tk))
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .reshape((b, tq, d))
        .unwrap()
}

#[test]
fn attention_matches_composed_values_and_gradients() {
    let (b, tq, tk, d, heads) = (3, 5, 7, 12, 3);
    let q = randn(&[b, tq, d], 30);
    let k = randn(&[b, tk, d], 31);
    let v = randn(&[b, tk, d], 32);
    let mask = Tensor::new(
        &[
            [1f32, 1., 1., 1., 1., 0., 0.],
            [1., 1., 1., 1., 1., 1., 1.],
            [1., 0., 0., 0., 0., 0., 0.],
        ],
        &Device::Cpu,
    )
    .unwrap();
    let bias = crate::ops::mask_to_bias(&mask, DType::F32)
        .unwrap()
        .reshape((b, tk))
        .unwrap();
    for bias in [None, Some(&bias)] {
        check_against_composed(
            &[q.clone(), k.clone(), v.clone()],
            &|t| attention(&t[0], &t[1], &t[2], heads, bias).unwrap(),
            &|t| composed_attention(&t[0], &t[1], &t[2], heads, bias),
            1e-4,
        );
    }
    // Masked keys and values receive no gradient.
    let kv = Var::from_tensor(&k).unwrap();
    let y = attention(&q, kv.as_tensor(), &v, heads, Some(&bias)).unwrap();
    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let gk = g.get(kv.as_tensor()).unwrap();
    let masked: f32 = gk
        .get(0)
        .unwrap()
        .narrow(0, 5, 2)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(masked, 0.0);
    finite_difference(
        &q,
        &|q| {
            let (k, v) = (
                k.to_dtype(q.dtype()).unwrap(),
                v.to_dtype(q.dtype()).unwrap(),
            );
            let bias = bias.to_dtype(q.dtype()).unwrap();
            attention(q, &k, &v, heads, Some(&bias)).unwrap()
        },
        2e-3,
    );
    // The packed variants compute the same values and gradients.
    let kv = Tensor::cat(&[&k, &v], 2).unwrap();
    for bias in [None, Some(&bias)] {
        check_against_composed(
            &[q.clone(), kv.clone()],
            &|t| cross_attention_packed(&t[0], &t[1], heads, bias).unwrap(),
            &|t| {
                let (k, v) = (t[1].narrow(2, 0, d).unwrap(), t[1].narrow(2, d, d).unwrap());
                composed_attention(&t[0], &k, &v, heads, bias)
            },
            1e-4,
        );
    }
    let x = randn(&[b, tk, 3 * d], 33);
    let self_bias = Some(&bias);
    check_against_composed(
        std::slice::from_ref(&x),
        &|t| self_attention_packed(&t[0], heads, self_bias).unwrap(),
        &|t| {
            let part = |i: usize| t[0].narrow(2, i * d, d).unwrap();
            composed_attention(&part(0), &part(1), &part(2), heads, self_bias)
        },
        1e-4,
    );
    assert!(self_attention_packed(&q, heads, None).is_err());
    assert!(cross_attention_packed(&q, &k, heads, None).is_err());
    assert!(attention(&q, &k, &v, 5, None).is_err());
    // No keys: an error, not a panic.
    let none = Tensor::zeros((b, 0, d), DType::F32, &Device::Cpu).unwrap();
    assert!(attention(&q, &none, &none, heads, None).is_err());
    assert!(attention(&q, &k, &v, heads, Some(&mask.narrow(1, 0, 3).unwrap())).is_err());
}

#[test]
fn add_and_in_place_ops_match_candle() {
    let a = randn(&[33, 70], 40);
    let b = randn(&[33, 70], 41);
    check_against_composed(
        &[a.clone(), b.clone()],
        &|t| add(&t[0], &t[1]).unwrap(),
        &|t| (&t[0] + &t[1]).unwrap(),
        1e-6,
    );
    let want = (&a + &b).unwrap();
    let fresh = (&a * 1.0).unwrap();
    let got = crate::mode::inference(|| add_in_place(fresh, &b)).unwrap();
    assert_eq!(max_abs_diff(&got, &want), 0.0);
    let fresh = (&a * 1.0).unwrap();
    let got = crate::mode::inference(|| gelu_tanh_in_place(fresh)).unwrap();
    assert_eq!(max_abs_diff(&got, &gelu_tanh(&a).unwrap()), 0.0);
    // Outside inference mode the inputs are left alone.
    let fresh = (&a * 1.0).unwrap();
    let _ = add_in_place(fresh.clone(), &b).unwrap();
    assert_eq!(max_abs_diff(&fresh, &a), 0.0);
}

#[test]
fn exp_fast_is_accurate() {
    let mut worst = 0f32;
    for i in -86_900..88_000 {
        let x = i as f32 * 1e-3;
        let (a, b) = (exp_fast(x), x.exp());
        worst = worst.max(((a - b) / b).abs());
    }
    assert!(worst < 5e-7, "relative error {worst}");
    assert_eq!(exp_fast(-1e9), 0.0);
    assert_eq!(exp_fast(-87.5), 0.0);
    assert!(exp_fast(1e9).is_finite());
    assert_eq!(exp_fast(0.0), 1.0);
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let x = randn(&[300, 32], 11);
    let w = (randn(&[32], 12) + 1.0).unwrap();
    let b = randn(&[32], 13);
    let run = || {
        let v = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&w).unwrap();
        let y = layer_norm(v.as_tensor(), wv.as_tensor(), &b, 1e-6).unwrap();
        let y = softmax_last_dim(&gelu_tanh(&y).unwrap()).unwrap();
        let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let gw: Vec<f32> = g.get(wv.as_tensor()).unwrap().to_vec1().unwrap();
        (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), gw)
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(run);
    let three = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap()
        .install(run);
    assert_eq!(one, three);
}

#[test]
fn lane_reductions_match_plain_ones() {
    // Lengths below, at and above the lane count, and not multiples of it.
    for n in [0usize, 1, 5, 16, 17, 64, 100, 129] {
        let x: Vec<f32> = (0..n).map(|i| ((i * 7919) % 23) as f32 - 11.5).collect();
        let y: Vec<f32> = (0..n).map(|i| ((i * 104_729) % 13) as f32 * 0.25).collect();
        // Small integers and quarters: every partial sum is exact in f32, so any order agrees.
        assert_eq!(sum_lanes(&x), x.iter().sum::<f32>(), "n = {n}");
        let dot: f32 = x.iter().zip(&y).map(|(a, b)| a * b).sum();
        assert_eq!(dot_lanes(&x, &y), dot, "n = {n}");
        let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(max_lanes(&x), max, "n = {n}");
    }
    // The softmax of a row still sums to one and keeps the order.
    let mut row: Vec<f32> = (0..70).map(|i| (i as f32 * 0.37).sin() * 4.0).collect();
    let arg = row
        .iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |b, (i, &v)| if v > b.1 { (i, v) } else { b },
        )
        .0;
    softmax_row(&mut row);
    assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    assert!(row.iter().all(|&p| p <= row[arg]));
}

/// [`fold_lanes`] through the lane array, as it runs for rows longer than `LANES`.
fn fold_array(
    x: &[f32],
    init: f32,
    step: impl Fn(f32, f32) -> f32,
    combine: impl Fn(f32, f32) -> f32,
) -> f32 {
    let mut acc = [init; LANES];
    for (a, v) in acc.iter_mut().zip(x) {
        *a = step(*a, *v);
    }
    let mut w = LANES;
    while w > 1 {
        w /= 2;
        for i in 0..w {
            acc[i] = combine(acc[i], acc[i + w]);
        }
    }
    acc[0]
}

#[test]
fn short_rows_fold_bit_for_bit_as_the_lane_array() {
    let mut rng = crate::init::named_rng(3, "fold-short");
    let max = |a: f32, v: f32| if v > a { v } else { a };
    let add = |a: f32, b: f32| a + b;
    for n in 0..=LANES {
        for trial in 0..50 {
            let mut x: Vec<f32> = (0..n)
                .map(|_| (rand::Rng::gen::<f32>(&mut rng) - 0.5) * 1e3)
                .collect();
            // Signed zeros, infinities and NaN keep their order-dependent results too.
            if n > 0 && trial % 5 == 1 {
                x[trial % n] = -0.0;
            }
            if n > 1 && trial % 5 == 2 {
                x[(trial + 1) % n] = f32::NAN;
            }
            if n > 0 && trial % 5 == 3 {
                x[0] = f32::NEG_INFINITY;
            }
            let b = |v: f32| v.to_bits();
            assert_eq!(
                b(sum_lanes(&x)),
                b(fold_array(&x, 0.0, add, add)),
                "sum n = {n}"
            );
            assert_eq!(
                b(max_lanes(&x)),
                b(fold_array(&x, f32::NEG_INFINITY, max, max)),
                "max n = {n}"
            );
            let m = 0.25;
            let sq = |a: f32, v: f32| a + (v - m) * (v - m);
            assert_eq!(
                b(fold_lanes(&x, 0.0, sq, add)),
                b(fold_array(&x, 0.0, sq, add)),
                "squares n = {n}"
            );
        }
    }
}
