//! Reading LeRobotDataset v3.0 and v2.1.

use crate::check::{
    check_listing, resolve_template, EpisodeScan, Listed, OpenOptions, Scanned, SuccessSource,
    TemplateValue,
};
use crate::error::open_file;
use crate::info::Info;
use crate::video::{VideoCache, VideoFrame};
use crate::{DataError, ENV_STATE};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type, UInt64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::ProjectionMask;
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use valuerl_core::{Episode, EpisodeMeta, EpisodeSeeds, ErrorSegment, Frame, Image};

/// A dataset opened for reading: its `info.json`, tasks and per-episode metadata. Frames are
/// read on demand with [`Dataset::episode`].
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The dataset root.
    pub root: PathBuf,
    /// `meta/info.json`.
    pub info: Info,
    /// Task strings by `task_index`.
    pub tasks: Vec<String>,
    /// Per-episode metadata (ground truth where the dataset has valuerl's columns).
    pub episodes: Vec<EpisodeMeta>,
    /// Where [`EpisodeMeta::success`] came from; `None` when the dataset has no success
    /// signal (every episode then reads as failed, and [`Dataset::require_success`] refuses).
    pub success_source: Option<SuccessSource>,
    pub(crate) files: Vec<PathBuf>,
    /// Per episode: the video file and start time of each video feature.
    videos: Vec<HashMap<String, VideoRef>>,
    footers: FooterCache,
    video_cache: VideoCache,
}

/// Where the frames of one video feature of one episode are: the mp4 file and the time of
/// the episode's first frame in it (v3.0 `from_timestamp`; 0 for v2.1's one file per episode).
#[derive(Debug, Clone, PartialEq)]
struct VideoRef {
    file: PathBuf,
    from: f64,
}

/// Per-frame columns of one episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameColumns {
    /// `observation.state`.
    pub state: Vec<Vec<f32>>,
    /// `action`.
    pub action: Vec<Vec<f32>>,
    /// Images per frame, in `Info::image_keys` order (empty when not loaded).
    pub images: Vec<Vec<Image>>,
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, DataError> {
    read_parquet_episode(path, None, &|_| true, &FooterCache::default())
}

/// A data file's parsed footer, with the size and modification time it was read at.
#[derive(Debug, Clone)]
struct Footer {
    len: u64,
    modified: Option<std::time::SystemTime>,
    meta: ArrowReaderMetadata,
}

/// Parsed parquet footers of a dataset's data files, shared by the clones of a [`Dataset`].
///
/// valuerl writes one row group per episode, so a footer holds a column chunk description per
/// episode and column; parsing it for every episode read made reading all episodes of a
/// 400-episode file quadratic (6.5 s for 13 MB). An entry is used only while the file's size
/// and modification time are those it was parsed at, so a file rewritten under an open
/// dataset (new columns) is read afresh.
#[derive(Debug, Clone, Default)]
struct FooterCache(Arc<Mutex<HashMap<PathBuf, Footer>>>);

impl FooterCache {
    fn get(&self, path: &Path, file: &File) -> Result<ArrowReaderMetadata, DataError> {
        let stat = file.metadata().map_err(|e| DataError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let (len, modified) = (stat.len(), stat.modified().ok());
        let mut map = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(f) = map.get(path) {
            if f.len == len && f.modified == modified && modified.is_some() {
                return Ok(f.meta.clone());
            }
        }
        let meta = ArrowReaderMetadata::load(file, ArrowReaderOptions::default())
            .map_err(DataError::pq(path))?;
        map.insert(
            path.to_path_buf(),
            Footer {
                len,
                modified,
                meta: meta.clone(),
            },
        );
        Ok(meta)
    }
}

/// Read a data file, only the row groups that can hold `episode` when given: row groups whose
/// `episode_index` statistics exclude it are skipped (valuerl writes one row group per
/// episode, so reading one episode no longer decodes the whole file; files without statistics
/// are read whole), and only the top-level columns whose name passes `keep`. Callers still
/// filter rows by `episode_index`.
fn read_parquet_episode(
    path: &Path,
    episode: Option<i64>,
    keep: &dyn Fn(&str) -> bool,
    footers: &FooterCache,
) -> Result<Vec<RecordBatch>, DataError> {
    // The parquet crate panics on some malformed files (a footer or page length past the end
    // of a buffer; found by `corrupted_datasets_never_panic_the_reader`): such a file is an
    // error naming it, not a crash.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_parquet_episode_unguarded(path, episode, keep, footers)
    }))
    .unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| panic.downcast_ref::<&str>().copied())
            .unwrap_or("the parquet reader failed");
        Err(DataError::Parquet {
            path: path.to_path_buf(),
            message: format!("malformed file ({why})"),
        })
    })
}

fn read_parquet_episode_unguarded(
    path: &Path,
    episode: Option<i64>,
    keep: &dyn Fn(&str) -> bool,
    footers: &FooterCache,
) -> Result<Vec<RecordBatch>, DataError> {
    let file = open_file(path)?;
    let meta = footers.get(path, &file)?;
    let mut builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, meta);
    let pq = builder.metadata().clone();
    let schema = pq.file_metadata().schema_descr();
    let roots: Vec<usize> = schema
        .root_schema()
        .get_fields()
        .iter()
        .enumerate()
        .filter(|(_, f)| keep(f.name()))
        .map(|(i, _)| i)
        .collect();
    if roots.len() < schema.root_schema().get_fields().len() {
        builder = builder.with_projection(ProjectionMask::roots(schema, roots));
    }
    if let Some(e) = episode {
        let col = schema
            .columns()
            .iter()
            .position(|c| c.path().string() == "episode_index");
        if let Some(col) = col {
            let keep: Vec<usize> = (0..pq.num_row_groups())
                .filter(|&g| match pq.row_group(g).column(col).statistics() {
                    Some(parquet::file::statistics::Statistics::Int64(st)) => {
                        match (st.min_opt(), st.max_opt()) {
                            (Some(lo), Some(hi)) => *lo <= e && e <= *hi,
                            _ => true,
                        }
                    }
                    _ => true,
                })
                .collect();
            builder = builder.with_row_groups(keep);
        }
    }
    let reader = builder.build().map_err(DataError::pq(path))?;
    reader.map(|b| b.map_err(DataError::arrow(path))).collect()
}

fn column<'a>(b: &'a RecordBatch, path: &Path, name: &str) -> Result<&'a ArrayRef, DataError> {
    b.column_by_name(name)
        .ok_or_else(|| DataError::MissingField {
            path: path.to_path_buf(),
            field: name.to_string(),
        })
}

