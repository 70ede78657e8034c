//! Multi-head attention and pre-norm transformer blocks.
//!
//! Parameter names follow SigLIP / HF CLIP: `self_attn.{q,k,v,out}_proj`, `layer_norm1`,
//! `layer_norm2`, `mlp.fc1`, `mlp.fc2`.

use candle_core::Tensor;

use crate::error::{NnError, Result};
use crate::init::ParamBuilder;
use crate::kernels;
use crate::layers::{Activation, LayerNorm, Linear, Mlp};
use crate::ops;

/// Scaled dot-product multi-head attention with projections `q_proj`, `k_proj`,
/// `v_proj`, `out_proj` (each `[dim, dim]` plus bias).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
    dim: usize,
}

impl MultiHeadAttention {
    /// Attention of width `dim` split into `heads` heads (`dim % heads == 0`).
    pub fn new(mut pb: ParamBuilder<'_>, dim: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            return Err(NnError::Config(format!(
                "attention dim {dim} must be a positive multiple of heads {heads}"
            )));
        }
        Ok(Self {
            q_proj: Linear::new(pb.pp("q_proj"), dim, dim)?,
            k_proj: Linear::new(pb.pp("k_proj"), dim, dim)?,
            v_proj: Linear::new(pb.pp("v_proj"), dim, dim)?,
            out_proj: Linear::new(pb.pp("out_proj"), dim, dim)?,
            heads,
            dim,
        })
    }

    /// Number of heads.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Model width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Shapes: `q_in: [b, tq, dim]`, `kv_in: [b, tk, dim]`, `mask: [b, tk]` (1 = attend,
    /// 0 = padding; any numeric dtype) -> `[b, tq, dim]`.
    pub fn forward(&self, q_in: &Tensor, kv_in: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, _, d) = q_in.dims3()?;
        let (bk, tk, dk) = kv_in.dims3()?;
        if d != self.dim || dk != self.dim || b != bk {
            return Err(NnError::Config(format!(
                "attention of width {} got q {:?}, kv {:?}",
                self.dim,
                q_in.dims(),
                kv_in.dims()
            )));
        }
        let bias = key_bias(mask, b, tk, q_in.dtype())?;
        let bias = bias.as_ref();
        // softmax(q_h k_h^T / sqrt(hd) + bias) v_h per head, fused (with its backward). The
        // projections that read the same input run as one matmul on their stacked weights
        // (`[q | k | v]` for self-attention, `[k | v]` for cross-attention); the attention
        // kernel reads the heads out of the packed result in place.
        let out = if q_in.id() == kv_in.id() {
            match stack(&[&self.q_proj, &self.k_proj, &self.v_proj])? {
                Some((w, bb)) => {
                    let qkv = kernels::linear(q_in, &w, Some(&bb))?; // [b, t, 3 dim]
                    kernels::self_attention_packed(&qkv, self.heads, bias)?
                }
                None => self.separate(q_in, kv_in, bias)?,
            }
        } else {
            match stack(&[&self.k_proj, &self.v_proj])? {
                Some((w, bb)) => {
                    let q = self.q_proj.forward(q_in)?; // [b, tq, dim]
                    let kv = kernels::linear(kv_in, &w, Some(&bb))?; // [b, tk, 2 dim]
                    kernels::cross_attention_packed(&q, &kv, self.heads, bias)?
                }
                None => self.separate(q_in, kv_in, bias)?,
            }
        }; // [b, tq, dim]
        self.out_proj.forward(&out)
    }
}

impl MultiHeadAttention {
    /// Attention with the three projections applied one by one (layers without biases).
    fn separate(&self, q_in: &Tensor, kv_in: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let q = self.q_proj.forward(q_in)?;
        let k = self.k_proj.forward(kv_in)?;
        let v = self.v_proj.forward(kv_in)?;
        kernels::attention(&q, &k, &v, self.heads, bias)
    }
}

/// The additive attention bias `[b, tk]` of a keep-mask `[b, tk]` (see
/// [`ops::mask_to_bias`]); a mask of another shape is an error.
fn key_bias(
    mask: Option<&Tensor>,
    b: usize,
    tk: usize,
    dtype: candle_core::DType,
) -> Result<Option<Tensor>> {
    let Some(m) = mask else {
        return Ok(None);
    };
    if m.dims() != [b, tk] {
        return Err(NnError::Config(format!(
            "attention mask must be [{b}, {tk}], got {:?}",
            m.dims()
        )));
    }
    Ok(Some(ops::mask_to_bias(m, dtype)?.reshape((b, tk))?))
}

