//! Metadata checked on open (issue 20, point 5) and success / intervention taken from the
//! data (point 4): each broken dataset is a small, realistic edit of a simulated one, and
//! each is refused with an error naming the file and the field.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use arrow_array::{ArrayRef, BooleanArray, Int64Array, RecordBatch};
use arrow_schema::{Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use valuerl_core::Episode;
use valuerl_data::{encode_episode, DataError, Dataset, DatasetWriter, OpenOptions, SuccessSource};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";
const DATA: &str = "data/chunk-000/file-000.parquet";

/// Three simulated chip-insertion demonstrations, with at least one success and one failure
/// (the first run seed from 11 that gives both).
fn episodes() -> &'static [Episode] {
    static EPS: OnceLock<Vec<Episode>> = OnceLock::new();
    EPS.get_or_init(|| {
        let mix: OperatorMix = "average=0.5,novice=0.5".parse().unwrap();
        (11..)
            .map(|seed| {
                (0..3)
                    .map(|i| {
                        demonstration(
                            Task::ChipInsertion,
                            &SimOptions::default(),
                            seed,
                            i,
                            &mix,
                            None,
                        )
                    })
                    .collect::<Vec<_>>()
            })
            .find(|eps| eps.iter().any(|e| e.meta.success) && eps.iter().any(|e| !e.meta.success))
            .unwrap()
    })
}

fn dataset() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &SimOptions::default());
    let mut w = DatasetWriter::create(&root, &spec, false).unwrap();
    for ep in episodes() {
        w.append(&encode_episode(ep.clone()).unwrap()).unwrap();
    }
    w.finish().unwrap();
    (dir, root)
}

fn read_batches(path: &Path) -> Vec<RecordBatch> {
    let f = std::fs::File::open(path).unwrap();
    ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}

/// Rewrite the parquet file at `path` through `edit`, which gets all its rows as one batch.
fn rewrite(path: &Path, edit: impl Fn(RecordBatch) -> RecordBatch) {
    let batches = read_batches(path);
    let one = arrow_select::concat::concat_batches(&batches[0].schema(), &batches).unwrap();
    let out = edit(one);
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(path).unwrap(), out.schema(), None).unwrap();
    w.write(&out).unwrap();
    w.close().unwrap();
}

