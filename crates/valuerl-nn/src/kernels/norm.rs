//! Layer norm: fused forward and backward over the last dimension.

use super::*;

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
#[inline(always)]
pub(super) fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = sum_lanes(row) / n;
    let var = fold_lanes(row, 0.0, |a, v| a + (v - mean) * (v - mean), |a, b| a + b) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `out = (x - mean) / sqrt(var + eps) * w + b` for every row of `x` (row length `w.len()`),
/// rows split over the rayon pool.
pub(super) fn layer_norm_rows(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let d = w.len().max(1);
    out.par_chunks_mut(ROW_BLOCK * d)
        .zip(x.par_chunks(ROW_BLOCK * d))
        .for_each(|(o, xs)| super::simd::layer_norm_rows_seq(o, xs, w, b, eps));
}

/// The layer norm's backward for one row `x` with incoming gradient `g`: writes
/// `dx = rstd (dxh - mean(dxh) - xh mean(dxh xh))` (`xh = (x - mean) rstd`, `dxh = g w`)
/// and adds the row's `g xh` to `dw` and `g` to `db`; `work` is a work row of twice the
/// length. The two means are lane reductions ([`sum_lanes`], [`dot_lanes`]), so every loop
/// vectorises.
#[inline(always)]
pub(super) fn layer_norm_bwd_row(
    (dx, x, g): (&mut [f32], &[f32], &[f32]),
    w: &[f32],
    eps: f32,
    work: &mut [f32],
    (dw, db): (&mut [f32], &mut [f32]),
) {
    let d = w.len();
    let inv_d = 1.0 / d as f32;
    let (mean, rstd) = row_stats(x, eps);
    let (xh, dxh) = work[..2 * d].split_at_mut(d);
    for ((((h, dh), xv), gv), wv) in xh.iter_mut().zip(dxh.iter_mut()).zip(x).zip(g).zip(w) {
        *h = (xv - mean) * rstd;
        *dh = gv * wv;
    }
    for (((a, b), gv), h) in dw.iter_mut().zip(db.iter_mut()).zip(g).zip(&*xh) {
        *a += gv * h;
        *b += gv;
    }
    let m1 = sum_lanes(dxh) * inv_d;
    let m2 = dot_lanes(dxh, xh) * inv_d;
    for ((o, dh), h) in dx.iter_mut().zip(&*dxh).zip(&*xh) {
        *o = rstd * (dh - m1 - h * m2);
    }
}

/// One row of [`layer_norm_rows`]: `out = (x - mean) * rstd * w + b`.
#[inline(always)]
pub(super) fn layer_norm_row(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let (mean, rstd) = row_stats(x, eps);
    for (((o, xv), wv), bv) in out.iter_mut().zip(x).zip(w).zip(b) {
        *o = (xv - mean) * rstd * wv + bv;
    }
}

pub(super) struct LayerNormOp {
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
pub(super) struct LayerNormBwdOp {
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
        let mut out = vec![0f32; n + 2 * d];
        let (dx_all, _) = out.split_at_mut(n);
        // Per block: dx rows written in place, partial (dweight, dbias) returned in order.
        let partials: Vec<Vec<f32>> = dx_all
            .par_chunks_mut(ROW_BLOCK * d)
            .zip(x.par_chunks(ROW_BLOCK * d))
            .zip(g.par_chunks(ROW_BLOCK * d))
            .map(|((dxs, xs), gs)| {
                let mut part = vec![0f32; 2 * d];
                let (dw, db) = part.split_at_mut(d);
                super::simd::layer_norm_bwd_rows_seq(dxs, xs, gs, w, eps, (dw, db));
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
