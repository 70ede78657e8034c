//! A loaded frozen vision tower (a pretrained backbone, [`crate::backbone`]): what it is, the
//! fingerprint of its features, where they are cached and how often it ran; and the bilinear
//! resize that feeds it. The model ([`crate::model`]) runs it; the cache
//! ([`crate::features`]) stores what it computes.

use crate::backbone::{Hasher, Tower};
use crate::error::ValueError;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use valuerl_nn::{Device, Tensor};

/// Version of the feature format and preprocessing (part of the fingerprint).
pub const FEATURE_FORMAT: &str = "valuerl-value/features/1 (siglip-normalised, bilinear resize)";

/// What the feature cache did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CacheStats {
    /// Camera streams (one camera of one episode) read from the cache.
    pub hits: u64,
    /// Camera streams computed by the tower (absent, stale or with the cache off).
    pub misses: u64,
    /// Frames run through the tower.
    pub frames_encoded: u64,
}

#[derive(Debug, Default)]
struct Counters {
    hits: AtomicU64,
    misses: AtomicU64,
    frames: AtomicU64,
}

/// A loaded frozen tower: what it is, its fingerprint and where its features are cached.
#[derive(Debug, Clone)]
pub struct FrozenTower {
    /// The resolved tower.
    pub tower: Tower,
    /// Fingerprint of the loaded weights ([`crate::backbone::load_tower`]).
    pub weights: String,
    /// Fingerprint of the features (weights, architecture, input size, format).
    pub fingerprint: String,
    /// Input image side of the dataset frames (`model.vit.image_size`).
    pub input_size: usize,
    /// Frames per tower forward pass.
    pub encode_batch: usize,
    /// Cache directory (`None`: features are computed and held in memory only).
    pub cache_dir: Option<PathBuf>,
    counters: Arc<Counters>,
}

impl FrozenTower {
    /// The tower `tower` with loaded-weights fingerprint `weights`, fed `input_size` frames.
    pub fn new(tower: Tower, weights: String, input_size: usize, encode_batch: usize) -> Self {
        let mut h = Hasher::new();
        h.str(FEATURE_FORMAT);
        h.str(&weights);
        h.str(&serde_json::to_string(&tower.vit).unwrap_or_default());
        h.u64(input_size as u64);
        FrozenTower {
            tower,
            weights,
            fingerprint: h.hex(),
            input_size,
            encode_batch: encode_batch.max(1),
            cache_dir: None,
            counters: Arc::default(),
        }
    }

    /// Counts so far (shared by clones of the model).
    pub fn stats(&self) -> CacheStats {
        CacheStats {
            hits: self.counters.hits.load(Ordering::Relaxed),
            misses: self.counters.misses.load(Ordering::Relaxed),
            frames_encoded: self.counters.frames.load(Ordering::Relaxed),
        }
    }

    pub(crate) fn count_hit(&self) {
        self.counters.hits.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn count_miss(&self) {
        self.counters.misses.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn count_encoded(&self, n: usize) {
        self.counters.frames.fetch_add(n as u64, Ordering::Relaxed);
    }

    /// The directory holding this tower's cached features.
    pub fn dir(&self) -> Option<PathBuf> {
        self.cache_dir.as_ref().map(|d| d.join(&self.fingerprint))
    }
}

/// Bilinear resize (half-pixel centres, edges clamped; PyTorch's `align_corners=False`
/// without antialiasing) as two interpolation matrices.
///
/// Shape: `images [n, c, h, w]` -> `[n, c, size, size]`.
pub fn resize_bilinear(images: &Tensor, size: usize) -> Result<Tensor, ValueError> {
    let (_, _, h, w) = images.dims4()?;
    let ry = resize_matrix(h, size, images.device())?; // [size, h]
    let rx = resize_matrix(w, size, images.device())?; // [size, w]
    let x = images.broadcast_matmul(&rx.t()?)?; // [n, c, h, size]
    Ok(ry.broadcast_matmul(&x)?) // [n, c, size, size]
}

fn resize_matrix(from: usize, to: usize, device: &Device) -> Result<Tensor, ValueError> {
    let mut m = vec![0f32; to * from];
    let scale = from as f64 / to as f64;
    for i in 0..to {
        let src = ((i as f64 + 0.5) * scale - 0.5).clamp(0.0, (from - 1) as f64);
        let i0 = src.floor() as usize;
        let i1 = (i0 + 1).min(from - 1);
        let w1 = (src - i0 as f64) as f32;
        m[i * from + i0] += 1.0 - w1;
        m[i * from + i1] += w1;
    }
    Ok(Tensor::from_vec(m, (to, from), device)?)
}
