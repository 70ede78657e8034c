//! Where the estimator's image encoder comes from (issue 3).
//!
//! The paper builds the value estimator on a pretrained vision-language backbone (§3.1,
//! appendix A). By default ([`Backbone::Scratch`]) a small SigLIP-style ViT is trained from
//! scratch on the simulated data together with everything else. With [`Backbone::Siglip`] or
//! [`Backbone::Paligemma`] the vision tower is the real one, loaded from a local HF
//! safetensors checkpoint under its upstream key names and **frozen**: it is not in the
//! optimiser, its per-frame features are computed once and cached on disk
//! ([`crate::features`]), and training touches only the head (a trainable projection
//! `vision_proj` from the tower's width to the model width, the text encoder, the view and
//! history embeddings, the Perceiver and the value head).
//!
//! # Reading the tower
//!
//! Keys: `{prefix}embeddings.patch_embedding.{weight,bias}` (a conv weight
//! `[dim, 3, patch, patch]`), `{prefix}embeddings.position_embedding.weight`,
//! `{prefix}encoder.layers.{i}.{layer_norm1,self_attn.{q,k,v,out}_proj,layer_norm2,mlp.fc1,
//! mlp.fc2}.{weight,bias}`, `{prefix}post_layernorm.{weight,bias}`, with `prefix`
//! `vision_model.` for a SigLIP checkpoint (`SiglipModel` / `SiglipVisionModel`) and
//! `vision_tower.vision_model.` for PaliGemma (`PaliGemmaForConditionalGeneration` as
//! shipped on the hub). SigLIP's attention-pooling `head.*` is not used: the estimator
//! attends to the patch tokens (`last_hidden_state`, after `post_layernorm`), as PaliGemma
//! does.
//!
//! The tower's shape (width, depth, patch, image size, MLP width, channels) is read from the
//! tensor shapes in the checkpoint's header ([`valuerl_nn::siglip_vision_config`]); the head
//! count, activation and layer-norm eps cannot be, and come from the `config.json` HF ships
//! next to the safetensors (`vision_config.num_attention_heads`, `hidden_act`,
//! `layer_norm_eps`, with HF's `SiglipVisionConfig` defaults 12 / `gelu_pytorch_tanh` /
//! `1e-6` for absent keys). `config.json`'s `hidden_size`, `intermediate_size`,
//! `num_hidden_layers`, `patch_size`, `image_size` and `num_channels`, where present, must
//! agree with the shapes. [`Pretrained::heads`] overrides the head count (and is required
//! when there is no `config.json`).
//!
//! Images: the dataset's frames (`model.vit.image_size` pixels, SigLIP-normalised to
//! `[-1, 1]`) are resized bilinearly (half-pixel centres, edges clamped) to the tower's image
//! size when they differ. HF's `SiglipImageProcessor` resizes with PIL's bicubic filter, so
//! features are close to, not identical with, HF's on resized images.
//!
//! # Text side
//!
//! The instruction keeps the trainable byte-level [`valuerl_nn::TextEncoder`]. SigLIP's text
//! tower (`text_model.*`) has matching layer names but does not map onto it: it reads
//! SentencePiece ids (a 32 000-piece vocabulary from `spiece.model`, which would need a
//! SentencePiece tokenizer this workspace does not have) where ours reads
//! `[BOS, UTF-8 bytes, EOS]` over 259 ids, it is trained on fixed-length `max_length`
//! padding without an attention mask, and its output is a pooled last-token embedding
//! through `text_model.head`. Loading its transformer under our byte ids would give
//! meaningless inputs. PaliGemma's language side is Gemma (a decoder with RMSNorm, rotary
//! positions and multi-query attention, 2B parameters); it is out of scope, so with
//! `paligemma` only the SigLIP vision tower is used. The `text_model.*`, `logit_*`,
//! `multi_modal_projector.*` and `language_model.*` keys are ignored.
//!
//! # Limits
//!
//! One safetensors file holds the whole tower (a sharded checkpoint's
//! `model.safetensors.index.json` is not followed: point `checkpoint` at a file with every
//! `{prefix}` key, e.g. one written by a few lines of Python that copy those tensors out).
//! Cached features are held in memory during training: `frames x cameras x patches x width x
//! 4` bytes (SigLIP base at 224 px: 196 x 768 x 4 = 0.6 MB per frame and camera).

use crate::error::ValueError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use valuerl_nn::{Activation, DType, Device, ParamStore, Tensor, VitConfig};