/// The weights `[n * out, in]` and biases `[n * out]` of linear layers stacked along the
/// output dim, so that one matmul computes all of them; `None` if a layer has no bias.
fn stack(layers: &[&Linear]) -> Result<Option<(Tensor, Tensor)>> {
    let biases: Option<Vec<&Tensor>> = layers.iter().map(|l| l.bias()).collect();
    let Some(biases) = biases else {
        return Ok(None);
    };
    let weights: Vec<&Tensor> = layers.iter().map(|l| l.weight()).collect();
    Ok(Some((Tensor::cat(&weights, 0)?, Tensor::cat(&biases, 0)?)))
}

/// A pre-norm transformer block:
/// `x = x + self_attn(layer_norm1(x)); x = x + mlp(layer_norm2(x))`.
#[derive(Debug, Clone)]
pub struct TransformerBlock {
    layer_norm1: LayerNorm,
    self_attn: MultiHeadAttention,
    layer_norm2: LayerNorm,
    mlp: Mlp,
}

impl TransformerBlock {
    /// A block of width `dim`, `heads` heads and MLP hidden width `mlp_hidden`.
    pub fn new(
        mut pb: ParamBuilder<'_>,
        dim: usize,
        heads: usize,
        mlp_hidden: usize,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            layer_norm1: LayerNorm::new(pb.pp("layer_norm1"), dim)?,
            self_attn: MultiHeadAttention::new(pb.pp("self_attn"), dim, heads)?,
            layer_norm2: LayerNorm::new(pb.pp("layer_norm2"), dim)?,
            mlp: Mlp::new(pb.pp("mlp"), dim, mlp_hidden, act)?,
        })
    }

    /// Shapes: `x: [b, t, dim]`, `mask: [b, t]` (1 = keep) -> `[b, t, dim]`.
    ///
    /// For f32 CPU tensors with a tanh-GELU MLP and biased projections the block runs fused
    /// ([`kernels::FusedBlock`]): on plain buffers in inference, as one autograd op with its
    /// own backward pass in training; otherwise layer by layer.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        if let Some(y) = self.forward_fused(x, mask)? {
            return Ok(y);
        }
        self.forward_layers(x, mask)
    }

    /// [`TransformerBlock::forward`] layer by layer, each layer its own autograd node.
    fn forward_layers(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let h = self.layer_norm1.forward(x)?;
        let x = kernels::add_in_place(self.self_attn.forward(&h, &h, mask)?, x)?;
        let h = self.layer_norm2.forward(&x)?;
        kernels::add_in_place(self.mlp.forward(&h)?, &x)
    }
}

impl TransformerBlock {
    /// The whole block as one [`kernels::FusedBlock`] call (f32 CPU, tanh-GELU, biased
    /// projections): [`kernels::FusedBlock::forward`] in inference mode,
    /// [`kernels::block_train`] otherwise; `None` when that path does not apply.
    fn forward_fused(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Option<Tensor>> {
        let Some(qkv) = self.stacked_qkv()? else {
            return Ok(None);
        };
        let Some(blk) = self.fused_parts(&qkv) else {
            return Ok(None);
        };
        let (b, t, _) = x.dims3()?;
        let bias = key_bias(mask, b, t, x.dtype())?;
        if !blk.applies(x, bias.as_ref()) {
            return Ok(None);
        }
        if crate::mode::in_inference() {
            blk.forward(x, bias.as_ref()).map(Some)
        } else {
            kernels::block_train(&blk, x, bias.as_ref()).map(Some)
        }
    }

    /// The `[q | k | v]` projection weight `[3d, d]` and bias `[3d]` stacked, for
    /// [`TransformerBlock::fused_parts`]; `None` if a projection has no bias.
    pub(crate) fn stacked_qkv(&self) -> Result<Option<(Tensor, Tensor)>> {
        let att = &self.self_attn;
        stack(&[&att.q_proj, &att.k_proj, &att.v_proj])
    }

    /// The block as a [`kernels::FusedBlock`] over `qkv` (from
    /// [`TransformerBlock::stacked_qkv`]); `None` unless the MLP is tanh-GELU and every
    /// layer has a bias.
    pub(crate) fn fused_parts<'a>(
        &'a self,
        qkv: &'a (Tensor, Tensor),
    ) -> Option<kernels::FusedBlock<'a>> {
        let (fc1, fc2, act) = self.mlp.parts();
        let att = &self.self_attn;
        if act != Activation::GeluTanh {
            return None;
        }
        Some(kernels::FusedBlock {
            ln1: self.layer_norm1.parts(),
            qkv: (&qkv.0, &qkv.1),
            out: (att.out_proj.weight(), att.out_proj.bias()?),
            ln2: self.layer_norm2.parts(),
            fc1: (fc1.weight(), fc1.bias()?),
            fc2: (fc2.weight(), fc2.bias()?),
            heads: att.heads,
        })
    }
}

