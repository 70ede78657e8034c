//! Writing camera frames as video: H.264 (OpenH264, built from the source its crate ships)
//! in mp4 files laid out as LeRobotDataset v3.0 stores them, several episodes one after the
//! other in `videos/{key}/chunk-CCC/file-FFF.mp4`.
//!
//! Each episode is encoded on its own ([`encode_h264`], on the worker threads that simulate),
//! starting with an IDR frame, with an IDR frame every [`GOP_FRAMES`] frames (lerobot's
//! encoders use a group of pictures of 2 too, so that a random frame decodes quickly).
//! Episodes are then appended to a file ([`Mp4Out`]) as long as their parameter sets equal the
//! file's; frame `i` of an episode sits at `from_timestamp + i / fps` in the file, as the
//! reader ([`crate::video`]) and lerobot look it up.
//!
//! Colour: RGB becomes YUV 4:2:0 with the BT.601 matrix in limited range (what the reader and
//! FFmpeg assume for H.264 without colour information), written into the stream's VUI too.
//! The encoder runs on one thread with a fixed quantiser ([`H264_QP`]) and no frame skipping, so the same
//! frames give the same bytes on every machine and at any thread count.

use crate::DataError;
use openh264::encoder::{
    Encoder, EncoderConfig, FrameType, IntraFramePeriod, QpRange, RateControlMode, UsageType,
    VuiConfig,
};
use openh264::formats::YUVSlices;
use openh264::OpenH264API;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use valuerl_core::Image;

/// Frames from one IDR frame to the next.
pub const GOP_FRAMES: u32 = 2;

/// The H.264 quantiser (0 = finest, 51 = coarsest), fixed for every frame. At 18 the simulated
/// tasks' frames decode within 1.7 intensity levels of the rendered ones on average, most of
/// it from 4:2:0 chroma subsampling (1.4 at a quantiser of 4; measured by `cargo test -p
/// valuerl-data --test data video_dataset_round_trips`, 2026-12-22).
pub const H264_QP: u8 = 18;

/// Track ticks per frame: the track timescale is `fps * TICKS_PER_FRAME` (FFmpeg writes
/// 15360 = 30 * 512 for 30 fps video), so every frame time is an exact tick.
const TICKS_PER_FRAME: u32 = 512;

/// How a dataset stores its camera frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageStorage {
    /// One PNG per frame inside the data parquet (lerobot's `image` features).
    #[default]
    Png,
    /// mp4 files under `videos/` (lerobot's `video` features).
    Video(VideoCodec),
}

/// A codec valuerl writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VideoCodec {
    /// H.264 (`avc1`), 4:2:0, 8 bit, through OpenH264.
    #[default]
    H264,
}

impl VideoCodec {
    /// The name lerobot records in `info.json` (`video.codec`).
    pub fn name(self) -> &'static str {
        match self {
            VideoCodec::H264 => "h264",
        }
    }
}

impl std::fmt::Display for VideoCodec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for VideoCodec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "h264" | "h.264" | "avc" | "avc1" => Ok(VideoCodec::H264),
            "av1" => Err("writing AV1 is not built in (no AV1 encoder that builds from crates alone is a dependency); write h264, which lerobot reads too".into()),
            other => Err(format!("unknown video codec {other:?}: valuerl writes h264")),
        }
    }
}

/// One camera's frames of one episode, encoded.
#[derive(Debug, Clone, PartialEq)]
pub struct H264Stream {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// The sequence parameter set (one NAL unit, without start code).
    pub sps: Vec<u8>,
    /// The picture parameter set (one NAL unit, without start code).
    pub pps: Vec<u8>,
    /// One sample per frame: its NAL units, each prefixed by its 4-byte big-endian length
    /// (the `avcC` layout mp4 stores).
    pub samples: Vec<Vec<u8>>,
    /// Whether each sample is an IDR frame (a point to start decoding from).
    pub sync: Vec<bool>,
}

impl H264Stream {
    /// Encoded bytes of all samples.
    pub fn bytes(&self) -> usize {
        self.samples.iter().map(Vec::len).sum()
    }
}

