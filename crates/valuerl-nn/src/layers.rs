//! Basic layers: [`Linear`], [`LayerNorm`], [`Mlp`], [`Embedding`].

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::init::{Init, ParamBuilder};

/// A fully connected layer `y = x W^T + b`. Parameters: `weight [out, in]`, `bias [out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// A linear layer with Xavier-uniform weight and zero bias.
    pub fn new(pb: ParamBuilder<'_>, in_dim: usize, out_dim: usize) -> Result<Self> {
        Self::with_init(pb, in_dim, out_dim, Init::XavierUniform, true)
    }

    /// A linear layer with the given weight init and, if `bias`, a zero bias.
    pub fn with_init(
        mut pb: ParamBuilder<'_>,
        in_dim: usize,
        out_dim: usize,
        init: Init,
        bias: bool,
    ) -> Result<Self> {
        let weight = pb.var("weight", &[out_dim, in_dim], init)?;
        let bias = if bias {
            Some(pb.var("bias", &[out_dim], Init::Zeros)?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Shape: `x: [.., in]` -> `[.., out]`: [`crate::kernels::linear`] (one fused op for
    /// f32 CPU tensors, leading dims flattened into one matmul otherwise).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::linear(x, &self.weight, self.bias.as_ref())
    }
}

/// Layer normalisation over the last dim, composed from mean/variance primitives (so it
/// has a backward pass). Parameters: `weight [dim]` (ones), `bias [dim]` (zeros).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// `(weight, bias, eps)`, for the fused kernels.
    pub(crate) fn parts(&self) -> (&Tensor, &Tensor, f64) {
        (&self.weight, &self.bias, self.eps)
    }

    /// A layer norm with eps `1e-6`.
    pub fn new(pb: ParamBuilder<'_>, dim: usize) -> Result<Self> {
        Self::with_eps(pb, dim, 1e-6)
    }

    /// A layer norm with the given eps.
    pub fn with_eps(mut pb: ParamBuilder<'_>, dim: usize, eps: f64) -> Result<Self> {
        let weight = pb.var("weight", &[dim], Init::Ones)?;
        let bias = pb.var("bias", &[dim], Init::Zeros)?;
        Ok(Self { weight, bias, eps })
    }

    /// Shape: `x: [.., dim]` -> `[.., dim]`; `(x - mean) / sqrt(var + eps) * weight + bias`
    /// with the biased variance. f32 CPU tensors take the fused kernel
    /// [`crate::kernels::layer_norm`] (with its backward pass); other devices use candle's
    /// fused kernel in inference mode and the composed primitives when training.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() == candle_core::DType::F32 && x.device().is_cpu() {
            return crate::kernels::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        if crate::mode::in_inference() {
            let x = x.contiguous()?;
            return Ok(candle_nn::ops::layer_norm(
                &x,
                &self.weight,
                &self.bias,
                self.eps as f32,
            )?);
        }
        crate::kernels::layer_norm_composed(x, &self.weight, &self.bias, self.eps)
    }
}

/// The non-linearity of an [`Mlp`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Activation {
    /// Exact GELU `x * Phi(x)` (PyTorch `nn.GELU()`).
    GeluErf,
    /// Tanh-approximated GELU (PyTorch `gelu(approximate="tanh")`, SigLIP's
    /// `gelu_pytorch_tanh`).
    #[default]
    GeluTanh,
    /// ReLU.
    Relu,
}

impl Activation {
    /// Applies the activation element-wise (all three have a backward pass). The tanh-GELU
    /// of an f32 CPU tensor is the fused [`crate::kernels::gelu_tanh`].
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::GeluErf => x.gelu_erf()?,
            Activation::GeluTanh => crate::kernels::gelu_tanh(x)?,
            Activation::Relu => x.relu()?,
        })
    }
}

