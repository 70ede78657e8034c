//! End-to-end tests of the `valuerl` binary: dataset generation (determinism across thread
//! counts, `--hours`), `dataset inspect` / `render`, argument errors, and `metrics compute` /
//! `plot`, `bench --json`. Each test works in its own temporary directory.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Run the binary with `args`; returns its output.
fn valuerl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_valuerl"))
        .args(args)
        .output()
        .expect("run valuerl")
}

/// Run the binary, which must succeed; returns stdout.
fn ok(args: &[&str]) -> String {
    let out = valuerl(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "valuerl {args:?} failed: {stderr}");
    assert!(!stderr.contains("panicked"), "valuerl {args:?}: {stderr}");
    String::from_utf8(out.stdout).unwrap()
}

/// Run the binary, which must fail cleanly (non-zero exit, an `error:` line, no panic);
/// returns stderr.
fn fails(args: &[&str]) -> String {
    let out = valuerl(args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "valuerl {args:?} succeeded");
    assert!(
        !stderr.contains("panicked"),
        "valuerl {args:?} panicked: {stderr}"
    );
    assert!(stderr.contains("error"), "valuerl {args:?}: {stderr}");
    stderr
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `dataset generate` with the given task, episode-count/hours flags and threads.
fn generate(out: &Path, task: &str, size: &[&str], threads: &str, extra: &[&str]) {
    let mut args = vec![
        "dataset",
        "generate",
        "--task",
        task,
        "--seed",
        "3",
        "--threads",
        threads,
        "--out",
        s(out),
    ];
    args.extend_from_slice(size);
    args.extend_from_slice(extra);
    ok(&args);
}

/// Every file under `root`, by relative path, with its bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

/// Two dataset trees have the same files with the same bytes.
fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    assert_eq!(
        ta.keys().collect::<Vec<_>>(),
        tb.keys().collect::<Vec<_>>(),
        "file lists differ"
    );
    for (p, bytes) in &ta {
        assert!(
            *bytes == tb[p],
            "{} differs between {} and {}",
            p.display(),
            a.display(),
            b.display()
        );
    }
    assert!(ta.contains_key(Path::new("meta/info.json")));
    assert!(ta.contains_key(Path::new("data/chunk-000/file-000.parquet")));
}

fn info(root: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap()).unwrap()
}

fn assert_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    assert!(
        bytes.len() > 100,
        "{}: {} bytes",
        path.display(),
        bytes.len()
    );
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{}: not a PNG",
        path.display()
    );
}

/// The same seed gives byte-identical datasets (every file, same relative paths) with 1 and 2
/// worker threads, for chip-insertion (4 episodes) and block-disassembly (2 episodes).
#[test]
fn generate_is_deterministic_across_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    for (task, n) in [("chip-insertion", "4"), ("block-disassembly", "2")] {
        let a = dir.path().join(format!("{task}-t1"));
        let b = dir.path().join(format!("{task}-t2"));
        generate(&a, task, &["--episodes", n], "1", &[]);
        generate(&b, task, &["--episodes", n], "2", &[]);
        assert_same_tree(&a, &b);
        assert_eq!(info(&a)["total_episodes"].as_u64().unwrap().to_string(), n);
        assert!(!dir.path().join(format!("{task}-t1.partial")).exists());
    }
}

/// `--hours 0.01` at 10 fps is a target of 0.01 * 3600 * 10 = 360 frames: generation stops at
/// the first episode that reaches it (the frames before the last episode are < 360, all of
/// them >= 360), the result does not depend on threads, and it equals `--episodes K` for the
/// K episodes it wrote (episodes are a pure function of seed and index).
#[test]
fn hours_mode_stops_at_first_episode_crossing_target() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("hours-t2");
    generate(&a, "chip-insertion", &["--hours", "0.01"], "2", &[]);
    let out = ok(&["dataset", "inspect", s(&a), "--json"]);
    let j: Value = serde_json::from_str(&out).unwrap();
    let frames = j["frames"].as_u64().unwrap();
    let k = j["episodes"].as_u64().unwrap();
    assert!(frames >= 360, "{frames} frames < target 360");

    // The same K episodes generated by count, single-threaded, are the same bytes.
    let b = dir.path().join("episodes-t1");
    generate(
        &b,
        "chip-insertion",
        &["--episodes", &k.to_string()],
        "1",
        &[],
    );
    assert_same_tree(&a, &b);
    if k > 1 {
        let prefix = dir.path().join("prefix");
        generate(
            &prefix,
            "chip-insertion",
            &["--episodes", &(k - 1).to_string()],
            "1",
            &[],
        );
        let before = info(&prefix)["total_frames"].as_u64().unwrap();
        assert!(
            before < 360,
            "the first {} episodes already had {before} >= 360 frames",
            k - 1
        );
    }
    let c = dir.path().join("hours-t1");
    generate(&c, "chip-insertion", &["--hours", "0.01"], "1", &[]);
    assert_same_tree(&a, &c);
}

/// `dataset inspect --json` parses and its totals agree with info.json and with its own
/// per-profile breakdown; the table form names the episodes; `dataset render` writes a PNG.
#[test]
fn inspect_json_and_render() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(&ds, "chip-insertion", &["--episodes", "3"], "2", &[]);
    let inf = info(&ds);
    let j: Value = serde_json::from_str(&ok(&["dataset", "inspect", s(&ds), "--json"])).unwrap();
    assert_eq!(j["episodes"], inf["total_episodes"]);
    assert_eq!(j["episodes"], 3);
    assert_eq!(j["frames"], inf["total_frames"]);
    assert_eq!(j["fps"], 10);
    assert_eq!(j["codebase_version"], "v3.0");
    let frames = j["frames"].as_f64().unwrap();
    assert!((j["hours"].as_f64().unwrap() - frames / 10.0 / 3600.0).abs() < 1e-12);
    let per = j["per_profile"].as_object().unwrap();
    assert_eq!(
        per.values()
            .map(|p| p["episodes"].as_u64().unwrap())
            .sum::<u64>(),
        3
    );
    assert_eq!(
        per.values()
            .map(|p| p["frames"].as_f64().unwrap())
            .sum::<f64>(),
        frames
    );
    assert_eq!(j["tasks"].as_array().unwrap().len(), 1);

    assert_eq!(j["success_source"], "valuerl/success (episode metadata)");
    let table = ok(&["dataset", "inspect", s(&ds)]);
    assert!(table.contains("episodes     3"), "{table}");
    assert!(table.contains("success from valuerl/success"), "{table}");

    let png = dir.path().join("sheet.png");
    ok(&[
        "dataset",
        "render",
        s(&ds),
        "--episode",
        "1",
        "--out",
        s(&png),
    ]);
    assert_png(&png);
    let err = fails(&[
        "dataset",
        "render",
        s(&ds),
        "--episode",
        "7",
        "--out",
        s(&dir.path().join("x.png")),
    ]);
    assert!(err.contains("no episode 7"), "{err}");
}