fn ints(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<i64>, DataError> {
    match a.data_type() {
        DataType::Int64 => Ok(a
            .as_primitive::<Int64Type>()
            .iter()
            .map(|v| v.unwrap_or(-1))
            .collect()),
        DataType::UInt64 => Ok(a
            .as_primitive::<UInt64Type>()
            .iter()
            .map(|v| v.map(|x| x as i64).unwrap_or(-1))
            .collect()),
        DataType::Int32 => Ok(a
            .as_primitive::<arrow_array::types::Int32Type>()
            .iter()
            .map(|v| v.map(i64::from).unwrap_or(-1))
            .collect()),
        other => Err(DataError::invalid(
            path,
            name,
            format!("expected an integer column, found {other}"),
        )),
    }
}

/// Rows of a float vector column (FixedSizeList or List of float32/float64).
fn float_rows(
    a: &ArrayRef,
    path: &Path,
    name: &str,
    dim: usize,
) -> Result<Vec<Vec<f32>>, DataError> {
    let (values, offsets): (ArrayRef, Vec<(usize, usize)>) = match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            let n = *n as usize;
            (
                l.values().clone(),
                (0..l.len()).map(|i| (i * n, n)).collect(),
            )
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let o = l.value_offsets();
            (
                l.values().clone(),
                (0..l.len())
                    .map(|i| (o[i] as usize, (o[i + 1] - o[i]) as usize))
                    .collect(),
            )
        }
        DataType::Float32 | DataType::Float64 => {
            (a.clone(), (0..a.len()).map(|i| (i, 1)).collect())
        }
        other => {
            return Err(DataError::invalid(
                path,
                name,
                format!("expected a list of floats, found {other}"),
            ))
        }
    };
    let flat: Vec<f32> = match values.data_type() {
        DataType::Float32 => values
            .as_primitive::<Float32Type>()
            .iter()
            .map(|v| v.unwrap_or(f32::NAN))
            .collect(),
        DataType::Float64 => values
            .as_primitive::<Float64Type>()
            .iter()
            .map(|v| v.map(|x| x as f32).unwrap_or(f32::NAN))
            .collect(),
        other => {
            return Err(DataError::invalid(
                path,
                name,
                format!("expected float values, found {other}"),
            ))
        }
    };
    let mut rows = Vec::with_capacity(offsets.len());
    for (row, (o, n)) in offsets.into_iter().enumerate() {
        if n != dim {
            return Err(DataError::invalid(
                path,
                name,
                format!("row {row} has {n} values but info.json declares shape [{dim}]"),
            ));
        }
        rows.push(flat[o..o + n].to_vec());
    }
    Ok(rows)
}

/// A numeric scalar column (float64 kept at full precision, float32, int64) as `f64`; a
/// null is NaN.
fn floats64(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<f64>, DataError> {
    match a.data_type() {
        DataType::Float64 => Ok(a
            .as_primitive::<Float64Type>()
            .iter()
            .map(|v| v.unwrap_or(f64::NAN))
            .collect()),
        DataType::Int64 | DataType::Int32 | DataType::UInt64 => {
            Ok(ints(a, path, name)?.into_iter().map(|v| v as f64).collect())
        }
        _ => Ok(float_rows(a, path, name, 1)?
            .into_iter()
            .map(|r| f64::from(r[0]))
            .collect()),
    }
}

/// A string column (utf8, large utf8 or utf8 view) as owned strings.
fn strings(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<Option<String>>, DataError> {
    match a.data_type() {
        DataType::Utf8 => Ok(a
            .as_string::<i32>()
            .iter()
            .map(|x| x.map(String::from))
            .collect()),
        DataType::LargeUtf8 => Ok(a
            .as_string::<i64>()
            .iter()
            .map(|x| x.map(String::from))
            .collect()),
        DataType::Utf8View => Ok(a
            .as_string_view()
            .iter()
            .map(|x| x.map(String::from))
            .collect()),
        other => Err(DataError::invalid(
            path,
            name,
            format!("expected strings, found {other}"),
        )),
    }
}

fn bools(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<bool>, DataError> {
    match a.data_type() {
        DataType::Boolean => Ok(a.as_boolean().iter().map(|v| v.unwrap_or(false)).collect()),
        DataType::Int64 => Ok(ints(a, path, name)?.into_iter().map(|v| v != 0).collect()),
        other => Err(DataError::invalid(
            path,
            name,
            format!("expected a boolean column, found {other}"),
        )),
    }
}

fn str_lists(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<Vec<String>>, DataError> {
    let DataType::List(_) = a.data_type() else {
        return Err(DataError::invalid(
            path,
            name,
            format!("expected list<string>, found {}", a.data_type()),
        ));
    };
    let l = a.as_list::<i32>();
    let mut out = Vec::new();
    for i in 0..l.len() {
        out.push(
            strings(&l.value(i), path, name)?
                .into_iter()
                .map(|x| x.unwrap_or_default())
                .collect(),
        );
    }
    Ok(out)
}

fn int_lists(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<Vec<i64>>, DataError> {
    let DataType::List(_) = a.data_type() else {
        return Err(DataError::invalid(
            path,
            name,
            format!("expected list<int64>, found {}", a.data_type()),
        ));
    };
    let l = a.as_list::<i32>();
    (0..l.len())
        .map(|i| ints(&l.value(i), path, name))
        .collect()
}

/// Largest side (pixels) of a camera image valuerl decodes: a header beyond it is refused
/// before any pixel memory is allocated.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Width and height from an image's header, without decoding it.
fn header_dims(bytes: &[u8], path: &Path, name: &str) -> Result<(u32, u32), DataError> {
    let (w, h) = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::invalid(path, name, format!("cannot read image: {e}")))?
        .into_dimensions()
        .map_err(|e| DataError::invalid(path, name, format!("cannot decode image: {e}")))?;
    if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(DataError::invalid(
            path,
            name,
            format!("image header says {h}x{w}, outside 1..={MAX_IMAGE_SIDE} pixels per side"),
        ));
    }
    Ok((w, h))
}

/// Decodes an image after its header was checked against the declared `shape`, with the
/// decoder's allocations bounded by that size (a hostile file cannot make it allocate more).
fn decode_image(
    bytes: &[u8],
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Image, DataError> {
    let (hw, hh) = header_dims(bytes, path, name)?;
    check_declared(path, name, shape, hh, hw)?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::invalid(path, name, format!("cannot read image: {e}")))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(hw);
    limits.max_image_height = Some(hh);
    // RGBA8 of the declared size, plus the decoder's working buffers.
    limits.max_alloc = Some(u64::from(hw) * u64::from(hh) * 8 + (1 << 20));
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| DataError::invalid(path, name, format!("cannot decode image: {e}")))?;
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    check_declared(path, name, shape, h, w)?;
    Ok(Image {
        width: w,
        height: h,
        rgb: rgb.into_raw(),
    })
}

/// An image `h x w` against a feature's declared shape: channel-last `(h, w, c)` or
/// channel-first `(c, h, w)` (any other rank declares nothing to check).
fn check_declared(
    path: &Path,
    name: &str,
    shape: &[usize],
    h: u32,
    w: u32,
) -> Result<(), DataError> {
    if shape.len() == 3 {
        let (eh, ew) = if shape[2] == 3 {
            (shape[0], shape[1])
        } else {
            (shape[1], shape[2])
        };
        if eh != h as usize || ew != w as usize {
            return Err(DataError::invalid(
                path,
                name,
                format!("image is {h}x{w} but info.json declares shape {shape:?}"),
            ));
        }
    }
    Ok(())
}

/// Seconds from its episode's start of each of `rows` of batch `b`: the `timestamp` column
/// (lerobot asks its decoders for `from_timestamp + timestamp`), or `(first + k) / fps`
/// without one.
fn frame_times(
    b: &RecordBatch,
    path: &Path,
    rows: &[usize],
    first: usize,
    fps: u32,
) -> Result<Vec<f64>, DataError> {
    match b.column_by_name("timestamp") {
        Some(c) => {
            let ts = floats64(c, path, "timestamp")?;
            rows.iter()
                .map(|&r| {
                    let t = ts[r];
                    if t.is_finite() && t >= 0.0 {
                        Ok(t)
                    } else {
                        Err(DataError::invalid(
                            path,
                            "timestamp",
                            format!("row {r}: {t} is not a time"),
                        ))
                    }
                })
                .collect()
        }
        None => Ok((0..rows.len())
            .map(|k| (first + k) as f64 / f64::from(fps.max(1)))
            .collect()),
    }
}

/// An error naming the data file unless episode `e` read `got` rows, its metadata's length.
fn check_length(path: &Path, e: usize, got: usize, length: usize) -> Result<(), DataError> {
    if got == length {
        return Ok(());
    }
    Err(DataError::invalid(
        path,
        "episode_index",
        format!("episode {e} has {got} rows but its metadata says length {length}"),
    ))
}

/// One camera image as stored in a data file (PNG or JPEG bytes), decoded on demand.
///
/// Holding a data set this way costs its file size in memory (a 400-episode chip-insertion
/// set: ~90 MB) instead of its decoded pixels (~4 GB), and lets a trainer decode only the
/// frames a batch draws. Its header (format and size) was read and checked against the
/// feature's declared shape when it was loaded; the pixels are checked when decoded.
///
/// A frame of a video feature holds no bytes: it names its file and sample, and is decoded
/// (with its group of pictures, through the dataset's bounded cache) when asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedImage {
    /// Width in pixels (from the header, or the video track).
    pub width: u32,
    /// Height in pixels (from the header, or the video track).
    pub height: u32,
    /// The encoded bytes, as in the data file (empty for a video frame).
    pub bytes: Vec<u8>,
    video: Option<VideoFrame>,
}

impl EncodedImage {
    /// Read the header of `bytes` (the `name` column of the data file `path`), checked
    /// against the declared `shape`.
    pub fn new(
        bytes: Vec<u8>,
        path: &Path,
        name: &str,
        shape: &[usize],
    ) -> Result<Self, DataError> {
        let (w, h) = header_dims(&bytes, path, name)?;
        check_declared(path, name, shape, h, w)?;
        Ok(EncodedImage {
            width: w,
            height: h,
            bytes,
            video: None,
        })
    }

    /// A frame of a video feature (its size is the track's, checked against the declared
    /// shape by the reader).
    pub fn from_video(frame: VideoFrame) -> Self {
        let (width, height) = frame.dimensions();
        EncodedImage {
            width,
            height,
            bytes: Vec::new(),
            video: Some(frame),
        }
    }

    /// What identifies the image's content: its bytes, or for a video frame its file and
    /// sample.
    pub fn content_key(&self) -> std::borrow::Cow<'_, [u8]> {
        match &self.video {
            Some(v) => std::borrow::Cow::Owned(v.key()),
            None => std::borrow::Cow::Borrowed(&self.bytes),
        }
    }

    /// Decode to RGB8; `path` and `name` (where it was read from) go into the error. The
    /// decoded size must be the header's.
    pub fn decode(&self, path: &Path, name: &str) -> Result<Image, DataError> {
        let img = match &self.video {
            Some(v) => v.decode()?,
            None => decode_image(&self.bytes, path, name, &[])?,
        };
        if img.width != self.width || img.height != self.height {
            return Err(DataError::invalid(
                path,
                name,
                format!(
                    "image decodes to {}x{} but its header says {}x{}",
                    img.height, img.width, self.height, self.width
                ),
            ));
        }
        Ok(img)
    }
}

