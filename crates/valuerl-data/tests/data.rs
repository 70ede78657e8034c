//! Integration tests of the LeRobot dataset writer and reader: round trips of simulated
//! episodes, a fixture written by the real `lerobot`, a hand-built v2.1 dataset, error
//! messages on broken datasets, and `meta/stats.json`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use arrow_array::builder::{Float32Builder, ListBuilder};
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use valuerl_core::{Episode, Image};
use valuerl_data::{
    encode_episode, encode_episode_as, DataError, Dataset, DatasetWriter, ImageStorage, VideoCodec,
};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

/// Run seed of every simulated dataset in this file.
const SEED: u64 = 7;

/// Simulated demonstrations, generated once per test binary (simulation and rendering are the
/// slow part) and shared by the tests, which each write their own dataset.
fn episodes(task: Task) -> &'static [Episode] {
    static CHIP: OnceLock<Vec<Episode>> = OnceLock::new();
    static BLOCK: OnceLock<Vec<Episode>> = OnceLock::new();
    let (cell, n) = match task {
        Task::ChipInsertion => (&CHIP, 3),
        Task::BlockDisassembly => (&BLOCK, 2),
    };
    cell.get_or_init(|| {
        (0..n)
            .map(|i| {
                demonstration(
                    task,
                    &SimOptions::default(),
                    SEED,
                    i,
                    &OperatorMix::default(),
                    None,
                )
            })
            .collect()
    })
}

/// Write `eps` of `task` as a v3.0 dataset at `root`.
fn write(root: &Path, task: Task, eps: &[Episode]) {
    let spec = valuerl_sim::task::spec(task, &SimOptions::default());
    let mut w = DatasetWriter::create(root, &spec, false).unwrap();
    for ep in eps {
        w.append(&encode_episode(ep.clone()).unwrap()).unwrap();
    }
    let s = w.finish().unwrap();
    assert_eq!(s.episodes, eps.len());
    assert_eq!(s.frames, eps.iter().map(|e| e.frames.len()).sum::<usize>());
}

