//! Integration tests of the policy stage: training on generated data beats random actions,
//! exact resume, quality prompts matter, the measured dropout rate, evaluation determinism
//! and bad input.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use std::path::{Path, PathBuf};
use valuerl_data::{add_frame_columns, encode_episode, ColumnValues, Dataset, DatasetWriter};
use valuerl_policy::data::{draw_samples, load, PolicyData};
use valuerl_policy::train::{initial_policy, prompt_qualities, snapshots, train_from};
use valuerl_policy::{
    evaluate, train, Control, EvalConfig, EvalSubject, Event, PolicyConfig, Quality, Variant,
};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

/// Write `n` demonstrations of `task` to `dir`, with a synthetic `quality` column (High on
/// expert episodes, Low on novice ones, Medium otherwise) so value-guided variants can load it.
fn dataset(dir: &Path, task: Task, n: usize, mix: &str, seed: u64) -> PathBuf {
    dataset_with(dir, task, n, mix, seed, &SimOptions::default())
}

/// [`dataset`] recorded with `opts` (e.g. DART-style perturbed demonstrations).
fn dataset_with(
    dir: &Path,
    task: Task,
    n: usize,
    mix: &str,
    seed: u64,
    opts: &SimOptions,
) -> PathBuf {
    let mut spec = valuerl_sim::task::spec(task, opts);
    if !opts.render {
        spec.cameras.clear();
    }
    let mix: OperatorMix = mix.parse().unwrap();
    let mut w = DatasetWriter::create(dir, &spec, false).unwrap();
    for i in 0..n {
        let ep = demonstration(task, opts, seed, i, &mix, None);
        w.append(&encode_episode(ep).unwrap()).unwrap();
    }
    let root = w.finish().unwrap().root;
    let ds = Dataset::open(&root).unwrap();
    let mut labels = std::collections::BTreeMap::new();
    for e in 0..ds.len() {
        let q: i64 = match ds.episodes[e].operator.as_deref() {
            Some("expert") => 2,
            Some("novice") => 0,
            _ => 1,
        };
        labels.insert(ds.episodes[e].episode_index, vec![q; ds.episodes[e].length]);
    }
    add_frame_columns(&ds, &[("quality".to_string(), ColumnValues::I64(labels))]).unwrap();
    root
}

/// The default study's policy steps (`policy_steps` of configs/quick.toml).
const STUDY_POLICY_STEPS: u64 = 20_000;

/// The default study's 400-episode dataset (seed 0): its mix, DART-style perturbed, unrendered.
fn study_dataset(dir: &Path) -> PathBuf {
    dataset_with(
        dir,
        Task::ChipInsertion,
        400,
        "expert=0.4,average=0.4,novice=0.2",
        0,
        &SimOptions {
            actuation_noise: Some(0.6),
            render: false,
            ..SimOptions::default()
        },
    )
}

/// 200 chip-insertion layouts (seed 1) on 2 threads: the gated tests' evaluation.
fn study_eval() -> EvalConfig {
    EvalConfig {
        task: Task::ChipInsertion,
        episodes: 200,
        seed: 1,
        threads: 2,
        ..EvalConfig::default()
    }
}

/// Train into `out` and stop after step 4, as an interrupted run (checked unfinished).
fn train_until_step_4(cfg: &PolicyConfig, data: &PolicyData, out: &Path) {
    let o = train(cfg, data, out, false, &mut |e: &Event| match e {
        Event::Step { step: 4, .. } => Control::Stop,
        _ => Control::Continue,
    })
    .unwrap();
    assert!(!o.finished);
    assert_eq!(o.steps, 4);
}

fn go(_: &Event) -> Control {
    Control::Continue
}

/// The `tiny` preset with one network (the mechanism tests; the recipe tests use
/// [`tiny_recipe`], the preset's ensemble).
fn tiny(variant: Variant) -> PolicyConfig {
    let mut c = tiny_recipe(variant);
    c.model.members = 1;
    c
}

/// The `tiny` preset as the default study trains it.
fn tiny_recipe(variant: Variant) -> PolicyConfig {
    let mut c = PolicyConfig::preset("tiny").unwrap();
    c.variant = variant;
    c
}