/// The encoded image bytes of `rows` of the image column `key` of batch `b` (a
/// `struct<bytes, path>` column, as lerobot writes it); a null or missing value names the
/// file, the column and the row.
fn image_bytes<'a>(
    b: &'a RecordBatch,
    path: &Path,
    key: &str,
    rows: &[usize],
) -> Result<Vec<&'a [u8]>, DataError> {
    let col = column(b, path, key)?;
    let s = col.as_struct_opt().ok_or_else(|| {
        DataError::invalid(
            path,
            key,
            format!("expected struct<bytes, path>, found {}", col.data_type()),
        )
    })?;
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| DataError::MissingField {
            path: path.to_path_buf(),
            field: format!("{key}.bytes"),
        })?;
    let bin = bytes
        .as_binary_opt::<i32>()
        .ok_or_else(|| DataError::invalid(path, key, "bytes is not binary"))?;
    rows.iter()
        .map(|&r| {
            if bin.is_null(r) {
                Err(DataError::invalid(
                    path,
                    key,
                    format!("row {r} has no image bytes"),
                ))
            } else {
                Ok(bin.value(r))
            }
        })
        .collect()
}

/// Per-frame intervention columns, in the order they are looked for: valuerl's, then
/// lerobot's (HIL-SERL recordings).
pub const INTERVENTION_COLUMNS: [&str; 2] = ["human_intervention", "intervention"];

/// The success signal of a dataset ([`SuccessSource`]): the user's column, valuerl's episode
/// column, `next.success`, the last `next.reward`, in that order; a user's column must be a
/// declared feature.
fn success_source(
    info: &Info,
    info_path: &Path,
    opts: &OpenOptions,
    has_episode_success: bool,
) -> Result<Option<SuccessSource>, DataError> {
    if let Some(c) = &opts.success_column {
        if !info.features.contains_key(c) {
            return Err(DataError::invalid(
                info_path,
                &format!("features.{c}"),
                format!(
                    "--success-column {c:?} is not a feature of the dataset (it has {:?})",
                    info.features.keys().collect::<Vec<_>>()
                ),
            ));
        }
        return Ok(Some(SuccessSource::Column(c.clone())));
    }
    Ok(if has_episode_success {
        Some(SuccessSource::Episodes)
    } else if info.features.contains_key("next.success") {
        Some(SuccessSource::NextSuccess)
    } else if info.features.contains_key("next.reward") {
        Some(SuccessSource::LastReward)
    } else {
        None
    })
}

