//! Optimisation: a resumable [`AdamW`], [`clip_grad_norm`] and a warm-up + cosine
//! [`LrSchedule`].
//!
//! candle's own `AdamW` keeps its moments private, so they could not be checkpointed;
//! this implementation stores `m`, `v` and the step count per named parameter and can
//! save/load them for an exact resume.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{read_tensors, write_tensors};
use crate::error::{NnError, Result};
use crate::init::ParamStore;
use crate::kernels::{slice, slice_mut};

/// AdamW hyper-parameters (PyTorch semantics: decoupled weight decay `p -= lr * wd * p`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon (added after the square root).
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl AdamWConfig {
    /// Checks every field against its domain: `lr` finite and non-negative, `beta1` and
    /// `beta2` in [0, 1) (beta2 = 1 divides by a zero second moment: NaN weights), `eps`
    /// finite and positive, `weight_decay` finite and non-negative. The error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad =
            |field: &str, why: &str, v: f64| Err(NnError::Config(format!("{field} = {v}: {why}")));
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad("lr", "must be finite and at least 0", self.lr);
        }
        for (field, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(field, "must be in [0, 1)", v);
            }
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return bad("eps", "must be finite and above 0", self.eps);
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(
                "weight_decay",
                "must be finite and at least 0",
                self.weight_decay,
            );
        }
        Ok(())
    }
}

/// Checks a gradient-clipping threshold: finite and positive (a negative one would flip
/// every clipped gradient, turning descent into ascent).
pub fn validate_grad_clip(max_norm: f32) -> Result<()> {
    if max_norm.is_finite() && max_norm > 0.0 {
        Ok(())
    } else {
        Err(NnError::Config(format!(
            "grad_clip = {max_norm}: must be finite and above 0"
        )))
    }
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// One step's constants in f32, rounded as candle rounds a tensor-scalar operation's
/// operands (`Tensor * x` is `affine(x, 0)`, `x` cast with `T::from_f64`), so the fused
/// update below reproduces the tensor expression in [`AdamW::step`] bit for bit.
struct AdamConsts {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    inv_bc1: f32,
    inv_bc2: f32,
    eps: f32,
    decay: f32,
    lr: f32,
}

impl AdamConsts {
    fn new(c: &AdamWConfig, bc1: f64, bc2: f64) -> Self {
        AdamConsts {
            b1: c.beta1 as f32,
            one_minus_b1: (1.0 - c.beta1) as f32,
            b2: c.beta2 as f32,
            one_minus_b2: (1.0 - c.beta2) as f32,
            inv_bc1: (1.0 / bc1) as f32,
            inv_bc2: (1.0 / bc2) as f32,
            eps: c.eps as f32,
            decay: (1.0 - c.lr * c.weight_decay) as f32,
            lr: c.lr as f32,
        }
    }
}

impl Slot {
    /// The update as tensor operations (any dtype and device); `bc1`, `bc2` are the bias
    /// corrections `1 - b^t`.
    fn tensor_step(&mut self, g: &Tensor, c: &AdamWConfig, bc1: f64, bc2: f64) -> Result<()> {
        let AdamWConfig {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = *c;
        let g = g.detach();
        let p = self.var.as_detached_tensor();
        let m = ((&self.m * beta1)? + (&g * (1.0 - beta1))?)?;
        let v = ((&self.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
        let denom = ((&v / bc2)?.sqrt()? + eps)?;
        let upd = ((&m / bc1)? / denom)?;
        let p_new = ((p * (1.0 - lr * weight_decay))? - (upd * lr)?)?;
        self.var.set(&p_new)?;
        self.m = m;
        self.v = v;
        Ok(())
    }

    /// The update of an f32 CPU parameter in place: three passes over the parameter's,
    /// moments' and gradient's own buffers (no copy, no allocation) instead of thirteen
    /// tensor operations (each allocating), with the same f32 operations in the same order
    /// (the `+ 0.0` are the affine maps' additions), so the weights are identical. Returns
    /// `false`, doing nothing, for other dtypes, devices and non-contiguous layouts.
    fn fused_step(&mut self, g: &Tensor, k: &AdamConsts) -> Result<bool> {
        let p = self.var.as_tensor();
        if ![p, g, &self.m, &self.v].into_iter().all(f32_cpu_contiguous) {
            return Ok(false);
        }
        if g.elem_count() != p.elem_count() {
            return Err(NnError::Config(format!(
                "AdamW: parameter {} has {} values but its gradient {}",
                self.name,
                p.elem_count(),
                g.elem_count()
            )));
        }
        // m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2
        let m = Blend {
            keep: k.b1,
            take: k.one_minus_b1,
            square: false,
            name: "adamw-m",
        };
        self.m.inplace_op2(g, &m)?;
        let v = Blend {
            keep: k.b2,
            take: k.one_minus_b2,
            square: true,
            name: "adamw-v",
        };
        self.v.inplace_op2(g, &v)?;
        // p = (1 - lr wd) p - lr (m / bc1) / (sqrt(v / bc2) + eps)
        p.inplace_op3(&self.m, &self.v, &Update { k })?;
        Ok(true)
    }
}

/// Whether `t` is a contiguous f32 tensor on the CPU (the fused updates' case).
fn f32_cpu_contiguous(t: &Tensor) -> bool {
    t.dtype() == candle_core::DType::F32 && t.device().is_cpu() && t.is_contiguous()
}

/// `x = keep x + take y` in place (or with `y^2`): AdamW's moments
/// (`m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`) and the EMA
/// (`e = decay e + (1 - decay) s`), the `+ 0.0` being the affine maps' additions.
struct Blend {
    keep: f32,
    take: f32,
    square: bool,
    name: &'static str,
}

impl InplaceOp2 for Blend {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let op = self.name();
        let (x, y) = (slice_mut(s1, l1, op)?, slice(s2, l2, op)?);
        let (keep, take) = (self.keep, self.take);
        if self.square {
            for (x, &y) in x.iter_mut().zip(y) {
                *x = (*x * keep + 0.0) + (y * y * take + 0.0);
            }
        } else {
            for (x, &y) in x.iter_mut().zip(y) {
                *x = (*x * keep + 0.0) + (y * take + 0.0);
            }
        }
        Ok(())
    }
}

/// AdamW's parameter update in place from the updated moments.
struct Update<'a> {
    k: &'a AdamConsts,
}

impl InplaceOp3 for Update<'_> {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<()> {
        let op = self.name();
        let (p, m, v) = (
            slice_mut(s1, l1, op)?,
            slice(s2, l2, op)?,
            slice(s3, l3, op)?,
        );
        let k = self.k;
        for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
            let denom = (v * k.inv_bc2 + 0.0).sqrt() * 1.0 + k.eps;
            let upd = (m * k.inv_bc1 + 0.0) / denom;
            *p = (*p * k.decay + 0.0) - (upd * k.lr + 0.0);
        }
        Ok(())
    }
}

