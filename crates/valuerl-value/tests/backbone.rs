//! Pretrained backbones (issue 3): a tiny random checkpoint with the upstream SigLIP /
//! PaliGemma key names, the tower frozen and bit-identical after training, the feature cache
//! (a warm run never runs the tower and gives the same weights as a run without a cache),
//! and errors naming a missing or mismatched key.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use valuerl_data::{encode_episode, Dataset, DatasetWriter};
use valuerl_nn::checkpoint::{read_tensors, write_tensors};
use valuerl_nn::{Device, Tensor, VitConfig};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};
use valuerl_value::backbone::{tensor_bits, write_test_checkpoint, TestLayout};
use valuerl_value::config::ValueConfig;
use valuerl_value::data::{load_dataset, resolve_cameras, Sample};
use valuerl_value::features::CacheStats;
use valuerl_value::model::{soft_cross_entropy, Inputs};
use valuerl_value::train::{build, load_model, predict, train, Control, Event};
use valuerl_value::{Backbone, Pretrained};

fn dataset(dir: &Path, n: usize, seed: u64) -> PathBuf {
    let opts = SimOptions::default();
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &opts);
    let mix: OperatorMix = "expert=0.5,novice=0.5".parse().unwrap();
    let mut w = DatasetWriter::create(dir, &spec, false).unwrap();
    for i in 0..n {
        let ep = demonstration(Task::ChipInsertion, &opts, seed, i, &mix, None);
        w.append(&encode_episode(ep).unwrap()).unwrap();
    }
    w.finish().unwrap().root
}

/// A tower narrower than the model (24 vs 32, so `vision_proj` is a real projection) with a
/// smaller input than the dataset's frames (32 vs 64 px, so frames are resized).
fn tower() -> VitConfig {
    VitConfig {
        image_size: 32,
        patch: 8,
        dim: 24,
        depth: 1,
        heads: 2,
        mlp_ratio: 2.0,
        ..VitConfig::default()
    }
}

fn cfg(ds: &Dataset, backbone: Backbone) -> ValueConfig {
    let mut cfg = ValueConfig::preset("tiny").unwrap();
    cfg.target.t_max = 1000.0;
    cfg.target.c_fail = 500.0;
    cfg.model.cameras = vec!["scene".into(), "closeup".into()];
    cfg.model.backbone = backbone;
    cfg.train.steps = 4;
    cfg.train.batch_size = 4;
    cfg.train.warmup_steps = 1;
    cfg.train.val_every = 4;
    cfg.train.checkpoint_every = 2;
    cfg.train.val_fraction = 0.25;
    cfg.train.val_frames_per_episode = 4;
    resolve_cameras(&mut cfg, ds).unwrap();
    cfg
}

fn siglip(ckpt: &Path, cache_dir: Option<PathBuf>, cache: bool) -> Backbone {
    let mut p = Pretrained::new(ckpt);
    p.cache = cache;
    p.cache_dir = cache_dir;
    p.encode_batch = 16;
    Backbone::Siglip(p)
}

fn go(_: &Event) -> Control {
    Control::Continue
}

/// The store's `vision.*` tower equals the upstream file's `vision_model.*` tensors bit for
/// bit (the conv patch weight compared in its linear form).
fn assert_tower_is_upstream(store: &valuerl_nn::ParamStore, ckpt: &Path) {
    let (upstream, _) = read_tensors(ckpt).unwrap();
    let mut n = 0;
    for (key, t) in &upstream {
        let Some(rest) = key.strip_prefix("vision_model.") else {
            continue;
        };
        if rest.starts_with("head.") {
            continue;
        }
        let name = format!("vision.{rest}");
        let var = store.get(&name).unwrap_or_else(|| panic!("{name}"));
        assert_eq!(
            tensor_bits(var.as_tensor()).unwrap(),
            tensor_bits(t).unwrap(),
            "{name}"
        );
        assert!(store.is_frozen(&name), "{name}");
        n += 1;
    }
    // 3 embedding tensors, 16 per layer, 2 for post_layernorm.
    assert_eq!(n, 3 + 16 + 2);
}

