//! Camera frames stored as video (LeRobot `video` features): mp4 files demuxed with `re_mp4`,
//! AV1 decoded with `re_rav1d` (a Rust port of dav1d) and H.264 with OpenH264 (built from
//! source by its crate), so no system library is needed.
//!
//! Frame `i` of an episode is the frame shown at `from_timestamp + timestamp_i` in its file
//! (`timestamp_i = i / fps` as lerobot writes it), as lerobot's decoders return it: the
//! sample whose presentation time is within [`TOLERANCE_S`] of it. Frames are decoded a
//! group of pictures (GOP: a sync sample and the samples up to the next one) at a time, from
//! a clean decoder state (a fresh OpenH264 decoder, or the file's dav1d decoder flushed), and
//! decoded GOPs are kept in a cache bounded in bytes ([`VideoCache`]), shared by the clones
//! of a dataset; nothing is decoded until a frame is asked for.
//!
//! YUV is converted to RGB with the BT.601 matrix in limited range unless the AV1 stream
//! signals BT.709 or full range (what FFmpeg's swscale, behind lerobot's PyAV decoder, does
//! for streams that signal nothing, as lerobot's encoder writes them), chroma taken from the
//! co-sited sample (no interpolation).

use crate::DataError;
use re_rav1d::dav1d;
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use valuerl_core::Image;

/// How far (seconds) a frame's presentation time may be from the time asked for; lerobot's
/// `tolerance_s` default.
pub const TOLERANCE_S: f64 = 1e-4;

/// Default byte budget of a dataset's decoded-frame cache.
pub const DEFAULT_CACHE_BYTES: usize = 256 << 20;

/// The video codecs valuerl decodes.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Codec {
    /// AV1 (`av01`): the sequence header OBUs of `av1C`.
    Av1 { config_obus: Vec<u8> },
    /// H.264 (`avc1`): NAL length size and the SPS / PPS of `avcC`, each with a start code.
    H264 {
        nal_len: usize,
        parameter_sets: Vec<u8>,
    },
}

/// One sample (coded frame) of the video track, in decode order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sample {
    offset: u64,
    size: u64,
    /// Presentation time in track time units (first frame at 0).
    cts: i64,
    is_sync: bool,
}

/// An mp4 file's video track, parsed (its sample table; no frame is decoded).
#[derive(Debug)]
pub struct VideoFile {
    path: PathBuf,
    /// Identity in the cache.
    id: usize,
    codec: Codec,
    width: u32,
    height: u32,
    timescale: u64,
    samples: Vec<Sample>,
    /// Index into `samples` of each GOP's first sample, increasing.
    gops: Vec<usize>,
    /// Samples in presentation order: (cts, index into `samples`).
    by_time: Vec<(i64, usize)>,
    cache: VideoCache,
    /// An AV1 decoder kept between GOPs (flushed after each), as creating one costs more
    /// than decoding a small GOP.
    av1: Mutex<Option<KeptDecoder>>,
}

/// The AV1 decoder a file keeps between GOPs.
struct KeptDecoder(dav1d::Decoder);

impl std::fmt::Debug for KeptDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("dav1d::Decoder")
    }
}

/// Decoded GOPs of a dataset's video files, bounded in bytes: the least recently used GOP is
/// dropped when a new one would exceed the budget.
#[derive(Debug, Clone)]
pub struct VideoCache(Arc<Mutex<CacheInner>>);

#[derive(Debug, Default)]
struct CacheInner {
    budget: usize,
    bytes: usize,
    clock: u64,
    files: HashMap<PathBuf, Arc<VideoFile>>,
    next_id: usize,
    /// (file id, GOP) -> its frames and their last use.
    gops: HashMap<(usize, usize), CachedGop>,
}

/// A decoded GOP's frames in presentation order, and the cache clock at its last use.
type CachedGop = (Arc<Vec<Image>>, u64);

