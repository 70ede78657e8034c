//! The adapter objective of §3.3:
//! `L_adapter = L_corr + lambda_keep L_keep + lambda_gate L_gate` with
//! `L_corr = E_{D_on+} ||x^adapt - x||^2` (toward the executed action),
//! `L_keep = E_{D_off} ||x^adapt - x^base||^2` and
//! `L_gate = E_{D_on+ ∪ D_off} CE(g, y^g)` (the gate opens on `D_on+`, stays closed on
//! `D_off`; appendix C.3: low-quality online samples `D_on-` never train the gate).
//!
//! Expectations are masked means over the real steps (`step_mask`) of the samples of the
//! term's categories; `||.||^2` is averaged over the action dimensions as well (element
//! MSE, as the release's `mse_loss`), so multiply by `A` for the paper's per-step squared
//! norm. A term whose categories have no real step in the batch is zero (no gradient).
//!
//! The `reference-code` preset reproduces the released code's loss (see the notes): gate
//! target 0.7 on online High, 0 on offline and on online non-High, weight 0.5; keep 0.1;
//! plus a zero-residual term `||r||^2` on offline samples (1.0) and a gate-sparsity term
//! `mean g` (0.1). The release's quality-weighted consistency term (0.02) is not
//! implemented: it needs the base policy's consistency loss on the adapted chunk, which
//! belongs with the policy, not with this module.

use serde::{Deserialize, Serialize};
use valuerl_nn::{DType, Tensor, D};

use crate::adapter::AdapterOutput;
use crate::error::OnlineError;

/// The category of a training sample (§3.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SampleKind {
    /// `D_on+`: an online sample whose action quality is High.
    OnlineHigh,
    /// `D_on-`: any other online sample (Medium or Low quality).
    OnlineOther,
    /// `D_off`: an offline demonstration sample.
    Offline,
}

/// Weights and gate targets of the adapter objective (§3.3).
///
/// The defaults are the `paper` preset. The paper names the terms but gives no weights:
/// `lambda_keep = 1.0` and `lambda_gate = 0.1` are our choice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdapterLossConfig {
    /// Weight of `L_corr = E_{D_on+} ||x^adapt - x||^2` (default 1.0; release 1.0).
    pub corr_weight: f64,
    /// `lambda_keep`, weight of `L_keep = E_{D_off} ||x^adapt - x^base||^2`
    /// (default 1.0, ours; release 0.1).
    pub keep_weight: f64,
    /// `lambda_gate`, weight of the gate cross-entropy (default 0.1, ours; release 0.5).
    pub gate_weight: f64,
    /// Gate target on `D_on+` (default 1.0: open; release 0.7).
    pub gate_target_online_high: f64,
    /// Gate target on `D_off` (default 0.0: closed; release 0.0).
    pub gate_target_offline: f64,
    /// Gate target on `D_on-`; `None` leaves those samples out of the gate loss
    /// (default `None`, the paper; release `Some(0.0)`).
    pub gate_target_online_other: Option<f64>,
    /// Weight of the zero-residual term `E_{D_off} ||r||^2` (default 0.0: not in the paper;
    /// release 1.0).
    pub zero_residual_weight: f64,
    /// Weight of the gate-sparsity term, the mean gate over every real step of every sample
    /// (default 0.0: not in the paper; release 0.1).
    pub gate_sparsity_weight: f64,
}

impl Default for AdapterLossConfig {
    fn default() -> Self {
        Self {
            corr_weight: 1.0,
            keep_weight: 1.0,
            gate_weight: 0.1,
            gate_target_online_high: 1.0,
            gate_target_offline: 0.0,
            gate_target_online_other: None,
            zero_residual_weight: 0.0,
            gate_sparsity_weight: 0.0,
        }
    }
}

impl AdapterLossConfig {
    /// Named presets: `paper` (the defaults) and `reference-code` (the released code's
    /// weights and targets, without its consistency term; see the module documentation).
    pub fn preset(name: &str) -> Result<Self, OnlineError> {
        match name {
            "paper" => Ok(Self::default()),
            "reference-code" => Ok(Self {
                corr_weight: 1.0,
                keep_weight: 0.1,
                gate_weight: 0.5,
                gate_target_online_high: 0.7,
                gate_target_offline: 0.0,
                gate_target_online_other: Some(0.0),
                zero_residual_weight: 1.0,
                gate_sparsity_weight: 0.1,
            }),
            other => Err(OnlineError::config(
                "preset",
                format!("unknown adapter-loss preset {other:?} (expected paper or reference-code)"),
            )),
        }
    }

