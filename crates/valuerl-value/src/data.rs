//! Episodes in memory for training and scoring, and batch assembly.
//!
//! Handling of awkward input (documented behaviour, never a panic):
//! - a dataset without image features, or without a configured camera: an error naming the
//!   dataset and the camera;
//! - an empty episode: skipped (counted in [`LoadedDataset::skipped`]); no usable episode at all
//!   is an error;
//! - a history reaching before the episode start: the first frame is repeated;
//! - `observation.state` is not an input of the estimator by default (as in the paper and the
//!   released code), so NaN there does not affect it; with `model.state_features` the named
//!   low-dimensional features are read, z-scored with the first training dataset's statistics
//!   (non-finite entries become the mean), and a feature missing from a dataset, or of another
//!   width, is an error naming the dataset and the feature.

use crate::config::{StateNorm, ValueConfig};
use crate::error::ValueError;
use crate::features::FeatureTable;
use crate::loaded::{push_view, ViewAt};
pub use crate::loaded::{LoadedDataset, LoadedEpisode, Sample};
use crate::model::Inputs;
use crate::targets::{hl_gauss, remaining_time, value_target};
use rand::Rng;
use std::path::Path;
use valuerl_core::EpisodeMeta;
use valuerl_data::{Dataset, EncodedImage};
use valuerl_nn::{Device, Tensor};

/// Camera names of a dataset's camera features (`observation.images.<cam>`, image or video), in
/// `info.json` order ([`valuerl_data::Info::image_keys`], the order of `Frame::images`).
pub fn dataset_cameras(ds: &Dataset) -> Vec<String> {
    ds.info
        .image_keys()
        .iter()
        .map(|k| k.trim_start_matches("observation.images.").to_string())
        .collect()
}

/// Resolve `cfg.model.cameras` / `history_camera` against a dataset (empty = all / first),
/// and the statistics of `cfg.model.state_features` ([`resolve_state_norm`]).
pub fn resolve_cameras(cfg: &mut ValueConfig, ds: &Dataset) -> Result<(), ValueError> {
    let have = dataset_cameras(ds);
    if have.is_empty() {
        return Err(ValueError::Data {
            path: ds.root.clone(),
            message: "the dataset has no image features (observation.images.*)".into(),
        });
    }
    if cfg.model.cameras.is_empty() {
        cfg.model.cameras = have.clone();
    }
    for c in &cfg.model.cameras {
        if !have.contains(c) {
            return Err(ValueError::Data {
                path: ds.root.clone(),
                message: format!("camera {c:?} is not in the dataset (it has {have:?})"),
            });
        }
    }
    if cfg.model.history_camera.is_empty() {
        cfg.model.history_camera = cfg.model.cameras[0].clone();
    }
    resolve_state_norm(cfg, ds)?;
    if !cfg.model.cameras.contains(&cfg.model.history_camera) {
        return Err(ValueError::config(
            "model.history_camera",
            format!(
                "{:?} is not one of the cameras {:?}",
                cfg.model.history_camera, cfg.model.cameras
            ),
        ));
    }
    Ok(())
}

