//! Annotation: run the estimator on every frame and write its prediction, unsmoothed, as
//! `value_raw` (what the reliability metrics of section 3.4 score); then, after the released
//! code, take every n-th frame of it (plus the last), fill in by cubic spline, smooth
//! (Savitzky-Golay window 21, order 3, or off), clamp to `[0, 1]`, and write that as
//! per-frame `value` (what the quality labels use) and `remaining_time_frames`
//! (`(1 - value) * T_max`). Every existing column is kept.

use crate::config::ValueConfig;
use crate::data::{LoadedDataset, Sample};
use crate::error::ValueError;
use crate::model::ValueEstimator;
use crate::spline::cubic_spline_fill;
use crate::train::predict;
use std::collections::BTreeMap;
use std::path::Path;
use valuerl_core::Shard;
use valuerl_data::{add_frame_columns, ColumnValues, Dataset};
use valuerl_nn::Device;

/// Frames scored for an episode of `len` frames: `0, n, 2n, ..` and the last.
pub fn scored_frames(len: usize, every: usize) -> Vec<usize> {
    let mut f: Vec<usize> = (0..len).step_by(every.max(1)).collect();
    if len > 0 && f.last() != Some(&(len - 1)) {
        f.push(len - 1);
    }
    f
}

/// An episode's value curves.
#[derive(Debug, Clone, PartialEq)]
pub struct Curves {
    /// The estimator's prediction at every frame, unsmoothed (`value_raw`).
    pub raw: Vec<f64>,
    /// The annotation curve (`value`): `raw` at [`scored_frames`], spline-filled, smoothed
    /// and clamped to `[0, 1]` ([`fill_and_smooth`]).
    pub smoothed: Vec<f64>,
}

/// The value curves of one loaded episode: the prediction at every frame and the annotation
/// curve made from it.
pub fn episode_curves(
    model: &ValueEstimator,
    data: &[LoadedDataset],
    d: usize,
    e: usize,
    cfg: &ValueConfig,
    device: &Device,
) -> Result<Curves, ValueError> {
    let n = data[d].episodes[e].views.len();
    let samples: Vec<Sample> = (0..n)
        .map(|t| Sample {
            dataset: d,
            episode: e,
            frame: t,
        })
        .collect();
    let raw = predict(model, data, &samples, cfg, device)?;
    let smoothed = fill_and_smooth(&raw, cfg)?;
    Ok(Curves { raw, smoothed })
}

/// The released code's annotation of a dense prediction `raw`: keep the frames
/// [`scored_frames`] (every `annotate.every`-th and the last), fill in by cubic spline,
/// smooth with `annotate.smoothing` and clamp to `[0, 1]`.
pub fn fill_and_smooth(raw: &[f64], cfg: &ValueConfig) -> Result<Vec<f64>, ValueError> {
    let frames = scored_frames(raw.len(), cfg.annotate.every);
    let xs: Vec<f64> = frames.iter().map(|&t| t as f64).collect();
    let ys: Vec<f64> = frames.iter().map(|&t| raw[t]).collect();
    let dense = cubic_spline_fill(&xs, &ys, raw.len());
    let smoothed = valuerl_metrics::smooth(&dense, &cfg.annotate.smoothing)?;
    Ok(smoothed.into_iter().map(|x| x.clamp(0.0, 1.0)).collect())
}

/// What annotation wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotateSummary {
    /// Episodes annotated.
    pub episodes: usize,
    /// Frames annotated.
    pub frames: usize,
    /// Frames the annotation curve was made from (before spline fill); the model scores
    /// every frame for `value_raw`.
    pub scored: usize,
    /// The annotation settings used: the config's windows at the dataset's fps, with the
    /// overrides ([`windows_at`]).
    pub used: crate::config::AnnotateConfig,
}

/// Overrides of the annotation windows, in frames at the dataset's own rate (the CLI's
/// `--every` / `--smooth`); `None` keeps the config's 30 Hz window converted to the dataset's
/// fps.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WindowOverrides {
    /// Frames between the points the annotation curve is made from.
    pub every: Option<usize>,
    /// Smoothing of the filled-in curve.
    pub smoothing: Option<valuerl_metrics::Smoothing>,
}

/// The annotation settings used on a dataset recorded at `fps` frames per second: the
/// config's 30 Hz windows converted ([`crate::config::AnnotateConfig::at_fps`]), then the
/// overrides (frames at `fps`) applied.
pub fn windows_at(
    cfg: &ValueConfig,
    fps: u32,
    overrides: WindowOverrides,
    root: &Path,
) -> Result<ValueConfig, ValueError> {
    let rate = valuerl_core::time::Fps::new(f64::from(fps)).ok_or_else(|| ValueError::Data {
        path: root.to_path_buf(),
        message: format!("meta/info.json: fps {fps} (must be between 1 and 10000)"),
    })?;
    let mut out = cfg.clone();
    out.annotate = cfg.annotate.at_fps(rate);
    if let Some(e) = overrides.every {
        out.annotate.every = e.max(1);
    }
    if let Some(s) = overrides.smoothing {
        out.annotate.smoothing = s;
    }
    Ok(out)
}