/// A fresh chip-insertion dataset in a temporary directory: (guard, root).
fn chip_dataset() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, Task::ChipInsertion, episodes(Task::ChipInsertion));
    (dir, root)
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn write_json(path: &Path, v: &Value) {
    std::fs::write(path, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// Writing episodes and reading them back gives every frame field, every image (pixel for
/// pixel) and every metadata field unchanged, `info.json` totals agree, and the read-back
/// episodes still pass `Episode::validate`. Both tasks (chip: 3 cameras, 6-dim state; block:
/// 3 cameras, 8-dim state).
#[test]
fn round_trip_preserves_frames_images_and_metadata() {
    for task in [Task::ChipInsertion, Task::BlockDisassembly] {
        let orig = episodes(task);
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        write(&root, task, orig);
        // The staging directory is renamed into place by finish(); only the dataset and its
        // lock file remain.
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, [".ds.lock", "ds"]);

        let ds = Dataset::open(&root).unwrap();
        let total: usize = orig.iter().map(|e| e.frames.len()).sum();
        assert_eq!(ds.info.codebase_version, "v3.0");
        assert_eq!(ds.info.total_episodes, orig.len());
        assert_eq!(ds.info.total_frames, total);
        assert_eq!(ds.info.total_tasks, 1);
        assert_eq!(ds.info.fps, 10);
        assert_eq!(ds.len(), orig.len());
        assert_eq!(ds.total_frames(), total);
        assert_eq!(ds.tasks, vec![orig[0].meta.instruction.clone()]);
        // The raw file agrees with the parsed struct.
        let info = read_json(&root.join("meta/info.json"));
        assert_eq!(info["total_frames"], total);
        assert_eq!(info["total_episodes"], orig.len());

        for o in orig {
            let e = o.meta.episode_index;
            let back = ds.episode(e, true).unwrap();
            let (m, om) = (&back.meta, &o.meta);
            assert_eq!(m.episode_index, om.episode_index);
            assert_eq!(m.task, om.task);
            assert_eq!(m.instruction, om.instruction);
            assert_eq!(m.operator, om.operator);
            assert_eq!(m.success, om.success);
            assert_eq!(m.success_frame, om.success_frame);
            assert_eq!(m.subgoal_boundaries, om.subgoal_boundaries);
            assert_eq!(m.stage_names, om.stage_names);
            assert_eq!(m.error_segments, om.error_segments);
            assert_eq!(m.seeds, om.seeds);
            assert!(m.seeds.is_some(), "simulated episodes carry their seeds");
            assert_eq!(m.length, om.length);
            assert_eq!(m.intervention_frames, om.intervention_frames);
            // Anything added to EpisodeMeta later is covered too.
            assert_eq!(m, om);
            assert_eq!(ds.episodes[e], *om, "metadata from Dataset::open");

            assert_eq!(back.frames.len(), o.frames.len());
            for (t, (b, f)) in back.frames.iter().zip(&o.frames).enumerate() {
                let at = format!("{} episode {e} frame {t}", task.name());
                assert_eq!(b.state, f.state, "{at}: state");
                assert_eq!(b.action, f.action, "{at}: action");
                assert_eq!(b.reward.to_bits(), f.reward.to_bits(), "{at}: reward");
                assert_eq!(b.done, f.done, "{at}: done");
                assert_eq!(b.stage, f.stage, "{at}: stage");
                assert_eq!(b.is_error, f.is_error, "{at}: is_error");
                assert_eq!(b.intervention, f.intervention, "{at}: intervention");
                assert_eq!(b.images.len(), 3, "{at}: three cameras");
                assert_eq!(b.images.len(), f.images.len(), "{at}: camera count");
                for (c, (bi, fi)) in b.images.iter().zip(&f.images).enumerate() {
                    assert_eq!((bi.width, bi.height), (64, 64), "{at} camera {c}: size");
                    assert_eq!(
                        (bi.width, bi.height),
                        (fi.width, fi.height),
                        "{at} camera {c}: size"
                    );
                    assert!(bi.rgb == fi.rgb, "{at} camera {c}: pixels differ");
                }
            }
            back.validate().unwrap();
            // The images kept encoded decode to the same pixels, camera for camera.
            let enc = ds.episode_images(e).unwrap();
            assert_eq!(enc.len(), o.frames.len());
            let keys = ["scene", "wrist", "closeup"].map(|c| format!("observation.images.{c}"));
            for (t, (views, f)) in enc.iter().zip(&o.frames).enumerate() {
                assert_eq!(views.len(), f.images.len());
                for (c, (v, fi)) in views.iter().zip(&f.images).enumerate() {
                    assert_eq!((v.width, v.height), (fi.width, fi.height));
                    let d = v.decode(&root, &keys[c]).unwrap();
                    assert!(d.rgb == fi.rgb, "episode {e} frame {t} camera {c}: pixels");
                }
            }
            // Without images, everything but the images is the same.
            let lean = ds.episode(e, false).unwrap();
            assert!(lean.frames.iter().all(|f| f.images.is_empty()));
            assert_eq!(
                lean.frames.iter().map(|f| &f.state).collect::<Vec<_>>(),
                o.frames.iter().map(|f| &f.state).collect::<Vec<_>>()
            );
        }
    }
}

fn pixel(img: &Image, y: usize, x: usize) -> [u8; 3] {
    let i = (y * img.width as usize + x) * 3;
    [img.rgb[i], img.rgb[i + 1], img.rgb[i + 2]]
}

fn as_f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The v3.0 dataset written by the real lerobot 0.4.4 (tests/fixtures/README.md) reads here and
/// matches what lerobot.expected.json lists: tasks, episode lengths and task strings, every
/// frame's state and action (compared as f32, the stored dtype) and the sampled pixels.
#[test]
fn lerobot_fixture_matches_expected_json() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let exp = read_json(&fixtures.join("lerobot_v30_images.expected.json"));
    let ds = Dataset::open(&fixtures.join("lerobot_v30_images")).unwrap();

    assert_eq!(
        ds.info.codebase_version,
        exp["codebase_version"].as_str().unwrap()
    );
    assert_eq!(ds.info.fps as u64, exp["fps"].as_u64().unwrap());
    assert_eq!(ds.info.robot_type.as_deref(), exp["robot_type"].as_str());
    assert_eq!(
        ds.info.total_frames as u64,
        exp["total_frames"].as_u64().unwrap()
    );
    assert_eq!(
        ds.info.image_keys(),
        vec![exp["image_key"].as_str().unwrap().to_string()]
    );
    let tasks: Vec<String> = exp["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["task"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(ds.tasks, tasks);

    let eps = exp["episodes"].as_array().unwrap();
    assert_eq!(ds.len(), eps.len());
    assert_eq!(
        ds.total_frames() as u64,
        exp["total_frames"].as_u64().unwrap()
    );
    let mut loaded = Vec::new();
    for (m, x) in ds.episodes.iter().zip(eps) {
        assert_eq!(m.episode_index as u64, x["episode_index"].as_u64().unwrap());
        assert_eq!(m.length as u64, x["length"].as_u64().unwrap());
        assert_eq!(m.instruction, x["tasks"][0].as_str().unwrap());
        // Without valuerl's columns the task name falls back to the instruction.
        assert_eq!(m.task, m.instruction);
        assert!(m.seeds.is_none() && m.operator.is_none());
        loaded.push(ds.episode(m.episode_index, true).unwrap());
    }

    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 7);
    for x in frames {
        let e = x["episode_index"].as_u64().unwrap() as usize;
        let t = x["frame_index"].as_u64().unwrap() as usize;
        let f = &loaded[e].frames[t];
        assert_eq!(
            f.state,
            as_f32s(&x["observation.state"]),
            "episode {e} frame {t}: state"
        );
        assert_eq!(
            f.action,
            as_f32s(&x["action"]),
            "episode {e} frame {t}: action"
        );
        assert_eq!(f.images.len(), 1);
        assert_eq!((f.images[0].width, f.images[0].height), (16, 16));
    }

    let samples = exp["sample_pixels"].as_array().unwrap();
    assert!(!samples.is_empty());
    for s in samples {
        let e = s["episode_index"].as_u64().unwrap() as usize;
        let t = s["frame_index"].as_u64().unwrap() as usize;
        let img = &loaded[e].frames[t].images[0];
        for p in s["pixels"].as_array().unwrap() {
            let (y, x) = (
                p["y"].as_u64().unwrap() as usize,
                p["x"].as_u64().unwrap() as usize,
            );
            let rgb: Vec<u8> = p["rgb"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c.as_u64().unwrap() as u8)
                .collect();
            assert_eq!(
                pixel(img, y, x).to_vec(),
                rgb,
                "episode {e} frame {t} pixel ({y}, {x})"
            );
        }
    }
    // Every pixel follows the fixture's formula (README): ((10y + x + 40e + 7f) % 256, 2y, 3x).
    for (e, ep) in loaded.iter().enumerate() {
        for (t, f) in ep.frames.iter().enumerate() {
            for y in 0..16 {
                for x in 0..16 {
                    let want = [
                        ((10 * y + x + 40 * e + 7 * t) % 256) as u8,
                        (2 * y) as u8,
                        (3 * x) as u8,
                    ];
                    assert_eq!(
                        pixel(&f.images[0], y, x),
                        want,
                        "episode {e} frame {t} pixel ({y}, {x})"
                    );
                }
            }
        }
    }
}

