//! Safetensors checkpoints of a [`ParamStore`].
//!
//! [`save`] writes every parameter under its name (atomically: `<path>.tmp`, then
//! rename). [`load`] fills an existing store by name, failing with the key and file when
//! a key is missing or has the wrong shape. [`load_into`] does the same with a key map
//! (store name -> file key), for external weights under upstream names (e.g. a SigLIP
//! checkpoint: `|n| format!("vision_model.{n}")`); [`load_frozen`] loads the parameters
//! under one prefix and freezes them, [`load_frozen_mapped`] also maps shapes (a conv
//! patch embedding into its linear form). [`save_trainable`] / [`load_trainable`] leave
//! frozen parameters out; [`tensor_shapes`] reads a file's header only.

use std::collections::HashMap;
use std::path::Path;

use std::borrow::Cow;

use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype as StDtype, TensorView, View};
use safetensors::SafeTensors;

use crate::error::{NnError, Result};
use crate::init::{under_prefix, ParamStore};

/// Metadata `format` value written by [`save`].
pub const FORMAT: &str = "valuerl-nn/params/1";

/// What a load did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Store names that were filled.
    pub loaded: Vec<String>,
    /// File keys that no store parameter asked for.
    pub unused_keys: Vec<String>,
}

fn st_err(path: &Path) -> impl FnOnce(safetensors::SafeTensorError) -> NnError + '_ {
    move |source| NnError::SafeTensors {
        path: path.to_path_buf(),
        source,
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> NnError + '_ {
    move |source| NnError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A tensor's bytes in safetensors form (little-endian, row-major).
struct RawTensor {
    dtype: StDtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for &RawTensor {
    fn dtype(&self) -> StDtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// Little-endian bytes of a tensor. f32, f64, u8, u32 and i64 are kept; any other
/// dtype (f16, bf16, ...) is written as f32.
fn to_raw(t: &Tensor) -> Result<RawTensor> {
    let shape = t.dims().to_vec();
    let flat = t.to_device(&Device::Cpu)?.flatten_all()?;
    let (dtype, data) = match t.dtype() {
        DType::F64 => (
            StDtype::F64,
            le_bytes(flat.to_vec1::<f64>()?, f64::to_le_bytes),
        ),
        DType::U8 => (StDtype::U8, flat.to_vec1::<u8>()?),
        DType::U32 => (
            StDtype::U32,
            le_bytes(flat.to_vec1::<u32>()?, u32::to_le_bytes),
        ),
        DType::I64 => (
            StDtype::I64,
            le_bytes(flat.to_vec1::<i64>()?, i64::to_le_bytes),
        ),
        DType::F32 => (
            StDtype::F32,
            le_bytes(flat.to_vec1::<f32>()?, f32::to_le_bytes),
        ),
        _ => (
            StDtype::F32,
            le_bytes(
                flat.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                f32::to_le_bytes,
            ),
        ),
    };
    Ok(RawTensor { dtype, shape, data })
}

fn le_bytes<T: Copy, const N: usize>(v: Vec<T>, f: fn(T) -> [u8; N]) -> Vec<u8> {
    v.into_iter().flat_map(f).collect()
}

/// A candle tensor from a safetensors view (f32, f64, f16, bf16, u8, u32, i16, i32, i64).
fn from_view(view: &TensorView<'_>, device: &Device, path: &Path) -> Result<Tensor> {
    let dtype = match view.dtype() {
        StDtype::F32 => DType::F32,
        StDtype::F64 => DType::F64,
        StDtype::F16 => DType::F16,
        StDtype::BF16 => DType::BF16,
        StDtype::U8 => DType::U8,
        StDtype::U32 => DType::U32,
        StDtype::I16 => DType::I16,
        StDtype::I32 => DType::I32,
        StDtype::I64 => DType::I64,
        other => {
            return Err(NnError::Config(format!(
                "{}: unsupported safetensors dtype {other:?}",
                path.display()
            )))
        }
    };
    Ok(Tensor::from_raw_buffer(
        view.data(),
        dtype,
        view.shape(),
        device,
    )?)
}

/// Writes named tensors and string metadata to a safetensors file atomically and durably
/// ([`valuerl_fs::write`]). f32, f64, u8, u32 and i64 are stored as they are; other
/// dtypes as f32.
pub fn write_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let raw: Vec<(String, RawTensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), to_raw(t)?)))
        .collect::<Result<_>>()?;
    // safetensors writes its metadata map in hash order; keep files byte-identical across
    // runs by storing all entries as one JSON object with sorted keys.
    let sorted: std::collections::BTreeMap<String, String> = metadata.into_iter().collect();
    let packed = serde_json::to_string(&sorted)
        .map_err(|e| NnError::Config(format!("serialising checkpoint metadata: {e}")))?;
    let metadata = HashMap::from([(PACKED_METADATA.to_string(), packed)]);
    let bytes = safetensors::serialize(raw.iter().map(|(n, t)| (n.as_str(), t)), Some(metadata))
        .map_err(st_err(path))?;
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        }
    }
    valuerl_fs::write(path, &bytes)?;
    Ok(())
}