/// The exponential moving average `ema = decay * ema + (1 - decay) * student` of one
/// parameter, written into `ema`. For contiguous f32 CPU tensors in place (one pass, the
/// tensor expression's f32 operations in its order, so the values are the same); otherwise as
/// that tensor expression. Shapes must match; `ema` must not share its storage with `student`.
pub fn ema_into(ema: &Var, student: &Tensor, decay: f64) -> Result<()> {
    let e = ema.as_tensor();
    if e.shape() != student.shape() {
        return Err(NnError::Config(format!(
            "EMA: shapes {:?} and {:?} differ",
            e.dims(),
            student.dims()
        )));
    }
    if !(f32_cpu_contiguous(e) && f32_cpu_contiguous(student)) {
        let new = ((e * decay)? + (student * (1.0 - decay))?)?;
        return Ok(ema.set(&new.detach())?);
    }
    let op = Blend {
        keep: decay as f32,
        take: (1.0 - decay) as f32,
        square: false,
        name: "ema",
    };
    Ok(e.inplace_op2(student, &op)?)
}

/// AdamW over a fixed list of named parameters.
///
/// Per step `t` (starting at 1), for each parameter with a gradient `g`:
/// `p -= lr * wd * p; m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2;
///  p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.
/// Parameters without a gradient are left untouched (as PyTorch does).
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    step: u64,
    slots: Vec<Slot>,
}

impl AdamW {
    /// An optimiser over the store's trainable (non-frozen) parameters.
    pub fn new(store: &ParamStore, cfg: AdamWConfig) -> Result<Self> {
        Self::from_named(store.named_trainable(), cfg)
    }

