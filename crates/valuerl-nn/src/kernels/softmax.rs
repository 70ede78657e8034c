//! Softmax over the last dimension and the attention softmax (scale plus per-key bias), with
//! backward passes.

use super::*;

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
pub(super) struct SoftmaxOp {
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
pub(super) struct SoftmaxBwdOp {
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
                    let dot = dot_lanes(srow, grow);
                    for j in 0..k {
                        orow[j] = scale * srow[j] * (grow[j] - dot);
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}
