//! Linear-with-bias as one op (the bias rows written first, the product accumulated onto
//! them), with its backward pass.

use super::*;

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

pub(super) struct LinearOp;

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
pub(super) struct LinearBwdOp {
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
