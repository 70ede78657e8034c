//! Annotation (after the released code): run the estimator on every n-th frame of every
//! episode (plus the last), fill in by cubic spline, smooth (Savitzky-Golay window 21, order
//! 3, or off), clamp to `[0, 1]`, and write per-frame `value` and `remaining_time_frames`
//! (`(1 - value) * T_max`) into the dataset, keeping every existing column.

use crate::config::ValueConfig;
use crate::data::{LoadedDataset, Sample};
use crate::error::ValueError;
use crate::model::ValueEstimator;
use crate::spline::cubic_spline_fill;
use crate::train::predict;
use std::collections::BTreeMap;
use std::path::Path;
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

/// The dense value curve of one loaded episode.
pub fn episode_curve(
    model: &ValueEstimator,
    data: &[LoadedDataset],
    d: usize,
    e: usize,
    cfg: &ValueConfig,
    device: &Device,
) -> Result<Vec<f64>, ValueError> {
    let n = data[d].episodes[e].views.len();
    let frames = scored_frames(n, cfg.annotate.every);
    let samples: Vec<Sample> = frames
        .iter()
        .map(|&t| Sample {
            dataset: d,
            episode: e,
            frame: t,
        })
        .collect();
    let v = predict(model, data, &samples, cfg, device)?;
    let xs: Vec<f64> = frames.iter().map(|&t| t as f64).collect();
    let dense = cubic_spline_fill(&xs, &v, n);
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
    /// Frames the model scored (before spline fill).
    pub scored: usize,
}

/// Annotate the dataset at `root` in place. Episodes are loaded one at a time.
pub fn annotate_dataset(
    model: &ValueEstimator,
    cfg: &ValueConfig,
    root: &Path,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<AnnotateSummary, ValueError> {
    let device = Device::Cpu;
    let ds = Dataset::open(root)?;
    let mut values = BTreeMap::new();
    let mut remaining = BTreeMap::new();
    let (mut frames, mut scored) = (0, 0);
    let idx = crate::data::camera_indices(&ds, cfg)?;
    let total = ds.episodes.len();
    for (k, meta) in ds.episodes.iter().enumerate() {
        let curve = match crate::data::load_episode(&ds, meta, &idx, cfg)? {
            Some(ep) => {
                let n = ep.views.len();
                let loaded = LoadedDataset {
                    root: root.to_path_buf(),
                    cameras: cfg.model.cameras.clone(),
                    history_view: crate::data::history_view(cfg),
                    image_size: cfg.model.vit.image_size,
                    episodes: vec![ep],
                    skipped: 0,
                };
                scored += scored_frames(n, cfg.annotate.every).len();
                frames += n;
                episode_curve(model, std::slice::from_ref(&loaded), 0, 0, cfg, &device)?
            }
            None => Vec::new(),
        };
        remaining.insert(
            meta.episode_index,
            curve
                .iter()
                .map(|v| ((1.0 - v) * cfg.target.t_max) as f32)
                .collect(),
        );
        values.insert(
            meta.episode_index,
            curve.into_iter().map(|v| v as f32).collect(),
        );
        on_episode(k + 1, total);
    }
    add_frame_columns(
        &ds,
        &[
            ("value".to_string(), ColumnValues::F32(values)),
            (
                "remaining_time_frames".to_string(),
                ColumnValues::F32(remaining),
            ),
        ],
    )?;
    Ok(AnnotateSummary {
        episodes: total,
        frames,
        scored,
    })
}