fn encoder_error(what: &str, e: impl std::fmt::Display) -> DataError {
    DataError::invalid("<memory>", "observation.images", format!("{what}: {e}"))
}

/// Encode one camera's frames of an episode (all of one size, even width and height).
pub fn encode_h264(frames: &[&Image], fps: u32) -> Result<H264Stream, DataError> {
    let (width, height) = match frames.first() {
        Some(f) => (f.width, f.height),
        None => return Err(encoder_error("H.264", "an episode without frames")),
    };
    if width == 0 || height == 0 || width % 2 == 1 || height % 2 == 1 {
        return Err(encoder_error(
            "H.264",
            format!("{width}x{height}: 4:2:0 video needs an even, non-zero width and height"),
        ));
    }
    let config = EncoderConfig::new()
        .usage_type(UsageType::CameraVideoRealTime)
        .rate_control_mode(RateControlMode::Quality)
        .qp(QpRange::new(H264_QP, H264_QP))
        .skip_frames(false)
        .scene_change_detect(false)
        .background_detection(false)
        .adaptive_quantization(false)
        .num_threads(1)
        .intra_frame_period(IntraFramePeriod::from_num_frames(GOP_FRAMES))
        .max_frame_rate(openh264::encoder::FrameRate::from_hz(fps as f32))
        .vui(VuiConfig::bt601());
    let mut encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
        .map_err(|e| encoder_error("OpenH264", e))?;
    let (w, h) = (width as usize, height as usize);
    let mut planes = Yuv420::new(w, h);
    let mut out = H264Stream {
        width,
        height,
        sps: Vec::new(),
        pps: Vec::new(),
        samples: Vec::with_capacity(frames.len()),
        sync: Vec::with_capacity(frames.len()),
    };
    for (i, img) in frames.iter().enumerate() {
        if img.width != width || img.height != height || img.rgb.len() != w * h * 3 {
            return Err(encoder_error(
                "H.264",
                format!(
                    "frame {i} is {}x{}, the first {width}x{height}",
                    img.width, img.height
                ),
            ));
        }
        planes.fill_from_rgb(&img.rgb);
        let yuv = YUVSlices::new((&planes.y, &planes.u, &planes.v), (w, h), (w, w / 2, w / 2));
        let bs = encoder
            .encode(&yuv)
            .map_err(|e| encoder_error("OpenH264", e))?;
        let kind = bs.frame_type();
        if !matches!(kind, FrameType::IDR | FrameType::I | FrameType::P) {
            return Err(encoder_error(
                "OpenH264",
                format!("frame {i}: the encoder returned a {kind:?} frame"),
            ));
        }
        let mut sample = Vec::new();
        for l in 0..bs.num_layers() {
            let Some(layer) = bs.layer(l) else { continue };
            for n in 0..layer.nal_count() {
                let Some(nal) = layer.nal_unit(n).map(strip_start_code) else {
                    continue;
                };
                match nal.first().map(|b| b & 0x1f) {
                    None => {}
                    Some(7) => out.sps = nal.to_vec(),
                    Some(8) => out.pps = nal.to_vec(),
                    Some(_) => {
                        sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        sample.extend_from_slice(nal);
                    }
                }
            }
        }
        if sample.is_empty() {
            return Err(encoder_error(
                "OpenH264",
                format!("frame {i}: no picture data"),
            ));
        }
        out.samples.push(sample);
        out.sync.push(kind == FrameType::IDR);
    }
    if out.sps.is_empty() || out.pps.is_empty() || out.sync.first() != Some(&true) {
        return Err(encoder_error(
            "OpenH264",
            "the stream does not start with parameter sets and an IDR frame",
        ));
    }
    Ok(out)
}

/// A NAL unit without its Annex B start code.
fn strip_start_code(nal: &[u8]) -> &[u8] {
    if let Some(rest) = nal.strip_prefix(&[0, 0, 0, 1]) {
        rest
    } else if let Some(rest) = nal.strip_prefix(&[0, 0, 1]) {
        rest
    } else {
        nal
    }
}

/// YUV 4:2:0 planes of one frame.
struct Yuv420 {
    w: usize,
    h: usize,
    y: Vec<u8>,
    u: Vec<u8>,
    v: Vec<u8>,
}