/// One v2.1 episode parquet: `observation.state` list<float>[2] = [episode, frame],
/// `action` list<float>[1] = [frame / 10], plus the index columns.
fn write_v21_episode(path: &Path, episode: i64, len: i64, first_index: i64, task_index: i64) {
    let list = |vals: &dyn Fn(i64) -> Vec<f32>| -> ArrayRef {
        let mut b = ListBuilder::new(Float32Builder::new());
        for t in 0..len {
            for v in vals(t) {
                b.values().append_value(v);
            }
            b.append(true);
        }
        Arc::new(b.finish())
    };
    let item = || Arc::new(Field::new("item", DataType::Float32, true));
    let schema = Arc::new(Schema::new(vec![
        Field::new("observation.state", DataType::List(item()), true),
        Field::new("action", DataType::List(item()), true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ]));
    let cols: Vec<ArrayRef> = vec![
        list(&|t| vec![episode as f32, t as f32]),
        list(&|t| vec![t as f32 / 10.0]),
        Arc::new(Float32Array::from_iter_values(
            (0..len).map(|t| t as f32 / 10.0),
        )),
        Arc::new(Int64Array::from_iter_values(0..len)),
        Arc::new(Int64Array::from_iter_values((0..len).map(|_| episode))),
        Arc::new(Int64Array::from_iter_values(
            (0..len).map(|t| first_index + t),
        )),
        Arc::new(Int64Array::from_iter_values((0..len).map(|_| task_index))),
    ];
    let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

/// A LeRobot v2.1 dataset (one parquet per episode under `data/chunk-000/`, JSON-lines
/// metadata, list<float> vector columns), built by hand, reads: tasks, lengths, instructions
/// and every frame's state and action.
#[test]
fn reads_hand_built_v21_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("meta")).unwrap();
    let f = |shape: Vec<usize>, dtype: &str| serde_json::json!({"dtype": dtype, "shape": shape, "names": null});
    write_json(
        &root.join("meta/info.json"),
        &serde_json::json!({
            "codebase_version": "v2.1",
            "robot_type": "hand",
            "total_episodes": 2,
            "total_frames": 5,
            "total_tasks": 2,
            "total_videos": 0,
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": 10,
            "splits": {"train": "0:2"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": null,
            "features": {
                "observation.state": f(vec![2], "float32"),
                "action": f(vec![1], "float32"),
                "timestamp": f(vec![1], "float32"),
                "frame_index": f(vec![1], "int64"),
                "episode_index": f(vec![1], "int64"),
                "index": f(vec![1], "int64"),
                "task_index": f(vec![1], "int64"),
            }
        }),
    );
    // Lines deliberately out of task_index order: the reader sorts by index.
    std::fs::write(
        root.join("meta/tasks.jsonl"),
        "{\"task_index\": 1, \"task\": \"stack\"}\n{\"task_index\": 0, \"task\": \"push\"}\n",
    )
    .unwrap();
    std::fs::write(
        root.join("meta/episodes.jsonl"),
        "{\"episode_index\": 0, \"tasks\": [\"push\"], \"length\": 3}\n{\"episode_index\": 1, \"tasks\": [\"stack\"], \"length\": 2}\n",
    )
    .unwrap();
    write_v21_episode(
        &root.join("data/chunk-000/episode_000000.parquet"),
        0,
        3,
        0,
        0,
    );
    write_v21_episode(
        &root.join("data/chunk-000/episode_000001.parquet"),
        1,
        2,
        3,
        1,
    );

    let ds = Dataset::open(root).unwrap();
    assert_eq!(ds.info.codebase_version, "v2.1");
    assert_eq!(ds.tasks, vec!["push".to_string(), "stack".to_string()]);
    assert_eq!(ds.len(), 2);
    assert_eq!(ds.total_frames(), 5);
    assert_eq!(ds.episodes[0].instruction, "push");
    assert_eq!(ds.episodes[1].instruction, "stack");
    assert_eq!(
        ds.episodes.iter().map(|m| m.length).collect::<Vec<_>>(),
        vec![3, 2]
    );
    for (e, len) in [(0usize, 3usize), (1, 2)] {
        let ep = ds.episode(e, true).unwrap();
        assert_eq!(ep.frames.len(), len);
        for (t, fr) in ep.frames.iter().enumerate() {
            assert_eq!(fr.state, vec![e as f32, t as f32], "episode {e} frame {t}");
            assert_eq!(fr.action, vec![t as f32 / 10.0], "episode {e} frame {t}");
            assert!(fr.images.is_empty());
        }
    }
    let ts = ds.frame_column_f64(1, "timestamp").unwrap();
    assert_eq!(ts, vec![0.0, f64::from(0.1f32)]);
    // A wrong declared shape is caught for v2.1 list columns too.
    let mut info = read_json(&root.join("meta/info.json"));
    info["features"]["action"]["shape"] = serde_json::json!([2]);
    write_json(&root.join("meta/info.json"), &info);
    let err = Dataset::open(root)
        .unwrap()
        .episode(0, false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("action") && err.contains("episode_000000.parquet"),
        "{err}"
    );
}

/// Runs `f`, which must return an error (not panic, not succeed); returns its message.
fn expect_err<T: std::fmt::Debug>(what: &str, f: impl FnOnce() -> Result<T, DataError>) -> String {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(Ok(v)) => panic!("{what}: expected an error, got {v:?}"),
        Ok(Err(e)) => e.to_string(),
        Err(_) => panic!("{what}: panicked instead of returning an error"),
    }
}

