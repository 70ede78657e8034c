//! Episodes in memory for policy training, action chunks and normalisation.
//!
//! Handling of awkward input (documented behaviour, never a panic):
//! - NaN or infinity in `observation.state`, `observation.environment_state` or `action`:
//!   an error naming the dataset, episode, frame and column;
//! - a value-guided variant on a dataset without the label column, or a label outside
//!   {0, 1, 2}: an error naming the column and the command that writes it;
//! - an empty episode: skipped (counted); no usable episode at all is an error;
//! - datasets whose state, object-state or action widths differ: an error naming both;
//! - the chunk at the end of an episode: padded with the last action, padded steps masked
//!   out of the loss (LeRobot's `action_is_pad`).

use crate::config::PolicyConfig;
use crate::error::PolicyError;
use crate::model::ContextInputs;
use crate::prompt::{prompt, quality_of_label, Quality};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use valuerl_core::EpisodeMeta;
use valuerl_data::{Dataset, ENV_STATE};
use valuerl_nn::{Device, Tensor};

/// One episode's per-frame inputs and actions.
#[derive(Debug, Clone)]
pub struct PolicyEpisode {
    /// Ground truth and provenance.
    pub meta: EpisodeMeta,
    /// `observation.state` per frame.
    pub state: Vec<Vec<f32>>,
    /// `observation.environment_state` per frame (empty rows when the dataset has none).
    pub environment_state: Vec<Vec<f32>>,
    /// `action` per frame.
    pub action: Vec<Vec<f32>>,
    /// Quality label per frame (value-guided variants).
    pub quality: Option<Vec<Quality>>,
    /// `views[t][c]`: camera `c` of frame `t`, RGB8 HWC (empty when images are not used).
    pub views: Vec<Vec<Vec<u8>>>,
}

/// Datasets in memory.
#[derive(Debug, Clone)]
pub struct PolicyData {
    /// Dataset roots, in the order given.
    pub roots: Vec<PathBuf>,
    /// Usable episodes of all datasets.
    pub episodes: Vec<PolicyEpisode>,
    /// Empty episodes skipped.
    pub skipped: usize,
    /// Action width.
    pub action_dim: usize,
    /// Robot-state width.
    pub state_dim: usize,
    /// Object-state width (0 when absent).
    pub env_dim: usize,
    /// Cameras in model order (empty when images are not used).
    pub cameras: Vec<String>,
    /// Image side in pixels.
    pub image_size: usize,
}

fn check_finite(rows: &[Vec<f32>], root: &Path, e: usize, column: &str) -> Result<(), PolicyError> {
    for (t, r) in rows.iter().enumerate() {
        if let Some(d) = r.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::data(
                root,
                format!("episode {e} frame {t}: {column}[{d}] is {}", r[d]),
            ));
        }
    }
    Ok(())
}