impl Yuv420 {
    fn new(w: usize, h: usize) -> Self {
        Yuv420 {
            w,
            h,
            y: vec![0; w * h],
            u: vec![0; w * h / 4],
            v: vec![0; w * h / 4],
        }
    }

    /// BT.601 limited range in 8-bit fixed point (the inverse of the reader's conversion);
    /// chroma from the mean of each 2x2 block.
    fn fill_from_rgb(&mut self, rgb: &[u8]) {
        let (w, h) = (self.w, self.h);
        let px = |x: usize, y: usize| {
            let i = (y * w + x) * 3;
            (rgb[i] as i32, rgb[i + 1] as i32, rgb[i + 2] as i32)
        };
        for y in 0..h {
            for x in 0..w {
                let (r, g, b) = px(x, y);
                self.y[y * w + x] = (((66 * r + 129 * g + 25 * b + 128) >> 8) + 16) as u8;
            }
        }
        for cy in 0..h / 2 {
            for cx in 0..w / 2 {
                let (mut r, mut g, mut b) = (0, 0, 0);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = px(2 * cx + dx, 2 * cy + dy);
                    r += p.0;
                    g += p.1;
                    b += p.2;
                }
                // Sums of four pixels: scale the coefficients' shift by 2 more bits.
                let u = ((-38 * r - 74 * g + 112 * b + 512) >> 10) + 128;
                let v = ((112 * r - 94 * g - 18 * b + 512) >> 10) + 128;
                self.u[cy * (w / 2) + cx] = u.clamp(0, 255) as u8;
                self.v[cy * (w / 2) + cx] = v.clamp(0, 255) as u8;
            }
        }
    }
}

/// An mp4 file being written: one H.264 track to which episodes are appended.
pub(crate) struct Mp4Out {
    path: PathBuf,
    writer: mp4::Mp4Writer<BufWriter<std::fs::File>>,
    sps: Vec<u8>,
    pps: Vec<u8>,
    width: u32,
    height: u32,
    fps: u32,
    /// Frames written so far.
    frames: u64,
    /// Sample bytes written so far.
    bytes: usize,
}

fn mp4_error(path: &Path) -> impl FnOnce(mp4::Error) -> DataError + '_ {
    move |e| DataError::invalid(path, "mp4", e.to_string())
}

