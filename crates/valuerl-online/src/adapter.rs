//! The gated residual adapter `h_phi` (paper §3.3, equations for `(r~_t, g~_t) = h_phi(c^a_t,
//! s_t, x^base_t)`, `r_t = r_max tanh(r~_t)`, `g_t = sigmoid(g~_t)` and
//! `x^adapt_t = x^base_t + g_t ⊙ r_t`; appendix C.3).
//!
//! Tokens, all of width [`AdapterConfig::width`]:
//! 1. the base policy's action context `c^a_t [b, T, Wc]` projected to the width and
//!    compressed by a Perceiver resampler into [`AdapterConfig::latents`] tokens (the
//!    context mask is honoured as a key mask, so padding tokens are never attended to);
//! 2. one robot-state token `Linear(s_t)`;
//! 3. one token per action step `Linear(x^base_t[k]) + step_pos[k]`, `k = 0..H`.
//!
//! The concatenation `[latents, state, H action tokens]` goes through
//! [`AdapterConfig::layers`] pre-norm transformer blocks; the action-step tokens are read
//! through a final layer norm by two heads: the residual head `Linear(width -> A)` and the
//! gate head `Linear(width -> 1)`. The residual head (weight and bias) and the gate head's
//! weight are zero-initialised and the gate bias starts at [`AdapterConfig::gate_bias`], so
//! at initialisation `r = 0`, `g = sigmoid(gate_bias)` for every input and the adapted chunk
//! equals the base chunk bit for bit (appendix C.3: "zero-initialized so that ... it behaves
//! as a near-identity correction").
//!
//! Every input is detached: the base policy is frozen (§3.3), so no gradient flows back into
//! whatever produced the context or the base chunk.

use serde::{Deserialize, Serialize};
use valuerl_nn::{
    Activation, Init, LayerNorm, Linear, ParamBuilder, PerceiverConfig, PerceiverResampler,
    PerceiverVariant, Tensor, TransformerBlock,
};

use crate::error::OnlineError;

/// Architecture of the [`ResidualAdapter`] (§3.3, appendix C.3).
///
/// The paper gives no sizes; the released reference code uses 32 Perceiver queries and one
/// transformer layer of width 512 with 8 heads (the `reference-code` preset). The defaults
/// (the `paper` preset) keep that shape scaled down for a CPU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdapterConfig {
    /// Number of Perceiver queries, i.e. latent context tokens (default 8; release 32).
    pub latents: usize,
    /// Width of every adapter token (default 64; release 512).
    pub width: usize,
    /// Attention heads of the Perceiver and the transformer; must divide `width`
    /// (default 2; release 8).
    pub heads: usize,
    /// Transformer layers over `[latents, state, action steps]` (default 1, as the release).
    pub layers: usize,
    /// MLP hidden width as a multiple of `width`, in the Perceiver and the transformer
    /// (default 2.0).
    pub mlp_ratio: f64,
    /// Cross-attention layers of the Perceiver resampler (default 1).
    pub perceiver_depth: usize,
    /// Bound of the residual, `r = r_max tanh(r~)`, in normalised (z-scored) action units
    /// (default 0.15, the release's value).
    pub r_max: f64,
    /// Initial bias of the gate logit; the gate starts at `sigmoid(gate_bias)`
    /// (default -2.0, the release's value: gate ≈ 0.119).
    pub gate_bias: f64,
}

impl Default for AdapterConfig {
    fn default() -> Self {
        Self {
            latents: 8,
            width: 64,
            heads: 2,
            layers: 1,
            mlp_ratio: 2.0,
            perceiver_depth: 1,
            r_max: 0.15,
            gate_bias: -2.0,
        }
    }
}

