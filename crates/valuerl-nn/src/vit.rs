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
//!
//! Upstream checkpoints: [`siglip_vision_config`] reads a tower's shape from the tensor
//! shapes of a HF SigLIP / PaliGemma safetensors file, [`load_siglip_vision`] loads it
//! (frozen) into an encoder's parameters, mapping the conv patch embedding.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use std::path::Path;

use crate::attention::TransformerBlock;
use crate::checkpoint::{load_frozen_mapped, tensor_shapes, LoadReport, UpstreamKey};
use crate::error::{NnError, Result};
use crate::init::{Init, ParamBuilder, ParamStore};
use crate::kernels;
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
        if self.patch == 0 || !self.image_size.is_multiple_of(self.patch) || self.image_size == 0 {
            return Err(NnError::Config(format!(
                "patch {} must divide image_size {}",
                self.patch, self.image_size
            )));
        }
        if self.heads == 0 || !self.dim.is_multiple_of(self.heads) || self.channels == 0 {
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
        if crate::mode::in_inference() {
            if let Some(y) = self.forward_fused_inference(&patches)? {
                return Ok(y);
            }
        }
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

impl VisionEncoder {
    /// The whole encoder as one [`kernels::EncoderInference`] call (inference mode, f32 CPU,
    /// every block on its fused path); `None` when that path does not apply.
    ///
    /// Shape: `patches [n, P, c * p * p]` -> `[n, P, dim]`.
    fn forward_fused_inference(&self, patches: &Tensor) -> Result<Option<Tensor>> {
        let Some(bias) = self.patch_embedding.bias() else {
            return Ok(None);
        };
        let mut qkv = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            match layer.stacked_qkv()? {
                Some(w) => qkv.push(w),
                None => return Ok(None),
            }
        }
        let mut blocks = Vec::with_capacity(self.layers.len());
        for (layer, w) in self.layers.iter().zip(&qkv) {
            match layer.fused_parts(w) {
                Some(blk) => blocks.push(blk),
                None => return Ok(None),
            }
        }
        let enc = kernels::EncoderInference {
            patch: (self.patch_embedding.weight(), bias),
            position: &self.position_embedding,
            blocks,
            post_ln: self.post_layernorm.parts(),
        };
        if !enc.applies(patches) {
            return Ok(None);
        }
        enc.forward(patches).map(Some)
    }
}