/// A per-frame column read as true / false: booleans, integers and floats (non-zero is
/// true, as lerobot stores `next.success` in any of them).
fn truthy(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<bool>, DataError> {
    match a.data_type() {
        DataType::Boolean | DataType::Int64 => bools(a, path, name),
        DataType::Int32 | DataType::UInt64 => {
            Ok(ints(a, path, name)?.into_iter().map(|v| v > 0).collect())
        }
        _ => Ok(float_rows(a, path, name, 1)?
            .into_iter()
            .map(|r| r[0] > 0.0)
            .collect()),
    }
}

/// What the metadata of a dataset lists, before it is checked against the data.
struct Opened {
    /// Task strings by `task_index`.
    tasks: Vec<String>,
    /// Per-episode metadata, in listing order.
    episodes: Vec<EpisodeMeta>,
    /// The data file of each episode.
    files: Vec<PathBuf>,
    /// `episode_index` and `length` of each episode as written (negative ones included).
    indices: Vec<i64>,
    lengths: Vec<i64>,
    /// Where each episode is listed, and its global index range.
    listed: Vec<Listed>,
    /// Per episode: where each video feature's frames are.
    videos: Vec<HashMap<String, VideoRef>>,
    /// Whether every episode carries valuerl's `valuerl/success`.
    has_success: bool,
    /// Whether every episode carries valuerl's `valuerl/intervention_frames`.
    has_intervention_count: bool,
}

impl Dataset {
    /// Open the dataset at `root` (v3.0 or v2.1), read its metadata and check it against
    /// the data ([`crate::check`]); success comes from the dataset's own signals.
    pub fn open(root: &Path) -> Result<Dataset, DataError> {
        Self::open_with(root, &OpenOptions::default())
    }

    /// [`Dataset::open`] with options (a success column chosen by the user).
    pub fn open_with(root: &Path, opts: &OpenOptions) -> Result<Dataset, DataError> {
        if !root.exists() {
            // A rewrite killed between its two renames left the dataset beside its place.
            valuerl_fs::StagedDir::recover(root)?;
        }
        let info = Info::read(root)?;
        let info_path = root.join("meta/info.json");
        for name in ["observation.state", "action"] {
            if info.feature(name).is_none() {
                return Err(DataError::MissingField {
                    path: info_path.clone(),
                    field: format!("features.{name}"),
                });
            }
        }
        let mut o = if info.codebase_version == "v3.0" {
            Self::open_v30(root, &info)?
        } else {
            Self::open_v21(root, &info)?
        };
        check_listing(
            &info_path,
            info.total_episodes,
            info.total_frames,
            &o.indices,
            &o.lengths,
            &o.listed,
        )?;
        for e in o.episodes.iter_mut() {
            if e.task.is_empty() {
                e.task = e.instruction.clone();
            }
        }
        let success_source = success_source(&info, &info_path, opts, o.has_success)?;
        let intervention = if o.has_intervention_count {
            None
        } else {
            INTERVENTION_COLUMNS
                .into_iter()
                .find(|n| info.features.contains_key(*n))
        };
        let mut ds = Dataset {
            root: root.to_path_buf(),
            info,
            tasks: o.tasks,
            episodes: std::mem::take(&mut o.episodes),
            files: o.files,
            videos: o.videos,
            success_source,
            footers: FooterCache::default(),
            video_cache: VideoCache::default(),
        };
        let scanned = ds.scan(&o.listed, intervention)?;
        ds.apply(scanned, intervention.is_some());
        Ok(ds)
    }

    fn open_v30(root: &Path, info: &Info) -> Result<Opened, DataError> {
        let tpath = root.join("meta/tasks.parquet");
        let mut tasks: Vec<(i64, String)> = Vec::new();
        for b in read_parquet(&tpath)? {
            let idx = ints(column(&b, &tpath, "task_index")?, &tpath, "task_index")?;
            let name = ["__index_level_0__", "task"]
                .into_iter()
                .find(|n| b.column_by_name(n).is_some())
                .unwrap_or("task");
            let s = strings(column(&b, &tpath, name)?, &tpath, name)?;
            for (i, t) in idx.into_iter().zip(s) {
                tasks.push((i, t.unwrap_or_default()));
            }
        }
        tasks.sort_by_key(|t| t.0);
        let tasks: Vec<String> = tasks.into_iter().map(|t| t.1).collect();
        let edir = root.join("meta/episodes");
        let mut efiles = Vec::new();
        let rd = std::fs::read_dir(&edir).map_err(|_| DataError::Missing { path: edir.clone() })?;
        for chunk in rd.flatten() {
            if let Ok(inner) = std::fs::read_dir(chunk.path()) {
                for f in inner.flatten() {
                    if f.path().extension().is_some_and(|x| x == "parquet") {
                        efiles.push(f.path());
                    }
                }
            }
        }
        efiles.sort();
        if efiles.is_empty() {
            return Err(DataError::Missing {
                path: edir.join("chunk-000/file-000.parquet"),
            });
        }
        let info_path = root.join("meta/info.json");
        let video_keys = info.video_keys();
        let mut o = Opened {
            tasks,
            episodes: Vec::new(),
            files: Vec::new(),
            indices: Vec::new(),
            lengths: Vec::new(),
            listed: Vec::new(),
            videos: Vec::new(),
            has_success: true,
            has_intervention_count: true,
        };
        for path in efiles {
            for b in read_parquet(&path)? {
                let idx = ints(column(&b, &path, "episode_index")?, &path, "episode_index")?;
                let len = ints(column(&b, &path, "length")?, &path, "length")?;
                let tl = str_lists(column(&b, &path, "tasks")?, &path, "tasks")?;
                let ci = ints(
                    column(&b, &path, "data/chunk_index")?,
                    &path,
                    "data/chunk_index",
                )?;
                let fi = ints(
                    column(&b, &path, "data/file_index")?,
                    &path,
                    "data/file_index",
                )?;
                let opt_ints = |n: &str| -> Result<Option<Vec<i64>>, DataError> {
                    b.column_by_name(n).map(|c| ints(c, &path, n)).transpose()
                };
                let opt_strs = |n: &str| -> Option<Vec<Option<String>>> {
                    b.column_by_name(n).and_then(|c| strings(c, &path, n).ok())
                };
                let mut video_cols = Vec::with_capacity(video_keys.len());
                for k in &video_keys {
                    let name = |f: &str| format!("videos/{k}/{f}");
                    let (cn, fname, tn) = (
                        name("chunk_index"),
                        name("file_index"),
                        name("from_timestamp"),
                    );
                    video_cols.push((
                        k,
                        ints(column(&b, &path, &cn)?, &path, &cn)?,
                        ints(column(&b, &path, &fname)?, &path, &fname)?,
                        floats64(column(&b, &path, &tn)?, &path, &tn)?,
                    ));
                }
                let from = opt_ints("dataset_from_index")?;
                let to = opt_ints("dataset_to_index")?;
                let succ = b
                    .column_by_name("valuerl/success")
                    .map(|c| bools(c, &path, "valuerl/success"))
                    .transpose()?;
                let sf = opt_ints("valuerl/success_frame")?;
                let iv = opt_ints("valuerl/intervention_frames")?;
                o.has_success &= succ.is_some();
                o.has_intervention_count &= iv.is_some();
                let bnd = b
                    .column_by_name("valuerl/subgoal_boundaries")
                    .map(|c| int_lists(c, &path, "valuerl/subgoal_boundaries"))
                    .transpose()?;
                let names = b
                    .column_by_name("valuerl/stage_names")
                    .map(|c| str_lists(c, &path, "valuerl/stage_names"))
                    .transpose()?;
                let es = b
                    .column_by_name("valuerl/error_starts")
                    .map(|c| int_lists(c, &path, "valuerl/error_starts"))
                    .transpose()?;
                let ee = b
                    .column_by_name("valuerl/error_ends")
                    .map(|c| int_lists(c, &path, "valuerl/error_ends"))
                    .transpose()?;
                let ek = b
                    .column_by_name("valuerl/error_kinds")
                    .map(|c| str_lists(c, &path, "valuerl/error_kinds"))
                    .transpose()?;
                let task = opt_strs("valuerl/task");
                let op = opt_strs("valuerl/operator");
                let seeds: Vec<Option<Vec<i64>>> = [
                    "valuerl/seed_layout",
                    "valuerl/seed_operator",
                    "valuerl/seed_intervener",
                    "valuerl/seed_profile",
                ]
                .iter()
                .map(|n| opt_ints(n))
                .collect::<Result<_, _>>()?;
                for r in 0..b.num_rows() {
                    let instruction = tl[r].first().cloned().unwrap_or_default();
                    let starts = es.as_ref().map(|v| v[r].clone()).unwrap_or_default();
                    let ends = ee.as_ref().map(|v| v[r].clone()).unwrap_or_default();
                    let kinds = ek.as_ref().map(|v| v[r].clone()).unwrap_or_default();
                    if starts.len() != ends.len() {
                        return Err(DataError::invalid(
                            &path,
                            "valuerl/error_ends",
                            format!(
                                "episode {}: {} starts but {} ends",
                                idx[r],
                                starts.len(),
                                ends.len()
                            ),
                        ));
                    }
                    let error_segments = starts
                        .iter()
                        .zip(&ends)
                        .enumerate()
                        .map(|(k, (&s, &e))| ErrorSegment {
                            start: s.max(0) as usize,
                            end: e.max(0) as usize,
                            kind: kinds.get(k).cloned().unwrap_or_else(|| "error".into()),
                        })
                        .collect();
                    let seed_at = |k: usize| seeds[k].as_ref().map(|v| v[r] as u64);
                    let seeds = match (seed_at(0), seed_at(1), seed_at(2), seed_at(3)) {
                        (Some(layout), Some(operator), Some(intervener), Some(profile)) => {
                            Some(EpisodeSeeds {
                                layout,
                                operator,
                                intervener,
                                profile,
                            })
                        }
                        _ => None,
                    };
                    let success = succ.as_ref().map(|v| v[r]).unwrap_or(false);
                    o.indices.push(idx[r]);
                    o.lengths.push(len[r]);
                    o.listed.push(Listed {
                        source: path.clone(),
                        range: from.as_ref().zip(to.as_ref()).map(|(f, t)| (f[r], t[r])),
                    });
                    o.episodes.push(EpisodeMeta {
                        episode_index: idx[r].max(0) as usize,
                        task: task.as_ref().and_then(|v| v[r].clone()).unwrap_or_default(),
                        instruction,
                        operator: op.as_ref().and_then(|v| v[r].clone()),
                        success,
                        success_frame: sf.as_ref().and_then(|v| {
                            if v[r] >= 0 {
                                Some(v[r] as usize)
                            } else {
                                None
                            }
                        }),
                        subgoal_boundaries: bnd
                            .as_ref()
                            .map(|v| v[r].iter().map(|&x| x.max(0) as usize).collect())
                            .unwrap_or_default(),
                        stage_names: names.as_ref().map(|v| v[r].clone()).unwrap_or_default(),
                        error_segments,
                        seeds,
                        length: len[r].max(0) as usize,
                        intervention_frames: iv.as_ref().map(|v| v[r].max(0) as usize).unwrap_or(0),
                    });
                    o.files.push(resolve_template(
                        root,
                        &info.data_path,
                        &[
                            ("chunk_index", TemplateValue::Int(ci[r])),
                            ("file_index", TemplateValue::Int(fi[r])),
                        ],
                        &info_path,
                        "data_path",
                    )?);
                    let mut videos = HashMap::with_capacity(video_cols.len());
                    for (k, chunk, file, from) in &video_cols {
                        let file = resolve_template(
                            root,
                            info.video_path.as_deref().unwrap_or_default(),
                            &[
                                ("video_key", TemplateValue::Str(k)),
                                ("chunk_index", TemplateValue::Int(chunk[r])),
                                ("file_index", TemplateValue::Int(file[r])),
                            ],
                            &info_path,
                            "video_path",
                        )?;
                        let from = from[r];
                        if !(from.is_finite() && from >= 0.0) {
                            return Err(DataError::invalid(
                                &path,
                                &format!("videos/{k}/from_timestamp"),
                                format!("episode {}: {from} is not a time", idx[r]),
                            ));
                        }
                        videos.insert(k.to_string(), VideoRef { file, from });
                    }
                    o.videos.push(videos);
                }
            }
        }
        Ok(o)
    }

    fn open_v21(root: &Path, info: &Info) -> Result<Opened, DataError> {
        let read_lines = |p: &Path| -> Result<Vec<serde_json::Value>, DataError> {
            let text = std::fs::read_to_string(p).map_err(|_| DataError::Missing {
                path: p.to_path_buf(),
            })?;
            text.lines()
                .filter(|l| !l.trim().is_empty())
                .enumerate()
                .map(|(i, l)| {
                    serde_json::from_str(l).map_err(|e| DataError::Json {
                        path: p.to_path_buf(),
                        message: format!("line {}: {e}", i + 1),
                    })
                })
                .collect()
        };
        let tpath = root.join("meta/tasks.jsonl");
        let mut tasks: Vec<(i64, String)> = Vec::new();
        for v in read_lines(&tpath)? {
            let i = v
                .get("task_index")
                .and_then(|x| x.as_i64())
                .ok_or_else(|| DataError::MissingField {
                    path: tpath.clone(),
                    field: "task_index".into(),
                })?;
            let t =
                v.get("task")
                    .and_then(|x| x.as_str())
                    .ok_or_else(|| DataError::MissingField {
                        path: tpath.clone(),
                        field: "task".into(),
                    })?;
            tasks.push((i, t.to_string()));
        }
        tasks.sort_by_key(|t| t.0);
        let epath = root.join("meta/episodes.jsonl");
        let info_path = root.join("meta/info.json");
        let mut o = Opened {
            tasks: tasks.into_iter().map(|t| t.1).collect(),
            episodes: Vec::new(),
            files: Vec::new(),
            indices: Vec::new(),
            lengths: Vec::new(),
            listed: Vec::new(),
            videos: Vec::new(),
            has_success: false,
            has_intervention_count: false,
        };
        let video_keys = info.video_keys();
        for v in read_lines(&epath)? {
            let int = |name: &str| {
                v.get(name)
                    .and_then(|x| x.as_i64())
                    .ok_or_else(|| DataError::MissingField {
                        path: epath.clone(),
                        field: name.into(),
                    })
            };
            let (index, len) = (int("episode_index")?, int("length")?);
            o.indices.push(index);
            o.lengths.push(len);
            o.listed.push(Listed {
                source: epath.clone(),
                range: None,
            });
            let (i, length) = (index.max(0) as usize, len.max(0) as usize);
            let instruction = v
                .get("tasks")
                .and_then(|t| t.get(0))
                .and_then(|t| t.as_str())
                .unwrap_or("")
                .to_string();
            o.episodes.push(EpisodeMeta {
                episode_index: i,
                task: String::new(),
                instruction,
                operator: None,
                success: false,
                success_frame: None,
                subgoal_boundaries: Vec::new(),
                stage_names: Vec::new(),
                error_segments: Vec::new(),
                seeds: None,
                length,
                intervention_frames: 0,
            });
            let chunk = i / info.chunks_size.max(1);
            o.files.push(resolve_template(
                root,
                &info.data_path,
                &[
                    ("episode_chunk", TemplateValue::Int(chunk as i64)),
                    ("episode_index", TemplateValue::Int(index)),
                ],
                &info_path,
                "data_path",
            )?);
            let mut videos = HashMap::with_capacity(video_keys.len());
            for k in &video_keys {
                let file = resolve_template(
                    root,
                    info.video_path.as_deref().unwrap_or_default(),
                    &[
                        ("episode_chunk", TemplateValue::Int(chunk as i64)),
                        ("video_key", TemplateValue::Str(k)),
                        ("episode_index", TemplateValue::Int(index)),
                    ],
                    &info_path,
                    "video_path",
                )?;
                videos.insert(k.clone(), VideoRef { file, from: 0.0 });
            }
            o.videos.push(videos);
        }
        Ok(o)
    }

    /// Read the index columns (and the success and intervention columns where needed) of
    /// every data file once, checking each listed episode's rows against its metadata
    /// ([`EpisodeScan::take`]) before anything else reads the data.
    fn scan(
        &self,
        listed: &[Listed],
        intervention: Option<&str>,
    ) -> Result<Vec<Scanned>, DataError> {
        let success_col = match &self.success_source {
            Some(SuccessSource::Column(c)) => Some(c.as_str()),
            Some(SuccessSource::NextSuccess) => Some("next.success"),
            _ => None,
        };
        let reward_col =
            (self.success_source == Some(SuccessSource::LastReward)).then_some("next.reward");
        let wanted = |n: &str| {
            ["episode_index", "frame_index", "index"].contains(&n)
                || Some(n) == success_col
                || Some(n) == reward_col
                || Some(n) == intervention
        };
        // Data files in order of first use, each with its episodes (index -> position).
        let mut by_file: Vec<(&PathBuf, HashMap<i64, usize>)> = Vec::new();
        let mut slot: HashMap<&PathBuf, usize> = HashMap::new();
        for (pos, f) in self.files.iter().enumerate() {
            let e = self.episodes[pos].episode_index as i64;
            let k = *slot.entry(f).or_insert_with(|| {
                by_file.push((f, HashMap::new()));
                by_file.len() - 1
            });
            by_file[k].1.insert(e, pos);
        }
        let mut scans: Vec<EpisodeScan> = (0..self.episodes.len())
            .map(|_| EpisodeScan::default())
            .collect();
        for (path, positions) in &by_file {
            for b in read_parquet_episode(path, None, &wanted, &self.footers)? {
                let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
                let opt_ints = |n: &str| -> Result<Option<Vec<i64>>, DataError> {
                    b.column_by_name(n).map(|c| ints(c, path, n)).transpose()
                };
                let fi = opt_ints("frame_index")?;
                let idx = opt_ints("index")?;
                let succ = success_col
                    .map(|n| truthy(column(&b, path, n)?, path, n))
                    .transpose()?;
                let reward = reward_col
                    .map(|n| float_rows(column(&b, path, n)?, path, n, 1))
                    .transpose()?;
                let interv = intervention
                    .and_then(|n| b.column_by_name(n).map(|c| truthy(c, path, n)))
                    .transpose()?;
                for (r, e) in ep.iter().enumerate() {
                    let Some(&pos) = positions.get(e) else {
                        continue;
                    };
                    let s = &mut scans[pos];
                    let at = s.rows;
                    s.take(
                        path,
                        *e,
                        self.episodes[pos].length,
                        listed[pos].range,
                        fi.as_ref().map(|v| v[r]),
                        idx.as_ref().map(|v| v[r]),
                    )?;
                    if succ.as_ref().is_some_and(|v| v[r]) && s.out.success_frame.is_none() {
                        s.out.success_frame = Some(at);
                    }
                    if let Some(v) = &reward {
                        s.out.last_reward = Some(f64::from(v[r][0]));
                    }
                    s.out.interventions += usize::from(interv.as_ref().is_some_and(|v| v[r]));
                }
            }
            for &pos in positions.values() {
                let m = &self.episodes[pos];
                check_length(path, m.episode_index, scans[pos].rows, m.length)?;
            }
        }
        Ok(scans.into_iter().map(|s| s.out).collect())
    }

    /// Success and intervention counts from the scan, where the metadata had none.
    fn apply(&mut self, scanned: Vec<Scanned>, count_interventions: bool) {
        for (m, s) in self.episodes.iter_mut().zip(scanned) {
            match &self.success_source {
                Some(SuccessSource::Column(_)) | Some(SuccessSource::NextSuccess) => {
                    m.success = s.success_frame.is_some();
                    m.success_frame = s.success_frame;
                }
                Some(SuccessSource::LastReward) => {
                    m.success = s.last_reward.is_some_and(|r| r > 0.0);
                    m.success_frame = m.success.then(|| m.length.saturating_sub(1));
                }
                Some(SuccessSource::Episodes) | None => {}
            }
            if count_interventions {
                m.intervention_frames = s.interventions;
            }
        }
    }

    /// Where success comes from, or an error saying how to supply it, for work that needs
    /// success (value targets, ground-truth metrics and labels).
    pub fn require_success(&self) -> Result<&SuccessSource, DataError> {
        self.success_source
            .as_ref()
            .ok_or_else(|| DataError::NoSuccess {
                path: self.root.clone(),
            })
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether the dataset has no episodes.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Position in [`Dataset::episodes`] of the episode with index `e`.
    pub(crate) fn position(&self, e: usize) -> Result<usize, DataError> {
        self.episodes
            .iter()
            .position(|m| m.episode_index == e)
            .ok_or(DataError::NoEpisode {
                path: self.root.clone(),
                episode: e,
                total: self.episodes.len(),
            })
    }

    /// Total frames over all episodes.
    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length).sum()
    }

    /// Read episode `e` with all its frames (images decoded when `load_images`).
    pub fn episode(&self, e: usize, load_images: bool) -> Result<Episode, DataError> {
        let pos = self.position(e)?;
        let meta = self.episodes[pos].clone();
        let path = &self.files[pos];
        let sdim = self
            .info
            .feature("observation.state")
            .and_then(|f| f.shape.first().copied())
            .unwrap_or(0);
        let adim = self
            .info
            .feature("action")
            .and_then(|f| f.shape.first().copied())
            .unwrap_or(0);
        let edim = self
            .info
            .feature(ENV_STATE)
            .and_then(|f| f.shape.first().copied())
            .unwrap_or(0);
        let image_keys = self.info.image_keys();
        let keep = |n: &str| load_images || !image_keys.iter().any(|k| k == n);
        let mut frames = Vec::new();
        for b in read_parquet_episode(path, Some(e as i64), &keep, &self.footers)? {
            let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
            let rows: Vec<usize> = (0..b.num_rows()).filter(|&r| ep[r] == e as i64).collect();
            if rows.is_empty() {
                continue;
            }
            let state = float_rows(
                column(&b, path, "observation.state")?,
                path,
                "observation.state",
                sdim,
            )?;
            let action = float_rows(column(&b, path, "action")?, path, "action", adim)?;
            let env_state = match (b.column_by_name(ENV_STATE), edim) {
                (Some(c), d) if d > 0 => Some(float_rows(c, path, ENV_STATE, d)?),
                _ => None,
            };
            let opt_ints = |n: &str| -> Result<Option<Vec<i64>>, DataError> {
                b.column_by_name(n).map(|c| ints(c, path, n)).transpose()
            };
            let opt_bools = |n: &str| -> Result<Option<Vec<bool>>, DataError> {
                b.column_by_name(n).map(|c| bools(c, path, n)).transpose()
            };
            let stage = opt_ints("subgoal_index")?;
            let is_error = opt_bools("is_error")?;
            let interv = match opt_bools(INTERVENTION_COLUMNS[0])? {
                Some(v) => Some(v),
                None => opt_bools(INTERVENTION_COLUMNS[1])?,
            };
            let done = opt_bools("next.done")?;
            let reward = b
                .column_by_name("next.reward")
                .map(|c| float_rows(c, path, "next.reward", 1))
                .transpose()?;
            let mut imgs = if load_images {
                let times = frame_times(&b, path, &rows, frames.len(), self.info.fps)?;
                self.image_cells(
                    pos,
                    &b,
                    path,
                    &rows,
                    &times,
                    decode_image,
                    |v, key, shape| {
                        let img = v.decode()?;
                        check_declared(v.path(), key, shape, img.height, img.width)?;
                        Ok(img)
                    },
                )?
            } else {
                vec![Vec::new(); rows.len()]
            };
            for (k, &r) in rows.iter().enumerate() {
                frames.push(Frame {
                    state: state[r].clone(),
                    environment_state: env_state.as_ref().map(|v| v[r].clone()).unwrap_or_default(),
                    action: action[r].clone(),
                    images: std::mem::take(&mut imgs[k]),
                    reward: reward.as_ref().map(|v| v[r][0]).unwrap_or(0.0),
                    done: done.as_ref().map(|v| v[r]).unwrap_or(false),
                    stage: stage.as_ref().map(|v| v[r].max(0) as usize).unwrap_or(0),
                    is_error: is_error.as_ref().map(|v| v[r]).unwrap_or(false),
                    intervention: interv.as_ref().map(|v| v[r]).unwrap_or(false),
                });
            }
        }
        check_length(path, e, frames.len(), meta.length)?;
        Ok(Episode { meta, frames })
    }
}