#[test]
fn quality_dropout_rate_matches_the_setting() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        4,
        "expert=1",
        3,
    );
    let mut cfg = tiny(Variant::VgStrict);
    cfg.consistency.quality_dropout = 0.1;
    let data: PolicyData = load(&[root], &mut cfg).unwrap();
    let eps: Vec<usize> = (0..data.episodes.len()).collect();
    let mut rng = valuerl_nn::named_rng(5, "test");
    let samples = draw_samples(&mut rng, &data, &eps, 20_000);
    let q = prompt_qualities(&data, &samples, &cfg, &mut rng);
    // Every label is High (expert episodes), so a Medium prompt can only come from dropout.
    let medium = q.iter().filter(|q| **q == Some(Quality::Medium)).count() as f64;
    let rate = medium / q.len() as f64;
    // Binomial(20000, 0.1): sd = 0.0021, so +-0.01 is about 5 sd.
    assert!((rate - 0.1).abs() < 0.01, "measured dropout rate {rate}");
    // BC gets no prompt at all.
    let mut bc = tiny(Variant::Bc);
    bc.consistency.quality_dropout = 0.1;
    let q = prompt_qualities(&data, &samples, &bc, &mut rng);
    assert!(
        q.iter().all(|q| q.is_some()),
        "labels load for any variant present"
    );
}

#[test]
fn resume_gives_the_same_weights_and_prompts_change_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        6,
        "expert=0.5,novice=0.5",
        4,
    );
    let mut cfg = tiny(Variant::VgStrict);
    cfg.train.steps = 8;
    cfg.train.checkpoint_every = 4;
    cfg.train.val_every = 4;
    // The paper's conditioning, where the prompt shapes the chunk (with `quality_picks_mode`
    // it only moves the mode probabilities, which 8 steps barely separate:
    // `model::tests::quality_picks_mode_conditions_only_the_mode_classifier`).
    cfg.model.quality_picks_mode = false;
    let data = load(&[root], &mut cfg).unwrap();
    let full = dir.path().join("full");
    train(&cfg, &data, &full, false, &mut go).unwrap();
    let part = dir.path().join("part");
    train_until_step_4(&cfg, &data, &part);
    let out = train(&cfg, &data, &part, true, &mut go).unwrap();
    assert!(out.finished && out.steps == 8);
    let a = std::fs::read(full.join("model.safetensors")).unwrap();
    let b = std::fs::read(part.join("model.safetensors")).unwrap();
    assert_eq!(a, b, "resumed weights differ from the uninterrupted run");

    // The quality prompt reaches the action head: High and Low give different chunks from
    // the same noise.
    let mut p = valuerl_policy::Policy::load(&full).unwrap();
    let (mut env, _) = (
        valuerl_sim::chip::ChipEnv::new(valuerl_sim::chip::ChipConfig::default()),
        (),
    );
    let (obs, _) = valuerl_core::Env::reset(&mut env, 1);
    let instr = "Insert the chip into the slot of the PCB.";
    p.quality = Quality::High;
    p.reset(9);
    let high = p.predict_action_chunk(&obs, instr).unwrap();
    p.quality = Quality::Low;
    p.reset(9);
    let low = p.predict_action_chunk(&obs, instr).unwrap();
    p.quality = Quality::High;
    p.reset(9);
    assert_eq!(
        p.predict_action_chunk(&obs, instr).unwrap(),
        high,
        "same seed, same chunk"
    );
    assert_eq!(high.len(), cfg.model.horizon);
    assert_ne!(high, low, "the quality prompt does not change the output");
    // Classifier-free guidance over the quality prompt, in normalised units: w = 0 gives the
    // Medium prompt's chunk, w = 2 extrapolates High away from it (under one action mode,
    // from the same noise: `guidance_extrapolates_along_one_mode` checks the formula).
    let chunk = |p: &mut valuerl_policy::Policy, q: Quality, w: f64| -> Vec<f32> {
        p.quality = q;
        p.guidance = w;
        p.reset(9);
        let c = p.base_output(&obs, instr).unwrap().chunk;
        c.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let (h1, m1) = (
        chunk(&mut p, Quality::High, 1.0),
        chunk(&mut p, Quality::Medium, 1.0),
    );
    assert_eq!(chunk(&mut p, Quality::High, 0.0), m1);
    let h2 = chunk(&mut p, Quality::High, 2.0);
    assert!(h2.iter().all(|g| g.is_finite()));
    assert_ne!(h2, h1);
    assert_ne!(h2, m1);
    p.guidance = 1.0;
    // The cached prompt encoding changes nothing: a fresh policy gives the same chunk.
    let mut fresh = valuerl_policy::Policy::load(&full).unwrap();
    fresh.reset(9);
    assert_eq!(fresh.predict_action_chunk(&obs, instr).unwrap(), high);
    // The gripper command (dimension 5) takes two values in the data, 0 and 1: it is
    // recorded as binary and the policy's gripper outputs are snapped to them.
    let b = &fresh.meta().binary_actions;
    assert_eq!(b.len(), 1, "{b:?}");
    assert_eq!((b[0].dim, b[0].low, b[0].high), (5, 0.0, 1.0));
    assert!(high.iter().all(|a| a[5] == 0.0 || a[5] == 1.0), "{high:?}");
    assert!(
        high.iter().any(|a| a[0] != a[0].round()),
        "continuous dims are not snapped"
    );
}