/// A damaged data parquet gives an error naming the file (truncated to half; its footer zeroed;
/// bytes in the middle overwritten), never a panic. Opening the dataset still works: data
/// files are read per episode.
#[test]
fn corrupt_data_parquet_errors_naming_the_file() {
    let (_dir, root) = chip_dataset();
    let data = root.join("data/chunk-000/file-000.parquet");
    let good = std::fs::read(&data).unwrap();
    assert!(good.len() > 1000);

    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    cases.push(("truncated", good[..good.len() / 2].to_vec()));
    let mut footer = good.clone();
    let n = footer.len();
    footer[n - 8..n - 4].fill(0xff); // footer length field
    cases.push(("bad footer length", footer));
    let mut tail = good.clone();
    let n = tail.len();
    for b in &mut tail[n - 200..n - 8] {
        *b = 0xa5; // thrift-encoded file metadata
    }
    cases.push(("garbled metadata", tail));
    cases.push(("empty", Vec::new()));

    // Opening scans every data file's index columns against the metadata, so a damaged
    // file is refused at open, naming it.
    for (what, bytes) in cases {
        std::fs::write(&data, &bytes).unwrap();
        let msg = expect_err(what, || Dataset::open(&root));
        assert!(msg.contains("file-000.parquet"), "{what}: {msg}");
    }
    std::fs::remove_file(&data).unwrap();
    let msg = expect_err("missing data file", || Dataset::open(&root));
    assert!(
        msg.contains("file-000.parquet") && msg.contains("missing"),
        "{msg}"
    );
    // A file damaged after opening is an error naming it on every read.
    std::fs::write(&data, &good).unwrap();
    let ds = Dataset::open(&root).unwrap();
    std::fs::write(&data, &good[..good.len() / 2]).unwrap();
    let msg = expect_err("truncated after open", || ds.episode(0, true));
    assert!(msg.contains("file-000.parquet"), "{msg}");
    let msg = expect_err("truncated after open", || ds.episode_images(0));
    assert!(msg.contains("file-000.parquet"), "{msg}");
    let msg = expect_err("truncated after open", || {
        ds.frame_column_f64(0, "next.reward")
    });
    assert!(msg.contains("file-000.parquet"), "{msg}");
}

/// A directory without `meta/info.json` is refused with a message naming info.json; so is an
/// info.json that is not valid JSON.
#[test]
fn missing_or_invalid_info_json_errors_naming_info_json() {
    let dir = tempfile::tempdir().unwrap();
    let msg = expect_err("empty dir", || Dataset::open(dir.path()));
    assert!(
        msg.contains("info.json") && msg.contains("missing"),
        "{msg}"
    );

    let (_d, root) = chip_dataset();
    std::fs::write(
        root.join("meta/info.json"),
        "{\"codebase_version\": \"v3.0\", ",
    )
    .unwrap();
    let msg = expect_err("truncated JSON", || Dataset::open(&root));
    assert!(
        msg.contains("info.json") && msg.contains("invalid JSON"),
        "{msg}"
    );

    // Valid JSON missing a required key names the key.
    let (_d2, root) = chip_dataset();
    let mut info = read_json(&root.join("meta/info.json"));
    info.as_object_mut().unwrap().remove("fps");
    write_json(&root.join("meta/info.json"), &info);
    let msg = expect_err("no fps", || Dataset::open(&root));
    assert!(msg.contains("info.json") && msg.contains("fps"), "{msg}");

    // An unsupported version is named.
    let mut info = read_json(&root.join("meta/info.json"));
    info["fps"] = serde_json::json!(10);
    info["codebase_version"] = serde_json::json!("v1.6");
    write_json(&root.join("meta/info.json"), &info);
    let msg = expect_err("v1.6", || Dataset::open(&root));
    assert!(msg.contains("info.json") && msg.contains("v1.6"), "{msg}");
}