impl Dataset {
    /// The image features in [`Info::image_keys`] order: the cameras of [`Frame::images`]
    /// are read by name in the order `info.json` declares them, whatever the order of the
    /// data columns, so every consumer that maps a camera name to a position through
    /// [`Info::image_keys`] gets that camera's pixels.
    fn image_columns(&self) -> Vec<String> {
        self.info.image_keys()
    }

    /// Every camera of `rows` of batch `b` (episode at `pos`, frames at `times` seconds
    /// from its start): `cell(bytes, path, column, declared shape)` of an image feature,
    /// `vcell(frame, column, declared shape)` of a video feature; `[row][camera]`, cameras in
    /// [`Dataset::image_columns`] order.
    #[allow(clippy::too_many_arguments)]
    fn image_cells<T>(
        &self,
        pos: usize,
        b: &RecordBatch,
        path: &Path,
        rows: &[usize],
        times: &[f64],
        cell: impl Fn(&[u8], &Path, &str, &[usize]) -> Result<T, DataError>,
        vcell: impl Fn(VideoFrame, &str, &[usize]) -> Result<T, DataError>,
    ) -> Result<Vec<Vec<T>>, DataError> {
        let mut out: Vec<Vec<T>> = (0..rows.len()).map(|_| Vec::new()).collect();
        let e = self.episodes[pos].episode_index;
        for key in &self.image_columns() {
            let shape = self.info.feature(key).map(|f| f.shape).unwrap_or_default();
            if let Some(v) = self.videos[pos].get(key) {
                let file = self.video_cache.file(&v.file)?;
                let (w, h) = file.dimensions();
                check_declared(&v.file, key, &shape, h, w)?;
                for (k, t) in times.iter().enumerate() {
                    let frame =
                        file.frame_at(v.from + t, &format!("{key} episode {e} at {t:.4} s"))?;
                    out[k].push(vcell(frame, key, &shape)?);
                }
            } else {
                for (k, bytes) in image_bytes(b, path, key, rows)?.into_iter().enumerate() {
                    out[k].push(cell(bytes, path, key, &shape)?);
                }
            }
        }
        Ok(out)
    }