impl Default for VideoCache {
    fn default() -> Self {
        Self::with_budget(DEFAULT_CACHE_BYTES)
    }
}

impl VideoCache {
    /// A cache keeping at most `budget` bytes of decoded frames (at least one GOP).
    pub fn with_budget(budget: usize) -> Self {
        VideoCache(Arc::new(Mutex::new(CacheInner {
            budget,
            ..CacheInner::default()
        })))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, CacheInner> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The parsed video file at `path` (parsed once per cache).
    pub fn file(&self, path: &Path) -> Result<Arc<VideoFile>, DataError> {
        let id = {
            let mut c = self.lock();
            if let Some(f) = c.files.get(path) {
                return Ok(f.clone());
            }
            c.next_id += 1;
            c.next_id
        };
        let f = Arc::new(VideoFile::open(path, id, self.clone())?);
        let mut c = self.lock();
        Ok(c.files.entry(path.to_path_buf()).or_insert(f).clone())
    }

    fn get(&self, key: (usize, usize)) -> Option<Arc<Vec<Image>>> {
        let mut c = self.lock();
        c.clock += 1;
        let now = c.clock;
        c.gops.get_mut(&key).map(|(frames, used)| {
            *used = now;
            frames.clone()
        })
    }

    fn put(&self, key: (usize, usize), frames: Arc<Vec<Image>>) {
        let size: usize = frames.iter().map(|f| f.rgb.len()).sum();
        let mut c = self.lock();
        while c.bytes + size > c.budget && !c.gops.is_empty() {
            let oldest = c
                .gops
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| *k);
            if let Some(k) = oldest {
                if let Some((old, _)) = c.gops.remove(&k) {
                    c.bytes -= old.iter().map(|f| f.rgb.len()).sum::<usize>();
                }
            }
        }
        c.clock += 1;
        let now = c.clock;
        c.bytes += size;
        if let Some((old, _)) = c.gops.insert(key, (frames, now)) {
            c.bytes -= old.iter().map(|f| f.rgb.len()).sum::<usize>();
        }
    }

    /// Bytes of decoded frames held now.
    pub fn held_bytes(&self) -> usize {
        self.lock().bytes
    }
}

/// A frame of a video file, decoded on demand ([`VideoFrame::decode`]).
#[derive(Debug, Clone)]
pub struct VideoFrame {
    file: Arc<VideoFile>,
    /// Index of the sample in decode order.
    sample: usize,
}

impl PartialEq for VideoFrame {
    fn eq(&self, other: &Self) -> bool {
        self.file.path == other.file.path && self.sample == other.sample
    }
}
impl Eq for VideoFrame {}

impl VideoFrame {
    /// Decode the frame (its whole GOP, once, through the cache).
    pub fn decode(&self) -> Result<Image, DataError> {
        self.file.frame(self.sample)
    }

    /// The file and the sample, as bytes: what identifies the frame's content.
    pub fn key(&self) -> Vec<u8> {
        let mut k = self.file.path.to_string_lossy().into_owned().into_bytes();
        k.extend_from_slice(&(self.sample as u64).to_le_bytes());
        k
    }

    /// The video file the frame is in.
    pub fn path(&self) -> &Path {
        &self.file.path
    }

