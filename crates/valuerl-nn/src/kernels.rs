//! Fused f32 CPU kernels **with** backward passes: layer norm, softmax over the last dim
//! (optionally scaled and with an additive per-key bias), linear-with-bias, multi-head
//! attention (separate or packed `[q|k|v]` / `[k|v]` projections, heads read in place), a
//! parallel residual add and the tanh-GELU; plus, for inference only, in-place GELU and
//! residual add and a whole pre-norm transformer block on plain buffers
//! (`BlockInference`, used by [`crate::TransformerBlock`]). Matmuls go through [`crate::gemm`].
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
const ROW_BLOCK: usize = 32;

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

/// In-place `row = exp(row - max(row)) / sum`, the numerically safe softmax of one row.
#[inline]
fn softmax_row(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    row.iter_mut().for_each(|v| *v = exp_fast(*v - max));
    let sum: f32 = row.iter().sum();
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

fn fused_ok(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu())
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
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

fn last_dim(l: &Layout, op: &str) -> candle_core::Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => Err(candle_core::Error::Msg(format!(
            "{op}: input needs a non-empty last dim, got {:?}",
            l.dims()
        ))),
    }
}

// ---------------------------------------------------------------------------------------
// Layer norm
// ---------------------------------------------------------------------------------------

/// `(x - mean) / sqrt(var + eps) * weight + bias` over the last dim (biased variance), with a
/// backward pass to `x`, `weight` and `bias`.
///
/// Shapes: `x: [.., d]`, `weight: [d]`, `bias: [d]` -> `[.., d]`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if fused_ok(&[x, weight, bias]) {
        let x = x.contiguous()?;
        return Ok(x.apply_op3(weight, bias, LayerNormOp { eps: eps as f32 })?);
    }
    layer_norm_composed(x, weight, bias, eps)
}

/// [`layer_norm`] composed from candle primitives (any device / dtype).
pub fn layer_norm_composed(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    let y = xc.broadcast_mul(&inv)?;
    Ok(y.broadcast_mul(weight)?.broadcast_add(bias)?)
}

/// Mean and `1 / sqrt(var + eps)` of one row (two passes, for accuracy).
#[inline]
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `out = (x - mean) / sqrt(var + eps) * w + b` for every row of `x` (row length `w.len()`),
/// rows split over the rayon pool.
fn layer_norm_rows(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let d = w.len().max(1);
    out.par_chunks_mut(ROW_BLOCK * d)
        .zip(x.par_chunks(ROW_BLOCK * d))
        .for_each(|(o, xs)| {
            for (orow, xrow) in o.chunks_mut(d).zip(xs.chunks(d)) {
                let (mean, rstd) = row_stats(xrow, eps);
                for k in 0..d {
                    orow[k] = (xrow[k] - mean) * rstd * w[k] + b[k];
                }
            }
        });
}

