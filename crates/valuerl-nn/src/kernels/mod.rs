//! Fused f32 CPU kernels **with** backward passes: layer norm, softmax over the last dim
//! (optionally scaled and with an additive per-key bias), linear-with-bias, multi-head
//! attention (separate or packed `[q|k|v]` / `[k|v]` projections, heads read in place), a
//! parallel residual add and the tanh-GELU; plus, for inference only, in-place GELU and
//! residual add; and a whole pre-norm transformer block on plain buffers (`FusedBlock`, used
//! by [`crate::TransformerBlock`]), in inference and, as one autograd op with a written-out
//! backward pass, in training (`block_train`). Matmuls go through [`crate::gemm`].
//!
//! Layout: `norm` (layer norm), `softmax`, `elementwise` (GELU, residual add, in-place ops),
//! `linear`, `attention` (including the shared `AttnGeom`), `block` (`FusedBlock`), `block_train`,
//! `tests`; this file holds the shared row helpers (`exp_fast`, `softmax_row`, storage access).
//!
//! Why: composed from candle primitives, one layer norm is seven tensor ops (mean,
//! broadcast-sub, square, mean, add, sqrt, recip, two broadcast-muls, a broadcast-add),
//! each allocating and sweeping the whole activation, and autograd doubles that. On the value
//! estimator's ViT 75-85 % of a forward pass went to such non-matmul work (BENCHMARKS.md).
//! candle's own fused `layer_norm` / `softmax_last_dim` are no way out: they have no backward
//! pass and silently zero the gradients upstream. The ops here do one pass forward and one
//! pass backward per row, and register their backward with candle's autograd through
//! [`candle_core::CustomOp1`] / [`CustomOp2`] / [`CustomOp3`]`::bwd`.
//!
//! Each public function takes the fused path for contiguous-able f32 tensors on the CPU and
//! falls back to the composed primitives (which run on any device and dtype) otherwise, so a
//! CUDA build stays correct. The backward passes are first-order only (no double backward).
//!
//! Determinism: rows are processed independently in blocks of a fixed size, and the
//! cross-row reductions (the weight and bias gradients of layer norm and linear) sum
//! per-block partials in block order, so they do not depend on the number of threads.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor, D};
use rayon::prelude::*;

use crate::error::Result;
use crate::gemm::MatRef;

/// Rows per parallel task and per partial sum. Fixed, so sums never depend on the thread
/// count.
pub(super) const ROW_BLOCK: usize = 32;

/// `exp(x)` in plain arithmetic that the compiler vectorises (libm's `expf` is a scalar call
/// per element and was the largest non-matmul cost of attention and GELU in `perf`):
/// `exp(x) = 2^n exp(r)` with `n = round(x / ln 2)` (by the 1.5 * 2^23 rounding trick),
/// `r = x - n ln 2` (split in two constants for accuracy) and a degree-6 Taylor polynomial
/// on `|r| <= ln2 / 2` (truncation error below 2e-7 relative). Inputs below -87 give exactly
/// 0 (so masked attention keys get exactly zero weight), inputs above 88 are clamped.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    let xc = x.clamp(-87.0, 88.0);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // `t`'s low mantissa bits hold the integer `n` (t = 1.5 * 2^23 + n), so `2^n` is built
    // with integer ops only; an `as i32` cast would stop vectorisation (it saturates).
    let scale = f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

/// Lanes of the row reductions ([`sum_lanes`], [`dot_lanes`], [`max_lanes`]).
const LANES: usize = 16;