#[test]
fn bad_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        2,
        "expert=1",
        5,
    );
    let mut cfg = tiny(Variant::VgStrict);
    cfg.quality_column = "no_such_column".into();
    let err = load(std::slice::from_ref(&root), &mut cfg)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no_such_column") && err.contains("valuerl quality label"),
        "{err}"
    );
    let mut cfg = tiny(Variant::Bc);
    cfg.model.use_images = true;
    cfg.model.cameras = vec!["nope".into()];
    let err = load(std::slice::from_ref(&root), &mut cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope"), "{err}");
    let err = load(&[dir.path().join("missing")], &mut tiny(Variant::Bc))
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing"), "{err}");
    // A policy given an observation of the wrong width says so instead of panicking.
    let mut cfg = tiny(Variant::Bc);
    cfg.train.steps = 1;
    let data = load(&[root], &mut cfg).unwrap();
    let run = dir.path().join("run");
    train(&cfg, &data, &run, false, &mut go).unwrap();
    let mut p = valuerl_policy::Policy::load(&run).unwrap();
    let obs = valuerl_core::Observation {
        state: vec![0.0; 3],
        environment_state: vec![],
        images: vec![],
    };
    let err = p.predict_action_chunk(&obs, "x").unwrap_err().to_string();
    assert!(err.contains("state has 3 values"), "{err}");
}

/// Evaluation of a trained policy does not depend on the thread count, and reports every
/// episode with its failure group.
#[test]
fn evaluation_is_deterministic_across_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        4,
        "expert=1",
        8,
    );
    let mut cfg = tiny(Variant::VgStrict);
    cfg.train.steps = 20;
    let data = load(&[root], &mut cfg).unwrap();
    let run = dir.path().join("run");
    train(&cfg, &data, &run, false, &mut go).unwrap();
    let ecfg = EvalConfig {
        task: Task::ChipInsertion,
        episodes: 4,
        seed: 1,
        threads: 2,
        record: 1,
        ..EvalConfig::default()
    };
    let (two, recorded) = evaluate(&EvalSubject::Policy(run.clone()), &ecfg, &|_| {}).unwrap();
    let one = EvalConfig {
        threads: 1,
        ..ecfg.clone()
    };
    let (again, _) = evaluate(&EvalSubject::Policy(run.clone()), &one, &|_| {}).unwrap();
    assert_eq!(again, two, "evaluation depends on the thread count");
    // Three shards evaluated apart, merged, give the same report.
    let mut results = Vec::new();
    for k in (0..3).rev() {
        let shard = valuerl_core::Shard::new(k, 3).unwrap();
        let part = valuerl_policy::evaluate_shard(
            &EvalSubject::Policy(run.clone()),
            &ecfg,
            shard,
            &|_| {},
        )
        .unwrap();
        assert!(part.iter().all(|r| shard.contains(r.index)));
        results.extend(part);
    }
    let subject = EvalSubject::Policy(run.clone()).name();
    let merged =
        valuerl_policy::EvalReport::from_results(&subject, true, &ecfg, results.clone()).unwrap();
    assert_eq!(merged, two, "sharded evaluation differs");
    results.pop();
    results.push(results[0].clone());
    let e = valuerl_policy::EvalReport::from_results(&subject, true, &ecfg, results).unwrap_err();
    assert!(e.to_string().contains("once each"), "{e}");
    assert_eq!(two.per_episode.len(), 4);
    let failures: usize = two.failure_groups.values().sum();
    assert_eq!(failures, 4 - two.successes);
    assert_eq!(recorded.len(), 1);
    assert_eq!(
        recorded[0].frames[0].images.len(),
        3,
        "recorded rollouts carry images"
    );
    let (random, _) = evaluate(&EvalSubject::Random, &ecfg, &|_| {}).unwrap();
    assert_eq!(random.successes, 0, "random actions solved chip insertion");
}