impl AdapterConfig {
    /// Named presets: `paper` (the defaults, CPU-sized), `reference-code` (the release's
    /// sizes: 32 latents, width 512, 8 heads, one layer) and `tiny` (for tests: 4 latents,
    /// width 32, 2 heads).
    pub fn preset(name: &str) -> Result<Self, OnlineError> {
        let mut c = Self::default();
        match name {
            "paper" => {}
            "reference-code" => {
                c.latents = 32;
                c.width = 512;
                c.heads = 8;
            }
            "tiny" => {
                c.latents = 4;
                c.width = 32;
                c.heads = 2;
            }
            other => {
                return Err(OnlineError::config(
                    "preset",
                    format!(
                        "unknown adapter preset {other:?} (expected paper, reference-code or tiny)"
                    ),
                ))
            }
        }
        Ok(c)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), OnlineError> {
        let pos = |field: &str, v: usize| {
            if v == 0 {
                Err(OnlineError::config(field, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        pos("latents", self.latents)?;
        pos("width", self.width)?;
        pos("heads", self.heads)?;
        pos("layers", self.layers)?;
        pos("perceiver_depth", self.perceiver_depth)?;
        if !self.width.is_multiple_of(self.heads) {
            return Err(OnlineError::config(
                "heads",
                format!("{} heads do not divide width {}", self.heads, self.width),
            ));
        }
        if !(self.mlp_ratio.is_finite() && self.mlp_ratio > 0.0) {
            return Err(OnlineError::config(
                "mlp_ratio",
                format!("must be a positive number, got {}", self.mlp_ratio),
            ));
        }
        if !(self.r_max.is_finite() && self.r_max > 0.0) {
            return Err(OnlineError::config(
                "r_max",
                format!("must be a positive number, got {}", self.r_max),
            ));
        }
        if !self.gate_bias.is_finite() {
            return Err(OnlineError::config(
                "gate_bias",
                format!("must be finite, got {}", self.gate_bias),
            ));
        }
        Ok(())
    }

    fn mlp_hidden(&self) -> usize {
        ((self.width as f64) * self.mlp_ratio).round().max(1.0) as usize
    }
}

/// What [`ResidualAdapter::forward`] returns for a batch of `b` chunks of `H` steps of
/// `A`-dimensional actions (§3.3).
#[derive(Debug, Clone)]
pub struct AdapterOutput {
    /// The bounded residual `r = r_max tanh(r~)`, `[b, H, A]`.
    pub residual: Tensor,
    /// The gate logit `g~`, one per action step, `[b, H]`.
    pub gate_logit: Tensor,
    /// The gate `g = sigmoid(g~)`, `[b, H]`.
    pub gate: Tensor,
    /// The adapted chunk `x^adapt = x^base + g ⊙ r`, `[b, H, A]`.
    pub adapted: Tensor,
}

/// The gated residual adapter `h_phi`; see the module documentation.
///
/// Parameter names (under the builder's prefix): `context_proj`, `perceiver.*`,
/// `state_proj`, `action_in`, `step_pos`, `blocks.{i}.*`, `out_norm`, `residual_head`,
/// `gate_head.weight`, `gate_head.bias`.
#[derive(Debug, Clone)]
pub struct ResidualAdapter {
    cfg: AdapterConfig,
    context_width: usize,
    state_dim: usize,
    action_dim: usize,
    horizon: usize,
    context_proj: Linear,
    perceiver: PerceiverResampler,
    state_proj: Linear,
    action_in: Linear,
    step_pos: Tensor,
    blocks: Vec<TransformerBlock>,
    out_norm: LayerNorm,
    residual_head: Linear,
    gate_head: Linear,
    gate_bias: Tensor,
}

impl ResidualAdapter {
    /// Registers the adapter's parameters under `pb` (seeded by the store, never by
    /// candle's RNG) for a base policy whose context tokens have width `context_width`,
    /// with `state_dim`-d robot state and chunks of `horizon` steps of `action_dim`-d
    /// actions.
    pub fn new(
        mut pb: ParamBuilder<'_>,
        cfg: &AdapterConfig,
        context_width: usize,
        state_dim: usize,
        action_dim: usize,
        horizon: usize,
    ) -> Result<Self, OnlineError> {
        cfg.validate()?;
        for (field, v) in [
            ("context_width", context_width),
            ("state_dim", state_dim),
            ("action_dim", action_dim),
            ("horizon", horizon),
        ] {
            if v == 0 {
                return Err(OnlineError::config(field, "must be at least 1"));
            }
        }
        let w = cfg.width;
        let hidden = cfg.mlp_hidden();
        let act = Activation::GeluTanh;
        let pcfg = PerceiverConfig {
            num_queries: cfg.latents,
            dim: w,
            heads: cfg.heads,
            depth: cfg.perceiver_depth,
            mlp_ratio: cfg.mlp_ratio,
            activation: act,
            variant: PerceiverVariant::Full,
        };
        let context_proj = Linear::new(pb.pp("context_proj"), context_width, w)?;
        let perceiver = PerceiverResampler::new(pb.pp("perceiver"), &pcfg)?;
        let state_proj = Linear::new(pb.pp("state_proj"), state_dim, w)?;
        let action_in = Linear::new(pb.pp("action_in"), action_dim, w)?;
        let step_pos = pb.var("step_pos", &[horizon, w], Init::Normal { std: 0.02 })?;
        let blocks = (0..cfg.layers)
            .map(|i| {
                TransformerBlock::new(pb.pp(&format!("blocks.{i}")), w, cfg.heads, hidden, act)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let out_norm = LayerNorm::new(pb.pp("out_norm"), w)?;
        // Zero-initialised output (appendix C.3): r~ = 0 exactly, g~ = gate_bias exactly.
        let residual_head =
            Linear::with_init(pb.pp("residual_head"), w, action_dim, Init::Zeros, true)?;
        let gate_head = Linear::with_init(pb.pp("gate_head"), w, 1, Init::Zeros, false)?;
        let gate_bias = pb
            .pp("gate_head")
            .var("bias", &[1], Init::Const(cfg.gate_bias as f32))?;
        Ok(Self {
            cfg: cfg.clone(),
            context_width,
            state_dim,
            action_dim,
            horizon,
            context_proj,
            perceiver,
            state_proj,
            action_in,
            step_pos,
            blocks,
            out_norm,
            residual_head,
            gate_head,
            gate_bias,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &AdapterConfig {
        &self.cfg
    }

    /// Width `Wc` of the context tokens the adapter expects.
    pub fn context_width(&self) -> usize {
        self.context_width
    }

    /// Dimension `S` of the robot state.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Dimension `A` of one action.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Steps `H` of an action chunk.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// `h_phi` followed by the bounding and gating of §3.3:
    /// `(r~, g~) = h_phi(c^a_t, s_t, x^base_t)`, `r = r_max tanh(r~)`, `g = sigmoid(g~)`,
    /// `x^adapt = x^base + g ⊙ r`.
    ///
    /// Shapes: `context: [b, T, Wc]` (the base policy's action context `c^a_t`),
    /// `context_mask: [b, T]` (1 = token, 0 = padding; any numeric dtype; `None` = every
    /// token is real), `state: [b, S]` (normalised robot state `s_t`),
    /// `base: [b, H, A]` (the frozen base policy's normalised chunk `x^base_t`) ->
    /// [`AdapterOutput`] with `residual [b, H, A]`, `gate_logit [b, H]`, `gate [b, H]`,
    /// `adapted [b, H, A]`.
    ///
    /// Inputs are detached and converted to the parameters' dtype. Padding context tokens
    /// are masked out of the Perceiver's cross-attention; a sample whose context is all
    /// padding attends uniformly to its padding tokens (finite, but meaningless), so callers
    /// should hand every sample at least one real token.
    pub fn forward(
        &self,
        context: &Tensor,
        context_mask: Option<&Tensor>,
        state: &Tensor,
        base: &Tensor,
    ) -> Result<AdapterOutput, OnlineError> {
        let (b, t) = match context.dims() {
            &[b, t, wc] if wc == self.context_width => (b, t),
            d => {
                return Err(OnlineError::shape(
                    "context",
                    format!("[b, T, Wc] with Wc = {}", self.context_width),
                    d,
                ))
            }
        };
        if let Some(m) = context_mask {
            if m.dims() != [b, t] {
                return Err(OnlineError::shape(
                    "context_mask",
                    format!("[b, T] = [{b}, {t}]"),
                    m.dims(),
                ));
            }
        }
        if state.dims() != [b, self.state_dim] {
            return Err(OnlineError::shape(
                "state",
                format!("[b, S] = [{b}, {}]", self.state_dim),
                state.dims(),
            ));
        }
        let (h, a) = (self.horizon, self.action_dim);
        if base.dims() != [b, h, a] {
            return Err(OnlineError::shape(
                "base",
                format!("[b, H, A] = [{b}, {h}, {a}]"),
                base.dims(),
            ));
        }
        let dtype = self.step_pos.dtype();
        let context = context.detach().to_dtype(dtype)?;
        let mask = match context_mask {
            Some(m) => Some(m.detach().to_dtype(dtype)?),
            None => None,
        };
        let state = state.detach().to_dtype(dtype)?;
        let base = base.detach().to_dtype(dtype)?;

        let ctx = self.context_proj.forward(&context)?; // [b, T, W]
        let latents = self.perceiver.forward(&ctx, mask.as_ref())?; // [b, L, W]
        let state_tok = self.state_proj.forward(&state)?.unsqueeze(1)?; // [b, 1, W]
        let action_tok = self
            .action_in
            .forward(&base)?
            .broadcast_add(&self.step_pos.unsqueeze(0)?)?; // [b, H, W]
        let mut x = Tensor::cat(&[&latents, &state_tok, &action_tok], 1)?; // [b, L + 1 + H, W]
        for blk in &self.blocks {
            x = blk.forward(&x, None)?;
        }
        let steps = x.narrow(1, self.cfg.latents + 1, h)?; // [b, H, W]
        let steps = self.out_norm.forward(&steps)?;
        let r_tilde = self.residual_head.forward(&steps)?; // [b, H, A]
        let gate_logit = self
            .gate_head
            .forward(&steps)?
            .broadcast_add(&self.gate_bias)?
            .squeeze(2)?; // [b, H]
        let residual = (r_tilde.tanh()? * self.cfg.r_max)?;
        let gate = sigmoid(&gate_logit)?;
        let adapted = (&base + residual.broadcast_mul(&gate.unsqueeze(2)?)?)?;
        Ok(AdapterOutput {
            residual,
            gate_logit,
            gate,
            adapted,
        })
    }
}

/// The logistic sigmoid `1 / (1 + exp(-x)) = (1 + tanh(x / 2)) / 2`, computed in the tanh
/// form: composed from primitive ops with a backward pass, and unlike `1 / (1 + exp(-x))`
/// its gradient stays finite for logits of any size (no `exp` overflow).
///
/// Shape: `x: [..]` -> `[..]`.
pub fn sigmoid(x: &Tensor) -> Result<Tensor, OnlineError> {
    Ok(((x * 0.5)?.tanh()? + 1.0)?.affine(0.5, 0.0)?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use valuerl_nn::{named_rng, normal_tensor, DType, Device, ParamStore, Var};

    fn randn(seed: u64, name: &str, shape: &[usize]) -> Tensor {
        normal_tensor(&mut named_rng(seed, name), shape, &Device::Cpu, DType::F32).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect()
    }

    fn tiny(store: &mut ParamStore) -> ResidualAdapter {
        let cfg = AdapterConfig::preset("tiny").unwrap();
        ResidualAdapter::new(store.root(), &cfg, 12, 3, 2, 4).unwrap()
    }

    #[test]
    fn presets_validate_round_trip_and_unknown_names_are_errors() {
        for p in ["paper", "reference-code", "tiny"] {
            let c = AdapterConfig::preset(p).unwrap();
            c.validate().unwrap();
            let s = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<AdapterConfig>(&s).unwrap(), c);
        }
        assert_eq!(
            AdapterConfig::preset("paper").unwrap(),
            AdapterConfig::default()
        );
        let r = AdapterConfig::preset("reference-code").unwrap();
        assert_eq!((r.latents, r.width, r.heads, r.layers), (32, 512, 8, 1));
        let e = AdapterConfig::preset("huge").unwrap_err().to_string();
        assert!(e.contains("\"huge\"") && e.contains("preset"), "{e}");
        // Missing fields take the defaults; unknown fields are refused.
        let c: AdapterConfig = serde_json::from_str(r#"{"width": 32}"#).unwrap();
        assert_eq!(c.latents, 8);
        assert!(serde_json::from_str::<AdapterConfig>(r#"{"widht": 32}"#).is_err());
    }

    #[test]
    fn validate_names_the_bad_field() {
        let check = |c: AdapterConfig, field: &str| {
            let e = c.validate().unwrap_err();
            assert!(
                matches!(&e, OnlineError::Config { field: f, .. } if f == field),
                "{e}"
            );
        };
        let d = AdapterConfig::default;
        check(AdapterConfig { heads: 3, ..d() }, "heads");
        check(AdapterConfig { latents: 0, ..d() }, "latents");
        check(AdapterConfig { layers: 0, ..d() }, "layers");
        check(AdapterConfig { r_max: 0.0, ..d() }, "r_max");
        check(
            AdapterConfig {
                r_max: f64::NAN,
                ..d()
            },
            "r_max",
        );
        check(
            AdapterConfig {
                gate_bias: f64::INFINITY,
                ..d()
            },
            "gate_bias",
        );
        check(
            AdapterConfig {
                mlp_ratio: -1.0,
                ..d()
            },
            "mlp_ratio",
        );
        let mut s = ParamStore::new(0, &Device::Cpu);
        assert!(ResidualAdapter::new(s.root(), &d(), 8, 0, 2, 4).is_err());
    }

    #[test]
    fn zero_initialised_adapter_is_exactly_the_identity_and_gate_is_sigmoid_bias() {
        let mut store = ParamStore::new(11, &Device::Cpu);
        let net = tiny(&mut store);
        for seed in 0..3u64 {
            let ctx = randn(seed, "ctx", &[3, 5, 12]);
            let mask = Tensor::new(
                &[
                    [1f32, 1., 1., 0., 0.],
                    [1., 1., 1., 1., 1.],
                    [1., 0., 0., 0., 0.],
                ],
                &Device::Cpu,
            )
            .unwrap();
            let state = randn(seed, "state", &[3, 3]);
            let base = (randn(seed, "base", &[3, 4, 2]) * 3.0).unwrap();
            let out = net.forward(&ctx, Some(&mask), &state, &base).unwrap();
            assert_eq!(out.adapted.dims(), &[3, 4, 2]);
            assert_eq!(out.residual.dims(), &[3, 4, 2]);
            assert_eq!(out.gate.dims(), &[3, 4]);
            assert_eq!(out.gate_logit.dims(), &[3, 4]);
            assert_eq!(bits(&out.adapted), bits(&base), "adapted != base at init");
            assert!(bits(&out.residual).iter().all(|&b| b & 0x7fff_ffff == 0));
            // sigmoid(-2) = 1 / (1 + e^2) = 0.11920292202211755 (by hand).
            let g: Vec<f32> = out.gate.flatten_all().unwrap().to_vec1().unwrap();
            assert!(g.iter().all(|&x| (x - 0.119_202_92).abs() < 1e-6), "{g:?}");
            let gl: Vec<f32> = out.gate_logit.flatten_all().unwrap().to_vec1().unwrap();
            assert!(gl.iter().all(|&x| x == -2.0));
        }
    }

    #[test]
    fn residual_stays_within_r_max_for_huge_pre_activations() {
        let mut store = ParamStore::new(5, &Device::Cpu);
        let net = tiny(&mut store);
        store
            .set(
                "residual_head.weight",
                &(randn(1, "w", &[2, 32]) * 1e4).unwrap(),
            )
            .unwrap();
        store
            .set(
                "residual_head.bias",
                &Tensor::new(&[1e6f32, -1e6], &Device::Cpu).unwrap(),
            )
            .unwrap();
        store
            .set(
                "gate_head.bias",
                &Tensor::new(&[1e4f32], &Device::Cpu).unwrap(),
            )
            .unwrap();
        let ctx = (randn(2, "ctx", &[4, 3, 12]) * 100.0).unwrap();
        let state = (randn(2, "state", &[4, 3]) * 100.0).unwrap();
        let base = randn(2, "base", &[4, 4, 2]);
        let out = net.forward(&ctx, None, &state, &base).unwrap();
        let r: Vec<f32> = out.residual.flatten_all().unwrap().to_vec1().unwrap();
        let r_max = 0.15f32;
        assert!(r.iter().all(|x| x.is_finite() && x.abs() <= r_max), "{r:?}");
        // The bias saturates the tanh: both signs reach the bound.
        assert!(r.contains(&r_max) && r.contains(&-r_max));
        let g: Vec<f32> = out.gate.flatten_all().unwrap().to_vec1().unwrap();
        assert!(g.iter().all(|&x| (0.0..=1.0).contains(&x)));
        // The applied correction g ⊙ r is bounded exactly; adapted - base only up to the
        // rounding of the addition to base.
        let gr = out
            .residual
            .broadcast_mul(&out.gate.unsqueeze(2).unwrap())
            .unwrap();
        let m: f32 = gr.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(m <= r_max, "{m}");
        let d = (out.adapted - &base).unwrap().abs().unwrap();
        let m: f32 = d.max_all().unwrap().to_scalar().unwrap();
        assert!(m <= r_max + 1e-6, "{m}");
    }

    #[test]
    fn tanh_and_sigmoid_have_finite_correct_gradients() {
        let d = Device::Cpu;
        let xs = [-100.0f64, -3.0, -0.5, 0.0, 0.7, 4.0, 100.0];
        let x = Var::new(&xs, &d).unwrap();
        // candle's tanh has a backward pass: d tanh / dx = 1 - tanh^2.
        let g = x
            .as_tensor()
            .tanh()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gt: Vec<f64> = g.get(x.as_tensor()).unwrap().to_vec1().unwrap();
        // sigmoid' = s (1 - s), finite even at |x| = 100.
        let s = sigmoid(x.as_tensor()).unwrap();
        let sv: Vec<f64> = s.to_vec1().unwrap();
        let g = s.sum_all().unwrap().backward().unwrap();
        let gs: Vec<f64> = g.get(x.as_tensor()).unwrap().to_vec1().unwrap();
        for (k, &v) in xs.iter().enumerate() {
            let th = v.tanh();
            assert!((gt[k] - (1.0 - th * th)).abs() < 1e-12, "tanh' at {v}");
            let want = 1.0 / (1.0 + (-v).exp());
            assert!((sv[k] - want).abs() < 1e-12, "sigmoid({v})");
            assert!(gs[k].is_finite() && (gs[k] - want * (1.0 - want)).abs() < 1e-12);
        }
    }

    #[test]
    fn padded_context_tokens_do_not_change_the_output() {
        let mut store = ParamStore::new(9, &Device::Cpu);
        let net = tiny(&mut store);
        store
            .set("residual_head.weight", &randn(3, "w", &[2, 32]))
            .unwrap();
        store
            .set("gate_head.weight", &randn(3, "g", &[1, 32]))
            .unwrap();
        let ctx = randn(4, "ctx", &[2, 5, 12]);
        let mask = Tensor::new(
            &[[1f32, 1., 1., 0., 0.], [1., 1., 0., 0., 0.]],
            &Device::Cpu,
        )
        .unwrap();
        let junk = (randn(5, "junk", &[2, 2, 12]) * 50.0).unwrap();
        let ctx2 = ctx.slice_assign(&[0..2, 3..5, 0..12], &junk).unwrap();
        let state = randn(4, "state", &[2, 3]);
        let base = randn(4, "base", &[2, 4, 2]);
        let a = net.forward(&ctx, Some(&mask), &state, &base).unwrap();
        let b = net.forward(&ctx2, Some(&mask), &state, &base).unwrap();
        let d: f32 = (a.adapted - &b.adapted)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-6, "{d}");
        // Without the mask the padding does matter (the test has teeth).
        let c = net.forward(&ctx2, None, &state, &base).unwrap();
        let d: f32 = (c.adapted - &b.adapted)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d > 1e-4, "{d}");
    }

    #[test]
    fn bad_shapes_are_errors_not_panics() {
        let mut store = ParamStore::new(0, &Device::Cpu);
        let net = tiny(&mut store);
        let ctx = randn(0, "c", &[2, 5, 12]);
        let mask = Tensor::ones((2, 5), DType::F32, &Device::Cpu).unwrap();
        let state = randn(0, "s", &[2, 3]);
        let base = randn(0, "b", &[2, 4, 2]);
        assert!(net.forward(&ctx, Some(&mask), &state, &base).is_ok());
        let name = |r: Result<AdapterOutput, OnlineError>| match r {
            Err(OnlineError::Shape { name, .. }) => name,
            other => panic!("expected a shape error, got {other:?}"),
        };
        let wrong_ctx = randn(0, "c", &[2, 5, 11]);
        assert_eq!(
            name(net.forward(&wrong_ctx, None, &state, &base)),
            "context"
        );
        let wrong_mask = Tensor::ones((2, 4), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            name(net.forward(&ctx, Some(&wrong_mask), &state, &base)),
            "context_mask"
        );
        let wrong_state = randn(0, "s", &[3, 3]);
        assert_eq!(name(net.forward(&ctx, None, &wrong_state, &base)), "state");
        let wrong_base = randn(0, "b", &[2, 5, 2]);
        assert_eq!(name(net.forward(&ctx, None, &state, &wrong_base)), "base");
    }
}