/// info.json declaring `observation.state` with shape [7] while the chip-insertion data has 6
/// values per row: reading an episode fails naming the field and the data file.
#[test]
fn wrong_feature_shape_errors_naming_the_feature() {
    let (_d, root) = chip_dataset();
    let real = episodes(Task::ChipInsertion)[0].frames[0].state.len();
    assert_eq!(real, 6, "chip-insertion state is 6-dimensional");
    let mut info = read_json(&root.join("meta/info.json"));
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([real])
    );
    info["features"]["observation.state"]["shape"] = serde_json::json!([7]);
    write_json(&root.join("meta/info.json"), &info);
    let ds = Dataset::open(&root).unwrap();
    let msg = expect_err("shape [7]", || ds.episode(0, false));
    assert!(
        msg.contains("observation.state") && msg.contains("file-000.parquet"),
        "{msg}"
    );
}

/// A feature stored as video is refused when opening, naming the feature.
#[test]
fn video_feature_is_refused_naming_the_feature() {
    let (_d, root) = chip_dataset();
    let mut info = read_json(&root.join("meta/info.json"));
    let f = &mut info["features"]["observation.images.wrist"];
    assert_eq!(f["dtype"], "image");
    f["dtype"] = serde_json::json!("video");
    write_json(&root.join("meta/info.json"), &info);
    let msg = expect_err("video", || Dataset::open(&root));
    assert!(
        msg.contains("observation.images.wrist") && msg.contains("video"),
        "{msg}"
    );
}

/// Every file under `root`, relative, with its bytes.
fn files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_path_buf();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out.sort();
    out
}

/// A dataset written with its cameras as H.264 video (`dataset generate --video`): lerobot's
/// v3.0 layout (one mp4 per camera holding every episode, `video` features with codec info,
/// `videos/*` episode columns, no image columns in the data), byte-identical when written
/// again, and the frames decode within 2 intensity levels on average of the rendered frames
/// they were encoded from (4:2:0 H.264 at a fixed quantiser of 18 is lossy: measured mean
/// 1.68, worst frame 3.29, 2026-12-22).
#[test]
fn video_dataset_round_trips_close_to_the_rendered_frames() {
    let task = Task::ChipInsertion;
    let eps = episodes(task);
    let spec = valuerl_sim::task::spec(task, &SimOptions::default());
    let storage = ImageStorage::Video(VideoCodec::H264);
    let dir = tempfile::tempdir().unwrap();
    let write_video = |root: &Path| {
        let mut w = DatasetWriter::create_with(root, &spec, false, storage).unwrap();
        for ep in eps {
            w.append(&encode_episode_as(ep.clone(), storage, spec.fps).unwrap())
                .unwrap();
        }
        w.finish().unwrap();
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    write_video(&a);
    write_video(&b);
    assert!(
        files(&a) == files(&b),
        "the same episodes give the same bytes"
    );
    // A PNG episode does not go into a video dataset.
    let mut w = DatasetWriter::create_with(&dir.path().join("c"), &spec, false, storage).unwrap();
    let e = w
        .append(&encode_episode(eps[0].clone()).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("Png") && e.contains("Video"), "{e}");

    let info = read_json(&a.join("meta/info.json"));
    let videos: Vec<PathBuf> = files(&a)
        .into_iter()
        .map(|(p, _)| p)
        .filter(|p| p.starts_with("videos"))
        .collect();
    assert_eq!(videos.len(), spec.cameras.len(), "{videos:?}");
    for cam in &spec.cameras {
        let f = &info["features"][format!("observation.images.{cam}")];
        assert_eq!(f["dtype"], "video");
        assert_eq!(f["info"]["video.codec"], "h264");
        assert!(videos.contains(&PathBuf::from(format!(
            "videos/observation.images.{cam}/chunk-000/file-000.mp4"
        ))));
    }
    let ds = Dataset::open(&a).unwrap();
    assert_eq!(ds.info.video_keys().len(), spec.cameras.len());
    let (mut sum, mut n, mut worst) = (0.0, 0usize, 0.0f64);
    for (e, ep) in eps.iter().enumerate() {
        let back = ds.episode(e, true).unwrap();
        assert_eq!(back.frames.len(), ep.frames.len());
        for (t, (got, want)) in back.frames.iter().zip(&ep.frames).enumerate() {
            assert_eq!(got.state, want.state, "episode {e} frame {t}");
            assert_eq!(got.images.len(), want.images.len());
            for (g, w) in got.images.iter().zip(&want.images) {
                assert_eq!((g.width, g.height), (w.width, w.height));
                let d: u64 = g
                    .rgb
                    .iter()
                    .zip(&w.rgb)
                    .map(|(x, y)| u64::from(x.abs_diff(*y)))
                    .sum();
                let d = d as f64 / g.rgb.len() as f64;
                sum += d;
                n += 1;
                worst = worst.max(d);
            }
        }
    }
    let mean = sum / n as f64;
    eprintln!("H.264 round trip: mean |diff| {mean:.3}, worst frame {worst:.3} over {n} images");
    assert!(mean < 2.0, "mean |diff| {mean}");
    assert!(worst < 4.0, "worst frame |diff| {worst}");
}

/// Asking for an episode the dataset does not have is an error giving the index and the count.
#[test]
fn episode_index_out_of_range_errors() {
    let (_d, root) = chip_dataset();
    let ds = Dataset::open(&root).unwrap();
    let msg = expect_err("episode 3", || ds.episode(3, false));
    assert!(
        msg.contains("no episode 3") && msg.contains("has 3"),
        "{msg}"
    );
    let msg = expect_err("episode 99", || ds.frame_column_f64(99, "next.reward"));
    assert!(msg.contains("no episode 99"), "{msg}");
    // A column that does not exist is named.
    let msg = expect_err("no value column", || ds.frame_column_f64(0, "value"));
    assert!(msg.contains("\"value\""), "{msg}");
}

/// Creating a writer on an existing directory fails (naming it) unless overwrite is set, and
/// leaves the old dataset intact; with overwrite the old dataset is replaced.
#[test]
fn existing_directory_needs_overwrite() {
    let (_d, root) = chip_dataset();
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &SimOptions::default());
    let msg = match DatasetWriter::create(&root, &spec, false) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    };
    assert!(
        msg.contains(&root.display().to_string()) && msg.contains("already exists"),
        "{msg}"
    );
    assert_eq!(
        Dataset::open(&root).unwrap().len(),
        3,
        "the old dataset is untouched"
    );

    let mut w = DatasetWriter::create(&root, &spec, true).unwrap();
    w.append(&encode_episode(episodes(Task::ChipInsertion)[0].clone()).unwrap())
        .unwrap();
    w.finish().unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.len(), 1, "overwrite replaced the dataset");
    assert_eq!(
        ds.total_frames(),
        episodes(Task::ChipInsertion)[0].frames.len()
    );
}