/// The single metadata key under which [`write_tensors`] stores its (sorted) metadata.
const PACKED_METADATA: &str = "valuerl";

/// Named tensors plus string metadata, as read by [`read_tensors`].
pub type TensorsAndMetadata = (Vec<(String, Tensor)>, HashMap<String, String>);

/// Reads every tensor (on the CPU, sorted by name) and the metadata of a safetensors file.
pub fn read_tensors(path: &Path) -> Result<TensorsAndMetadata> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(st_err(path))?;
    let mut metadata = meta.metadata().clone().unwrap_or_default();
    if let Some(packed) = metadata.remove(PACKED_METADATA) {
        let unpacked: HashMap<String, String> = serde_json::from_str(&packed).map_err(|e| {
            NnError::Config(format!(
                "{}: metadata {PACKED_METADATA:?}: {e}",
                path.display()
            ))
        })?;
        metadata.extend(unpacked);
    }
    let st = SafeTensors::deserialize(&bytes).map_err(st_err(path))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        out.push((name, from_view(&view, &Device::Cpu, path)?));
    }
    // Name order, so callers see the same order on every run.
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((out, metadata))
}

/// Saves every parameter of `store` under its name.
pub fn save(store: &ParamStore, path: &Path) -> Result<()> {
    save_filtered(store, path, |_| true)
}

/// Saves the parameters of `store` that are not frozen ([`ParamStore::freeze`]), under
/// their names. With nothing frozen the file is byte-identical to [`save`]'s. Frozen
/// parameters (e.g. a pretrained vision tower) are reloaded from their own checkpoint, so
/// run checkpoints stay small; restore with [`load_trainable`].
pub fn save_trainable(store: &ParamStore, path: &Path) -> Result<()> {
    save_filtered(store, path, |n| !store.is_frozen(n))
}

fn save_filtered(store: &ParamStore, path: &Path, keep: impl Fn(&str) -> bool) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = store
        .named()
        .into_iter()
        .filter(|(n, _)| keep(n))
        .map(|(n, v)| (n, v.as_detached_tensor()))
        .collect();
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("seed".to_string(), store.seed().to_string());
    write_tensors(path, &tensors, meta)
}

/// Fills every parameter of `store` from the file, by name. Extra keys in the file are
/// reported, not an error.
pub fn load(store: &mut ParamStore, path: &Path) -> Result<LoadReport> {
    load_into(store, path, |n| n.to_string())
}

/// Fills the parameters of `store` that are not frozen from the file, by name (the
/// counterpart of [`save_trainable`]); frozen parameters are untouched.
pub fn load_trainable(store: &mut ParamStore, path: &Path) -> Result<LoadReport> {
    let frozen: std::collections::HashSet<String> = store
        .named()
        .into_iter()
        .map(|(n, _)| n)
        .filter(|n| store.is_frozen(n))
        .collect();
    load_filtered(
        store,
        path,
        |n| !frozen.contains(n),
        same_shape(|n| n.to_string()),
    )
}

/// Fills every parameter of `store` from key `key_map(name)` of the file (converting the
/// dtype to the store's). Fails on the first missing key or shape mismatch, naming key
/// and file, before changing any parameter.
pub fn load_into(
    store: &mut ParamStore,
    path: &Path,
    key_map: impl Fn(&str) -> String,
) -> Result<LoadReport> {
    load_filtered(store, path, |_| true, same_shape(key_map))
}

/// Loads the parameters of `store` under `prefix` from the file, with key
/// `key_map(name)`, then freezes `prefix`. Parameters outside the prefix are untouched.
/// For an upstream checkpoint, strip or replace the prefix in `key_map`, e.g.
/// `|n| n.replacen("vision", "vision_model", 1)`.
pub fn load_frozen(
    store: &mut ParamStore,
    path: &Path,
    prefix: &str,
    key_map: impl Fn(&str) -> String,
) -> Result<LoadReport> {
    load_frozen_mapped(store, path, prefix, same_shape(key_map))
}

/// Where a store parameter lives in an upstream file: its key there and the shape it has
/// there. The shape may differ from the parameter's (e.g. a conv patch embedding
/// `[dim, c, p, p]` filling a linear `[dim, c * p * p]`) but must hold as many elements;
/// the tensor is reshaped row-major into the parameter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UpstreamKey {
    /// The key in the file.
    pub key: String,
    /// The shape the tensor must have in the file.
    pub shape: Vec<usize>,
}