/// `b` with column `name` replaced by `col` (or dropped when `col` is None).
fn with_column(b: RecordBatch, name: &str, col: Option<ArrayRef>) -> RecordBatch {
    let schema = b.schema();
    let mut fields: Vec<Field> = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for (f, c) in schema.fields().iter().zip(b.columns()) {
        if f.name() == name {
            if let Some(col) = &col {
                fields.push(Field::new(name, col.data_type().clone(), true));
                cols.push(col.clone());
            }
        } else {
            fields.push(f.as_ref().clone());
            cols.push(c.clone());
        }
    }
    if let Some(col) = col.filter(|_| !schema.fields().iter().any(|f| f.name() == name)) {
        fields.push(Field::new(name, col.data_type().clone(), true));
        cols.push(col);
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
}

fn ints(b: &RecordBatch, name: &str) -> Vec<i64> {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<Int64Array>()
        .unwrap()
        .values()
        .to_vec()
}

fn edit_info(root: &Path, edit: impl Fn(&mut Value)) {
    let p = root.join("meta/info.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn open_err(root: &Path) -> String {
    match Dataset::open(root) {
        Ok(_) => panic!("{} opened", root.display()),
        Err(e) => e.to_string(),
    }
}

/// A stray copy of the episodes file (a user's backup beside it) lists every episode twice:
/// refused, naming both files, instead of doubling the episodes.
#[test]
fn a_doubled_episodes_file_is_refused() {
    let (_t, root) = dataset();
    std::fs::copy(
        root.join(EPISODES),
        root.join("meta/episodes/chunk-000/file-001.parquet"),
    )
    .unwrap();
    let e = open_err(&root);
    assert!(
        e.contains("listed twice") && e.contains("file-001.parquet") && e.contains("file-000"),
        "{e}"
    );
}

#[test]
fn duplicate_or_negative_episode_indices_are_refused() {
    for (bad, why) in [
        (vec![0, 0, 2], "listed twice"),
        (vec![0, -1, 2], "negative"),
    ] {
        let (_t, copy) = dataset();
        rewrite(&copy.join(EPISODES), |b| {
            with_column(
                b,
                "episode_index",
                Some(Arc::new(Int64Array::from(bad.clone()))),
            )
        });
        let e = open_err(&copy);
        assert!(
            e.contains(why) && e.contains("episode_index") && e.contains("file-000.parquet"),
            "{e}"
        );
    }
}

#[test]
fn totals_disagreeing_with_the_episodes_are_refused() {
    let (_t, root) = dataset();
    edit_info(&root, |v| v["total_episodes"] = 4.into());
    let e = open_err(&root);
    assert!(
        e.contains("total_episodes") && e.contains("info.json"),
        "{e}"
    );
    let (_t, root) = dataset();
    edit_info(&root, |v| {
        v["total_frames"] = (v["total_frames"].as_u64().unwrap() + 1).into()
    });
    let e = open_err(&root);
    assert!(e.contains("total_frames"), "{e}");
}

/// An episode length that disagrees with the data is refused at open, before any read sized
/// by it; so is a global index range that does not span the length.
#[test]
fn lengths_and_index_ranges_are_checked_against_the_data() {
    let (_t, root) = dataset();
    let eps = read_batches(&root.join(EPISODES));
    let len = ints(&eps[0], "length");
    // Move one frame from episode 1 to episode 0 in the metadata: totals still agree.
    rewrite(&root.join(EPISODES), |b| {
        let mut l = len.clone();
        l[0] += 1;
        l[1] -= 1;
        with_column(b, "length", Some(Arc::new(Int64Array::from(l))))
    });
    let e = open_err(&root);
    assert!(
        e.contains("dataset_from_index") || e.contains("rows"),
        "{e}"
    );
    // Same, with the global ranges moved consistently: the data disagrees.
    let (_t, root) = dataset();
    rewrite(&root.join(EPISODES), |b| {
        let mut l = len.clone();
        l[0] += 1;
        l[1] -= 1;
        let from = ints(&b, "dataset_from_index");
        let mut from2 = from.clone();
        from2[1] += 1;
        let to: Vec<i64> = from2.iter().zip(&l).map(|(f, n)| f + n).collect();
        let b = with_column(b, "length", Some(Arc::new(Int64Array::from(l))));
        let b = with_column(
            b,
            "dataset_from_index",
            Some(Arc::new(Int64Array::from(from2))),
        );
        with_column(b, "dataset_to_index", Some(Arc::new(Int64Array::from(to))))
    });
    let e = open_err(&root);
    assert!(
        e.contains(DATA.rsplit('/').next().unwrap()) && (e.contains("rows") || e.contains("index")),
        "{e}"
    );
}

/// `data_path` pointing outside the dataset (absolute, or climbing out with `..`) is
/// refused before anything is read from it, let alone rewritten by `value annotate`.
#[test]
fn data_path_outside_the_root_is_refused() {
    for template in [
        "../elsewhere/file-{file_index:03d}.parquet",
        "/tmp/file-{file_index:03d}.parquet",
        "data/../../x/file-{file_index:03d}.parquet",
    ] {
        let (_t, root) = dataset();
        edit_info(&root, |v| v["data_path"] = template.into());
        let e = open_err(&root);
        assert!(
            e.contains("data_path") && e.contains("inside the dataset") && e.contains("info.json"),
            "{template}: {e}"
        );
    }
}

/// Rows of an episode stored out of `frame_index` order would be annotated onto the wrong
/// frames: refused, naming the data file and the column.
#[test]
fn frames_out_of_frame_index_order_are_refused() {
    let (_t, root) = dataset();
    rewrite(&root.join(DATA), |b| {
        let n = b.num_rows();
        let mut order: Vec<u64> = (0..n as u64).collect();
        order.swap(1, 2);
        let idx = arrow_array::UInt64Array::from(order);
        let cols = b
            .columns()
            .iter()
            .map(|c| arrow_select::take::take(c, &idx, None).unwrap())
            .collect();
        RecordBatch::try_new(b.schema(), cols).unwrap()
    });
    let e = open_err(&root);
    assert!(
        e.contains("frame_index order") && e.contains("file-000.parquet"),
        "{e}"
    );
}

/// `info.json` re-saved with its keys sorted (features by name) gives every camera the same
/// pixels: cameras are matched by name, never by position.
#[test]
fn sorted_info_json_keys_keep_each_camera_its_pixels() {
    let (_t, root) = dataset();
    let before = Dataset::open(&root).unwrap();
    let keys = before.info.image_keys();
    let mut sorted_keys = keys.clone();
    sorted_keys.sort();
    assert_ne!(
        keys, sorted_keys,
        "the test needs cameras not declared in name order"
    );
    let ep = before.episode(1, true).unwrap();
    edit_info(&root, |v| {
        let sorted: serde_json::Map<String, Value> = {
            let f = v["features"].as_object().unwrap();
            let mut names: Vec<&String> = f.keys().collect();
            names.sort();
            names
                .into_iter()
                .map(|k| (k.clone(), f[k].clone()))
                .collect()
        };
        v["features"] = Value::Object(sorted);
    });
    let after = Dataset::open(&root).unwrap();
    assert_eq!(after.info.image_keys(), sorted_keys);
    let ep2 = after.episode(1, true).unwrap();
    let enc = after.episode_images(1).unwrap();
    for (k, key) in keys.iter().enumerate() {
        let k2 = sorted_keys.iter().position(|s| s == key).unwrap();
        for (t, (f, f2)) in ep.frames.iter().zip(&ep2.frames).enumerate() {
            assert_eq!(f.images[k], f2.images[k2], "{key} frame {t}");
            assert_eq!(
                enc[t][k2].decode(&root, key).unwrap(),
                f.images[k],
                "{key} frame {t}"
            );
        }
    }
    // Every low-dimensional value is unchanged.
    for (f, f2) in ep.frames.iter().zip(&ep2.frames) {
        assert_eq!((&f.state, &f.action), (&f2.state, &f2.action));
    }
}

/// A dataset valuerl did not write: without `valuerl/success` (and the other `valuerl/`
/// episode columns), as lerobot writes them.
fn foreign(root: &Path) {
    rewrite(&root.join(EPISODES), |b| {
        let keep: Vec<usize> = (0..b.num_columns())
            .filter(|&i| !b.schema().field(i).name().starts_with("valuerl/"))
            .collect();
        b.project(&keep).unwrap()
    });
}

/// Success comes from the data in the documented order, `inspect`-able through
/// `success_source`; without any signal it is `None` and work that needs it is refused
/// with a message saying how to supply it.
#[test]
fn success_comes_from_the_data_or_is_refused() {
    let truth: Vec<bool> = episodes().iter().map(|e| e.meta.success).collect();
    assert!(
        truth.iter().any(|s| *s) && truth.iter().any(|s| !*s),
        "{truth:?}"
    );
    let (_t, root) = dataset();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.success_source, Some(SuccessSource::Episodes));
    assert_eq!(
        ds.episodes.iter().map(|m| m.success).collect::<Vec<_>>(),
        truth
    );

    // next.reward on the last frame (the simulator rewards the completing frame).
    foreign(&root);
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.success_source, Some(SuccessSource::LastReward));
    assert_eq!(
        ds.episodes.iter().map(|m| m.success).collect::<Vec<_>>(),
        truth
    );
    for (m, ep) in ds.episodes.iter().zip(episodes()) {
        assert_eq!(
            m.success_frame,
            ep.meta.success.then(|| ep.frames.len() - 1)
        );
    }

    // next.success, any frame: a column saying episode 0 succeeded at frame 2, nothing else.
    let lens: Vec<usize> = episodes().iter().map(|e| e.frames.len()).collect();
    let flags: Vec<bool> = lens
        .iter()
        .enumerate()
        .flat_map(|(e, &n)| (0..n).map(move |t| e == 0 && t >= 2))
        .collect();
    rewrite(&root.join(DATA), |b| {
        with_column(
            b,
            "next.success",
            Some(Arc::new(BooleanArray::from(flags.clone()))),
        )
    });
    edit_info(&root, |v| {
        v["features"]["next.success"] =
            serde_json::json!({"dtype": "bool", "shape": [1], "names": null});
    });
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.success_source, Some(SuccessSource::NextSuccess));
    assert_eq!(
        ds.episodes.iter().map(|m| m.success).collect::<Vec<_>>(),
        vec![true, false, false]
    );
    assert_eq!(ds.episodes[0].success_frame, Some(2));

    // A user's column wins over every signal; an unknown one is refused naming it.
    let opts = OpenOptions {
        success_column: Some("next.done".into()),
    };
    let ds = Dataset::open_with(&root, &opts).unwrap();
    assert_eq!(
        ds.success_source,
        Some(SuccessSource::Column("next.done".into()))
    );
    let opts = OpenOptions {
        success_column: Some("succeeded".into()),
    };
    let e = Dataset::open_with(&root, &opts).unwrap_err().to_string();
    assert!(
        e.contains("succeeded") && e.contains("--success-column"),
        "{e}"
    );

    // No signal at all: success is unknown, and require_success says how to supply it.
    for col in ["next.success", "next.reward"] {
        rewrite(&root.join(DATA), |b| with_column(b, col, None));
        edit_info(&root, |v| {
            v["features"].as_object_mut().unwrap().remove(col);
        });
    }
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.success_source, None);
    let e = ds.require_success().unwrap_err();
    assert!(matches!(e, DataError::NoSuccess { .. }));
    assert!(e.to_string().contains("--success-column"), "{e}");
}