    /// Checks every field: weights finite and non-negative, gate targets in `[0, 1]`.
    pub fn validate(&self) -> Result<(), OnlineError> {
        for (field, w) in [
            ("corr_weight", self.corr_weight),
            ("keep_weight", self.keep_weight),
            ("gate_weight", self.gate_weight),
            ("zero_residual_weight", self.zero_residual_weight),
            ("gate_sparsity_weight", self.gate_sparsity_weight),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(OnlineError::config(
                    field,
                    format!("must be a finite non-negative weight, got {w}"),
                ));
            }
        }
        let targets = [
            (
                "gate_target_online_high",
                Some(self.gate_target_online_high),
            ),
            ("gate_target_offline", Some(self.gate_target_offline)),
            ("gate_target_online_other", self.gate_target_online_other),
        ];
        for (field, t) in targets {
            if let Some(t) = t {
                if !(0.0..=1.0).contains(&t) {
                    return Err(OnlineError::config(
                        field,
                        format!("a gate target must lie in [0, 1], got {t}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The gate target `y^g` of a sample of `kind`, or `None` when the sample is not in the
/// gate loss (§3.3: `L_gate` runs over `D_on+ ∪ D_off`; the release adds `D_on-` at 0).
pub fn gate_target(kind: SampleKind, cfg: &AdapterLossConfig) -> Option<f64> {
    match kind {
        SampleKind::OnlineHigh => Some(cfg.gate_target_online_high),
        SampleKind::OnlineOther => cfg.gate_target_online_other,
        SampleKind::Offline => Some(cfg.gate_target_offline),
    }
}

/// The value of each term of one [`adapter_loss`] call, for logging. Terms are unweighted
/// (`total` is the weighted sum); a term with no real step in the batch is 0.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LossParts {
    /// The weighted objective (the value of the returned scalar).
    pub total: f64,
    /// `L_corr` on `D_on+`.
    pub corr: f64,
    /// `L_keep` on `D_off`.
    pub keep: f64,
    /// The gate binary cross-entropy over the samples with a gate target.
    pub gate: f64,
    /// The zero-residual term `||r||^2` on `D_off`.
    pub zero_residual: f64,
    /// The mean gate over every real step (the sparsity term).
    pub gate_sparsity: f64,
    /// Real steps of `D_on+` samples in the batch.
    pub steps_online_high: usize,
    /// Real steps of `D_on-` samples in the batch.
    pub steps_online_other: usize,
    /// Real steps of `D_off` samples in the batch.
    pub steps_offline: usize,
    /// Mean gate over the real steps of `D_on+` samples (`None` if there are none).
    pub gate_mean_online_high: Option<f64>,
    /// Mean gate over the real steps of `D_on-` samples (`None` if there are none).
    pub gate_mean_online_other: Option<f64>,
    /// Mean gate over the real steps of `D_off` samples (`None` if there are none).
    pub gate_mean_offline: Option<f64>,
}

/// `softplus(x) = ln(1 + e^x) = max(x, 0) + ln(1 + e^{-|x|})`, composed from primitive ops
/// with a backward pass and stable for logits of any size.
///
/// Shape: `x: [..]` -> `[..]`.
pub fn softplus(x: &Tensor) -> Result<Tensor, OnlineError> {
    let tail = ((x.abs()?.neg()?.exp()? + 1.0)?).log()?;
    Ok((x.relu()? + tail)?)
}

/// Binary cross-entropy of `sigmoid(logit)` against `target`, from the logit:
/// `-y ln s - (1 - y) ln(1 - s) = softplus(z) - y z` (numerically stable).
///
/// Shapes: `logit: [..]`, `target: [..]` (same shape, values in `[0, 1]`) -> `[..]`.
pub fn bce_with_logits(logit: &Tensor, target: &Tensor) -> Result<Tensor, OnlineError> {
    Ok((softplus(logit)? - (logit * target)?)?)
}

fn scalar(t: &Tensor) -> Result<f64, OnlineError> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Masked mean of `x [b, H]` over `mask [b, H]` (0/1): `(sum_{mask = 1} x / sum(mask), count)`,
/// zero when the mask is empty. Masked-out entries are selected away rather than multiplied
/// by 0, so a non-finite value there cannot turn the mean into NaN.
fn masked_mean(x: &Tensor, mask: &Tensor) -> Result<(Tensor, usize), OnlineError> {
    let n = scalar(&mask.sum_all()?)?;
    if n <= 0.0 {
        return Ok((Tensor::zeros((), x.dtype(), x.device())?, 0));
    }
    let kept = mask.ne(0.0)?.where_cond(x, &x.zeros_like()?)?;
    let mean = (kept.sum_all()? / n)?;
    Ok((mean, n.round() as usize))
}

/// The adapter objective (§3.3): `corr_weight L_corr + lambda_keep L_keep +
/// lambda_gate L_gate` (+ the release's zero-residual and gate-sparsity terms when their
/// weights are non-zero); see the module documentation for the exact means.
///
/// Shapes: `out` from [`crate::ResidualAdapter::forward`] on `b` chunks of `H` steps of
/// `A`-d actions; `base: [b, H, A]` (the frozen base chunk `x^base`), `target: [b, H, A]`
/// (the executed chunk `x`; only used on `D_on+`), `kinds: [b]`, `step_mask: [b, H]`
/// (1 = real step, 0 = padding past the episode end; any numeric dtype) ->
/// (scalar `[]` loss, [`LossParts`]). `base`, `target` and `step_mask` are detached; the
/// values of `base` and `target` at padding steps are ignored (they may be anything).
pub fn adapter_loss(
    out: &AdapterOutput,
    base: &Tensor,
    target: &Tensor,
    kinds: &[SampleKind],
    step_mask: &Tensor,
    cfg: &AdapterLossConfig,
) -> Result<(Tensor, LossParts), OnlineError> {
    cfg.validate()?;
    let (b, h, a) = out.adapted.dims3()?;
    let chunk = format!("[b, H, A] = [{b}, {h}, {a}]");
    if base.dims() != [b, h, a] {
        return Err(OnlineError::shape("base", chunk, base.dims()));
    }
    if target.dims() != [b, h, a] {
        return Err(OnlineError::shape("target", chunk, target.dims()));
    }
    if step_mask.dims() != [b, h] {
        return Err(OnlineError::shape(
            "step_mask",
            format!("[b, H] = [{b}, {h}]"),
            step_mask.dims(),
        ));
    }
    if kinds.len() != b {
        return Err(OnlineError::shape(
            "kinds",
            format!("[b] = [{b}]"),
            &[kinds.len()],
        ));
    }
    let dtype = out.adapted.dtype();
    let device = out.adapted.device();
    let step_mask = step_mask.detach().to_dtype(dtype)?;
    // Padding steps of `base` / `target` may hold anything (even NaN): replace them by 0
    // before any arithmetic so that nothing non-finite reaches the loss or its gradient.
    let real = step_mask
        .ne(0.0)?
        .unsqueeze(2)?
        .broadcast_as((b, h, a))?
        .contiguous()?;
    let clean = |t: &Tensor| -> Result<Tensor, OnlineError> {
        let t = t.detach().to_dtype(dtype)?;
        Ok(real.where_cond(&t, &t.zeros_like()?)?)
    };
    let base = clean(base)?;
    let target = clean(target)?;
    // Per-sample 0/1 (or target) column [b, 1] times the step mask.
    let column = |v: Vec<f64>| -> Result<Tensor, OnlineError> {
        Ok(Tensor::from_vec(v, (b, 1), device)?.to_dtype(dtype)?)
    };
    let of_kind = |k: SampleKind| -> Result<Tensor, OnlineError> {
        let v = kinds.iter().map(|&x| f64::from(u8::from(x == k))).collect();
        Ok(column(v)?.broadcast_mul(&step_mask)?)
    };
    let m_high = of_kind(SampleKind::OnlineHigh)?;
    let m_other = of_kind(SampleKind::OnlineOther)?;
    let m_off = of_kind(SampleKind::Offline)?;
    let targets: Vec<Option<f64>> = kinds.iter().map(|&k| gate_target(k, cfg)).collect();
    let m_gate = column(
        targets
            .iter()
            .map(|t| f64::from(u8::from(t.is_some())))
            .collect(),
    )?
    .broadcast_mul(&step_mask)?;
    let y = column(targets.iter().map(|t| t.unwrap_or(0.0)).collect())?
        .broadcast_as((b, h))?
        .contiguous()?;

    // Per-step values [b, H].
    let corr_e = (&out.adapted - &target)?.sqr()?.mean(D::Minus1)?;
    let keep_e = (&out.adapted - &base)?.sqr()?.mean(D::Minus1)?;
    let zero_e = out.residual.sqr()?.mean(D::Minus1)?;
    let bce = bce_with_logits(&out.gate_logit, &y)?;

    let (corr, n_high) = masked_mean(&corr_e, &m_high)?;
    let (keep, n_off) = masked_mean(&keep_e, &m_off)?;
    let (zero, _) = masked_mean(&zero_e, &m_off)?;
    let (gate, _) = masked_mean(&bce, &m_gate)?;
    let (sparsity, _) = masked_mean(&out.gate, &step_mask)?;

    let mut total = Tensor::zeros((), dtype, device)?;
    for (w, term) in [
        (cfg.corr_weight, &corr),
        (cfg.keep_weight, &keep),
        (cfg.gate_weight, &gate),
        (cfg.zero_residual_weight, &zero),
        (cfg.gate_sparsity_weight, &sparsity),
    ] {
        if w != 0.0 {
            total = (total + (term * w)?)?;
        }
    }

    let gate_detached = out.gate.detach();
    let gate_mean = |m: &Tensor| -> Result<(Option<f64>, usize), OnlineError> {
        let (v, n) = masked_mean(&gate_detached, m)?;
        Ok((if n == 0 { None } else { Some(scalar(&v)?) }, n))
    };
    let (gate_mean_online_high, _) = gate_mean(&m_high)?;
    let (gate_mean_online_other, n_other) = gate_mean(&m_other)?;
    let (gate_mean_offline, _) = gate_mean(&m_off)?;
    let parts = LossParts {
        total: scalar(&total)?,
        corr: scalar(&corr)?,
        keep: scalar(&keep)?,
        gate: scalar(&gate)?,
        zero_residual: scalar(&zero)?,
        gate_sparsity: scalar(&sparsity)?,
        steps_online_high: n_high,
        steps_online_other: n_other,
        steps_offline: n_off,
        gate_mean_online_high,
        gate_mean_online_other,
        gate_mean_offline,
    };
    Ok((total, parts))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use valuerl_nn::{Device, Var};

    #[test]
    fn gate_targets_per_category_for_both_presets() {
        let p = AdapterLossConfig::preset("paper").unwrap();
        assert_eq!(p, AdapterLossConfig::default());
        assert_eq!(gate_target(SampleKind::OnlineHigh, &p), Some(1.0));
        assert_eq!(gate_target(SampleKind::OnlineOther, &p), None);
        assert_eq!(gate_target(SampleKind::Offline, &p), Some(0.0));
        let r = AdapterLossConfig::preset("reference-code").unwrap();
        assert_eq!(gate_target(SampleKind::OnlineHigh, &r), Some(0.7));
        assert_eq!(gate_target(SampleKind::OnlineOther, &r), Some(0.0));
        assert_eq!(gate_target(SampleKind::Offline, &r), Some(0.0));
        assert_eq!(
            (r.corr_weight, r.keep_weight, r.gate_weight),
            (1.0, 0.1, 0.5)
        );
        assert_eq!((r.zero_residual_weight, r.gate_sparsity_weight), (1.0, 0.1));
        let e = AdapterLossConfig::preset("dagger").unwrap_err().to_string();
        assert!(e.contains("\"dagger\"") && e.contains("preset"), "{e}");
    }

    #[test]
    fn config_validates_and_round_trips() {
        for p in ["paper", "reference-code"] {
            let c = AdapterLossConfig::preset(p).unwrap();
            c.validate().unwrap();
            let s = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<AdapterLossConfig>(&s).unwrap(), c);
        }
        let bad = AdapterLossConfig {
            gate_target_online_other: Some(1.5),
            ..AdapterLossConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(OnlineError::Config { field, .. }) if field == "gate_target_online_other"
        ));
        let bad = AdapterLossConfig {
            keep_weight: -1.0,
            ..AdapterLossConfig::default()
        };
        assert!(bad.validate().is_err());
        assert!(serde_json::from_str::<AdapterLossConfig>(r#"{"lambda_keep": 1}"#).is_err());
    }

    #[test]
    fn bce_from_logits_matches_hand_values_and_is_stable() {
        let d = Device::Cpu;
        // Hand values: BCE(z, y) = softplus(z) - y z.
        // z = 0, y = 1: ln 2 = 0.6931471805599453.
        // z = 2, y = 0.7: ln(1 + e^2) - 1.4 = 2.1269280110429727 - 1.4 = 0.7269280110429727.
        // z = -3, y = 0: ln(1 + e^-3) = 0.04858735157374196.
        // z = 800, y = 1: 800 - 800 = 0 (the naive form overflows); z = -800, y = 1: 800.
        let z = Var::new(&[0.0f64, 2.0, -3.0, 800.0, -800.0], &d).unwrap();
        let y = Tensor::new(&[1.0f64, 0.7, 0.0, 1.0, 1.0], &d).unwrap();
        let l = bce_with_logits(z.as_tensor(), &y).unwrap();
        let v: Vec<f64> = l.to_vec1().unwrap();
        let want = [
            std::f64::consts::LN_2,
            0.726_928_011_042_972_7,
            0.048_587_351_573_741_96,
            0.0,
            800.0,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{v:?}");
        }
        // d BCE / dz = sigmoid(z) - y, finite everywhere.
        let g = l.sum_all().unwrap().backward().unwrap();
        let gz: Vec<f64> = g.get(z.as_tensor()).unwrap().to_vec1().unwrap();
        for (k, (&zk, &yk)) in [0.0f64, 2.0, -3.0, 800.0, -800.0]
            .iter()
            .zip(&[1.0, 0.7, 0.0, 1.0, 1.0])
            .enumerate()
        {
            let s = 1.0 / (1.0 + (-zk).exp());
            assert!((gz[k] - (s - yk)).abs() < 1e-12, "{gz:?}");
        }
    }

    /// A hand-made output: b = 3 samples (OnlineHigh, OnlineOther, Offline), H = 2, A = 1.
    fn hand_output(d: &Device) -> (AdapterOutput, Tensor, Tensor) {
        let base = Tensor::new(&[[[0.0f64], [1.0]], [[2.0], [3.0]], [[4.0], [5.0]]], d).unwrap();
        let residual =
            Tensor::new(&[[[0.1f64], [0.1]], [[0.1], [0.1]], [[0.1], [-0.1]]], d).unwrap();
        let gate_logit = Tensor::new(&[[0.0f64, 0.0], [0.0, 0.0], [0.0, 0.0]], d).unwrap();
        let gate = sigmoid_ref(&gate_logit);
        let adapted =
            (&base + residual.broadcast_mul(&gate.unsqueeze(2).unwrap()).unwrap()).unwrap();
        let target = (&base + 1.0).unwrap();
        (
            AdapterOutput {
                residual,
                gate_logit,
                gate,
                adapted,
            },
            base,
            target,
        )
    }

    fn sigmoid_ref(t: &Tensor) -> Tensor {
        crate::adapter::sigmoid(t).unwrap()
    }

    #[test]
    fn loss_terms_match_hand_values_and_padding_is_ignored() {
        let d = Device::Cpu;
        let (out, base, target) = hand_output(&d);
        let kinds = [
            SampleKind::OnlineHigh,
            SampleKind::OnlineOther,
            SampleKind::Offline,
        ];
        let mask = Tensor::new(&[[1.0f64, 1.0], [1.0, 1.0], [1.0, 0.0]], &d).unwrap();
        let cfg = AdapterLossConfig::preset("reference-code").unwrap();
        let (loss, p) = adapter_loss(&out, &base, &target, &kinds, &mask, &cfg).unwrap();
        // g = 0.5 everywhere, so g r = ±0.05.
        // corr (OnlineHigh, 2 steps): (0.05 - 1)^2 = 0.9025.
        // keep (Offline, 1 real step): 0.05^2 = 0.0025; zero-residual: 0.1^2 = 0.01.
        // gate BCE at z = 0: ln 2 - 0 for every target; 2 + 2 + 1 steps in the gate loss.
        // sparsity: mean gate over 5 real steps = 0.5.
        let ln2 = std::f64::consts::LN_2;
        assert!((p.corr - 0.9025).abs() < 1e-12, "{p:?}");
        assert!((p.keep - 0.0025).abs() < 1e-12);
        assert!((p.zero_residual - 0.01).abs() < 1e-12);
        assert!((p.gate - ln2).abs() < 1e-12);
        assert!((p.gate_sparsity - 0.5).abs() < 1e-12);
        let want = 0.9025 + 0.1 * 0.0025 + 0.5 * ln2 + 0.01 + 0.1 * 0.5;
        assert!((p.total - want).abs() < 1e-12);
        assert!((loss.to_scalar::<f64>().unwrap() - want).abs() < 1e-12);
        assert_eq!(
            (p.steps_online_high, p.steps_online_other, p.steps_offline),
            (2, 2, 1)
        );
        assert_eq!(p.gate_mean_offline, Some(0.5));
        // The padded step (sample 2, step 1) has residual -0.1 there; making it huge changes
        // nothing.
        let mut out2 = out.clone();
        out2.residual = out
            .residual
            .slice_assign(
                &[2..3, 1..2, 0..1],
                &Tensor::new(&[[[50.0f64]]], &d).unwrap(),
            )
            .unwrap();
        let (_, p2) = adapter_loss(&out2, &base, &target, &kinds, &mask, &cfg).unwrap();
        assert_eq!(p2.zero_residual.to_bits(), p.zero_residual.to_bits());
        // Nor does a NaN in the base chunk or the target at a padded step.
        let nan = Tensor::new(&[[[f64::NAN]]], &d).unwrap();
        let base_nan = base.slice_assign(&[2..3, 1..2, 0..1], &nan).unwrap();
        let target_nan = target.slice_assign(&[2..3, 1..2, 0..1], &nan).unwrap();
        let (_, p3) = adapter_loss(&out, &base_nan, &target_nan, &kinds, &mask, &cfg).unwrap();
        assert_eq!(p3.total.to_bits(), p.total.to_bits());
        // The paper preset leaves OnlineOther out of the gate loss and has no extra terms.
        let paper = AdapterLossConfig::default();
        let (_, pp) = adapter_loss(&out, &base, &target, &kinds, &mask, &paper).unwrap();
        let want = 0.9025 + 0.0025 + 0.1 * ln2;
        assert!((pp.total - want).abs() < 1e-12, "{pp:?}");
    }

    #[test]
    fn empty_categories_give_zero_terms_and_bad_shapes_are_errors() {
        let d = Device::Cpu;
        let (out, base, target) = hand_output(&d);
        let kinds = [SampleKind::OnlineOther; 3];
        let mask = Tensor::ones((3, 2), DType::F64, &d).unwrap();
        let (loss, p) = adapter_loss(
            &out,
            &base,
            &target,
            &kinds,
            &mask,
            &AdapterLossConfig::default(),
        )
        .unwrap();
        assert_eq!((p.corr, p.keep, p.gate, p.total), (0.0, 0.0, 0.0, 0.0));
        assert_eq!(loss.to_scalar::<f64>().unwrap(), 0.0);
        assert_eq!(p.gate_mean_online_high, None);
        let cfg = AdapterLossConfig::default();
        let err = |r: Result<(Tensor, LossParts), OnlineError>| match r {
            Err(OnlineError::Shape { name, .. }) => name,
            other => panic!("expected a shape error, got {other:?}"),
        };
        assert_eq!(
            err(adapter_loss(&out, &base, &target, &kinds[..2], &mask, &cfg)),
            "kinds"
        );
        let bad_mask = Tensor::ones((3, 3), DType::F64, &d).unwrap();
        assert_eq!(
            err(adapter_loss(&out, &base, &target, &kinds, &bad_mask, &cfg)),
            "step_mask"
        );
        let bad_target = target.narrow(1, 0, 1).unwrap();
        assert_eq!(
            err(adapter_loss(&out, &base, &bad_target, &kinds, &mask, &cfg)),
            "target"
        );
    }
}