struct LayerNormOp {
    eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "valuerl-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let d = last_dim(l1, op)?;
        let (x, w, b) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        if w.len() != d || b.len() != d {
            return Err(candle_core::Error::Msg(format!(
                "{op}: weight {:?} / bias {:?} must be [{d}]",
                l2.dims(),
                l3.dims()
            )));
        }
        let mut out = vec![0f32; x.len()];
        layer_norm_rows(&mut out, x, w, b, self.eps);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dim(D::Minus1)?;
        let n = x.elem_count();
        let g = grad.contiguous()?;
        let packed = x.apply_op3_no_bwd(w, &g, &LayerNormBwdOp { eps: self.eps })?;
        let dx = packed.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = packed.narrow(0, n, d)?;
        let db = packed.narrow(0, n + d, d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The layer norm's backward in one pass per row. Inputs `x`, `weight`, `grad_out`; output
/// packed as `[dx (n*d), dweight (d), dbias (d)]`:
/// `dx = rstd (dxh - mean(dxh) - xh mean(dxh xh))` with `xh = (x - mean) rstd`,
/// `dxh = grad w`; `dweight = sum_rows grad xh`, `dbias = sum_rows grad`.
struct LayerNormBwdOp {
    eps: f32,
}

impl CustomOp3 for LayerNormBwdOp {
    fn name(&self) -> &'static str {
        "valuerl-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let d = last_dim(l1, op)?;
        let (x, w, g) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        if g.len() != x.len() || w.len() != d {
            return Err(candle_core::Error::Msg(format!(
                "{op}: shapes x {:?}, weight {:?}, grad {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            )));
        }
        let n = x.len();
        let eps = self.eps;
        let inv_d = 1.0 / d as f32;
        let mut out = vec![0f32; n + 2 * d];
        let (dx_all, _) = out.split_at_mut(n);
        // Per block: dx rows written in place, partial (dweight, dbias) returned in order.
        let partials: Vec<Vec<f32>> = dx_all
            .par_chunks_mut(ROW_BLOCK * d)
            .zip(x.par_chunks(ROW_BLOCK * d))
            .zip(g.par_chunks(ROW_BLOCK * d))
            .map(|((dxs, xs), gs)| {
                let mut part = vec![0f32; 2 * d];
                let mut xh = vec![0f32; d];
                for ((dxrow, xrow), grow) in dxs.chunks_mut(d).zip(xs.chunks(d)).zip(gs.chunks(d)) {
                    let (mean, rstd) = row_stats(xrow, eps);
                    let (mut m1, mut m2) = (0f32, 0f32);
                    for k in 0..d {
                        xh[k] = (xrow[k] - mean) * rstd;
                        let dxh = grow[k] * w[k];
                        m1 += dxh;
                        m2 += dxh * xh[k];
                        part[k] += grow[k] * xh[k];
                        part[d + k] += grow[k];
                    }
                    m1 *= inv_d;
                    m2 *= inv_d;
                    for k in 0..d {
                        dxrow[k] = rstd * (grow[k] * w[k] - m1 - xh[k] * m2);
                    }
                }
                part
            })
            .collect();
        let tail = &mut out[n..];
        for part in &partials {
            for (t, p) in tail.iter_mut().zip(part) {
                *t += p;
            }
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

// ---------------------------------------------------------------------------------------
// Softmax
// ---------------------------------------------------------------------------------------

/// Softmax over the last dim with a backward pass.
///
/// Shape: `x: [.., k]` -> `[.., k]`.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fused_ok(&[x]) {
        return Ok(x.contiguous()?.apply_op1(SoftmaxOp { scale: 1.0 })?);
    }
    crate::ops::softmax_composed(x, D::Minus1)
}

/// Attention weights `softmax(scale * scores + bias)` over the last dim, with a backward pass
/// to `scores` (the bias is a constant: a padding mask, see [`crate::ops::mask_to_bias`]).
///
/// Shapes: `scores: [b, h, tq, tk]`, `bias: [b, tk]` (broadcast over heads and queries) ->
/// `[b, h, tq, tk]`.
pub fn attention_softmax(scores: &Tensor, scale: f64, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, _, _, tk) = scores.dims4()?;
    if let Some(m) = bias {
        if m.dims() != [b, tk] {
            return Err(crate::error::NnError::Config(format!(
                "attention bias must be [{b}, {tk}], got {:?}",
                m.dims()
            )));
        }
    }
    let scale32 = scale as f32;
    match bias {
        None if fused_ok(&[scores]) => Ok(scores
            .contiguous()?
            .apply_op1(SoftmaxOp { scale: scale32 })?),
        Some(m) if fused_ok(&[scores, m]) => Ok(scores
            .contiguous()?
            .apply_op2(&m.contiguous()?, SoftmaxOp { scale: scale32 })?),
        None => crate::ops::softmax_composed(&(scores * scale)?, D::Minus1),
        Some(m) => {
            let (b, tk) = m.dims2()?;
            let s = (scores * scale)?.broadcast_add(&m.reshape((b, 1, 1, tk))?)?;
            crate::ops::softmax_composed(&s, D::Minus1)
        }
    }
}

/// `softmax(scale * x [+ bias])` over the last dim. As a [`CustomOp1`] it has no bias; as a
/// [`CustomOp2`] the second input is a `[b, k]` bias, row `r` of `x` using bias row
/// `r / (rows / b)`.
struct SoftmaxOp {
    scale: f32,
}

impl SoftmaxOp {
    fn run(&self, x: &[f32], k: usize, bias: Option<&[f32]>) -> candle_core::Result<Vec<f32>> {
        let rows = x.len() / k;
        let rows_per_bias = match bias {
            Some(bv) => {
                let nb = bv.len() / k;
                if nb == 0 || bv.len() % k != 0 || !rows.is_multiple_of(nb) {
                    return Err(candle_core::Error::Msg(format!(
                        "valuerl-softmax: bias of {} values does not fit {rows} rows of {k}",
                        bv.len()
                    )));
                }
                rows / nb
            }
            None => 1,
        };
        let scale = self.scale;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ROW_BLOCK * k)
            .zip(x.par_chunks(ROW_BLOCK * k))
            .enumerate()
            .for_each(|(blk, (o, xs))| {
                for (i, (orow, xrow)) in o.chunks_mut(k).zip(xs.chunks(k)).enumerate() {
                    let r = blk * ROW_BLOCK + i;
                    match bias {
                        Some(bv) => {
                            let brow = &bv[(r / rows_per_bias) * k..][..k];
                            for j in 0..k {
                                orow[j] = scale * xrow[j] + brow[j];
                            }
                        }
                        None => {
                            for j in 0..k {
                                orow[j] = scale * xrow[j];
                            }
                        }
                    }
                    softmax_row(orow);
                }
            });
        Ok(out)
    }

    fn backward(&self, res: &Tensor, grad: &Tensor) -> candle_core::Result<Tensor> {
        res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwdOp { scale: self.scale })
    }
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "valuerl-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let k = last_dim(l, op)?;
        let out = self.run(slice(s, l, op)?, k, None)?;
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(self.backward(res, grad)?))
    }
}

impl CustomOp2 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "valuerl-softmax-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let k = last_dim(l1, op)?;
        let out = self.run(slice(s1, l1, op)?, k, Some(slice(s2, l2, op)?))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(self.backward(res, grad)?), None))
    }
}

/// Softmax backward from the output `s` and the incoming gradient `g`, per row:
/// `dx = scale * s * (g - sum(g * s))`.
struct SoftmaxBwdOp {
    scale: f32,
}