/// The estimator's image backbone (`model.backbone`). JSON:
/// `{"kind": "scratch"}` (the default; omitted when serialised), or
/// `{"kind": "siglip", "checkpoint": "/models/siglip/model.safetensors"}` /
/// `{"kind": "paligemma", "checkpoint": ...}` with any of [`Pretrained`]'s optional fields.
/// On the command line: `scratch`, `siglip:PATH` or `paligemma:PATH`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Backbone {
    /// A small SigLIP-style ViT (`model.vit`) trained from scratch with the rest of the model.
    #[default]
    Scratch,
    /// The vision tower of a HF SigLIP checkpoint (keys under `vision_model.`), frozen.
    Siglip(Pretrained),
    /// The SigLIP vision tower of a HF PaliGemma checkpoint (keys under
    /// `vision_tower.vision_model.`), frozen; the Gemma language model is not used.
    Paligemma(Pretrained),
}

/// A frozen pretrained vision tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pretrained {
    /// The safetensors file (relative paths resolve against the working directory; the CLI
    /// stores it absolute).
    pub checkpoint: PathBuf,
    /// Key prefix of the vision tower in the file (default: `vision_model.` for `siglip`,
    /// `vision_tower.vision_model.` for `paligemma`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prefix: Option<String>,
    /// Attention heads of the tower (default: `vision_config.num_attention_heads` of the
    /// `config.json` next to the checkpoint; required without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heads: Option<usize>,
    /// Keep computed features on disk and reuse them (default true). Off, features are still
    /// computed once per run and held in memory, so training touches only the head either way.
    #[serde(default = "default_true")]
    pub cache: bool,
    /// Feature cache directory (default: `<run>/feature_cache`; share one between runs on the
    /// same data to compute features once).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cache_dir: Option<PathBuf>,
    /// Frames per tower forward pass when computing features.
    #[serde(default = "default_encode_batch")]
    pub encode_batch: usize,
}

fn default_true() -> bool {
    true
}

fn default_encode_batch() -> usize {
    32
}

impl Pretrained {
    /// A tower from `checkpoint` with every other field at its default.
    pub fn new(checkpoint: impl Into<PathBuf>) -> Self {
        Pretrained {
            checkpoint: checkpoint.into(),
            prefix: None,
            heads: None,
            cache: true,
            cache_dir: None,
            encode_batch: default_encode_batch(),
        }
    }
}

impl Backbone {
    /// Whether this is [`Backbone::Scratch`].
    pub fn is_scratch(&self) -> bool {
        matches!(self, Backbone::Scratch)
    }

    /// The pretrained tower's settings (`None` for [`Backbone::Scratch`]).
    pub fn pretrained(&self) -> Option<&Pretrained> {
        match self {
            Backbone::Scratch => None,
            Backbone::Siglip(p) | Backbone::Paligemma(p) => Some(p),
        }
    }

    /// Mutable [`Backbone::pretrained`].
    pub fn pretrained_mut(&mut self) -> Option<&mut Pretrained> {
        match self {
            Backbone::Scratch => None,
            Backbone::Siglip(p) | Backbone::Paligemma(p) => Some(p),
        }
    }

    /// The kind's name: `scratch`, `siglip` or `paligemma`.
    pub fn kind(&self) -> &'static str {
        match self {
            Backbone::Scratch => "scratch",
            Backbone::Siglip(_) => "siglip",
            Backbone::Paligemma(_) => "paligemma",
        }
    }

    /// The key prefix of the tower in the checkpoint (with its trailing dot).
    pub fn prefix(&self) -> Option<String> {
        let default = match self {
            Backbone::Scratch => return None,
            Backbone::Siglip(_) => SIGLIP_PREFIX,
            Backbone::Paligemma(_) => PALIGEMMA_PREFIX,
        };
        let p = self
            .pretrained()
            .and_then(|p| p.prefix.clone())
            .unwrap_or_else(|| default.to_string());
        let p = p.trim_end_matches('.');
        Some(if p.is_empty() {
            String::new()
        } else {
            format!("{p}.")
        })
    }

    /// Check the fields' domains, naming the field.
    pub fn validate(&self) -> Result<(), ValueError> {
        let Some(p) = self.pretrained() else {
            return Ok(());
        };
        if p.checkpoint.as_os_str().is_empty() {
            return Err(ValueError::config(
                "model.backbone.checkpoint",
                "empty path (a safetensors file is needed)",
            ));
        }
        if p.heads == Some(0) {
            return Err(ValueError::config(
                "model.backbone.heads",
                "0 (must be >= 1)",
            ));
        }
        if p.encode_batch == 0 {
            return Err(ValueError::config(
                "model.backbone.encode_batch",
                "0 (must be >= 1)",
            ));
        }
        Ok(())
    }
}