/// A dataset written by lerobot without any success signal (the image fixture: no
/// `next.success`, no `next.reward`) reads as "success unknown", and work that needs
/// success refuses it with a message saying how to supply it; `--success-column` supplies it.
#[test]
fn a_dataset_without_success_is_refused_with_the_way_out() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../valuerl-data/tests/fixtures/lerobot_v30_images");
    let dir = tempfile::tempdir().unwrap();
    let table = ok(&["dataset", "inspect", s(&fixture)]);
    assert!(
        table.contains("success unknown") && table.contains("--success-column"),
        "{table}"
    );
    let j: Value =
        serde_json::from_str(&ok(&["dataset", "inspect", s(&fixture), "--json"])).unwrap();
    assert!(
        j["success_rate"].is_null() && j["success_source"].is_null(),
        "{j}"
    );
    let err = fails(&[
        "value",
        "train",
        "--dataset",
        s(&fixture),
        "--preset",
        "tiny",
        "--steps",
        "1",
        "--out",
        s(&dir.path().join("run")),
    ]);
    assert!(
        err.contains("no success signal") && err.contains("--success-column"),
        "{err}"
    );
    let err = fails(&[
        "metrics",
        "compute",
        "--dataset",
        s(&fixture),
        "--value-column",
        "ground-truth",
    ]);
    assert!(err.contains("--success-column"), "{err}");
    // A column that is not in the dataset is named; one that is (every frame 0) reads as
    // every episode failing.
    let err = fails(&[
        "dataset",
        "inspect",
        s(&fixture),
        "--success-column",
        "done",
    ]);
    assert!(
        err.contains("\"done\"") && err.contains("not a feature"),
        "{err}"
    );
    let j: Value = serde_json::from_str(&ok(&[
        "dataset",
        "inspect",
        s(&fixture),
        "--json",
        "--success-column",
        "frame_index",
    ]))
    .unwrap();
    assert_eq!(
        j["success_source"],
        "column \"frame_index\" (any frame true)"
    );
    assert_eq!(j["success_rate"], 1.0);
}

/// Bad arguments exit non-zero with a message naming the bad value and without a panic, and
/// create no output: unknown task, malformed --mix, unsupported --image-size, --episodes 0,
/// inspect of a directory that is not a dataset, and generating over an existing dataset.
#[test]
fn bad_arguments_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let gen = |extra: &[&str]| {
        let mut args = vec![
            "dataset",
            "generate",
            "--episodes",
            "1",
            "--threads",
            "1",
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        fails(&args)
    };
    let e = gen(&["--task", "nope"]);
    assert!(e.contains("\"nope\""), "{e}");
    let e = gen(&["--mix", "expert=abc"]);
    assert!(e.contains("mix") && e.contains("abc"), "{e}");
    let e = gen(&["--mix", "wizard=1"]);
    assert!(e.contains("wizard"), "{e}");
    let e = gen(&["--image-size", "50"]);
    assert!(e.contains("50"), "{e}");
    let e = fails(&["dataset", "generate", "--episodes", "0", "--out", s(&out)]);
    assert!(e.contains("--episodes 0"), "{e}");
    assert!(!out.exists(), "a failed generate left {}", out.display());
    assert!(!dir.path().join("out.partial").exists());

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = fails(&["dataset", "inspect", s(&empty)]);
    assert!(e.contains("info.json"), "{e}");

    // An existing directory is not replaced without --overwrite.
    let e = fails(&["dataset", "generate", "--episodes", "1", "--out", s(&empty)]);
    assert!(e.contains("already exists"), "{e}");
    assert!(
        std::fs::read_dir(&empty).unwrap().next().is_none(),
        "the directory was touched"
    );
}

/// A reader that has gone (`valuerl run --list-units | head -1`) ends the command quietly:
/// exit status 0 and no panic, where `println!` would panic on the broken pipe. The pipe's
/// read end is closed before the command starts, so its first write fails.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_valuerl"))
        .args(["run", "--list-units", "--out", s(dir.path())])
        .stdout(writer)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{:?}: {err}", o.status);
    assert!(!err.contains("panicked"), "{err}");
}

/// The ground-truth value target v*_t = clip(1 - (T - t) / T_max) of a successful episode is
/// strictly increasing (T < T_max = 5000), so on an expert-only dataset (all episodes succeed)
/// MOR is 1, the bump ratio 0 and the VOC Spearman correlation 1. `--value-column value` on a
/// dataset without that column errors naming it. `metrics plot` writes a PNG.
#[test]
fn metrics_on_ground_truth_of_expert_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(
        &ds,
        "chip-insertion",
        &["--episodes", "2"],
        "2",
        &["--mix", "expert=1"],
    );
    let j: Value = serde_json::from_str(&ok(&["dataset", "inspect", s(&ds), "--json"])).unwrap();
    assert_eq!(
        j["per_profile"]["expert"]["episodes"], 2,
        "--mix expert=1 gives expert episodes only"
    );
    assert_eq!(j["success_rate"], 1.0, "the expert episodes succeed");

    let report = dir.path().join("report.json");
    let stdout = ok(&[
        "metrics",
        "compute",
        "--dataset",
        s(&ds),
        "--value-column",
        "ground-truth",
        "--out",
        s(&report),
    ]);
    assert!(
        stdout.trim().is_empty(),
        "JSON goes to --out, not stdout: {stdout}"
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["n_episodes"], 2);
    assert_eq!(r["n_successful"], 2);
    assert_eq!(r["mor"], 1.0, "{r}");
    assert_eq!(r["bump_ratio"], 0.0, "{r}");
    assert!(
        (r["voc_spearman"].as_f64().unwrap() - 1.0).abs() < 1e-12,
        "{r}"
    );
    for e in r["per_episode"].as_array().unwrap() {
        assert_eq!(e["mor"], 1.0, "{e}");
    }

    let e = fails(&[
        "metrics",
        "compute",
        "--dataset",
        s(&ds),
        "--value-column",
        "value",
    ]);
    assert!(e.contains("\"value\""), "{e}");

    let png = dir.path().join("curve.png");
    ok(&[
        "metrics",
        "plot",
        "--dataset",
        s(&ds),
        "--value-column",
        "ground-truth",
        "--episode",
        "0",
        "--out",
        s(&png),
    ]);
    assert_png(&png);
    let e = fails(&[
        "metrics",
        "plot",
        "--dataset",
        s(&ds),
        "--value-column",
        "ground-truth",
        "--episode",
        "5",
        "--out",
        s(&png),
    ]);
    assert!(e.contains("no episode 5"), "{e}");
}

/// `metrics compute --input` on a hand-written episode. Golden MOR, by hand: values
/// [0.1, 0.6, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9], boundaries [0, 3, 6] give intervals [0,3),
/// [3,6), [6,9) with midpoints at frames 1, 4, 7 -> 0.6, 0.5, 0.8; 0.5 > 0.6 no, 0.8 > 0.5 yes
/// -> MOR 1/2. The table format prints a header with MOR and 50.0 (%) in the row. Invalid
/// input (an empty values list) errors naming `values`; a missing input file is named.
#[test]
fn metrics_compute_from_input_json() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.json");
    std::fs::write(
        &input,
        r#"{"episodes": [{"values": [0.1, 0.6, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9], "subgoal_boundaries": [0, 3, 6], "error_segments": [], "success": true}]}"#,
    )
    .unwrap();
    let j: Value =
        serde_json::from_str(&ok(&["metrics", "compute", "--input", s(&input)])).unwrap();
    assert_eq!(j["mor"], 0.5, "{j}");
    assert_eq!(j["n_episodes"], 1);

    let table = ok(&[
        "metrics",
        "compute",
        "--input",
        s(&input),
        "--format",
        "table",
    ]);
    let header = table.lines().next().unwrap_or_default();
    assert!(header.contains("MOR"), "{table}");
    assert!(
        table
            .lines()
            .any(|l| l.contains("in.json") && l.contains("50.0")),
        "{table}"
    );

    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"episodes": [{"values": [], "success": true}]}"#).unwrap();
    let e = fails(&["metrics", "compute", "--input", s(&bad)]);
    assert!(e.contains("values"), "{e}");
    let e = fails(&[
        "metrics",
        "compute",
        "--input",
        s(&dir.path().join("missing.json")),
    ]);
    assert!(e.contains("missing.json"), "{e}");
}