    /// Width and height of the frame (the track's).
    pub fn dimensions(&self) -> (u32, u32) {
        self.file.dimensions()
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> DataError {
    DataError::invalid(path, "video", message)
}

impl VideoFile {
    /// Parse the video track of the mp4 at `path`. A malformed file, a file without a video
    /// track, or a codec other than AV1 and H.264 is an error naming the file.
    fn open(path: &Path, id: usize, cache: VideoCache) -> Result<VideoFile, DataError> {
        let file = crate::error::open_file(path)?;
        let len = file.metadata().map_err(DataError::io(path))?.len();
        let mut file = file;
        check_boxes(&mut file, len).map_err(|m| invalid(path, format!("malformed mp4: {m}")))?;
        file.seek(SeekFrom::Start(0)).map_err(DataError::io(path))?;
        // re_mp4 asserts on some malformed files: such a file is an error, not a crash.
        let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            re_mp4::Mp4::read(std::io::BufReader::new(file), len)
        }))
        .map_err(|_| invalid(path, "malformed mp4 (the demuxer failed)"))?
        .map_err(|e| invalid(path, format!("malformed mp4: {e}")))?;
        let (_, track) = parsed
            .tracks()
            .iter()
            .find(|(_, t)| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| invalid(path, "no video track"))?;
        let codec = match &track.trak(&parsed).mdia.minf.stbl.stsd.contents {
            re_mp4::StsdBoxContent::Av01(b) => Codec::Av1 {
                // av1C: 4 bytes of fields, then the configuration OBUs.
                config_obus: b.av1c.raw.get(4..).unwrap_or_default().to_vec(),
            },
            re_mp4::StsdBoxContent::Avc1(b) => {
                let c = &b.avcc.contents;
                let mut parameter_sets = Vec::new();
                for s in c.sequence_parameter_sets.iter().chain(&c.picture_parameter_sets) {
                    parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
                    parameter_sets.extend_from_slice(&s.bytes);
                }
                Codec::H264 {
                    nal_len: usize::from(c.length_size_minus_one & 3) + 1,
                    parameter_sets,
                }
            }
            other => {
                return Err(invalid(
                    path,
                    format!(
                        "codec {} is not supported (valuerl decodes AV1 and H.264; re-encode with lerobot's default, libsvtav1)",
                        other.codec_string().unwrap_or_else(|| "unknown".into())
                    ),
                ))
            }
        };
        if track.timescale == 0 {
            return Err(invalid(path, "video track timescale is 0"));
        }
        let mut samples = Vec::with_capacity(track.samples.len());
        for s in &track.samples {
            if s.offset.checked_add(s.size).is_none_or(|end| end > len) {
                return Err(invalid(
                    path,
                    format!("sample {} lies past the end of the file", s.id),
                ));
            }
            samples.push(Sample {
                offset: s.offset,
                size: s.size,
                cts: s.composition_timestamp,
                is_sync: s.is_sync,
            });
        }
        let mut gops: Vec<usize> = (0..samples.len()).filter(|&i| samples[i].is_sync).collect();
        if samples.first().is_some_and(|s| !s.is_sync) {
            return Err(invalid(path, "the first sample is not a sync (key) frame"));
        }
        if gops.is_empty() && !samples.is_empty() {
            gops.push(0);
        }
        let mut by_time: Vec<(i64, usize)> = samples
            .iter()
            .enumerate()
            .map(|(i, s)| (s.cts, i))
            .collect();
        by_time.sort_unstable();
        Ok(VideoFile {
            path: path.to_path_buf(),
            id,
            codec,
            width: u32::from(track.width),
            height: u32::from(track.height),
            timescale: track.timescale,
            samples,
            gops,
            by_time,
            cache,
            av1: Mutex::new(None),
        })
    }

    /// Width and height of the track.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the file has no frame.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The frame shown at `seconds` (within [`TOLERANCE_S`]); `what` (episode and frame)
    /// goes into the error.
    pub fn frame_at(self: &Arc<Self>, seconds: f64, what: &str) -> Result<VideoFrame, DataError> {
        let ticks = seconds * self.timescale as f64;
        let at = self
            .by_time
            .partition_point(|(cts, _)| (*cts as f64) < ticks);
        let near = [at.checked_sub(1), Some(at)]
            .into_iter()
            .flatten()
            .filter_map(|i| self.by_time.get(i))
            .min_by(|a, b| {
                let da = (a.0 as f64 - ticks).abs();
                let db = (b.0 as f64 - ticks).abs();
                da.total_cmp(&db)
            });
        match near {
            Some(&(cts, sample))
                if ((cts as f64 / self.timescale as f64) - seconds).abs() <= TOLERANCE_S =>
            {
                Ok(VideoFrame {
                    file: self.clone(),
                    sample,
                })
            }
            Some(&(cts, _)) => Err(invalid(
                &self.path,
                format!(
                    "{what}: no frame at {seconds:.4} s (the nearest is at {:.4} s); the episode's from_timestamp or the fps disagree with the video",
                    cts as f64 / self.timescale as f64
                ),
            )),
            None => Err(invalid(&self.path, format!("{what}: the video has no frames"))),
        }
    }

    /// The GOP holding sample `i`.
    fn gop_of(&self, i: usize) -> usize {
        self.gops.partition_point(|&g| g <= i).saturating_sub(1)
    }

    /// Decoded frame `sample` (in decode order), through the cache.
    fn frame(&self, sample: usize) -> Result<Image, DataError> {
        let g = self.gop_of(sample);
        let frames = match self.cache.get((self.id, g)) {
            Some(f) => f,
            None => {
                let f = Arc::new(self.decode_gop(g)?);
                self.cache.put((self.id, g), f.clone());
                f
            }
        };
        // Frames are in presentation order; find this sample's rank within its GOP.
        let (start, end) = self.gop_range(g);
        let cts = self.samples[sample].cts;
        let rank = self.samples[start..end]
            .iter()
            .filter(|s| s.cts < cts)
            .count();
        frames
            .get(rank)
            .cloned()
            .ok_or_else(|| invalid(&self.path, format!("sample {sample} did not decode")))
    }

    fn gop_range(&self, g: usize) -> (usize, usize) {
        let start = self.gops.get(g).copied().unwrap_or(0);
        let end = self.gops.get(g + 1).copied().unwrap_or(self.samples.len());
        (start, end)
    }

    /// Read the bytes of sample `i`.
    fn read_sample(&self, file: &mut File, i: usize) -> Result<Vec<u8>, DataError> {
        let s = self.samples[i];
        let mut buf = vec![0; s.size as usize];
        file.seek(SeekFrom::Start(s.offset))
            .and_then(|_| file.read_exact(&mut buf))
            .map_err(DataError::io(&self.path))?;
        Ok(buf)
    }

    /// Decode GOP `g` from a clean decoder state: its frames in presentation order, each checked
    /// to have the track's size.
    fn decode_gop(&self, g: usize) -> Result<Vec<Image>, DataError> {
        let (start, end) = self.gop_range(g);
        let mut file = File::open(&self.path).map_err(DataError::io(&self.path))?;
        let mut coded = Vec::with_capacity(end - start);
        for i in start..end {
            coded.push(self.read_sample(&mut file, i)?);
        }
        let frames = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match &self.codec {
            Codec::Av1 { config_obus } => {
                let kept = self.av1.lock().unwrap_or_else(|p| p.into_inner()).take();
                let mut dec = match kept {
                    Some(KeptDecoder(d)) => d,
                    None => av1_decoder(self.width, self.height)?,
                };
                let frames = decode_av1(&mut dec, config_obus, coded)?;
                // Only a decoder that finished its GOP cleanly is kept.
                dec.flush();
                *self.av1.lock().unwrap_or_else(|p| p.into_inner()) = Some(KeptDecoder(dec));
                Ok(frames)
            }
            Codec::H264 {
                nal_len,
                parameter_sets,
            } => decode_h264(*nal_len, parameter_sets, &coded),
        }))
        .map_err(|_| invalid(&self.path, format!("the decoder failed on GOP {g}")))?
        .map_err(|m| invalid(&self.path, format!("GOP {g} (samples {start}..{end}): {m}")))?;
        if frames.len() != end - start {
            return Err(invalid(
                &self.path,
                format!(
                    "GOP {g}: {} samples decoded to {} frames",
                    end - start,
                    frames.len()
                ),
            ));
        }
        for f in &frames {
            if (f.width, f.height) != (self.width, self.height) {
                return Err(invalid(
                    &self.path,
                    format!(
                        "a frame decodes to {}x{} but the track is {}x{}",
                        f.height, f.width, self.height, self.width
                    ),
                ));
            }
        }
        Ok(frames)
    }
}