#[test]
fn siglip_tower_is_frozen_and_its_features_are_cached() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 4, 3);
    let ds = Dataset::open(&root).unwrap();
    let ckpt =
        write_test_checkpoint(&dir.path().join("siglip"), TestLayout::Siglip, &tower(), 7).unwrap();
    let cache = dir.path().join("cache");
    let c = cfg(&ds, siglip(&ckpt, Some(cache.clone()), true));
    let data = vec![load_dataset(&root, &c).unwrap()];
    let frames: u64 = data[0].episodes.iter().map(|e| e.views.len() as u64).sum();
    let streams = 2 * data[0].episodes.len() as u64;

    // Cold cache: every stream computed once, nothing else runs the tower.
    let a = dir.path().join("a");
    let oa = train(&c, &data, &[1.0], &a, false, &mut go).unwrap();
    assert!(oa.finished);
    assert_eq!(
        oa.features,
        Some(CacheStats {
            hits: 0,
            misses: streams,
            frames_encoded: 2 * frames,
        })
    );
    let fp_dirs: Vec<_> = std::fs::read_dir(&cache).unwrap().collect();
    assert_eq!(fp_dirs.len(), 1);
    let fp_dir = fp_dirs[0].as_ref().unwrap().path();
    assert!(fp_dir.join("tower.json").exists());
    let files = std::fs::read_dir(&fp_dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "safetensors")
        })
        .count();
    assert_eq!(files as u64, streams);

    // The run's weights hold only the trainable part; the tower is the upstream one,
    // bit for bit, and frozen; the head moved away from its initialisation.
    let (saved, _) = read_tensors(&a.join("model.safetensors")).unwrap();
    assert!(saved.iter().all(|(n, _)| !n.starts_with("vision.")));
    assert!(saved.iter().any(|(n, _)| n == "vision_proj.weight"));
    let (model, store, _) = load_model(&a, &Device::Cpu).unwrap();
    assert_tower_is_upstream(&store, &ckpt);
    let (_, fresh) = build(&c, &Device::Cpu).unwrap();
    for name in [
        "head.out.weight",
        "vision_proj.weight",
        "text.final_layer_norm.bias",
    ] {
        assert_ne!(
            tensor_bits(store.get(name).unwrap().as_tensor()).unwrap(),
            tensor_bits(fresh.get(name).unwrap().as_tensor()).unwrap(),
            "{name} did not train"
        );
    }
    assert!(store
        .named_trainable()
        .iter()
        .all(|(n, _)| !n.starts_with("vision.")));

    // Warm cache: the tower never runs, and the weights are the same.
    let b = dir.path().join("b");
    let ob = train(&c, &data, &[1.0], &b, false, &mut go).unwrap();
    assert_eq!(
        ob.features,
        Some(CacheStats {
            hits: streams,
            misses: 0,
            frames_encoded: 0,
        })
    );
    let weights = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
    assert_eq!(weights(&a), weights(&b));

    // No cache at all: features computed in memory, same weights, nothing written.
    let nc = cfg(&ds, siglip(&ckpt, None, false));
    let cc = dir.path().join("c");
    let oc = train(&nc, &data, &[1.0], &cc, false, &mut go).unwrap();
    assert_eq!(oc.features.unwrap().frames_encoded, 2 * frames);
    assert!(!cc.join("feature_cache").exists());
    assert_eq!(weights(&a), weights(&cc));

    // Interrupted after the first checkpoint and resumed: the same weights (warm cache).
    let r = dir.path().join("r");
    let mut stop = |e: &Event| match e {
        Event::Step { step: 2, .. } => Control::Stop,
        _ => Control::Continue,
    };
    assert!(
        !train(&c, &data, &[1.0], &r, false, &mut stop)
            .unwrap()
            .finished
    );
    assert!(
        train(&c, &data, &[1.0], &r, true, &mut go)
            .unwrap()
            .finished
    );
    assert_eq!(weights(&a), weights(&r));

    // Scoring and annotation read the cache too.
    let samples: Vec<Sample> = (0..3)
        .map(|t| Sample {
            dataset: 0,
            episode: 0,
            frame: t * 7,
        })
        .collect();
    let before = model.frozen().unwrap().stats();
    let v = predict(&model, &data, &samples, &c, &Device::Cpu).unwrap();
    assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
    let after = model.frozen().unwrap().stats();
    assert_eq!(after.frames_encoded, before.frames_encoded);
    assert_eq!(after.hits, before.hits + 2);
    let (model, _, c2) = load_model(&b, &Device::Cpu).unwrap();
    let s = valuerl_value::annotate::annotate_dataset(
        &model,
        &c2,
        &root,
        Default::default(),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(s.episodes, 4);
    assert_eq!(model.frozen().unwrap().stats().frames_encoded, 0);
    assert_eq!(model.frozen().unwrap().stats().hits, streams);

    // A changed checkpoint is refused by the trained run.
    write_test_checkpoint(&dir.path().join("siglip"), TestLayout::Siglip, &tower(), 8).unwrap();
    let msg = load_model(&a, &Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("backbone_fingerprint"), "{msg}");
}