/// A pre-norm block with cross-attention to a context:
/// `x = x + self_attn(layer_norm1(x));
///  x = x + cross_attn(layer_norm_cross(x), context);
///  x = x + mlp(layer_norm2(x))`.
/// The context is used as given (normalise it upstream if needed).
#[derive(Debug, Clone)]
pub struct CrossBlock {
    layer_norm1: LayerNorm,
    self_attn: MultiHeadAttention,
    layer_norm_cross: LayerNorm,
    cross_attn: MultiHeadAttention,
    layer_norm2: LayerNorm,
    mlp: Mlp,
}

impl CrossBlock {
    /// A cross block of width `dim` (the context must have width `dim` too).
    pub fn new(
        mut pb: ParamBuilder<'_>,
        dim: usize,
        heads: usize,
        mlp_hidden: usize,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            layer_norm1: LayerNorm::new(pb.pp("layer_norm1"), dim)?,
            self_attn: MultiHeadAttention::new(pb.pp("self_attn"), dim, heads)?,
            layer_norm_cross: LayerNorm::new(pb.pp("layer_norm_cross"), dim)?,
            cross_attn: MultiHeadAttention::new(pb.pp("cross_attn"), dim, heads)?,
            layer_norm2: LayerNorm::new(pb.pp("layer_norm2"), dim)?,
            mlp: Mlp::new(pb.pp("mlp"), dim, mlp_hidden, act)?,
        })
    }

    /// Shapes: `x: [b, t, dim]`, `context: [b, tc, dim]`, `x_mask: [b, t]`,
    /// `context_mask: [b, tc]` (1 = keep) -> `[b, t, dim]`.
    pub fn forward(
        &self,
        x: &Tensor,
        context: &Tensor,
        x_mask: Option<&Tensor>,
        context_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let h = self.layer_norm1.forward(x)?;
        let x = kernels::add_in_place(self.self_attn.forward(&h, &h, x_mask)?, x)?;
        let h = self.layer_norm_cross.forward(&x)?;
        let x = kernels::add_in_place(self.cross_attn.forward(&h, context, context_mask)?, &x)?;
        let h = self.layer_norm2.forward(&x)?;
        kernels::add_in_place(self.mlp.forward(&h)?, &x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use crate::test_util::max_abs_diff;
    use candle_core::{DType, Device, IndexOp, Var};

    #[test]
    fn fused_inference_block_matches_the_layer_path() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(7, &dev);
        let blk = TransformerBlock::new(s.pp("b"), 16, 4, 40, Activation::GeluTanh).unwrap();
        let mut rng = crate::init::named_rng(1, "block-test");
        let x = crate::init::normal_tensor(&mut rng, &[3, 9, 16], &dev, DType::F32).unwrap();
        let mask = Tensor::new(
            &[
                [1f32, 1., 1., 1., 1., 1., 0., 0., 0.],
                [1.; 9],
                [1., 0., 0., 0., 0., 0., 0., 0., 0.],
            ],
            &dev,
        )
        .unwrap();
        // 40 elements of 9 tokens span two chunks of `kernels::CHUNK_ROWS` rows; every
        // element keeps its first `1 + i % 9` tokens.
        let big = crate::init::normal_tensor(&mut rng, &[40, 9, 16], &dev, DType::F32).unwrap();
        let keep: Vec<f32> = (0..40)
            .flat_map(|i| (0..9).map(move |j| if j <= i % 9 { 1.0 } else { 0.0 }))
            .collect();
        let big_mask = Tensor::from_vec(keep, (40, 9), &dev).unwrap();
        for (x, m) in [
            (&x, None),
            (&x, Some(&mask)),
            (&big, None),
            (&big, Some(&big_mask)),
        ] {
            let want = blk.forward_layers(x, m).unwrap();
            let fused = crate::mode::inference(|| blk.forward_fused(x, m)).unwrap();
            let got = fused.expect("the fused path applies");
            let d = max_abs_diff(&want, &got);
            assert!(d < 1e-5, "{d}");
        }
    }

    /// `sum(y * r)` for a fixed random `r`: a loss with a non-uniform upstream gradient.
    fn weighted_loss(y: &Tensor, seed: u64) -> Tensor {
        let mut rng = crate::init::named_rng(seed, "block-loss");
        let r = crate::init::normal_tensor(&mut rng, y.dims(), y.device(), DType::F32).unwrap();
        (y * r).unwrap().sum_all().unwrap()
    }

    /// The block's output and the gradients of [`weighted_loss`] to `x` and to every
    /// parameter (in `store` order), through the fused training op or layer by layer.
    fn block_grads(
        blk: &TransformerBlock,
        store: &ParamStore,
        x: &Tensor,
        mask: Option<&Tensor>,
        fused: bool,
    ) -> Vec<Vec<f32>> {
        let xv = Var::from_tensor(x).unwrap();
        let y = if fused {
            blk.forward_fused(xv.as_tensor(), mask)
                .unwrap()
                .expect("fused path")
        } else {
            blk.forward_layers(xv.as_tensor(), mask).unwrap()
        };
        let grads = weighted_loss(&y, 5).backward().unwrap();
        let mut out = vec![y.flatten_all().unwrap().to_vec1::<f32>().unwrap()];
        let mut tensors = vec![xv.as_tensor().clone()];
        tensors.extend(store.all_vars().iter().map(|v| v.as_tensor().clone()));
        for t in &tensors {
            let g = grads.get(t).expect("every input gets a gradient");
            out.push(g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        }
        out
    }

    #[test]
    fn fused_training_block_matches_the_layer_path_values_and_gradients() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(7, &dev);
        let blk = TransformerBlock::new(s.pp("b"), 16, 4, 40, Activation::GeluTanh).unwrap();
        let mut rng = crate::init::named_rng(2, "block-train-test");
        // 3 elements: one chunk; 40 of 9 tokens: two chunks; 300: eleven chunks in six
        // groups of the backward pass. Element i keeps its first 1 + i % 9 tokens.
        for (b, masked) in [(3, false), (3, true), (40, true), (300, false), (300, true)] {
            let x = crate::init::normal_tensor(&mut rng, &[b, 9, 16], &dev, DType::F32).unwrap();
            let keep: Vec<f32> = (0..b)
                .flat_map(|i| (0..9).map(move |j| if j <= i % 9 { 1.0 } else { 0.0 }))
                .collect();
            let mask = Tensor::from_vec(keep, (b, 9), &dev).unwrap();
            let m = masked.then_some(&mask);
            let want = block_grads(&blk, &s, &x, m, false);
            let got = block_grads(&blk, &s, &x, m, true);
            // Relative to the largest gradient of all (the key bias's is zero up to
            // rounding: softmax ignores a constant added to every score).
            let top = want[1..].iter().flatten().fold(0f32, |a, v| a.max(v.abs()));
            for (i, (w, g)) in want.iter().zip(&got).enumerate() {
                let scale = w.iter().fold(0f32, |a, v| a.max(v.abs())).max(top);
                let diff = w.iter().zip(g).fold(0f32, |a, (u, v)| a.max((u - v).abs()));
                assert!(
                    diff <= 1e-5 * scale,
                    "b {b}, mask {masked}, output {i}: {diff} of {scale}"
                );
            }
        }
    }

    #[test]
    fn fused_training_block_does_not_depend_on_the_thread_count() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(8, &dev);
        let blk = TransformerBlock::new(s.pp("b"), 16, 4, 40, Activation::GeluTanh).unwrap();
        let mut rng = crate::init::named_rng(3, "block-train-threads");
        let x = crate::init::normal_tensor(&mut rng, &[300, 9, 16], &dev, DType::F32).unwrap();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| block_grads(&blk, &s, &x, None, true))
        };
        let one = run(1);
        assert_eq!(one, run(3));
        assert_eq!(one, run(2));
    }

    #[test]
    fn shapes_and_mask_effect() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(3, &dev);
        let att = MultiHeadAttention::new(s.pp("a"), 8, 2).unwrap();
        let q = Tensor::randn(0f32, 1.0, (2, 3, 8), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (2, 5, 8), &dev).unwrap();
        let y = att.forward(&q, &kv, None).unwrap();
        assert_eq!(y.dims(), &[2, 3, 8]);
        // Masked keys don't influence the output: changing them leaves it unchanged.
        let mask = Tensor::new(&[[1f32, 1., 1., 0., 0.], [1., 1., 1., 1., 1.]], &dev).unwrap();
        let y1 = att.forward(&q, &kv, Some(&mask)).unwrap();
        let kv2 = kv
            .slice_assign(
                &[0..1, 3..5, 0..8],
                &Tensor::ones((1, 2, 8), DType::F32, &dev).unwrap(),
            )
            .unwrap();
        let y2 = att.forward(&q, &kv2, Some(&mask)).unwrap();
        let d = max_abs_diff(&y1.i(0).unwrap(), &y2.i(0).unwrap());
        assert!(d < 1e-5, "{d}");
        assert!(MultiHeadAttention::new(s.pp("bad"), 8, 3).is_err());
        let blk = TransformerBlock::new(s.pp("b"), 8, 2, 16, Activation::GeluTanh).unwrap();
        assert_eq!(blk.forward(&kv, None).unwrap().dims(), &[2, 5, 8]);
        let cb = CrossBlock::new(s.pp("c"), 8, 2, 16, Activation::GeluTanh).unwrap();
        assert_eq!(
            cb.forward(&q, &kv, None, Some(&mask)).unwrap().dims(),
            &[2, 3, 8]
        );
    }
}