/// Boxes that hold only boxes.
const CONTAINERS: [&[u8; 4]; 11] = [
    b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"udta", b"mvex", b"moof",
    b"traf",
];

/// Smallest well-formed size of the fixed-layout boxes the demuxer reads (version 0).
fn min_size(kind: &[u8]) -> u64 {
    match kind {
        b"mvhd" => 108,
        b"tkhd" => 92,
        b"mdhd" => 32,
        b"hdlr" => 32,
        b"stts" | b"stss" | b"ctts" | b"stsc" | b"stco" | b"co64" | b"stsd" | b"elst" => 16,
        b"stsz" => 20,
        _ => 8,
    }
}

/// The box tree of an mp4 checked before the demuxer sees it (the demuxer loops forever on
/// some mis-sized boxes, found by `damaged_videos_are_errors_naming_the_file`): every box
/// at least its header and its layout's size, and the boxes of each container tiling it.
/// Reads the top level's headers and the whole `moov` / `moof` boxes (bounded by the file).
fn check_boxes(file: &mut File, len: u64) -> Result<(), String> {
    let mut off = 0;
    let mut saw_moov = false;
    while off < len {
        file.seek(SeekFrom::Start(off)).map_err(|e| e.to_string())?;
        let mut head = [0u8; 16];
        let avail = (len - off).min(16) as usize;
        file.read_exact(&mut head[..avail])
            .map_err(|e| e.to_string())?;
        let (size, header) = box_size(&head[..avail], len - off, true)?;
        let kind = &head[4..8];
        if kind == b"moov" || kind == b"moof" {
            saw_moov |= kind == b"moov";
            let mut body = vec![0u8; (size - header) as usize];
            file.seek(SeekFrom::Start(off + header))
                .and_then(|_| file.read_exact(&mut body))
                .map_err(|e| e.to_string())?;
            check_children(&body, 0)?;
        }
        off += size;
    }
    if !saw_moov {
        return Err("no moov box".into());
    }
    Ok(())
}

