//! Seeded parameter creation: [`ParamStore`] owns every named [`Var`] of a model.
//!
//! Each parameter's initial values come from its own ChaCha8 stream, seeded by mixing the
//! store's seed with an FNV-1a hash of the parameter's full name. Adding, removing or
//! reordering other parameters therefore never changes a parameter's initial values, and
//! the same `(seed, name, shape, init)` always gives bit-identical values.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};

/// How a parameter's initial values are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Init {
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
    /// Normal with mean 0 and the given standard deviation.
    Normal {
        /// Standard deviation.
        std: f32,
    },
    /// Normal with mean 0 and the given standard deviation, redrawn outside `±2 std`.
    TruncNormal {
        /// Standard deviation of the untruncated normal.
        std: f32,
    },
    /// Uniform on `[lo, hi)`.
    Uniform {
        /// Lower bound.
        lo: f32,
        /// Upper bound.
        hi: f32,
    },
    /// Glorot/Xavier uniform: `U(-a, a)` with `a = sqrt(6 / (fan_in + fan_out))`; the fans
    /// come from the shape as in PyTorch (`[out, in, *receptive]`; a 1-D shape uses its
    /// length for both).
    XavierUniform,
    /// Every entry equal to the constant.
    Const(f32),
}

/// FNV-1a 64-bit hash.
fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// SplitMix64 finaliser.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The RNG seeded for one `(seed, name)` pair. Also useful for seeded noise: pass a name
/// such as `"noise/step-17"`.
pub fn named_rng(seed: u64, name: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix64(seed ^ splitmix64(fnv1a64(name))))
}

/// A tensor of standard-normal noise drawn from `rng` (values drawn in f32 order, then
/// converted to `dtype`); the only way noise should be made, as candle's RNG is unseeded.
pub fn normal_tensor(
    rng: &mut ChaCha8Rng,
    shape: &[usize],
    device: &Device,
    dtype: DType,
) -> Result<Tensor> {
    let v = sample_init(rng, shape, Init::Normal { std: 1.0 })?;
    Ok(Tensor::from_vec(v, shape, device)?.to_dtype(dtype)?)
}

/// A tensor of `U[lo, hi)` noise drawn from `rng`; see [`normal_tensor`].
pub fn uniform_tensor(
    rng: &mut ChaCha8Rng,
    shape: &[usize],
    lo: f32,
    hi: f32,
    device: &Device,
    dtype: DType,
) -> Result<Tensor> {
    let v = sample_init(rng, shape, Init::Uniform { lo, hi })?;
    Ok(Tensor::from_vec(v, shape, device)?.to_dtype(dtype)?)
}

/// `(fan_in, fan_out)` of a shape, PyTorch convention.
pub fn fans(shape: &[usize]) -> (usize, usize) {
    match shape.len() {
        0 => (1, 1),
        1 => (shape[0], shape[0]),
        _ => {
            let receptive: usize = shape[2..].iter().product();
            (shape[1] * receptive, shape[0] * receptive)
        }
    }
}

/// Draws `n` values from `init` for a parameter of `shape` (f32, bit-reproducible).
pub fn sample_init(rng: &mut ChaCha8Rng, shape: &[usize], init: Init) -> Result<Vec<f32>> {
    let n: usize = shape.iter().product();
    let v = match init {
        Init::Zeros => vec![0.0; n],
        Init::Ones => vec![1.0; n],
        Init::Const(c) => vec![c; n],
        Init::Normal { std } => (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(rng);
                (z * f64::from(std)) as f32
            })
            .collect(),
        Init::TruncNormal { std } => (0..n)
            .map(|_| loop {
                let z: f64 = StandardNormal.sample(rng);
                if z.abs() <= 2.0 {
                    break (z * f64::from(std)) as f32;
                }
            })
            .collect(),
        Init::Uniform { lo, hi } => {
            if hi < lo || !lo.is_finite() || !hi.is_finite() {
                return Err(NnError::Config(format!(
                    "uniform init needs lo <= hi, got [{lo}, {hi})"
                )));
            }
            (0..n).map(|_| lo + (hi - lo) * rng.gen::<f32>()).collect()
        }
        Init::XavierUniform => {
            let (fi, fo) = fans(shape);
            let a = (6.0 / (fi + fo).max(1) as f64).sqrt();
            (0..n)
                .map(|_| ((rng.gen::<f64>() * 2.0 - 1.0) * a) as f32)
                .collect()
        }
    };
    Ok(v)
}

/// Owns every named parameter of a model, in insertion order.
///
/// Parameters are created with [`ParamStore::var`] (or through a prefixed
/// [`ParamBuilder`] from [`ParamStore::pp`]); names are unique. Parameters whose name
/// falls under a frozen prefix ([`ParamStore::freeze`]) are left out of
/// [`ParamStore::trainable_vars`].
#[derive(Debug)]
pub struct ParamStore {
    seed: u64,
    device: Device,
    dtype: DType,
    vars: Vec<(String, Var)>,
    index: HashMap<String, usize>,
    frozen: Vec<String>,
}