/// Fill `cfg.model.state_norm` with the per-dimension mean and standard deviation of every
/// `cfg.model.state_features` over all frames of `ds` (kept as is when already resolved for
/// exactly these features, e.g. a fine-tune starting from a trained model). A standard
/// deviation below `1e-3` (a constant dimension) becomes 1.
pub fn resolve_state_norm(cfg: &mut ValueConfig, ds: &Dataset) -> Result<(), ValueError> {
    if cfg.model.state_norm_matches() {
        return Ok(());
    }
    let mut norms = Vec::with_capacity(cfg.model.state_features.len());
    for name in &cfg.model.state_features {
        let mut cols: Vec<Vec<f64>> = Vec::new();
        for e in &ds.episodes {
            for row in read_state_column(ds, e.episode_index, name)? {
                if cols.is_empty() {
                    cols = vec![Vec::new(); row.len()];
                }
                if row.len() != cols.len() {
                    return Err(state_error(ds, name, "rows of different widths"));
                }
                for (c, &x) in cols.iter_mut().zip(&row) {
                    let x = if cfg.model.state_symlog {
                        valuerl_core::stats::symlog(x)
                    } else {
                        x
                    };
                    c.push(f64::from(x));
                }
            }
        }
        if cols.is_empty() {
            return Err(state_error(ds, name, "no frames"));
        }
        let st = valuerl_core::FeatureStats::from_columns(&cols);
        norms.push(StateNorm {
            feature: name.clone(),
            mean: st.mean.iter().map(|&x| x as f32).collect(),
            std: st
                .std
                .iter()
                .map(|&x| if x >= 1e-3 { x as f32 } else { 1.0 })
                .collect(),
            symlog: cfg.model.state_symlog,
        });
    }
    cfg.model.state_norm = norms;
    Ok(())
}

fn state_error(ds: &Dataset, name: &str, what: &str) -> ValueError {
    ValueError::Data {
        path: ds.root.clone(),
        message: format!("model.state_features: feature {name:?}: {what}"),
    }
}

/// One state feature's rows of episode `e`, checked to be a declared per-frame feature.
fn read_state_column(ds: &Dataset, e: usize, name: &str) -> Result<Vec<Vec<f32>>, ValueError> {
    if ds.info.feature(name).is_none() {
        return Err(state_error(ds, name, "not a feature of the dataset"));
    }
    Ok(ds.frame_column_vec(e, name)?)
}

/// The z-scored, concatenated `cfg.model.state_features` of every frame of episode `m`.
fn load_state(
    ds: &Dataset,
    m: &EpisodeMeta,
    cfg: &ValueConfig,
) -> Result<Vec<Vec<f32>>, ValueError> {
    cfg.model.check_state_norm()?;
    let norms = &cfg.model.state_norm;
    let width: usize = norms.iter().map(StateNorm::dim).sum();
    let mut out = vec![Vec::with_capacity(width); m.length];
    for n in norms {
        let rows = read_state_column(ds, m.episode_index, &n.feature)?;
        if rows.len() != m.length {
            return Err(state_error(
                ds,
                &n.feature,
                &format!(
                    "episode {}: {} rows for {} frames",
                    m.episode_index,
                    rows.len(),
                    m.length
                ),
            ));
        }
        for (o, r) in out.iter_mut().zip(&rows) {
            if r.len() != n.dim() {
                return Err(state_error(
                    ds,
                    &n.feature,
                    &format!(
                        "width {} but the model was trained on width {}",
                        r.len(),
                        n.dim()
                    ),
                ));
            }
            n.push_normalized(r, o);
        }
    }
    Ok(out)
}

/// Positions in the dataset's image features of the cameras of `cfg` (already resolved).
pub fn camera_indices(ds: &Dataset, cfg: &ValueConfig) -> Result<Vec<usize>, ValueError> {
    let have = dataset_cameras(ds);
    cfg.model
        .cameras
        .iter()
        .map(|c| {
            have.iter()
                .position(|h| h == c)
                .ok_or_else(|| ValueError::Data {
                    path: ds.root.clone(),
                    message: format!("camera {c:?} is not in the dataset (it has {have:?})"),
                })
        })
        .collect()
}