/// The [`VitConfig`] of the vision tower stored under `prefix` (e.g. `vision_model.` for HF
/// SigLIP, `vision_tower.vision_model.` for PaliGemma) in a safetensors file, read from the
/// tensor shapes in its header:
///
/// - `{prefix}embeddings.patch_embedding.weight` `[dim, channels, patch, patch]` gives
///   `dim`, `channels` and `patch`;
/// - `{prefix}embeddings.position_embedding.weight` `[num_positions, dim]` gives the grid
///   side `sqrt(num_positions)` and so `image_size = side * patch`;
/// - the layers `{prefix}encoder.layers.{i}.` present (0, 1, ..) give `depth`;
/// - `{prefix}encoder.layers.0.mlp.fc1.weight` `[mlp, dim]` gives `mlp_ratio = mlp / dim`.
///
/// The number of heads cannot be read from shapes (`q_proj` is `[dim, dim]` for any head
/// count), so it is an argument, as is the activation. A missing key is
/// [`NnError::MissingKey`]; an implausible shape is [`NnError::ShapeMismatch`] or
/// [`NnError::BadCheckpoint`], naming the key and the file.
pub fn siglip_vision_config(
    path: &Path,
    prefix: &str,
    heads: usize,
    activation: Activation,
) -> Result<VitConfig> {
    let shapes = tensor_shapes(path)?;
    let get = |k: &str| -> Result<&Vec<usize>> {
        let key = format!("{prefix}{k}");
        shapes.get(&key).ok_or_else(|| NnError::MissingKey {
            key,
            file: path.to_path_buf(),
        })
    };
    let bad = |k: &str, what: String| NnError::BadCheckpoint {
        file: path.to_path_buf(),
        message: format!("key `{prefix}{k}`: {what}"),
    };
    let pk = "embeddings.patch_embedding.weight";
    let (dim, channels, patch) = match get(pk)?.as_slice() {
        &[d, c, p, q] if p == q && d > 0 && c > 0 && p > 0 => (d, c, p),
        other => {
            return Err(bad(
                pk,
                format!("shape {other:?}, expected a conv weight [dim, channels, patch, patch]"),
            ))
        }
    };
    let qk = "embeddings.position_embedding.weight";
    let n_pos = match get(qk)?.as_slice() {
        &[n, d] if d == dim => n,
        other => {
            return Err(NnError::ShapeMismatch {
                key: format!("{prefix}{qk}"),
                file: path.to_path_buf(),
                expected: vec![0, dim],
                found: other.to_vec(),
            })
        }
    };
    let side = (n_pos as f64).sqrt().round() as usize;
    if side * side != n_pos || side == 0 {
        return Err(bad(
            qk,
            format!("{n_pos} positions is not a square grid (class tokens are not supported)"),
        ));
    }
    let mut depth = 0;
    while shapes.contains_key(&format!(
        "{prefix}encoder.layers.{depth}.self_attn.q_proj.weight"
    )) {
        depth += 1;
    }
    let fk = "encoder.layers.0.mlp.fc1.weight";
    let mlp = match get(fk)?.as_slice() {
        &[m, d] if d == dim && m > 0 => m,
        other => {
            return Err(NnError::ShapeMismatch {
                key: format!("{prefix}{fk}"),
                file: path.to_path_buf(),
                expected: vec![0, dim],
                found: other.to_vec(),
            })
        }
    };
    let cfg = VitConfig {
        image_size: side * patch,
        patch,
        channels,
        dim,
        depth,
        heads,
        mlp_ratio: mlp as f64 / dim as f64,
        activation,
    };
    cfg.validate().map_err(|e| NnError::BadCheckpoint {
        file: path.to_path_buf(),
        message: format!("vision tower under `{prefix}`: {e}"),
    })?;
    if cfg.mlp_hidden() != mlp {
        return Err(bad(
            fk,
            format!("MLP width {mlp} not representable as a ratio of {dim}"),
        ));
    }
    Ok(cfg)
}