impl CustomOp2 for SoftmaxBwdOp {
    fn name(&self) -> &'static str {
        "valuerl-softmax-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let k = last_dim(l1, op)?;
        let (s, g) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        if s.len() != g.len() {
            return Err(candle_core::Error::Msg(format!(
                "{op}: output {:?} and grad {:?} differ",
                l1.dims(),
                l2.dims()
            )));
        }
        let scale = self.scale;
        let mut out = vec![0f32; s.len()];
        out.par_chunks_mut(ROW_BLOCK * k)
            .zip(s.par_chunks(ROW_BLOCK * k).zip(g.par_chunks(ROW_BLOCK * k)))
            .for_each(|(o, (ss, gs))| {
                for (orow, (srow, grow)) in o.chunks_mut(k).zip(ss.chunks(k).zip(gs.chunks(k))) {
                    let dot: f32 = srow.iter().zip(grow).map(|(a, b)| a * b).sum();
                    for j in 0..k {
                        orow[j] = scale * srow[j] * (grow[j] - dot);
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------
// tanh-GELU
// ---------------------------------------------------------------------------------------

const GELU_K: f32 = 0.797_884_6; // sqrt(2 / pi)
const GELU_C: f32 = 0.044_715;
/// Elements per parallel task of the element-wise kernels.
const ELEM_BLOCK: usize = 16 * 1024;

/// `tanh(u)` as `1 - 2 / (exp(2u) + 1)` with [`exp_fast`] (libm's `tanhf` goes through
/// `expm1f` and was 15 % of a one-step policy call in `perf`). Saturates correctly at both
/// ends.
#[inline]
fn tanh_fast(u: f32) -> f32 {
    1.0 - 2.0 / (exp_fast(2.0 * u) + 1.0)
}

/// The tanh-GELU of one value.
#[inline(always)]
fn gelu_tanh_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_fast(GELU_K * (x + GELU_C * x * x * x)))
}

/// `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))` (PyTorch's `gelu(approximate="tanh")`)
/// with a backward pass.
///
/// Shape: `x: [..]` -> `[..]`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if fused_ok(&[x]) {
        return Ok(x.contiguous()?.apply_op1(GeluTanhOp)?);
    }
    Ok(x.gelu()?)
}

/// The tanh-GELU as a custom op (forward in one `expf` per element; backward
/// `0.5 (1 + t) + 0.5 x (1 - t^2) sqrt(2/pi) (1 + 3 * 0.044715 x^2)` times the incoming
/// gradient). Agrees with candle's `gelu` to about 1e-6 (tested).
#[derive(Debug, Clone, Copy)]
pub struct GeluTanhOp;

impl CustomOp1 for GeluTanhOp {
    fn name(&self) -> &'static str {
        "valuerl-gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ELEM_BLOCK)
            .zip(x.par_chunks(ELEM_BLOCK))
            .for_each(|(o, xs)| {
                o.iter_mut()
                    .zip(xs)
                    .for_each(|(o, &x)| *o = gelu_tanh_scalar(x))
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(
            x.apply_op2_no_bwd(&grad.contiguous()?, &GeluTanhBwdOp)?,
        ))
    }
}

struct GeluTanhBwdOp;

impl CustomOp2 for GeluTanhBwdOp {
    fn name(&self) -> &'static str {
        "valuerl-gelu-tanh-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, g) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        if x.len() != g.len() {
            return Err(candle_core::Error::Msg(format!(
                "{op}: input {:?} and grad {:?} differ",
                l1.dims(),
                l2.dims()
            )));
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ELEM_BLOCK)
            .zip(x.par_chunks(ELEM_BLOCK).zip(g.par_chunks(ELEM_BLOCK)))
            .for_each(|(o, (xs, gs))| {
                for (o, (&x, &g)) in o.iter_mut().zip(xs.iter().zip(gs)) {
                    let t = tanh_fast(GELU_K * (x + GELU_C * x * x * x));
                    let du = GELU_K * (1.0 + 3.0 * GELU_C * x * x);
                    *o = g * (0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------
// Residual add and in-place inference ops
// ---------------------------------------------------------------------------------------

/// `a + b` for same-shape tensors, split over the rayon pool (candle's CPU binary ops run on
/// one thread), with its backward pass (the gradient passes to both).
///
/// Shapes: `a: [..]`, `b: [..]` (the same) -> `[..]`.
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.dims() == b.dims() && fused_ok(&[a, b]) {
        return Ok(a.contiguous()?.apply_op2(&b.contiguous()?, AddOp)?);
    }
    Ok((a + b)?)
}

struct AddOp;

impl CustomOp2 for AddOp {
    fn name(&self) -> &'static str {
        "valuerl-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (a, b) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        if a.len() != b.len() {
            return Err(candle_core::Error::Msg(format!(
                "{op}: shapes {:?} and {:?}",
                l1.dims(),
                l2.dims()
            )));
        }
        let mut out = a.to_vec();
        out.par_chunks_mut(ELEM_BLOCK)
            .zip(b.par_chunks(ELEM_BLOCK))
            .for_each(|(o, bs)| o.iter_mut().zip(bs).for_each(|(o, b)| *o += b));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.clone()), Some(grad.clone())))
    }
}

/// Inference only: `dst += src` in place, no new buffer. `dst` must be a contiguous f32 CPU
/// tensor that the caller has just created and nothing else shares (an op's fresh output);
/// otherwise this falls back to `dst + src`. Returns the sum.
pub fn add_in_place(dst: Tensor, src: &Tensor) -> Result<Tensor> {
    if crate::mode::in_inference()
        && dst.dims() == src.dims()
        && dst.is_contiguous()
        && fused_ok(&[&dst, src])
    {
        dst.inplace_op2(&src.contiguous()?, &AddInPlace)?;
        return Ok(dst);
    }
    add(&dst, src)
}

struct AddInPlace;

impl candle_core::InplaceOp2 for AddInPlace {
    fn name(&self) -> &'static str {
        "valuerl-add-in-place"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let op = self.name();
        let b = slice(s2, l2, op)?;
        let a = slice_mut(s1, l1, op)?;
        if a.len() != b.len() {
            return Err(candle_core::Error::Msg(format!(
                "{op}: shapes {:?} and {:?}",
                l1.dims(),
                l2.dims()
            )));
        }
        a.par_chunks_mut(ELEM_BLOCK)
            .zip(b.par_chunks(ELEM_BLOCK))
            .for_each(|(o, bs)| o.iter_mut().zip(bs).for_each(|(o, b)| *o += b));
        Ok(())
    }
}

/// Inference only: the tanh-GELU applied in place to `x`, under the same conditions as
/// [`add_in_place`] (falls back to [`gelu_tanh`]).
pub fn gelu_tanh_in_place(x: Tensor) -> Result<Tensor> {
    if crate::mode::in_inference() && x.is_contiguous() && fused_ok(&[&x]) {
        x.inplace_op1(&GeluInPlace)?;
        return Ok(x);
    }
    gelu_tanh(&x)
}

struct GeluInPlace;

/// The tanh-GELU applied in place to every value, split over the rayon pool.
fn gelu_tanh_slice(x: &mut [f32]) {
    x.par_chunks_mut(ELEM_BLOCK)
        .for_each(|xs| xs.iter_mut().for_each(|x| *x = gelu_tanh_scalar(*x)));
}

