//! Frozen-tower features and their on-disk cache (issue 3).
//!
//! With a pretrained backbone ([`crate::backbone`]) the vision tower is frozen, so the
//! features of a frame never change: each camera stream of each episode is encoded once
//! ([`crate::ValueEstimator::encode_frames`]) and training batches, validation and
//! annotation read features instead of running the tower (paper §3.1: the estimator's
//! trainable part is the head on top of the backbone).
//!
//! Cache layout, under the cache directory (`model.backbone.cache_dir`, default
//! `<run>/feature_cache`):
//!
//! ```text
//! <cache>/<fingerprint>/tower.json                  what the fingerprint stands for
//! <cache>/<fingerprint>/<stream>.safetensors        `features` [T, P, D] (f32) of one
//!                                                    camera of one episode
//! ```
//!
//! `fingerprint` hashes the tower's loaded weights (names, shapes, values), its resolved
//! architecture, the input image size and the feature format, so another checkpoint, prefix,
//! image size or resize rule never reads stale features. `stream` hashes the camera's frames
//! as stored (every encoded image byte, the frame count and the image size), so the entry is keyed by content: a
//! regenerated dataset at the same path misses, and a copy of a dataset (the pipeline's
//! `annotated/` copies) hits. Each file's metadata also records the dataset root, episode
//! index and camera it was first computed for. Files are written atomically (a temporary
//! file and a rename); a file that cannot be read back or has the wrong shape is recomputed
//! and replaced.

use crate::backbone::Hasher;
use crate::error::ValueError;
use crate::loaded::{push_view, LoadedDataset, LoadedEpisode, Sample, ViewAt};
use crate::model::ValueEstimator;
pub use crate::tower::{resize_bilinear, CacheStats, FrozenTower, FEATURE_FORMAT};
use std::collections::HashMap;
use std::path::Path;
use valuerl_nn::{Device, Tensor};

fn stream_key(ep: &LoadedEpisode, camera: usize, size: usize) -> String {
    let mut h = Hasher::new();
    h.u64(ep.views.len() as u64);
    h.u64(size as u64);
    for f in &ep.views {
        h.bytes(&f[camera].content_key());
    }
    h.hex()
}

fn read_cached(path: &Path, frames: usize) -> Option<Tensor> {
    let (tensors, _) = valuerl_nn::checkpoint::read_tensors(path).ok()?;
    let (_, t) = tensors.into_iter().find(|(n, _)| n == "features")?;
    (t.rank() == 3 && t.dim(0).ok()? == frames).then_some(t)
}

fn write_manifest(dir: &Path, f: &FrozenTower) -> Result<(), ValueError> {
    let path = dir.join("tower.json");
    if path.exists() {
        return Ok(());
    }
    let m = serde_json::json!({
        "format": FEATURE_FORMAT,
        "fingerprint": f.fingerprint,
        "weights": f.weights,
        "tower": f.tower,
        "input_size": f.input_size,
    });
    let bytes = serde_json::to_vec_pretty(&m).map_err(|e| ValueError::Data {
        path: path.clone(),
        message: e.to_string(),
    })?;
    Ok(valuerl_fs::write(&path, &bytes)?)
}