impl Mp4Out {
    /// Start `path` with the parameter sets of `first` (which is not written yet).
    pub(crate) fn create(path: &Path, first: &H264Stream, fps: u32) -> Result<Self, DataError> {
        let (Ok(width), Ok(height)) = (u16::try_from(first.width), u16::try_from(first.height))
        else {
            return Err(DataError::invalid(
                path,
                "mp4",
                format!("{}x{} is too large for mp4", first.width, first.height),
            ));
        };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(DataError::io(parent))?;
        }
        let file = std::fs::File::create(path).map_err(DataError::io(path))?;
        let brand = |s: &[u8; 4]| mp4::FourCC::from(*s);
        let config = mp4::Mp4Config {
            major_brand: brand(b"isom"),
            minor_version: 512,
            compatible_brands: vec![
                brand(b"isom"),
                brand(b"iso2"),
                brand(b"avc1"),
                brand(b"mp41"),
            ],
            timescale: 1000,
        };
        let mut writer =
            mp4::Mp4Writer::write_start(BufWriter::new(file), &config).map_err(mp4_error(path))?;
        writer
            .add_track(&mp4::TrackConfig {
                track_type: mp4::TrackType::Video,
                timescale: fps * TICKS_PER_FRAME,
                language: "und".into(),
                media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                    width,
                    height,
                    seq_param_set: first.sps.clone(),
                    pic_param_set: first.pps.clone(),
                }),
            })
            .map_err(mp4_error(path))?;
        Ok(Mp4Out {
            path: path.to_path_buf(),
            writer,
            sps: first.sps.clone(),
            pps: first.pps.clone(),
            width: first.width,
            height: first.height,
            fps,
            frames: 0,
            bytes: 0,
        })
    }

    /// Whether `stream` can follow in this file (same size and parameter sets).
    pub(crate) fn accepts(&self, stream: &H264Stream) -> bool {
        stream.sps == self.sps
            && stream.pps == self.pps
            && stream.width == self.width
            && stream.height == self.height
    }

    /// Sample bytes written so far.
    pub(crate) fn bytes(&self) -> usize {
        self.bytes
    }

    /// Append an episode; returns its `from_timestamp` and `to_timestamp` in seconds.
    pub(crate) fn append(&mut self, stream: &H264Stream) -> Result<(f64, f64), DataError> {
        if !self.accepts(stream) {
            return Err(DataError::invalid(
                &self.path,
                "mp4",
                "the episode's parameter sets differ from the file's",
            ));
        }
        let from = self.frames as f64 / self.fps as f64;
        for (sample, &is_sync) in stream.samples.iter().zip(&stream.sync) {
            let s = mp4::Mp4Sample {
                start_time: self.frames * TICKS_PER_FRAME as u64,
                duration: TICKS_PER_FRAME,
                rendering_offset: 0,
                is_sync,
                bytes: bytes::Bytes::copy_from_slice(sample),
            };
            self.writer
                .write_sample(1, &s)
                .map_err(mp4_error(&self.path))?;
            self.frames += 1;
            self.bytes += sample.len();
        }
        Ok((from, self.frames as f64 / self.fps as f64))
    }

    /// Write the index (`moov`) and flush. The staged dataset is synced when it is committed.
    pub(crate) fn finish(mut self) -> Result<(), DataError> {
        self.writer.write_end().map_err(mp4_error(&self.path))?;
        let mut inner = self.writer.into_writer();
        std::io::Write::flush(&mut inner).map_err(DataError::io(&self.path))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moving_square(t: usize, side: u32) -> Image {
        let mut img = Image::new(side, side);
        for y in 0..side as usize {
            for x in 0..side as usize {
                let i = (y * side as usize + x) * 3;
                let inside = x >= t && x < t + 8 && (8..16).contains(&y);
                let px = if inside {
                    [220, 40, 30]
                } else {
                    [(x * 4) as u8, (y * 4) as u8, 120]
                };
                img.rgb[i..i + 3].copy_from_slice(&px);
            }
        }
        img
    }

    #[test]
    fn encoding_is_deterministic_and_starts_each_gop_with_an_idr_frame() {
        let frames: Vec<Image> = (0..5).map(|t| moving_square(t, 32)).collect();
        let refs: Vec<&Image> = frames.iter().collect();
        let a = encode_h264(&refs, 10).unwrap();
        let b = encode_h264(&refs, 10).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.samples.len(), 5);
        assert_eq!(a.sync, vec![true, false, true, false, true]);
        assert_eq!(a.sps[0] & 0x1f, 7);
        assert_eq!(a.pps[0] & 0x1f, 8);
        // Each sample is a sequence of length-prefixed NAL units covering it exactly.
        for s in &a.samples {
            let mut at = 0;
            while at < s.len() {
                let n = u32::from_be_bytes([s[at], s[at + 1], s[at + 2], s[at + 3]]) as usize;
                at += 4 + n;
            }
            assert_eq!(at, s.len());
        }
    }

    #[test]
    fn odd_sizes_and_empty_episodes_are_refused() {
        let odd = Image::new(15, 16);
        let e = encode_h264(&[&odd], 10).unwrap_err().to_string();
        assert!(e.contains("even"), "{e}");
        assert!(encode_h264(&[], 10).is_err());
        let a = Image::new(16, 16);
        let b = Image::new(32, 32);
        let e = encode_h264(&[&a, &b], 10).unwrap_err().to_string();
        assert!(e.contains("frame 1"), "{e}");
    }

    #[test]
    fn codec_names_parse() {
        assert_eq!("h264".parse::<VideoCodec>(), Ok(VideoCodec::H264));
        assert_eq!("H.264".parse::<VideoCodec>(), Ok(VideoCodec::H264));
        assert!("av1".parse::<VideoCodec>().unwrap_err().contains("h264"));
        assert!("vp9".parse::<VideoCodec>().is_err());
    }
}
