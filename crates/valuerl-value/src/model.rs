//! `ValueEstimator`: the history-conditioned distributional value estimator (section 3.1).

use crate::backbone::Tower;
use crate::config::{ModelConfig, StateEncoder};
use crate::error::ValueError;
use crate::tower::FrozenTower;
use valuerl_nn::{
    CrossBlock, Init, LayerNorm, Linear, Mlp, ParamBuilder, PerceiverResampler, Tensor,
    TextEncoder, VisionEncoder, D,
};

/// The estimator. Parameter names: `vision.*`, `text.*`, `view_embedding`,
/// `history_time_embedding`, `perceiver.*`, `value_query`, `head.layers.{i}.*`,
/// `head.norm.*`, `head.out.*`; with a pretrained backbone (`model.backbone`) `vision.*` is
/// the frozen upstream tower (its own width) and `vision_proj.*` maps its features to the
/// model width `model.vit.dim`.
#[derive(Debug, Clone)]
pub struct ValueEstimator {
    cfg: ModelConfig,
    n_views: usize,
    vision: VisionEncoder,
    vision_proj: Option<Linear>,
    frozen: Option<FrozenTower>,
    text: TextEncoder,
    view_embedding: Tensor,
    history_time_embedding: Option<Tensor>,
    perceiver: Option<PerceiverResampler>,
    value_query: Tensor,
    head: Vec<CrossBlock>,
    head_norm: LayerNorm,
    head_out: Linear,
    /// How the low-dimensional features become context tokens (`model.state_encoder`).
    state_enc: StateTokens,
}

/// The state encoder of [`crate::config::StateEncoder`], built.
#[derive(Debug, Clone)]
enum StateTokens {
    /// No state features.
    None,
    /// One projection per `model.state_features` entry (its width -> `d`): one token each.
    PerFeature(Vec<Linear>),
    /// One MLP over every feature concatenated (`S -> hidden -> d`): one token.
    Mlp(Mlp),
}

/// One batch of model inputs.
///
/// With a frozen pretrained backbone, `images` and `history` may instead hold the tower's
/// precomputed features (rank 4: `[b, V, P, D_tower]` and `[b, k, P, D_tower]`, the output of
/// [`ValueEstimator::encode_frames`]); training and annotation pass features from the
/// feature cache ([`crate::features`]) so the tower does not run.
#[derive(Debug, Clone)]
pub struct Inputs {
    /// Current views `[b, V, 3, H, W]`, SigLIP-normalised to `[-1, 1]` (or features, above).
    pub images: Tensor,
    /// History frames of the history camera `[b, k, 3, H, W]` (absent when `k = 0`; or
    /// features, above).
    pub history: Option<Tensor>,
    /// Instruction tokens `[b, T]` (u32).
    pub text_ids: Tensor,
    /// Instruction mask `[b, T]` (1 = token, 0 = padding).
    pub text_mask: Tensor,
    /// The z-scored low-dimensional features `model.state_features`, concatenated `[b, S]`
    /// (absent when the model has none).
    pub state: Option<Tensor>,
}

impl Inputs {
    /// A batch of `b` random inputs of a real batch's shapes for `model` (benchmarks and
    /// profiling): pixels uniform in `[-1, 1)` for the `model.cameras` current views and the
    /// history frames (drawn in that order from `rng`), and `instruction` tokenized for every
    /// sample. Shapes as [`Inputs`]' fields, `S = model.vit.image_size`.
    pub fn random(
        model: &ValueEstimator,
        cfg: &ModelConfig,
        b: usize,
        instruction: &str,
        rng: &mut impl rand::Rng,
    ) -> Result<Self, ValueError> {
        let dev = valuerl_nn::Device::Cpu;
        let s = cfg.vit.image_size;
        let (v, k) = (cfg.cameras.len(), cfg.history.len());
        let mut px =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
        let images = Tensor::from_vec(px(b * v * 3 * s * s), (b, v, 3, s, s), &dev)?;
        let history = if k == 0 {
            None
        } else {
            Some(Tensor::from_vec(
                px(b * k * 3 * s * s),
                (b, k, 3, s, s),
                &dev,
            )?)
        };
        let (text_ids, text_mask) = model.tokenize(&vec![instruction; b])?;
        let width: usize = cfg.state_norm.iter().map(|n| n.dim()).sum();
        let state = if width == 0 {
            None
        } else {
            Some(Tensor::from_vec(px(b * width), (b, width), &dev)?)
        };
        Ok(Inputs {
            images,
            history,
            text_ids,
            text_mask,
            state,
        })
    }
}