/// Trains the `tiny` BC policy on 200 generated (DART-style perturbed) expert demonstrations
/// and checks that it beats random actions over 30 layouts with the lower end of its 95%
/// interval (issue 5's acceptance test). Slow (89 s in a release build on the 2-core dev
/// machine; observed 9/30, interval 17-48%, against 0/30); run with
/// `VALUERL_POLICY_SUCCESS_TEST=1 cargo test --release -p valuerl-policy --test policy
/// trained_policy`. `VALUERL_POLICY_TEST_STEPS` overrides the 6000 steps,
/// `VALUERL_POLICY_TEST_EPISODES` the 200 demonstrations.
#[test]
fn trained_policy_beats_random_actions() {
    if std::env::var_os("VALUERL_POLICY_SUCCESS_TEST").is_none() {
        eprintln!(
            "trained_policy_beats_random_actions: skipped (set VALUERL_POLICY_SUCCESS_TEST=1)"
        );
        return;
    }
    let env_num = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let dir = tempfile::tempdir().unwrap();
    // DART-style perturbed expert demonstrations (60% tracking error while recording, the
    // evaluation runs the task's own 10%), the quick study's setting: with them, 200 episodes
    // and 6000 steps gave 9/30 on another seed's data; unperturbed, 300 episodes and 4000
    // steps gave 1/30.
    let root = dataset_with(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        env_num("VALUERL_POLICY_TEST_EPISODES", 200),
        "expert=1",
        6,
        &SimOptions {
            actuation_noise: Some(0.6),
            ..SimOptions::default()
        },
    );
    let mut cfg = tiny(Variant::Bc);
    cfg.train.steps = env_num("VALUERL_POLICY_TEST_STEPS", 6000) as u64;
    let data = load(&[root], &mut cfg).unwrap();
    let run = dir.path().join("run");
    train(&cfg, &data, &run, false, &mut go).unwrap();
    let ecfg = EvalConfig {
        task: Task::ChipInsertion,
        episodes: 30,
        seed: 1,
        threads: 2,
        ..EvalConfig::default()
    };
    let (policy, _) = evaluate(&EvalSubject::Policy(run), &ecfg, &|_| {}).unwrap();
    let (random, _) = evaluate(&EvalSubject::Random, &ecfg, &|_| {}).unwrap();
    eprintln!(
        "policy {:.2} {:?} {:?}, random {:.2}",
        policy.success_rate, policy.success_ci95, policy.failure_groups, random.success_rate
    );
    assert!(
        policy.success_ci95.0 > random.success_rate,
        "policy {} (interval {:?}) does not beat random {}",
        policy.success_rate,
        policy.success_ci95,
        random.success_rate
    );
}

