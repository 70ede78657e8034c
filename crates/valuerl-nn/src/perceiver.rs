//! A Perceiver resampler: a fixed number of learned queries cross-attend to a variable
//! number of input tokens.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::attention::MultiHeadAttention;
use crate::error::{NnError, Result};
use crate::init::{Init, ParamBuilder};
use crate::layers::{Activation, LayerNorm, Mlp};

/// Which resampler to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum PerceiverVariant {
    /// `depth` pre-norm layers `q = q + cross_attn(ln_q(q), ln_kv(x)); q = q + mlp(ln_mlp(q))`
    /// and a final layer norm.
    #[default]
    Full,
    /// The released reference code's history encoder: one single-head cross-attention
    /// from the queries to the inputs, with no residual and no normalisation (`heads`,
    /// `depth` and `mlp_ratio` are ignored).
    Bare,
}

/// Configuration of a [`PerceiverResampler`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceiverConfig {
    /// Number of learned queries (output tokens).
    pub num_queries: usize,
    /// Width of inputs, queries and outputs.
    pub dim: usize,
    /// Attention heads (Full only); must divide `dim`.
    pub heads: usize,
    /// Number of layers (Full only).
    pub depth: usize,
    /// MLP hidden width as a multiple of `dim` (Full only).
    pub mlp_ratio: f64,
    /// MLP non-linearity (Full only).
    pub activation: Activation,
    /// Full (paper-style) or Bare (reference-code) resampler.
    pub variant: PerceiverVariant,
}

impl Default for PerceiverConfig {
    fn default() -> Self {
        Self {
            num_queries: 8,
            dim: 128,
            heads: 4,
            depth: 1,
            mlp_ratio: 2.0,
            activation: Activation::GeluTanh,
            variant: PerceiverVariant::Full,
        }
    }
}

#[derive(Debug, Clone)]
struct PerceiverLayer {
    ln_q: LayerNorm,
    ln_kv: LayerNorm,
    cross_attn: MultiHeadAttention,
    ln_mlp: LayerNorm,
    mlp: Mlp,
}

/// Learned queries `queries [num_queries, dim]` resampling `[b, t, dim]` to
/// `[b, num_queries, dim]`.
///
/// Parameter names: `queries`; Full: `layers.{i}.{ln_q,ln_kv,cross_attn,ln_mlp,mlp}`,
/// `final_layer_norm`; Bare: `cross_attn`.
#[derive(Debug, Clone)]
pub struct PerceiverResampler {
    cfg: PerceiverConfig,
    queries: Tensor,
    layers: Vec<PerceiverLayer>,
    final_layer_norm: Option<LayerNorm>,
    bare_attn: Option<MultiHeadAttention>,
}

impl PerceiverResampler {
    /// Creates the resampler's parameters under `pb`.
    pub fn new(mut pb: ParamBuilder<'_>, cfg: &PerceiverConfig) -> Result<Self> {
        if cfg.num_queries == 0 || cfg.dim == 0 {
            return Err(NnError::Config(
                "perceiver needs num_queries, dim > 0".into(),
            ));
        }
        let queries = pb.var(
            "queries",
            &[cfg.num_queries, cfg.dim],
            Init::Normal { std: 0.02 },
        )?;
        let mut layers = Vec::new();
        let mut final_layer_norm = None;
        let mut bare_attn = None;
        match cfg.variant {
            PerceiverVariant::Full => {
                let hidden = ((cfg.dim as f64) * cfg.mlp_ratio).round() as usize;
                for i in 0..cfg.depth {
                    let mut l = pb.pp(&format!("layers.{i}"));
                    layers.push(PerceiverLayer {
                        ln_q: LayerNorm::new(l.pp("ln_q"), cfg.dim)?,
                        ln_kv: LayerNorm::new(l.pp("ln_kv"), cfg.dim)?,
                        cross_attn: MultiHeadAttention::new(
                            l.pp("cross_attn"),
                            cfg.dim,
                            cfg.heads,
                        )?,
                        ln_mlp: LayerNorm::new(l.pp("ln_mlp"), cfg.dim)?,
                        mlp: Mlp::new(l.pp("mlp"), cfg.dim, hidden, cfg.activation)?,
                    });
                }
                final_layer_norm = Some(LayerNorm::new(pb.pp("final_layer_norm"), cfg.dim)?);
            }
            PerceiverVariant::Bare => {
                bare_attn = Some(MultiHeadAttention::new(pb.pp("cross_attn"), cfg.dim, 1)?);
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            queries,
            layers,
            final_layer_norm,
            bare_attn,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PerceiverConfig {
        &self.cfg
    }

    /// Shapes: `x: [b, t, dim]`, `mask: [b, t]` (1 = keep) -> `[b, num_queries, dim]`.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, _, _) = x.dims3()?;
        let mut q = self
            .queries
            .unsqueeze(0)?
            .broadcast_as((b, self.cfg.num_queries, self.cfg.dim))?
            .contiguous()?;
        if let Some(att) = &self.bare_attn {
            return att.forward(&q, x, mask);
        }
        for l in &self.layers {
            let kv = l.ln_kv.forward(x)?;
            q = (&q + l.cross_attn.forward(&l.ln_q.forward(&q)?, &kv, mask)?)?;
            q = (&q + l.mlp.forward(&l.ln_mlp.forward(&q)?)?)?;
        }
        match &self.final_layer_norm {
            Some(ln) => ln.forward(&q),
            None => Ok(q),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use candle_core::{DType, Device};

    #[test]
    fn shapes_both_variants() {
        let dev = Device::Cpu;
        for variant in [PerceiverVariant::Full, PerceiverVariant::Bare] {
            let mut s = ParamStore::new(0, &dev);
            let cfg = PerceiverConfig {
                dim: 16,
                heads: 2,
                depth: 2,
                variant,
                ..PerceiverConfig::default()
            };
            let p = PerceiverResampler::new(s.pp("p"), &cfg).unwrap();
            let x = Tensor::ones((3, 5, 16), DType::F32, &dev).unwrap();
            let mask = Tensor::ones((3, 5), DType::F32, &dev).unwrap();
            assert_eq!(p.forward(&x, Some(&mask)).unwrap().dims(), &[3, 8, 16]);
            let n = s.len();
            match variant {
                PerceiverVariant::Full => assert_eq!(n, 1 + 2 * (3 * 2 + 8 + 4) + 2),
                PerceiverVariant::Bare => assert_eq!(n, 1 + 8),
            }
        }
    }
}