/// Most rows per block of [`ValueEstimator::infer`].
pub const INFER_BLOCK_ROWS: usize = 16;

impl Inputs {
    /// Rows `start .. start + len` of the batch (every field narrowed along dimension 0).
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self, ValueError> {
        Ok(Inputs {
            images: self.images.narrow(0, start, len)?,
            history: self
                .history
                .as_ref()
                .map(|h| h.narrow(0, start, len))
                .transpose()?,
            text_ids: self.text_ids.narrow(0, start, len)?,
            text_mask: self.text_mask.narrow(0, start, len)?,
            state: self
                .state
                .as_ref()
                .map(|s| s.narrow(0, start, len))
                .transpose()?,
        })
    }
}

impl ValueEstimator {
    /// Decoded values of a batch without gradients (annotation, benchmarks): `decode(forward)`
    /// in inference mode on row blocks of the batch, run at once on the current rayon pool's
    /// threads, each block on a one-thread pool of its own.
    ///
    /// At these tensor sizes splitting every op across threads costs more than it gains (a
    /// `512 x 128 x 128` matmul: 144 GFLOP/s on one thread, 94 on two), while independent row
    /// blocks keep the cores busy without a hand-off per op. The blocks depend only on `b`
    /// (`max(2, ceil(b / INFER_BLOCK_ROWS))` even blocks), never on the thread count, so the
    /// values are the same on any machine; they equal `decode(forward(x))` of the whole batch
    /// up to the matmul's rounding for a different row count.
    ///
    /// Shape: `x` as [`Inputs`] with `b` rows -> `b` values in `[0, 1]`.
    pub fn infer(&self, x: &Inputs) -> Result<Vec<f64>, ValueError> {
        let b = x.images.dim(0)?;
        let parts = b.div_ceil(INFER_BLOCK_ROWS).max(2).min(b);
        if parts <= 1 {
            return valuerl_nn::inference(|| decode(&self.forward(x)?));
        }
        let blocks: Vec<Inputs> = (0..parts)
            .map(|i| {
                let (lo, hi) = (i * b / parts, (i + 1) * b / parts);
                x.narrow(lo, hi - lo)
            })
            .collect::<Result<_, _>>()?;
        let jobs: Vec<valuerl_core::PoolJob<'_, Result<Vec<f64>, ValueError>>> = blocks
            .iter()
            .map(|blk| {
                Box::new(move || valuerl_nn::inference(|| decode(&self.forward(blk)?)))
                    as valuerl_core::PoolJob<'_, _>
            })
            .collect();
        let results = valuerl_core::run_on_pools(jobs, rayon::current_num_threads(), 1)
            .map_err(|_| ValueError::config("threads", "an inference thread panicked"))?;
        let mut out = Vec::with_capacity(b);
        for r in results {
            out.extend(r?);
        }
        Ok(out)
    }

    /// Build the estimator for `n_views` cameras, its parameters created in `pb`. Only for
    /// the default backbone trained from scratch; a pretrained one is built (and its weights
    /// loaded) by [`crate::train::build`].
    pub fn new(
        pb: ParamBuilder<'_>,
        cfg: &ModelConfig,
        n_views: usize,
    ) -> Result<Self, ValueError> {
        if !cfg.backbone.is_scratch() {
            return Err(ValueError::config(
                "model.backbone",
                format!(
                    "a {} backbone is built by valuerl_value::train::build, which loads its weights",
                    cfg.backbone.kind()
                ),
            ));
        }
        Self::with_tower(pb, cfg, n_views, None)
    }