/// `step(acc[i], x[j])` folded over `LANES` independent accumulators (lane `j % LANES` takes
/// element `j`), then the lanes combined pairwise with `combine`. A plain `iter().sum()` of
/// f32 is one serial chain of dependent adds (the compiler may not reorder them), which made
/// the row reductions of layer norm and softmax a large share of an annotation forward;
/// independent lanes vectorise. The order is fixed by the row length alone.
#[inline(always)]
pub(super) fn fold_lanes(
    x: &[f32],
    init: f32,
    step: impl Fn(f32, f32) -> f32,
    combine: impl Fn(f32, f32) -> f32,
) -> f32 {
    if x.len() <= LANES {
        return fold_short(x, init, step, combine);
    }
    let mut acc = [init; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a = step(*a, *v);
        }
    }
    for (a, v) in acc.iter_mut().zip(rest) {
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

/// [`fold_lanes`] of a row of at most [`LANES`] values: the same operations in the same
/// order (lane `i` is `step(init, x[i])` or `init`, then the pairwise combination), written
/// without the lane array. Attention over a few tokens has rows of 3 or 4 keys; through the
/// array, the masked store of the short remainder and the loads of its lanes right after
/// missed store forwarding, which made the softmax of the policy's 4-token action head
/// about 8% of a training step.
#[inline(always)]
fn fold_short(
    x: &[f32],
    init: f32,
    step: impl Fn(f32, f32) -> f32,
    combine: impl Fn(f32, f32) -> f32,
) -> f32 {
    let lane = |i: usize| x.get(i).map_or(init, |&v| step(init, v));
    let a: [f32; 8] = std::array::from_fn(|i| combine(lane(i), lane(i + 8)));
    let b: [f32; 4] = std::array::from_fn(|i| combine(a[i], a[i + 4]));
    combine(combine(b[0], b[2]), combine(b[1], b[3]))
}

/// `sum(x)` in [`LANES`] lanes (see [`fold_lanes`]).
#[inline(always)]
pub(super) fn sum_lanes(x: &[f32]) -> f32 {
    fold_lanes(x, 0.0, |a, v| a + v, |a, b| a + b)
}

/// `max(x)` in [`LANES`] lanes; `-inf` for an empty row.
#[inline(always)]
pub(super) fn max_lanes(x: &[f32]) -> f32 {
    let max = |a: f32, v: f32| if v > a { v } else { a };
    fold_lanes(x, f32::NEG_INFINITY, max, max)
}

/// `sum(a * b)` over the common length, in [`LANES`] lanes.
#[inline(always)]
pub(super) fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, u), v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    for ((s, u), v) in acc.iter_mut().zip(ra).zip(rb) {
        *s += u * v;
    }
    sum_lanes(&acc)
}

/// In-place `row = exp(row - max(row)) / sum`, the numerically safe softmax of one row.
#[inline(always)]
pub(super) fn softmax_row(row: &mut [f32]) {
    let max = max_lanes(row);
    row.iter_mut().for_each(|v| *v = exp_fast(*v - max));
    let sum = sum_lanes(row);
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

pub(super) fn fused_ok(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu())
}

pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        return Err(candle_core::Error::Msg(format!(
            "{op}: f32 storage expected"
        )));
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        return Err(candle_core::Error::Msg(format!(
            "{op}: contiguous input expected"
        )));
    };
    Ok(&v[a..b])
}

pub(super) fn last_dim(l: &Layout, op: &str) -> candle_core::Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => Err(candle_core::Error::Msg(format!(
            "{op}: input needs a non-empty last dim, got {:?}",
            l.dims()
        ))),
    }
}

mod attention;
mod block;
mod block_train;
mod elementwise;
mod linear;
mod norm;
mod scratch;
mod simd;
mod softmax;
#[cfg(test)]
mod tests;

// Every kernel module sees the others' helpers through these (`use super::*` in each).
use {attention::*, norm::*};

pub use attention::{attention, cross_attention_packed, self_attention_packed};
pub(crate) use block::{EncoderInference, FusedBlock};
pub(crate) use block_train::block_train;
pub(crate) use elementwise::slice_mut;
pub use elementwise::{add, add_in_place, gelu_tanh, gelu_tanh_in_place, GeluTanhOp};
pub use linear::linear;
pub use norm::{layer_norm, layer_norm_composed};
pub use softmax::{attention_softmax, softmax_last_dim};