    /// The images of episode `e`, still encoded: `[frame][camera]`, cameras in the order of
    /// [`Frame::images`] from [`Dataset::episode`]. Reads only the image columns.
    pub fn episode_images(&self, e: usize) -> Result<Vec<Vec<EncodedImage>>, DataError> {
        let pos = self.position(e)?;
        let length = self.episodes[pos].length;
        let path = &self.files[pos];
        let image_keys = self.info.image_keys();
        let keep = |n: &str| {
            ["episode_index", "timestamp"].contains(&n) || image_keys.iter().any(|k| k == n)
        };
        let mut out = Vec::with_capacity(length);
        for b in read_parquet_episode(path, Some(e as i64), &keep, &self.footers)? {
            let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
            let rows: Vec<usize> = (0..b.num_rows()).filter(|&r| ep[r] == e as i64).collect();
            let times = frame_times(&b, path, &rows, out.len(), self.info.fps)?;
            out.extend(self.image_cells(
                pos,
                &b,
                path,
                &rows,
                &times,
                |bytes, path, key, shape| EncodedImage::new(bytes.to_vec(), path, key, shape),
                |frame, _, _| Ok(EncodedImage::from_video(frame)),
            )?);
        }
        check_length(path, e, out.len(), length)?;
        Ok(out)
    }
}