const STAT_KEYS: [&str; 10] = [
    "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
];

/// `meta/stats.json` has an entry for every feature in info.json with all of
/// min/max/mean/std/count/q01..q99; vector features have one value per dimension; image
/// features have shape (3, 1, 1) (as lerobot writes them, see the fixture); every count equals
/// the number of frames (as in the lerobot fixture, where each feature's count is [7]); the
/// quantiles are ordered; and the state mean/min/max match the frames read back.
#[test]
fn stats_json_covers_every_feature() {
    let (_d, root) = chip_dataset();
    let ds = Dataset::open(&root).unwrap();
    let stats = read_json(&root.join("meta/stats.json"));
    let total = ds.total_frames() as u64;
    let num = |v: &Value| v.as_f64().unwrap();
    for (name, feat) in &ds.info.features {
        let s = stats
            .get(name)
            .unwrap_or_else(|| panic!("stats.json has no {name}"));
        for k in STAT_KEYS {
            assert!(s.get(k).is_some(), "stats.json {name} has no {k}");
        }
        assert_eq!(s["count"], serde_json::json!([total]), "{name}: count");
        let flat: Vec<Vec<f64>> = if feat["dtype"] == "image" {
            STAT_KEYS
                .iter()
                .filter(|k| **k != "count")
                .map(|k| {
                    let v = s[*k].as_array().unwrap();
                    assert_eq!(v.len(), 3, "{name}.{k}: 3 channels");
                    v.iter()
                        .map(|c| {
                            let inner = c.as_array().unwrap();
                            assert_eq!(inner.len(), 1, "{name}.{k}: shape (3, 1, 1)");
                            let inner = inner[0].as_array().unwrap();
                            assert_eq!(inner.len(), 1, "{name}.{k}: shape (3, 1, 1)");
                            let x = num(&inner[0]);
                            assert!((0.0..=1.0).contains(&x), "{name}.{k}: {x} not in [0, 1]");
                            x
                        })
                        .collect()
                })
                .collect()
        } else {
            let dim = feat["shape"][0].as_u64().unwrap() as usize;
            STAT_KEYS
                .iter()
                .filter(|k| **k != "count")
                .map(|k| {
                    let v = s[*k]
                        .as_array()
                        .unwrap_or_else(|| panic!("{name}.{k} is not a list"));
                    assert_eq!(v.len(), dim, "{name}.{k}: one value per dimension");
                    v.iter().map(num).collect()
                })
                .collect()
        };
        // flat = [min, max, mean, std, q01, q10, q50, q90, q99], each per dimension.
        let per_dim: Vec<[f64; 9]> = (0..flat[0].len())
            .map(|d| std::array::from_fn(|i| flat[i][d]))
            .collect();
        for (d, &[min, max, mean, std, q01, q10, q50, q90, q99]) in per_dim.iter().enumerate() {
            assert!(std >= 0.0, "{name}[{d}]: std {std}");
            assert!(
                min <= mean && mean <= max,
                "{name}[{d}]: mean {mean} outside [{min}, {max}]"
            );
            let qs = [min, q01, q10, q50, q90, q99, max];
            assert!(
                qs.windows(2).all(|w| w[0] <= w[1]),
                "{name}[{d}]: quantiles not ordered: {qs:?}"
            );
        }
    }
    assert!(stats["observation.images.scene"].is_object());

    // observation.state statistics recomputed from the frames read back.
    let mut cols = vec![Vec::new(); 6];
    for m in &ds.episodes {
        for f in ds.episode(m.episode_index, false).unwrap().frames {
            for (d, v) in f.state.iter().enumerate() {
                cols[d].push(f64::from(*v));
            }
        }
    }
    let st = &stats["observation.state"];
    for (d, col) in cols.iter().enumerate() {
        let mean = col.iter().sum::<f64>() / col.len() as f64;
        let min = col.iter().copied().fold(f64::INFINITY, f64::min);
        let max = col.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(
            (num(&st["mean"][d]) - mean).abs() <= 1e-9 * mean.abs().max(1.0),
            "state[{d}] mean"
        );
        // serde_json's default float parser may be off by one ulp, hence the tolerance.
        assert!(
            (num(&st["min"][d]) - min).abs() <= 1e-12 * min.abs().max(1.0),
            "state[{d}] min"
        );
        assert!(
            (num(&st["max"][d]) - max).abs() <= 1e-12 * max.abs().max(1.0),
            "state[{d}] max"
        );
    }
    // frame_index runs 0..len per episode, so its max is the longest episode's length - 1.
    let longest = ds.episodes.iter().map(|m| m.length).max().unwrap();
    assert_eq!(num(&stats["frame_index"]["max"][0]), (longest - 1) as f64);
    assert_eq!(num(&stats["index"]["max"][0]), (total - 1) as f64);
}