impl candle_core::InplaceOp1 for GeluInPlace {
    fn name(&self) -> &'static str {
        "valuerl-gelu-tanh-in-place"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        gelu_tanh_slice(slice_mut(s, l, self.name())?);
        Ok(())
    }
}

fn slice_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a mut [f32]> {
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
    Ok(&mut v[a..b])
}

// ---------------------------------------------------------------------------------------
// Linear
// ---------------------------------------------------------------------------------------

/// `y = x W^T + b` as one op: the bias is written first and the product accumulated onto it
/// (no separate broadcast-add, no reshapes), with a backward pass to `x`, `W` and `b`.
///
/// Shapes: `x: [.., in]`, `weight: [out, in]`, `bias: [out]` -> `[.., out]`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (out_dim, in_dim) = weight.dims2()?;
    if x.dims().last() != Some(&in_dim) {
        return Err(crate::error::NnError::Config(format!(
            "Linear expects last dim {in_dim}, got shape {:?}",
            x.dims()
        )));
    }
    if let Some(b) = bias {
        if b.dims() != [out_dim] {
            return Err(crate::error::NnError::Config(format!(
                "Linear bias must be [{out_dim}], got {:?}",
                b.dims()
            )));
        }
    }
    let mut ts = vec![x, weight];
    ts.extend(bias);
    if fused_ok(&ts) {
        let x = x.contiguous()?;
        let w = weight.contiguous()?;
        return Ok(match bias {
            Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp)?,
            None => x.apply_op2(&w, LinearOp)?,
        });
    }
    let dims = x.dims().to_vec();
    let n: usize = dims[..dims.len() - 1].iter().product();
    let mut y = x.reshape((n, in_dim))?.matmul(&weight.t()?)?;
    if let Some(b) = bias {
        y = y.broadcast_add(b)?;
    }
    let mut out_shape = dims;
    if let Some(last) = out_shape.last_mut() {
        *last = out_dim;
    }
    Ok(y.reshape(out_shape)?)
}

struct LinearOp;

