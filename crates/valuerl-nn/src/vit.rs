//! A SigLIP-style vision transformer ([`VisionEncoder`]).
//!
//! Parameter names mirror the HF SigLIP vision tower (`vision_model.` prefix stripped):
//! `embeddings.patch_embedding.{weight,bias}`, `embeddings.position_embedding.weight`,
//! `encoder.layers.{i}.{layer_norm1,self_attn.{q,k,v,out}_proj,layer_norm2,mlp.fc1,mlp.fc2}`,
//! `post_layernorm`.
//!
//! Patch embedding: SigLIP's is a `Conv2d(channels, dim, kernel = stride = patch)` with
//! weight `[dim, channels, patch, patch]`. Here it is a [`Linear`] on flattened patches
//! with weight `[dim, channels * patch * patch]`, each patch flattened in `(c, ky, kx)`
//! order (channel slowest, column fastest). A conv weight therefore maps to it by a plain
//! row-major reshape `[dim, c, p, p] -> [dim, c * p * p]`, and the conv bias is the
//! linear bias unchanged. Patches are ordered row-major over the grid (`gy * gw + gx`),
//! as the conv output flattened by SigLIP.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::attention::TransformerBlock;
use crate::error::{NnError, Result};
use crate::init::{Init, ParamBuilder};
use crate::layers::{Activation, LayerNorm, Linear};

/// Configuration of a [`VisionEncoder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VitConfig {
    /// Input images are `image_size x image_size` pixels.
    pub image_size: usize,
    /// Side of a square patch, in pixels; must divide `image_size`.
    pub patch: usize,
    /// Input channels.
    pub channels: usize,
    /// Model width.
    pub dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads; must divide `dim`.
    pub heads: usize,
    /// MLP hidden width as a multiple of `dim`.
    pub mlp_ratio: f64,
    /// MLP non-linearity (SigLIP uses tanh-GELU).
    pub activation: Activation,
}

impl Default for VitConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            patch: 8,
            channels: 3,
            dim: 128,
            depth: 2,
            heads: 4,
            mlp_ratio: 2.0,
            activation: Activation::GeluTanh,
        }
    }
}

impl VitConfig {
    /// Number of patches per image.
    pub fn num_patches(&self) -> usize {
        let g = self.image_size / self.patch.max(1);
        g * g
    }

    /// MLP hidden width.
    pub fn mlp_hidden(&self) -> usize {
        ((self.dim as f64) * self.mlp_ratio).round() as usize
    }

    /// Checks the configuration.
    pub fn validate(&self) -> Result<()> {
        if self.patch == 0 || self.image_size % self.patch != 0 || self.image_size == 0 {
            return Err(NnError::Config(format!(
                "patch {} must divide image_size {}",
                self.patch, self.image_size
            )));
        }
        if self.heads == 0 || self.dim % self.heads != 0 || self.channels == 0 {
            return Err(NnError::Config(format!(
                "heads {} must divide dim {}",
                self.heads, self.dim
            )));
        }
        Ok(())
    }
}

/// Splits images into flattened patches.
///
/// Shape: `images: [b, c, h, w]` -> `[b, (h/p) * (w/p), c * p * p]`, patches row-major
/// over the grid, each flattened in `(c, ky, kx)` order.
pub fn patchify(images: &Tensor, patch: usize) -> Result<Tensor> {
    let (b, c, h, w) = images.dims4()?;
    if patch == 0 || h % patch != 0 || w % patch != 0 {
        return Err(NnError::Config(format!(
            "patch {patch} must divide image {h}x{w}"
        )));
    }
    let (gh, gw) = (h / patch, w / patch);
    let x = images
        .reshape(vec![b, c, gh, patch, gw, patch])?
        .permute([0usize, 2, 4, 1, 3, 5])?
        .contiguous()?;
    Ok(x.reshape((b, gh * gw, c * patch * patch))?)
}

/// Maps `[0, 1]` pixels to SigLIP's input range `[-1, 1]` (`(x - 0.5) / 0.5`).
///
/// Shape: `[..]` -> `[..]`.
pub fn siglip_normalize(images: &Tensor) -> Result<Tensor> {
    Ok(images.affine(2.0, -1.0)?)
}

/// SigLIP-style ViT: patch embedding + learned position embedding, pre-norm transformer
/// blocks, final layer norm; no class token and no pooling head.
#[derive(Debug, Clone)]
pub struct VisionEncoder {
    cfg: VitConfig,
    patch_embedding: Linear,
    position_embedding: Tensor,
    layers: Vec<TransformerBlock>,
    post_layernorm: LayerNorm,
}