#[test]
fn vector_frame_columns_round_trip_and_keep_every_other_column() {
    use std::collections::BTreeMap;
    use valuerl_data::{add_frame_columns, ColumnValues};
    let (_tmp, root) = chip_dataset();
    let ds = Dataset::open(&root).unwrap();
    let before = ds.episode(0, false).unwrap();
    let mut rows = BTreeMap::new();
    for m in &ds.episodes {
        let v: Vec<Vec<f32>> = (0..m.length)
            .map(|t| vec![t as f32, m.episode_index as f32, -0.5])
            .collect();
        rows.insert(m.episode_index, v);
    }
    let col = ColumnValues::F32Vec {
        dim: 3,
        values: rows.clone(),
    };
    add_frame_columns(&ds, &[("action.policy".to_string(), col)]).unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.info.feature("action.policy").unwrap().shape, vec![3]);
    for m in &ds.episodes {
        let got = ds
            .frame_column_vec(m.episode_index, "action.policy")
            .unwrap();
        assert_eq!(got, rows[&m.episode_index]);
    }
    assert_eq!(ds.episode(0, false).unwrap(), before);
    // A wrong width names the column.
    let mut bad = rows;
    bad.get_mut(&0).unwrap()[1] = vec![1.0];
    let err = add_frame_columns(
        &ds,
        &[(
            "action.policy".to_string(),
            ColumnValues::F32Vec {
                dim: 3,
                values: bad,
            },
        )],
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("action.policy") && err.contains("expected 3"),
        "{err}"
    );
    let err = ds.frame_column_vec(0, "nope").unwrap_err().to_string();
    assert!(err.contains("nope"), "{err}");
}

#[test]
fn an_open_dataset_reads_columns_added_after_it_was_opened() {
    use std::collections::BTreeMap;
    use valuerl_data::{add_frame_columns, ColumnValues};
    let (_tmp, root) = chip_dataset();
    let ds = Dataset::open(&root).unwrap();
    // Every episode read once, so the data files' footers are cached by this handle.
    let before: Vec<_> = (0..ds.len())
        .map(|e| ds.episode(e, true).unwrap())
        .collect();
    assert!(ds.frame_column_f64(0, "score").is_err());
    let mut scores = BTreeMap::new();
    for m in &ds.episodes {
        let v: Vec<i64> = (0..m.length as i64)
            .map(|t| t * 10 + m.episode_index as i64)
            .collect();
        scores.insert(m.episode_index, v);
    }
    add_frame_columns(
        &ds,
        &[("score".to_string(), ColumnValues::I64(scores.clone()))],
    )
    .unwrap();
    // The rewritten files are read afresh through the same handle, not with stale footers.
    for (e, m) in ds.episodes.iter().enumerate() {
        let got = ds.frame_column_f64(e, "score").unwrap();
        let want: Vec<f64> = scores[&m.episode_index].iter().map(|&v| v as f64).collect();
        assert_eq!(got, want);
        assert_eq!(ds.episode(e, true).unwrap(), before[e]);
    }
}

