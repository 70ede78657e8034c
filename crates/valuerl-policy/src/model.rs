//! The quality-conditioned consistency policy network (§3.2).
//!
//! Context `c^a_t` (one token sequence): the instruction with its quality prompt through a
//! text encoder, one token of robot state, one token of object state (when used) and the
//! patch tokens of every camera view through a shared ViT (when used), then
//! `context_layers` self-attention blocks. The action head embeds the noisy chunk
//! `x_sigma [b, H, A]` (one token per step, plus a step position and the noise-level
//! embedding), runs `head_layers` blocks that cross-attend to the context and reads one action
//! per token: `x0_hat = f(x_sigma, sigma, s_t, c^a_t)` (eq. for `L_act`).

use crate::config::{Parameterization, PolicyConfig};
use crate::error::PolicyError;
use crate::karras::precondition;
use valuerl_nn::vit::siglip_normalize;
use valuerl_nn::{
    Activation, CrossBlock, DType, Device, Init, LayerNorm, Linear, Mlp, ParamBuilder, Tensor,
    TextEncoder, TransformerBlock, VisionEncoder,
};

/// Inputs of [`ConsistencyNet::context`] for a batch of `b` observations.
#[derive(Debug, Clone)]
pub struct ContextInputs {
    /// Normalised robot state `[b, S]`.
    pub state: Tensor,
    /// Normalised object state `[b, E]` (when the model uses it).
    pub environment_state: Option<Tensor>,
    /// Camera views `[b, V, 3, size, size]` in `[0, 1]` (when the model uses them).
    pub images: Option<Tensor>,
    /// Token ids of the `u` distinct prompts of the batch `[u, L]` (u32).
    pub prompt_ids: Tensor,
    /// Their mask `[u, L]` (1 = token).
    pub prompt_mask: Tensor,
    /// Which prompt each sample uses `[b]` (u32 indices into the `u` prompts).
    pub prompt_index: Tensor,
    /// Each sample's bare instruction (its prompt without the quality) `[b]` (u32 indices
    /// into the `u` prompts; the same as `prompt_index` for BC). Read only under
    /// `model.quality_picks_mode`.
    pub instruction_index: Tensor,
}

/// The policy network; see the module documentation.
#[derive(Debug, Clone)]
pub struct ConsistencyNet {
    cfg: PolicyConfig,
    action_dim: usize,
    state_proj: Linear,
    env_proj: Option<Linear>,
    vit: Option<VisionEncoder>,
    vit_proj: Option<Linear>,
    view_embed: Option<Tensor>,
    text: TextEncoder,
    text_proj: Linear,
    context_blocks: Vec<TransformerBlock>,
    context_norm: LayerNorm,
    action_in: Linear,
    step_pos: Tensor,
    sigma_mlp: Mlp,
    head: Vec<CrossBlock>,
    head_norm: LayerNorm,
    action_out: Linear,
    mode_head: Option<Linear>,
}

