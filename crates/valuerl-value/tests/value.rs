//! Integration tests of the value stage: training on generated data, exact resume,
//! annotation in place, and bad input.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use std::path::{Path, PathBuf};
use valuerl_data::{encode_episode, Dataset, DatasetWriter};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};
use valuerl_value::config::ValueConfig;
use valuerl_value::data::{load_dataset, resolve_cameras};
use valuerl_value::train::{load_model, predict, train, Control, Event};

/// Write `n` chip-insertion demonstrations (profile mix `mix`) to `dir`.
fn dataset(dir: &Path, n: usize, mix: &str, seed: u64) -> PathBuf {
    let opts = SimOptions::default();
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &opts);
    let mix: OperatorMix = mix.parse().unwrap();
    let mut w = DatasetWriter::create(dir, &spec, false).unwrap();
    for i in 0..n {
        let ep = demonstration(Task::ChipInsertion, &opts, seed, i, &mix, None);
        w.append(&encode_episode(ep).unwrap()).unwrap();
    }
    w.finish().unwrap().root
}

/// The tiny preset with targets scaled to the simulator's episode lengths (a few hundred
/// frames at 10 Hz instead of the paper's thousands at 30 Hz).
fn tiny_cfg(ds: &Dataset) -> ValueConfig {
    let mut cfg = ValueConfig::preset("tiny").unwrap();
    cfg.target.t_max = 1000.0;
    cfg.target.c_fail = 500.0;
    cfg.model.cameras = vec!["scene".into(), "closeup".into()];
    resolve_cameras(&mut cfg, ds).unwrap();
    cfg
}

fn go(_: &Event) -> Control {
    Control::Continue
}

/// Train `cfg` on `root` into `dir/run` and load the run back: the model and its resolved
/// config.
fn train_and_load(
    dir: &Path,
    root: &Path,
    cfg: &ValueConfig,
) -> (valuerl_value::ValueEstimator, ValueConfig) {
    let data = vec![load_dataset(root, cfg).unwrap()];
    let out = dir.join("run");
    train(cfg, &data, &[1.0], &out, false, &mut go).unwrap();
    let (model, _s, cfg) = load_model(&out, &valuerl_nn::Device::Cpu).unwrap();
    (model, cfg)
}

/// Annotate `root` in place with the config's windows.
fn annotate(
    model: &valuerl_value::ValueEstimator,
    cfg: &ValueConfig,
    root: &Path,
) -> valuerl_value::annotate::AnnotateSummary {
    valuerl_value::annotate::annotate_dataset(model, cfg, root, Default::default(), &mut |_, _| {})
        .unwrap()
}

/// Trains the tiny estimator on 40 generated episodes and checks validation VOC > 0.8 on
/// successful episodes, and that failed episodes get lower values than successful ones at
/// the same stage.
#[test]
fn trains_to_a_progress_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        40,
        "expert=0.3,average=0.3,novice=0.4",
        11,
    );
    let ds = Dataset::open(&root).unwrap();
    let mut cfg = tiny_cfg(&ds);
    cfg.train.steps = 1200;
    cfg.train.val_every = 600;
    cfg.train.checkpoint_every = 600;
    cfg.train.val_fraction = 0.25;
    let data = vec![load_dataset(&root, &cfg).unwrap()];
    let out = dir.path().join("run");
    let outcome = train(&cfg, &data, &[1.0], &out, false, &mut go).unwrap();
    assert!(outcome.finished);
    let voc = outcome
        .val
        .as_ref()
        .and_then(|v| v.voc)
        .expect("validation VOC");
    eprintln!("validation VOC {voc:.3}");
    assert!(voc > 0.8, "validation VOC {voc}");
    for f in [
        "config.json",
        "metrics.jsonl",
        "model.safetensors",
        "checkpoint/model.safetensors",
        "checkpoint/optimizer.safetensors",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    let log = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert!(log.lines().any(|l| l.contains("\"val/voc\"")));
    // Failed episodes score lower than successful ones at the same stage (mean over frames of
    // each stage the failed episode reached).
    let (model, _store, cfg) = load_model(&out, &valuerl_nn::Device::Cpu).unwrap();
    let eps = &data[0].episodes;
    let mean_at = |succ: bool, stage: usize| -> Option<f64> {
        let mut samples = Vec::new();
        for (e, ep) in eps.iter().enumerate() {
            if ep.meta.success != succ {
                continue;
            }
            let b = &ep.meta.subgoal_boundaries;
            if stage + 1 >= b.len() {
                continue;
            }
            let mid = (b[stage] + b[stage + 1]) / 2;
            samples.push(valuerl_value::data::Sample {
                dataset: 0,
                episode: e,
                frame: mid,
            });
        }
        if samples.is_empty() {
            return None;
        }
        let v = predict(&model, &data, &samples, &cfg, &valuerl_nn::Device::Cpu).unwrap();
        Some(v.iter().sum::<f64>() / v.len() as f64)
    };
    let mut compared = 0;
    let (mut sum_s, mut sum_f) = (0.0, 0.0);
    for stage in 0..4 {
        if let (Some(s), Some(f)) = (mean_at(true, stage), mean_at(false, stage)) {
            eprintln!("stage {stage}: success {s:.4} failure {f:.4}");
            sum_s += s;
            sum_f += f;
            compared += 1;
        }
    }
    assert!(sum_f < sum_s, "failed episodes ({sum_f}) not below successful ones ({sum_s}) summed over {compared} stages");
    assert!(
        compared >= 1,
        "no stage had both successful and failed episodes"
    );
}