/// A derived column never replaces the recording's ground truth, whatever `--column` says.
#[test]
fn ground_truth_columns_are_refused_and_left_intact() {
    use std::collections::BTreeMap;
    use valuerl_data::{add_frame_columns, ColumnValues};
    let (_tmp, root) = chip_dataset();
    let ds = Dataset::open(&root).unwrap();
    let before = ds.episode(0, false).unwrap();
    let zeros: BTreeMap<usize, Vec<i64>> = ds
        .episodes
        .iter()
        .map(|m| (m.episode_index, vec![0; m.length]))
        .collect();
    for name in [
        "is_error",
        "subgoal_index",
        "human_intervention",
        "next.reward",
        "next.done",
        "observation.environment_state",
        "observation.state",
        "action",
        "timestamp",
    ] {
        let err = add_frame_columns(&ds, &[(name.to_string(), ColumnValues::I64(zeros.clone()))])
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains("ground truth"), "{err}");
    }
    assert_eq!(
        Dataset::open(&root).unwrap().episode(0, false).unwrap(),
        before
    );
}

/// Keys of `info.json` that valuerl does not model survive a column being added.
#[test]
fn unknown_info_keys_survive_adding_a_column() {
    use std::collections::BTreeMap;
    use valuerl_data::{add_frame_columns, ColumnValues};
    let (_tmp, root) = chip_dataset();
    let info_path = root.join("meta/info.json");
    let mut info = read_json(&info_path);
    info["my_lab_key"] = serde_json::json!({"operator": "ada", "notes": [1, 2]});
    write_json(&info_path, &info);
    let ds = Dataset::open(&root).unwrap();
    let col: BTreeMap<usize, Vec<f32>> = ds
        .episodes
        .iter()
        .map(|m| (m.episode_index, vec![0.5; m.length]))
        .collect();
    add_frame_columns(&ds, &[("value".to_string(), ColumnValues::F32(col))]).unwrap();
    let after = read_json(&info_path);
    assert_eq!(after["my_lab_key"], info["my_lab_key"]);
    assert!(after["features"].get("value").is_some());
}

/// Two writers of one dataset: the second fails at once, naming the first one's pid, and
/// succeeds once the first has finished.
#[test]
fn a_second_writer_of_a_dataset_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &SimOptions::default());
    let first = DatasetWriter::create(&root, &spec, false).unwrap();
    let msg = match DatasetWriter::create(&root, &spec, true) {
        Ok(_) => panic!("expected the lock to be refused"),
        Err(e) => e.to_string(),
    };
    assert!(
        msg.contains("locked") && msg.contains(&format!("pid {}", std::process::id())),
        "{msg}"
    );
    let mut first = first;
    first
        .append(&encode_episode(episodes(Task::ChipInsertion)[0].clone()).unwrap())
        .unwrap();
    first.finish().unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.len(), 1);
    // The rewrite of a column takes the same lock.
    let _held = valuerl_data::lock(&root).unwrap();
    let col = ds
        .episodes
        .iter()
        .map(|m| (m.episode_index, vec![0.5f32; m.length]))
        .collect();
    let err = valuerl_data::add_frame_columns(
        &ds,
        &[("value".to_string(), valuerl_data::ColumnValues::F32(col))],
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("locked"), "{err}");
}

/// A seeded xorshift stream for the byte-flip tests (no dependency, same cases every run).
fn xorshift(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// Byte-flip fuzzing of the reader: 200 seeded corruptions (1 to 8 random bytes of the data
/// file, the episodes metadata or `info.json` overwritten, or the file truncated) of a real
/// dataset; opening it and reading every episode with its images must return a result, never
/// panic. Run with more cases through `VALUERL_FUZZ_CASES`.
#[test]
fn corrupted_datasets_never_panic_the_reader() {
    let (_d, root) = chip_dataset();
    let files = [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/tasks.parquet",
    ];
    let originals: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(root.join(f)).unwrap())
        .collect();
    let cases: u64 = std::env::var("VALUERL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let (mut opened, mut refused) = (0, 0);
    for case in 0..cases {
        let k = (xorshift(&mut state) % files.len() as u64) as usize;
        let mut bytes = originals[k].clone();
        if xorshift(&mut state).is_multiple_of(5) {
            let keep = (xorshift(&mut state) % bytes.len() as u64) as usize;
            bytes.truncate(keep);
        } else {
            for _ in 0..1 + xorshift(&mut state) % 8 {
                let i = (xorshift(&mut state) % bytes.len() as u64) as usize;
                bytes[i] = xorshift(&mut state) as u8;
            }
        }
        std::fs::write(root.join(files[k]), &bytes).unwrap();
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                match Dataset::open(&root) {
                    Ok(ds) => {
                        for e in 0..ds.len() {
                            let _ = ds.episode(e, true);
                        }
                        true
                    }
                    Err(_) => false,
                }
            }));
        match result {
            Ok(true) => opened += 1,
            Ok(false) => refused += 1,
            Err(_) => panic!("case {case}: corrupting {} panicked the reader", files[k]),
        }
        std::fs::write(root.join(files[k]), &originals[k]).unwrap();
    }
    eprintln!("{cases} corrupted datasets: {opened} opened, {refused} refused, 0 panics");
}