impl ConsistencyNet {
    /// Registers the parameters under `pb` for `action_dim`-d actions, `state_dim`-d state,
    /// `env_dim`-d object state and `views` cameras.
    pub fn new(
        mut pb: ParamBuilder<'_>,
        cfg: &PolicyConfig,
        action_dim: usize,
        state_dim: usize,
        env_dim: usize,
        views: usize,
    ) -> Result<Self, PolicyError> {
        cfg.validate()?;
        let m = &cfg.model;
        let w = m.width;
        let hidden = ((w as f64) * m.mlp_ratio).round().max(1.0) as usize;
        let act = Activation::GeluTanh;
        let env_proj = if m.use_environment_state {
            if env_dim == 0 {
                return Err(PolicyError::config(
                    "model.use_environment_state",
                    "the data has no observation.environment_state",
                ));
            }
            Some(Linear::new(pb.pp("env_proj"), env_dim, w)?)
        } else {
            None
        };
        let (vit, vit_proj, view_embed) = if m.use_images {
            if views == 0 {
                return Err(PolicyError::config(
                    "model.use_images",
                    "the data has no camera views",
                ));
            }
            let vit = VisionEncoder::new(pb.pp("vision"), &m.vit)?;
            let proj = Linear::new(pb.pp("vision_proj"), m.vit.dim, w)?;
            let ve = pb.var("view_embed", &[views, w], Init::Normal { std: 0.02 })?;
            (Some(vit), Some(proj), Some(ve))
        } else {
            (None, None, None)
        };
        let text = TextEncoder::new(pb.pp("text"), &m.text)?;
        let text_proj = Linear::new(pb.pp("text_proj"), m.text.dim, w)?;
        let context_blocks = (0..m.context_layers)
            .map(|i| TransformerBlock::new(pb.pp(&format!("context.{i}")), w, m.heads, hidden, act))
            .collect::<Result<Vec<_>, _>>()?;
        let head = (0..m.head_layers)
            .map(|i| CrossBlock::new(pb.pp(&format!("head.{i}")), w, m.heads, hidden, act))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            action_dim,
            state_proj: Linear::new(pb.pp("state_proj"), state_dim, w)?,
            env_proj,
            vit,
            vit_proj,
            view_embed,
            text,
            text_proj,
            context_blocks,
            context_norm: LayerNorm::new(pb.pp("context_norm"), w)?,
            action_in: Linear::new(pb.pp("action_in"), action_dim, w)?,
            step_pos: pb.var("step_pos", &[m.horizon, w], Init::Normal { std: 0.02 })?,
            sigma_mlp: Mlp::with_out(
                pb.pp("sigma_mlp"),
                m.sigma_features,
                w,
                w,
                Activation::GeluTanh,
            )?,
            head,
            head_norm: LayerNorm::new(pb.pp("head_norm"), w)?,
            action_out: Linear::new(pb.pp("action_out"), w, action_dim * m.modes)?,
            mode_head: if m.modes > 1 {
                Some(Linear::new(pb.pp("mode_head"), w, m.modes)?)
            } else {
                None
            },
        })
    }

    /// The configuration the network was built with.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// Action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Tokenizes prompts for [`ContextInputs::prompt_ids`]: `(ids [u, L], mask [u, L])`.
    pub fn tokenize(&self, prompts: &[&str]) -> Result<(Tensor, Tensor), PolicyError> {
        Ok(self.text.tokenize(prompts)?)
    }

    /// The vision-language-state context. Shapes: see [`ContextInputs`] ->
    /// `(context [b, T, width], mask [b, T])` with
    /// `T = L + 1 + [1 if object state] + [V * patches if images]` (`L = 1` with `pool_text`).
    pub fn context(&self, x: &ContextInputs) -> Result<(Tensor, Tensor), PolicyError> {
        let (text, text_mask) = self.encode_prompts(&x.prompt_ids, &x.prompt_mask)?;
        self.context_with_prompts(x, &text, &text_mask)
    }

    /// The prompt tokens of the context for `u` distinct prompts: `ids, mask [u, L]` ->
    /// `(tokens [u, L', width], mask [u, L'])` with `L' = 1` under `pool_text`. A deployed
    /// policy asks the same prompt every step, so it may compute this once and reuse it
    /// through [`ConsistencyNet::context_with_prompts`].
    pub fn encode_prompts(
        &self,
        ids: &Tensor,
        mask: &Tensor,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let text = self.text.forward(ids, Some(mask))?;
        let text = self.text_proj.forward(&text)?;
        if self.cfg.model.pool_text {
            let pooled = valuerl_nn::text::masked_mean_pool(&text, mask)?.unsqueeze(1)?;
            let u = pooled.dims3()?.0;
            Ok((pooled, Tensor::ones((u, 1), text.dtype(), text.device())?))
        } else {
            let m = mask.to_dtype(text.dtype())?;
            Ok((text, m))
        }
    }

    /// [`ConsistencyNet::context`] with the prompts already encoded by
    /// [`ConsistencyNet::encode_prompts`] (`x.prompt_ids` and `x.prompt_mask` are not read;
    /// `x.prompt_index` picks each sample's prompt). Under `model.quality_picks_mode` the
    /// context is built from each sample's bare instruction (`x.instruction_index`) and one
    /// more token follows it: the mean of the context built from the quality prompt, masked
    /// out (mask 0) so that only [`ConsistencyNet::mode_logits`] reads it; `T` grows by one.
    pub fn context_with_prompts(
        &self,
        x: &ContextInputs,
        text: &Tensor,
        text_mask: &Tensor,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let observed = self.observation_tokens(x)?;
        let with_prompt = self.encode_context(&observed, text, text_mask, &x.prompt_index)?;
        if !self.cfg.quality_picks_mode() {
            return Ok(with_prompt);
        }
        let (ctx, mask) = self.encode_context(&observed, text, text_mask, &x.instruction_index)?;
        let b = ctx.dims3()?.0;
        let mode_token = valuerl_nn::text::masked_mean_pool(&with_prompt.0, &with_prompt.1)?;
        let ctx = Tensor::cat(&[&ctx, &mode_token.unsqueeze(1)?], 1)?;
        let mask = Tensor::cat(
            &[&mask, &Tensor::zeros((b, 1), mask.dtype(), mask.device())?],
            1,
        )?;
        Ok((ctx, mask))
    }

    /// The context tokens that do not depend on the prompt: one token of robot state, one of
    /// object state (when used) and the patch tokens of every view (when used).
    /// Shape: `[b, 1 + [1] + [V * patches], width]`.
    fn observation_tokens(&self, x: &ContextInputs) -> Result<Tensor, PolicyError> {
        let b = x.state.dims2()?.0;
        let mut tokens = vec![self.state_proj.forward(&x.state)?.unsqueeze(1)?];
        if let Some(proj) = &self.env_proj {
            let e = x.environment_state.as_ref().ok_or_else(|| {
                PolicyError::Observation("the model needs observation.environment_state".into())
            })?;
            tokens.push(proj.forward(e)?.unsqueeze(1)?);
        }
        if let (Some(vit), Some(proj), Some(ve)) = (&self.vit, &self.vit_proj, &self.view_embed) {
            let img = x
                .images
                .as_ref()
                .ok_or_else(|| PolicyError::Observation("the model needs camera images".into()))?;
            let (_, v, c, h, wd) = img.dims5()?;
            let flat = siglip_normalize(&img.reshape((b * v, c, h, wd))?)?;
            let patches = proj.forward(&vit.forward(&flat)?)?; // [b*v, P, w]
            let p = patches.dims3()?.1;
            let w = self.cfg.model.width;
            let patches = patches
                .reshape((b, v, p, w))?
                .broadcast_add(&ve.reshape((1, v, 1, w))?)?
                .reshape((b, v * p, w))?;
            tokens.push(patches);
        }
        let refs: Vec<&Tensor> = tokens.iter().collect();
        Ok(Tensor::cat(&refs, 1)?)
    }

    /// The prompt tokens `text [u, L', width]` picked per sample by `index [b]`, followed by
    /// the observation tokens `[b, O, width]`, through the context blocks and the final norm:
    /// `(context [b, L' + O, width], mask [b, L' + O])`.
    fn encode_context(
        &self,
        observed: &Tensor,
        text: &Tensor,
        text_mask: &Tensor,
        index: &Tensor,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let (b, o, _) = observed.dims3()?;
        let text = text.index_select(index, 0)?;
        let text_mask = text_mask.index_select(index, 0)?;
        let mut ctx = Tensor::cat(&[&text, observed], 1)?;
        let ones = Tensor::ones((b, o), text_mask.dtype(), observed.device())?;
        let mask = Tensor::cat(&[&text_mask, &ones], 1)?;
        for blk in &self.context_blocks {
            ctx = blk.forward(&ctx, Some(&mask))?;
        }
        Ok((self.context_norm.forward(&ctx)?, mask))
    }

    /// Sinusoidal features of `c_noise = ln(sigma) / 4` (EDM's noise conditioning).
    /// Shape: `[b]` sigmas -> `[b, sigma_features]`.
    fn sigma_features(
        &self,
        sigmas: &[f64],
        device: &Device,
        dtype: DType,
    ) -> Result<Tensor, PolicyError> {
        let half = self.cfg.model.sigma_features / 2;
        let mut v = Vec::with_capacity(sigmas.len() * 2 * half);
        for &s in sigmas {
            let c = 0.25 * s.max(1e-12).ln();
            for k in 0..half {
                // Frequencies from 1 to 100, log-spaced.
                let f = (k as f64 / (half.max(2) - 1) as f64 * 100f64.ln()).exp();
                v.push((c * f).sin() as f32);
            }
            for k in 0..half {
                let f = (k as f64 / (half.max(2) - 1) as f64 * 100f64.ln()).exp();
                v.push((c * f).cos() as f32);
            }
        }
        Ok(Tensor::from_vec(v, (sigmas.len(), 2 * half), device)?.to_dtype(dtype)?)
    }

    /// The raw network output `F`. Shapes: `x: [b, H, A]`, `sigmas: b` values,
    /// `context: [b, T, width]`, `mask: [b, T]` -> `[b, K, H, A]` for `K = model.modes`. Action tokens: the projected
    /// noisy actions + step position + noise-level embedding (+ the masked mean of the context
    /// under `context_to_actions`), then the cross-attention head.
    fn raw(
        &self,
        x: &Tensor,
        sigmas: &[f64],
        context: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor, PolicyError> {
        let (b, h, _) = x.dims3()?;
        let emb = self
            .sigma_mlp
            .forward(&self.sigma_features(sigmas, x.device(), x.dtype())?)?;
        let pos = self.step_pos.narrow(0, 0, h)?.unsqueeze(0)?;
        let mut t = self
            .action_in
            .forward(x)?
            .broadcast_add(&pos)?
            .broadcast_add(&emb.reshape((b, 1, self.cfg.model.width))?)?;
        if self.cfg.model.context_to_actions {
            let pooled = valuerl_nn::text::masked_mean_pool(context, mask)?; // [b, width]
            t = t.broadcast_add(&pooled.unsqueeze(1)?)?;
        }
        for blk in &self.head {
            t = blk.forward(&t, context, None, Some(mask))?;
        }
        let out = self.action_out.forward(&self.head_norm.forward(&t)?)?; // [b, H, K A]
        let k = self.cfg.model.modes;
        Ok(out
            .reshape((b, h, k, self.action_dim))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// Logits of the action modes from the pooled context (under `model.quality_picks_mode`,
    /// from its last token, the pooled context of the quality prompt). Shapes:
    /// `context [b, T, width]`, `mask [b, T]` -> `[b, K]`; `None` with one mode.
    pub fn mode_logits(
        &self,
        context: &Tensor,
        mask: &Tensor,
    ) -> Result<Option<Tensor>, PolicyError> {
        match &self.mode_head {
            Some(head) => {
                let pooled = if self.cfg.quality_picks_mode() {
                    let t = context.dims3()?.1;
                    context.narrow(1, t - 1, 1)?.squeeze(1)?
                } else {
                    valuerl_nn::text::masked_mean_pool(context, mask)? // [b, width]
                };
                Ok(Some(head.forward(&pooled)?))
            }
            None => Ok(None),
        }
    }

    /// The clean-chunk estimate `x0_hat = f(x_sigma, sigma, s_t, c^a_t)` under the configured
    /// parameterisation, of mode `modes[i]` for sample `i` (all zero, or `None`, with one
    /// mode). Shapes: `x: [b, H, A]` (normalised actions plus noise), `sigmas: b` values,
    /// `context [b, T, width]`, `mask [b, T]` -> `[b, H, A]`.
    pub fn denoise(
        &self,
        x: &Tensor,
        sigmas: &[f64],
        context: &Tensor,
        mask: &Tensor,
        modes: Option<&[usize]>,
    ) -> Result<Tensor, PolicyError> {
        let all = self.denoise_modes(x, sigmas, context, mask)?;
        pick_modes(&all, modes)
    }

    /// Every mode's clean-chunk estimate. Shapes as [`ConsistencyNet::denoise`] ->
    /// `[b, K, H, A]`.
    pub fn denoise_modes(
        &self,
        x: &Tensor,
        sigmas: &[f64],
        context: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor, PolicyError> {
        let (b, _, _) = x.dims3()?;
        if sigmas.len() != b {
            return Err(PolicyError::config(
                "sigmas",
                format!("{} sigmas for a batch of {b}", sigmas.len()),
            ));
        }
        let k = &self.cfg.consistency;
        match k.parameterization {
            Parameterization::RawX0 => self.raw(x, sigmas, context, mask),
            Parameterization::Preconditioned => {
                let mut skip = Vec::with_capacity(b);
                let mut out = Vec::with_capacity(b);
                let mut cin = Vec::with_capacity(b);
                for &s in sigmas {
                    let (a, o, i) = precondition(s, k.sigma_min, k.sigma_data);
                    skip.push(a as f32);
                    out.push(o as f32);
                    cin.push(i as f32);
                }
                let col = |v: Vec<f32>| -> Result<Tensor, PolicyError> {
                    Ok(Tensor::from_vec(v, (b, 1, 1), x.device())?.to_dtype(x.dtype())?)
                };
                let f = self.raw(&x.broadcast_mul(&col(cin)?)?, sigmas, context, mask)?;
                let skip = x.broadcast_mul(&col(skip)?)?.unsqueeze(1)?; // [b, 1, H, A]
                Ok(skip.broadcast_add(&f.broadcast_mul(&col(out)?.unsqueeze(1)?)?)?)
            }
        }
    }
}

/// Sample `i`'s chunk of mode `modes[i]`: `all [b, K, H, A]` -> `[b, H, A]`; mode 0 of every
/// sample when `modes` is `None`. The selection is a product with a one-hot mask, so the
/// gradient reaches the picked mode only.
pub fn pick_modes(all: &Tensor, modes: Option<&[usize]>) -> Result<Tensor, PolicyError> {
    let (b, k, _, _) = all.dims4()?;
    if k == 1 {
        return Ok(all.squeeze(1)?);
    }
    let mut onehot = vec![0f32; b * k];
    for i in 0..b {
        let m = modes.and_then(|m| m.get(i)).copied().unwrap_or(0);
        if m >= k {
            return Err(PolicyError::config("modes", format!("mode {m} of {k}")));
        }
        onehot[i * k + m] = 1.0;
    }
    let w = Tensor::from_vec(onehot, (b, k, 1, 1), all.device())?.to_dtype(all.dtype())?;
    Ok(all.broadcast_mul(&w)?.sum(1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use valuerl_nn::ParamStore;

    fn small_cfg() -> PolicyConfig {
        let mut c = PolicyConfig::preset("tiny").unwrap();
        // One chunk (the paper's head); `action_modes_shapes_gradients_and_boundary` sets more.
        c.model.modes = 1;
        c.model.use_images = true;
        c.model.vit.image_size = 16;
        c.model.vit.patch = 8;
        c.model.vit.dim = 16;
        c.model.vit.heads = 2;
        c.model.vit.depth = 1;
        c.model.horizon = 4;
        c.model.n_action_steps = 2;
        c.model.pool_text = false;
        c
    }

    /// Every trainable parameter of `store` has a non-zero gradient in `grads`.
    fn assert_every_parameter_has_a_gradient(store: &ParamStore, grads: &valuerl_nn::GradStore) {
        for (name, var) in store.named_trainable() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let n = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "{name}: zero gradient");
        }
    }

    /// `max |a - b|` over every entry (`b` broadcast to `a`'s shape).
    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        a.broadcast_sub(b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    fn inputs(net: &ConsistencyNet, d: &Device) -> ContextInputs {
        let (ids, mask) = net
            .tokenize(&["go Quality: High", "go Quality: Low", "go"])
            .unwrap();
        let img: Vec<f32> = (0..2 * 2 * 3 * 16 * 16)
            .map(|i| (i % 7) as f32 / 7.0)
            .collect();
        ContextInputs {
            state: Tensor::from_vec(vec![0.1f32, -0.2, 0.3, 0.0, 0.5, -0.5], (2, 3), d).unwrap(),
            environment_state: Some(
                Tensor::from_vec(vec![1f32, 2.0, -1.0, 0.5], (2, 2), d).unwrap(),
            ),
            images: Some(Tensor::from_vec(img, (2, 2, 3, 16, 16), d).unwrap()),
            prompt_ids: ids,
            prompt_mask: mask,
            prompt_index: Tensor::from_vec(vec![0u32, 1], 2, d).unwrap(),
            instruction_index: Tensor::from_vec(vec![2u32, 2], 2, d).unwrap(),
        }
    }

    #[test]
    fn shapes_and_every_parameter_gets_a_gradient() {
        let d = Device::Cpu;
        let cfg = small_cfg();
        let mut store = ParamStore::new(3, &d);
        let net = ConsistencyNet::new(store.root(), &cfg, 5, 3, 2, 2).unwrap();
        let x = inputs(&net, &d);
        let (ctx, mask) = net.context(&x).unwrap();
        let l = x.prompt_ids.dims2().unwrap().1;
        // T = L text tokens + state + object state + 2 views x 4 patches.
        assert_eq!(ctx.dims(), &[2, l + 1 + 1 + 8, 64]);
        assert_eq!(mask.dims(), &[2, l + 10]);
        let noisy = Tensor::from_vec(
            (0..40).map(|i| (i as f32 * 0.37).sin()).collect(),
            (2, 4, 5),
            &d,
        )
        .unwrap();
        let x0 = net.denoise(&noisy, &[5.0, 0.5], &ctx, &mask, None).unwrap();
        assert_eq!(x0.dims(), &[2, 4, 5]);
        let loss = x0.sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        assert_every_parameter_has_a_gradient(&store, &grads);
    }

    #[test]
    fn action_modes_shapes_gradients_and_boundary() {
        let d = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.model.modes = 3;
        let mut store = ParamStore::new(3, &d);
        let net = ConsistencyNet::new(store.root(), &cfg, 5, 3, 2, 2).unwrap();
        let x = inputs(&net, &d);
        let (ctx, mask) = net.context(&x).unwrap();
        let noisy = Tensor::from_vec(
            (0..40).map(|i| (i as f32 * 0.37).sin()).collect(),
            (2, 4, 5),
            &d,
        )
        .unwrap();
        let all = net.denoise_modes(&noisy, &[5.0, 0.5], &ctx, &mask).unwrap();
        assert_eq!(all.dims(), &[2, 3, 4, 5]);
        // `denoise` picks each sample's mode out of `denoise_modes`.
        let picked = net
            .denoise(&noisy, &[5.0, 0.5], &ctx, &mask, Some(&[2, 0]))
            .unwrap();
        let pick = |i: usize, m: usize| all.get(i).unwrap().get(m).unwrap();
        let want = Tensor::stack(&[pick(0, 2), pick(1, 0)], 0).unwrap();
        let diff = (picked - want).unwrap().abs().unwrap().sum_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        assert!(net
            .denoise(&noisy, &[5.0, 0.5], &ctx, &mask, Some(&[3, 0]))
            .is_err());
        // The training loss (winner-take-all plus the mode classifier) reaches every parameter.
        let target = Tensor::zeros((2, 4, 5), DType::F32, &d).unwrap();
        let m = Tensor::ones((2, 4, 1), DType::F32, &d).unwrap();
        let (l_act, winners) = crate::train::winner_take_all(&all, &target, &m, 0.05).unwrap();
        let logits = net.mode_logits(&ctx, &mask).unwrap().unwrap();
        assert_eq!(logits.dims(), &[2, 3]);
        let ce = crate::train::mode_cross_entropy(&logits, &winners).unwrap();
        let grads = (l_act + ce).unwrap().backward().unwrap();
        assert_every_parameter_has_a_gradient(&store, &grads);
        // Every mode is the identity at sigma_min (the consistency boundary condition).
        let s = cfg.consistency.sigma_min;
        let at_min = net.denoise_modes(&noisy, &[s, s], &ctx, &mask).unwrap();
        let diff = max_abs_diff(&at_min, &noisy.unsqueeze(1).unwrap());
        assert!(diff < 1e-5, "f(x, sigma_min) != x: {diff}");
        // One mode has no mode head.
        let one =
            ConsistencyNet::new(ParamStore::new(3, &d).root(), &small_cfg(), 5, 3, 2, 2).unwrap();
        let (c1, m1) = one.context(&inputs(&one, &d)).unwrap();
        assert!(one.mode_logits(&c1, &m1).unwrap().is_none());
    }

    /// Under `model.quality_picks_mode` the candidates read the bare instruction and only the
    /// mode classifier reads the quality: two samples with the same observation and different
    /// prompts get the same candidates and different mode logits; every parameter still gets
    /// a gradient; with a sample's prompt equal to its instruction (BC) the network computes
    /// what it computes without the option.
    #[test]
    fn quality_picks_mode_conditions_only_the_mode_classifier() {
        let d = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.model.modes = 3;
        cfg.model.quality_picks_mode = true;
        let mut store = ParamStore::new(4, &d);
        let net = ConsistencyNet::new(store.root(), &cfg, 5, 3, 2, 2).unwrap();
        let mut x = inputs(&net, &d);
        // The same observation twice, under "go Quality: High" and "go Quality: Low".
        fn same(t: &Tensor) -> Tensor {
            Tensor::cat(&[&t.narrow(0, 0, 1).unwrap(); 2], 0).unwrap()
        }
        x.state = same(&x.state);
        x.environment_state = x.environment_state.as_ref().map(same);
        x.images = x.images.as_ref().map(same);
        let (ctx, mask) = net.context(&x).unwrap();
        let t_plain = {
            let mut plain = cfg.clone();
            plain.model.quality_picks_mode = false;
            let p = ConsistencyNet::new(ParamStore::new(4, &d).root(), &plain, 5, 3, 2, 2).unwrap();
            p.context(&x).unwrap().0.dims3().unwrap().1
        };
        assert_eq!(ctx.dims3().unwrap().1, t_plain + 1, "one mode token more");
        let last = mask.narrow(1, t_plain, 1).unwrap().sum_all().unwrap();
        assert_eq!(
            last.to_scalar::<f32>().unwrap(),
            0.0,
            "the mode token is masked"
        );
        let noisy = Tensor::from_vec(
            (0..20).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>(),
            (1, 4, 5),
            &d,
        )
        .unwrap();
        let noisy = Tensor::cat(&[&noisy, &noisy], 0).unwrap();
        let all = net.denoise_modes(&noisy, &[5.0, 5.0], &ctx, &mask).unwrap();
        let gap = max_abs_diff(&all.get(0).unwrap(), &all.get(1).unwrap());
        assert!(gap < 1e-6, "the candidates read the quality: {gap}");
        let logits = net.mode_logits(&ctx, &mask).unwrap().unwrap();
        let gap = max_abs_diff(&logits.get(0).unwrap(), &logits.get(1).unwrap());
        assert!(gap > 1e-4, "the mode classifier ignores the quality: {gap}");
        // The training loss reaches every parameter.
        let target = Tensor::zeros((2, 4, 5), DType::F32, &d).unwrap();
        let m = Tensor::ones((2, 4, 1), DType::F32, &d).unwrap();
        let (l_act, winners) = crate::train::winner_take_all(&all, &target, &m, 0.05).unwrap();
        let ce = crate::train::mode_cross_entropy(&logits, &winners).unwrap();
        let grads = (l_act + ce).unwrap().backward().unwrap();
        assert_every_parameter_has_a_gradient(&store, &grads);
        // BC's prompt has no quality: the option leaves its network exactly as it is.
        let mut bc = cfg.clone();
        bc.variant = crate::config::Variant::Bc;
        let mut bc_plain = bc.clone();
        bc_plain.model.quality_picks_mode = false;
        let with = ConsistencyNet::new(ParamStore::new(4, &d).root(), &bc, 5, 3, 2, 2).unwrap();
        let without =
            ConsistencyNet::new(ParamStore::new(4, &d).root(), &bc_plain, 5, 3, 2, 2).unwrap();
        x.prompt_index = x.instruction_index.clone();
        let (c1, m1) = with.context(&x).unwrap();
        let (c0, m0) = without.context(&x).unwrap();
        assert_eq!(c1.dims(), c0.dims());
        assert_eq!(max_abs_diff(&c1, &c0), 0.0, "BC's context moved");
        let l1 = with.mode_logits(&c1, &m1).unwrap().unwrap();
        let l0 = without.mode_logits(&c0, &m0).unwrap().unwrap();
        assert_eq!(max_abs_diff(&l1, &l0), 0.0, "BC's mode logits moved");
        // One mode has no choice for the quality to make: the option is off.
        let mut one = cfg.clone();
        one.model.modes = 1;
        assert!(cfg.quality_picks_mode() && !one.quality_picks_mode() && !bc.quality_picks_mode());
    }

    /// A four-mode network of [`small_cfg`] (weights seed 5) and the context of [`inputs`].
    fn four_mode_net() -> (ConsistencyNet, Tensor, Tensor) {
        let d = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.model.modes = 4;
        let net = ConsistencyNet::new(ParamStore::new(5, &d).root(), &cfg, 5, 3, 2, 2).unwrap();
        let (ctx, mask) = net.context(&inputs(&net, &d)).unwrap();
        (net, ctx, mask)
    }

    #[test]
    fn mode_choice_argmax_takes_the_most_probable_mode_without_a_draw() {
        use crate::policy::{sample_modes, ModeChoice};
        use rand::Rng;
        let (net, ctx, mask) = four_mode_net();
        let logits = net.mode_logits(&ctx, &mask).unwrap().unwrap();
        let want: Vec<usize> = logits
            .to_vec2::<f32>()
            .unwrap()
            .iter()
            .map(|r| (0..r.len()).max_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap())
            .collect();
        let mut rng = valuerl_nn::named_rng(7, "test");
        let untouched = rng.clone().gen::<u64>();
        let got = sample_modes(&net, &ctx, &mask, ModeChoice::Argmax, &mut rng).unwrap();
        assert_eq!(got, Some(want));
        assert_eq!(rng.gen::<u64>(), untouched, "argmax drew from the noise");
        // Sampling draws, and every drawn mode is in range.
        let drawn = sample_modes(&net, &ctx, &mask, ModeChoice::Sample, &mut rng)
            .unwrap()
            .unwrap();
        assert!(drawn.iter().all(|&m| m < 4));
        assert_eq!("argmax".parse::<ModeChoice>().unwrap(), ModeChoice::Argmax);
        assert!("best".parse::<ModeChoice>().is_err());
    }

    /// Guidance with several action modes draws one mode per sample from the guided logits
    /// `l_u + w (l_c - l_u)` and denoises both prompts' chunks under it from the same noise;
    /// `w = 0` is the unconditional context's own sample.
    #[test]
    fn guidance_extrapolates_along_one_mode() {
        use crate::policy::{
            denoise_chunk, guided_chunk, modes_from_logits, sample_chunk, ModeChoice, Sampler,
        };
        let (net, cc, mc) = four_mode_net();
        let cu = (&cc * -0.7).unwrap();
        let sampler = Sampler::Consistency { steps: 1 };
        let choice = ModeChoice::Sample;
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let rng = || valuerl_nn::named_rng(11, "guidance");
        let w = 2.5;
        let got = guided_chunk(
            &net,
            [(&cc, &mc), (&cu, &mc)],
            w,
            sampler,
            choice,
            &mut rng(),
        )
        .unwrap();
        // The same draws by hand: the mode from the guided logits, then one noise for both.
        let lc = net.mode_logits(&cc, &mc).unwrap().unwrap();
        let lu = net.mode_logits(&cu, &mc).unwrap().unwrap();
        let mut r = rng();
        let guided = (&lu + ((&lc - &lu).unwrap() * w).unwrap()).unwrap();
        let modes = modes_from_logits(&guided, choice, &mut r).unwrap();
        let mut same = r.clone();
        let xc = flat(&denoise_chunk(&net, &cc, &mc, sampler, Some(&modes), &mut r).unwrap());
        let xu = flat(&denoise_chunk(&net, &cu, &mc, sampler, Some(&modes), &mut same).unwrap());
        for ((g, c), u) in flat(&got).iter().zip(&xc).zip(&xu) {
            assert!(
                (g - (u + w as f32 * (c - u))).abs() < 1e-4,
                "{g} vs {u} + w ({c} - {u})"
            );
        }
        // w = 0: the unconditional context's own sample, mode and noise alike.
        let zero = guided_chunk(
            &net,
            [(&cc, &mc), (&cu, &mc)],
            0.0,
            sampler,
            choice,
            &mut rng(),
        )
        .unwrap();
        let plain = sample_chunk(&net, &cu, &mc, sampler, choice, &mut rng()).unwrap();
        assert_eq!(flat(&zero), flat(&plain));
    }

    #[test]
    fn preconditioning_is_the_identity_at_sigma_min() {
        let d = Device::Cpu;
        let cfg = small_cfg();
        let mut store = ParamStore::new(3, &d);
        let net = ConsistencyNet::new(store.root(), &cfg, 5, 3, 2, 2).unwrap();
        let x = inputs(&net, &d);
        let (ctx, mask) = net.context(&x).unwrap();
        let noisy =
            Tensor::from_vec((0..40).map(|i| i as f32 * 0.1).collect(), (2, 4, 5), &d).unwrap();
        let s = cfg.consistency.sigma_min;
        let x0 = net.denoise(&noisy, &[s, s], &ctx, &mask, None).unwrap();
        let m = max_abs_diff(&x0, &noisy);
        assert!(m < 1e-5, "f(x, sigma_min) != x: {m}");
    }

    #[test]
    fn finite_difference_check_of_the_action_head() {
        // d loss / d action_out.bias[0] by autograd against a central difference (f64).
        let d = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.model.use_images = false;
        let mut store = ParamStore::with_dtype(3, &d, valuerl_nn::DType::F64).unwrap();
        let net = ConsistencyNet::new(store.root(), &cfg, 5, 3, 2, 0).unwrap();
        let mut x = inputs(&net, &d);
        x.images = None;
        let to64 = |t: &Tensor| t.to_dtype(valuerl_nn::DType::F64).unwrap();
        x.state = to64(&x.state);
        x.environment_state = x.environment_state.as_ref().map(to64);
        x.prompt_mask = to64(&x.prompt_mask);
        let noisy = to64(
            &Tensor::from_vec(
                (0..40).map(|i| (i as f32 * 0.37).sin()).collect(),
                (2, 4, 5),
                &d,
            )
            .unwrap(),
        );
        let loss_of = |net: &ConsistencyNet| -> Tensor {
            let (ctx, mask) = net.context(&x).unwrap();
            net.denoise(&noisy, &[3.0, 0.7], &ctx, &mask, None)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let name = "state_proj.weight";
        let var = store.get(name).unwrap().clone();
        let g = loss_of(&net).backward().unwrap();
        let analytic = g
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0];
        let w0 = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let h = 1e-5;
        let eval_at = |delta: f64| {
            let mut w = w0.clone();
            w[0] += delta;
            store
                .set(name, &Tensor::from_vec(w, var.dims(), &d).unwrap())
                .unwrap();
            loss_of(&net).to_scalar::<f64>().unwrap()
        };
        let numeric = (eval_at(h) - eval_at(-h)) / (2.0 * h);
        assert!(
            (analytic - numeric).abs() < 1e-5 * (1.0 + numeric.abs()),
            "{analytic} vs {numeric}"
        );
    }
}