/// Rewrite `src` into `dst` with `edit` applied to its tensor list.
fn rewrite(src: &Path, dst: &Path, edit: impl Fn(&mut Vec<(String, Tensor)>)) {
    let (mut t, _) = read_tensors(src).unwrap();
    edit(&mut t);
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    write_tensors(dst, &t, HashMap::new()).unwrap();
    let cj = src.with_file_name("config.json");
    std::fs::copy(&cj, dst.with_file_name("config.json")).unwrap();
}

fn build_err(ds: &Dataset, b: Backbone) -> String {
    build(&cfg(ds, b), &Device::Cpu).unwrap_err().to_string()
}

#[test]
fn missing_or_mismatched_tower_keys_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 1, 5);
    let ds = Dataset::open(&root).unwrap();
    let ckpt =
        write_test_checkpoint(&dir.path().join("ok"), TestLayout::Siglip, &tower(), 1).unwrap();
    let sig = |p: &Path| siglip(p, None, false);

    let gone = "vision_model.encoder.layers.0.self_attn.k_proj.bias";
    let missing = dir.path().join("missing/model.safetensors");
    rewrite(&ckpt, &missing, |t| t.retain(|(n, _)| n != gone));
    let msg = build_err(&ds, sig(&missing));
    assert!(
        msg.contains(gone) && msg.contains("missing/model.safetensors"),
        "{msg}"
    );

    let key = "vision_model.encoder.layers.0.mlp.fc2.weight";
    let wrong = dir.path().join("wrong/model.safetensors");
    rewrite(&ckpt, &wrong, |t| {
        for (n, x) in t.iter_mut() {
            if n == key {
                *x = x.narrow(1, 0, 47).unwrap();
            }
        }
    });
    let msg = build_err(&ds, sig(&wrong));
    assert!(
        msg.contains(key)
            && msg.contains("wrong/model.safetensors")
            && msg.contains("[24, 48]")
            && msg.contains("[24, 47]"),
        "{msg}"
    );

    // The PaliGemma prefix on a SigLIP file names the key it looked for.
    let msg = build_err(&ds, Backbone::Paligemma(Pretrained::new(&ckpt)));
    assert!(
        msg.contains("vision_tower.vision_model.embeddings.patch_embedding.weight"),
        "{msg}"
    );
    // ... and a PaliGemma file loads under it.
    let pg =
        write_test_checkpoint(&dir.path().join("pg"), TestLayout::Paligemma, &tower(), 2).unwrap();
    let (model, store) = build(
        &cfg(&ds, Backbone::Paligemma(Pretrained::new(&pg))),
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(model.frozen().unwrap().tower.vit, tower());
    assert!(store.is_frozen("vision.encoder.layers.0.mlp.fc1.weight"));

    // Without a config.json the head count must be given.
    let bare = dir.path().join("bare/model.safetensors");
    rewrite(&ckpt, &bare, |_| {});
    std::fs::remove_file(bare.with_file_name("config.json")).unwrap();
    let msg = build_err(&ds, sig(&bare));
    assert!(msg.contains("model.backbone.heads"), "{msg}");
    let mut p = Pretrained::new(&bare);
    p.heads = Some(2);
    let (model, _) = build(&cfg(&ds, Backbone::Siglip(p)), &Device::Cpu).unwrap();
    assert_eq!(
        model.frozen().unwrap().tower.heads_from,
        "model.backbone.heads"
    );

    // A config.json that disagrees with the tensors is named.
    std::fs::write(
        bare.with_file_name("config.json"),
        r#"{"vision_config": {"hidden_size": 768, "num_attention_heads": 2}}"#,
    )
    .unwrap();
    let msg = build_err(&ds, sig(&bare));
    assert!(
        msg.contains("vision_config.hidden_size") && msg.contains("config.json"),
        "{msg}"
    );

    // An absent checkpoint names the file.
    let msg = build_err(&ds, sig(&dir.path().join("nowhere/model.safetensors")));
    assert!(msg.contains("nowhere/model.safetensors"), "{msg}");
}