/// A dataset written here loads in the real `lerobot` package (checked by
/// `scripts/lerobot/check_load.py`). Needs Python with lerobot 0.4.4, so it is gated:
/// set `VALUERL_LEROBOT_PYTHON=/path/to/python` to run it (see scripts/lerobot/README.md).
#[test]
fn written_dataset_loads_in_lerobot() {
    let Ok(python) = std::env::var("VALUERL_LEROBOT_PYTHON") else {
        eprintln!("written_dataset_loads_in_lerobot: not run; set VALUERL_LEROBOT_PYTHON to a python with lerobot==0.4.4");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (task, n) in [("chip-insertion", "3"), ("block-disassembly", "1")] {
        let out = dir.path().join(task);
        generate(&out, task, &["--episodes", n], "2", &[]);
        let script =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/lerobot/check_load.py");
        let o = Command::new(&python)
            .arg(&script)
            .arg(&out)
            .args([
                "--require-column",
                "subgoal_index",
                "--require-column",
                "is_error",
                "--require-column",
                "human_intervention",
            ])
            .env("HF_HUB_OFFLINE", "1")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "lerobot could not load {task}:\n{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    sum as f64 / a.as_raw().len() as f64
}

/// `dataset generate --video` writes the cameras as H.264 mp4: the same bytes at any thread
/// count; `dataset frame` decodes them within 2 intensity levels on average of the PNG
/// dataset's (lossless) frames; and, gated on `VALUERL_LEROBOT_PYTHON`, lerobot loads the
/// dataset and its own decode (PyAV) of the first, middle and last frame matches valuerl's
/// within 2 levels on average.
#[test]
fn generated_video_dataset_reads_back_and_loads_in_lerobot() {
    let dir = tempfile::tempdir().unwrap();
    let (video, video2, png) = (
        dir.path().join("video"),
        dir.path().join("video2"),
        dir.path().join("png"),
    );
    let n = ["--episodes", "3"];
    generate(&video, "chip-insertion", &n, "1", &["--video"]);
    generate(&video2, "chip-insertion", &n, "2", &["--video", "h264"]);
    generate(&png, "chip-insertion", &n, "2", &[]);
    assert!(
        tree(&video) == tree(&video2),
        "thread count changed the video dataset"
    );
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(video.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        info["features"]["observation.images.wrist"]["dtype"],
        "video"
    );
    let e = fails(&[
        "dataset",
        "generate",
        "--episodes",
        "1",
        "--video",
        "av1",
        "--out",
        s(&dir.path().join("av1")),
    ]);
    assert!(e.contains("h264"), "{e}");

    let frame = |ds: &Path, episode: &str, frame: &str, camera: &str| {
        let out = dir.path().join(format!(
            "{}-{episode}-{frame}-{camera}.png",
            ds.file_name().unwrap().to_string_lossy()
        ));
        ok(&[
            "dataset",
            "frame",
            s(ds),
            "--episode",
            episode,
            "--frame",
            frame,
            "--camera",
            camera,
            "--out",
            s(&out),
        ]);
        image::open(&out).unwrap().to_rgb8()
    };
    for (episode, f, camera) in [
        ("0", "0", "wrist"),
        ("1", "7", "scene"),
        ("2", "30", "closeup"),
    ] {
        let d = mean_abs_diff(
            &frame(&video, episode, f, camera),
            &frame(&png, episode, f, camera),
        );
        assert!(
            d < 2.0,
            "episode {episode} frame {f} {camera}: mean |diff| {d}"
        );
    }

    let Ok(python) = std::env::var("VALUERL_LEROBOT_PYTHON") else {
        eprintln!("generated_video_dataset_reads_back_and_loads_in_lerobot: lerobot part not run; set VALUERL_LEROBOT_PYTHON to a python with lerobot==0.4.4");
        return;
    };
    let dump = dir.path().join("lerobot-frames");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/lerobot/check_load.py");
    let o = Command::new(&python)
        .arg(&script)
        .arg(&video)
        .args(["--video-backend", "pyav", "--dump-frames", s(&dump)])
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "lerobot could not load the video dataset:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let mut compared = 0;
    for cam_dir in std::fs::read_dir(&dump).unwrap() {
        let cam_dir = cam_dir.unwrap().path();
        let key = cam_dir.file_name().unwrap().to_string_lossy().into_owned();
        let camera = key.trim_start_matches("observation.images.").to_string();
        for f in std::fs::read_dir(&cam_dir).unwrap() {
            let f = f.unwrap().path();
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            let (episode, index) = stem.split_once('-').unwrap();
            let theirs = image::open(&f).unwrap().to_rgb8();
            let d = mean_abs_diff(&frame(&video, episode, index, &camera), &theirs);
            assert!(
                d < 2.0,
                "{key} episode {episode} frame {index}: mean |diff| {d} from lerobot's decode"
            );
            compared += 1;
        }
    }
    assert_eq!(compared, 9, "three frames of three cameras");
}

/// `value train` (tiny preset, a few steps), `value annotate` and `value plot` work end to
/// end from the command line, and `metrics compute --dataset` then reads the `value` column.
#[test]
fn value_train_annotate_plot_and_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(&ds, "chip-insertion", &["--episodes", "3"], "2", &[]);
    let run = dir.path().join("run");
    ok(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--out",
        s(&run),
    ]);
    for f in ["config.json", "metrics.jsonl", "model.safetensors"] {
        assert!(run.join(f).exists(), "{f}");
    }
    // A resumed finished run is a no-op that keeps the weights.
    let before = std::fs::read(run.join("model.safetensors")).unwrap();
    ok(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--out",
        s(&run),
        "--resume",
    ]);
    assert_eq!(
        before,
        std::fs::read(run.join("model.safetensors")).unwrap()
    );
    let out = ok(&[
        "value",
        "annotate",
        "--model",
        s(&run),
        "--dataset",
        s(&ds),
        "--every",
        "20",
    ]);
    assert!(out.contains("annotated 3 episodes"), "{out}");
    let png = dir.path().join("v.png");
    ok(&[
        "value",
        "plot",
        "--dataset",
        s(&ds),
        "--episode",
        "1",
        "--out",
        s(&png),
    ]);
    assert_png(&png);
    let report: Value =
        serde_json::from_str(&ok(&["metrics", "compute", "--dataset", s(&ds)])).unwrap();
    assert_eq!(report["n_episodes"].as_u64(), Some(3));
    assert!(report["mor"].is_number() || report["mor"].is_null());
    // Bad input: an unknown preset and a ratio for the wrong number of datasets.
    let e = fails(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "huge",
        "--out",
        s(&run),
    ]);
    assert!(e.contains("huge"), "{e}");
    let e = fails(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--ratio",
        "3:1",
        "--out",
        s(&run),
    ]);
    assert!(e.contains("3:1"), "{e}");
}

/// Per-profile label counts `[low, medium, high]` of the `quality` column, over all frames of
/// the profile (`error_only`: only frames inside error segments, `is_error`).
fn quality_counts(ds: &valuerl_data::Dataset, profile: &str, error_only: bool) -> [usize; 3] {
    let mut c = [0; 3];
    for m in ds
        .episodes
        .iter()
        .filter(|m| m.operator.as_deref() == Some(profile))
    {
        let q = ds.frame_column_f64(m.episode_index, "quality").unwrap();
        let ep = ds.episode(m.episode_index, false).unwrap();
        for (f, q) in ep.frames.iter().zip(&q) {
            if !error_only || f.is_error {
                c[*q as usize] += 1;
            }
        }
    }
    c
}

fn frac(c: [usize; 3], k: usize) -> f64 {
    c[k] as f64 / c.iter().sum::<usize>().max(1) as f64
}