/// A run stopped at step 3 and resumed gives bit-identical weights to an uninterrupted run.
#[test]
fn resume_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 4, "expert=1", 3);
    let ds = Dataset::open(&root).unwrap();
    let mut cfg = tiny_cfg(&ds);
    cfg.train.steps = 6;
    cfg.train.batch_size = 4;
    cfg.train.checkpoint_every = 3;
    cfg.train.val_every = 3;
    cfg.train.log_every = 1;
    let data = vec![load_dataset(&root, &cfg).unwrap()];
    let a = dir.path().join("a");
    train(&cfg, &data, &[1.0], &a, false, &mut go).unwrap();
    let b = dir.path().join("b");
    let mut stop_at_3 = |e: &Event| {
        if matches!(e, Event::Step { step: 3, .. }) {
            Control::Stop
        } else {
            Control::Continue
        }
    };
    let part = train(&cfg, &data, &[1.0], &b, false, &mut stop_at_3).unwrap();
    assert_eq!((part.steps, part.finished), (3, false));
    assert!(!b.join("model.safetensors").exists());
    let rest = train(&cfg, &data, &[1.0], &b, true, &mut go).unwrap();
    assert!(rest.finished);
    let wa = std::fs::read(a.join("model.safetensors")).unwrap();
    let wb = std::fs::read(b.join("model.safetensors")).unwrap();
    assert!(
        wa == wb,
        "resumed weights differ from the uninterrupted run"
    );
    // The log has each step once.
    let log = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .filter(|l| l.contains("loss/value"))
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, vec![1, 2, 3, 4, 5, 6]);
    // A checkpoint round-trips bit-exactly.
    let (_m, store, _c) = load_model(&a, &valuerl_nn::Device::Cpu).unwrap();
    let again = dir.path().join("again.safetensors");
    valuerl_nn::save(&store, &again).unwrap();
    let tensors_a = valuerl_nn::checkpoint::read_tensors(&a.join("model.safetensors"))
        .unwrap()
        .0;
    let tensors_b = valuerl_nn::checkpoint::read_tensors(&again).unwrap().0;
    assert_eq!(tensors_a.len(), tensors_b.len());
    for ((na, ta), (nb, tb)) in tensors_a.iter().zip(&tensors_b) {
        assert_eq!(na, nb);
        let (x, y): (Vec<f32>, Vec<f32>) = (
            ta.flatten_all().unwrap().to_vec1().unwrap(),
            tb.flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{na}"
        );
    }
}