/// Load one episode (`None` when it is empty).
pub fn load_episode(
    ds: &Dataset,
    m: &EpisodeMeta,
    idx: &[usize],
    cfg: &ValueConfig,
) -> Result<Option<LoadedEpisode>, ValueError> {
    if m.length == 0 {
        return Ok(None);
    }
    let root = &ds.root;
    let size = cfg.model.vit.image_size;
    let frames = ds.episode_images(m.episode_index)?;
    let mut views = Vec::with_capacity(frames.len());
    for (t, f) in frames.into_iter().enumerate() {
        let mut per = Vec::with_capacity(idx.len());
        let mut images: Vec<Option<EncodedImage>> = f.into_iter().map(Some).collect();
        for &i in idx {
            let img = images
                .get_mut(i)
                .and_then(Option::take)
                .ok_or_else(|| ValueError::Data {
                    path: root.clone(),
                    message: format!("episode {} frame {t}: camera {i} missing", m.episode_index),
                })?;
            if img.width as usize != size || img.height as usize != size {
                return Err(ValueError::Data {
                    path: root.clone(),
                    message: format!(
                        "episode {} frame {t}: image is {}x{} but model.vit.image_size is {size}",
                        m.episode_index, img.height, img.width
                    ),
                });
            }
            per.push(img);
        }
        views.push(per);
    }
    let targets = remaining_time(m.length, m.success, cfg.target.c_fail)
        .into_iter()
        .map(|r| value_target(r, cfg.target.t_max) as f32)
        .collect();
    let state = load_state(ds, m, cfg)?;
    Ok(Some(LoadedEpisode {
        meta: m.clone(),
        views,
        targets,
        state,
    }))
}

/// Index in the model's cameras of the history camera.
pub fn history_view(cfg: &ValueConfig) -> usize {
    cfg.model
        .cameras
        .iter()
        .position(|c| *c == cfg.model.history_camera)
        .unwrap_or(0)
}

/// Load every episode of the dataset at `root` with the cameras of `cfg` (already resolved).
pub fn load_dataset(root: &Path, cfg: &ValueConfig) -> Result<LoadedDataset, ValueError> {
    let ds = Dataset::open_with(
        root,
        &valuerl_data::OpenOptions {
            success_column: cfg.target.success_column.clone(),
        },
    )?;
    // Remaining-time targets add the failure penalty to failed episodes (appendix A).
    ds.require_success()?;
    let idx = camera_indices(&ds, cfg)?;
    let mut episodes = Vec::new();
    let mut skipped = 0;
    for m in &ds.episodes {
        match load_episode(&ds, m, &idx, cfg)? {
            Some(e) => episodes.push(e),
            None => skipped += 1,
        }
    }
    if episodes.is_empty() {
        return Err(ValueError::Data {
            path: root.to_path_buf(),
            message: "no non-empty episodes".into(),
        });
    }
    Ok(LoadedDataset {
        root: root.to_path_buf(),
        cameras: cfg.model.cameras.clone(),
        history_view: history_view(cfg),
        image_size: cfg.model.vit.image_size,
        episodes,
        skipped,
    })
}

/// Episode-level train / validation split: episode `e` of dataset `d` is held out when a
/// hash of `(seed, d, e)` falls below `val_fraction`; with at least two episodes and a positive
/// fraction, at least one episode is held out and one kept.
pub fn split(
    n_episodes: usize,
    dataset: usize,
    seed: u64,
    val_fraction: f64,
) -> (Vec<usize>, Vec<usize>) {
    let mut train = Vec::new();
    let mut val = Vec::new();
    for e in 0..n_episodes {
        let h = valuerl_core::rng::mix64(
            valuerl_core::rng::mix64(seed ^ 0x5641_4c49_4400 ^ dataset as u64) ^ e as u64,
        );
        if (h as f64 / u64::MAX as f64) < val_fraction {
            val.push(e);
        } else {
            train.push(e);
        }
    }
    if val_fraction > 0.0 && n_episodes >= 2 {
        if val.is_empty() {
            if let Some(e) = train.pop() {
                val.push(e);
            }
        }
        if train.is_empty() {
            if let Some(e) = val.pop() {
                train.push(e);
            }
        }
    }
    (train, val)
}