/// Annotate the dataset at `root` in place. Episodes are loaded one at a time. The windows
/// are converted to the dataset's fps ([`windows_at`]). The same as [`predict_episodes`] on
/// every shard of the dataset followed by [`write_annotation`].
pub fn annotate_dataset(
    model: &ValueEstimator,
    cfg: &ValueConfig,
    root: &Path,
    overrides: WindowOverrides,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<AnnotateSummary, ValueError> {
    let ds = Dataset::open(root)?;
    let cfg = &windows_at(cfg, ds.info.fps, overrides, root)?;
    let raw = predict_episodes(model, cfg, &ds, Shard::all(), on_episode)?;
    write_annotation(&ds, cfg, &raw)
}

/// The estimator's prediction at every frame of the episodes of `shard` (positions in the
/// dataset's episode list), by episode index, each episode loaded on its own: what
/// [`write_annotation`] writes as `value_raw` and makes `value` from. `cfg` is the estimator's
/// config with the dataset's windows ([`windows_at`]). A prediction does not depend on which
/// other episodes are predicted, so the shards of a split together predict exactly what one
/// pass over the dataset does.
pub fn predict_episodes(
    model: &ValueEstimator,
    cfg: &ValueConfig,
    ds: &Dataset,
    shard: Shard,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<BTreeMap<usize, Vec<f64>>, ValueError> {
    let device = Device::Cpu;
    let idx = crate::data::camera_indices(ds, cfg)?;
    let positions: Vec<usize> = shard.positions(ds.episodes.len()).collect();
    let mut raws = BTreeMap::new();
    for (k, &p) in positions.iter().enumerate() {
        let meta = &ds.episodes[p];
        let raw = match crate::data::load_episode(ds, meta, &idx, cfg)? {
            Some(ep) => {
                let loaded = LoadedDataset {
                    root: ds.root.clone(),
                    cameras: cfg.model.cameras.clone(),
                    history_view: crate::data::history_view(cfg),
                    image_size: cfg.model.vit.image_size,
                    episodes: vec![ep],
                    skipped: 0,
                };
                episode_curves(model, std::slice::from_ref(&loaded), 0, 0, cfg, &device)?.raw
            }
            None => Vec::new(),
        };
        raws.insert(meta.episode_index, raw);
        on_episode(k + 1, positions.len());
    }
    Ok(raws)
}

/// Writes `value_raw`, `value` and `remaining_time_frames` into `ds` (in place, keeping every
/// other column) from the predictions `raw` of every one of its episodes (by episode index,
/// as [`predict_episodes`] returns them, merged over shards). `cfg` as for
/// [`predict_episodes`]. An episode missing from `raw`, or one `ds` does not have, is an error.
pub fn write_annotation(
    ds: &Dataset,
    cfg: &ValueConfig,
    raw: &BTreeMap<usize, Vec<f64>>,
) -> Result<AnnotateSummary, ValueError> {
    let bad = |message: String| ValueError::Data {
        path: ds.root.clone(),
        message,
    };
    if let Some(m) = ds
        .episodes
        .iter()
        .find(|m| !raw.contains_key(&m.episode_index))
    {
        return Err(bad(format!(
            "no prediction for episode {} (annotation shards missing?)",
            m.episode_index
        )));
    }
    if raw.len() != ds.episodes.len() {
        return Err(bad(format!(
            "predictions for {} episodes, but the dataset has {}",
            raw.len(),
            ds.episodes.len()
        )));
    }
    let mut values = BTreeMap::new();
    let mut raws = BTreeMap::new();
    let mut remaining = BTreeMap::new();
    let (mut frames, mut scored) = (0, 0);
    for meta in &ds.episodes {
        let e = meta.episode_index;
        let r = &raw[&e];
        if !r.is_empty() && r.len() != meta.length {
            return Err(bad(format!(
                "{} predictions for episode {e} of {} frames",
                r.len(),
                meta.length
            )));
        }
        let curve = if r.is_empty() {
            Vec::new()
        } else {
            scored += scored_frames(r.len(), cfg.annotate.every).len();
            frames += r.len();
            fill_and_smooth(r, cfg)?
        };
        raws.insert(e, r.iter().map(|&v| v as f32).collect());
        remaining.insert(
            e,
            curve
                .iter()
                .map(|v| ((1.0 - v) * cfg.target.t_max) as f32)
                .collect(),
        );
        values.insert(e, curve.into_iter().map(|v| v as f32).collect());
    }
    add_frame_columns(
        ds,
        &[
            ("value".to_string(), ColumnValues::F32(values)),
            ("value_raw".to_string(), ColumnValues::F32(raws)),
            (
                "remaining_time_frames".to_string(),
                ColumnValues::F32(remaining),
            ),
        ],
    )?;
    Ok(AnnotateSummary {
        episodes: ds.episodes.len(),
        frames,
        scored,
        used: cfg.annotate.clone(),
    })
}