/// `quality label` on a mixed expert / novice chip-insertion dataset.
///
/// (a) With `--value-column ground-truth --preset strict` the `quality` column is int64 with one
/// label in {0, 1, 2} per frame, every other column is kept and the dataset still opens with
/// images. The remaining-time target rises by exactly 1 / T_max per frame in every episode, so
/// its labels cannot tell an expert from a novice: no frame is Low (the value never falls) and
/// High goes to the first-ranked 30% of the tied frames. So (b) labels a stand-in for a reliable
/// estimator instead: an `oracle` column that gains 1 / T_max per frame and loses 1 / T_max per
/// frame inside error segments. With it, High is more frequent among expert frames than among
/// novice error frames, and Low more frequent among novice error frames than expert frames.
/// A missing value column fails naming the dataset, the column and `value annotate`.
#[test]
fn quality_labels_favour_expert_segments_over_novice_mistakes() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(
        &ds,
        "chip-insertion",
        &["--episodes", "12"],
        "2",
        &["--mix", "expert=0.5,novice=0.5"],
    );
    let before = info(&ds);
    let e = fails(&["quality", "label", "--dataset", s(&ds)]);
    assert!(
        e.contains(s(&ds)) && e.contains("\"value\"") && e.contains("value annotate"),
        "{e}"
    );

    let out = ok(&[
        "quality",
        "label",
        "--dataset",
        s(&ds),
        "--value-column",
        "ground-truth",
        "--preset",
        "strict",
    ]);
    assert!(out.contains("expert") && out.contains("novice"), "{out}");
    let after = info(&ds);
    assert_eq!(after["features"]["quality"]["dtype"], "int64");
    for k in before["features"].as_object().unwrap().keys() {
        assert!(after["features"].get(k).is_some(), "lost column {k}");
    }
    let d = valuerl_data::Dataset::open(&ds).unwrap();
    let mut low = 0;
    for m in &d.episodes {
        let q = d.frame_column_f64(m.episode_index, "quality").unwrap();
        assert_eq!(q.len(), m.length);
        assert!(q.iter().all(|x| [0.0, 1.0, 2.0].contains(x)), "{q:?}");
        low += q.iter().filter(|x| **x == 0.0).count();
        let ep = d.episode(m.episode_index, true).unwrap();
        assert!(!ep.frames[0].images.is_empty());
    }
    assert_eq!(
        low, 0,
        "the ground-truth value never falls, so nothing is Low"
    );

    // (b) the oracle column, written with the library.
    let mut oracle = BTreeMap::new();
    for m in &d.episodes {
        let ep = d.episode(m.episode_index, false).unwrap();
        let mut v = 0.0f32;
        let mut col = Vec::new();
        for f in &ep.frames {
            col.push(v);
            v += if f.is_error { -1.0 } else { 1.0 } / 5000.0;
        }
        oracle.insert(m.episode_index, col);
    }
    valuerl_data::add_frame_columns(
        &d,
        &[(
            "oracle".to_string(),
            valuerl_data::ColumnValues::F32(oracle),
        )],
    )
    .unwrap();
    let j: Value = serde_json::from_str(&ok(&[
        "quality",
        "label",
        "--dataset",
        s(&ds),
        "--value-column",
        "oracle",
        "--preset",
        "strict",
        "--json",
    ]))
    .unwrap();
    assert_eq!(j["preset"], "strict");
    // Strict D is 20 frames at 30 Hz, 7 at the sim's 10 Hz.
    assert_eq!(j["config"]["delta"], 7);
    assert_eq!(j["fps"], 10);
    assert!(j["thresholds"]["high_score"].is_number(), "{j}");
    let d = valuerl_data::Dataset::open(&ds).unwrap();
    let expert = quality_counts(&d, "expert", false);
    let novice_err = quality_counts(&d, "novice", true);
    eprintln!("expert {expert:?}, novice error frames {novice_err:?}, report {j}");
    assert!(novice_err.iter().sum::<usize>() > 0, "no novice errors");
    assert!(
        frac(expert, 2) > frac(novice_err, 2),
        "{expert:?} {novice_err:?}"
    );
    assert!(
        frac(novice_err, 0) > frac(expert, 0),
        "{expert:?} {novice_err:?}"
    );
    let total: u64 = ["expert", "novice"]
        .iter()
        .map(|p| j["per_profile"][p]["frames"].as_u64().unwrap())
        .sum();
    assert_eq!(total, d.total_frames() as u64);
}

/// `quality label` -> `policy train` -> `eval` from the command line, with the JSON report,
/// a recorded contact sheet, the random baseline and clear errors for bad arguments.
#[test]
fn policy_train_and_eval_from_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(
        &ds,
        "chip-insertion",
        &["--episodes", "4"],
        "2",
        &["--mix", "expert=0.5,novice=0.5"],
    );
    ok(&[
        "quality",
        "label",
        "--dataset",
        s(&ds),
        "--value-column",
        "ground-truth",
        "--preset",
        "strict",
    ]);
    let run = dir.path().join("policy");
    ok(&[
        "policy",
        "train",
        "--dataset",
        s(&ds),
        "--variant",
        "vg-strict",
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--out",
        s(&run),
    ]);
    // The `tiny` preset's policy is three networks, each a run of its own under `members/`.
    assert!(run.join("members/2/model.safetensors").exists() && run.join("policy.json").exists());
    let report = dir.path().join("eval.json");
    let table = ok(&[
        "eval",
        "--policy",
        s(&run),
        "--task",
        "chip-insertion",
        "--episodes",
        "2",
        "--record",
        "1",
        "--out",
        s(&report),
    ]);
    assert!(table.contains("success"), "{table}");
    let v: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(v["episodes"], 2);
    assert!(v["success_ci95"].is_array());
    assert!(dir.path().join("eval.rollouts/rollout_000.png").exists());
    // The recorded rollout is also a LeRobot dataset: every step the policy took, with views.
    let rec = valuerl_data::Dataset::open(&dir.path().join("eval.rollouts/dataset")).unwrap();
    assert_eq!(rec.len(), 1);
    let ep = rec.episode(0, true).unwrap();
    assert_eq!(
        ep.frames.len() as u64,
        v["per_episode"][0]["length"].as_u64().unwrap()
    );
    assert!(!ep.frames[0].images.is_empty());
    let random = ok(&["eval", "--baseline", "random", "--episodes", "2", "--json"]);
    let r: Value = serde_json::from_str(&random).unwrap();
    assert_eq!(r["successes"], 0);
    let e = fails(&["eval", "--baseline", "robot", "--episodes", "1"]);
    assert!(e.contains("robot"), "{e}");
    let e = fails(&[
        "policy",
        "train",
        "--dataset",
        s(&ds),
        "--variant",
        "vg-best",
        "--out",
        s(&run),
    ]);
    assert!(e.contains("vg-best"), "{e}");
    let e = fails(&[
        "eval",
        "--policy",
        s(&run),
        "--sampler",
        "ddim:0",
        "--episodes",
        "1",
    ]);
    assert!(e.contains("ddim:0"), "{e}");
    let e = fails(&[
        "eval",
        "--policy",
        s(&run),
        "--guidance",
        "NaN",
        "--episodes",
        "1",
    ]);
    assert!(e.contains("--guidance"), "{e}");
    let e = fails(&[
        "eval",
        "--policy",
        s(&run),
        "--mode-choice",
        "best",
        "--episodes",
        "1",
    ]);
    assert!(e.contains("best") && e.contains("argmax"), "{e}");
}

/// `valuerl value train --backbone siglip:PATH`: a frozen upstream-named tower is loaded and
/// its features cached; a missing checkpoint names the file.
#[test]
fn value_train_with_a_frozen_siglip_tower() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    generate(&ds, "chip-insertion", &["--episodes", "2"], "2", &[]);
    let vit = valuerl_nn::VitConfig {
        image_size: 32,
        patch: 16,
        dim: 16,
        depth: 1,
        heads: 2,
        ..valuerl_nn::VitConfig::default()
    };
    let ckpt = valuerl_value::backbone::write_test_checkpoint(
        &dir.path().join("siglip"),
        valuerl_value::backbone::TestLayout::Siglip,
        &vit,
        3,
    )
    .unwrap();
    let run = dir.path().join("run");
    let spec = format!("siglip:{}", ckpt.display());
    let out = ok(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--backbone",
        &spec,
        "--out",
        s(&run),
    ]);
    assert!(
        out.contains("siglip") || run.join("model.safetensors").exists(),
        "{out}"
    );
    assert!(run.join("model.safetensors").exists());
    assert!(
        run.join("feature_cache").exists(),
        "features cached under the run"
    );
    let e = fails(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--backbone",
        "siglip:/nonexistent/model.safetensors",
        "--out",
        s(&dir.path().join("bad")),
    ]);
    assert!(e.contains("nonexistent"), "{e}");
}