/// [`load_frozen`] with a key *and shape* map: parameter `(name, shape)` is read from
/// `map(name, shape)`. A missing key is [`NnError::MissingKey`]; a tensor whose shape in
/// the file is not the mapped shape is [`NnError::ShapeMismatch`] naming the key, the file,
/// the expected (file-form) shape and the shape found. Nothing changes on error.
pub fn load_frozen_mapped(
    store: &mut ParamStore,
    path: &Path,
    prefix: &str,
    map: impl Fn(&str, &[usize]) -> UpstreamKey,
) -> Result<LoadReport> {
    let report = load_filtered(store, path, |n| under_prefix(n, prefix), map)?;
    store.freeze(prefix);
    Ok(report)
}

fn same_shape(key_map: impl Fn(&str) -> String) -> impl Fn(&str, &[usize]) -> UpstreamKey {
    move |n, shape| UpstreamKey {
        key: key_map(n),
        shape: shape.to_vec(),
    }
}

fn load_filtered(
    store: &mut ParamStore,
    path: &Path,
    keep: impl Fn(&str) -> bool,
    map: impl Fn(&str, &[usize]) -> UpstreamKey,
) -> Result<LoadReport> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let st = SafeTensors::deserialize(&bytes).map_err(st_err(path))?;
    let mut staged = Vec::new();
    let mut used = std::collections::HashSet::new();
    for (name, var) in store.named() {
        if !keep(&name) {
            continue;
        }
        let UpstreamKey { key, shape } = map(&name, var.dims());
        let view = st.tensor(&key).map_err(|_| NnError::MissingKey {
            key: key.clone(),
            file: path.to_path_buf(),
        })?;
        if view.shape() != shape.as_slice() || shape.iter().product::<usize>() != var.elem_count() {
            return Err(NnError::ShapeMismatch {
                key,
                file: path.to_path_buf(),
                expected: shape,
                found: view.shape().to_vec(),
            });
        }
        let t = from_view(&view, store.device(), path)?
            .to_dtype(store.dtype())?
            .reshape(var.dims())?;
        used.insert(key);
        staged.push((name, var, t));
    }
    let mut report = LoadReport::default();
    for (name, var, t) in staged {
        var.set(&t)?;
        report.loaded.push(name);
    }
    let mut unused: Vec<String> = st
        .names()
        .into_iter()
        .filter(|k| !used.contains(*k))
        .map(str::to_string)
        .collect();
    unused.sort();
    report.unused_keys = unused;
    Ok(report)
}

/// Tensor shapes of a safetensors file, by key, read from its header only (the tensor
/// data, possibly gigabytes, is not read). Errors name the file.
pub fn tensor_shapes(path: &Path) -> Result<std::collections::BTreeMap<String, Vec<usize>>> {
    use std::io::Read;
    let bad = |message: String| NnError::BadCheckpoint {
        file: path.to_path_buf(),
        message,
    };
    let mut f = std::fs::File::open(path).map_err(io_err(path))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(io_err(path))?;
    let n = u64::from_le_bytes(len);
    // safetensors caps the header at 100 MB.
    if n > 100_000_000 {
        return Err(bad(format!("header length {n} is not plausible")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(io_err(path))?;
    let v: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(format!("header: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| bad("header is not a JSON object".into()))?;
    let mut out = std::collections::BTreeMap::new();
    for (k, t) in obj {
        if k == "__metadata__" {
            continue;
        }
        let shape = t["shape"]
            .as_array()
            .and_then(|a| {
                a.iter()
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect::<Option<Vec<usize>>>()
            })
            .ok_or_else(|| bad(format!("tensor `{k}`: no integer `shape`")))?;
        out.insert(k.clone(), shape);
    }
    Ok(out)
}

/// A conv patch-embedding weight `[dim, c, p, p]` (SigLIP `patch_embedding.weight`)
/// reshaped into the `[dim, c * p * p]` linear weight of [`crate::VisionEncoder`].
pub fn conv_patch_weight_to_linear(w: &Tensor) -> Result<Tensor> {
    let (d, c, p1, p2) = w.dims4()?;
    Ok(w.contiguous()?.reshape((d, c * p1 * p2))?)
}

/// On resume from the checkpoint taken after step `step`: keeps only the lines of the JSON
/// lines log at `path` whose `"step"` is at most `step`, so the resumed run appends what the
/// interrupted one had logged after its last checkpoint exactly once. A missing log is fine.
pub fn trim_log_to_step(path: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    Ok(valuerl_fs::write(path, kept.as_bytes())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::Init;

    #[test]
    fn atomic_write_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("p.safetensors");
        let dev = Device::Cpu;
        let mut s = ParamStore::new(1, &dev);
        s.var("a", &[2, 2], Init::Normal { std: 1.0 }).unwrap();
        save(&s, &path).unwrap();
        assert!(path.exists());
        assert_eq!(
            std::fs::read_dir(path.parent().unwrap()).unwrap().count(),
            1,
            "no temporary file is left beside the checkpoint"
        );
        let (t, meta) = read_tensors(&path).unwrap();
        assert_eq!(t.len(), 1);
        assert_eq!(meta.get("format").map(String::as_str), Some(FORMAT));
    }
}