impl std::str::FromStr for Backbone {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("backbone {s:?}: expected scratch, siglip:PATH or paligemma:PATH");
        if s == "scratch" {
            return Ok(Backbone::Scratch);
        }
        let (kind, path) = s.split_once(':').ok_or_else(bad)?;
        if path.is_empty() {
            return Err(bad());
        }
        match kind {
            "siglip" => Ok(Backbone::Siglip(Pretrained::new(path))),
            "paligemma" => Ok(Backbone::Paligemma(Pretrained::new(path))),
            _ => Err(bad()),
        }
    }
}

/// Default key prefix of a HF SigLIP checkpoint's vision tower.
pub const SIGLIP_PREFIX: &str = "vision_model.";
/// Default key prefix of a HF PaliGemma checkpoint's vision tower.
pub const PALIGEMMA_PREFIX: &str = "vision_tower.vision_model.";

/// A resolved pretrained tower: where it is and its architecture.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tower {
    /// `siglip` or `paligemma`.
    pub kind: String,
    /// The safetensors file.
    pub checkpoint: PathBuf,
    /// Key prefix in the file (with its trailing dot).
    pub prefix: String,
    /// The tower's architecture (from the tensor shapes and `config.json`).
    pub vit: VitConfig,
    /// Where the head count came from: `model.backbone.heads` or the `config.json` path.
    pub heads_from: String,
}

/// The HF `config.json` fields of a vision tower that shapes cannot give.
fn vision_config_json(path: &Path) -> Result<Option<serde_json::Value>, ValueError> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(ValueError::io(path))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| ValueError::Data {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if v.get("vision_config").is_some_and(|c| c.is_object()) {
        return Ok(Some(v["vision_config"].clone()));
    }
    if v.get("model_type").and_then(|t| t.as_str()) == Some("siglip_vision_model") {
        return Ok(Some(v));
    }
    Err(ValueError::Data {
        path: path.to_path_buf(),
        message: "no `vision_config` object (and `model_type` is not \"siglip_vision_model\")"
            .into(),
    })
}

/// Resolve the tower of `backbone` (`None` for [`Backbone::Scratch`]): read its shape from
/// the checkpoint's header and its head count / activation from `config.json` (see the
/// module docs). Errors name the key, field and file.
pub fn resolve(backbone: &Backbone) -> Result<Option<Tower>, ValueError> {
    backbone.validate()?;
    let (Some(p), Some(prefix)) = (backbone.pretrained(), backbone.prefix()) else {
        return Ok(None);
    };
    let cj = p.checkpoint.with_file_name("config.json");
    let vc = vision_config_json(&cj)?;
    let field = |name: &str| vc.as_ref().and_then(|c| c.get(name)).cloned();
    let data_err = |message: String| ValueError::Data {
        path: cj.clone(),
        message,
    };
    let activation = match field("hidden_act") {
        None => Activation::GeluTanh,
        Some(a) => match a.as_str() {
            Some("gelu_pytorch_tanh") | Some("gelu_new") => Activation::GeluTanh,
            Some("gelu") => Activation::GeluErf,
            _ => {
                return Err(data_err(format!(
                "vision_config.hidden_act {a} is not supported (gelu_pytorch_tanh, gelu_new, gelu)"
            )))
            }
        },
    };
    if let Some(e) = field("layer_norm_eps") {
        // valuerl-nn's LayerNorm::new uses SigLIP's 1e-6.
        let supported = e.as_f64().is_some_and(|eps| (eps - 1e-6).abs() <= 1e-12);
        if !supported {
            return Err(data_err(format!(
                "vision_config.layer_norm_eps {e} is not supported (only SigLIP's 1e-6)"
            )));
        }
    }
    let (heads, heads_from) = match (p.heads, field("num_attention_heads"), &vc) {
        (Some(h), _, _) => (h, "model.backbone.heads".to_string()),
        (None, Some(h), _) => (
            h.as_u64()
                .filter(|&h| h > 0)
                .ok_or_else(|| data_err(format!("vision_config.num_attention_heads {h}")))?
                as usize,
            cj.display().to_string(),
        ),
        // HF SiglipVisionConfig's default.
        (None, None, Some(_)) => (12, format!("{} (HF default)", cj.display())),
        (None, None, None) => {
            return Err(ValueError::config(
                "model.backbone.heads",
                format!(
                    "no {} next to {} to read vision_config.num_attention_heads from; \
                     give the tower's head count",
                    cj.display(),
                    p.checkpoint.display()
                ),
            ))
        }
    };
    let vit = valuerl_nn::siglip_vision_config(&p.checkpoint, &prefix, heads, activation)?;
    let checks = [
        ("hidden_size", vit.dim),
        ("intermediate_size", vit.mlp_hidden()),
        ("num_hidden_layers", vit.depth),
        ("patch_size", vit.patch),
        ("image_size", vit.image_size),
        ("num_channels", vit.channels),
    ];
    for (name, have) in checks {
        if let Some(v) = field(name) {
            if v.as_u64() != Some(have as u64) {
                return Err(data_err(format!(
                    "vision_config.{name} is {v} but the tensors of {} under `{prefix}` give {have}",
                    p.checkpoint.display()
                )));
            }
        }
    }
    if vit.dim % heads != 0 {
        return Err(ValueError::config(
            "model.backbone.heads",
            format!(
                "{heads} (from {heads_from}) does not divide the tower width {}",
                vit.dim
            ),
        ));
    }
    Ok(Some(Tower {
        kind: backbone.kind().to_string(),
        checkpoint: p.checkpoint.clone(),
        prefix,
        vit,
        heads_from,
    }))
}

