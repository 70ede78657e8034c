//! Episodes in memory (frames kept encoded, decoded when a batch draws them), the frames a
//! batch scores, and the decoding of a view into the network's input layout. Shared by batch
//! assembly ([`crate::data`]) and the feature cache ([`crate::features`]).

use crate::error::ValueError;
use std::path::{Path, PathBuf};
use valuerl_core::EpisodeMeta;
use valuerl_data::EncodedImage;

/// One episode's frames (one image per camera, kept encoded as in the data file and decoded
/// when a batch draws the frame) and targets.
#[derive(Debug, Clone)]
pub struct LoadedEpisode {
    /// Ground truth.
    pub meta: EpisodeMeta,
    /// `views[t][c]`: camera `c` of frame `t`, `image_size` square (checked on load).
    pub views: Vec<Vec<EncodedImage>>,
    /// Value target `v*_t` (appendix A).
    pub targets: Vec<f32>,
    /// `state[t]`: the z-scored `model.state_features` of frame `t`, concatenated in config
    /// order (empty vectors without state features).
    pub state: Vec<Vec<f32>>,
}

/// A dataset in memory.
#[derive(Debug, Clone)]
pub struct LoadedDataset {
    /// Where it came from.
    pub root: PathBuf,
    /// Camera names in model order.
    pub cameras: Vec<String>,
    /// Index in `cameras` of the history camera.
    pub history_view: usize,
    /// Image side in pixels.
    pub image_size: usize,
    /// Usable episodes.
    pub episodes: Vec<LoadedEpisode>,
    /// Episodes skipped because they were empty.
    pub skipped: usize,
}

/// A frame to score: dataset, episode position, frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Dataset index.
    pub dataset: usize,
    /// Episode position in the loaded dataset.
    pub episode: usize,
    /// Frame.
    pub frame: usize,
}

/// Where a view was read from, for decode errors: the data set root, the camera, and the
/// episode index and frame.
pub(crate) struct ViewAt<'a> {
    pub root: &'a Path,
    pub camera: &'a str,
    pub episode: usize,
    pub frame: usize,
}

/// Decode `view` and append it as CHW floats with SigLIP normalisation to `[-1, 1]`; a
/// corrupt image is an error naming the data set, the column, the episode and the frame.
pub(crate) fn push_view(
    out: &mut Vec<f32>,
    view: &EncodedImage,
    at: ViewAt<'_>,
    size: usize,
) -> Result<(), ValueError> {
    let name = format!(
        "observation.images.{} (episode {}, frame {})",
        at.camera, at.episode, at.frame
    );
    let img = view.decode(at.root, &name)?;
    push_image(out, &img.rgb, size);
    Ok(())
}

pub(crate) fn push_image(out: &mut Vec<f32>, rgb: &[u8], size: usize) {
    // HWC u8 -> CHW.
    for c in 0..3 {
        for i in 0..size * size {
            out.push(f32::from(rgb[i * 3 + c]) / 127.5 - 1.0);
        }
    }
}
