//! Video features read from datasets written by the real `lerobot` (0.4.4, fixtures made by
//! `scripts/lerobot/make_video_fixture.py`): an AV1 dataset (libsvtav1, lerobot's default)
//! and an H.264 one (libx264), two 64x64 cameras, three episodes concatenated in one mp4 per
//! camera. Every frame valuerl decodes is compared with lerobot's own decode of it (PyAV
//! backend, stored beside each fixture as one PNG strip per camera).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use serde_json::Value;
use std::path::{Path, PathBuf};
use valuerl_core::Image;
use valuerl_data::{Dataset, SuccessSource};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn expected(codec: &str) -> Value {
    let p = fixtures().join(format!("lerobot_v30_{codec}.expected.json"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// lerobot's decode of frame `k` (over all episodes) of `camera`.
fn lerobot_frame(codec: &str, camera: &str, k: usize, h: u32) -> Image {
    let strip = image::open(fixtures().join(format!("lerobot_v30_{codec}.decoded/{camera}.png")))
        .unwrap()
        .to_rgb8();
    let w = strip.width();
    let rgb = image::imageops::crop_imm(&strip, 0, k as u32 * h, w, h)
        .to_image()
        .into_raw();
    Image {
        width: w,
        height: h,
        rgb,
    }
}

fn mean_abs_diff(a: &Image, b: &Image) -> f64 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let sum: u64 = a
        .rgb
        .iter()
        .zip(&b.rgb)
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    sum as f64 / a.rgb.len() as f64
}

/// Every frame of every camera equals lerobot's decode within 2 intensity levels on average
/// (the bound; measured about 1.1: the YUV to RGB rounding of swscale differs), both
/// through `Dataset::episode` and through the lazily decoded `episode_images`.
fn frames_match_lerobot(codec: &str) {
    let exp = expected(codec);
    let ds = Dataset::open(&fixtures().join(format!("lerobot_v30_{codec}"))).unwrap();
    let cameras: Vec<String> = exp["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    assert_eq!(ds.info.image_keys(), cameras);
    assert_eq!(ds.info.video_keys(), cameras);
    let h = exp["height"].as_u64().unwrap() as u32;
    let lengths: Vec<usize> = exp["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let mut k = 0;
    let mut worst: f64 = 0.0;
    let mut total = 0.0;
    for (e, &len) in lengths.iter().enumerate() {
        let ep = ds.episode(e, true).unwrap();
        let enc = ds.episode_images(e).unwrap();
        assert_eq!((ep.frames.len(), enc.len()), (len, len));
        for (t, (frame, lazy_frame)) in ep.frames.iter().zip(&enc).enumerate() {
            for (c, cam) in cameras.iter().enumerate() {
                let name = cam.trim_start_matches("observation.images.");
                let theirs = lerobot_frame(codec, name, k, h);
                let ours = &frame.images[c];
                let d = mean_abs_diff(ours, &theirs);
                worst = worst.max(d);
                total += d;
                assert!(
                    d <= 2.0,
                    "{codec} {cam} episode {e} frame {t}: mean |diff| {d:.3}"
                );
                let lazy = lazy_frame[c].decode(&ds.root, cam).unwrap();
                assert_eq!(&lazy, ours, "{codec} {cam} episode {e} frame {t}");
            }
            k += 1;
        }
    }
    let mean = total / (k * cameras.len()) as f64;
    eprintln!("{codec}: mean |ours - lerobot| {mean:.3}, worst frame {worst:.3}");
}

#[test]
fn av1_frames_match_lerobots_decode() {
    frames_match_lerobot("av1");
}

#[test]
fn h264_frames_match_lerobots_decode() {
    frames_match_lerobot("h264");
}

/// A lerobot-made dataset whose successful episodes end with `next.reward` = 1 reads its
/// successes right, and says where they came from.
#[test]
fn successes_come_from_lerobots_next_reward() {
    for codec in ["av1", "h264"] {
        let exp = expected(codec);
        let ds = Dataset::open(&fixtures().join(format!("lerobot_v30_{codec}"))).unwrap();
        assert_eq!(ds.success_source, Some(SuccessSource::LastReward));
        let want: Vec<bool> = exp["success"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect();
        assert_eq!(
            ds.episodes.iter().map(|m| m.success).collect::<Vec<_>>(),
            want
        );
    }
}

/// Low-dimensional work never opens a video: with the mp4 files gone, episodes still read
/// without images, and asking for images names the missing file.
#[test]
fn work_without_cameras_never_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    valuerl_fs::copy_tree(&fixtures().join("lerobot_v30_av1"), &root).unwrap();
    std::fs::remove_dir_all(root.join("videos")).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let ep = ds.episode(1, false).unwrap();
    assert_eq!(ep.frames.len(), 8);
    assert_eq!(ep.frames[3].state, vec![1.0, 3.0]);
    let e = ds.episode(1, true).unwrap_err().to_string();
    assert!(e.contains("file-000.mp4") && e.contains("missing"), "{e}");
}

/// A damaged or foreign video file is an error naming it, never a panic or a hang: the
/// empty file, a truncated one, text, and 60 copies with 1 to 4 random bytes flipped, of
/// both codecs (a fixed seed, so the same cases every run).
#[test]
fn damaged_videos_are_errors_naming_the_file() {
    for codec in ["h264", "av1"] {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        valuerl_fs::copy_tree(&fixtures().join(format!("lerobot_v30_{codec}")), &root).unwrap();
        let mp4 = root.join("videos/observation.images.front/chunk-000/file-000.mp4");
        let good = std::fs::read(&mp4).unwrap();
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut cases: Vec<Vec<u8>> = vec![
            Vec::new(),
            good[..good.len() / 3].to_vec(),
            b"not a video".to_vec(),
        ];
        for k in 0..60 {
            let mut b = good.clone();
            for _ in 0..1 + k % 4 {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let i = (state as usize) % b.len();
                b[i] ^= (state >> 32) as u8 | 1;
            }
            cases.push(b);
        }
        let (mut refused, mut read) = (0, 0);
        for bytes in &cases {
            std::fs::write(&mp4, bytes).unwrap();
            let ds = Dataset::open(&root).unwrap();
            match ds.episode(0, true) {
                Ok(_) => read += 1,
                Err(e) => {
                    refused += 1;
                    let m = e.to_string();
                    assert!(m.contains("file-000.mp4"), "{m}");
                }
            }
        }
        eprintln!("{codec}: damaged videos: {read} read, {refused} refused");
        assert!(refused >= 3);
    }
}

/// The frame times come from `from_timestamp`: one that points between frames is refused
/// naming the episode, instead of returning a neighbouring frame.
#[test]
fn a_from_timestamp_off_the_frame_grid_is_refused() {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    valuerl_fs::copy_tree(&fixtures().join("lerobot_v30_av1"), &root).unwrap();
    let meta = root.join("meta/episodes/chunk-000/file-000.parquet");
    let batches: Vec<RecordBatch> =
        ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&meta).unwrap())
            .unwrap()
            .build()
            .unwrap()
            .map(|b| b.unwrap())
            .collect();
    let col = "videos/observation.images.front/from_timestamp";
    let b = &batches[0];
    let i = b.schema().index_of(col).unwrap();
    let mut cols: Vec<ArrayRef> = b.columns().to_vec();
    cols[i] = Arc::new(Float64Array::from(vec![0.0, 0.65, 1.4]));
    let b = RecordBatch::try_new(b.schema(), cols).unwrap();
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(&meta).unwrap(), b.schema(), None).unwrap();
    w.write(&b).unwrap();
    w.close().unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert!(ds.episode(0, true).is_ok());
    let e = ds.episode(1, true).unwrap_err().to_string();
    assert!(
        e.contains("episode 1") && e.contains("no frame at 0.6500"),
        "{e}"
    );
}

/// A v2.1 dataset (one mp4 per episode and camera under
/// `videos/chunk-000/<key>/episode_<index>.mp4`, frames from time 0) reads its video frames:
/// built from the AV1 fixture's episode 0 (its 6 frames are the first 6 of the fixture's
/// files, which start at time 0), each frame within 2 levels of lerobot's decode.
#[test]
fn v21_video_dataset_reads() {
    use arrow_array::{ArrayRef, RecordBatch};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;
    let src = fixtures().join("lerobot_v30_av1");
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    std::fs::create_dir_all(root.join("meta")).unwrap();
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("meta/info.json")).unwrap())
            .unwrap();
    info["codebase_version"] = "v2.1".into();
    info["total_episodes"] = 1.into();
    info["total_frames"] = 6.into();
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into();
    info["video_path"] =
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4".into();
    std::fs::write(root.join("meta/info.json"), info.to_string()).unwrap();
    std::fs::write(
        root.join("meta/episodes.jsonl"),
        "{\"episode_index\": 0, \"tasks\": [\"insert the chip\"], \"length\": 6}\n",
    )
    .unwrap();
    std::fs::write(
        root.join("meta/tasks.jsonl"),
        "{\"task_index\": 0, \"task\": \"insert the chip\"}\n",
    )
    .unwrap();
    let batches: Vec<RecordBatch> = ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(src.join("data/chunk-000/file-000.parquet")).unwrap(),
    )
    .unwrap()
    .with_batch_size(1 << 16)
    .build()
    .unwrap()
    .map(|b| b.unwrap())
    .collect();
    let first = batches[0].slice(0, 6);
    let cols: Vec<ArrayRef> = first.columns().to_vec();
    let out = RecordBatch::try_new(first.schema(), cols).unwrap();
    let data = root.join("data/chunk-000/episode_000000.parquet");
    std::fs::create_dir_all(data.parent().unwrap()).unwrap();
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(&data).unwrap(), out.schema(), None).unwrap();
    w.write(&out).unwrap();
    w.close().unwrap();
    for cam in ["front", "wrist"] {
        let key = format!("observation.images.{cam}");
        let to = root.join(format!("videos/chunk-000/{key}/episode_000000.mp4"));
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(
            src.join(format!("videos/{key}/chunk-000/file-000.mp4")),
            &to,
        )
        .unwrap();
    }
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.info.video_keys().len(), 2);
    let ep = ds.episode(0, true).unwrap();
    assert_eq!(ep.frames.len(), 6);
    for (t, f) in ep.frames.iter().enumerate() {
        for (c, cam) in ["front", "wrist"].iter().enumerate() {
            let d = mean_abs_diff(&f.images[c], &lerobot_frame("av1", cam, t, 64));
            assert!(d <= 2.0, "{cam} frame {t}: {d}");
        }
    }
}