impl VisionEncoder {
    /// Creates the encoder's parameters under `pb`.
    pub fn new(mut pb: ParamBuilder<'_>, cfg: &VitConfig) -> Result<Self> {
        cfg.validate()?;
        let pdim = cfg.channels * cfg.patch * cfg.patch;
        let mut emb = pb.pp("embeddings");
        let patch_embedding = Linear::new(emb.pp("patch_embedding"), pdim, cfg.dim)?;
        let position_embedding = emb.pp("position_embedding").var(
            "weight",
            &[cfg.num_patches(), cfg.dim],
            Init::Normal { std: 0.02 },
        )?;
        let mut enc = pb.pp("encoder");
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            layers.push(TransformerBlock::new(
                enc.pp(&format!("layers.{i}")),
                cfg.dim,
                cfg.heads,
                cfg.mlp_hidden(),
                cfg.activation,
            )?);
        }
        let post_layernorm = LayerNorm::new(pb.pp("post_layernorm"), cfg.dim)?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_embedding,
            position_embedding,
            layers,
            post_layernorm,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// Shape: `images: [b, channels, image_size, image_size]` (values as the caller
    /// prepared them: `[0, 1]`, or [`siglip_normalize`]d) -> `[b, num_patches, dim]`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = images.dims4()?;
        if c != self.cfg.channels || h != self.cfg.image_size || w != self.cfg.image_size {
            return Err(NnError::Config(format!(
                "VisionEncoder expects [b, {}, {}, {}], got {:?}",
                self.cfg.channels,
                self.cfg.image_size,
                self.cfg.image_size,
                images.dims()
            )));
        }
        let patches = patchify(images, self.cfg.patch)?;
        let mut x = self
            .patch_embedding
            .forward(&patches)?
            .broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x, None)?;
        }
        self.post_layernorm.forward(&x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use candle_core::{Device, IndexOp};

    #[test]
    fn patchify_order_matches_conv_flatten() {
        let dev = Device::Cpu;
        // b=1, c=2, 4x4 image, patch 2: entry value encodes (c, y, x).
        let v: Vec<f32> = (0..2 * 4 * 4).map(|i| i as f32).collect();
        let img = Tensor::from_vec(v, (1, 2, 4, 4), &dev).unwrap();
        let p = patchify(&img, 2).unwrap();
        assert_eq!(p.dims(), &[1, 4, 8]);
        // Patch 1 = grid (gy 0, gx 1): pixels x in 2..4, y in 0..2.
        let p1: Vec<f32> = p.i((0, 1)).unwrap().to_vec1().unwrap();
        let want: Vec<f32> = [0usize, 1]
            .iter()
            .flat_map(|&c| {
                [0usize, 1].into_iter().flat_map(move |ky| {
                    [0usize, 1]
                        .into_iter()
                        .map(move |kx| (c * 16 + ky * 4 + 2 + kx) as f32)
                })
            })
            .collect();
        assert_eq!(p1, want);
    }

    #[test]
    fn shape_and_names() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(0, &dev);
        let cfg = VitConfig {
            image_size: 16,
            patch: 4,
            dim: 16,
            depth: 2,
            heads: 2,
            ..VitConfig::default()
        };
        let vit = VisionEncoder::new(s.pp("vision"), &cfg).unwrap();
        let x = Tensor::zeros((2, 3, 16, 16), candle_core::DType::F32, &dev).unwrap();
        assert_eq!(vit.forward(&x).unwrap().dims(), &[2, 16, 16]);
        for n in [
            "vision.embeddings.patch_embedding.weight",
            "vision.embeddings.position_embedding.weight",
            "vision.encoder.layers.1.self_attn.out_proj.bias",
            "vision.encoder.layers.0.mlp.fc2.weight",
            "vision.encoder.layers.0.layer_norm2.weight",
            "vision.post_layernorm.bias",
        ] {
            assert!(s.contains(n), "{n}");
        }
        let bad = Tensor::zeros((2, 3, 8, 8), candle_core::DType::F32, &dev).unwrap();
        assert!(vit.forward(&bad).is_err());
        let cfg: VitConfig = serde_json::from_str(r#"{"dim": 32}"#).unwrap();
        assert_eq!(cfg.image_size, 64);
        assert!(serde_json::from_str::<VitConfig>(r#"{"dmi": 32}"#).is_err());
    }
}
