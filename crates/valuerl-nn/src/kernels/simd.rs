//! The element-wise and row loops of the kernels compiled for the wider vector units too,
//! picked at run time by CPU feature detection ([`multiversion`]): AVX-512 or AVX2 + FMA
//! on x86-64, NEON on AArch64, the portable baseline elsewhere.
//!
//! Why: a release build targets baseline x86-64 (SSE2, 4 lanes), so our own loops ran at a
//! quarter of an AVX-512 core's width while `gemm` dispatches its microkernels at run time.
//!
//! The arithmetic is the same on every target: Rust never contracts `a * b + c` into a
//! fused multiply-add, and the reductions fix their order by lanes ([`super::fold_lanes`]),
//! so the values do not depend on the CPU the program runs on.

use multiversion::multiversion;

use super::elementwise::{gelu_tanh_grad, gelu_tanh_scalar};
use super::norm::{layer_norm_bwd_row, layer_norm_row};
use super::softmax_row;

/// In-place tanh-GELU of every element.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn gelu_tanh_in_place(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = gelu_tanh_scalar(*v);
    }
}

/// `out[j] = gelu_tanh(x[j])` over the common length.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn gelu_tanh_into(out: &mut [f32], x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o = gelu_tanh_scalar(*v);
    }
}

/// Layer norm of every row of `x` (row length `w.len()`) into `out`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn layer_norm_rows_seq(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let d = w.len().max(1);
    for (orow, xrow) in out.chunks_mut(d).zip(x.chunks(d)) {
        layer_norm_row(orow, xrow, w, b, eps);
    }
}

/// Every row (length `k`) of `p` becomes `softmax(scale * row + bias)` in place, where
/// `bias` (length `k`, if any) is the same for every row.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn scaled_softmax_rows_in_place(
    p: &mut [f32],
    k: usize,
    scale: f32,
    bias: Option<&[f32]>,
) {
    for row in p.chunks_mut(k.max(1)) {
        match bias {
            Some(br) => row
                .iter_mut()
                .zip(br)
                .for_each(|(v, b)| *v = scale * *v + b),
            None => row.iter_mut().for_each(|v| *v *= scale),
        }
        softmax_row(row);
    }
}

/// `g[j] *= gelu_tanh'(x[j])` over the common length: the GELU's backward in place.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn gelu_tanh_bwd_in_place(g: &mut [f32], x: &[f32]) {
    for (gv, &xv) in g.iter_mut().zip(x) {
        *gv *= gelu_tanh_grad(xv);
    }
}

/// The layer norm's backward for every row of `x` (row length `w.len()`) with incoming
/// gradient `g`: `dx` written, each row's weight and bias gradients added to `dw` / `db` in
/// row order (see [`layer_norm_bwd_row`]).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn layer_norm_bwd_rows_seq(
    dx: &mut [f32],
    x: &[f32],
    g: &[f32],
    w: &[f32],
    eps: f32,
    (dw, db): (&mut [f32], &mut [f32]),
) {
    let d = w.len().max(1);
    let mut work = vec![0f32; 2 * d];
    for ((dxrow, xrow), grow) in dx.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
        layer_norm_bwd_row((dxrow, xrow, grow), w, eps, &mut work, (&mut *dw, &mut *db));
    }
}
