//! `meta/info.json`.

use crate::DataError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One entry of `features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `float32`, `int64`, `bool`, `image`, `video`, `string`, ...
    pub dtype: String,
    /// Shape, e.g. `[6]` or `[64, 64, 3]`.
    pub shape: Vec<usize>,
    /// Dimension names (a list, or for images `["height", "width", "channels"]`), or null.
    #[serde(default)]
    pub names: serde_json::Value,
    /// Extra information (video codec, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

/// `meta/info.json` of a LeRobot dataset (the keys valuerl reads or writes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    /// `v3.0` or `v2.1`.
    pub codebase_version: String,
    /// Robot type.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: usize,
    /// Number of frames.
    pub total_frames: usize,
    /// Number of distinct tasks.
    pub total_tasks: usize,
    /// Episodes (v2.1) or files (v3.0) per chunk directory.
    #[serde(default = "default_chunks")]
    pub chunks_size: usize,
    /// Target size of a data file (v3.0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_files_size_in_mb: Option<usize>,
    /// Target size of a video file (v3.0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_files_size_in_mb: Option<usize>,
    /// Frames per second.
    pub fps: u32,
    /// Split ranges, e.g. `{"train": "0:N"}`.
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    /// Data file path template.
    pub data_path: String,
    /// Video file path template (null for image datasets).
    #[serde(default)]
    pub video_path: Option<String>,
    /// Features in column order.
    pub features: serde_json::Map<String, serde_json::Value>,
    /// v2.1 only: number of chunk directories.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_chunks: Option<usize>,
    /// v2.1 only: number of videos.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_videos: Option<usize>,
    /// Every other key of the file, kept as it was when valuerl rewrites `info.json` (a
    /// newer LeRobot's keys, a user's own).
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn default_chunks() -> usize {
    1000
}

impl Info {
    /// Read and check `meta/info.json` under `root`.
    pub fn read(root: &Path) -> Result<Info, DataError> {
        let path = root.join("meta").join("info.json");
        if !path.exists() {
            return Err(DataError::Missing { path });
        }
        let text = std::fs::read_to_string(&path).map_err(DataError::io(&path))?;
        let info: Info = serde_json::from_str(&text).map_err(|e| DataError::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if info.codebase_version != "v3.0" && info.codebase_version != "v2.1" {
            return Err(DataError::Version {
                path,
                version: info.codebase_version,
            });
        }
        for (name, v) in &info.features {
            let f: Feature = serde_json::from_value(v.clone()).map_err(|e| {
                DataError::invalid(&path, &format!("features.{name}"), e.to_string())
            })?;
            if f.dtype == "video" && info.video_path.is_none() {
                return Err(DataError::invalid(
                    &path,
                    "video_path",
                    format!("feature {name:?} is a video but video_path is null"),
                ));
            }
        }
        Ok(info)
    }

    /// Feature `name`, parsed.
    pub fn feature(&self, name: &str) -> Option<Feature> {
        self.features
            .get(name)
            .and_then(|v| serde_json::from_value(v.clone()).ok())
    }

    /// Names of the camera features (dtype `image`, stored in the data files, or `video`,
    /// stored as mp4), in the order `info.json` declares them.
    pub fn image_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, v)| {
                matches!(
                    v.get("dtype").and_then(|d| d.as_str()),
                    Some("image") | Some("video")
                )
            })
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Whether camera feature `key` is stored as video.
    pub fn is_video(&self, key: &str) -> bool {
        self.features
            .get(key)
            .and_then(|v| v.get("dtype"))
            .and_then(|d| d.as_str())
            == Some("video")
    }

    /// Names of the video features, in declared order.
    pub fn video_keys(&self) -> Vec<String> {
        self.image_keys()
            .into_iter()
            .filter(|k| self.is_video(k))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_info(dir: &Path, v: serde_json::Value) {
        std::fs::create_dir_all(dir.join("meta")).unwrap();
        std::fs::write(dir.join("meta/info.json"), v.to_string()).unwrap();
    }

    fn info_json(version: &str, cam_dtype: &str) -> serde_json::Value {
        serde_json::json!({
            "codebase_version": version, "total_episodes": 0, "total_frames": 0, "total_tasks": 0, "fps": 10,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "features": {
                "observation.state": {"dtype": "float32", "shape": [2], "names": null},
                "observation.images.top": {"dtype": cam_dtype, "shape": [8, 8, 3], "names": ["height", "width", "channels"]},
                "observation.images.side": {"dtype": "image", "shape": [8, 8, 3], "names": ["height", "width", "channels"]}
            }
        })
    }

    #[test]
    fn reads_features_in_order_and_rejects_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        // Missing file: names info.json.
        let e = Info::read(root).unwrap_err().to_string();
        assert!(e.contains("info.json"), "{e}");
        // Image keys keep the declared order (serde_json preserve_order).
        write_info(root, info_json("v3.0", "image"));
        let info = Info::read(root).unwrap();
        assert_eq!(
            info.image_keys(),
            vec!["observation.images.top", "observation.images.side"]
        );
        assert_eq!(info.feature("observation.state").unwrap().shape, vec![2]);
        // Unsupported version: an error naming it; a video feature without video_path too.
        write_info(root, info_json("v1.6", "image"));
        assert!(Info::read(root).unwrap_err().to_string().contains("v1.6"));
        write_info(root, info_json("v3.0", "video"));
        let e = Info::read(root).unwrap_err().to_string();
        assert!(
            e.contains("observation.images.top") && e.contains("video_path"),
            "{e}"
        );
        let mut v = info_json("v3.0", "video");
        v["video_path"] =
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4".into();
        write_info(root, v);
        let info = Info::read(root).unwrap();
        assert_eq!(info.video_keys(), vec!["observation.images.top"]);
        assert_eq!(info.image_keys().len(), 2);
    }
}
