//! LeRobotDataset on disk: write format v3.0 (parquet data files with camera frames as PNG
//! `image` features or H.264 `video` features, `meta/info.json`, `meta/episodes/`, `meta/tasks.parquet`,
//! `meta/stats.json`) and read v3.0 and v2.1, cameras stored as images or as video (AV1 and
//! H.264 mp4, [`video`]), with the metadata checked against the data on open, success and
//! interventions taken from the data, and valuerl's ground-truth annotations (subgoals, error
//! segments, interventions, success, operator, seeds) as extra per-frame columns and
//! per-episode metadata columns, all declared in `info.json` so `lerobot` loads it; per-frame
//! tables for other trainers ([`write_frame_table`]).
//!
//! This crate must not know about models or specific tasks: it stores
//! [`valuerl_core::Episode`]s described by an [`valuerl_core::EnvSpec`].

mod check;
mod columns;
mod error;
mod info;
mod read;
mod table;
pub mod video;
mod video_write;
mod write;

pub use check::{resolve_template, OpenOptions, SuccessSource, TemplateValue};
pub use columns::{add_frame_columns, is_ground_truth, ColumnValues};
pub use error::DataError;
pub use info::{Feature, Info};
pub use read::{Dataset, EncodedImage, FrameColumns, INTERVENTION_COLUMNS, MAX_IMAGE_SIDE};
pub use table::{write_frame_table, TableColumn};
pub use video_write::{encode_h264, H264Stream, ImageStorage, VideoCodec, GOP_FRAMES, H264_QP};
pub use write::{
    encode_episode, encode_episode_as, DatasetWriter, EncodedEpisode, EncodedImages, WriteSummary,
};

/// LeRobot's name for the low-dimensional object state (PushT's keypoints use it too).
pub const ENV_STATE: &str = "observation.environment_state";

/// Columns valuerl adds to every frame.
pub const EXTRA_FRAME_COLUMNS: [&str; 3] = ["subgoal_index", "is_error", "human_intervention"];

/// The advisory lock of the dataset at `root` (the file `.NAME.lock` beside it, so that it
/// survives the dataset directory being replaced): held by every writer of the dataset
/// ([`DatasetWriter`], [`add_frame_columns`]); a second writer fails at once, naming the
/// holder's pid.
pub fn lock(root: &std::path::Path) -> Result<valuerl_fs::Lock, DataError> {
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let parent = match root.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => std::path::Path::new("."),
    };
    Ok(valuerl_fs::Lock::try_exclusive(
        &parent.join(format!(".{name}.lock")),
    )?)
}