/// `valuerl online run` (one short value-guided round) and `valuerl online gate-plot`.
#[test]
fn online_run_and_gate_plot_from_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, policy) = bc_policy(dir.path());
    let value = dir.path().join("value");
    ok(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--out",
        s(&value),
    ]);
    let over = dir.path().join("online.json");
    std::fs::write(
        &over,
        r#"{"value_steps": 3, "train": {"batch_size": 8}, "adapter": {"latents": 4, "width": 32}}"#,
    )
    .unwrap();
    let out = dir.path().join("online");
    let args = [
        "online",
        "run",
        "--policy",
        s(&policy),
        "--value",
        s(&value),
        "--variant",
        "online-strict",
        "--rounds",
        "1",
        "--rollouts-per-round",
        "2",
        "--eval-episodes",
        "2",
        "--adapter-steps",
        "3",
        "--threads",
        "2",
        "--human",
        "novice",
        "--config",
        s(&over),
        "--out",
        s(&out),
    ];
    let table = ok(&args);
    assert!(
        table.contains("online-strict") && table.contains("95% CI") && table.contains("flawed"),
        "{table}"
    );
    let v: Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(v["rounds"].as_array().unwrap().len(), 2);
    let record: Value =
        serde_json::from_slice(&std::fs::read(out.join("online.json")).unwrap()).unwrap();
    assert_eq!(record["config"]["collect"]["human"], "novice", "{record}");
    assert!(v["rounds"][1]["collected"]["suboptimal_intervention_frames"].is_u64());
    // Rerunning the finished run is a no-op.
    let again = ok(&args);
    assert_eq!(again, table);
    let png = dir.path().join("gate.png");
    let msg = ok(&["online", "gate-plot", "--run", s(&out), "--out", s(&png)]);
    assert!(msg.contains("round 1"), "{msg}");
    assert_png(&png);
    let e = fails(&[
        "online",
        "run",
        "--policy",
        s(&policy),
        "--variant",
        "online-best",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("online-best"), "{e}");
    let e = fails(&[
        "online",
        "run",
        "--policy",
        s(&policy),
        "--human",
        "policy",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("collect.human"), "{e}");
}

/// The report without its time table (the only part that depends on how long units took).
fn without_times(md: &str) -> &str {
    md.split("## Time per stage").next().unwrap()
}

/// Every file under `dir`, relative path and bytes, in order.
fn tree_bytes(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_path_buf();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// The study run unit by unit through `SHARDS=2 scripts/slurm/study.sh --local` (the commands
/// a Slurm job array runs, one after another here; annotation and evaluation units in two
/// shards each, then merged) gives the report `md` of the run in one go at `one_go`, and the
/// same annotated datasets and evaluations byte for byte; a unit whose earlier stages are
/// not finished, or that does not exist, is refused, and so is a shard of a unit that has none.
fn study_unit_by_unit_matches(config: &Path, md: &str, one_go: &Path, run: &Path) {
    let e = fails(&[
        "run",
        "--config",
        s(config),
        "--out",
        s(run),
        "--unit",
        "policy/chip-insertion/n6-bc",
    ]);
    assert!(
        e.contains("not finished") && e.contains("data/chip-insertion-6"),
        "{e}"
    );
    let e = fails(&[
        "run",
        "--config",
        s(config),
        "--out",
        s(run),
        "--unit",
        "nope",
    ]);
    assert!(e.contains("--list-units"), "{e}");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/slurm/study.sh");
    let o = Command::new("bash")
        .arg(&script)
        .arg(config)
        .arg(run)
        .arg("--local")
        .env("VALUERL", env!("CARGO_BIN_EXE_valuerl"))
        .env("SHARDS", "2")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let units = std::fs::read_to_string(run.join("report/report.md")).unwrap();
    assert_eq!(without_times(&units), without_times(md));
    // The merged units came from their shards, and equal the units run whole.
    for unit in [
        "annotated/chip-insertion/n12-short",
        "eval/chip-insertion/random",
    ] {
        for k in 0..2 {
            let shard = run.join(unit).join(format!("shards/{k}-of-2.json"));
            assert!(shard.is_file(), "{} missing", shard.display());
        }
    }
    let data = "annotated/chip-insertion/n12-short/dataset/data";
    assert_eq!(tree_bytes(&run.join(data)), tree_bytes(&one_go.join(data)));
    for eval in ["random", "n12-vg-strict"] {
        // The same bytes but for the policy's path (the run directory's name).
        let f = format!("eval/chip-insertion/{eval}/eval.json");
        let read = |r: &Path| {
            std::fs::read_to_string(r.join(&f))
                .unwrap()
                .replace(s(r), "RUN")
        };
        assert_eq!(read(run), read(one_go), "{f}");
    }
    let e = fails(&[
        "run",
        "--config",
        s(config),
        "--out",
        s(run),
        "--unit",
        "policy/chip-insertion/n6-bc",
        "--shard",
        "0/2",
    ]);
    assert!(e.contains("cannot be split into shards"), "{e}");
}

/// `valuerl run --config configs/smoke.toml` end to end: every stage, the report with every
/// table, a rerun that skips finished stages, `--from`, and `valuerl report`.
#[test]
fn smoke_study_runs_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/smoke.toml");
    ok(&["run", "--config", s(&config), "--out", s(&run)]);
    let md = std::fs::read_to_string(run.join("report/report.md")).unwrap();
    study_unit_by_unit_matches(&config, &md, &run, &dir.path().join("units"));
    for needle in [
        "Table 1 analogue",
        "Figure 5 analogue",
        "Failure breakdown",
        "label histograms",
        "Strict labels by subgoal stage",
        "by operator; it varies",
        "Strict labels within each stage, by operator",
        "Figure 6 / Table 2 analogue",
        "Value curves",
        "Gate trace",
        "Spearman rank correlation",
        "With downstream subgoals",
        "## Findings",
        "by subgoals completed (secondary)",
        "Time per stage",
        "Paper",
        "Label separation on the scored episodes",
        "4 held-out episodes",
        "stage VOC",
        "short-image-only",
        "Computed on ",
        "gemm ",
    ] {
        assert!(md.contains(needle), "report lacks {needle:?}");
    }
    assert!(
        md.contains("most reliable values* (best, with its interval clear"),
        "{md}"
    );
    let json: Value =
        serde_json::from_slice(&std::fs::read(run.join("report/report.json")).unwrap()).unwrap();
    // Three histories and the image-only reference, scored on the held-out episodes' raw
    // predictions.
    assert_eq!(json["metrics"].as_array().unwrap().len(), 4);
    let held =
        valuerl_data::Dataset::open(&run.join("annotated/chip-insertion/heldout-short/dataset"))
            .unwrap();
    assert_eq!(held.len(), 4);
    assert!(held.info.feature("value_raw").is_some());
    assert!(json["scored_on"][0][1]
        .as_str()
        .unwrap()
        .contains("never trained on"));
    // The paper's numbers come from one table, each with its source; the report quotes them
    // (Table 2's one round, not invented per-round figures).
    let paper = json["paper_numbers"].as_array().unwrap();
    assert!(paper.len() > 50);
    assert!(paper
        .iter()
        .all(|n| n["source"].is_string() && n["text"].is_string()));
    assert!(
        md.contains("Paper (Table 2, chip-insertion, after one round): dagger 20%"),
        "{md}"
    );
    assert!(
        md.contains("online-strict 46% -> 86% over three rounds"),
        "{md}"
    );
    // The machine that decides the run's rounding.
    assert!(json["machine"]["gemm_kernel"].is_string());
    assert!(!json["machine"]["cpu"].as_str().unwrap().is_empty());
    // 2 sizes x 5 variants x 2 training seeds + random + scripted expert.
    let evals = json["evals"].as_array().unwrap();
    assert_eq!(evals.len(), 22);
    assert!(evals
        .iter()
        .any(|e| e["subject"] == "vg-strict" && e["policy_seed"] == 1));
    assert!(run
        .join("policy/chip-insertion/n12-vg-strict-s1/model")
        .exists());
    // The success cells pool both seeds and list each one's rate.
    assert!(md.contains("two-level percentile-bootstrap"), "{md}");
    assert!(md.contains("; seeds 0/1: "), "{md}");
    // Per history, one row per subgoal stage reached, named after it.
    let stages = json["labels_by_stage"].as_array().unwrap();
    assert!(!stages.is_empty());
    assert!(stages.iter().any(|r| r[2] == "0 grasp PCB"), "{stages:?}");
    assert!(run
        .join("report/chip-insertion_offline_success.png")
        .exists());
    // Stage 4: every online variant ran its round from VG-Strict, with the gate trace.
    // Two online runs per variant (online_seeds = 2), the second from VG-Strict's second seed.
    let online = json["online"].as_array().unwrap();
    assert_eq!(online.len(), 8);
    assert!(run
        .join("online/chip-insertion/dagger-s1/run/summary.json")
        .exists());
    // Every round of every run is kept with its episodes: 8 runs x (round 0 + 1 round).
    assert_eq!(json["online_evals"].as_array().unwrap().len(), 16);
    assert!(md.contains("2 online runs per variant (seeds 0/1)"), "{md}");
    for o in online {
        assert_eq!(o[1]["rounds"].as_array().unwrap().len(), 2, "{o}");
    }
    assert!(md.contains("online-strict") && md.contains("dagger"));
    for png in [
        "chip-insertion_online_success.png",
        "chip-insertion_gate.png",
    ] {
        assert_png(&run.join("report").join(png));
    }
    // A rerun skips every finished unit (their done.json are untouched).
    let done = run.join("policy/chip-insertion/n6-bc/done.json");
    let before = std::fs::read(&done).unwrap();
    let out = valuerl(&["run", "--config", s(&config), "--out", s(&run)]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("[policy]") && !stderr.contains("[value]") && !stderr.contains("[online]"),
        "{stderr}"
    );
    assert_eq!(std::fs::read(&done).unwrap(), before);
    // --from eval redoes the evaluations, the online rounds and the report from scratch (the
    // forced units' directories are emptied, not resumed), and no training before them.
    let marker = run.join("online/chip-insertion/dagger/run/marker");
    std::fs::write(&marker, b"left by the test").unwrap();
    let out = valuerl(&[
        "run",
        "--config",
        s(&config),
        "--out",
        s(&run),
        "--from",
        "eval",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success()
            && stderr.contains("[eval]")
            && stderr.contains("[online]")
            && !stderr.contains("[policy]"),
        "{stderr}"
    );
    assert!(
        !marker.exists(),
        "the forced online unit was resumed, not redone"
    );
    assert!(run
        .join("online/chip-insertion/dagger/run/summary.json")
        .exists());
    std::fs::remove_file(run.join("report/report.md")).unwrap();
    ok(&["report", s(&run)]);
    assert!(run.join("report/report.md").exists());
    // `valuerl report` never trains: with a config whose units are not finished it fails,
    // naming the unit, and leaves the run as it was.
    let cfg_path = run.join("config.toml");
    let cfg_text = std::fs::read_to_string(&cfg_path).unwrap();
    std::fs::write(
        &cfg_path,
        cfg_text.replace("policy_steps = 30", "policy_steps = 31"),
    )
    .unwrap();
    let e = fails(&["report", s(&run)]);
    assert!(e.contains("not finished") && e.contains("policy"), "{e}");
    assert_eq!(std::fs::read(&done).unwrap(), before);
    assert!(std::fs::read_to_string(&cfg_path)
        .unwrap()
        .contains("policy_steps = 31"));
    // Every setting a unit reads is part of its inputs: another human operator makes the
    // online units unfinished.
    assert!(
        cfg_text.contains("online_human = \"average\""),
        "{cfg_text}"
    );
    std::fs::write(
        &cfg_path,
        cfg_text.replace("online_human = \"average\"", "online_human = \"expert\""),
    )
    .unwrap();
    let e = fails(&["report", s(&run)]);
    assert!(e.contains("not finished") && e.contains("online/"), "{e}");
    std::fs::write(&cfg_path, cfg_text).unwrap();
    let e = fails(&[
        "run",
        "--config",
        s(&config),
        "--out",
        s(&run),
        "--from",
        "nope",
    ]);
    assert!(e.contains("nope"), "{e}");
}

/// Columns of a parquet file: name -> values as f64 (booleans as 0 / 1).
fn parquet_columns(path: &Path) -> BTreeMap<String, Vec<f64>> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Int64Type};
    let f = std::fs::File::open(path).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let mut out: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for b in reader {
        let b = b.unwrap();
        for (field, col) in b.schema().fields().iter().zip(b.columns()) {
            let v = out.entry(field.name().clone()).or_default();
            if let Some(a) = col.as_primitive_opt::<Int64Type>() {
                v.extend(a.values().iter().map(|x| *x as f64));
            } else if let Some(a) = col.as_primitive_opt::<Float32Type>() {
                v.extend(a.values().iter().map(|x| f64::from(*x)));
            } else {
                let a = col.as_boolean();
                v.extend((0..a.len()).map(|i| f64::from(u8::from(a.value(i)))));
            }
        }
    }
    out
}