/// Annotation writes `value` and `remaining_time_frames` for every frame, keeps every
/// existing column, and the dataset still reads; history longer than an episode is padded.
#[test]
fn annotate_in_place() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 3, "expert=1", 5);
    let before = Dataset::open(&root).unwrap();
    let mut cfg = tiny_cfg(&before);
    // Frame 0 (always scored) has a 3-frame history reaching before the episode: padded.
    cfg.model.history = valuerl_value::HistoryMode::Stack(3);
    cfg.train.steps = 2;
    cfg.train.batch_size = 2;
    let (model, mut cfg) = train_and_load(dir.path(), &root, &cfg);
    cfg.annotate.every = 25;
    let ep0_before = before.episode(0, true).unwrap();
    let sharded = dir.path().join("sharded");
    valuerl_fs::copy_tree(&root, &sharded).unwrap();
    let s = annotate(&model, &cfg, &root);
    assert_eq!(s.episodes, 3);
    // Two shards predicted apart and merged write the same bytes as one pass.
    let ds = Dataset::open(&sharded).unwrap();
    let wcfg = valuerl_value::annotate::windows_at(&cfg, ds.info.fps, Default::default(), &sharded)
        .unwrap();
    let mut raw = std::collections::BTreeMap::new();
    for k in 0..2 {
        let shard = valuerl_core::Shard::new(k, 2).unwrap();
        let part =
            valuerl_value::annotate::predict_episodes(&model, &wcfg, &ds, shard, &mut |_, _| {})
                .unwrap();
        assert_eq!(part.len(), if k == 0 { 2 } else { 1 });
        raw.extend(part);
    }
    let mut missing = raw.clone();
    missing.remove(&1);
    let e = valuerl_value::annotate::write_annotation(&ds, &wcfg, &missing).unwrap_err();
    assert!(e.to_string().contains("no prediction for episode 1"), "{e}");
    let s2 = valuerl_value::annotate::write_annotation(&ds, &wcfg, &raw).unwrap();
    assert_eq!((s2.frames, s2.scored), (s.frames, s.scored));
    for f in [
        "data/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
    ] {
        assert_eq!(
            std::fs::read(root.join(f)).unwrap(),
            std::fs::read(sharded.join(f)).unwrap(),
            "{f}"
        );
    }
    let after = Dataset::open(&root).unwrap();
    assert!(after.info.features.contains_key("value"));
    assert!(after.info.features.contains_key("remaining_time_frames"));
    for m in &after.episodes {
        let v = after.frame_column_f64(m.episode_index, "value").unwrap();
        let r = after
            .frame_column_f64(m.episode_index, "remaining_time_frames")
            .unwrap();
        assert_eq!(v.len(), m.length);
        assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
        for (vi, ri) in v.iter().zip(&r) {
            assert!(((1.0 - vi) * 1000.0 - ri).abs() < 1e-2);
        }
    }
    // Every existing column survives unchanged.
    assert_eq!(after.episode(0, true).unwrap().frames, ep0_before.frames);
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/stats.json")).unwrap())
            .unwrap();
    assert!(stats.get("value").is_some());
}