/// The paper's mechanism with ideal labels (High on expert episodes, Medium on average, Low
/// on novice ones): on the quick study's mixed data (400 episodes, 40% expert, DART-style
/// perturbed), VG-Strict conditioned on High succeeds more often than BC on the same data,
/// with the two 95% intervals apart. Measured (seed 0, 30000 steps, 200 layouts): VG-Strict
/// 65% [58, 71] vs BC 27% [21, 34]; at 6000 steps both were near 0. On the simulator of
/// 2026-12-22 the same VG-Strict training (through the CLI, same data, labels, steps and
/// layouts) gave 47.5% [40.7, 54.4] (seeds 1 and 2: 4.5%, 27.5%; docs/policy.md); BC was not
/// re-measured. With the `tiny` preset's four action modes (2026-12-23) BC no longer freezes
/// and the test **fails**: BC 76.5% [70.2, 81.8], VG-Strict 73.0% [66.5, 78.7] (322 s): on
/// these data ideal labels no longer beat BC. At the `tiny` preset's peak learning rate of
/// 1e-3 (same day) it fails further apart: BC 81.0% [75.0, 85.8], VG-Strict 68.0% [61.2,
/// 74.1] (317 s). BC on 160 expert episodes alone, the High prompt's ceiling, succeeds 75.0 /
/// 59.5 / 46.5% (seeds 0-2, same layouts, 2026-12-24; docs/policy.md): the assertion asks the
/// expert's behaviour to beat BC on the mixture, which it no longer does. About 5 minutes on 2
/// cores (the two trainings run at once), so gated:
/// `VALUERL_POLICY_QUALITY_TEST=1 cargo test --release -p valuerl-policy --test policy
/// quality_conditioning`.
#[test]
fn quality_conditioning_beats_bc_on_mixed_data() {
    if std::env::var_os("VALUERL_POLICY_QUALITY_TEST").is_none() {
        eprintln!(
            "quality_conditioning_beats_bc_on_mixed_data: skipped (set VALUERL_POLICY_QUALITY_TEST=1)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = study_dataset(&dir.path().join("ds"));
    let ecfg = study_eval();
    // The two trainings at once, each on one thread (as `valuerl run` trains policies).
    let jobs: Vec<valuerl_core::PoolJob<'_, PathBuf>> = [Variant::Bc, Variant::VgStrict]
        .into_iter()
        .map(|v| {
            let root = root.clone();
            let run = dir.path().join(v.name());
            Box::new(move || {
                let mut cfg = tiny_recipe(v);
                cfg.train.steps = 30_000;
                let data = load(&[root], &mut cfg).unwrap();
                train(&cfg, &data, &run, false, &mut go).unwrap();
                run
            }) as valuerl_core::PoolJob<'_, _>
        })
        .collect();
    let runs = valuerl_core::run_on_pools(jobs, 2, 1).unwrap();
    let (bc, _) = evaluate(&EvalSubject::Policy(runs[0].clone()), &ecfg, &|_| {}).unwrap();
    let (vg, _) = evaluate(&EvalSubject::Policy(runs[1].clone()), &ecfg, &|_| {}).unwrap();
    eprintln!(
        "BC {:.3} {:?}, VG-Strict {:.3} {:?}",
        bc.success_rate, bc.success_ci95, vg.success_rate, vg.success_ci95
    );
    assert!(
        vg.success_ci95.0 > bc.success_ci95.1,
        "VG-Strict {} {:?} is not ahead of BC {} {:?}",
        vg.success_rate,
        vg.success_ci95,
        bc.success_rate,
        bc.success_ci95
    );
}

/// Issue 25's bar with ideal labels: VG-Strict on the quick study's mixed data (as in the
/// test above), trained as the default study trains it (the `tiny` preset, 20000 steps, the
/// quality prompt picking the mode), succeeds on at least half of 200 layouts from each of
/// seeds 0, 1 and 2. Measured on a dataset of other layouts (seed 1) at 2b95512's parent:
/// 85.0 / 63.5 / 64.0% (docs/policy.md). This test at 2b363ae (2026-12-24, 2-core AMD EPYC,
/// the whole-block training op's rounding) **fails**, narrowly: 56.0 / 84.5 / 49.5% (488 s).
/// With the `tiny` preset's three-network ensembles (18df99e, 2026-12-24, same machine) it
/// **passes**: 79.5 / 89.5 / 68.0% (about 40 minutes, sharing the 2 cores with other jobs).
/// Three policies of three networks, two at a time on 2 cores (about 25 minutes alone, estimated from the study's training times), so
/// gated: `VALUERL_POLICY_QUALITY_TEST=1 cargo test --release -p valuerl-policy --test policy
/// every_seed`.
#[test]
fn every_seed_of_the_quality_conditioned_recipe_succeeds_half_the_time() {
    if std::env::var_os("VALUERL_POLICY_QUALITY_TEST").is_none() {
        eprintln!(
            "every_seed_of_the_quality_conditioned_recipe_succeeds_half_the_time: skipped (set \
             VALUERL_POLICY_QUALITY_TEST=1)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = study_dataset(&dir.path().join("ds"));
    let seeds = [0u64, 1, 2];
    let jobs: Vec<valuerl_core::PoolJob<'_, PathBuf>> = seeds
        .iter()
        .map(|&seed| {
            let root = root.clone();
            let run = dir.path().join(format!("vg-strict-s{seed}"));
            Box::new(move || {
                let mut cfg = tiny_recipe(Variant::VgStrict);
                cfg.train.steps = STUDY_POLICY_STEPS;
                cfg.train.seed = seed;
                let data = load(&[root], &mut cfg).unwrap();
                train(&cfg, &data, &run, false, &mut go).unwrap();
                run
            }) as valuerl_core::PoolJob<'_, _>
        })
        .collect();
    let runs = valuerl_core::run_on_pools(jobs, 2, 1).unwrap();
    let ecfg = study_eval();
    let rates: Vec<f64> = runs
        .iter()
        .map(|run| {
            let (r, _) = evaluate(&EvalSubject::Policy(run.clone()), &ecfg, &|_| {}).unwrap();
            r.success_rate
        })
        .collect();
    eprintln!("VG-Strict, ideal labels, seeds {seeds:?}: {rates:?}");
    assert!(
        rates.iter().all(|&r| r >= 0.5),
        "VG-Strict seeds {seeds:?} succeed {rates:?}; every one should reach 50%"
    );
}

/// `train_from` the [`initial_policy`] is `train`: the same weights byte for byte, so a
/// perturbed start (the rounding test below) differs from a plain run by the perturbation
/// alone. Also: snapshots are complete policy directories, one per `snapshot_every` steps.
#[test]
fn training_from_the_initial_policy_is_training() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        3,
        "expert=1",
        5,
    );
    let mut cfg = tiny(Variant::Bc);
    cfg.train.steps = 12;
    cfg.train.snapshot_every = 4;
    let data = load(&[root], &mut cfg).unwrap();
    let plain = dir.path().join("plain");
    train(&cfg, &data, &plain, false, &mut go).unwrap();
    let start = initial_policy(&cfg, &data).unwrap();
    let from = dir.path().join("from");
    train_from(&cfg, &data, &from, false, Some(&start), &mut go).unwrap();
    for f in ["model.safetensors", "ema.safetensors"] {
        assert_eq!(
            std::fs::read(plain.join(f)).unwrap(),
            std::fs::read(from.join(f)).unwrap(),
            "{f}"
        );
    }
    let snaps = snapshots(&plain).unwrap();
    assert_eq!(
        snaps.iter().map(|s| s.0).collect::<Vec<_>>(),
        vec![4, 8, 12]
    );
    // The last snapshot holds the final weights and loads as a policy.
    assert_eq!(
        std::fs::read(snaps[2].1.join("model.safetensors")).unwrap(),
        std::fs::read(plain.join("model.safetensors")).unwrap()
    );
    valuerl_policy::Policy::load(&snaps[0].1).unwrap();
}

/// Reproducibility across machines (issue 25): two trainings of the default study's BC
/// recipe on its data that differ only in the last bit of every initial weight (what a CPU
/// with other matmul kernels does to the first step's rounding) succeed at rates inside each
/// other's 95% Wilson intervals on 200 layouts. Outputs are byte-identical only on CPUs that
/// round alike. Measured 2026-12-23 (2-core AMD EPYC, four action modes): at the peak learning
/// rate of 2e-3, 85.0% [79.4, 89.3] and 86.5% [81.1, 90.6], a pass; at the `tiny` preset's
/// 1e-3 it **fails**, narrowly: 79.5% [73.4, 84.5] and 87.5% [82.2, 91.4] (337 s, another job
/// on one core). Two runs of one recipe with the same success probability land outside each
/// other's intervals about one time in six from the evaluation's sampling alone, so one
/// failure does not tell the recipes apart; the one-mode recipe failed it by 33 points (33.0%
/// and 0.0%). Five seeds of the recipe (2026-12-24, docs/policy.md) put about 4.8 points of
/// standard deviation on each run beyond the evaluation's 2.8, so this check passes about one
/// time in two for any perturbation. At 2b363ae (2026-12-24, the whole-block training op's
/// rounding) it **fails**: 92.0% [87.4, 95.0] against 81.5% [75.5, 86.3] (174 s). Not yet run
/// with the `tiny` preset's three-network ensembles (which it now trains, every member's
/// initial weights perturbed: about 10 minutes on 2 cores). Gated:
/// `VALUERL_POLICY_ROUNDING_TEST=1 cargo test --release -p valuerl-policy --test policy
/// float_rounding`.
#[test]
fn float_rounding_moves_success_only_within_the_intervals() {
    if std::env::var_os("VALUERL_POLICY_ROUNDING_TEST").is_none() {
        eprintln!(
            "float_rounding_moves_success_only_within_the_intervals: skipped (set \
             VALUERL_POLICY_ROUNDING_TEST=1)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = study_dataset(&dir.path().join("ds"));
    let mut cfg = tiny_recipe(Variant::Bc);
    cfg.train.steps = STUDY_POLICY_STEPS;
    let data = load(&[root], &mut cfg).unwrap();
    let jobs: Vec<valuerl_core::PoolJob<'_, PathBuf>> = [false, true]
        .into_iter()
        .map(|perturb| {
            let (cfg, data) = (&cfg, &data);
            let run = dir.path().join(if perturb { "perturbed" } else { "plain" });
            Box::new(move || {
                let start = initial_policy(cfg, data).unwrap();
                if perturb {
                    let vars = start.stores().flat_map(|s| s.named_trainable());
                    for (_, var) in vars {
                        let t = var.as_tensor();
                        let bits: Vec<f32> = t
                            .flatten_all()
                            .unwrap()
                            .to_vec1::<f32>()
                            .unwrap()
                            .into_iter()
                            .map(|x| f32::from_bits(x.to_bits() ^ 1))
                            .collect();
                        let next =
                            valuerl_nn::Tensor::from_vec(bits, t.dims(), t.device()).unwrap();
                        var.set(&next).unwrap();
                    }
                }
                train_from(cfg, data, &run, false, Some(&start), &mut go).unwrap();
                run
            }) as valuerl_core::PoolJob<'_, _>
        })
        .collect();
    let runs = valuerl_core::run_on_pools(jobs, 2, 1).unwrap();
    let ecfg = study_eval();
    let (a, _) = evaluate(&EvalSubject::Policy(runs[0].clone()), &ecfg, &|_| {}).unwrap();
    let (b, _) = evaluate(&EvalSubject::Policy(runs[1].clone()), &ecfg, &|_| {}).unwrap();
    eprintln!(
        "plain {:.3} {:?}, last bit flipped {:.3} {:?}",
        a.success_rate, a.success_ci95, b.success_rate, b.success_ci95
    );
    let inside = |x: f64, ci: (f64, f64)| ci.0 <= x && x <= ci.1;
    assert!(
        inside(a.success_rate, b.success_ci95) && inside(b.success_rate, a.success_ci95),
        "plain {} {:?} vs perturbed {} {:?}",
        a.success_rate,
        a.success_ci95,
        b.success_rate,
        b.success_ci95
    );
}

/// With `train.average_decay`, the deployed `model.safetensors` is the weight average (not the
/// student, kept as `online.safetensors`), an interrupted run resumes to the same average, and
/// an unfinished run's policy loads the checkpoint's average.
#[test]
fn the_weight_average_is_deployed_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        4,
        "expert=1",
        6,
    );
    let mut cfg = tiny(Variant::Bc);
    cfg.train.steps = 8;
    cfg.train.checkpoint_every = 4;
    cfg.train.average_decay = 0.9;
    let data = load(&[root], &mut cfg).unwrap();
    let full = dir.path().join("full");
    train(&cfg, &data, &full, false, &mut go).unwrap();
    let model = std::fs::read(full.join("model.safetensors")).unwrap();
    assert_ne!(
        model,
        std::fs::read(full.join("online.safetensors")).unwrap()
    );
    let part = dir.path().join("part");
    train_until_step_4(&cfg, &data, &part);
    assert!(!part.join("model.safetensors").exists());
    assert!(part.join("checkpoint/average.safetensors").exists());
    valuerl_policy::Policy::load(&part).unwrap();
    train(&cfg, &data, &part, true, &mut go).unwrap();
    assert_eq!(
        model,
        std::fs::read(part.join("model.safetensors")).unwrap()
    );
    // The early steps use (1 + s) / (10 + s) below the configured decay.
    assert_eq!(valuerl_policy::train::average_decay_at(0.999, 0), 0.1);
    assert_eq!(valuerl_policy::train::average_decay_at(0.9, 1_000_000), 0.9);
}

/// An ensemble (`model.members`) trains each member as a one-network run of its own seed on
/// the run's validation split: member 0 is the one-network run of the same seed byte for
/// byte, member 1 differs; an ensemble interrupted inside member 1 resumes to the same
/// weights; a fresh start refuses a trained ensemble; every chunk is one member's (both are
/// drawn); fine-tuning from it trains every member from its own weights; a missing member is
/// an error naming it.
#[test]
fn an_ensemble_trains_its_members_and_draws_one_per_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(
        &dir.path().join("ds"),
        Task::ChipInsertion,
        6,
        "expert=0.5,novice=0.5",
        4,
    );
    let mut one = tiny(Variant::Bc);
    one.train.steps = 8;
    one.train.checkpoint_every = 4;
    one.train.seed = 3;
    let mut ens = one.clone();
    ens.model.members = 2;
    let data = load(&[root], &mut ens).unwrap();
    let single = dir.path().join("one");
    train(&one, &data, &single, false, &mut go).unwrap();
    let full = dir.path().join("ens");
    let mut seen = Vec::new();
    let o = train(&ens, &data, &full, false, &mut |e: &Event| {
        if let Event::Member { index, members } = e {
            seen.push((*index, *members));
        }
        Control::Continue
    })
    .unwrap();
    assert!(o.finished && o.steps == 8);
    assert_eq!(seen, vec![(0, 2), (1, 2)]);
    let weights = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
    let m0 = valuerl_policy::train::member_dir(&full, 0);
    let m1 = valuerl_policy::train::member_dir(&full, 1);
    assert_eq!(
        weights(&m0),
        weights(&single),
        "member 0 is the seed's network"
    );
    assert_ne!(weights(&m1), weights(&m0));
    let meta1 = valuerl_policy::policy::PolicyMeta::read(&m1).unwrap();
    assert_eq!(
        meta1.config.train.seed,
        valuerl_policy::train::member_seed(3, 1)
    );
    assert_eq!(meta1.config.train.split_seed, Some(3));
    assert_eq!(meta1.config.model.members, 1);

    // Interrupted in member 1, resumed.
    let part = dir.path().join("part");
    let mut member = 0;
    let o = train(&ens, &data, &part, false, &mut |e: &Event| match e {
        Event::Member { index, .. } => {
            member = *index;
            Control::Continue
        }
        Event::Step { step: 4, .. } if member == 1 => Control::Stop,
        _ => Control::Continue,
    })
    .unwrap();
    assert!(!o.finished);
    let o = train(&ens, &data, &part, true, &mut go).unwrap();
    assert!(o.finished);
    for m in 0..2 {
        let d = |r: &Path| valuerl_policy::train::member_dir(r, m);
        assert_eq!(weights(&d(&part)), weights(&d(&full)), "member {m}");
    }
    let err = train(&ens, &data, &full, false, &mut go).unwrap_err();
    assert!(err.to_string().contains("ens"), "{err}");
    // Neither kind of run resumes into, or clears, the other's directory.
    let err = train(&one, &data, &full, true, &mut go).unwrap_err();
    assert!(err.to_string().contains("an ensemble"), "{err}");
    let err = train(&ens, &data, &single, true, &mut go).unwrap_err();
    assert!(err.to_string().contains("a one-network run"), "{err}");
    assert!(m1.join("model.safetensors").exists());

    // Every chunk is the drawn member's, and both members are drawn.
    let p = valuerl_policy::Policy::load(&full).unwrap();
    assert_eq!(p.members(), 2);
    let (mut env, instr) = (
        valuerl_sim::chip::ChipEnv::new(valuerl_sim::chip::ChipConfig::default()),
        "Insert the chip into the slot of the PCB.",
    );
    let (obs, _) = valuerl_core::Env::reset(&mut env, 1);
    let chunk = |p: &mut valuerl_policy::Policy, seed: u64| {
        p.reset(seed);
        p.predict_action_chunk(&obs, instr).unwrap()
    };
    let mut drawn = [0usize; 2];
    for seed in 0..16 {
        let c = chunk(&mut p.clone(), seed);
        let from: Vec<usize> = (0..2)
            .filter(|&m| chunk(&mut p.member(m).unwrap(), seed) == c)
            .collect();
        assert_eq!(from.len(), 1, "seed {seed}: the chunk is one member's");
        drawn[from[0]] += 1;
    }
    assert!(drawn.iter().all(|&n| n > 0), "members drawn {drawn:?}");

    // Fine-tuning from the ensemble trains every member from its own weights.
    let mut tune = ens.clone();
    tune.train.steps = 2;
    let tuned = dir.path().join("tuned");
    train_from(&tune, &data, &tuned, false, Some(&p), &mut go).unwrap();
    let q = valuerl_policy::Policy::load(&tuned).unwrap();
    assert_eq!(q.members(), 2);
    let err = train_from(
        &tune,
        &data,
        &tuned,
        false,
        Some(&p.member(0).unwrap()),
        &mut go,
    )
    .unwrap_err();
    assert!(err.to_string().contains("members"), "{err}");

    // A member removed.
    std::fs::remove_dir_all(&m1).unwrap();
    let err = valuerl_policy::Policy::load(&full).unwrap_err();
    assert!(err.to_string().contains("members/1"), "{err}");
}