    /// Build the estimator with the vision tower `tower` (its parameters under `vision`, to
    /// be loaded and frozen by [`crate::backbone::load_tower`]) and a trainable projection
    /// `vision_proj` from the tower's width to `model.vit.dim`; `None` builds the
    /// from-scratch ViT of `model.vit` (as [`ValueEstimator::new`]).
    pub fn with_tower(
        mut pb: ParamBuilder<'_>,
        cfg: &ModelConfig,
        n_views: usize,
        tower: Option<&Tower>,
    ) -> Result<Self, ValueError> {
        let d = cfg.vit.dim;
        let (vision, vision_proj) = match tower {
            None => (VisionEncoder::new(pb.pp("vision"), &cfg.vit)?, None),
            Some(t) => (
                VisionEncoder::new(pb.pp("vision"), &t.vit)?,
                Some(Linear::new(pb.pp("vision_proj"), t.vit.dim, d)?),
            ),
        };
        let text = TextEncoder::new(pb.pp("text"), &cfg.text)?;
        let view_embedding = pb.var(
            "view_embedding",
            &[n_views.max(1), 1, d],
            Init::Normal { std: 0.02 },
        )?;
        let k = cfg.history.len();
        let (history_time_embedding, perceiver) = if k > 0 {
            (
                Some(pb.var(
                    "history_time_embedding",
                    &[k, 1, d],
                    Init::Normal { std: 0.02 },
                )?),
                Some(PerceiverResampler::new(pb.pp("perceiver"), &cfg.perceiver)?),
            )
        } else {
            (None, None)
        };
        let value_query = pb.var("value_query", &[1, 1, d], Init::Normal { std: 0.02 })?;
        let mut head = Vec::new();
        let hidden = (d as f64 * cfg.vit.mlp_ratio).round() as usize;
        for i in 0..cfg.head_depth {
            head.push(CrossBlock::new(
                pb.pp(&format!("head.layers.{i}")),
                d,
                cfg.head_heads,
                hidden.max(1),
                cfg.vit.activation,
            )?);
        }
        let head_norm = LayerNorm::new(pb.pp("head.norm"), d)?;
        let head_out = Linear::new(pb.pp("head.out"), d, cfg.bins)?;
        cfg.check_state_norm()?;
        let width: usize = cfg.state_norm.iter().map(|n| n.dim()).sum();
        let state_enc = match cfg.state_encoder {
            _ if cfg.state_norm.is_empty() => StateTokens::None,
            StateEncoder::PerFeature => StateTokens::PerFeature(
                cfg.state_norm
                    .iter()
                    .enumerate()
                    .map(|(i, n)| Linear::new(pb.pp(&format!("state.{i}")), n.dim().max(1), d))
                    .collect::<Result<Vec<_>, _>>()?,
            ),
            StateEncoder::Mlp => StateTokens::Mlp(Mlp::with_out(
                pb.pp("state.mlp"),
                width.max(1),
                hidden.max(1),
                d,
                cfg.vit.activation,
            )?),
        };
        Ok(ValueEstimator {
            cfg: cfg.clone(),
            n_views,
            vision,
            vision_proj,
            frozen: None,
            text,
            view_embedding,
            history_time_embedding,
            perceiver,
            value_query,
            head,
            head_norm,
            head_out,
            state_enc,
        })
    }

    /// The architecture.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The frozen pretrained tower (`None` when the image encoder is trained from scratch).
    pub fn frozen(&self) -> Option<&FrozenTower> {
        self.frozen.as_ref()
    }

    /// Mutable [`ValueEstimator::frozen`] (to point it at a feature cache directory).
    pub fn frozen_mut(&mut self) -> Option<&mut FrozenTower> {
        self.frozen.as_mut()
    }

    pub(crate) fn set_frozen(&mut self, f: FrozenTower) {
        self.frozen = Some(f);
    }

    /// Features of the frozen tower for SigLIP-normalised frames.
    ///
    /// Shape: `pixels [n, 3, S, S]` (`S` = `model.vit.image_size`, resized bilinearly to the
    /// tower's image size when it differs) -> `[n, P, D_tower]` (the tower's
    /// `post_layernorm` output), detached, computed with fused inference kernels. Counted in
    /// [`crate::features::CacheStats::frames_encoded`].
    pub fn encode_frames(&self, pixels: &Tensor) -> Result<Tensor, ValueError> {
        let Some(f) = &self.frozen else {
            return Err(ValueError::config(
                "model.backbone",
                "encode_frames needs a frozen pretrained backbone (this one is trained from scratch)",
            ));
        };
        let (n, _, h, w) = pixels.dims4()?;
        let size = f.tower.vit.image_size;
        let x = if h != size || w != size {
            crate::tower::resize_bilinear(pixels, size)?
        } else {
            pixels.clone()
        };
        let out = valuerl_nn::inference(|| self.vision.forward(&x))?.detach();
        f.count_encoded(n);
        Ok(out)
    }