/// Whether `name` is `prefix` or lies under `prefix.` (an empty prefix covers everything).
pub fn under_prefix(name: &str, prefix: &str) -> bool {
    let prefix = prefix.trim_end_matches('.');
    prefix.is_empty()
        || name == prefix
        || (name.starts_with(prefix) && name.as_bytes().get(prefix.len()) == Some(&b'.'))
}

impl ParamStore {
    /// An empty f32 store whose parameters derive from `seed`.
    pub fn new(seed: u64, device: &Device) -> Self {
        Self {
            seed,
            device: device.clone(),
            dtype: DType::F32,
            vars: Vec::new(),
            index: HashMap::new(),
            frozen: Vec::new(),
        }
    }

    /// An empty store of another float dtype (`F32` or `F64`; F64 is meant for gradient
    /// checks). Values are drawn in f32 and converted, so an F64 store holds exactly the
    /// values of the F32 store with the same seed.
    pub fn with_dtype(seed: u64, device: &Device, dtype: DType) -> Result<Self> {
        if !matches!(dtype, DType::F32 | DType::F64) {
            return Err(NnError::Config(format!(
                "ParamStore supports f32/f64, not {dtype:?}"
            )));
        }
        let mut s = Self::new(seed, device);
        s.dtype = dtype;
        Ok(s)
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The device every parameter lives on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The dtype of every parameter.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Creates parameter `name` of `shape` drawn from `init` and returns its tensor
    /// (tracked by autograd). Fails if the name exists.
    pub fn var(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        if self.index.contains_key(name) {
            return Err(NnError::DuplicateParam(name.to_string()));
        }
        let mut rng = named_rng(self.seed, name);
        let values = sample_init(&mut rng, shape, init)?;
        let t = Tensor::from_vec(values, shape, &self.device)?.to_dtype(self.dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.index.insert(name.to_string(), self.vars.len());
        self.vars.push((name.to_string(), var));
        Ok(out)
    }

    /// A builder that prefixes every name with `prefix.`.
    pub fn pp(&mut self, prefix: &str) -> ParamBuilder<'_> {
        ParamBuilder {
            store: self,
            prefix: prefix.trim_end_matches('.').to_string(),
        }
    }

    /// A builder with no prefix.
    pub fn root(&mut self) -> ParamBuilder<'_> {
        self.pp("")
    }

    /// The parameter called `name`.
    pub fn get(&self, name: &str) -> Option<&Var> {
        self.index.get(name).map(|&i| &self.vars[i].1)
    }

    /// Whether the store has a parameter `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Replaces the values of parameter `name` (same shape; converted to the store dtype).
    pub fn set(&self, name: &str, values: &Tensor) -> Result<()> {
        let var = self
            .get(name)
            .ok_or_else(|| NnError::UnknownParam(name.to_string()))?;
        if var.dims() != values.dims() {
            return Err(NnError::Config(format!(
                "set `{name}`: shape {:?} != {:?}",
                values.dims(),
                var.dims()
            )));
        }
        var.set(&values.to_dtype(self.dtype)?.to_device(&self.device)?)?;
        Ok(())
    }

    /// Every parameter, in insertion order.
    pub fn all_vars(&self) -> Vec<Var> {
        self.vars.iter().map(|(_, v)| v.clone()).collect()
    }

    /// Every `(name, parameter)`, in insertion order.
    pub fn named(&self) -> Vec<(String, Var)> {
        self.vars.clone()
    }

    /// Number of parameters (tensors).
    pub fn len(&self) -> usize {
        self.vars.len()
    }