/// Size and header length of the box whose header starts `head`, within `room` bytes.
fn box_size(head: &[u8], room: u64, top: bool) -> Result<(u64, u64), String> {
    if head.len() < 8 {
        return Err("a box header is cut short".into());
    }
    let kind = String::from_utf8_lossy(&head[4..8]).into_owned();
    let size = u64::from(u32::from_be_bytes([head[0], head[1], head[2], head[3]]));
    let (size, header) = match size {
        0 if top => (room, 8),
        0 => return Err(format!("box {kind:?} has size 0 inside a container")),
        1 => {
            let large = head
                .get(8..16)
                .ok_or_else(|| format!("box {kind:?}: 64-bit size cut short"))?;
            let mut b = [0u8; 8];
            b.copy_from_slice(large);
            (u64::from_be_bytes(b), 16)
        }
        n => (n, 8),
    };
    if size < header.max(min_size(&head[4..8])) {
        return Err(format!(
            "box {kind:?} has size {size}, too small for its contents"
        ));
    }
    if size > room {
        return Err(format!(
            "box {kind:?} ({size} bytes) runs past its parent ({room} bytes left)"
        ));
    }
    Ok((size, header))
}

fn check_children(buf: &[u8], depth: usize) -> Result<(), String> {
    if depth > 16 {
        return Err("boxes nested more than 16 deep".into());
    }
    let mut i = 0usize;
    while i < buf.len() {
        let (size, header) = box_size(
            &buf[i..buf.len().min(i + 16)],
            (buf.len() - i) as u64,
            false,
        )?;
        let (size, header) = (size as usize, header as usize);
        if CONTAINERS.iter().any(|c| &buf[i + 4..i + 8] == *c) {
            check_children(&buf[i + header..i + size], depth + 1)?;
        }
        i += size;
    }
    Ok(())
}