impl LinearOp {
    fn run(
        x: &[f32],
        lx: &Layout,
        w: &[f32],
        lw: &Layout,
        b: Option<&[f32]>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (out_dim, in_dim) = lw.shape().dims2()?;
        let n = x.len() / in_dim.max(1);
        // The output starts as the bias rows (built by copying, not on top of a zeroed buffer)
        // and the product is accumulated onto them.
        let mut out = match b {
            Some(b) => {
                let mut v = Vec::with_capacity(n * out_dim);
                for _ in 0..n {
                    v.extend_from_slice(b);
                }
                v
            }
            None => vec![0f32; n * out_dim],
        };
        crate::gemm::matmul(
            &mut out,
            0,
            out_dim,
            b.is_some(),
            MatRef::rows(x, 0, n, in_dim, in_dim),
            MatRef::rows(w, 0, out_dim, in_dim, in_dim).t(),
            rayon::current_num_threads(),
        )
        .map_err(msg)?;
        let mut dims = lx.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = out_dim;
        }
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }

    fn backward(
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
        with_bias: bool,
    ) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
        let (out_dim, in_dim) = w.dims2()?;
        let nx = x.elem_count();
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LinearBwdOp { with_bias })?;
        let dx = packed.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dw = packed
            .narrow(0, nx, out_dim * in_dim)?
            .reshape((out_dim, in_dim))?;
        let db = if with_bias {
            Some(packed.narrow(0, nx + out_dim * in_dim, out_dim)?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "valuerl-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        Self::run(slice(s1, l1, op)?, l1, slice(s2, l2, op)?, l2, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = Self::backward(x, w, grad, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "valuerl-linear-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp3::name(self);
        let b = slice(s3, l3, op)?;
        Self::run(slice(s1, l1, op)?, l1, slice(s2, l2, op)?, l2, Some(b))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = Self::backward(x, w, grad, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

/// The linear layer's backward in one op. Inputs `x [n, in]`, `W [out, in]`, `grad [n, out]`;
/// output packed as `[dx = grad W (n*in), dW = grad^T x (out*in), db = sum_rows grad (out)]`
/// (the last part only `with_bias`).
struct LinearBwdOp {
    with_bias: bool,
}

impl CustomOp3 for LinearBwdOp {
    fn name(&self) -> &'static str {
        "valuerl-linear-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, w, g) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let (out_dim, in_dim) = l2.shape().dims2()?;
        let n = x.len() / in_dim.max(1);
        if g.len() != n * out_dim {
            return Err(candle_core::Error::Msg(format!(
                "{op}: grad {:?} does not match x {:?} and weight {:?}",
                l3.dims(),
                l1.dims(),
                l2.dims()
            )));
        }
        let nb = if self.with_bias { out_dim } else { 0 };
        let mut out = vec![0f32; n * in_dim + out_dim * in_dim + nb];
        let (dx, rest) = out.split_at_mut(n * in_dim);
        let (dw, db) = rest.split_at_mut(out_dim * in_dim);
        let threads = rayon::current_num_threads();
        let gm = MatRef::rows(g, 0, n, out_dim, out_dim);
        crate::gemm::matmul(
            dx,
            0,
            in_dim,
            false,
            gm,
            MatRef::rows(w, 0, out_dim, in_dim, in_dim),
            threads,
        )
        .map_err(msg)?;
        crate::gemm::matmul(
            dw,
            0,
            in_dim,
            false,
            gm.t(),
            MatRef::rows(x, 0, n, in_dim, in_dim),
            threads,
        )
        .map_err(msg)?;
        if self.with_bias && out_dim > 0 {
            let partials: Vec<Vec<f32>> = g
                .par_chunks(ROW_BLOCK * out_dim.max(1))
                .map(|blk| {
                    let mut p = vec![0f32; out_dim];
                    for row in blk.chunks(out_dim) {
                        p.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                    }
                    p
                })
                .collect();
            for p in &partials {
                db.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

// ---------------------------------------------------------------------------------------
// Multi-head attention
// ---------------------------------------------------------------------------------------

/// Multi-head scaled dot-product attention on `[b, t, dim]` activations, heads read and
/// written in place (no split / merge copies):
/// `out[.., h] = softmax(q_h k_h^T / sqrt(dim / heads) + bias) v_h` for each head `h`
/// (columns `h * hd .. (h + 1) * hd`), with a backward pass to `q`, `k` and `v` (the
/// attention weights are recomputed in the backward pass, not stored).
///
/// Shapes: `q: [b, tq, dim]`, `k: [b, tk, dim]`, `v: [b, tk, dim]`, `bias: [b, tk]` (additive,
/// see [`crate::ops::mask_to_bias`]) -> `[b, tq, dim]`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let (bk, tk, dk) = k.dims3()?;
    if heads == 0
        || d == 0
        || tk == 0
        || d % heads != 0
        || k.dims() != v.dims()
        || bk != b
        || dk != d
    {
        return Err(crate::error::NnError::Config(format!(
            "attention with {heads} heads got q {:?}, k {:?}, v {:?}",
            q.dims(),
            k.dims(),
            v.dims()
        )));
    }
    if let Some(m) = bias {
        if m.dims() != [b, tk] {
            return Err(crate::error::NnError::Config(format!(
                "attention bias must be [{b}, {tk}], got {:?}",
                m.dims()
            )));
        }
    }
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let mut ts = vec![q, k, v];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = AttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(q
            .contiguous()?
            .apply_op3(&k.contiguous()?, &v.contiguous()?, op)?);
    }
    let split = |x: &Tensor, t: usize| -> Result<Tensor> {
        Ok(x.reshape((b, t, heads, d / heads))?
            .transpose(1, 2)?
            .contiguous()?)
    };
    let (qh, kh, vh) = (split(q, tq)?, split(k, tk)?, split(v, tk)?);
    let scores = qh.matmul(&kh.transpose(2, 3)?.contiguous()?)?;
    let attn = attention_softmax(&scores, scale, bias)?;
    let out = attn.matmul(&vh)?; // [b, h, tq, hd]
    Ok(out.transpose(1, 2)?.reshape((b, tq, d))?)
}

/// The f32 data of a contiguous CPU tensor's storage (a read guard from
/// [`Tensor::storage_and_layout`] kept alive by the caller).
fn storage_slice<'a>(
    s: &'a candle_core::Storage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a [f32]> {
    let candle_core::Storage::Cpu(cpu) = s else {
        return Err(candle_core::Error::Msg(format!(
            "{op}: CPU tensor expected"
        )));
    };
    slice(cpu, l, op)
}

/// Self-attention on packed projections: `qkv = [q | k | v]` along the last dim (one matmul
/// for all three, see [`crate::MultiHeadAttention`]), same maths as [`attention`], with a
/// backward pass to `qkv`.
///
/// Shapes: `qkv: [b, t, 3 * dim]`, `bias: [b, t]` -> `[b, t, dim]`.
pub fn self_attention_packed(qkv: &Tensor, heads: usize, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    let d = d3 / 3;
    if d3 % 3 != 0 || d == 0 || t == 0 || heads == 0 || d % heads != 0 {
        return Err(crate::error::NnError::Config(format!(
            "packed self-attention with {heads} heads got qkv {:?}",
            qkv.dims()
        )));
    }
    check_bias(bias, b, t)?;
    let mut ts = vec![qkv];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = PackedAttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(qkv.contiguous()?.apply_op1(op)?);
    }
    let q = qkv.narrow(2, 0, d)?;
    let k = qkv.narrow(2, d, d)?;
    let v = qkv.narrow(2, 2 * d, d)?;
    attention(&q, &k, &v, heads, bias)
}

/// Cross-attention on packed key / value projections `kv = [k | v]`; see
/// [`self_attention_packed`].
///
/// Shapes: `q: [b, tq, dim]`, `kv: [b, tk, 2 * dim]`, `bias: [b, tk]` -> `[b, tq, dim]`.
pub fn cross_attention_packed(
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, _, d) = q.dims3()?;
    let (bk, tk, d2) = kv.dims3()?;
    if bk != b || d2 != 2 * d || d == 0 || tk == 0 || heads == 0 || d % heads != 0 {
        return Err(crate::error::NnError::Config(format!(
            "packed cross-attention with {heads} heads got q {:?}, kv {:?}",
            q.dims(),
            kv.dims()
        )));
    }
    check_bias(bias, b, tk)?;
    let mut ts = vec![q, kv];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = PackedAttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(q.contiguous()?.apply_op2(&kv.contiguous()?, op)?);
    }
    let k = kv.narrow(2, 0, d)?;
    let v = kv.narrow(2, d, d)?;
    attention(q, &k, &v, heads, bias)
}

fn check_bias(bias: Option<&Tensor>, b: usize, tk: usize) -> Result<()> {
    match bias {
        Some(m) if m.dims() != [b, tk] => Err(crate::error::NnError::Config(format!(
            "attention bias must be [{b}, {tk}], got {:?}",
            m.dims()
        ))),
        _ => Ok(()),
    }
}

/// Where q, k and v of one attention call live: element `j` of head `h` of token `i` of batch
/// element `bi` is at `(bi * t + i) * rs + off + h * hd + j` of its slice (`t` = `tq` for q,
/// `tk` for k and v), so packed `[q | k | v]` projections are read without copies.
#[derive(Clone, Copy)]
struct AttnGeom {
    b: usize,
    tq: usize,
    tk: usize,
    d: usize,
    hd: usize,
    heads: usize,
    scale: f32,
    q_rs: usize,
    q_off: usize,
    kv_rs: usize,
    k_off: usize,
    v_off: usize,
}