    /// Whether the store has no parameter.
    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// Total number of scalar entries over all parameters.
    pub fn num_params(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Total number of scalar entries over trainable parameters.
    pub fn num_trainable_params(&self) -> usize {
        self.named_trainable()
            .iter()
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    /// Freezes every parameter named `prefix` or under `prefix.` (an empty prefix freezes
    /// all); also applies to parameters created later.
    pub fn freeze(&mut self, prefix: &str) {
        let p = prefix.trim_end_matches('.').to_string();
        if !self.frozen.contains(&p) {
            self.frozen.push(p);
        }
    }

    /// Undoes [`ParamStore::freeze`] for exactly this prefix.
    pub fn unfreeze(&mut self, prefix: &str) {
        let p = prefix.trim_end_matches('.');
        self.frozen.retain(|f| f != p);
    }

    /// Whether parameter `name` is frozen.
    pub fn is_frozen(&self, name: &str) -> bool {
        self.frozen.iter().any(|p| under_prefix(name, p))
    }

    /// The parameters that are not frozen, in insertion order.
    pub fn trainable_vars(&self) -> Vec<Var> {
        self.named_trainable().into_iter().map(|(_, v)| v).collect()
    }

    /// `(name, parameter)` of the parameters that are not frozen, in insertion order.
    pub fn named_trainable(&self) -> Vec<(String, Var)> {
        self.vars
            .iter()
            .filter(|(n, _)| !self.is_frozen(n))
            .cloned()
            .collect()
    }
}

/// A view of a [`ParamStore`] that prefixes names, like candle's `VarBuilder`.
#[derive(Debug)]
pub struct ParamBuilder<'a> {
    store: &'a mut ParamStore,
    prefix: String,
}

impl ParamBuilder<'_> {
    /// The full name of `name` under this builder's prefix.
    pub fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else if name.is_empty() {
            self.prefix.clone()
        } else {
            format!("{}.{}", self.prefix, name)
        }
    }

    /// The prefix (without trailing dot).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// A builder one level deeper: names become `prefix.sub.name`.
    pub fn pp(&mut self, sub: &str) -> ParamBuilder<'_> {
        let prefix = self.full_name(sub.trim_end_matches('.'));
        ParamBuilder {
            store: self.store,
            prefix,
        }
    }

    /// Creates parameter `prefix.name`; see [`ParamStore::var`].
    pub fn var(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let full = self.full_name(name);
        self.store.var(&full, shape, init)
    }

    /// The device of the store.
    pub fn device(&self) -> &Device {
        self.store.device()
    }

    /// The dtype of the store.
    pub fn dtype(&self) -> DType {
        self.store.dtype()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_values_and_independent_of_order() {
        let dev = Device::Cpu;
        let mut a = ParamStore::new(7, &dev);
        let wa = a.var("w", &[4, 3], Init::Normal { std: 1.0 }).unwrap();
        let mut b = ParamStore::new(7, &dev);
        b.var("other", &[5], Init::XavierUniform).unwrap();
        let wb = b.var("w", &[4, 3], Init::Normal { std: 1.0 }).unwrap();
        let va: Vec<f32> = wa.flatten_all().unwrap().to_vec1().unwrap();
        let vb: Vec<f32> = wb.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(
            va.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            vb.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        let mut c = ParamStore::new(8, &dev);
        let wc = c.var("w", &[4, 3], Init::Normal { std: 1.0 }).unwrap();
        let vc: Vec<f32> = wc.flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(va, vc);
    }

    #[test]
    fn inits_have_expected_ranges() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(1, &dev);
        let x = s.var("x", &[64, 32], Init::XavierUniform).unwrap();
        let a = (6.0f32 / 96.0).sqrt();
        let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| x.abs() <= a));
        let t = s.var("t", &[1000], Init::TruncNormal { std: 0.5 }).unwrap();
        let v: Vec<f32> = t.to_vec1().unwrap();
        assert!(v.iter().all(|x| x.abs() <= 1.0));
        let u = s
            .var("u", &[1000], Init::Uniform { lo: 2.0, hi: 3.0 })
            .unwrap();
        let v: Vec<f32> = u.to_vec1().unwrap();
        assert!(v.iter().all(|x| (2.0..3.0).contains(x)));
        let n = s.var("n", &[10000], Init::Normal { std: 2.0 }).unwrap();
        let v: Vec<f32> = n.to_vec1().unwrap();
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32;
        assert!(mean.abs() < 0.1 && (var.sqrt() - 2.0).abs() < 0.1);
        let c = s.var("c", &[3], Init::Const(1.5)).unwrap();
        assert_eq!(c.to_vec1::<f32>().unwrap(), vec![1.5; 3]);
        assert_eq!(fans(&[8, 3, 2, 2]), (12, 32));
    }

    #[test]
    fn prefixes_freeze_and_counts() {
        let dev = Device::Cpu;
        let mut s = ParamStore::new(0, &dev);
        {
            let mut enc = s.pp("encoder");
            enc.var("a", &[2], Init::Zeros).unwrap();
            let mut l = enc.pp("layer");
            l.var("b", &[2, 2], Init::Ones).unwrap();
        }
        s.var("encoder2.c", &[3], Init::Zeros).unwrap();
        let names: Vec<String> = s.named().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, vec!["encoder.a", "encoder.layer.b", "encoder2.c"]);
        assert_eq!(s.num_params(), 2 + 4 + 3);
        assert!(s.var("encoder.a", &[2], Init::Zeros).is_err());
        s.freeze("encoder");
        assert!(s.is_frozen("encoder.layer.b"));
        assert!(!s.is_frozen("encoder2.c"));
        assert_eq!(s.trainable_vars().len(), 1);
        assert_eq!(s.num_trainable_params(), 3);
        s.unfreeze("encoder");
        assert_eq!(s.trainable_vars().len(), 3);
    }
}