/// Features `[T, P, D]` of every camera of one episode (in the model's camera order), read
/// from the cache or computed by the tower (and then cached). `root` is recorded in the
/// cache files' metadata only.
pub fn episode_features(
    model: &ValueEstimator,
    root: &Path,
    ep: &LoadedEpisode,
) -> Result<Vec<Tensor>, ValueError> {
    let Some(f) = model.frozen() else {
        return Err(ValueError::config(
            "model.backbone",
            "features need a frozen pretrained backbone",
        ));
    };
    let size = f.input_size;
    let n_cams = ep.views.first().map_or(0, Vec::len);
    let dir = f.dir();
    if let Some(d) = &dir {
        std::fs::create_dir_all(d).map_err(ValueError::io(d))?;
        write_manifest(d, f)?;
    }
    let mut out = Vec::with_capacity(n_cams);
    for c in 0..n_cams {
        let camera = model
            .config()
            .cameras
            .get(c)
            .cloned()
            .unwrap_or_else(|| c.to_string());
        let key = stream_key(ep, c, size);
        let path = dir.as_ref().map(|d| d.join(format!("{key}.safetensors")));
        if let Some(t) = path.as_deref().and_then(|p| read_cached(p, ep.views.len())) {
            f.count_hit();
            out.push(t);
            continue;
        }
        f.count_miss();
        let mut parts = Vec::new();
        for (k, chunk) in ep.views.chunks(f.encode_batch).enumerate() {
            let mut px = Vec::with_capacity(chunk.len() * 3 * size * size);
            for (j, frame) in chunk.iter().enumerate() {
                let at = ViewAt {
                    root,
                    camera: &camera,
                    episode: ep.meta.episode_index,
                    frame: k * f.encode_batch + j,
                };
                push_view(&mut px, &frame[c], at, size)?;
            }
            let x = Tensor::from_vec(px, (chunk.len(), 3, size, size), &Device::Cpu)?;
            parts.push(model.encode_frames(&x)?);
        }
        let t = Tensor::cat(&parts, 0)?;
        if let Some(p) = &path {
            let meta = HashMap::from([
                ("format".to_string(), FEATURE_FORMAT.to_string()),
                ("fingerprint".to_string(), f.fingerprint.clone()),
                ("dataset".to_string(), root.display().to_string()),
                (
                    "episode_index".to_string(),
                    ep.meta.episode_index.to_string(),
                ),
                ("camera".to_string(), camera.clone()),
                ("frames".to_string(), ep.views.len().to_string()),
            ]);
            valuerl_nn::checkpoint::write_tensors(p, &[("features".to_string(), t.clone())], meta)?;
        }
        out.push(t);
    }
    Ok(out)
}

/// Per-camera features of loaded episodes: `[dataset][episode]` -> one `[T, P, D]` tensor per
/// camera (`None` for episodes not computed).
#[derive(Debug, Clone, Default)]
pub struct FeatureTable {
    table: Vec<Vec<Option<Vec<Tensor>>>>,
}

impl FeatureTable {
    /// Features of every episode of `data` (`only`: just the episodes these samples touch).
    pub fn compute(
        model: &ValueEstimator,
        data: &[LoadedDataset],
        only: Option<&[Sample]>,
    ) -> Result<Self, ValueError> {
        let mut table: Vec<Vec<Option<Vec<Tensor>>>> =
            data.iter().map(|d| vec![None; d.episodes.len()]).collect();
        let wanted = |d: usize, e: usize| {
            only.is_none_or(|s| s.iter().any(|s| s.dataset == d && s.episode == e))
        };
        for (d, ds) in data.iter().enumerate() {
            for (e, ep) in ds.episodes.iter().enumerate() {
                if wanted(d, e) {
                    table[d][e] = Some(episode_features(model, &ds.root, ep)?);
                }
            }
        }
        Ok(FeatureTable { table })
    }

    /// Features `[1, P, D]` of camera `camera` at `frame` of episode `e` of dataset `d`.
    pub fn frame(
        &self,
        data: &[LoadedDataset],
        d: usize,
        e: usize,
        camera: usize,
        frame: usize,
    ) -> Result<Tensor, ValueError> {
        let t = self
            .table
            .get(d)
            .and_then(|x| x.get(e))
            .and_then(Option::as_ref)
            .and_then(|cams| cams.get(camera))
            .ok_or_else(|| ValueError::Data {
                path: data.get(d).map(|x| x.root.clone()).unwrap_or_default(),
                message: format!("no features computed for episode {e} camera {camera}"),
            })?;
        Ok(t.narrow(0, frame, 1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_is_identity_at_the_same_size_and_keeps_constants() {
        let x = Tensor::from_vec(
            (0..2 * 3 * 4 * 4).map(|i| i as f32).collect::<Vec<_>>(),
            (2, 3, 4, 4),
            &Device::Cpu,
        )
        .unwrap();
        let same = resize_bilinear(&x, 4).unwrap();
        let a: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = same.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b);
        let c = Tensor::full(0.25f32, (1, 3, 6, 6), &Device::Cpu).unwrap();
        let up: Vec<f32> = resize_bilinear(&c, 9)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(up.len(), 3 * 81);
        assert!(up.iter().all(|v| (v - 0.25).abs() < 1e-6));
        // 2 -> 4 along a row [0, 1]: PyTorch gives [0, 0.25, 0.75, 1].
        let r = Tensor::from_vec(vec![0f32, 1.0, 0.0, 1.0], (1, 1, 2, 2), &Device::Cpu).unwrap();
        let row: Vec<f32> = resize_bilinear(&r, 4)
            .unwrap()
            .narrow(2, 0, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(row, vec![0.0, 0.25, 0.75, 1.0]);
    }
}