/// Loads the [`VisionEncoder`] whose parameters are under `store_prefix` in `store` (built
/// with the config of [`siglip_vision_config`]) from the HF-named tensors under
/// `file_prefix` of a safetensors file, and freezes `store_prefix`.
///
/// Store `{store_prefix}.{name}` is read from `{file_prefix}{name}`; the conv patch
/// embedding `[dim, c, p, p]` fills the linear `[dim, c * p * p]` by a row-major reshape
/// (see the module docs and [`crate::checkpoint::conv_patch_weight_to_linear`]); every
/// other tensor has the same shape in both. Keys the encoder does not use (the SigLIP
/// pooling `head.*`, a text tower, a language model, `position_ids`) are listed in the
/// report's `unused_keys`. A missing key or wrong shape is an error naming the key, the file
/// and (for a shape) both shapes, before any parameter changes.
pub fn load_siglip_vision(
    store: &mut ParamStore,
    path: &Path,
    cfg: &VitConfig,
    store_prefix: &str,
    file_prefix: &str,
) -> Result<LoadReport> {
    let sp = format!("{}.", store_prefix.trim_end_matches('.'));
    let conv = vec![cfg.dim, cfg.channels, cfg.patch, cfg.patch];
    load_frozen_mapped(store, path, store_prefix, |name, shape| {
        let rest = name.strip_prefix(&sp).unwrap_or(name);
        let key = format!("{file_prefix}{rest}");
        let shape = if rest == "embeddings.patch_embedding.weight" {
            conv.clone()
        } else {
            shape.to_vec()
        };
        UpstreamKey { key, shape }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::ParamStore;
    use crate::test_util::max_abs_diff;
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
    fn fused_inference_matches_the_layer_path() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(5, &dev);
        let cfg = VitConfig {
            image_size: 16,
            patch: 4,
            dim: 16,
            depth: 2,
            heads: 4,
            ..VitConfig::default()
        };
        let vit = VisionEncoder::new(s.pp("vision"), &cfg).unwrap();
        let mut rng = crate::init::named_rng(3, "vit-fused-test");
        let img = |n: usize, rng: &mut _| {
            crate::init::normal_tensor(rng, &[n, 3, 16, 16], &dev, candle_core::DType::F32).unwrap()
        };
        // 21 images of 16 patches span two chunks of `kernels::CHUNK_ROWS` rows.
        let (a, b) = (img(3, &mut rng), img(21, &mut rng));
        let patches = patchify(&a, 4).unwrap();
        assert!(vit.forward_fused_inference(&patches).unwrap().is_none());
        let want_a = vit.forward(&a).unwrap();
        let want_b = vit.forward(&b).unwrap();
        // Twice each, batches of two sizes interleaved, so pooled work buffers left by one
        // call (other contents, other lengths) are reused by the next.
        for _ in 0..2 {
            for (x, want) in [(&a, &want_a), (&b, &want_b)] {
                let p = patchify(x, 4).unwrap();
                let got = crate::mode::inference(|| vit.forward_fused_inference(&p))
                    .unwrap()
                    .expect("the fused path applies");
                assert_eq!(got.dims(), want.dims());
                let d = crate::test_util::max_abs_diff(want, &got);
                assert!(d < 1e-5, "{d}");
                // `forward` in inference mode takes that path.
                let via = crate::mode::inference(|| vit.forward(x)).unwrap();
                assert_eq!(crate::test_util::max_abs_diff(&via, &got), 0.0);
            }
        }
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

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = crate::init::named_rng(seed, "vit-test");
        crate::init::uniform_tensor(&mut rng, shape, -1.0, 1.0, &Device::Cpu, DType::F32).unwrap()
    }

    use candle_core::DType;

    #[test]
    fn conv_patch_embedding_equals_linear_form() {
        // SigLIP: conv2d(kernel = stride = p) + bias, flatten(2).transpose(1, 2).
        let (b, c, p, d, side) = (2, 3, 4, 5, 8);
        let img = rand(&[b, c, side, side], 1);
        let w = rand(&[d, c, p, p], 2);
        let bias = rand(&[d], 3);
        let conv = img
            .conv2d(&w, 0, p, 1, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, d, 1, 1)).unwrap())
            .unwrap()
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        let lin_w = crate::checkpoint::conv_patch_weight_to_linear(&w).unwrap();
        let lin = patchify(&img, p)
            .unwrap()
            .broadcast_matmul(&lin_w.t().unwrap())
            .unwrap()
            .broadcast_add(&bias)
            .unwrap();
        assert_eq!(conv.dims(), lin.dims());
        assert!(max_abs_diff(&conv, &lin) < 1e-5);
    }

    fn tower_cfg() -> VitConfig {
        VitConfig {
            image_size: 16,
            patch: 4,
            dim: 12,
            depth: 2,
            heads: 3,
            mlp_ratio: 25.0 / 12.0,
            ..VitConfig::default()
        }
    }

    /// A HF-named file of the encoder under `vision` in `s` (conv patch weight, the
    /// `head.*` and `position_ids` SigLIP also ships), with `edit` applied to the list.
    fn write_hf(
        s: &ParamStore,
        cfg: &VitConfig,
        path: &Path,
        edit: impl Fn(&mut Vec<(String, Tensor)>),
    ) {
        let mut t: Vec<(String, Tensor)> = Vec::new();
        for (name, var) in s.named() {
            let rest = name.strip_prefix("vision.").unwrap();
            let mut x = var.as_tensor().clone();
            if rest == "embeddings.patch_embedding.weight" {
                x = x.reshape((cfg.dim, 3, cfg.patch, cfg.patch)).unwrap();
            }
            t.push((format!("vision_model.{rest}"), x));
        }
        t.push(("vision_model.head.probe".into(), rand(&[1, 1, cfg.dim], 9)));
        edit(&mut t);
        crate::checkpoint::write_tensors(path, &t, Default::default()).unwrap();
    }

    #[test]
    fn siglip_checkpoint_config_and_frozen_load() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let cfg = tower_cfg();
        assert_eq!(cfg.mlp_hidden(), 25);
        let mut src = ParamStore::new(1, &Device::Cpu);
        let a = VisionEncoder::new(src.pp("vision"), &cfg).unwrap();
        write_hf(&src, &cfg, &path, |_| {});
        let got = siglip_vision_config(&path, "vision_model.", 3, Activation::GeluTanh).unwrap();
        assert_eq!(got, cfg);
        let mut dst = ParamStore::new(2, &Device::Cpu);
        let b = VisionEncoder::new(dst.pp("vision"), &got).unwrap();
        dst.var("head.w", &[2], Init::Ones).unwrap();
        let img = rand(&[2, 3, 16, 16], 4);
        assert!(max_abs_diff(&a.forward(&img).unwrap(), &b.forward(&img).unwrap()) > 1e-3);
        let rep = load_siglip_vision(&mut dst, &path, &got, "vision", "vision_model.").unwrap();
        assert_eq!(rep.unused_keys, vec!["vision_model.head.probe".to_string()]);
        assert!(max_abs_diff(&a.forward(&img).unwrap(), &b.forward(&img).unwrap()) < 1e-6);
        assert!(dst.is_frozen("vision.encoder.layers.1.mlp.fc2.weight"));
        assert!(!dst.is_frozen("head.w"));
        assert_eq!(dst.named_trainable().len(), 1);
    }

    #[test]
    fn siglip_checkpoint_errors_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = tower_cfg();
        let mut src = ParamStore::new(1, &Device::Cpu);
        let _ = VisionEncoder::new(src.pp("vision"), &cfg).unwrap();
        let fresh = || {
            let mut s = ParamStore::new(2, &Device::Cpu);
            let _ = VisionEncoder::new(s.pp("vision"), &cfg).unwrap();
            s
        };
        // Missing key.
        let missing = dir.path().join("missing.safetensors");
        let gone = "vision_model.encoder.layers.1.self_attn.v_proj.bias";
        write_hf(&src, &cfg, &missing, |t| t.retain(|(n, _)| n != gone));
        let msg = load_siglip_vision(&mut fresh(), &missing, &cfg, "vision", "vision_model.")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains(gone) && msg.contains("missing.safetensors"),
            "{msg}"
        );
        // A linear-form patch embedding where the conv form is expected.
        let wrong = dir.path().join("wrong.safetensors");
        let pk = "vision_model.embeddings.patch_embedding.weight";
        write_hf(&src, &cfg, &wrong, |t| {
            for (n, x) in t.iter_mut() {
                if n == pk {
                    *x = x.reshape((12, 48)).unwrap();
                }
            }
        });
        let mut s = fresh();
        let before: Vec<f32> = s
            .get("vision.post_layernorm.bias")
            .unwrap()
            .as_tensor()
            .to_vec1()
            .unwrap();
        let err = load_siglip_vision(&mut s, &wrong, &cfg, "vision", "vision_model.").unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains(pk) && msg.contains("[12, 3, 4, 4]") && msg.contains("[12, 48]"),
            "{msg}"
        );
        // Nothing changed, nothing frozen.
        let after: Vec<f32> = s
            .get("vision.post_layernorm.bias")
            .unwrap()
            .as_tensor()
            .to_vec1()
            .unwrap();
        assert_eq!(before, after);
        assert!(!s.is_frozen("vision.post_layernorm.bias"));
        // The config reader names the key it needs.
        let msg = siglip_vision_config(
            &missing,
            "vision_tower.vision_model.",
            3,
            Activation::GeluTanh,
        )
        .unwrap_err()
        .to_string();
        assert!(
            msg.contains("vision_tower.vision_model.embeddings.patch_embedding.weight"),
            "{msg}"
        );
        let msg = siglip_vision_config(&wrong, "vision_model.", 3, Activation::GeluTanh)
            .unwrap_err()
            .to_string();
        assert!(msg.contains(pk) && msg.contains("[12, 48]"), "{msg}");
    }
}