impl AttnGeom {
    fn new(
        (b, tq, tk, d): (usize, usize, usize, usize),
        heads: usize,
        (q_rs, q_off): (usize, usize),
        (kv_rs, k_off, v_off): (usize, usize, usize),
    ) -> Self {
        let hd = d / heads.max(1);
        AttnGeom {
            b,
            tq,
            tk,
            d,
            hd,
            heads,
            scale: 1.0 / (hd.max(1) as f32).sqrt(),
            q_rs,
            q_off,
            kv_rs,
            k_off,
            v_off,
        }
    }

    fn q<'a>(&self, q: &'a [f32], bi: usize, h: usize) -> MatRef<'a> {
        let off = bi * self.tq * self.q_rs + self.q_off + h * self.hd;
        MatRef::rows(q, off, self.tq, self.hd, self.q_rs)
    }

    fn kv<'a>(&self, x: &'a [f32], col: usize, bi: usize, h: usize) -> MatRef<'a> {
        let off = bi * self.tk * self.kv_rs + col + h * self.hd;
        MatRef::rows(x, off, self.tk, self.hd, self.kv_rs)
    }

    /// `P = softmax(scale q_h k_h^T + bias)` of batch element `bi`, head `h`, into `p [tq * tk]`.
    fn probs(
        &self,
        p: &mut [f32],
        q: &[f32],
        k: &[f32],
        bias: Option<&[f32]>,
        bi: usize,
        h: usize,
    ) -> candle_core::Result<()> {
        let tk = self.tk;
        let kh = self.kv(k, self.k_off, bi, h);
        crate::gemm::matmul(p, 0, tk, false, self.q(q, bi, h), kh.t(), 1).map_err(msg)?;
        let brow = bias.map(|bv| &bv[bi * tk..(bi + 1) * tk]);
        for row in p.chunks_mut(tk) {
            match brow {
                Some(br) => row
                    .iter_mut()
                    .zip(br)
                    .for_each(|(v, b)| *v = self.scale * *v + b),
                None => row.iter_mut().for_each(|v| *v *= self.scale),
            }
            softmax_row(row);
        }
        Ok(())
    }

    /// The attention output of batch element `bi` into `o [tq * d]` (row-major).
    fn forward_batch(
        &self,
        o: &mut [f32],
        (q, k, v): (&[f32], &[f32], &[f32]),
        bias: Option<&[f32]>,
        bi: usize,
    ) -> candle_core::Result<()> {
        let mut p = vec![0f32; self.tq * self.tk];
        for h in 0..self.heads {
            self.probs(&mut p, q, k, bias, bi, h)?;
            let pm = MatRef::rows(&p, 0, self.tq, self.tk, self.tk);
            let vh = self.kv(v, self.v_off, bi, h);
            crate::gemm::matmul(o, h * self.hd, self.d, false, pm, vh, 1).map_err(msg)?;
        }
        Ok(())
    }

    /// The whole output `[b, tq, d]`, batch elements in parallel.
    fn forward(
        &self,
        qkv: (&[f32], &[f32], &[f32]),
        bias: Option<&[f32]>,
    ) -> candle_core::Result<Vec<f32>> {
        let mut out = vec![0f32; self.b * self.tq * self.d];
        out.par_chunks_mut((self.tq * self.d).max(1))
            .enumerate()
            .try_for_each(|(bi, o)| self.forward_batch(o, qkv, bias, bi))?;
        Ok(out)
    }

    /// Gradients `(dq [tq * d], dk [tk * d], dv [tk * d])` (row-major) of batch element `bi`
    /// from the incoming gradient `g [b, tq, d]`, the weights `P` recomputed:
    /// `dV = P^T dO`, `dP = dO V^T`, `dS = scale P (dP - rowsum(dP P))`, `dQ = dS K`,
    /// `dK = dS^T Q`.
    fn backward_batch(
        &self,
        (q, k, v): (&[f32], &[f32], &[f32]),
        g: &[f32],
        bias: Option<&[f32]>,
        bi: usize,
    ) -> candle_core::Result<[Vec<f32>; 3]> {
        let AttnGeom { tq, tk, d, hd, .. } = *self;
        let mut dq = vec![0f32; tq * d];
        let mut dk = vec![0f32; tk * d];
        let mut dv = vec![0f32; tk * d];
        let mut p = vec![0f32; tq * tk];
        let mut dp = vec![0f32; tq * tk];
        for h in 0..self.heads {
            let go = MatRef::rows(g, bi * tq * d + h * hd, tq, hd, d);
            let (qh, kh, vh) = (
                self.q(q, bi, h),
                self.kv(k, self.k_off, bi, h),
                self.kv(v, self.v_off, bi, h),
            );
            self.probs(&mut p, q, k, bias, bi, h)?;
            let pm = MatRef::rows(&p, 0, tq, tk, tk);
            crate::gemm::matmul(&mut dv, h * hd, d, false, pm.t(), go, 1).map_err(msg)?;
            crate::gemm::matmul(&mut dp, 0, tk, false, go, vh.t(), 1).map_err(msg)?;
            for (drow, prow) in dp.chunks_mut(tk).zip(p.chunks(tk)) {
                let dot: f32 = drow.iter().zip(prow).map(|(a, b)| a * b).sum();
                drow.iter_mut()
                    .zip(prow)
                    .for_each(|(dv, pv)| *dv = self.scale * pv * (*dv - dot));
            }
            let ds = MatRef::rows(&dp, 0, tq, tk, tk);
            crate::gemm::matmul(&mut dq, h * hd, d, false, ds, kh, 1).map_err(msg)?;
            crate::gemm::matmul(&mut dk, h * hd, d, false, ds.t(), qh, 1).map_err(msg)?;
        }
        Ok([dq, dk, dv])
    }

    /// [`AttnGeom::backward_batch`] for every batch element, in parallel.
    fn backward(
        &self,
        qkv: (&[f32], &[f32], &[f32]),
        g: &[f32],
        bias: Option<&[f32]>,
    ) -> candle_core::Result<Vec<[Vec<f32>; 3]>> {
        if g.len() != self.b * self.tq * self.d {
            return Err(candle_core::Error::Msg(format!(
                "valuerl-attention-bwd: grad of {} values for [{}, {}, {}]",
                g.len(),
                self.b,
                self.tq,
                self.d
            )));
        }
        (0..self.b)
            .into_par_iter()
            .map(|bi| self.backward_batch(qkv, g, bias, bi))
            .collect()
    }
}