    /// An optimiser over the given named parameters.
    pub fn from_named(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                // Separate buffers: the fused step updates them in place.
                let m = var.as_tensor().zeros_like()?.detach();
                let v = var.as_tensor().zeros_like()?.detach();
                Ok(Slot { name, var, m, v })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            step: 0,
            slots,
        })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Current learning rate.
    pub fn lr(&self) -> f64 {
        self.cfg.lr
    }

    /// Sets the learning rate (e.g. from an [`LrSchedule`] before each step).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Number of steps taken.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The parameters this optimiser updates.
    pub fn vars(&self) -> Vec<Var> {
        self.slots.iter().map(|s| s.var.clone()).collect()
    }

    /// One update from `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.cfg.beta1.powi(t);
        let bc2 = 1.0 - self.cfg.beta2.powi(t);
        let consts = AdamConsts::new(&self.cfg, bc1, bc2);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            if !slot.fused_step(g, &consts)? {
                slot.tensor_step(g, &self.cfg, bc1, bc2)?;
            }
        }
        Ok(())
    }

    /// Back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// Saves `m`, `v` (keys `m.<name>`, `v.<name>`), the step count and the
    /// hyper-parameters (metadata) to a safetensors file, atomically.
    pub fn save_state(&self, path: &Path) -> Result<()> {
        let mut tensors = Vec::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            tensors.push((format!("m.{}", s.name), s.m.clone()));
            tensors.push((format!("v.{}", s.name), s.v.clone()));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "valuerl-nn/adamw/1".to_string());
        meta.insert("step".to_string(), self.step.to_string());
        let cfg = serde_json::to_string(&self.cfg)
            .map_err(|e| NnError::Config(format!("serialising AdamW config: {e}")))?;
        meta.insert("config".to_string(), cfg);
        write_tensors(path, &tensors, meta)
    }

    /// Restores state written by [`AdamW::save_state`]: every parameter's moments must be
    /// present with the right shape; the step count and hyper-parameters are restored.
    pub fn load_state(&mut self, path: &Path) -> Result<()> {
        let (tensors, meta) = read_tensors(path)?;
        let map: HashMap<String, Tensor> = tensors.into_iter().collect();
        let mut new = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let mut pair = Vec::with_capacity(2);
            for key in [format!("m.{}", s.name), format!("v.{}", s.name)] {
                let t = map.get(&key).ok_or_else(|| NnError::MissingKey {
                    key: key.clone(),
                    file: path.to_path_buf(),
                })?;
                if t.dims() != s.var.dims() {
                    return Err(NnError::ShapeMismatch {
                        key,
                        file: path.to_path_buf(),
                        expected: s.var.dims().to_vec(),
                        found: t.dims().to_vec(),
                    });
                }
                pair.push(t.to_dtype(s.var.dtype())?.to_device(s.var.device())?);
            }
            new.push(pair);
        }
        let step = meta
            .get("step")
            .and_then(|s| s.parse::<u64>().ok())
            .ok_or_else(|| NnError::Config(format!("{}: no step in metadata", path.display())))?;
        if let Some(c) = meta.get("config") {
            self.cfg = serde_json::from_str(c).map_err(|e| {
                NnError::Config(format!("{}: bad AdamW config: {e}", path.display()))
            })?;
        }
        for (s, mut pair) in self.slots.iter_mut().zip(new) {
            s.v = pair.pop().unwrap_or_else(|| s.v.clone());
            s.m = pair.pop().unwrap_or_else(|| s.m.clone());
        }
        self.step = step;
        Ok(())
    }
}

/// Scales the gradients of `vars` in place so that their global L2 norm is at most
/// `max_norm` (PyTorch `clip_grad_norm_`, factor `max_norm / (norm + 1e-6)` applied only
/// when `norm > max_norm`). Returns the norm before clipping. Vars without a gradient
/// are skipped.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f32) -> Result<f32> {
    let mut total = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            let s: f64 = g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar()?;
            total += s;
        }
    }
    let norm = total.sqrt();
    let max_norm = f64::from(max_norm);
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * scale)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm as f32)
}

/// Linear warm-up then cosine decay to a floor (the optax/openpi
/// `warmup_cosine_decay_schedule`).
///
/// For `step < warmup_steps`: `lr = init + (peak - init) * step / warmup_steps` with
/// `init = peak / (warmup_steps + 1)`. After: with
/// `p = min(1, (step - warmup_steps) / (decay_steps - warmup_steps))`,
/// `lr = floor + (peak - floor) * 0.5 * (1 + cos(pi * p))`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LrSchedule {
    /// Peak learning rate, reached at the end of warm-up.
    pub peak_lr: f64,
    /// Warm-up steps.
    pub warmup_steps: u64,
    /// Step at which the cosine reaches the floor (counted from step 0, warm-up included).
    pub decay_steps: u64,
    /// Final learning rate.
    pub final_lr: f64,
}