/// Load `tower` into the parameters under `vision` of `store` (built with `tower.vit`),
/// frozen. Returns a fingerprint of the loaded weights (names, shapes and values), which keys
/// the feature cache and ties a trained run to its tower.
pub fn load_tower(store: &mut ParamStore, tower: &Tower) -> Result<String, ValueError> {
    valuerl_nn::load_siglip_vision(
        store,
        &tower.checkpoint,
        &tower.vit,
        "vision",
        &tower.prefix,
    )?;
    let mut h = Hasher::new();
    for (name, var) in store.named() {
        if !name.starts_with("vision.") {
            continue;
        }
        h.str(&name);
        for &d in var.dims() {
            h.u64(d as u64);
        }
        let v: Vec<f32> = var
            .as_tensor()
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        for x in v {
            h.u64(u64::from(x.to_bits()));
        }
    }
    Ok(h.hex())
}

/// A small stable hash (not cryptographic) for fingerprints.
#[derive(Debug, Clone)]
pub(crate) struct Hasher(u64, u64);

impl Hasher {
    pub(crate) fn new() -> Self {
        Hasher(0x6a09_e667_f3bc_c908, 0xbb67_ae85_84ca_a73b)
    }
    pub(crate) fn u64(&mut self, x: u64) {
        use valuerl_core::rng::mix64;
        self.0 = mix64(self.0 ^ x);
        self.1 = mix64(self.1.rotate_left(17) ^ x ^ 0x3c6e_f372_fe94_f82b);
    }
    pub(crate) fn bytes(&mut self, b: &[u8]) {
        self.u64(b.len() as u64);
        let mut chunks = b.chunks_exact(8);
        for c in &mut chunks {
            let mut w = [0u8; 8];
            w.copy_from_slice(c);
            self.u64(u64::from_le_bytes(w));
        }
        let mut w = [0u8; 8];
        let rest = chunks.remainder();
        w[..rest.len()].copy_from_slice(rest);
        self.u64(u64::from_le_bytes(w));
    }
    pub(crate) fn str(&mut self, s: &str) {
        self.bytes(s.as_bytes());
    }
    pub(crate) fn hex(&self) -> String {
        format!("{:016x}{:016x}", self.0, self.1)
    }
}

/// Which upstream layout [`write_test_checkpoint`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TestLayout {
    /// A HF `SiglipModel` file: `vision_model.*` (with the pooling head), `text_model.*`,
    /// `logit_scale`, `logit_bias`.
    Siglip,
    /// A HF PaliGemma file: `vision_tower.vision_model.*`, `multi_modal_projector.*`,
    /// `language_model.*`.
    Paligemma,
}