#[test]
fn frozen_model_trains_the_head_from_pixels_or_features() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(&dir.path().join("ds"), 1, 9);
    let ds = Dataset::open(&root).unwrap();
    let ckpt =
        write_test_checkpoint(&dir.path().join("ok"), TestLayout::Siglip, &tower(), 3).unwrap();
    let mut c = cfg(&ds, siglip(&ckpt, None, false));
    c.model.history = valuerl_value::HistoryMode::Stack(2);
    let data = vec![load_dataset(&root, &c).unwrap()];
    let (model, store) = build(&c, &Device::Cpu).unwrap();
    let samples: Vec<Sample> = [0, 5, 20]
        .iter()
        .map(|&t| Sample {
            dataset: 0,
            episode: 0,
            frame: t,
        })
        .collect();
    let tok = |t: &[&str]| model.tokenize(t);
    let (px, targets, _) =
        valuerl_value::data::batch(&data, &samples, &c, &tok, &Device::Cpu).unwrap();
    let ft = valuerl_value::features::FeatureTable::compute(&model, &data, None).unwrap();
    let (fx, _, _) =
        valuerl_value::data::batch_with(&data, Some(&ft), &samples, &c, &tok, &Device::Cpu)
            .unwrap();
    assert_eq!(fx.images.dims(), &[3, 2, 16, 24]);
    assert_eq!(fx.history.as_ref().unwrap().dims(), &[3, 2, 16, 24]);
    let lp: Vec<Vec<f32>> = model.forward(&px).unwrap().to_vec2().unwrap();
    let lf = model.forward(&fx).unwrap();
    for (a, b) in lp.iter().zip(lf.to_vec2::<f32>().unwrap()) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }
    // Every trainable parameter gets a gradient from features; the tower is not trainable.
    let grads = soft_cross_entropy(&lf, &targets)
        .unwrap()
        .backward()
        .unwrap();
    let trainable = store.named_trainable();
    assert!(!trainable.is_empty());
    for (name, var) in &trainable {
        assert!(!name.starts_with("vision."), "{name}");
        let g = grads.get(var.as_tensor());
        let s = g.map_or(0.0, |g| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        });
        assert!(
            s > 0.0 || name.ends_with("k_proj.bias"),
            "{name} has no gradient"
        );
    }
    // Features given to a from-scratch model are refused.
    let scratch = cfg(&ds, Backbone::Scratch);
    let (sm, _) = build(&scratch, &Device::Cpu).unwrap();
    let x = Inputs {
        text_ids: fx.text_ids.clone(),
        text_mask: fx.text_mask.clone(),
        images: fx.images.clone(),
        history: None,
        state: None,
    };
    let msg = sm.forward(&x).unwrap_err().to_string();
    assert!(msg.contains("model.backbone"), "{msg}");
}