    /// `[b, n, ..]` views (pixels, rank 5, or frozen-tower features, rank 4) -> `[b, n, P, d]`.
    fn encode_views(&self, x: &Tensor, what: &str) -> Result<Tensor, ValueError> {
        let d = self.cfg.vit.dim;
        match (x.rank(), &self.vision_proj) {
            (5, None) => {
                let (b, v, c, h, w) = x.dims5()?;
                let vis = self.vision.forward(&x.reshape((b * v, c, h, w))?)?; // [b*v, P, d]
                let p = vis.dim(1)?;
                Ok(vis.reshape((b, v, p, d))?)
            }
            (5, Some(proj)) => {
                let (b, v, c, h, w) = x.dims5()?;
                let f = self.encode_frames(&x.reshape((b * v, c, h, w))?)?;
                let (_, p, dt) = f.dims3()?;
                Ok(proj.forward(&f.reshape((b, v, p, dt))?)?)
            }
            (4, Some(proj)) => Ok(proj.forward(x)?),
            (r, proj) => Err(ValueError::config(
                "model.backbone",
                format!(
                    "{what} of rank {r} {:?}: expected pixels [b, n, 3, H, W]{}",
                    x.dims(),
                    if proj.is_some() {
                        " or tower features [b, n, P, D]"
                    } else {
                        " (features only with a frozen pretrained backbone)"
                    }
                ),
            )),
        }
    }

    /// The instruction tokenizer's output for `texts`: `(ids [b, T] u32, mask [b, T] f32)`.
    pub fn tokenize(&self, texts: &[&str]) -> Result<(Tensor, Tensor), ValueError> {
        Ok(self.text.tokenize(texts)?)
    }

    /// Logits over the `K` value bins.
    ///
    /// Shapes: `images [b, V, 3, H, W]`, `history [b, k, 3, H, W]`, `text_ids / text_mask [b, T]`
    /// -> `[b, K]`.
    ///
    /// 1. Context: every view is encoded by the ViT (`[b, V*P, d]`, plus a learned view
    ///    embedding) and concatenated with the encoded instruction (`[b, T, d]`) and, with
    ///    `model.state_features` (not in the paper), one token per low-dimensional feature
    ///    (`state [b, S]`: one token per feature, `[b, F, d]`, or one token of all of them,
    ///    `[b, 1, d]`, by `model.state_encoder`).
    /// 2. History: the past frames are encoded by the same ViT (plus a learned embedding per
    ///    history slot) and resampled by the Perceiver into `n_q` tokens.
    /// 3. Head: `[history tokens, value query]` pass through cross-attention blocks over the
    ///    context; the value query's output, normalised, maps to `K` logits.
    pub fn forward(&self, x: &Inputs) -> Result<Tensor, ValueError> {
        let dims = x.images.dims();
        let (b, v) = match dims {
            [b, v, ..] if dims.len() >= 4 => (*b, *v),
            _ => {
                return Err(ValueError::config(
                    "model.cameras",
                    format!("images of shape {dims:?}: expected [b, V, ..]"),
                ))
            }
        };
        if v != self.n_views {
            return Err(ValueError::config(
                "model.cameras",
                format!("the model has {} views but the batch has {v}", self.n_views),
            ));
        }
        let d = self.cfg.vit.dim;
        let vis = self.encode_views(&x.images, "images")?; // [b, V, P, d]
        let p = vis.dim(2)?;
        let vis = add_slot_embedding(&vis, &self.view_embedding)?.reshape((b, v * p, d))?;
        // One encoding per distinct instruction (every frame of an episode repeats it).
        let txt = self.text.forward_unique(&x.text_ids, Some(&x.text_mask))?; // [b, T, d]
        let state = self.state_tokens(x.state.as_ref(), b)?; // [b, F or 1, d]
        let mut parts = vec![&vis, &txt];
        if let Some(s) = &state {
            parts.push(s);
        }
        let context = Tensor::cat(&parts, 1)?;
        let vis_mask = Tensor::ones((b, v * p), x.text_mask.dtype(), x.text_mask.device())?;
        let mut masks = vec![vis_mask, x.text_mask.clone()];
        if let Some(s) = &state {
            masks.push(Tensor::ones(
                (b, s.dim(1)?),
                x.text_mask.dtype(),
                x.text_mask.device(),
            )?);
        }
        let context_mask = Tensor::cat(&masks, 1)?;
        let query = self.value_query.broadcast_as((b, 1, d))?;
        let mut suffix = match (&x.history, &self.perceiver, &self.history_time_embedding) {
            (Some(hist), Some(perc), Some(time)) => {
                let k = hist.dim(1)?;
                let hv = add_slot_embedding(&self.encode_views(hist, "history")?, time)?
                    .reshape((b, k * p, d))?;
                let tokens = perc.forward(&hv, None)?; // [b, n_q, d]
                Tensor::cat(&[&tokens, &query], 1)?
            }
            (None, None, None) => query,
            _ => {
                return Err(ValueError::config(
                    "model.history",
                    "history frames given to a model without history, or missing",
                ))
            }
        };
        for block in &self.head {
            suffix = block.forward(&suffix, &context, None, Some(&context_mask))?;
        }
        let last = suffix.dim(1)? - 1;
        let q = suffix.narrow(1, last, 1)?.squeeze(1)?; // [b, d]
        Ok(self.head_out.forward(&self.head_norm.forward(&q)?)?)
    }
}