/// `value_raw` is the estimator's prediction at every frame, unsmoothed, and `value` is the
/// released code's curve made from it; with `model.state_features` the low-dimensional
/// observation reaches the model (its statistics stored with the run), and a dataset
/// without the feature is refused, naming it.
#[test]
fn value_raw_is_the_prediction_with_state_tokens() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 3, "expert=1", 9);
    let ds = Dataset::open(&root).unwrap();
    let mut cfg = ValueConfig::preset("tiny").unwrap();
    cfg.target.t_max = 1000.0;
    cfg.model.state_features = valuerl_value::config::SIM_STATE_FEATURES
        .iter()
        .map(|s| s.to_string())
        .collect();
    resolve_cameras(&mut cfg, &ds).unwrap();
    assert_eq!(cfg.model.state_norm.len(), 2);
    assert_eq!(cfg.model.state_norm[0].feature, "observation.state");
    // With `state_symlog` the statistics are of the symlog'd values, and plain statistics no
    // longer match the config (so they are resolved again, not silently reused).
    let mut sym = cfg.clone();
    sym.model.state_symlog = true;
    assert!(!sym.model.state_norm_matches());
    let err = sym.model.check_state_norm().unwrap_err().to_string();
    assert!(err.contains("(of symlog)"), "{err}");
    resolve_cameras(&mut sym, &ds).unwrap();
    assert!(sym.model.state_norm.iter().all(|n| n.symlog));
    let (plain, logged) = (&cfg.model.state_norm[0], &sym.model.state_norm[0]);
    assert_ne!(plain.mean, logged.mean);
    let mut a = Vec::new();
    logged.push_normalized(&[12.0], &mut a);
    let want = (valuerl_core::stats::symlog(12.0) - logged.mean[0]) / logged.std[0];
    assert!((a[0] - want).abs() < 1e-6);
    cfg.train.steps = 3;
    cfg.train.batch_size = 2;
    let (model, cfg) = train_and_load(dir.path(), &root, &cfg);
    assert_eq!(
        cfg.model.state_norm.len(),
        2,
        "statistics travel with the run"
    );
    let summary = annotate(&model, &cfg, &root);
    let after = Dataset::open(&root).unwrap();
    let data = vec![load_dataset(&root, &cfg).unwrap()];
    let at10 = valuerl_value::annotate::windows_at(&cfg, 10, Default::default(), &root).unwrap();
    assert_eq!(at10.annotate.every, 3);
    assert_eq!(summary.used, at10.annotate);
    for (e, m) in after.episodes.iter().enumerate() {
        let raw = after
            .frame_column_f64(m.episode_index, "value_raw")
            .unwrap();
        let samples: Vec<_> = (0..m.length)
            .map(|t| valuerl_value::data::Sample {
                dataset: 0,
                episode: e,
                frame: t,
            })
            .collect();
        let p = predict(&model, &data, &samples, &cfg, &valuerl_nn::Device::Cpu).unwrap();
        let p32: Vec<f64> = p.iter().map(|&x| f64::from(x as f32)).collect();
        assert_eq!(raw, p32, "episode {e}");
        let smoothed = valuerl_value::annotate::fill_and_smooth(&p, &at10).unwrap();
        let v = after.frame_column_f64(m.episode_index, "value").unwrap();
        let s32: Vec<f64> = smoothed.iter().map(|&x| f64::from(x as f32)).collect();
        assert_eq!(v, s32, "episode {e}");
    }
    // The state reaches the model: changing it changes the prediction.
    let mut moved = data.clone();
    for row in &mut moved[0].episodes[0].state {
        for x in row.iter_mut() {
            *x += 1.0;
        }
    }
    let s0 = [valuerl_value::data::Sample {
        dataset: 0,
        episode: 0,
        frame: 5,
    }];
    let a = predict(&model, &data, &s0, &cfg, &valuerl_nn::Device::Cpu).unwrap();
    let b = predict(&model, &moved, &s0, &cfg, &valuerl_nn::Device::Cpu).unwrap();
    assert_ne!(a, b);
    // A dataset without the feature is refused, naming it.
    let mut bad = cfg.clone();
    bad.model.state_features = vec!["observation.nope".into()];
    bad.model.state_norm.clear();
    let e = resolve_cameras(&mut bad, &ds).unwrap_err().to_string();
    assert!(e.contains("observation.nope"), "{e}");
}