impl Dataset {
    /// One float vector per-frame column (e.g. `action.policy`) of episode `e`: one row of
    /// the declared width per frame; a missing column or a non-finite value names the file
    /// and the column.
    pub fn frame_column_vec(&self, e: usize, name: &str) -> Result<Vec<Vec<f32>>, DataError> {
        let pos = self.position(e)?;
        let path = &self.files[pos];
        let dim = self
            .info
            .feature(name)
            .and_then(|f| f.shape.first().copied())
            .ok_or_else(|| DataError::MissingField {
                path: self.root.join("meta/info.json"),
                field: name.to_string(),
            })?;
        let keep = |n: &str| n == "episode_index" || n == name;
        let mut out = Vec::new();
        for b in read_parquet_episode(path, Some(e as i64), &keep, &self.footers)? {
            let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
            let rows = float_rows(column(&b, path, name)?, path, name, dim)?;
            for (r, row) in rows.into_iter().enumerate() {
                if ep[r] == e as i64 {
                    if row.iter().any(|v| !v.is_finite()) {
                        return Err(DataError::invalid(
                            path,
                            name,
                            format!("episode {e} frame {}: value is not finite", out.len()),
                        ));
                    }
                    out.push(row);
                }
            }
        }
        Ok(out)
    }

    /// One integer per-frame column (e.g. `index`, `quality`) of episode `e`; a missing
    /// column names the file and the column.
    pub fn frame_column_i64(&self, e: usize, name: &str) -> Result<Vec<i64>, DataError> {
        let pos = self.position(e)?;
        let path = &self.files[pos];
        let keep = |n: &str| n == "episode_index" || n == name;
        let mut out = Vec::with_capacity(self.episodes[pos].length);
        for b in read_parquet_episode(path, Some(e as i64), &keep, &self.footers)? {
            let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
            let vals = ints(column(&b, path, name)?, path, name)?;
            out.extend(
                ep.iter()
                    .zip(vals)
                    .filter(|(x, _)| **x == e as i64)
                    .map(|(_, v)| v),
            );
        }
        Ok(out)
    }

