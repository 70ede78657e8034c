//! Differentiable tensor functions composed from primitive candle ops.
//!
//! candle's fused `candle_nn::ops::softmax_last_dim`, `layer_norm` and `rms_norm` have no
//! backward pass and silently give zero gradients upstream; everything here is built from
//! ops that do (`exp`, `sum_keepdim`, `broadcast_*`, `sqrt`, ...), except that [`softmax`]
//! over the last dim of an f32 CPU tensor hands over to the fused kernel of
//! [`crate::kernels`], which has its own backward pass.

use candle_core::{Tensor, D};

use crate::error::Result;

/// Softmax over `dim`. Over the last dim of an f32 CPU tensor it is the fused kernel
/// [`crate::kernels::softmax_last_dim`] (with its backward pass); otherwise it is composed
/// from primitives (candle's fused kernel in inference mode).
///
/// Shape: `x: [..]` -> `[..]` (same shape).
pub fn softmax(x: &Tensor, dim: D) -> Result<Tensor> {
    if matches!(dim, D::Minus1) {
        if x.dtype() == candle_core::DType::F32 && x.device().is_cpu() {
            return crate::kernels::softmax_last_dim(x);
        }
        if crate::mode::in_inference() {
            return Ok(candle_nn::ops::softmax_last_dim(&x.contiguous()?)?);
        }
    }
    softmax_composed(x, dim)
}

/// Softmax over `dim` composed from primitives (max-subtracted, max detached); runs on any
/// device and dtype.
///
/// Shape: `x: [..]` -> `[..]` (same shape).
pub fn softmax_composed(x: &Tensor, dim: D) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(dim)?;
    Ok(e.broadcast_div(&s)?)
}

/// Softmax over the last dimension; see [`softmax`].
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    softmax(x, D::Minus1)
}

/// Log-softmax over `dim`, composed from primitives.
///
/// Shape: `x: [..]` -> `[..]`.
pub fn log_softmax(x: &Tensor, dim: D) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    let diff = x.broadcast_sub(&max)?;
    let lse = diff.exp()?.sum_keepdim(dim)?.log()?;
    Ok(diff.broadcast_sub(&lse)?)
}

/// Cross-entropy against soft targets, averaged over rows:
/// `mean_rows( -sum_k target[.., k] * log_softmax(logits)[.., k] )`.
///
/// Shapes: `logits: [.., k]`, `target: [.., k]` (rows sum to 1) -> scalar `[]`.
pub fn soft_cross_entropy(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let lp = log_softmax(logits, D::Minus1)?;
    let per_row = (lp * target)?.sum(D::Minus1)?.neg()?;
    Ok(per_row.mean_all()?)
}

/// Logistic sigmoid `1 / (1 + exp(-x))`, composed from primitives.
///
/// Shape: `x: [..]` -> `[..]`.
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    Ok((x.neg()?.exp()? + 1.0)?.recip()?)
}

/// Sum of squares of every entry: a convenient scalar test loss.
///
/// Shape: `x: [..]` -> `[]`.
pub fn sum_sq(x: &Tensor) -> Result<Tensor> {
    Ok(x.sqr()?.sum_all()?)
}

/// An additive attention bias from a keep-mask: 0 where `mask` is 1, `-1e9` where 0.
///
/// Shape: `mask: [b, tk]` (any numeric dtype) -> `[b, 1, 1, tk]` in `dtype`.
pub fn mask_to_bias(mask: &Tensor, dtype: candle_core::DType) -> Result<Tensor> {
    let (b, tk) = mask.dims2()?;
    let m = mask.to_dtype(dtype)?;
    let bias = ((m - 1.0)? * 1e9)?;
    Ok(bias.reshape((b, 1, 1, tk))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn softmax_matches_and_has_gradient() {
        let dev = Device::Cpu;
        let x = Var::new(&[[1.0f32, 2.0, 3.0], [0.0, 0.0, 5.0]], &dev).unwrap();
        let s = softmax_last_dim(x.as_tensor()).unwrap();
        let v: Vec<Vec<f32>> = s.to_vec2().unwrap();
        let e: Vec<f32> = [1.0f32, 2.0, 3.0].iter().map(|a| a.exp()).collect();
        let z: f32 = e.iter().sum();
        for k in 0..3 {
            assert!((v[0][k] - e[k] / z).abs() < 1e-6);
        }
        // d/dx of s[0][0]^2 is non-zero.
        let loss = s.sqr().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let gx = g.get(x.as_tensor()).unwrap();
        let n: f32 = gx.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(n > 0.0);
        let ls = log_softmax(x.as_tensor(), D::Minus1)
            .unwrap()
            .exp()
            .unwrap();
        let d: f32 = (ls - s)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-5);
    }

    #[test]
    fn soft_ce_and_sigmoid() {
        let dev = Device::Cpu;
        let logits = Tensor::new(&[[0.0f32, 0.0]], &dev).unwrap();
        let target = Tensor::new(&[[1.0f32, 0.0]], &dev).unwrap();
        let ce: f32 = soft_cross_entropy(&logits, &target)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!((ce - 2f32.ln()).abs() < 1e-6);
        let s: Vec<f32> = sigmoid(&Tensor::new(&[0.0f32, 2.0], &dev).unwrap())
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((s[0] - 0.5).abs() < 1e-7 && (s[1] - 1.0 / (1.0 + (-2f32).exp())).abs() < 1e-6);
    }
}