/// Bad input gives errors naming the problem: an unknown camera, images of the wrong size.
#[test]
fn bad_input_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 1, "expert=1", 1);
    let ds = Dataset::open(&root).unwrap();
    let mut cfg = ValueConfig::preset("tiny").unwrap();
    cfg.model.cameras = vec!["nope".into()];
    let e = resolve_cameras(&mut cfg, &ds).unwrap_err().to_string();
    assert!(e.contains("nope"), "{e}");
    // The lerobot fixture has 16x16 images: the 64 px model refuses them, naming the size.
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../valuerl-data/tests/fixtures/lerobot_v30_images");
    let fds = Dataset::open(&fixture).unwrap();
    let mut cfg = ValueConfig::preset("tiny").unwrap();
    resolve_cameras(&mut cfg, &fds).unwrap();
    // Without a success signal, targets cannot be built: refused, saying how to give one.
    let e = load_dataset(&fixture, &cfg).unwrap_err().to_string();
    assert!(e.contains("--success-column"), "{e}");
    cfg.target.success_column = Some("frame_index".into());
    let e = load_dataset(&fixture, &cfg).unwrap_err().to_string();
    assert!(e.contains("16x16") && e.contains("image_size"), "{e}");
    // Mismatched ratios.
    let mut cfg = tiny_cfg(&ds);
    cfg.train.steps = 1;
    let data = vec![load_dataset(&root, &cfg).unwrap()];
    let e = train(
        &cfg,
        &data,
        &[1.0, 2.0],
        &dir.path().join("r"),
        false,
        &mut go,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("ratios"), "{e}");
    // A frame whose stored image is damaged (its header still whole: loading only reads the
    // header) fails when a batch decodes it, naming the data set, column, episode and frame.
    let mut data = data;
    let view = &mut data[0].episodes[0].views[3][0];
    let n = view.bytes.len();
    for b in &mut view.bytes[40..n - 12] {
        *b ^= 0x5a;
    }
    let samples = [valuerl_value::data::Sample {
        dataset: 0,
        episode: 0,
        frame: 3,
    }];
    let tok = |t: &[&str]| -> Result<_, valuerl_value::ValueError> {
        Ok((
            valuerl_nn::Tensor::zeros(
                (t.len(), 1),
                valuerl_nn::DType::U32,
                &valuerl_nn::Device::Cpu,
            )?,
            valuerl_nn::Tensor::ones(
                (t.len(), 1),
                valuerl_nn::DType::F32,
                &valuerl_nn::Device::Cpu,
            )?,
        ))
    };
    let err = valuerl_value::data::batch(&data, &samples, &cfg, &tok, &valuerl_nn::Device::Cpu)
        .unwrap_err()
        .to_string();
    let cam = &cfg.model.cameras[0];
    assert!(
        err.contains(&format!("observation.images.{cam}"))
            && err.contains("episode 0, frame 3")
            && err.contains("cannot decode image"),
        "{err}"
    );
}

/// A live episode streamed frame by frame gets the values that annotation writes as
/// `value_raw` (a history of two past frames and both state features, so the history
/// window and the state tokens are exercised), within the rounding of a batch of one.
#[test]
fn a_live_episode_gets_the_annotated_values() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 2, "expert=1", 4);
    let ds = Dataset::open(&root).unwrap();
    let mut cfg = tiny_cfg(&ds);
    cfg.model.history = valuerl_value::HistoryMode::Stack(2);
    cfg.model.state_features = valuerl_value::config::SIM_STATE_FEATURES
        .iter()
        .map(|s| s.to_string())
        .collect();
    resolve_cameras(&mut cfg, &ds).unwrap();
    cfg.train.steps = 3;
    cfg.train.batch_size = 2;
    let (model, cfg) = train_and_load(dir.path(), &root, &cfg);
    let data = vec![load_dataset(&root, &cfg).unwrap()];
    let keys: Vec<String> = ds.info.image_keys();
    let cams: Vec<usize> = cfg
        .model
        .cameras
        .iter()
        .map(|c| {
            keys.iter()
                .position(|k| *k == format!("observation.images.{c}"))
                .unwrap()
        })
        .collect();
    let ep = ds.episode(1, true).unwrap();
    let samples: Vec<_> = (0..ep.frames.len())
        .map(|t| valuerl_value::data::Sample {
            dataset: 0,
            episode: 1,
            frame: t,
        })
        .collect();
    let want = predict(&model, &data, &samples, &cfg, &valuerl_nn::Device::Cpu).unwrap();
    let mut live = valuerl_value::live::LiveEpisode::new(&cfg);
    assert!(live.estimate(&model, &cfg, &ep.meta.instruction).is_err());
    for (t, f) in ep.frames.iter().enumerate() {
        let frame = valuerl_value::live::LiveFrame {
            views: cams.iter().map(|&c| f.images[c].rgb.clone()).collect(),
            state: vec![f.state.clone(), f.environment_state.clone()],
        };
        live.push(frame, &cfg).unwrap();
        let got = live.estimate(&model, &cfg, &ep.meta.instruction).unwrap();
        assert!(
            (got.value - want[t]).abs() < 1e-5,
            "frame {t}: live {} vs annotated {}",
            got.value,
            want[t]
        );
        assert!((got.remaining_frames - (1.0 - got.value) * cfg.target.t_max).abs() < 1e-9);
    }
    assert_eq!(live.len(), ep.frames.len());
    // A frame that does not fit the estimator is refused.
    let short = valuerl_value::live::LiveFrame {
        views: vec![vec![0; 3]],
        state: vec![],
    };
    assert!(live.push(short, &cfg).is_err());
}