/// A lerobot-made AV1 video dataset goes through the whole value pipeline from the command
/// line: `value train` and `value annotate` decode its frames, `quality label` labels it,
/// `policy train` trains on its two video cameras,
/// `value export` writes the RA-BC sidecar, the score table and the advantage indicator keyed
/// by the dataset's `index`, and `dataset frame` writes one decoded frame as PNG, equal to
/// lerobot's decode within 2 levels on average.
#[test]
fn video_dataset_trains_annotates_and_exports() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../valuerl-data/tests/fixtures");
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    valuerl_fs::copy_tree(&fixtures.join("lerobot_v30_av1"), &ds).unwrap();
    let run = dir.path().join("run");
    ok(&[
        "value",
        "train",
        "--dataset",
        s(&ds),
        "--preset",
        "tiny",
        "--steps",
        "3",
        "--out",
        s(&run),
    ]);
    ok(&["value", "annotate", "--model", s(&run), "--dataset", s(&ds)]);
    ok(&["quality", "label", "--dataset", s(&ds)]);
    // A policy on the two video cameras (no privileged object state in a lerobot dataset).
    let cfg = dir.path().join("images.json");
    std::fs::write(
        &cfg,
        r#"{"model": {"use_environment_state": false, "use_images": true}}"#,
    )
    .unwrap();
    ok(&[
        "policy",
        "train",
        "--dataset",
        s(&ds),
        "--variant",
        "bc",
        "--preset",
        "tiny",
        "--config",
        s(&cfg),
        "--steps",
        "2",
        "--out",
        s(&dir.path().join("policy")),
    ]);
    let pcfg: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("policy/policy.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        pcfg["config"]["model"]["cameras"],
        serde_json::json!(["front", "wrist"])
    );
    assert!(dir
        .path()
        .join("policy/members/0/model.safetensors")
        .exists());

    let lengths = [6usize, 8, 5];
    let n: usize = lengths.iter().sum();
    let out = ok(&["value", "export", "--dataset", s(&ds), "--format", "rabc"]);
    let rabc = ds.join("sarm_progress.parquet");
    assert!(
        out.contains("sarm_progress.parquet") && out.contains("19 frames"),
        "{out}"
    );
    let t = parquet_columns(&rabc);
    assert_eq!(
        t.keys().cloned().collect::<Vec<_>>(),
        ["episode_index", "frame_index", "index", "progress_sparse"]
    );
    assert_eq!(t["index"], (0..n).map(|i| i as f64).collect::<Vec<_>>());
    let want_ep: Vec<f64> = lengths
        .iter()
        .enumerate()
        .flat_map(|(e, &l)| std::iter::repeat_n(e as f64, l))
        .collect();
    assert_eq!(t["episode_index"], want_ep);
    let d = valuerl_data::Dataset::open(&ds).unwrap();
    let values: Vec<f64> = (0..3)
        .flat_map(|e| d.frame_column_f64(e, "value").unwrap())
        .collect();
    for (a, b) in t["progress_sparse"].iter().zip(&values) {
        assert!((a - b).abs() < 1e-6 && (0.0..=1.0).contains(a));
    }

    let scores = dir.path().join("scores.parquet");
    ok(&[
        "value",
        "export",
        "--dataset",
        s(&ds),
        "--format",
        "scores",
        "--out",
        s(&scores),
    ]);
    let t = parquet_columns(&scores);
    assert!(
        t.contains_key("value") && t.contains_key("value_raw"),
        "{:?}",
        t.keys()
    );
    let adv = dir.path().join("adv.parquet");
    ok(&[
        "value",
        "export",
        "--dataset",
        s(&ds),
        "--format",
        "advantage",
        "--out",
        s(&adv),
    ]);
    let t = parquet_columns(&adv);
    for (a, q) in t["advantage"].iter().zip(&t["quality"]) {
        assert_eq!(*a == 1.0, *q == 2.0);
    }
    assert!(t["advantage"].contains(&1.0) && t["advantage"].contains(&0.0));
    // Exporting what is not there says what to run.
    let e = fails(&[
        "value",
        "export",
        "--dataset",
        s(&fixtures.join("lerobot_v30_h264")),
        "--format",
        "advantage",
        "--out",
        s(&adv),
    ]);
    assert!(e.contains("quality label"), "{e}");

    // One frame as PNG, against lerobot's decode of it (episode 1 frame 2 = frame 8 overall).
    let png = dir.path().join("f.png");
    let out = ok(&[
        "dataset",
        "frame",
        s(&ds),
        "--episode",
        "1",
        "--frame",
        "2",
        "--camera",
        "wrist",
        "--out",
        s(&png),
    ]);
    assert!(out.contains("observation.images.wrist"), "{out}");
    let ours = image::open(&png).unwrap().to_rgb8();
    let strip = image::open(fixtures.join("lerobot_v30_av1.decoded/wrist.png"))
        .unwrap()
        .to_rgb8();
    let theirs = image::imageops::crop_imm(&strip, 0, 8 * 64, 64, 64).to_image();
    let diff: u64 = ours
        .as_raw()
        .iter()
        .zip(theirs.as_raw())
        .map(|(a, b)| u64::from(a.abs_diff(*b)))
        .sum();
    let mean = diff as f64 / ours.as_raw().len() as f64;
    assert!(mean <= 2.0, "mean |diff| {mean}");
    let e = fails(&[
        "dataset",
        "frame",
        s(&ds),
        "--episode",
        "1",
        "--frame",
        "8",
        "--out",
        s(&png),
    ]);
    assert!(e.contains("no frame 8"), "{e}");
    let e = fails(&[
        "dataset",
        "frame",
        s(&ds),
        "--episode",
        "0",
        "--frame",
        "0",
        "--camera",
        "top",
        "--out",
        s(&png),
    ]);
    assert!(e.contains("no camera top"), "{e}");

    // The sidecar loads in lerobot's RA-BC weighting (gated: needs lerobot 0.4.4).
    let Ok(python) = std::env::var("VALUERL_LEROBOT_PYTHON") else {
        eprintln!("video_dataset_trains_annotates_and_exports: RA-BC load in lerobot not run; set VALUERL_LEROBOT_PYTHON to a python with lerobot==0.4.4");
        return;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/lerobot/check_rabc.py");
    let o = Command::new(&python)
        .arg(&script)
        .arg(&rabc)
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "lerobot's RABCWeights refused the sidecar:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(said.contains("num_frames 19"), "{said}");
}