/// Write a tiny random checkpoint with the upstream key names and shapes of `vit`'s tower
/// (plus a few of the other towers' keys, which loading must ignore) as
/// `dir/model.safetensors`, and a HF-style `dir/config.json`. For tests and smoke runs of
/// the pretrained path without downloading weights. Returns the safetensors path.
pub fn write_test_checkpoint(
    dir: &Path,
    layout: TestLayout,
    vit: &VitConfig,
    seed: u64,
) -> Result<PathBuf, ValueError> {
    let dev = Device::Cpu;
    let prefix = match layout {
        TestLayout::Siglip => SIGLIP_PREFIX,
        TestLayout::Paligemma => PALIGEMMA_PREFIX,
    };
    let (d, m, c, p) = (vit.dim, vit.mlp_hidden(), vit.channels, vit.patch);
    let n_pos = vit.num_patches();
    let mut shapes: Vec<(String, Vec<usize>)> = vec![
        ("embeddings.patch_embedding.weight".into(), vec![d, c, p, p]),
        ("embeddings.patch_embedding.bias".into(), vec![d]),
        (
            "embeddings.position_embedding.weight".into(),
            vec![n_pos, d],
        ),
    ];
    for i in 0..vit.depth {
        let l = format!("encoder.layers.{i}.");
        for ln in ["layer_norm1", "layer_norm2"] {
            shapes.push((format!("{l}{ln}.weight"), vec![d]));
            shapes.push((format!("{l}{ln}.bias"), vec![d]));
        }
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            shapes.push((format!("{l}self_attn.{proj}.weight"), vec![d, d]));
            shapes.push((format!("{l}self_attn.{proj}.bias"), vec![d]));
        }
        shapes.push((format!("{l}mlp.fc1.weight"), vec![m, d]));
        shapes.push((format!("{l}mlp.fc1.bias"), vec![m]));
        shapes.push((format!("{l}mlp.fc2.weight"), vec![d, m]));
        shapes.push((format!("{l}mlp.fc2.bias"), vec![d]));
    }
    shapes.push(("post_layernorm.weight".into(), vec![d]));
    shapes.push(("post_layernorm.bias".into(), vec![d]));
    let mut shapes: Vec<(String, Vec<usize>)> = shapes
        .into_iter()
        .map(|(k, s)| (format!("{prefix}{k}"), s))
        .collect();
    match layout {
        TestLayout::Siglip => {
            shapes.push(("vision_model.head.probe".into(), vec![1, 1, d]));
            shapes.push((
                "vision_model.head.attention.in_proj_weight".into(),
                vec![3 * d, d],
            ));
            shapes.push((
                "text_model.embeddings.token_embedding.weight".into(),
                vec![64, d],
            ));
            shapes.push(("text_model.head.weight".into(), vec![d, d]));
            shapes.push(("logit_scale".into(), vec![1]));
            shapes.push(("logit_bias".into(), vec![1]));
        }
        TestLayout::Paligemma => {
            shapes.push(("multi_modal_projector.linear.weight".into(), vec![16, d]));
            shapes.push((
                "language_model.model.embed_tokens.weight".into(),
                vec![64, 16],
            ));
        }
    }
    let mut tensors = Vec::with_capacity(shapes.len());
    for (k, s) in shapes {
        let mut rng = valuerl_nn::named_rng(seed, &k);
        let is_norm_weight = k.ends_with("layer_norm1.weight")
            || k.ends_with("layer_norm2.weight")
            || k.ends_with("post_layernorm.weight");
        let t = if is_norm_weight {
            valuerl_nn::uniform_tensor(&mut rng, &s, 0.8, 1.2, &dev, DType::F32)?
        } else {
            let std = if k.contains("position_embedding") || k.ends_with("bias") {
                0.1
            } else {
                (1.0 / s.last().copied().unwrap_or(1).max(1) as f64).sqrt()
            };
            (valuerl_nn::normal_tensor(&mut rng, &s, &dev, DType::F32)? * std)?
        };
        tensors.push((k, t));
    }
    std::fs::create_dir_all(dir).map_err(ValueError::io(dir))?;
    let path = dir.join("model.safetensors");
    valuerl_nn::checkpoint::write_tensors(&path, &tensors, Default::default())?;
    let vision_config = serde_json::json!({
        "model_type": "siglip_vision_model",
        "hidden_size": d,
        "intermediate_size": m,
        "num_hidden_layers": vit.depth,
        "num_attention_heads": vit.heads,
        "patch_size": p,
        "image_size": vit.image_size,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6,
    });
    let config = match layout {
        TestLayout::Siglip => serde_json::json!({
            "architectures": ["SiglipModel"],
            "model_type": "siglip",
            "text_config": {"model_type": "siglip_text_model", "hidden_size": d, "vocab_size": 64},
            "vision_config": vision_config,
        }),
        TestLayout::Paligemma => serde_json::json!({
            "architectures": ["PaliGemmaForConditionalGeneration"],
            "model_type": "paligemma",
            "text_config": {"model_type": "gemma", "hidden_size": 16, "vocab_size": 64},
            "vision_config": vision_config,
        }),
    };
    let cj = dir.join("config.json");
    let bytes = serde_json::to_vec_pretty(&config).map_err(|e| ValueError::Data {
        path: cj.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&cj, bytes).map_err(ValueError::io(&cj))?;
    Ok(path)
}

/// A tensor's values as `f32` bits (for bit-exact comparisons in tests).
pub fn tensor_bits(t: &Tensor) -> Result<Vec<u32>, ValueError> {
    let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    Ok(v.into_iter().map(f32::to_bits).collect())
}