fn msg(e: crate::error::NnError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// Concatenates, for every batch element `bi`, the row-major blocks `per[bi][j]` (`rows x
/// width_j`) for `j` in `parts` column-wise into one `[b, rows, sum(width_j)]` tensor: the
/// gradient of q, k or v alone, or of packed `[q | k | v]` / `[k | v]` projections.
fn interleave(
    per: &[[Vec<f32>; 3]],
    parts: &[usize],
    rows: usize,
    shape: Shape,
) -> candle_core::Result<Tensor> {
    let widths: Vec<usize> = parts
        .iter()
        .map(|&j| per.first().map_or(0, |p| p[j].len() / rows.max(1)))
        .collect();
    let width: usize = widths.iter().sum();
    let mut out = vec![0f32; per.len() * rows * width];
    out.par_chunks_mut((rows * width).max(1))
        .zip(per.par_iter())
        .for_each(|(o, grads)| {
            for (i, orow) in o.chunks_mut(width.max(1)).enumerate() {
                let mut c = 0;
                for (&j, &w) in parts.iter().zip(&widths) {
                    orow[c..c + w].copy_from_slice(&grads[j][i * w..(i + 1) * w]);
                    c += w;
                }
            }
        });
    Tensor::from_vec(out, shape, &candle_core::Device::Cpu)
}

/// [`attention`]: separate `q`, `k`, `v` tensors `[b, t, dim]`.
struct AttentionOp {
    heads: usize,
    /// `[b, tk]` additive bias, contiguous.
    bias: Option<Tensor>,
}

impl AttentionOp {
    fn geom(&self, lq: &Layout, lk: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, tq, d) = lq.shape().dims3()?;
        let (_, tk, _) = lk.shape().dims3()?;
        Ok(AttnGeom::new((b, tq, tk, d), self.heads, (d, 0), (d, 0, 0)))
    }
}

/// Runs `f` with the bias data, if any.
fn with_bias<T>(
    bias: &Option<Tensor>,
    op: &str,
    f: impl FnOnce(Option<&[f32]>) -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    match bias {
        Some(b) => {
            let (s, l) = b.storage_and_layout();
            f(Some(storage_slice(&s, l, op)?))
        }
        None => f(None),
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let qkv = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let geom = self.geom(l1, l2)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward(qkv, bias))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = "valuerl-attention-bwd";
        let g = grad.contiguous()?;
        let (sq, lq) = q.storage_and_layout();
        let (sk, lk) = k.storage_and_layout();
        let (sv, lv) = v.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let data = (
            storage_slice(&sq, lq, op)?,
            storage_slice(&sk, lk, op)?,
            storage_slice(&sv, lv, op)?,
        );
        let geom = self.geom(lq, lk)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| geom.backward(data, gd, bias))?;
        Ok((
            Some(interleave(&per, &[0], geom.tq, q.shape().clone())?),
            Some(interleave(&per, &[1], geom.tk, k.shape().clone())?),
            Some(interleave(&per, &[2], geom.tk, v.shape().clone())?),
        ))
    }
}

/// [`self_attention_packed`] (one input `[q | k | v]`) and [`cross_attention_packed`] (inputs
/// `q` and `[k | v]`).
struct PackedAttentionOp {
    heads: usize,
    /// `[b, tk]` additive bias, contiguous.
    bias: Option<Tensor>,
}

impl PackedAttentionOp {
    fn self_geom(&self, l: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, t, d3) = l.shape().dims3()?;
        let d = d3 / 3;
        Ok(AttnGeom::new(
            (b, t, t, d),
            self.heads,
            (d3, 0),
            (d3, d, 2 * d),
        ))
    }

    fn cross_geom(&self, lq: &Layout, lkv: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, tq, d) = lq.shape().dims3()?;
        let (_, tk, d2) = lkv.shape().dims3()?;
        Ok(AttnGeom::new(
            (b, tq, tk, d),
            self.heads,
            (d, 0),
            (d2, 0, d),
        ))
    }
}

impl CustomOp1 for PackedAttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-self-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let x = slice(s, l, op)?;
        let geom = self.self_geom(l)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward((x, x, x), bias))?;
        Ok((CpuStorage::F32(out), Shape::from((geom.b, geom.tq, geom.d))))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let op = "valuerl-self-attention-bwd";
        let g = grad.contiguous()?;
        let (sx, lx) = qkv.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let x = storage_slice(&sx, lx, op)?;
        let geom = self.self_geom(lx)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| geom.backward((x, x, x), gd, bias))?;
        Ok(Some(interleave(
            &per,
            &[0, 1, 2],
            geom.tq,
            qkv.shape().clone(),
        )?))
    }
}

impl CustomOp2 for PackedAttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-cross-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (q, kv) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        let geom = self.cross_geom(l1, l2)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward((q, kv, kv), bias))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let op = "valuerl-cross-attention-bwd";
        let g = grad.contiguous()?;
        let (sq, lq) = q.storage_and_layout();
        let (skv, lkv) = kv.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let (qd, kvd) = (storage_slice(&sq, lq, op)?, storage_slice(&skv, lkv, op)?);
        let geom = self.cross_geom(lq, lkv)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| {
            geom.backward((qd, kvd, kvd), gd, bias)
        })?;
        Ok((
            Some(interleave(&per, &[0], geom.tq, q.shape().clone())?),
            Some(interleave(&per, &[1, 2], geom.tk, kv.shape().clone())?),
        ))
    }
}