impl ValueEstimator {
    /// Context tokens of the state: `state [b, S]` -> `[b, F, d]` or `[b, 1, d]` (`None` without
    /// state features; a missing or mis-sized `state` is an error).
    fn state_tokens(&self, state: Option<&Tensor>, b: usize) -> Result<Option<Tensor>, ValueError> {
        if matches!(self.state_enc, StateTokens::None) {
            return Ok(None);
        }
        let width: usize = self.cfg.state_norm.iter().map(|n| n.dim()).sum();
        let Some(s) = state.filter(|s| s.dims() == [b, width]) else {
            return Err(ValueError::config(
                "model.state_features",
                format!(
                    "the model reads state rows of width {width} ({:?}) but the batch has {:?}",
                    self.cfg.state_features,
                    state.map(|s| s.dims().to_vec())
                ),
            ));
        };
        match &self.state_enc {
            StateTokens::None => Ok(None),
            StateTokens::PerFeature(projs) => {
                let mut tokens = Vec::with_capacity(projs.len());
                let mut at = 0;
                for (proj, n) in projs.iter().zip(&self.cfg.state_norm) {
                    tokens.push(proj.forward(&s.narrow(1, at, n.dim())?)?.unsqueeze(1)?);
                    at += n.dim();
                }
                Ok(Some(Tensor::cat(&tokens, 1)?))
            }
            StateTokens::Mlp(mlp) => Ok(Some(mlp.forward(s)?.unsqueeze(1)?)),
        }
    }
}

/// `x + e` for per-slot embeddings (one per view or history slot, the same for every patch).
///
/// Shapes: `x [b, n, P, d]`, `e [n, 1, d]` -> `[b, n, P, d]`. The embedding is materialised
/// as `[1, n, P, d]` first, so the add broadcasts whole contiguous blocks over the batch
/// (candle's fast path); broadcasting it over `P` inside every block ran element by element
/// (8% of an annotation forward). Gradients reach `e` through the broadcast.
fn add_slot_embedding(x: &Tensor, e: &Tensor) -> Result<Tensor, ValueError> {
    let (_, n, p, d) = x.dims4()?;
    let full = e.broadcast_as((n, p, d))?.contiguous()?.unsqueeze(0)?;
    Ok(x.broadcast_add(&full)?)
}

/// `log_softmax` over the last dimension, composed from primitive ops so it has a backward
/// pass: `z - log(sum(exp(z)))` with `z = x - max(x)` (the max is a constant shift).
pub fn log_softmax(x: &Tensor) -> Result<Tensor, ValueError> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let z = x.broadcast_sub(&m)?;
    let lse = z.exp()?.sum_keepdim(D::Minus1)?.log()?;
    Ok(z.broadcast_sub(&lse)?)
}