/// Load every episode of `roots` with what `cfg` needs (images only when the model uses them;
/// the quality column only for value-guided variants). Cameras are resolved on `cfg`.
pub fn load(roots: &[PathBuf], cfg: &mut PolicyConfig) -> Result<PolicyData, PolicyError> {
    if roots.is_empty() {
        return Err(PolicyError::config("dataset", "give at least one dataset"));
    }
    let mut out = PolicyData {
        roots: roots.to_vec(),
        episodes: Vec::new(),
        skipped: 0,
        action_dim: 0,
        state_dim: 0,
        env_dim: 0,
        cameras: Vec::new(),
        image_size: 0,
    };
    for (d, root) in roots.iter().enumerate() {
        let ds = Dataset::open(root)?;
        let dim = |name: &str| {
            ds.info
                .feature(name)
                .and_then(|f| f.shape.first().copied())
                .unwrap_or(0)
        };
        let (a, s, e) = (dim("action"), dim("observation.state"), dim(ENV_STATE));
        if d == 0 {
            (out.action_dim, out.state_dim, out.env_dim) = (a, s, e);
        } else if (a, s, e) != (out.action_dim, out.state_dim, out.env_dim) {
            return Err(PolicyError::data(
                root,
                format!(
                    "action/state/environment_state widths {a}/{s}/{e} differ from {}'s {}/{}/{}",
                    roots[0].display(),
                    out.action_dim,
                    out.state_dim,
                    out.env_dim
                ),
            ));
        }
        if cfg.model.use_environment_state && e == 0 {
            return Err(PolicyError::data(
                root,
                format!("the model uses {ENV_STATE} but the dataset has no such feature"),
            ));
        }
        let mut cam_index = Vec::new();
        if cfg.model.use_images {
            let keys = ds.info.image_keys();
            // `Frame::images` follow `Info::image_keys` (info.json order), read by name.
            let have: Vec<String> = keys
                .iter()
                .map(|k| k.trim_start_matches("observation.images.").to_string())
                .collect();
            if cfg.model.cameras.is_empty() {
                cfg.model.cameras = have.clone();
            }
            for c in &cfg.model.cameras {
                let Some(i) = have.iter().position(|h| h == c) else {
                    return Err(PolicyError::data(
                        root,
                        format!("no camera {c:?} (the dataset has {have:?})"),
                    ));
                };
                cam_index.push(i);
            }
            out.cameras = cfg.model.cameras.clone();
            out.image_size = cfg.model.vit.image_size;
        }
        let needs_quality = cfg.variant.quality_conditioned();
        for ep_i in 0..ds.len() {
            let ep = ds.episode(ep_i, cfg.model.use_images)?;
            if ep.frames.is_empty() {
                out.skipped += 1;
                continue;
            }
            let state: Vec<Vec<f32>> = ep.frames.iter().map(|f| f.state.clone()).collect();
            let env: Vec<Vec<f32>> = ep
                .frames
                .iter()
                .map(|f| f.environment_state.clone())
                .collect();
            let action: Vec<Vec<f32>> = ep.frames.iter().map(|f| f.action.clone()).collect();
            check_finite(&state, root, ep_i, "observation.state")?;
            check_finite(&action, root, ep_i, "action")?;
            if cfg.model.use_environment_state {
                check_finite(&env, root, ep_i, ENV_STATE)?;
            }
            let quality = if needs_quality {
                let col = ds
                    .frame_column_f64(ep_i, &cfg.quality_column)
                    .map_err(|err| {
                        PolicyError::data(
                            root,
                            format!(
                            "variant {} needs the per-frame column {:?} ({err}); write it with \
                             `valuerl quality label --dataset {}`",
                            cfg.variant,
                            cfg.quality_column,
                            root.display()
                        ),
                        )
                    })?;
                let mut q = Vec::with_capacity(col.len());
                for (t, v) in col.iter().enumerate() {
                    q.push(quality_of_label(*v).ok_or_else(|| {
                        PolicyError::data(
                            root,
                            format!(
                                "episode {ep_i} frame {t}: {:?} is {v}, expected 0, 1 or 2",
                                cfg.quality_column
                            ),
                        )
                    })?);
                }
                Some(q)
            } else {
                None
            };
            let mut views = Vec::new();
            if cfg.model.use_images {
                for (t, f) in ep.frames.iter().enumerate() {
                    let mut row = Vec::with_capacity(cam_index.len());
                    for &c in &cam_index {
                        let img = f.images.get(c).ok_or_else(|| {
                            PolicyError::data(
                                root,
                                format!("episode {ep_i} frame {t}: missing image {c}"),
                            )
                        })?;
                        if img.width as usize != out.image_size
                            || img.height as usize != out.image_size
                        {
                            return Err(PolicyError::data(
                                root,
                                format!(
                                    "episode {ep_i} frame {t}: image is {}x{}, the model expects {}x{}",
                                    img.width, img.height, out.image_size, out.image_size
                                ),
                            ));
                        }
                        row.push(img.rgb.clone());
                    }
                    views.push(row);
                }
            }
            out.episodes.push(PolicyEpisode {
                meta: ep.meta,
                state,
                environment_state: env,
                action,
                quality,
                views,
            });
        }
    }
    if out.episodes.is_empty() {
        return Err(PolicyError::data(
            &roots[0],
            "no non-empty episode to train on",
        ));
    }
    Ok(out)
}