/// Draw `n` training samples: a dataset by `ratios`, then a frame uniformly among that
/// dataset's training frames.
pub fn draw_samples(
    rng: &mut impl Rng,
    data: &[LoadedDataset],
    train: &[Vec<usize>],
    ratios: &[f64],
    n: usize,
) -> Vec<Sample> {
    let total: f64 = ratios.iter().sum();
    let frames: Vec<usize> = train
        .iter()
        .zip(data)
        .map(|(eps, d)| eps.iter().map(|&e| d.episodes[e].views.len()).sum())
        .collect();
    (0..n)
        .map(|_| {
            let u: f64 = rng.gen::<f64>() * total;
            let mut acc = 0.0;
            let mut di = ratios.len() - 1;
            for (i, r) in ratios.iter().enumerate() {
                acc += r;
                if u < acc && frames[i] > 0 {
                    di = i;
                    break;
                }
            }
            let mut k = rng.gen_range(0..frames[di].max(1));
            for &e in &train[di] {
                let len = data[di].episodes[e].views.len();
                if k < len {
                    return Sample {
                        dataset: di,
                        episode: e,
                        frame: k,
                    };
                }
                k -= len;
            }
            Sample {
                dataset: di,
                episode: train[di][0],
                frame: 0,
            }
        })
        .collect()
}

/// Turns instructions into `(ids, mask)` tensors.
pub type Tokenize<'a> = dyn Fn(&[&str]) -> Result<(Tensor, Tensor), ValueError> + 'a;

/// Model inputs for `samples`, plus their soft targets `[b, K]` and scalar targets.
pub fn batch(
    data: &[LoadedDataset],
    samples: &[Sample],
    cfg: &ValueConfig,
    tokenize: &Tokenize<'_>,
    device: &Device,
) -> Result<(Inputs, Tensor, Vec<f32>), ValueError> {
    batch_with(data, None, samples, cfg, tokenize, device)
}

/// [`batch`], with the views (current and history) taken from frozen-tower `features` when
/// given: `images [b, V, P, D]`, `history [b, k, P, D]` instead of pixels.
pub fn batch_with(
    data: &[LoadedDataset],
    features: Option<&FeatureTable>,
    samples: &[Sample],
    cfg: &ValueConfig,
    tokenize: &Tokenize<'_>,
    device: &Device,
) -> Result<(Inputs, Tensor, Vec<f32>), ValueError> {
    if let Some(ft) = features {
        return batch_features(data, ft, samples, cfg, tokenize, device);
    }
    let b = samples.len();
    let v = cfg.model.cameras.len();
    let size = cfg.model.vit.image_size;
    let offsets = cfg.model.history.offsets();
    let mut img = Vec::with_capacity(b * v * 3 * size * size);
    let mut hist = Vec::with_capacity(b * offsets.len() * 3 * size * size);
    let mut texts = Vec::with_capacity(b);
    let mut state = Vec::new();
    let mut soft = Vec::with_capacity(b * cfg.model.bins);
    let mut scalar = Vec::with_capacity(b);
    let sigma = cfg
        .target
        .sigma
        .in_value_units(cfg.model.bins, cfg.target.t_max);
    for s in samples {
        let d = &data[s.dataset];
        let ep = &d.episodes[s.episode];
        let at = |c: usize, frame: usize| ViewAt {
            root: &d.root,
            camera: &d.cameras[c],
            episode: ep.meta.episode_index,
            frame,
        };
        for c in 0..v {
            push_view(&mut img, &ep.views[s.frame][c], at(c, s.frame), size)?;
        }
        for &o in &offsets {
            let t = s.frame.saturating_sub(o);
            let h = d.history_view;
            push_view(&mut hist, &ep.views[t][h], at(h, t), size)?;
        }
        texts.push(ep.meta.instruction.as_str());
        state.extend_from_slice(&ep.state[s.frame]);
        let y = ep.targets[s.frame];
        soft.extend(hl_gauss(f64::from(y), cfg.model.bins, sigma));
        scalar.push(y);
    }
    let images = Tensor::from_vec(img, (b, v, 3, size, size), device)?;
    let history = if offsets.is_empty() {
        None
    } else {
        Some(Tensor::from_vec(
            hist,
            (b, offsets.len(), 3, size, size),
            device,
        )?)
    };
    let (text_ids, text_mask) = tokenize(&texts)?;
    let targets = Tensor::from_vec(soft, (b, cfg.model.bins), device)?;
    Ok((
        Inputs {
            images,
            history,
            text_ids,
            text_mask,
            state: state_tensor(state, b, device)?,
        },
        targets,
        scalar,
    ))
}

