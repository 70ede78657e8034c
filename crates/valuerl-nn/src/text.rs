//! A byte-level text encoder ([`TextEncoder`]) and its tokenizer ([`ByteTokenizer`]).
//!
//! Parameter names: `embeddings.token_embedding.weight`,
//! `embeddings.position_embedding.weight`, `encoder.layers.{i}.*` (as in
//! [`crate::TransformerBlock`]), `final_layer_norm`. Attention is bidirectional, with
//! padding masked out.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::attention::TransformerBlock;
use crate::error::{NnError, Result};
use crate::init::{Init, ParamBuilder};
use crate::layers::{Activation, Embedding, LayerNorm};

/// Byte-level tokenizer: id 0 = padding, 1 = BOS, 2 = EOS, `3 + b` = UTF-8 byte `b`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ByteTokenizer {
    /// Maximum sequence length including BOS and EOS (at least 2).
    pub max_len: usize,
}

impl ByteTokenizer {
    /// Padding id.
    pub const PAD: u32 = 0;
    /// Beginning-of-sequence id.
    pub const BOS: u32 = 1;
    /// End-of-sequence id.
    pub const EOS: u32 = 2;
    /// Vocabulary size (3 specials + 256 bytes).
    pub const VOCAB: usize = 259;

    /// `[BOS, bytes.., EOS]`, bytes truncated so the whole fits `max_len`.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let keep = self.max_len.max(2) - 2;
        let mut ids = Vec::with_capacity(keep.min(text.len()) + 2);
        ids.push(Self::BOS);
        ids.extend(text.bytes().take(keep).map(|b| 3 + u32::from(b)));
        ids.push(Self::EOS);
        ids
    }

    /// Encodes a batch, padded to its longest sequence: `(ids, mask, t)` row-major
    /// `[b, t]`, mask 1.0 for real tokens and 0.0 for padding.
    pub fn encode_batch(&self, texts: &[&str]) -> (Vec<u32>, Vec<f32>, usize) {
        let seqs: Vec<Vec<u32>> = texts.iter().map(|t| self.encode(t)).collect();
        let t = seqs.iter().map(Vec::len).max().unwrap_or(2);
        let mut ids = Vec::with_capacity(seqs.len() * t);
        let mut mask = Vec::with_capacity(seqs.len() * t);
        for s in &seqs {
            ids.extend_from_slice(s);
            mask.extend(std::iter::repeat_n(1.0f32, s.len()));
            ids.extend(std::iter::repeat_n(Self::PAD, t - s.len()));
            mask.extend(std::iter::repeat_n(0.0f32, t - s.len()));
        }
        (ids, mask, t)
    }

    /// Tensors for a batch: `ids [b, t]` u32 and `mask [b, t]` of `dtype`.
    pub fn tokenize(
        &self,
        texts: &[&str],
        device: &Device,
        dtype: DType,
    ) -> Result<(Tensor, Tensor)> {
        let (ids, mask, t) = self.encode_batch(texts);
        let b = texts.len();
        let ids = Tensor::from_vec(ids, (b, t), device)?;
        let mask = Tensor::from_vec(mask, (b, t), device)?.to_dtype(dtype)?;
        Ok((ids, mask))
    }
}

/// Configuration of a [`TextEncoder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TextConfig {
    /// Maximum tokens per text including BOS/EOS; longer texts are truncated.
    pub max_len: usize,
    /// Model width.
    pub dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads; must divide `dim`.
    pub heads: usize,
    /// MLP hidden width as a multiple of `dim`.
    pub mlp_ratio: f64,
    /// MLP non-linearity.
    pub activation: Activation,
}

impl Default for TextConfig {
    fn default() -> Self {
        Self {
            max_len: 64,
            dim: 128,
            depth: 2,
            heads: 4,
            mlp_ratio: 2.0,
            activation: Activation::GeluTanh,
        }
    }
}

/// Token + position embeddings, transformer blocks, final layer norm.
#[derive(Debug, Clone)]
pub struct TextEncoder {
    cfg: TextConfig,
    tokenizer: ByteTokenizer,
    token_embedding: Embedding,
    position_embedding: Tensor,
    layers: Vec<TransformerBlock>,
    final_layer_norm: LayerNorm,
    device: Device,
    dtype: DType,
}