/// `fc2(act(fc1(x)))`. Parameters: `fc1 [hidden, dim]`, `fc2 [dim_out, hidden]`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    /// `(fc1, fc2, activation)`, for the fused kernels.
    pub(crate) fn parts(&self) -> (&Linear, &Linear, Activation) {
        (&self.fc1, &self.fc2, self.act)
    }

    /// An MLP `dim -> hidden -> dim`.
    pub fn new(pb: ParamBuilder<'_>, dim: usize, hidden: usize, act: Activation) -> Result<Self> {
        Self::with_out(pb, dim, hidden, dim, act)
    }

    /// An MLP `dim -> hidden -> out`.
    pub fn with_out(
        mut pb: ParamBuilder<'_>,
        dim: usize,
        hidden: usize,
        out: usize,
        act: Activation,
    ) -> Result<Self> {
        let fc1 = Linear::new(pb.pp("fc1"), dim, hidden)?;
        let fc2 = Linear::new(pb.pp("fc2"), hidden, out)?;
        Ok(Self { fc1, fc2, act })
    }

    /// Shape: `x: [.., dim]` -> `[.., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(x)?;
        let h = match self.act {
            // fc1's output is fresh, so inference may apply the activation in place.
            Activation::GeluTanh => crate::kernels::gelu_tanh_in_place(h)?,
            act => act.apply(&h)?,
        };
        self.fc2.forward(&h)
    }
}

/// A lookup table. Parameter: `weight [vocab, dim]`, normal(0, 0.02).
#[derive(Debug, Clone)]
pub struct Embedding {
    weight: Tensor,
}

impl Embedding {
    /// An embedding table `[vocab, dim]` with normal(0, 0.02) entries.
    pub fn new(pb: ParamBuilder<'_>, vocab: usize, dim: usize) -> Result<Self> {
        Self::with_init(pb, vocab, dim, Init::Normal { std: 0.02 })
    }

    /// An embedding table with the given init.
    pub fn with_init(
        mut pb: ParamBuilder<'_>,
        vocab: usize,
        dim: usize,
        init: Init,
    ) -> Result<Self> {
        Ok(Self {
            weight: pb.var("weight", &[vocab, dim], init)?,
        })
    }

    /// The table `[vocab, dim]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Shape: `ids: [..]` u32 -> `[.., dim]`.
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let (_, dim) = self.weight.dims2()?;
        let mut shape = ids.dims().to_vec();
        let flat = ids.flatten_all()?;
        let rows = self.weight.index_select(&flat, 0)?;
        shape.push(dim);
        Ok(rows.reshape(shape)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use candle_core::Device;

    #[test]
    fn shapes() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(0, &dev);
        let lin = Linear::new(s.pp("lin"), 5, 7).unwrap();
        let x = Tensor::ones((2, 3, 5), candle_core::DType::F32, &dev).unwrap();
        assert_eq!(lin.forward(&x).unwrap().dims(), &[2, 3, 7]);
        assert!(lin
            .forward(&Tensor::ones((2, 4), candle_core::DType::F32, &dev).unwrap())
            .is_err());
        let ln = LayerNorm::new(s.pp("ln"), 5).unwrap();
        let y = ln.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 3, 5]);
        let mlp = Mlp::new(s.pp("mlp"), 5, 9, Activation::GeluErf).unwrap();
        assert_eq!(mlp.forward(&x).unwrap().dims(), &[2, 3, 5]);
        let emb = Embedding::new(s.pp("emb"), 11, 4).unwrap();
        let ids = Tensor::new(&[[1u32, 2, 3], [10, 0, 0]], &dev).unwrap();
        assert_eq!(emb.forward(&ids).unwrap().dims(), &[2, 3, 4]);
    }

    #[test]
    fn layer_norm_normalises() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(0, &dev);
        let ln = LayerNorm::new(s.pp("ln"), 4).unwrap();
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0, 4.0]], &dev).unwrap();
        let y: Vec<Vec<f32>> = ln.forward(&x).unwrap().to_vec2().unwrap();
        let sd = (1.25f32 + 1e-6).sqrt();
        for (k, v) in [1.0f32, 2.0, 3.0, 4.0].iter().enumerate() {
            assert!((y[0][k] - (v - 2.5) / sd).abs() < 1e-5);
        }
    }

    #[test]
    fn linear_matches_hand_computation() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(0, &dev);
        let lin = Linear::with_init(s.pp("l"), 2, 1, Init::Const(2.0), true).unwrap();
        let x = Tensor::new(&[[1.0f32, 3.0]], &dev).unwrap();
        let y: Vec<Vec<f32>> = lin.forward(&x).unwrap().to_vec2().unwrap();
        assert_eq!(y, vec![vec![8.0]]);
    }
}