/// Cross-entropy against soft targets (appendix A): `mean_b(-sum_k p_k log q_k)`.
///
/// Shapes: `logits [b, K]`, `targets [b, K]` -> scalar.
pub fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> Result<Tensor, ValueError> {
    let lp = log_softmax(logits)?;
    Ok((targets * lp)?.sum(D::Minus1)?.neg()?.mean_all()?)
}

/// Decoded values `sum_k softmax(logits)_k c_k` with `c_k = k / (K - 1)`.
///
/// Shape: `logits [b, K]` -> `[b]` values in `[0, 1]`.
pub fn decode(logits: &Tensor) -> Result<Vec<f64>, ValueError> {
    let p = log_softmax(logits)?.exp()?;
    let rows: Vec<Vec<f32>> = p.to_vec2()?;
    Ok(rows
        .iter()
        .map(|r| crate::targets::decode_expectation(r))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{HistoryMode, ValueConfig};
    use valuerl_nn::{Device, ParamStore};

    fn inputs(model: &ValueEstimator, b: usize, v: usize, k: usize, seed: u64) -> Inputs {
        let dev = Device::Cpu;
        let mut rng = valuerl_nn::named_rng(seed, "inputs");
        let images = valuerl_nn::uniform_tensor(
            &mut rng,
            &[b, v, 3, 64, 64],
            -1.0,
            1.0,
            &dev,
            valuerl_nn::DType::F32,
        )
        .unwrap();
        let history = (k > 0).then(|| {
            valuerl_nn::uniform_tensor(
                &mut rng,
                &[b, k, 3, 64, 64],
                -1.0,
                1.0,
                &dev,
                valuerl_nn::DType::F32,
            )
            .unwrap()
        });
        let texts: Vec<&str> = (0..b)
            .map(|i| {
                if i % 2 == 0 {
                    "insert the chip"
                } else {
                    "sort the blocks"
                }
            })
            .collect();
        let (text_ids, text_mask) = model.tokenize(&texts).unwrap();
        Inputs {
            images,
            history,
            text_ids,
            text_mask,
            state: None,
        }
    }

    fn tiny(history: HistoryMode) -> ValueConfig {
        let mut c = ValueConfig::preset("tiny").unwrap();
        c.model.history = history;
        c
    }

    #[test]
    fn infer_on_row_blocks_equals_the_whole_batch() {
        let cfg = tiny(HistoryMode::Offset(5));
        let mut store = ParamStore::new(4, &Device::Cpu);
        let m = ValueEstimator::new(store.root(), &cfg.model, 2).unwrap();
        // 40 rows: three blocks; 5 rows: two; 1 row: the whole batch.
        for b in [40, 5, 1] {
            let x = inputs(&m, b, 2, 1, 3);
            let whole = valuerl_nn::inference(|| decode(&m.forward(&x).unwrap())).unwrap();
            let mut first: Option<Vec<f64>> = None;
            for threads in [1, 2, 3, 8] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| m.infer(&x)).unwrap();
                assert_eq!(got.len(), b, "{threads} threads");
                for (a, w) in got.iter().zip(&whole) {
                    assert!((a - w).abs() < 1e-5, "{threads} threads: {a} vs {w}");
                }
                // Bit for bit the same at every thread count.
                match &first {
                    None => first = Some(got),
                    Some(f) => assert_eq!(f, &got, "{b} rows, {threads} threads"),
                }
            }
        }
        let x = inputs(&m, 5, 2, 1, 3);
        let block = x.narrow(1, 3).unwrap();
        assert_eq!(block.images.dims()[0], 3);
        assert_eq!(block.text_ids.dims()[0], 3);
    }

    #[test]
    fn forward_shapes_for_every_history_mode() {
        for h in [
            HistoryMode::None,
            HistoryMode::Offset(5),
            HistoryMode::Stack(3),
        ] {
            let cfg = tiny(h);
            let mut store = ParamStore::new(1, &Device::Cpu);
            let m = ValueEstimator::new(store.root(), &cfg.model, 2).unwrap();
            let x = inputs(&m, 3, 2, h.len(), 2);
            let logits = m.forward(&x).unwrap();
            assert_eq!(logits.dims(), &[3, 256]);
            let v = decode(&logits).unwrap();
            assert_eq!(v.len(), 3);
            assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }

    /// `tiny` reading two state features (widths 3 and 2) through `encoder`.
    fn with_state(encoder: crate::config::StateEncoder) -> ValueConfig {
        let mut c = tiny(HistoryMode::Stack(2));
        c.model.state_encoder = encoder;
        c.model.state_features = vec!["observation.state".into(), "observation.env".into()];
        c.model.state_norm = [("observation.state", 3), ("observation.env", 2)]
            .into_iter()
            .map(|(f, n)| crate::config::StateNorm {
                feature: f.into(),
                mean: vec![0.0; n],
                std: vec![1.0; n],
                symlog: false,
            })
            .collect();
        c
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        use crate::config::StateEncoder;
        for (cfg, state) in [
            (tiny(HistoryMode::Stack(2)), false),
            (with_state(StateEncoder::PerFeature), true),
            (with_state(StateEncoder::Mlp), true),
        ] {
            every_parameter_gets_a_gradient_with(&cfg, state);
        }
    }

    fn every_parameter_gets_a_gradient_with(cfg: &ValueConfig, state: bool) {
        let mut store = ParamStore::new(3, &Device::Cpu);
        let m = ValueEstimator::new(store.root(), &cfg.model, 2).unwrap();
        let mut x = inputs(&m, 2, 2, 2, 4);
        if state {
            let s: Vec<f32> = (0..10).map(|i| i as f32 * 0.1 - 0.4).collect();
            x.state = Some(Tensor::from_vec(s, (2, 5), &Device::Cpu).unwrap());
        }
        let logits = m.forward(&x).unwrap();
        let t: Vec<f32> = crate::targets::hl_gauss(0.3, 256, 0.02)
            .into_iter()
            .chain(crate::targets::hl_gauss(0.8, 256, 0.02))
            .collect();
        let targets = Tensor::from_vec(t, (2, 256), &Device::Cpu).unwrap();
        let loss = soft_cross_entropy(&logits, &targets).unwrap();
        let grads = loss.backward().unwrap();
        let mut zero = Vec::new();
        for (name, var) in store.named() {
            let g = grads
                .get(var.as_tensor())
                .map(|g| {
                    g.abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                })
                .unwrap_or(0.0);
            // Softmax is invariant to a constant added to every key, so key biases get none.
            if g == 0.0 && !name.ends_with("k_proj.bias") {
                zero.push(name);
            }
        }
        assert!(zero.is_empty(), "parameters without gradient: {zero:?}");
        if state {
            assert!(store.named().iter().any(|(n, _)| n.starts_with("state.")));
        }
    }

    #[test]
    fn inference_mode_gives_the_same_values() {
        // Fused kernels (inference) and composed ops (training) agree to float rounding.
        let cfg = tiny(HistoryMode::Stack(2));
        let mut store = ParamStore::new(5, &Device::Cpu);
        let m = ValueEstimator::new(store.root(), &cfg.model, 2).unwrap();
        let x = inputs(&m, 3, 2, 2, 6);
        let a: Vec<Vec<f32>> = m.forward(&x).unwrap().to_vec2().unwrap();
        let b: Vec<Vec<f32>> = valuerl_nn::inference(|| m.forward(&x))
            .unwrap()
            .to_vec2()
            .unwrap();
        assert!(!valuerl_nn::in_inference());
        for (ra, rb) in a.iter().zip(&b) {
            for (p, q) in ra.iter().zip(rb) {
                assert!((p - q).abs() < 1e-4, "{p} vs {q}");
            }
        }
    }

    #[test]
    fn soft_cross_entropy_matches_hand_computation() {
        // logits [0, ln 3] -> softmax [1/4, 3/4]; target [0.5, 0.5]:
        // CE = -(0.5 ln 0.25 + 0.5 ln 0.75) = 0.5 (1.386294 + 0.287682) = 0.836988.
        let logits = Tensor::new(&[[0.0f32, 3f32.ln()]], &Device::Cpu).unwrap();
        let t = Tensor::new(&[[0.5f32, 0.5]], &Device::Cpu).unwrap();
        let ce = soft_cross_entropy(&logits, &t)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((ce - 0.836988).abs() < 1e-5, "{ce}");
        // Decoding [1/4, 3/4] over centres [0, 1] gives 0.75.
        assert!((decode(&logits).unwrap()[0] - 0.75).abs() < 1e-6);
    }
}