/// lerobot's `intervention` column counts as human intervention, per frame and per episode.
#[test]
fn lerobot_intervention_column_is_read() {
    let (_t, root) = dataset();
    foreign(&root);
    let lens: Vec<usize> = episodes().iter().map(|e| e.frames.len()).collect();
    let flags: Vec<bool> = lens
        .iter()
        .enumerate()
        .flat_map(|(e, &n)| (0..n).map(move |t| e == 1 && t < 3))
        .collect();
    rewrite(&root.join(DATA), |b| {
        let b = with_column(b, "human_intervention", None);
        with_column(
            b,
            "intervention",
            Some(Arc::new(BooleanArray::from(flags.clone()))),
        )
    });
    edit_info(&root, |v| {
        let f = v["features"].as_object_mut().unwrap();
        f.remove("human_intervention");
        f.insert(
            "intervention".into(),
            serde_json::json!({"dtype": "bool", "shape": [1], "names": null}),
        );
    });
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(
        ds.episodes
            .iter()
            .map(|m| m.intervention_frames)
            .collect::<Vec<_>>(),
        vec![0, 3, 0]
    );
    let ep = ds.episode(1, false).unwrap();
    let marked: Vec<bool> = ep.frames.iter().map(|f| f.intervention).collect();
    assert_eq!(&marked[..4], &[true, true, true, false]);
    assert_eq!(ep.frames.len(), lens[1]);
}