pub use valuerl_core::stats::{symexp, symlog};

/// Per-dimension z-score statistics, optionally of the [`symlog`] of the values.
#[derive(Debug, Clone, PartialEq)]
pub struct ZScore {
    /// Means.
    pub mean: Vec<f32>,
    /// Standard deviations (at least 1e-3, so constant dimensions map to 0).
    pub std: Vec<f32>,
    /// Values pass through [`symlog`] before the z-score (and [`symexp`] after un-scoring);
    /// the statistics are those of the transformed values.
    pub symlog: bool,
}

impl ZScore {
    /// Statistics of `rows` (every row of width `dim`).
    pub fn fit<'a>(rows: impl Iterator<Item = &'a Vec<f32>>, dim: usize) -> Self {
        Self::fit_with(rows, dim, false)
    }

    /// Statistics of `rows`, of their [`symlog`] when `symlog`.
    pub fn fit_with<'a>(
        rows: impl Iterator<Item = &'a Vec<f32>>,
        dim: usize,
        symlog_values: bool,
    ) -> Self {
        let mut n = 0f64;
        let mut s = vec![0f64; dim];
        let mut s2 = vec![0f64; dim];
        for r in rows {
            n += 1.0;
            for (d, &v) in r.iter().enumerate().take(dim) {
                let v = if symlog_values { symlog(v) } else { v };
                s[d] += f64::from(v);
                s2[d] += f64::from(v) * f64::from(v);
            }
        }
        let n = n.max(1.0);
        let mean: Vec<f64> = s.iter().map(|x| x / n).collect();
        let std = s2
            .iter()
            .zip(&mean)
            .map(|(q, m)| ((q / n - m * m).max(0.0).sqrt().max(1e-3)) as f32)
            .collect();
        ZScore {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
            symlog: symlog_values,
        }
    }
    /// `(x - mean) / std` (of `symlog(x)` when [`ZScore::symlog`]).
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(&v, (m, s))| {
                let v = if self.symlog { symlog(v) } else { v };
                (v - m) / s
            })
            .collect()
    }
    /// `x * std + mean` (through [`symexp`] when [`ZScore::symlog`]).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| {
                let y = v * s + m;
                if self.symlog {
                    symexp(y)
                } else {
                    y
                }
            })
            .collect()
    }
}

/// Normalisation of every low-dimensional feature (stored in the checkpoint).
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// `observation.state`.
    pub state: ZScore,
    /// `observation.environment_state` (empty when absent).
    pub environment_state: ZScore,
    /// `action`.
    pub action: ZScore,
}

impl Normalizer {
    /// Statistics over the episodes `eps` of `data`; `symlog` (the model's
    /// [`crate::config::PolicyModelConfig::symlog`]) scores the object state and the actions
    /// after [`symlog`].
    pub fn fit(data: &PolicyData, eps: &[usize], symlog: bool) -> Self {
        let all = || eps.iter().map(|&e| &data.episodes[e]);
        Normalizer {
            state: ZScore::fit(all().flat_map(|e| e.state.iter()), data.state_dim),
            environment_state: ZScore::fit_with(
                all().flat_map(|e| e.environment_state.iter()),
                data.env_dim,
                symlog,
            ),
            action: ZScore::fit_with(all().flat_map(|e| e.action.iter()), data.action_dim, symlog),
        }
    }
}