impl Default for LrSchedule {
    fn default() -> Self {
        // The reference release: peak 2e-4, 500 warm-up steps, cosine to 2e-6.
        Self {
            peak_lr: 2e-4,
            warmup_steps: 500,
            decay_steps: 30_000,
            final_lr: 2e-6,
        }
    }
}

impl LrSchedule {
    /// The learning rate at `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            let init = self.peak_lr / (self.warmup_steps as f64 + 1.0);
            return init + (self.peak_lr - init) * step as f64 / self.warmup_steps as f64;
        }
        let span = self.decay_steps.saturating_sub(self.warmup_steps);
        let p = if span == 0 {
            1.0
        } else {
            ((step - self.warmup_steps) as f64 / span as f64).min(1.0)
        };
        self.final_lr
            + (self.peak_lr - self.final_lr) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::Init;
    use candle_core::Device;

    #[test]
    fn schedule_hand_values() {
        let s = LrSchedule {
            peak_lr: 1.0,
            warmup_steps: 4,
            decay_steps: 8,
            final_lr: 0.1,
        };
        assert!((s.lr(0) - 0.2).abs() < 1e-12);
        assert!((s.lr(2) - (0.2 + 0.8 * 0.5)).abs() < 1e-12);
        assert!((s.lr(4) - 1.0).abs() < 1e-12);
        assert!((s.lr(6) - 0.55).abs() < 1e-12);
        assert!((s.lr(8) - 0.1).abs() < 1e-12);
        assert!((s.lr(100) - 0.1).abs() < 1e-12);
        // 1/4 of the decay: 0.1 + 0.9 * 0.5 * (1 + cos(pi/4)).
        let want = 0.1 + 0.9 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2);
        assert!((s.lr(5) - want).abs() < 1e-12);
    }

    /// The bit patterns of an f32 tensor's values.
    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect()
    }

    #[test]
    fn fused_f32_step_equals_the_tensor_expression_bit_for_bit() {
        // Random parameters and gradients over 5 steps (bias corrections change each step),
        // lr and weight decay as in training; both paths from the same state.
        let dev = Device::Cpu;
        let mut rng = crate::init::named_rng(7, "adamw-test");
        let mut draw = |n: usize, s: f32| -> Tensor {
            let v: Vec<f32> = (0..n)
                .map(|_| s * (rand::Rng::gen::<f32>(&mut rng) - 0.5))
                .collect();
            Tensor::from_vec(v, (n / 3, 3), &dev).unwrap()
        };
        let cfg = AdamWConfig {
            lr: 2e-3,
            weight_decay: 0.01,
            ..AdamWConfig::default()
        };
        let p0 = draw(99, 2.0);
        let mk = |p: &Tensor| Slot {
            name: "w".into(),
            var: Var::from_tensor(p).unwrap(),
            m: p.zeros_like().unwrap(),
            v: p.zeros_like().unwrap(),
        };
        let (mut fused, mut plain) = (mk(&p0), mk(&p0));
        for t in 1..=5 {
            let g = draw(99, 1e-2 * t as f32);
            let bc1 = 1.0 - cfg.beta1.powi(t);
            let bc2 = 1.0 - cfg.beta2.powi(t);
            assert!(fused
                .fused_step(&g, &AdamConsts::new(&cfg, bc1, bc2))
                .unwrap());
            plain.tensor_step(&g, &cfg, bc1, bc2).unwrap();
            assert_eq!(bits(fused.var.as_tensor()), bits(plain.var.as_tensor()));
            assert_eq!(bits(&fused.m), bits(&plain.m));
            assert_eq!(bits(&fused.v), bits(&plain.v));
        }
        // A non-contiguous gradient takes the tensor path.
        let gt = draw(99, 1.0)
            .t()
            .unwrap()
            .contiguous()
            .unwrap()
            .t()
            .unwrap();
        assert!(!gt.is_contiguous());
        assert!(!fused
            .fused_step(&gt, &AdamConsts::new(&cfg, 0.1, 0.001))
            .unwrap());
        // Other dtypes take the tensor path.
        let p64 = p0.to_dtype(candle_core::DType::F64).unwrap();
        let mut s64 = mk(&p64);
        let g64 = p64.ones_like().unwrap();
        assert!(!s64
            .fused_step(&g64, &AdamConsts::new(&cfg, 0.1, 0.001))
            .unwrap());
    }

    /// The fused step writes the moments in place, so a new optimiser's `m` and `v` must be
    /// separate buffers: after one step from zero, `m = (1 - b1) g` and `v = (1 - b2) g^2`.
    #[test]
    fn fresh_moments_are_separate_buffers() {
        let dev = Device::Cpu;
        let mut store = ParamStore::with_dtype(0, &dev, candle_core::DType::F32).unwrap();
        let w = store.var("w", &[2], Init::Const(1.0)).unwrap();
        let mut opt = AdamW::new(&store, AdamWConfig::default()).unwrap();
        let c = Tensor::new(&[2.0f32, -3.0], &dev).unwrap();
        opt.backward_step(&(w.clone() * &c).unwrap().sum_all().unwrap())
            .unwrap();
        let m: Vec<f32> = opt.slots[0].m.to_vec1().unwrap();
        let v: Vec<f32> = opt.slots[0].v.to_vec1().unwrap();
        assert!(
            (m[0] - 0.2).abs() < 1e-6 && (m[1] + 0.3).abs() < 1e-6,
            "{m:?}"
        );
        assert!(
            (v[0] - 0.004).abs() < 1e-7 && (v[1] - 0.009).abs() < 1e-7,
            "{v:?}"
        );
    }

    #[test]
    fn ema_into_equals_its_tensor_expression() {
        let dev = Device::Cpu;
        let e0 = Tensor::from_vec(vec![3.0f32, -1.5, 0.1, 7.25], (2, 2), &dev).unwrap();
        let s = Tensor::from_vec(vec![1.0f32, 2.0, -0.3, 1e-3], (2, 2), &dev).unwrap();
        let ema = Var::from_tensor(&e0).unwrap();
        ema_into(&ema, &s, 0.95).unwrap();
        let want = ((&e0 * 0.95).unwrap() + (&s * 0.05).unwrap()).unwrap();
        assert_eq!(bits(ema.as_tensor()), bits(&want));
        // 0.95 * 3 + 0.05 * 1 = 2.9
        assert!(
            (ema.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
                - 2.9)
                .abs()
                < 1e-6
        );
        let wrong = Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap();
        assert!(ema_into(&ema, &wrong, 0.9).is_err());
    }

    #[test]
    fn adamw_one_step_by_hand() {
        let dev = Device::Cpu;
        let mut store = ParamStore::with_dtype(0, &dev, candle_core::DType::F64).unwrap();
        let w = store.var("w", &[2], Init::Const(1.0)).unwrap();
        let cfg = AdamWConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            weight_decay: 0.5,
        };
        let mut opt = AdamW::new(&store, cfg).unwrap();
        // loss = sum(c * w) with c = [2, -3] -> grad = c.
        let c = Tensor::new(&[2.0f64, -3.0], &dev).unwrap();
        opt.backward_step(&(w.clone() * &c).unwrap().sum_all().unwrap())
            .unwrap();
        let got: Vec<f64> = store.get("w").unwrap().as_tensor().to_vec1().unwrap();
        for (k, g) in [2.0f64, -3.0].iter().enumerate() {
            let m = 0.1 * g;
            let v = 0.01 * g * g;
            let mhat = m / 0.1;
            let vhat = v / (1.0 - 0.99);
            let want = 1.0 * (1.0 - 0.1 * 0.5) - 0.1 * mhat / (vhat.sqrt() + 1e-8);
            assert!((got[k] - want).abs() < 1e-12, "{} vs {want}", got[k]);
        }
        assert_eq!(opt.step_count(), 1);
    }

    #[test]
    fn clipping_scales_to_max_norm() {
        let dev = Device::Cpu;
        let mut store = ParamStore::new(0, &dev);
        let a = store.var("a", &[2], Init::Const(1.0)).unwrap();
        let b = store.var("b", &[1], Init::Const(1.0)).unwrap();
        let c1 = Tensor::new(&[3.0f32, 0.0], &dev).unwrap();
        let c2 = Tensor::new(&[4.0f32], &dev).unwrap();
        let loss = ((a.clone() * &c1).unwrap().sum_all().unwrap()
            + (b.clone() * &c2).unwrap().sum_all().unwrap())
        .unwrap();
        let mut g = loss.backward().unwrap();
        let vars = store.all_vars();
        let n = clip_grad_norm(&mut g, &vars, 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let ga: Vec<f32> = g.get(&a).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = g.get(&b).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-5 && (gb[0] - 0.8).abs() < 1e-5);
        // Under the limit: unchanged.
        let n2 = clip_grad_norm(&mut g, &vars, 10.0).unwrap();
        assert!((n2 - 1.0).abs() < 1e-5);
        let gb2: Vec<f32> = g.get(&b).unwrap().to_vec1().unwrap();
        assert_eq!(gb, gb2);
    }
}
