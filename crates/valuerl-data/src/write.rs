//! Writing LeRobotDataset v3.0.
//!
//! The dataset is assembled in a staging directory beside `<out>` and put in place by one
//! rename when [`DatasetWriter::finish`] succeeds ([`valuerl_fs::StagedDir`]), so an
//! interrupted run never leaves a half-written dataset under the final name; the writer holds
//! the dataset's lock ([`crate::lock`]) throughout. Cameras are stored as PNG `image` features
//! in the data files, or as H.264 `video` features under `videos/` ([`ImageStorage`],
//! [`crate::video_write`]).

use crate::info::Info;
use crate::video_write::{encode_h264, H264Stream, ImageStorage, Mp4Out, VideoCodec};
use crate::{DataError, ENV_STATE};
use arrow_array::builder::{Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, RecordBatch, StringArray, StructArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use valuerl_core::{EnvSpec, EpisodeMeta, FeatureStats, Frame};

/// An episode whose camera frames are already encoded (encoding is the expensive part and
/// runs on the worker threads that simulate).
#[derive(Debug, Clone)]
pub struct EncodedEpisode {
    /// Ground truth.
    pub meta: EpisodeMeta,
    /// Frames without images.
    pub frames: Vec<Frame>,
    /// The camera frames, encoded.
    pub images: EncodedImages,
    /// Pixel histograms per camera per channel, for `stats.json`.
    pub hist: Vec<[[u64; 256]; 3]>,
}

/// An episode's camera frames, encoded as the dataset stores them ([`ImageStorage`]).
#[derive(Debug, Clone)]
pub enum EncodedImages {
    /// PNG bytes per frame per camera.
    Png(Vec<Vec<Vec<u8>>>),
    /// One stream per camera.
    Video(Vec<H264Stream>),
}

impl EncodedImages {
    fn storage(&self) -> ImageStorage {
        match self {
            EncodedImages::Png(_) => ImageStorage::Png,
            EncodedImages::Video(_) => ImageStorage::Video(VideoCodec::H264),
        }
    }
}

fn png_encode(img: &valuerl_core::Image) -> Result<Vec<u8>, png::EncodingError> {
    let mut buf = Vec::with_capacity(4096);
    {
        let mut enc = png::Encoder::new(&mut buf, img.width, img.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header()?;
        w.write_image_data(&img.rgb)?;
    }
    Ok(buf)
}

/// PNG-encode an episode's frames and histogram its pixels. Deterministic.
pub fn encode_episode(ep: valuerl_core::Episode) -> Result<EncodedEpisode, DataError> {
    encode_episode_as(ep, ImageStorage::Png, 1)
}

/// Encode an episode's frames as `storage` says (video at `fps` frames per second) and
/// histogram its pixels. Deterministic.
pub fn encode_episode_as(
    mut ep: valuerl_core::Episode,
    storage: ImageStorage,
    fps: u32,
) -> Result<EncodedEpisode, DataError> {
    let n_cams = ep.frames.first().map(|f| f.images.len()).unwrap_or(0);
    let mut hist = vec![[[0u64; 256]; 3]; n_cams];
    for f in &ep.frames {
        for (img, h) in f.images.iter().zip(hist.iter_mut()) {
            for px in img.rgb.chunks_exact(3) {
                h[0][px[0] as usize] += 1;
                h[1][px[1] as usize] += 1;
                h[2][px[2] as usize] += 1;
            }
        }
    }
    let images = match storage {
        ImageStorage::Png => {
            let mut png = Vec::with_capacity(ep.frames.len());
            for f in &ep.frames {
                let per = f
                    .images
                    .iter()
                    .map(|img| {
                        png_encode(img).map_err(|e| {
                            DataError::invalid("<memory>", "observation.images", e.to_string())
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                png.push(per);
            }
            EncodedImages::Png(png)
        }
        ImageStorage::Video(VideoCodec::H264) => {
            let mut streams = Vec::with_capacity(n_cams);
            for c in 0..n_cams {
                let frames = ep
                    .frames
                    .iter()
                    .map(|f| {
                        f.images.get(c).ok_or_else(|| {
                            DataError::invalid(
                                "<memory>",
                                "observation.images",
                                "frames have different numbers of camera images",
                            )
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                streams.push(encode_h264(&frames, fps)?);
            }
            EncodedImages::Video(streams)
        }
    };
    for f in ep.frames.iter_mut() {
        f.images.clear();
    }
    Ok(EncodedEpisode {
        meta: ep.meta,
        frames: ep.frames,
        images,
        hist,
    })
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteSummary {
    /// The dataset root.
    pub root: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
}

/// Where an episode went.
struct Written {
    meta: EpisodeMeta,
    /// Its data file's index.
    data_file: usize,
    /// First and one-past-last global frame index.
    from: usize,
    to: usize,
    /// Per camera, for video datasets: its video file and times within it.
    videos: Vec<VideoSpan>,
}

/// An episode's place in a camera's video file.
#[derive(Debug, Clone, Copy)]
struct VideoSpan {
    file_index: usize,
    from_s: f64,
    to_s: f64,
}

/// The video file a camera's episodes are appended to.
#[derive(Default)]
struct CameraVideo {
    file_index: usize,
    out: Option<Mp4Out>,
}

/// lerobot's `video_path` for v3.0 datasets.
const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// Streams episodes into a new LeRobotDataset v3.0.
pub struct DatasetWriter {
    root: PathBuf,
    /// The dataset under construction, put in place whole by [`DatasetWriter::finish`].
    stage: valuerl_fs::StagedDir,
    /// Held from `create` to `finish`: one writer per dataset.
    _lock: valuerl_fs::Lock,
    spec: EnvSpec,
    schema: Arc<Schema>,
    writer: Option<(ArrowWriter<File>, PathBuf)>,
    file_index: usize,
    file_bytes: usize,
    max_file_bytes: usize,
    /// How cameras are stored.
    storage: ImageStorage,
    /// Per camera, for video datasets.
    videos: Vec<CameraVideo>,
    /// A video file is closed once it holds this many bytes (lerobot's
    /// `video_files_size_in_mb`).
    max_video_bytes: usize,
    episodes: Vec<Written>,
    tasks: Vec<String>,
    task_ids: HashMap<String, usize>,
    state_cols: Vec<Vec<f64>>,
    env_cols: Vec<Vec<f64>>,
    action_cols: Vec<Vec<f64>>,
    scalars: HashMap<&'static str, Vec<f64>>,
    hist: Vec<[[u64; 256]; 3]>,
    frames: usize,
}

fn list_field() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

fn image_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

fn props() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build()
}

impl DatasetWriter {
    /// Start a dataset at `root` for episodes of `spec`, cameras as PNG. Fails if `root` exists
    /// unless `overwrite` (the old dataset is replaced only when the new one is complete), and
    /// when another process is writing the dataset (its lock, [`crate::lock`], names the pid).
    pub fn create(root: &Path, spec: &EnvSpec, overwrite: bool) -> Result<Self, DataError> {
        Self::create_with(root, spec, overwrite, ImageStorage::Png)
    }

    /// [`DatasetWriter::create`], cameras stored as `storage` says; appended episodes must be
    /// encoded the same way ([`encode_episode_as`]).
    pub fn create_with(
        root: &Path,
        spec: &EnvSpec,
        overwrite: bool,
        storage: ImageStorage,
    ) -> Result<Self, DataError> {
        let lock = crate::lock(root)?;
        valuerl_fs::remove_leftovers_of(root)?;
        valuerl_fs::StagedDir::recover(root)?;
        if root.exists() && !overwrite {
            return Err(DataError::Exists {
                path: root.to_path_buf(),
            });
        }
        let stage = valuerl_fs::StagedDir::new(root)?;
        let meta = stage.path().join("meta");
        std::fs::create_dir_all(&meta).map_err(DataError::io(&meta))?;
        let mut fields = vec![Field::new(
            "observation.state",
            DataType::FixedSizeList(list_field(), spec.state_dim() as i32),
            true,
        )];
        if spec.environment_state_dim() > 0 {
            fields.push(Field::new(
                ENV_STATE,
                DataType::FixedSizeList(list_field(), spec.environment_state_dim() as i32),
                true,
            ));
        }
        fields.extend([Field::new(
            "action",
            DataType::FixedSizeList(list_field(), spec.action_dim() as i32),
            true,
        )]);
        if storage == ImageStorage::Png {
            for cam in &spec.cameras {
                fields.push(Field::new(
                    format!("observation.images.{cam}"),
                    image_type(),
                    true,
                ));
            }
        }
        fields.extend([
            Field::new("timestamp", DataType::Float32, true),
            Field::new("frame_index", DataType::Int64, true),
            Field::new("episode_index", DataType::Int64, true),
            Field::new("index", DataType::Int64, true),
            Field::new("task_index", DataType::Int64, true),
            Field::new("next.reward", DataType::Float32, true),
            Field::new("next.done", DataType::Boolean, true),
            Field::new("subgoal_index", DataType::Int64, true),
            Field::new("is_error", DataType::Boolean, true),
            Field::new("human_intervention", DataType::Boolean, true),
        ]);
        Ok(DatasetWriter {
            root: root.to_path_buf(),
            stage,
            _lock: lock,
            spec: spec.clone(),
            schema: Arc::new(Schema::new(fields)),
            writer: None,
            file_index: 0,
            file_bytes: 0,
            max_file_bytes: 100 * 1024 * 1024,
            storage,
            videos: spec
                .cameras
                .iter()
                .map(|_| CameraVideo::default())
                .collect(),
            max_video_bytes: 200 * 1024 * 1024,
            episodes: Vec::new(),
            tasks: Vec::new(),
            task_ids: HashMap::new(),
            state_cols: vec![Vec::new(); spec.state_dim()],
            env_cols: vec![Vec::new(); spec.environment_state_dim()],
            action_cols: vec![Vec::new(); spec.action_dim()],
            scalars: HashMap::new(),
            hist: vec![[[0; 256]; 3]; spec.cameras.len()],
            frames: 0,
        })
    }

    fn data_rel(file_index: usize) -> String {
        format!(
            "data/chunk-{:03}/file-{:03}.parquet",
            file_index / 1000,
            file_index % 1000
        )
    }

    fn video_rel(camera: &str, file_index: usize) -> String {
        format!(
            "videos/observation.images.{camera}/chunk-{:03}/file-{:03}.mp4",
            file_index / 1000,
            file_index % 1000
        )
    }

    /// Append one episode (its index must equal the number of episodes written so far).
    pub fn append(&mut self, ep: &EncodedEpisode) -> Result<(), DataError> {
        let n = ep.frames.len();
        let ep_index = self.episodes.len();
        let where_ = self.stage.path().join("meta/info.json");
        if ep.meta.episode_index != ep_index {
            return Err(DataError::invalid(
                &where_,
                "episode_index",
                format!(
                    "got episode {} but expected {ep_index}",
                    ep.meta.episode_index
                ),
            ));
        }
        for (t, f) in ep.frames.iter().enumerate() {
            if f.state.len() != self.spec.state_dim()
                || f.action.len() != self.spec.action_dim()
                || f.environment_state.len() != self.spec.environment_state_dim()
            {
                return Err(DataError::invalid(
                    &where_,
                    "observation.state",
                    format!(
                        "episode {ep_index} frame {t}: state/environment_state/action has the wrong length"
                    ),
                ));
            }
            if let EncodedImages::Png(png) = &ep.images {
                if png.get(t).map(|p| p.len()).unwrap_or(0) != self.spec.cameras.len() {
                    return Err(DataError::invalid(
                        &where_,
                        "observation.images",
                        format!(
                            "episode {ep_index} frame {t}: expected {} camera images",
                            self.spec.cameras.len()
                        ),
                    ));
                }
            }
        }
        if ep.images.storage() != self.storage {
            return Err(DataError::invalid(
                &where_,
                "observation.images",
                format!(
                    "episode {ep_index} is encoded as {:?}, the dataset stores {:?}",
                    ep.images.storage(),
                    self.storage
                ),
            ));
        }
        if let EncodedImages::Video(streams) = &ep.images {
            let side = self.spec.image_size;
            let fits = |s: &H264Stream| s.samples.len() == n && s.width == side && s.height == side;
            if streams.len() != self.spec.cameras.len() || !streams.iter().all(fits) {
                return Err(DataError::invalid(
                    &where_,
                    "observation.images",
                    format!(
                        "episode {ep_index}: expected {} camera streams of {n} {side}x{side} frames",
                        self.spec.cameras.len()
                    ),
                ));
            }
        }
        let task_index = match self.task_ids.get(&ep.meta.instruction) {
            Some(&i) => i,
            None => {
                self.tasks.push(ep.meta.instruction.clone());
                self.task_ids
                    .insert(ep.meta.instruction.clone(), self.tasks.len() - 1);
                self.tasks.len() - 1
            }
        };
        // Roll over to a new data file by size.
        if self.writer.is_some() && self.file_bytes > self.max_file_bytes {
            self.close_file()?;
            self.file_index += 1;
        }
        if self.writer.is_none() {
            let rel = Self::data_rel(self.file_index);
            let path = self.stage.path().join(&rel);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(DataError::io(parent))?;
            }
            let file = File::create(&path).map_err(DataError::io(&path))?;
            let w = ArrowWriter::try_new(file, self.schema.clone(), Some(props()))
                .map_err(DataError::pq(&path))?;
            self.writer = Some((w, path));
            self.file_bytes = 0;
        }
        let fps = self.spec.fps as f32;
        let start = self.frames;
        let fsl = |vals: Vec<f32>, d: usize| -> Result<ArrayRef, DataError> {
            let a = FixedSizeListArray::try_new(
                list_field(),
                d as i32,
                Arc::new(Float32Array::from(vals)),
                None,
            )
            .map_err(DataError::arrow(&where_))?;
            Ok(Arc::new(a))
        };
        let mut cols: Vec<ArrayRef> = vec![fsl(
            ep.frames
                .iter()
                .flat_map(|f| f.state.iter().copied())
                .collect(),
            self.spec.state_dim(),
        )?];
        if self.spec.environment_state_dim() > 0 {
            cols.push(fsl(
                ep.frames
                    .iter()
                    .flat_map(|f| f.environment_state.iter().copied())
                    .collect(),
                self.spec.environment_state_dim(),
            )?);
        }
        cols.extend([fsl(
            ep.frames
                .iter()
                .flat_map(|f| f.action.iter().copied())
                .collect(),
            self.spec.action_dim(),
        )?]);
        if let EncodedImages::Png(png) = &ep.images {
            for c in 0..self.spec.cameras.len() {
                let bytes = BinaryArray::from_iter_values(png.iter().map(|p| p[c].as_slice()));
                self.file_bytes += png.iter().map(|p| p[c].len()).sum::<usize>();
                let paths = StringArray::from(vec![None::<&str>; n]);
                let fields = match image_type() {
                    DataType::Struct(f) => f,
                    _ => Fields::empty(),
                };
                let s = StructArray::try_new(fields, vec![Arc::new(bytes), Arc::new(paths)], None)
                    .map_err(DataError::arrow(&where_))?;
                cols.push(Arc::new(s));
            }
        }
        cols.push(Arc::new(Float32Array::from_iter_values(
            (0..n).map(|t| t as f32 / fps),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (0..n).map(|t| t as i64),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (0..n).map(|_| ep_index as i64),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (0..n).map(|t| (start + t) as i64),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (0..n).map(|_| task_index as i64),
        )));
        cols.push(Arc::new(Float32Array::from_iter_values(
            ep.frames.iter().map(|f| f.reward),
        )));
        cols.push(Arc::new(BooleanArray::from(
            ep.frames.iter().map(|f| f.done).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            ep.frames.iter().map(|f| f.stage as i64),
        )));
        cols.push(Arc::new(BooleanArray::from(
            ep.frames.iter().map(|f| f.is_error).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(BooleanArray::from(
            ep.frames.iter().map(|f| f.intervention).collect::<Vec<_>>(),
        )));
        let batch =
            RecordBatch::try_new(self.schema.clone(), cols).map_err(DataError::arrow(&where_))?;
        if let Some((w, path)) = self.writer.as_mut() {
            w.write(&batch).map_err(DataError::pq(path.as_path()))?;
            w.flush().map_err(DataError::pq(path.as_path()))?; // one row group per episode
        }
        // Statistics.
        for f in &ep.frames {
            for (d, v) in f.state.iter().enumerate() {
                self.state_cols[d].push(*v as f64);
            }
            for (d, v) in f.action.iter().enumerate() {
                self.action_cols[d].push(*v as f64);
            }
            for (d, v) in f.environment_state.iter().enumerate() {
                self.env_cols[d].push(*v as f64);
            }
        }
        for (t, f) in ep.frames.iter().enumerate() {
            let s = &mut self.scalars;
            s.entry("timestamp")
                .or_default()
                .push(t as f64 / fps as f64);
            s.entry("frame_index").or_default().push(t as f64);
            s.entry("episode_index").or_default().push(ep_index as f64);
            s.entry("index").or_default().push((start + t) as f64);
            s.entry("task_index").or_default().push(task_index as f64);
            s.entry("next.reward").or_default().push(f.reward as f64);
            s.entry("next.done").or_default().push(f.done as u8 as f64);
            s.entry("subgoal_index").or_default().push(f.stage as f64);
            s.entry("is_error")
                .or_default()
                .push(f.is_error as u8 as f64);
            s.entry("human_intervention")
                .or_default()
                .push(f.intervention as u8 as f64);
        }
        for (c, h) in ep.hist.iter().enumerate() {
            if let Some(acc) = self.hist.get_mut(c) {
                for ch in 0..3 {
                    for k in 0..256 {
                        acc[ch][k] += h[ch][k];
                    }
                }
            }
        }
        let videos = match &ep.images {
            EncodedImages::Video(streams) => self.append_videos(streams)?,
            EncodedImages::Png(_) => Vec::new(),
        };
        self.episodes.push(Written {
            meta: ep.meta.clone(),
            data_file: self.file_index,
            from: start,
            to: start + n,
            videos,
        });
        self.frames += n;
        Ok(())
    }

    /// Append an episode's camera streams to each camera's current video file, starting a new
    /// file when the current one is full or its parameter sets differ.
    fn append_videos(&mut self, streams: &[H264Stream]) -> Result<Vec<VideoSpan>, DataError> {
        let mut spans = Vec::with_capacity(streams.len());
        for ((video, stream), cam) in self.videos.iter_mut().zip(streams).zip(&self.spec.cameras) {
            if let Some(out) = video.out.take_if(|o| {
                !o.accepts(stream) || o.bytes() + stream.bytes() > self.max_video_bytes
            }) {
                out.finish()?;
                video.file_index += 1;
            }
            let out = match &mut video.out {
                Some(out) => out,
                None => {
                    let path = self
                        .stage
                        .path()
                        .join(Self::video_rel(cam, video.file_index));
                    video
                        .out
                        .insert(Mp4Out::create(&path, stream, self.spec.fps)?)
                }
            };
            let (from_s, to_s) = out.append(stream)?;
            spans.push(VideoSpan {
                file_index: video.file_index,
                from_s,
                to_s,
            });
        }
        Ok(spans)
    }

    fn close_file(&mut self) -> Result<(), DataError> {
        if let Some((w, path)) = self.writer.take() {
            w.close().map_err(DataError::pq(&path))?;
        }
        Ok(())
    }

    fn close_videos(&mut self) -> Result<(), DataError> {
        for video in &mut self.videos {
            if let Some(out) = video.out.take() {
                out.finish()?;
            }
        }
        Ok(())
    }

    fn info(&self) -> Info {
        let mut features = serde_json::Map::new();
        let s = &self.spec;
        features.insert(
            "observation.state".into(),
            json!({"dtype": "float32", "shape": [s.state_dim()], "names": s.state_names}),
        );
        if s.environment_state_dim() > 0 {
            features.insert(
                ENV_STATE.into(),
                json!({"dtype": "float32", "shape": [s.environment_state_dim()], "names": s.environment_state_names}),
            );
        }
        features.insert(
            "action".into(),
            json!({"dtype": "float32", "shape": [s.action_dim()], "names": s.action_names}),
        );
        for cam in &s.cameras {
            let names = json!(["height", "width", "channels"]);
            let shape = json!([s.image_size, s.image_size, 3]);
            let feature = match self.storage {
                ImageStorage::Png => json!({"dtype": "image", "shape": shape, "names": names}),
                ImageStorage::Video(codec) => json!({
                    "dtype": "video", "shape": shape, "names": names,
                    "info": {
                        "video.height": s.image_size, "video.width": s.image_size,
                        "video.codec": codec.name(), "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false, "video.fps": s.fps, "video.channels": 3,
                        "has_audio": false
                    }
                }),
            };
            features.insert(format!("observation.images.{cam}"), feature);
        }
        for (k, dt) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
            ("next.reward", "float32"),
            ("next.done", "bool"),
            ("subgoal_index", "int64"),
            ("is_error", "bool"),
            ("human_intervention", "bool"),
        ] {
            features.insert(k.into(), json!({"dtype": dt, "shape": [1], "names": null}));
        }
        let mut splits = std::collections::BTreeMap::new();
        splits.insert("train".to_string(), format!("0:{}", self.episodes.len()));
        Info {
            codebase_version: "v3.0".into(),
            robot_type: Some(s.robot_type.clone()),
            total_episodes: self.episodes.len(),
            total_frames: self.frames,
            total_tasks: self.tasks.len(),
            chunks_size: 1000,
            data_files_size_in_mb: Some(100),
            video_files_size_in_mb: Some(200),
            fps: s.fps,
            splits,
            data_path: "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet".into(),
            video_path: match self.storage {
                ImageStorage::Png => None,
                ImageStorage::Video(_) => Some(VIDEO_PATH.into()),
            },
            features,
            total_chunks: None,
            total_videos: None,
            extra: serde_json::Map::new(),
        }
    }

    /// Write the metadata and move the dataset to its final place.
    pub fn finish(mut self) -> Result<WriteSummary, DataError> {
        self.close_file()?;
        self.close_videos()?;
        let meta = self.stage.path().join("meta");
        write_json(
            &meta.join("info.json"),
            &serde_json::to_value(self.info()).unwrap_or_default(),
        )?;
        self.write_tasks(&meta.join("tasks.parquet"))?;
        self.write_episodes()?;
        self.write_stats(&meta.join("stats.json"))?;
        let summary = WriteSummary {
            root: self.root.clone(),
            episodes: self.episodes.len(),
            frames: self.frames,
        };
        self.stage.commit()?;
        Ok(summary)
    }

    fn write_tasks(&self, path: &Path) -> Result<(), DataError> {
        // lerobot reads the task string back as the pandas index, so store it as
        // `__index_level_0__` with pandas metadata naming it the index.
        let pandas = json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "valuerl", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let mut md = HashMap::new();
        md.insert("pandas".to_string(), pandas.to_string());
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("__index_level_0__", DataType::Utf8, true),
            ],
            md,
        ));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from_iter_values(
                    (0..self.tasks.len()).map(|i| i as i64),
                )),
                Arc::new(StringArray::from_iter_values(self.tasks.iter())),
            ],
        )
        .map_err(DataError::arrow(path))?;
        write_parquet(path, schema, &batch)
    }

    fn write_episodes(&self) -> Result<(), DataError> {
        let path = self
            .stage
            .path()
            .join("meta/episodes/chunk-000/file-000.parquet");
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).map_err(DataError::io(p))?;
        }
        let eps = &self.episodes;
        let i64col = |f: &dyn Fn(&Written) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(eps.iter().map(f)))
        };
        let strlist = |f: &dyn Fn(&EpisodeMeta) -> Vec<String>| -> ArrayRef {
            let mut b = ListBuilder::new(StringBuilder::new());
            for e in eps {
                for s in f(&e.meta) {
                    b.values().append_value(s);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        };
        let intlist = |f: &dyn Fn(&EpisodeMeta) -> Vec<i64>| -> ArrayRef {
            let mut b = ListBuilder::new(Int64Builder::new());
            for e in eps {
                for s in f(&e.meta) {
                    b.values().append_value(s);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        };
        let ls = |dt: DataType| DataType::List(Arc::new(Field::new("item", dt, true)));
        let mut fields = vec![
            Field::new("episode_index", DataType::Int64, true),
            Field::new("tasks", ls(DataType::Utf8), true),
            Field::new("length", DataType::Int64, true),
            Field::new("data/chunk_index", DataType::Int64, true),
            Field::new("data/file_index", DataType::Int64, true),
            Field::new("dataset_from_index", DataType::Int64, true),
            Field::new("dataset_to_index", DataType::Int64, true),
            Field::new("meta/episodes/chunk_index", DataType::Int64, true),
            Field::new("meta/episodes/file_index", DataType::Int64, true),
        ];
        let mut cols: Vec<ArrayRef> = vec![
            i64col(&|e| e.meta.episode_index as i64),
            strlist(&|m| vec![m.instruction.clone()]),
            i64col(&|e| e.meta.length as i64),
            i64col(&|e| (e.data_file / 1000) as i64),
            i64col(&|e| (e.data_file % 1000) as i64),
            i64col(&|e| e.from as i64),
            i64col(&|e| e.to as i64),
            i64col(&|_| 0),
            i64col(&|_| 0),
        ];
        if let ImageStorage::Video(_) = self.storage {
            for (c, cam) in self.spec.cameras.iter().enumerate() {
                let key = format!("videos/observation.images.{cam}");
                let span = |e: &Written| e.videos.get(c).copied();
                fields.push(Field::new(
                    format!("{key}/chunk_index"),
                    DataType::Int64,
                    true,
                ));
                cols.push(Arc::new(Int64Array::from_iter(
                    eps.iter()
                        .map(|e| span(e).map(|v| (v.file_index / 1000) as i64)),
                )));
                fields.push(Field::new(
                    format!("{key}/file_index"),
                    DataType::Int64,
                    true,
                ));
                cols.push(Arc::new(Int64Array::from_iter(
                    eps.iter()
                        .map(|e| span(e).map(|v| (v.file_index % 1000) as i64)),
                )));
                fields.push(Field::new(
                    format!("{key}/from_timestamp"),
                    DataType::Float64,
                    true,
                ));
                cols.push(Arc::new(Float64Array::from_iter(
                    eps.iter().map(|e| span(e).map(|v| v.from_s)),
                )));
                fields.push(Field::new(
                    format!("{key}/to_timestamp"),
                    DataType::Float64,
                    true,
                ));
                cols.push(Arc::new(Float64Array::from_iter(
                    eps.iter().map(|e| span(e).map(|v| v.to_s)),
                )));
            }
        }
        // valuerl's ground truth, namespaced.
        let opt_str = |f: &dyn Fn(&EpisodeMeta) -> Option<String>| -> ArrayRef {
            Arc::new(StringArray::from(
                eps.iter().map(|e| f(&e.meta)).collect::<Vec<_>>(),
            ))
        };
        fields.push(Field::new("valuerl/task", DataType::Utf8, true));
        cols.push(opt_str(&|m| Some(m.task.clone())));
        fields.push(Field::new("valuerl/operator", DataType::Utf8, true));
        cols.push(opt_str(&|m| m.operator.clone()));
        fields.push(Field::new("valuerl/success", DataType::Boolean, true));
        cols.push(Arc::new(BooleanArray::from(
            eps.iter().map(|e| e.meta.success).collect::<Vec<_>>(),
        )));
        fields.push(Field::new("valuerl/success_frame", DataType::Int64, true));
        cols.push(Arc::new(Int64Array::from(
            eps.iter()
                .map(|e| e.meta.success_frame.map(|f| f as i64))
                .collect::<Vec<_>>(),
        )));
        fields.push(Field::new(
            "valuerl/intervention_frames",
            DataType::Int64,
            true,
        ));
        cols.push(i64col(&|e| e.meta.intervention_frames as i64));
        fields.push(Field::new(
            "valuerl/subgoal_boundaries",
            ls(DataType::Int64),
            true,
        ));
        cols.push(intlist(&|m| {
            m.subgoal_boundaries.iter().map(|&b| b as i64).collect()
        }));
        fields.push(Field::new("valuerl/stage_names", ls(DataType::Utf8), true));
        cols.push(strlist(&|m| m.stage_names.clone()));
        fields.push(Field::new(
            "valuerl/error_starts",
            ls(DataType::Int64),
            true,
        ));
        cols.push(intlist(&|m| {
            m.error_segments.iter().map(|s| s.start as i64).collect()
        }));
        fields.push(Field::new("valuerl/error_ends", ls(DataType::Int64), true));
        cols.push(intlist(&|m| {
            m.error_segments.iter().map(|s| s.end as i64).collect()
        }));
        fields.push(Field::new("valuerl/error_kinds", ls(DataType::Utf8), true));
        cols.push(strlist(&|m| {
            m.error_segments.iter().map(|s| s.kind.clone()).collect()
        }));
        for (name, get) in [
            (
                "valuerl/seed_layout",
                (|s: &valuerl_core::EpisodeSeeds| s.layout)
                    as fn(&valuerl_core::EpisodeSeeds) -> u64,
            ),
            ("valuerl/seed_operator", |s| s.operator),
            ("valuerl/seed_intervener", |s| s.intervener),
            ("valuerl/seed_profile", |s| s.profile),
        ] {
            fields.push(Field::new(name, DataType::UInt64, true));
            cols.push(Arc::new(UInt64Array::from(
                eps.iter()
                    .map(|e| e.meta.seeds.as_ref().map(get))
                    .collect::<Vec<_>>(),
            )));
        }
        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema.clone(), cols).map_err(DataError::arrow(&path))?;
        write_parquet(&path, schema, &batch)
    }

    fn write_stats(&self, path: &Path) -> Result<(), DataError> {
        let mut out = serde_json::Map::new();
        let to = |s: FeatureStats| serde_json::to_value(s).unwrap_or_default();
        out.insert(
            "observation.state".into(),
            to(FeatureStats::from_columns(&self.state_cols)),
        );
        if !self.env_cols.is_empty() {
            out.insert(
                ENV_STATE.into(),
                to(FeatureStats::from_columns(&self.env_cols)),
            );
        }
        out.insert(
            "action".into(),
            to(FeatureStats::from_columns(&self.action_cols)),
        );
        for (c, cam) in self.spec.cameras.iter().enumerate() {
            let s = FeatureStats::from_histograms(&self.hist[c]);
            // Image statistics have shape (3, 1, 1); like lerobot, count is the number of
            // images (frames), not of pixels.
            let nest = |v: &Vec<f64>| json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>());
            out.insert(
                format!("observation.images.{cam}"),
                json!({"min": nest(&s.min), "max": nest(&s.max), "mean": nest(&s.mean), "std": nest(&s.std), "count": [self.frames],
                       "q01": nest(&s.q01), "q10": nest(&s.q10), "q50": nest(&s.q50), "q90": nest(&s.q90), "q99": nest(&s.q99)}),
            );
        }
        let mut keys: Vec<_> = self.scalars.keys().copied().collect();
        keys.sort();
        for k in keys {
            out.insert(
                k.into(),
                to(FeatureStats::from_columns(&[self.scalars[k].clone()])),
            );
        }
        write_json(path, &serde_json::Value::Object(out))
    }
}

fn write_parquet(path: &Path, schema: Arc<Schema>, batch: &RecordBatch) -> Result<(), DataError> {
    let file = File::create(path).map_err(DataError::io(path))?;
    let mut w = ArrowWriter::try_new(file, schema, Some(props())).map_err(DataError::pq(path))?;
    w.write(batch).map_err(DataError::pq(path))?;
    w.close().map_err(DataError::pq(path))?;
    Ok(())
}

/// Write JSON atomically and durably ([`valuerl_fs::write`]).
pub(crate) fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), DataError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| DataError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(valuerl_fs::write(path, text.as_bytes())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use valuerl_core::{Episode, Image};

    #[test]
    fn encoding_histograms_every_pixel_and_round_trips_png() {
        let mut img = Image::new(4, 2);
        for (i, px) in img.rgb.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[i as u8, 10, 200]);
        }
        let meta = EpisodeMeta {
            episode_index: 0,
            task: "t".into(),
            instruction: "do".into(),
            operator: None,
            success: false,
            success_frame: None,
            subgoal_boundaries: vec![0],
            stage_names: vec!["a".into()],
            error_segments: vec![],
            seeds: None,
            length: 1,
            intervention_frames: 0,
        };
        let frame = Frame {
            state: vec![0.0],
            environment_state: Vec::new(),
            action: vec![0.0],
            images: vec![img.clone()],
            reward: 0.0,
            done: true,
            stage: 0,
            is_error: false,
            intervention: false,
        };
        let enc = encode_episode(Episode {
            meta,
            frames: vec![frame],
        })
        .unwrap();
        // 8 pixels: red values 0..7 once each; green all 10; blue all 200.
        let h = &enc.hist[0];
        assert_eq!((0..8).map(|v| h[0][v]).sum::<u64>(), 8);
        assert_eq!(h[1][10], 8);
        assert_eq!(h[2][200], 8);
        assert!(
            enc.frames[0].images.is_empty(),
            "raw images are dropped after encoding"
        );
        let EncodedImages::Png(png) = &enc.images else {
            panic!("PNG expected")
        };
        let back = image::load_from_memory(&png[0][0]).unwrap().to_rgb8();
        assert_eq!(back.into_raw(), img.rgb);
    }
}
