//! Element-wise kernels: tanh-GELU with its backward, the parallel residual add, and their
//! in-place inference variants.

use super::*;

pub(super) const GELU_K: f32 = 0.797_884_6; // sqrt(2 / pi)
pub(super) const GELU_C: f32 = 0.044_715;
/// Elements per parallel task of the element-wise kernels.
pub(super) const ELEM_BLOCK: usize = 16 * 1024;

/// `tanh(u)` as `1 - 2 / (exp(2u) + 1)` with [`exp_fast`] (libm's `tanhf` goes through
/// `expm1f` and was 15 % of a one-step policy call in `perf`). Saturates correctly at both
/// ends.
#[inline(always)]
pub(super) fn tanh_fast(u: f32) -> f32 {
    1.0 - 2.0 / (exp_fast(2.0 * u) + 1.0)
}

/// The tanh-GELU of one value.
#[inline(always)]
pub(super) fn gelu_tanh_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_fast(GELU_K * (x + GELU_C * x * x * x)))
}

/// The tanh-GELU's derivative at `x`:
/// `0.5 (1 + t) + 0.5 x (1 - t^2) sqrt(2/pi) (1 + 3 * 0.044715 x^2)`, `t = tanh(..)`.
#[inline(always)]
pub(super) fn gelu_tanh_grad(x: f32) -> f32 {
    let t = tanh_fast(GELU_K * (x + GELU_C * x * x * x));
    let du = GELU_K * (1.0 + 3.0 * GELU_C * x * x);
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du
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
            .for_each(|(o, xs)| super::simd::gelu_tanh_into(o, xs));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(
            x.apply_op2_no_bwd(&grad.contiguous()?, &GeluTanhBwdOp)?,
        ))
    }
}

pub(super) struct GeluTanhBwdOp;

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
                o.copy_from_slice(gs);
                super::simd::gelu_tanh_bwd_in_place(o, xs);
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

pub(super) struct AddOp;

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

pub(super) struct AddInPlace;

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

pub(super) struct GeluInPlace;

/// The tanh-GELU applied in place to every value, split over the rayon pool.
pub(super) fn gelu_tanh_slice(x: &mut [f32]) {
    x.par_chunks_mut(ELEM_BLOCK)
        .for_each(super::simd::gelu_tanh_in_place);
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

pub(crate) fn slice_mut<'a>(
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