impl TextEncoder {
    /// Creates the encoder's parameters under `pb`.
    pub fn new(mut pb: ParamBuilder<'_>, cfg: &TextConfig) -> Result<Self> {
        if cfg.max_len < 2 {
            return Err(NnError::Config("text max_len must be at least 2".into()));
        }
        let device = pb.device().clone();
        let dtype = pb.dtype();
        let mut emb = pb.pp("embeddings");
        let token_embedding =
            Embedding::new(emb.pp("token_embedding"), ByteTokenizer::VOCAB, cfg.dim)?;
        let position_embedding = emb.pp("position_embedding").var(
            "weight",
            &[cfg.max_len, cfg.dim],
            Init::Normal { std: 0.02 },
        )?;
        let mut enc = pb.pp("encoder");
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            layers.push(TransformerBlock::new(
                enc.pp(&format!("layers.{i}")),
                cfg.dim,
                cfg.heads,
                ((cfg.dim as f64) * cfg.mlp_ratio).round() as usize,
                cfg.activation,
            )?);
        }
        let final_layer_norm = LayerNorm::new(pb.pp("final_layer_norm"), cfg.dim)?;
        Ok(Self {
            cfg: cfg.clone(),
            tokenizer: ByteTokenizer {
                max_len: cfg.max_len,
            },
            token_embedding,
            position_embedding,
            layers,
            final_layer_norm,
            device,
            dtype,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> ByteTokenizer {
        self.tokenizer
    }

    /// Tokenizes on the encoder's device: `(ids [b, t] u32, mask [b, t])`, mask in the
    /// parameter dtype, `t <= max_len` (padded to the longest text of the batch).
    pub fn tokenize(&self, texts: &[&str]) -> Result<(Tensor, Tensor)> {
        self.tokenizer.tokenize(texts, &self.device, self.dtype)
    }

    /// Shapes: `ids: [b, t]` u32 (`t <= max_len`), `mask: [b, t]` (1 = token, 0 = pad)
    /// -> `[b, t, dim]`.
    pub fn forward(&self, ids: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (_, t) = ids.dims2()?;
        if t > self.cfg.max_len {
            return Err(NnError::Config(format!(
                "text length {t} exceeds max_len {}",
                self.cfg.max_len
            )));
        }
        let pos = self.position_embedding.narrow(0, 0, t)?;
        let mut x = self.token_embedding.forward(ids)?.broadcast_add(&pos)?;
        for layer in &self.layers {
            x = layer.forward(&x, mask)?;
        }
        self.final_layer_norm.forward(&x)
    }

    /// [`TextEncoder::forward`] computed once per distinct row of `ids` and gathered back,
    /// for batches that repeat a text (annotation and value training ask the same
    /// instruction for every frame of an episode). Rows are encoded independently, so the
    /// result equals `forward` on the whole batch (up to the matmul's rounding for a
    /// different row count); gradients reach the shared rows through the gather.
    ///
    /// Shapes: `ids: [b, t]` u32, `mask: [b, t]` -> `[b, t, dim]`.
    pub fn forward_unique(&self, ids: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        // A row is its ids and its mask (as bits), so rows differing only in padding differ.
        let mut rows = ids.to_vec2::<u32>()?;
        if let Some(m) = mask {
            let m = m.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            for (r, mr) in rows.iter_mut().zip(m) {
                r.extend(mr.into_iter().map(f32::to_bits));
            }
        }
        let mut first: Vec<u32> = Vec::new();
        let mut index: Vec<u32> = Vec::with_capacity(rows.len());
        for (i, r) in rows.iter().enumerate() {
            match first.iter().position(|&j| rows[j as usize] == *r) {
                Some(u) => index.push(u as u32),
                None => {
                    index.push(first.len() as u32);
                    first.push(i as u32);
                }
            }
        }
        if first.len() == rows.len() {
            return self.forward(ids, mask);
        }
        let u = first.len();
        let pick = Tensor::from_vec(first, u, ids.device())?;
        let gather = Tensor::from_vec(index, rows.len(), ids.device())?;
        let m = match mask {
            Some(m) => Some(m.index_select(&pick, 0)?),
            None => None,
        };
        let h = self.forward(&ids.index_select(&pick, 0)?, m.as_ref())?;
        Ok(h.index_select(&gather, 0)?)
    }

    /// Tokenizes and encodes: `[b, t, dim]` plus the mask `[b, t]`.
    pub fn encode(&self, texts: &[&str]) -> Result<(Tensor, Tensor)> {
        let (ids, mask) = self.tokenize(texts)?;
        let h = self.forward(&ids, Some(&mask))?;
        Ok((h, mask))
    }
}

/// Mean over the unmasked positions.
///
/// Shapes: `hidden: [b, t, d]`, `mask: [b, t]` (1 = keep) -> `[b, d]`. A row with no
/// kept position gives zeros.
pub fn masked_mean_pool(hidden: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let m = mask.to_dtype(hidden.dtype())?.unsqueeze(2)?; // [b, t, 1]
    let sum = hidden.broadcast_mul(&m)?.sum(1)?; // [b, d]
    let count = m.sum(1)?.clamp(1.0, f64::INFINITY)?; // [b, 1]
    Ok(sum.broadcast_div(&count)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use candle_core::IndexOp;

    #[test]
    fn tokenizer() {
        let tok = ByteTokenizer { max_len: 5 };
        assert_eq!(tok.encode("ab"), vec![1, 3 + 97, 3 + 98, 2]);
        assert_eq!(tok.encode("abcdef").len(), 5);
        let (ids, mask, t) = tok.encode_batch(&["a", "é"]);
        assert_eq!(t, 4);
        assert_eq!(ids, vec![1, 100, 2, 0, 1, 3 + 0xc3, 3 + 0xa9, 2]);
        assert_eq!(mask, vec![1., 1., 1., 0., 1., 1., 1., 1.]);
    }

    #[test]
    fn shapes_pool_and_padding_invariance() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(5, &dev);
        let cfg = TextConfig {
            dim: 16,
            heads: 2,
            depth: 1,
            max_len: 16,
            ..TextConfig::default()
        };
        let enc = TextEncoder::new(s.pp("text"), &cfg).unwrap();
        let (h, mask) = enc.encode(&["pick", "place the block"]).unwrap();
        assert_eq!(h.dims(), &[2, 16, 16]);
        let pooled = masked_mean_pool(&h, &mask).unwrap();
        assert_eq!(pooled.dims(), &[2, 16]);
        // "pick" alone gives the same features as "pick" padded in a batch.
        let (h1, _) = enc.encode(&["pick"]).unwrap();
        let a: Vec<Vec<f32>> = h1.i(0).unwrap().to_vec2().unwrap();
        let b: Vec<Vec<f32>> = h.i(0).unwrap().narrow(0, 0, 6).unwrap().to_vec2().unwrap();
        for (ra, rb) in a.iter().zip(&b) {
            for (x, y) in ra.iter().zip(rb) {
                assert!((x - y).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn forward_unique_equals_forward_and_passes_gradients() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(6, &dev);
        let cfg = TextConfig {
            dim: 16,
            heads: 2,
            depth: 1,
            max_len: 16,
            ..TextConfig::default()
        };
        let enc = TextEncoder::new(s.pp("text"), &cfg).unwrap();
        let texts = ["pick", "place it", "pick", "pick", "place it"];
        let (ids, mask) = enc.tokenize(&texts).unwrap();
        let full = enc.forward(&ids, Some(&mask)).unwrap();
        let uniq = enc.forward_unique(&ids, Some(&mask)).unwrap();
        assert_eq!(full.dims(), uniq.dims());
        let d = crate::test_util::max_abs_diff(&full, &uniq);
        assert!(d < 1e-5, "max |forward - forward_unique| = {d}");
        // Every parameter still gets a gradient through the gather.
        let g = uniq.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        for (name, var) in s.named_trainable() {
            let gv = g.get(var.as_tensor()).expect(&name);
            let n = gv
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "{name} got no gradient");
        }
        // All rows distinct: the plain path.
        let (ids2, mask2) = enc.tokenize(&["a", "b"]).unwrap();
        let d2 = crate::test_util::max_abs_diff(
            &enc.forward(&ids2, Some(&mask2)).unwrap(),
            &enc.forward_unique(&ids2, Some(&mask2)).unwrap(),
        );
        assert_eq!(d2, 0.0);
    }
}