/// A generated 4-episode chip dataset and a tiny BC policy trained 4 steps on it.
fn bc_policy(dir: &Path) -> (PathBuf, PathBuf) {
    let ds = dir.join("ds");
    generate(
        &ds,
        "chip-insertion",
        &["--episodes", "4"],
        "2",
        &["--mix", "expert=0.5,novice=0.5"],
    );
    let run = dir.join("policy");
    ok(&[
        "policy",
        "train",
        "--dataset",
        s(&ds),
        "--variant",
        "bc",
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--out",
        s(&run),
    ]);
    (ds, run)
}

/// A `valuerl serve` child, killed when dropped (a failing test leaves no server behind).
struct Served(Option<std::process::Child>);

impl Drop for Served {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `valuerl serve` on a free loopback port: the child and the address it printed.
fn spawn_server(policy: &Path) -> (Served, std::net::SocketAddr) {
    spawn_server_with(policy, &[])
}

/// [`spawn_server`] with more flags.
fn spawn_server_with(policy: &Path, flags: &[&str]) -> (Served, std::net::SocketAddr) {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_valuerl"))
        .args(["serve", "--policy", s(policy), "--port", "0", "--seed", "7"])
        .args(flags)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.as_mut().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split("ws://")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .parse()
        .unwrap();
    (Served(Some(child)), addr)
}

/// SIGINT, then the exit status and the rest of stdout.
fn interrupt(mut served: Served) -> (bool, String) {
    use std::io::Read;
    let mut child = served.0.take().unwrap();
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let status = child.wait().unwrap();
    let mut rest = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut rest)
        .unwrap();
    (status.success(), rest)
}

