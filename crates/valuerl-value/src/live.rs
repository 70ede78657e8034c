//! The estimator on a live episode: frames arrive one at a time (a robot, a simulator, a
//! policy server's connection) and each gets its value as soon as it arrives, from the
//! frames seen so far. This is what a human watching a rollout reads to decide when to
//! intervene (paper section 3.3).
//!
//! [`LiveEpisode`] keeps only the frames the history needs (the largest history offset plus
//! the current one) and reproduces the history of a recorded episode exactly: at frame `t`
//! the history frame `o` back is frame `max(t - o, 0)`, as in training and annotation, so
//! streaming an episode frame by frame gives the values that [`crate::annotate`] writes as
//! `value_raw` (up to the matmul rounding of a batch of one).

use crate::config::ValueConfig;
use crate::error::ValueError;
use crate::loaded::push_image;
use crate::model::{decode, Inputs, ValueEstimator};
use std::collections::VecDeque;
use valuerl_nn::{Device, Tensor};

/// One frame as the estimator reads it: every model camera as RGB8 HWC, and the features of
/// `model.state_features` by name.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveFrame {
    /// `views[c]`: camera `c` of `model.cameras`, `image_size * image_size * 3` bytes.
    pub views: Vec<Vec<u8>>,
    /// `model.state_features`' values, raw (normalised here), in config order.
    pub state: Vec<Vec<f32>>,
}

/// What the estimator says about the latest frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveValue {
    /// The value in `[0, 1]` (appendix A: `1 - remaining / T_max`).
    pub value: f64,
    /// The remaining time it implies, in frames: `(1 - value) T_max`.
    pub remaining_frames: f64,
}

/// The frames of a live episode that the history still needs; see the module documentation.
#[derive(Debug, Clone)]
pub struct LiveEpisode {
    frames: VecDeque<LiveFrame>,
    /// Index of the latest frame since the episode started (`None` before the first).
    t: Option<usize>,
    keep: usize,
}

impl LiveEpisode {
    /// An empty episode for an estimator configured by `cfg`.
    pub fn new(cfg: &ValueConfig) -> Self {
        let keep = cfg.model.history.offsets().into_iter().max().unwrap_or(0) + 1;
        LiveEpisode {
            frames: VecDeque::with_capacity(keep),
            t: None,
            keep,
        }
    }

    /// Frames received since the start.
    pub fn len(&self) -> usize {
        self.t.map_or(0, |t| t + 1)
    }

    /// True before the first frame.
    pub fn is_empty(&self) -> bool {
        self.t.is_none()
    }

    /// Appends the next frame, checked against `cfg` (camera count, image size, state
    /// widths).
    pub fn push(&mut self, frame: LiveFrame, cfg: &ValueConfig) -> Result<(), ValueError> {
        let m = &cfg.model;
        let size = m.vit.image_size;
        if frame.views.len() != m.cameras.len() {
            return Err(ValueError::config(
                "model.cameras",
                format!(
                    "a live frame has {} views, the estimator reads {} ({:?})",
                    frame.views.len(),
                    m.cameras.len(),
                    m.cameras
                ),
            ));
        }
        if let Some(c) = frame.views.iter().position(|v| v.len() != size * size * 3) {
            return Err(ValueError::config(
                "model.vit.image_size",
                format!(
                    "camera {:?} of a live frame has {} bytes, expected {size}x{size}x3",
                    m.cameras[c],
                    frame.views[c].len()
                ),
            ));
        }
        if frame.state.len() != m.state_norm.len()
            || frame
                .state
                .iter()
                .zip(&m.state_norm)
                .any(|(s, n)| s.len() != n.dim())
        {
            return Err(ValueError::config(
                "model.state_features",
                format!(
                    "a live frame's state widths {:?} differ from the estimator's {:?}",
                    frame.state.iter().map(Vec::len).collect::<Vec<_>>(),
                    m.state_norm.iter().map(|n| n.dim()).collect::<Vec<_>>()
                ),
            ));
        }
        if self.frames.len() == self.keep {
            self.frames.pop_front();
        }
        self.frames.push_back(frame);
        self.t = Some(self.t.map_or(0, |t| t + 1));
        Ok(())
    }

    /// The estimate for the latest frame under `instruction`; an error before the first frame.
    ///
    /// Shapes: one sample, `images [1, V, 3, S, S]`, `history [1, k, 3, S, S]`.
    pub fn estimate(
        &self,
        model: &ValueEstimator,
        cfg: &ValueConfig,
        instruction: &str,
    ) -> Result<LiveValue, ValueError> {
        let (Some(t), Some(cur)) = (self.t, self.frames.back()) else {
            return Err(ValueError::config("live", "no frame has been received yet"));
        };
        let m = &cfg.model;
        let size = m.vit.image_size;
        let device = Device::Cpu;
        let mut img = Vec::with_capacity(m.cameras.len() * 3 * size * size);
        for v in &cur.views {
            push_image(&mut img, v, size);
        }
        let images = Tensor::from_vec(img, (1, m.cameras.len(), 3, size, size), &device)?;
        let offsets = m.history.offsets();
        let history = if offsets.is_empty() {
            None
        } else {
            let hv = crate::data::history_view(cfg);
            let first = t + 1 - self.frames.len();
            let mut hist = Vec::with_capacity(offsets.len() * 3 * size * size);
            for &o in &offsets {
                let at = t.saturating_sub(o).max(first) - first;
                push_image(&mut hist, &self.frames[at].views[hv], size);
            }
            Some(Tensor::from_vec(
                hist,
                (1, offsets.len(), 3, size, size),
                &device,
            )?)
        };
        let state = if m.state_norm.is_empty() {
            None
        } else {
            let mut s = Vec::new();
            for (x, n) in cur.state.iter().zip(&m.state_norm) {
                n.push_normalized(x, &mut s);
            }
            let w = s.len();
            Some(Tensor::from_vec(s, (1, w), &device)?)
        };
        let (text_ids, text_mask) = model.tokenize(&[instruction])?;
        let x = Inputs {
            images,
            history,
            text_ids,
            text_mask,
            state,
        };
        let value = valuerl_nn::inference(|| decode(&model.forward(&x)?))?
            .first()
            .copied()
            .ok_or_else(|| ValueError::config("live", "the estimator returned no value"))?;
        Ok(LiveValue {
            value,
            remaining_frames: (1.0 - value) * cfg.target.t_max,
        })
    }
}