/// `[b, S]` state rows (`None` when the model has no state features, `S = 0`).
fn state_tensor(state: Vec<f32>, b: usize, device: &Device) -> Result<Option<Tensor>, ValueError> {
    if state.is_empty() || b == 0 {
        return Ok(None);
    }
    let width = state.len() / b;
    Ok(Some(Tensor::from_vec(state, (b, width), device)?))
}

/// Soft and scalar targets of `samples`.
fn targets(
    data: &[LoadedDataset],
    samples: &[Sample],
    cfg: &ValueConfig,
    device: &Device,
) -> Result<(Tensor, Vec<f32>), ValueError> {
    let sigma = cfg
        .target
        .sigma
        .in_value_units(cfg.model.bins, cfg.target.t_max);
    let mut soft = Vec::with_capacity(samples.len() * cfg.model.bins);
    let mut scalar = Vec::with_capacity(samples.len());
    for s in samples {
        let y = data[s.dataset].episodes[s.episode].targets[s.frame];
        soft.extend(hl_gauss(f64::from(y), cfg.model.bins, sigma));
        scalar.push(y);
    }
    let t = Tensor::from_vec(soft, (samples.len(), cfg.model.bins), device)?;
    Ok((t, scalar))
}

fn batch_features(
    data: &[LoadedDataset],
    ft: &FeatureTable,
    samples: &[Sample],
    cfg: &ValueConfig,
    tokenize: &Tokenize<'_>,
    device: &Device,
) -> Result<(Inputs, Tensor, Vec<f32>), ValueError> {
    let b = samples.len();
    let v = cfg.model.cameras.len();
    let offsets = cfg.model.history.offsets();
    let mut cur = Vec::with_capacity(b * v);
    let mut hist = Vec::with_capacity(b * offsets.len());
    let mut texts = Vec::with_capacity(b);
    let mut state = Vec::new();
    for s in samples {
        let d = &data[s.dataset];
        state.extend_from_slice(&d.episodes[s.episode].state[s.frame]);
        for c in 0..v {
            cur.push(ft.frame(data, s.dataset, s.episode, c, s.frame)?);
        }
        for &o in &offsets {
            let t = s.frame.saturating_sub(o);
            hist.push(ft.frame(data, s.dataset, s.episode, d.history_view, t)?);
        }
        texts.push(d.episodes[s.episode].meta.instruction.as_str());
    }
    let stack = |parts: &[Tensor], n: usize| -> Result<Tensor, ValueError> {
        let t = Tensor::cat(parts, 0)?.to_device(device)?; // [b * n, P, D]
        let (_, p, dt) = t.dims3()?;
        Ok(t.reshape((b, n, p, dt))?)
    };
    let images = stack(&cur, v)?;
    let history = if offsets.is_empty() {
        None
    } else {
        Some(stack(&hist, offsets.len())?)
    };
    let (text_ids, text_mask) = tokenize(&texts)?;
    let (targets, scalar) = targets(data, samples, cfg, device)?;
    Ok((
        Inputs {
            images,
            history,
            text_ids,
            text_mask,
            state: state_tensor(state, b, device)?,
        },
        targets,
        scalar,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_deterministic_and_nonempty() {
        let (t, v) = split(20, 0, 3, 0.2);
        assert_eq!(split(20, 0, 3, 0.2), (t.clone(), v.clone()));
        assert_eq!(t.len() + v.len(), 20);
        assert!(!v.is_empty() && !t.is_empty());
        let (t, v) = split(2, 0, 3, 0.01);
        assert_eq!((t.len(), v.len()), (1, 1));
        let (t, v) = split(5, 0, 3, 0.0);
        assert_eq!((t.len(), v.len()), (5, 0));
    }
}