/// `valuerl env` steps the simulated task over JSON lines; `valuerl serve` answers the health
/// check and a websocket client, refuses to bind beyond loopback without a key, and stops
/// cleanly on SIGINT.
#[test]
fn serve_and_env_from_the_cli() {
    use std::io::{BufRead, Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let (_ds, policy) = bc_policy(dir.path());
    let mut env = Command::new(env!("CARGO_BIN_EXE_valuerl"))
        .args(["env", "--task", "chip-insertion", "--seed", "5"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = env.stdin.take().unwrap();
    let mut lines = std::io::BufReader::new(env.stdout.take().unwrap()).lines();
    let mut call = |req: &str| -> Value {
        stdin.write_all(format!("{req}\n").as_bytes()).unwrap();
        serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap()
    };
    let spec = call(r#"{"cmd": "spec"}"#);
    let dim = spec["spec"]["action_names"].as_array().unwrap().len();
    assert!(call(r#"{"cmd": "step", "action": []}"#)["error"]
        .as_str()
        .unwrap()
        .contains("reset before"));
    let r = call(r#"{"cmd": "reset", "episode": 3}"#);
    let obs = &r["obs"];
    assert!(obs["observation.state"].is_array());
    let img = &obs["observation.images.scene"];
    assert_eq!(img["shape"], serde_json::json!([64, 64, 3]));
    assert_eq!(
        img["rgb_base64"].as_str().unwrap().len(),
        64 * 64 * 3 / 3 * 4
    );
    let zero = vec![0.0; dim];
    let st = call(&serde_json::json!({"cmd": "step", "action": zero}).to_string());
    assert_eq!(st["terminated"], false);
    assert!(st["info"]["stage_name"].is_string());
    assert!(call(r#"{"cmd": "step", "action": [1]}"#)["error"].is_string());
    assert!(call("not json")["error"]
        .as_str()
        .unwrap()
        .contains("not JSON"));
    stdin.write_all(b"{\"cmd\": \"close\"}\n").unwrap();
    assert!(env.wait().unwrap().success());

    let e = fails(&["env", "--image-size", "50"]);
    assert!(e.contains("image size 50"), "{e}");

    let (child, addr) = spawn_server_with(&policy, &["--mode-choice", "argmax"]);
    let mut h = std::net::TcpStream::connect(addr).unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut resp = String::new();
    h.read_to_string(&mut resp).unwrap();
    assert!(
        resp.starts_with("HTTP/1.1 200") && resp.ends_with("OK\n"),
        "{resp}"
    );
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    let meta = match ws.read().unwrap() {
        tungstenite::Message::Binary(b) => valuerl_serve::msgpack::decode(&b).unwrap(),
        other => panic!("{other:?}"),
    };
    assert_eq!(
        meta.get("fps"),
        Some(&valuerl_serve::msgpack::Item::Float(10.0))
    );
    assert!(meta.get("valuerl_version").is_some());
    assert_eq!(
        meta.get("preset"),
        Some(&valuerl_serve::msgpack::Item::Str("tiny".into()))
    );
    // The sampling flags reach the served policy and its metadata.
    for (key, want) in [("mode_choice", "argmax"), ("quality", "high")] {
        assert_eq!(
            meta.get(key),
            Some(&valuerl_serve::msgpack::Item::Str(want.into())),
            "{key}"
        );
    }
    let (shutdown_ok, rest) = interrupt(child);
    assert!(shutdown_ok && rest.contains("server stopped"), "{rest}");
    let e = fails(&[
        "serve",
        "--policy",
        s(&policy),
        "--host",
        "0.0.0.0",
        "--port",
        "0",
    ]);
    assert!(e.contains("--api-key"), "{e}");
    let e = fails(&["serve", "--policy", s(&policy), "--mode-choice", "best"]);
    assert!(e.contains("--mode-choice"), "{e}");
}

/// openpi's own client against `valuerl serve`: the metadata, action chunks equal to the
/// in-process policy's, an error raised as RuntimeError with the connection kept, and the
/// closed loop of `scripts/openpi/run_policy.py` in the simulated task. Gated: set
/// `VALUERL_OPENPI_PYTHON=/path/to/python` with `openpi-client` installed (see
/// scripts/openpi/README.md).
#[test]
fn openpi_client_drives_the_served_policy() {
    let Ok(python) = std::env::var("VALUERL_OPENPI_PYTHON") else {
        eprintln!(
            "openpi_client_drives_the_served_policy: not run; set VALUERL_OPENPI_PYTHON to a \
             python with openpi-client installed"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (ds, policy) = bc_policy(dir.path());
    let data = valuerl_data::Dataset::open(&ds).unwrap();
    let ep = data.episode(0, false).unwrap();
    let frames: Vec<_> = ep.frames.iter().take(6).collect();
    let requests: Vec<Value> = frames
        .iter()
        .map(|f| {
            serde_json::json!({
                "observation.state": f.state,
                "observation.environment_state": f.environment_state,
            })
        })
        .collect();
    let req_path = dir.path().join("requests.json");
    std::fs::write(&req_path, serde_json::to_vec(&requests).unwrap()).unwrap();
    let (child, addr) = spawn_server(&policy);
    let scripts = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/openpi");
    let out_path = dir.path().join("replies.json");
    let st = Command::new(&python)
        .arg(scripts.join("check_client.py"))
        .args([
            "--port",
            &addr.port().to_string(),
            "--requests",
            s(&req_path),
        ])
        .args(["--out", s(&out_path)])
        .status()
        .unwrap();
    assert!(st.success(), "check_client.py failed");
    let got: Value = serde_json::from_slice(&std::fs::read(&out_path).unwrap()).unwrap();
    let mut pol = valuerl_policy::Policy::load(&policy).unwrap();
    let (h, d) = (pol.meta().config.model.horizon, pol.meta().dims.action);
    assert_eq!(
        got["metadata"]["action"]["shape"],
        serde_json::json!([h, d])
    );
    assert!(got["metadata"]["observation"]["observation.state"].is_object());
    let instruction = pol.meta().instructions[0].clone();
    let chunk_of = |v: &Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
            })
            .collect()
    };
    for (k, f) in frames.iter().enumerate() {
        let obs = valuerl_core::Observation {
            state: f.state.clone(),
            environment_state: f.environment_state.clone(),
            images: Vec::new(),
        };
        pol.reset(valuerl_serve::Engine::noise_seed(7, k as u64));
        let want = pol
            .predict_action_chunk(&obs, &instruction)
            .unwrap()
            .concat();
        let reply = &got["replies"][k];
        assert_eq!(reply["shape"], serde_json::json!([h, d]));
        assert_eq!(chunk_of(&reply["actions"]), want, "request {k}");
        assert!(reply["timing"]["infer_ms"].is_number());
    }
    let err = got["error"].as_str().expect("a RuntimeError");
    assert!(err.contains("has shape [1]"), "{err}");
    assert_eq!(chunk_of(&got["after_error"]).len(), h * d);
    // The closed loop: openpi-client, the server and the simulated task.
    let loop_out = dir.path().join("loop.json");
    let st = Command::new(&python)
        .arg(scripts.join("run_policy.py"))
        .args(["--port", &addr.port().to_string(), "--episodes", "2"])
        .args([
            "--valuerl",
            env!("CARGO_BIN_EXE_valuerl"),
            "--json",
            s(&loop_out),
        ])
        .status()
        .unwrap();
    assert!(st.success(), "run_policy.py failed");
    let l: Value = serde_json::from_slice(&std::fs::read(&loop_out).unwrap()).unwrap();
    assert_eq!(l["episodes"].as_array().unwrap().len(), 2);
    assert!(l["episodes"][0]["steps"].as_u64().unwrap() > 0);
    let (shutdown_ok, _) = interrupt(child);
    assert!(shutdown_ok);
}

#[test]
fn bench_json_names_the_machine_and_every_figure_with_its_unit() {
    // Every figure of the cheapest kind: no value model, policy, online or video timing.
    let quick = [
        "bench",
        "--steps",
        "10",
        "--renders",
        "1",
        "--episodes",
        "1",
        "--value-steps",
        "0",
        "--policy-calls",
        "0",
        "--policy-train-steps",
        "0",
        "--online-rollouts",
        "0",
        "--video-frames",
        "0",
    ];
    let out = ok(&[&quick[..], &["--json"]].concat());
    let v: Value = serde_json::from_str(&out).unwrap();
    let kernel = v["machine"]["gemm_kernel"].as_str().unwrap();
    assert!(
        ["avx512f", "fma", "neon", "scalar"].contains(&kernel),
        "{kernel}"
    );
    assert!(v["machine"]["threads"].as_u64().unwrap() >= 1);
    let figures = v["figures"].as_array().unwrap();
    assert!(figures.len() >= 4, "{figures:?}");
    for f in figures {
        assert!(!f["name"].as_str().unwrap().is_empty(), "{f}");
        assert!(f["value"].as_f64().unwrap() > 0.0, "{f}");
        assert!(!f["unit"].as_str().unwrap().is_empty(), "{f}");
    }
    let text = ok(&quick);
    let first = text.lines().next().unwrap();
    assert!(
        first.starts_with("machine: ") && first.contains(&format!("gemm {kernel} kernels")),
        "{first}"
    );
}