/// YUV → RGB coefficients: (Kr, Kb) of the matrix, and whether the range is full.
#[derive(Debug, Clone, Copy)]
struct Matrix {
    kr: f32,
    kb: f32,
    full_range: bool,
}

const BT601: Matrix = Matrix {
    kr: 0.299,
    kb: 0.114,
    full_range: false,
};

/// A planar YUV picture, chroma subsampled by `1 << ss_x`, `1 << ss_y`.
struct Planes<'a> {
    y: (&'a [u8], usize),
    u: (&'a [u8], usize),
    v: (&'a [u8], usize),
    ss_x: u32,
    ss_y: u32,
    width: u32,
    height: u32,
}

/// Fixed-point scale of the conversion coefficients (16 fractional bits, as swscale).
const FIX: f32 = 65536.0;

fn to_rgb(p: &Planes<'_>, m: Matrix) -> Result<Image, String> {
    let (w, h) = (p.width as usize, p.height as usize);
    let need = |(buf, stride): (&[u8], usize), cols: usize, rows: usize| {
        rows == 0 || buf.len() >= (rows - 1) * stride + cols
    };
    let (cw, ch) = (w.div_ceil(1 << p.ss_x), h.div_ceil(1 << p.ss_y));
    if !need(p.y, w, h) || !need(p.u, cw, ch) || !need(p.v, cw, ch) {
        return Err("decoded planes are smaller than the picture".into());
    }
    let kg = 1.0 - m.kr - m.kb;
    let (ys, cs, yo) = if m.full_range {
        (1.0, 1.0, 0)
    } else {
        (255.0 / 219.0, 255.0 / 224.0, 16)
    };
    let rv = 2.0 * (1.0 - m.kr) * cs;
    let bu = 2.0 * (1.0 - m.kb) * cs;
    let fix = |c: f32| (c * FIX).round() as i32;
    let (ys, rv, bu) = (fix(ys), fix(rv), fix(bu));
    let gu = fix(-2.0 * (1.0 - m.kb) * cs * m.kb / kg);
    let gv = fix(-2.0 * (1.0 - m.kr) * cs * m.kr / kg);
    let px = |x: i32| ((x + (1 << 15)) >> 16).clamp(0, 255) as u8;
    let mut rgb = vec![0u8; w * h * 3];
    for (r, out) in rgb.chunks_exact_mut(w * 3).enumerate() {
        let cr = r >> p.ss_y;
        let yrow = &p.y.0[r * p.y.1..r * p.y.1 + w];
        let urow = &p.u.0[cr * p.u.1..cr * p.u.1 + cw];
        let vrow = &p.v.0[cr * p.v.1..cr * p.v.1 + cw];
        for (c, (o, &y)) in out.chunks_exact_mut(3).zip(yrow).enumerate() {
            let cc = c >> p.ss_x;
            let yy = (i32::from(y) - yo) * ys;
            let u = i32::from(urow[cc]) - 128;
            let v = i32::from(vrow[cc]) - 128;
            o[0] = px(yy + rv * v);
            o[1] = px(yy + gu * u + gv * v);
            o[2] = px(yy + bu * u);
        }
    }
    Ok(Image {
        width: p.width,
        height: p.height,
        rgb,
    })
}

/// A single-threaded, no-delay dav1d decoder that never allocates a frame larger than the
/// track's declared size.
fn av1_decoder(width: u32, height: u32) -> Result<dav1d::Decoder, String> {
    let mut settings = dav1d::Settings::new();
    settings.set_n_threads(1);
    settings.set_max_frame_delay(1);
    settings.set_frame_size_limit(width.max(1).saturating_mul(height.max(1)));
    dav1d::Decoder::with_settings(&settings).map_err(|e| e.to_string())
}

/// Decode one AV1 GOP (sequence header OBUs first) with `dec`, starting from a flushed state.
fn decode_av1(
    dec: &mut dav1d::Decoder,
    config_obus: &[u8],
    coded: Vec<Vec<u8>>,
) -> Result<Vec<Image>, String> {
    let mut out = Vec::new();
    let send = |dec: &mut dav1d::Decoder, data: Vec<u8>, out: &mut Vec<Image>| {
        let mut r = dec.send_data(data, None, None, None);
        // Each retry follows a drained picture; a decoder that takes nothing and gives
        // nothing (a corrupt stream) is an error, not a spin.
        for _ in 0..64 {
            match r {
                Ok(()) => return drain_av1(dec, out),
                Err(e) if e.is_again() => {
                    drain_av1(dec, out)?;
                    r = dec.send_pending_data();
                }
                Err(e) => return Err(e.to_string()),
            }
        }
        Err("the AV1 decoder accepts no more data".into())
    };
    if !config_obus.is_empty() {
        send(dec, config_obus.to_vec(), &mut out)?;
    }
    for data in coded {
        send(dec, data, &mut out)?;
    }
    drain_av1(dec, &mut out)?;
    Ok(out)
}

fn drain_av1(dec: &mut dav1d::Decoder, out: &mut Vec<Image>) -> Result<(), String> {
    loop {
        match dec.get_picture() {
            Ok(p) => out.push(av1_picture(&p)?),
            Err(e) if e.is_again() => return Ok(()),
            Err(e) => return Err(e.to_string()),
        }
    }
}

fn av1_picture(p: &dav1d::Picture) -> Result<Image, String> {
    use dav1d::PlanarImageComponent as C;
    if p.bit_depth() != 8 {
        return Err(format!(
            "{}-bit video is not supported (valuerl decodes 8-bit)",
            p.bit_depth()
        ));
    }
    let (ss_x, ss_y) = match p.pixel_layout() {
        dav1d::PixelLayout::I420 => (1, 1),
        dav1d::PixelLayout::I422 => (1, 0),
        dav1d::PixelLayout::I444 => (0, 0),
        dav1d::PixelLayout::I400 => return Err("monochrome video is not supported".into()),
    };
    let m = Matrix {
        full_range: matches!(p.color_range(), dav1d::pixel::YUVRange::Full),
        ..match p.matrix_coefficients() {
            dav1d::pixel::MatrixCoefficients::BT709 => Matrix {
                kr: 0.2126,
                kb: 0.0722,
                full_range: false,
            },
            _ => BT601,
        }
    };
    let (y, u, v) = (p.plane(C::Y), p.plane(C::U), p.plane(C::V));
    to_rgb(
        &Planes {
            y: (&y, p.stride(C::Y) as usize),
            u: (&u, p.stride(C::U) as usize),
            v: (&v, p.stride(C::V) as usize),
            ss_x,
            ss_y,
            width: p.width(),
            height: p.height(),
        },
        m,
    )
}

/// Decode one H.264 GOP with a fresh OpenH264 decoder (OpenH264 refuses some P frames after
/// the second IDR of a concatenated stream, as lerobot's v3.0 files are; a decoder per GOP
/// decodes them): the parameter sets of `avcC`, then each sample's NAL units with start codes.
fn decode_h264(
    nal_len: usize,
    parameter_sets: &[u8],
    coded: &[Vec<u8>],
) -> Result<Vec<Image>, String> {
    use openh264::formats::YUVSource;
    let mut dec = openh264::decoder::Decoder::new().map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    let push = |p: &openh264::decoder::DecodedYUV<'_>, out: &mut Vec<Image>| {
        let (w, h) = p.dimensions();
        let (ys, us, vs) = p.strides();
        out.push(to_rgb(
            &Planes {
                y: (p.y(), ys),
                u: (p.u(), us),
                v: (p.v(), vs),
                ss_x: 1,
                ss_y: 1,
                width: w as u32,
                height: h as u32,
            },
            BT601,
        )?);
        Ok::<(), String>(())
    };
    if !parameter_sets.is_empty() {
        dec.decode(parameter_sets).map_err(|e| e.to_string())?;
    }
    for data in coded {
        let annex_b = length_prefixed_to_annex_b(data, nal_len)?;
        if let Some(p) = dec.decode(&annex_b).map_err(|e| e.to_string())? {
            push(&p, &mut out)?;
        }
    }
    for p in dec.flush_remaining().map_err(|e| e.to_string())? {
        push(&p, &mut out)?;
    }
    Ok(out)
}

/// mp4's length-prefixed NAL units as an Annex B stream (start codes).
fn length_prefixed_to_annex_b(data: &[u8], nal_len: usize) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(data.len() + 16);
    let mut i = 0;
    while i < data.len() {
        let head = data
            .get(i..i + nal_len)
            .ok_or("a NAL unit length runs past the sample")?;
        let len = head.iter().fold(0usize, |a, b| (a << 8) | usize::from(*b));
        i += nal_len;
        let nal = data
            .get(i..i + len)
            .ok_or("a NAL unit runs past the sample")?;
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(nal);
        i += len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn annex_b_conversion_checks_lengths() {
        let data = [0, 0, 0, 2, 0x65, 0x88, 0, 0, 0, 1, 0x41];
        assert_eq!(
            length_prefixed_to_annex_b(&data, 4).unwrap(),
            vec![0, 0, 0, 1, 0x65, 0x88, 0, 0, 0, 1, 0x41]
        );
        assert!(length_prefixed_to_annex_b(&data[..5], 4).is_err());
        assert!(length_prefixed_to_annex_b(&data[..2], 4).is_err());
    }

    /// BT.601 limited range: black, white and the primaries as FFmpeg converts them.
    #[test]
    fn bt601_limited_range_matches_reference_values() {
        let px = |y: u8, u: u8, v: u8| {
            let (yb, ub, vb) = ([y; 4], [u], [v]);
            let img = to_rgb(
                &Planes {
                    y: (&yb, 2),
                    u: (&ub, 1),
                    v: (&vb, 1),
                    ss_x: 1,
                    ss_y: 1,
                    width: 2,
                    height: 2,
                },
                BT601,
            )
            .unwrap();
            [img.rgb[0], img.rgb[1], img.rgb[2]]
        };
        assert_eq!(px(16, 128, 128), [0, 0, 0]);
        assert_eq!(px(235, 128, 128), [255, 255, 255]);
        // Pure red in BT.601 limited range is (81, 90, 240).
        let r = px(81, 90, 240);
        assert!(r[0] >= 254 && r[1] <= 1 && r[2] <= 1, "{r:?}");
        // Too small planes are an error, not a panic.
        let small = [0u8; 2];
        assert!(to_rgb(
            &Planes {
                y: (&small, 2),
                u: (&small, 1),
                v: (&small, 1),
                ss_x: 1,
                ss_y: 1,
                width: 2,
                height: 2,
            },
            BT601
        )
        .is_err());
    }

    #[test]
    fn the_cache_stays_within_its_budget() {
        let c = VideoCache::with_budget(100);
        let img = |n: usize| Image {
            width: 1,
            height: 1,
            rgb: vec![0; n],
        };
        c.put((1, 0), Arc::new(vec![img(60)]));
        c.put((1, 1), Arc::new(vec![img(30)]));
        assert_eq!(c.held_bytes(), 90);
        assert!(c.get((1, 0)).is_some()); // (1, 0) is now the most recent
        c.put((1, 2), Arc::new(vec![img(30)]));
        assert!(c.get((1, 1)).is_none(), "least recently used dropped");
        assert!(c.get((1, 0)).is_some() && c.get((1, 2)).is_some());
        assert!(c.held_bytes() <= 100);
    }
}