    /// One numeric per-frame column (e.g. `value`) of episode `e`, as `f64`.
    pub fn frame_column_f64(&self, e: usize, name: &str) -> Result<Vec<f64>, DataError> {
        let pos = self.position(e)?;
        let path = &self.files[pos];
        let keep = |n: &str| n == "episode_index" || n == name;
        let mut out = Vec::new();
        for b in read_parquet_episode(path, Some(e as i64), &keep, &self.footers)? {
            let ep = ints(column(&b, path, "episode_index")?, path, "episode_index")?;
            let col = column(&b, path, name)?;
            let vals = floats64(col, path, name)?;
            for (r, v) in vals.into_iter().enumerate() {
                if ep[r] == e as i64 {
                    if !v.is_finite() {
                        return Err(DataError::invalid(
                            path,
                            name,
                            format!("episode {e} frame {}: value is not finite", out.len()),
                        ));
                    }
                    out.push(v);
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn png_of(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(&vec![7u8; (w * h * 3) as usize])
            .unwrap();
        wr.finish().unwrap();
        out
    }

    /// A header beyond the size limit, or one that disagrees with the declared shape, is
    /// refused from the header alone; a matching one decodes.
    #[test]
    fn image_headers_are_checked_before_decoding() {
        let p = Path::new("/d/data/chunk-000/file-000.parquet");
        let wide = png_of(MAX_IMAGE_SIDE + 1, 1);
        let e = EncodedImage::new(wide.clone(), p, "observation.images.top", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("outside") && e.contains("observation.images.top"),
            "{e}"
        );
        assert!(decode_image(&wide, p, "cam", &[]).is_err());
        let small = png_of(4, 2);
        let e = decode_image(&small, p, "cam", &[8, 8, 3])
            .unwrap_err()
            .to_string();
        assert!(e.contains("declares shape"), "{e}");
        let img = decode_image(&small, p, "cam", &[2, 4, 3]).unwrap();
        assert_eq!((img.width, img.height, img.rgb.len()), (4, 2, 24));
        assert!(decode_image(&small[..small.len() / 2], p, "cam", &[]).is_err());
    }

    /// A 4 x 2 RGB PNG with distinct pixels.
    fn png() -> Vec<u8> {
        let img =
            image::RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8 * 60, y as u8 * 90, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn encoded_image_reads_the_header_and_decodes_to_the_pixels() {
        let p = Path::new("ds/data.parquet");
        let e = EncodedImage::new(png(), p, "observation.images.scene", &[2, 4, 3]).unwrap();
        assert_eq!((e.width, e.height), (4, 2));
        let d = e.decode(p, "observation.images.scene").unwrap();
        assert_eq!((d.width, d.height), (4, 2));
        // Pixel (x 3, y 1), row-major RGB.
        assert_eq!(&d.rgb[(4 + 3) * 3..(4 + 3) * 3 + 3], &[180, 90, 7]);
        // Channel-first declared shapes are checked too.
        assert!(EncodedImage::new(png(), p, "k", &[3, 2, 4]).is_ok());
    }

    #[test]
    fn encoded_image_errors_name_the_file_and_the_column() {
        let p = Path::new("ds/data/file-000.parquet");
        let key = "observation.images.wrist";
        let msg = EncodedImage::new(png(), p, key, &[64, 64, 3])
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("file-000.parquet") && msg.contains(key),
            "{msg}"
        );
        assert!(msg.contains("2x4") && msg.contains("[64, 64, 3]"), "{msg}");
        let msg = EncodedImage::new(b"not an image".to_vec(), p, key, &[])
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("file-000.parquet") && msg.contains(key),
            "{msg}"
        );
        // A good header over damaged pixel data loads, and its decode fails naming both.
        let mut bad = png();
        let n = bad.len();
        let idat = bad.windows(4).position(|w| w == b"IDAT").unwrap() + 4;
        for b in &mut bad[idat..n - 12] {
            *b ^= 0x5a;
        }
        let e = EncodedImage::new(bad, p, key, &[2, 4, 3]).unwrap();
        let msg = e.decode(p, key).unwrap_err().to_string();
        assert!(
            msg.contains("file-000.parquet") && msg.contains(key),
            "{msg}"
        );
        assert!(msg.contains("cannot decode image"), "{msg}");
    }
}