// ---------------------------------------------------------------------------------------
// A whole pre-norm transformer block, inference only
// ---------------------------------------------------------------------------------------

/// One pre-norm transformer block, `x + attn(ln1(x))` then `+ mlp(ln2(.))`, computed on plain
/// buffers in inference mode: five allocations per block instead of one per op, the residual
/// adds folded into the output projections (the product is accumulated onto `x + bias`) and
/// the GELU applied in place. Same maths as the layer-by-layer path (tested against it).
pub(crate) struct BlockInference<'a> {
    /// Layer norm 1 `(weight, bias, eps)`.
    pub ln1: (&'a Tensor, &'a Tensor, f64),
    /// `[q | k | v]` projection weight `[3d, d]` and bias `[3d]`.
    pub qkv: (&'a Tensor, &'a Tensor),
    /// Output projection `[d, d]`, `[d]`.
    pub out: (&'a Tensor, &'a Tensor),
    /// Layer norm 2.
    pub ln2: (&'a Tensor, &'a Tensor, f64),
    /// MLP `fc1 [h, d]`, `[h]` (tanh-GELU after it).
    pub fc1: (&'a Tensor, &'a Tensor),
    /// MLP `fc2 [d, h]`, `[d]`.
    pub fc2: (&'a Tensor, &'a Tensor),
    /// Attention heads.
    pub heads: usize,
}

impl BlockInference<'_> {
    /// Whether every tensor is f32 on the CPU (the only case this path handles).
    pub fn applies(&self, x: &Tensor, bias: Option<&Tensor>) -> bool {
        let mut ts = vec![
            x, self.ln1.0, self.ln1.1, self.qkv.0, self.qkv.1, self.out.0, self.out.1, self.ln2.0,
            self.ln2.1, self.fc1.0, self.fc1.1, self.fc2.0, self.fc2.1,
        ];
        ts.extend(bias);
        crate::mode::in_inference() && fused_ok(&ts)
    }

    /// Shapes: `x: [b, t, d]`, `bias: [b, t]` -> `[b, t, d]`.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let (h, _) = self.fc1.0.dims2()?;
        if self.heads == 0 || d == 0 || t == 0 || h == 0 || !d.is_multiple_of(self.heads) {
            return Err(crate::error::NnError::Config(format!(
                "transformer block with {} heads got {:?}",
                self.heads,
                x.dims()
            )));
        }
        check_bias(bias, b, t)?;
        let x = x.contiguous()?;
        let bias = bias.map(Tensor::contiguous).transpose()?;
        let op = "valuerl-block";
        fn guard(
            t: &Tensor,
        ) -> (
            std::sync::RwLockReadGuard<'_, candle_core::Storage>,
            &Layout,
        ) {
            t.storage_and_layout()
        }
        let g = [
            guard(&x),
            guard(self.ln1.0),
            guard(self.ln1.1),
            guard(self.qkv.0),
            guard(self.qkv.1),
            guard(self.out.0),
            guard(self.out.1),
            guard(self.ln2.0),
            guard(self.ln2.1),
            guard(self.fc1.0),
            guard(self.fc1.1),
            guard(self.fc2.0),
            guard(self.fc2.1),
        ];
        let mut v = Vec::with_capacity(g.len());
        for (s, l) in &g {
            v.push(storage_slice(s, l, op)?);
        }
        let bg = bias.as_ref().map(guard);
        let bv = match &bg {
            Some((s, l)) => Some(storage_slice(s, l, op)?),
            None => None,
        };
        let n = b * t;
        let threads = rayon::current_num_threads();
        let lin = |out: &mut Vec<f32>, inp: &[f32], w: &[f32], bias: &[f32], k: usize, m: usize| {
            // out (already holding the rows to accumulate onto) += bias + inp @ w^T
            out.par_chunks_mut(ROW_BLOCK * m).for_each(|blk| {
                blk.chunks_mut(m)
                    .for_each(|r| r.iter_mut().zip(bias).for_each(|(o, b)| *o += b))
            });
            crate::gemm::matmul(
                out,
                0,
                m,
                true,
                MatRef::rows(inp, 0, n, k, k),
                MatRef::rows(w, 0, m, k, k).t(),
                threads,
            )
        };
        let ln = |out: &mut [f32], inp: &[f32], w: &[f32], bb: &[f32], eps: f64| {
            layer_norm_rows(out, inp, w, bb, eps as f32)
        };
        let xs = v[0];
        // h = ln1(x)
        let mut hbuf = vec![0f32; n * d];
        ln(&mut hbuf, xs, v[1], v[2], self.ln1.2);
        // qkv = h Wqkv^T + bqkv
        let mut qkv = vec![0f32; n * 3 * d];
        lin(&mut qkv, &hbuf, v[3], v[4], d, 3 * d)?;
        // a = attention(qkv)
        let geom = AttnGeom::new((b, t, t, d), self.heads, (3 * d, 0), (3 * d, d, 2 * d));
        let a = geom
            .forward((&qkv, &qkv, &qkv), bv)
            .map_err(crate::error::NnError::from)?;
        drop(qkv);
        // x1 = x + a Wo^T + bo
        let mut x1 = xs.to_vec();
        lin(&mut x1, &a, v[5], v[6], d, d)?;
        drop(a);
        // h = ln2(x1); m = gelu(h W1^T + b1); out = x1 + m W2^T + b2
        ln(&mut hbuf, &x1, v[7], v[8], self.ln2.2);
        let mut hid = vec![0f32; n * h];
        lin(&mut hid, &hbuf, v[9], v[10], d, h)?;
        gelu_tanh_slice(&mut hid);
        lin(&mut x1, &hid, v[11], v[12], h, d)?;
        Ok(Tensor::from_vec(x1, (b, t, d), &candle_core::Device::Cpu)?)
    }
}

#[cfg(test)]
mod tests {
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
}