/// Split episodes into (train, validation) by a seeded shuffle; at least one training episode,
/// and one validation episode when `fraction > 0` and there are two or more episodes.
pub fn split(n: usize, seed: u64, fraction: f64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    let mut rng = valuerl_core::rng::stream_rng(valuerl_core::rng::mix64(seed ^ 0x0073_706c_6974));
    for i in (1..n).rev() {
        let j = rng.gen_range(0..=i);
        idx.swap(i, j);
    }
    let mut k = (n as f64 * fraction).round() as usize;
    if fraction > 0.0 && n >= 2 {
        k = k.max(1);
    }
    k = k.min(n.saturating_sub(1));
    let mut val = idx[..k].to_vec();
    let mut train = idx[k..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

/// An action dimension that takes exactly two values in the data (a gripper's open / close
/// command): a policy snaps its output to the nearer of the two, as the teleoperator who
/// recorded the data only ever commanded one or the other. Without this, a regressor
/// averaging "close" and "open" commands in similar states outputs a half-closed gripper
/// that never crosses the grasp or release threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinaryAction {
    /// Action dimension.
    pub dim: usize,
    /// The lower recorded value.
    pub low: f32,
    /// The higher recorded value.
    pub high: f32,
}

impl BinaryAction {
    /// `v` snapped to `low` or `high` (the midpoint goes to `high`).
    pub fn snap(&self, v: f32) -> f32 {
        if v >= 0.5 * (self.low + self.high) {
            self.high
        } else {
            self.low
        }
    }
}

/// The two-valued action dimensions of `data` (see [`BinaryAction`]).
pub fn binary_actions(data: &PolicyData) -> Vec<BinaryAction> {
    let mut out = Vec::new();
    for d in 0..data.action_dim {
        let mut vals: Vec<f32> = Vec::with_capacity(2);
        let mut two = true;
        'eps: for e in &data.episodes {
            for a in &e.action {
                let v = a[d];
                if !vals.contains(&v) {
                    if vals.len() == 2 {
                        two = false;
                        break 'eps;
                    }
                    vals.push(v);
                }
            }
        }
        if two && vals.len() == 2 {
            let (low, high) = (vals[0].min(vals[1]), vals[0].max(vals[1]));
            out.push(BinaryAction { dim: d, low, high });
        }
    }
    out
}

/// One training sample: frame `t` of episode `episode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Index into [`PolicyData::episodes`].
    pub episode: usize,
    /// Frame.
    pub t: usize,
}

/// `n` samples uniform over the frames of `eps` (none when `eps` holds no frame).
pub fn draw_samples(rng: &mut impl Rng, data: &PolicyData, eps: &[usize], n: usize) -> Vec<Sample> {
    let total: usize = eps
        .iter()
        .filter_map(|&e| data.episodes.get(e))
        .map(|e| e.action.len())
        .sum();
    let Some(&first) = eps.first() else {
        return Vec::new();
    };
    if total == 0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let mut k = rng.gen_range(0..total.max(1));
            for &e in eps {
                let len = data.episodes.get(e).map_or(0, |x| x.action.len());
                if k < len {
                    return Sample { episode: e, t: k };
                }
                k -= len;
            }
            Sample {
                episode: first,
                t: 0,
            }
        })
        .collect()
}

/// A batch: the context inputs, the normalised action chunks `[b, H, A]` and the pad mask
/// `[b, H, 1]` (1 = real step).
#[derive(Debug, Clone)]
pub struct Batch {
    /// Context inputs.
    pub context: ContextInputs,
    /// Normalised target chunks `[b, H, A]`.
    pub actions: Tensor,
    /// `[b, H, 1]`, 1 where the step lies inside the episode.
    pub mask: Tensor,
}

/// Turns prompts into `(ids, mask)` tensors.
pub type Tokenize<'a> = dyn Fn(&[&str]) -> Result<(Tensor, Tensor), PolicyError> + 'a;

/// The index of `p` among the batch's distinct `prompts`, appending it when new.
pub fn prompt_slot(prompts: &mut Vec<String>, p: String) -> u32 {
    match prompts.iter().position(|x| *x == p) {
        Some(i) => i as u32,
        None => {
            prompts.push(p);
            (prompts.len() - 1) as u32
        }
    }
}

/// Assemble the batch for `samples` with per-sample prompt qualities (`None`: no prompt, BC).
pub fn batch(
    data: &PolicyData,
    samples: &[Sample],
    qualities: &[Option<Quality>],
    norm: &Normalizer,
    cfg: &PolicyConfig,
    tokenize: &Tokenize<'_>,
    device: &Device,
) -> Result<Batch, PolicyError> {
    let b = samples.len();
    let h = cfg.model.horizon;
    let a = data.action_dim;
    let mut state = Vec::with_capacity(b * data.state_dim);
    let mut env = Vec::with_capacity(b * data.env_dim);
    let mut acts = Vec::with_capacity(b * h * a);
    let mut mask = Vec::with_capacity(b * h);
    let mut imgs = Vec::new();
    let mut prompts: Vec<String> = Vec::new();
    let mut index = Vec::with_capacity(b);
    let mut instruction_index = Vec::with_capacity(b);
    for (s, q) in samples.iter().zip(qualities) {
        let ep = &data.episodes[s.episode];
        state.extend(norm.state.normalize(&ep.state[s.t]));
        if cfg.model.use_environment_state {
            env.extend(norm.environment_state.normalize(&ep.environment_state[s.t]));
        }
        let len = ep.action.len();
        for k in 0..h {
            let t = (s.t + k).min(len - 1);
            acts.extend(norm.action.normalize(&ep.action[t]));
            mask.push(if s.t + k < len { 1f32 } else { 0.0 });
        }
        if cfg.model.use_images {
            for v in &ep.views[s.t] {
                push_chw(&mut imgs, v, data.image_size);
            }
        }
        let i = prompt_slot(&mut prompts, prompt(&ep.meta.instruction, *q));
        index.push(i);
        instruction_index.push(if cfg.quality_picks_mode() {
            prompt_slot(&mut prompts, prompt(&ep.meta.instruction, None))
        } else {
            i
        });
    }
    let refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
    let (prompt_ids, prompt_mask) = tokenize(&refs)?;
    let context = ContextInputs {
        state: Tensor::from_vec(state, (b, data.state_dim), device)?,
        environment_state: if cfg.model.use_environment_state {
            Some(Tensor::from_vec(env, (b, data.env_dim), device)?)
        } else {
            None
        },
        images: if cfg.model.use_images {
            let s = data.image_size;
            Some(Tensor::from_vec(
                imgs,
                (b, data.cameras.len(), 3, s, s),
                device,
            )?)
        } else {
            None
        },
        prompt_ids,
        prompt_mask,
        prompt_index: Tensor::from_vec(index, b, device)?,
        instruction_index: Tensor::from_vec(instruction_index, b, device)?,
    };
    Ok(Batch {
        context,
        actions: Tensor::from_vec(acts, (b, h, a), device)?,
        mask: Tensor::from_vec(mask, (b, h, 1), device)?,
    })
}

/// Append an RGB8 HWC image as CHW floats in `[0, 1]`.
pub fn push_chw(out: &mut Vec<f32>, rgb: &[u8], size: usize) {
    for c in 0..3 {
        for p in 0..size * size {
            out.push(f32::from(rgb.get(p * 3 + c).copied().unwrap_or(0)) / 255.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zscore_round_trip_and_constant_dims() {
        let rows = [vec![1.0, 5.0], vec![3.0, 5.0]];
        let z = ZScore::fit(rows.iter(), 2);
        assert_eq!(z.mean, vec![2.0, 5.0]);
        assert_eq!(z.std, vec![1.0, 1e-3]);
        assert_eq!(z.normalize(&[3.0, 5.0]), vec![1.0, 0.0]);
        assert_eq!(z.unnormalize(&[1.0, 0.0]), vec![3.0, 5.0]);
        // symlog: fine values keep their resolution, large ones are compressed; exact inverse.
        let rows = [vec![-15.0, 0.3], vec![15.0, -0.3]];
        let z = ZScore::fit_with(rows.iter(), 2, true);
        assert!((z.std[0] - 15f32.ln_1p()).abs() < 1e-5);
        let back = z.unnormalize(&z.normalize(&[4.0, -0.1]));
        assert!((back[0] - 4.0).abs() < 1e-4 && (back[1] + 0.1).abs() < 1e-5);
    }

    #[test]
    fn split_is_deterministic() {
        let (t, v) = split(10, 1, 0.2);
        assert_eq!((t.len(), v.len()), (8, 2));
        assert_eq!(split(10, 1, 0.2), (t, v));
        assert_eq!(split(1, 1, 0.5), (vec![0], vec![]));
    }
}
