//! Integration tests of the online stage: one short round of each kind (value-guided adapter
//! and DAgger) on a small generated chip-insertion dataset produces rollouts with
//! interventions, a trained adapter and an evaluation; an interrupted round resumes without
//! duplicating or losing rollouts; the base policy's weights are untouched.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use std::path::{Path, PathBuf};
use valuerl_data::{encode_episode, Dataset, DatasetWriter};
use valuerl_online::{
    run_online, Control, OnlineConfig, OnlineInputs, OnlineVariant, RunEvent, POLICY_ACTION,
};
use valuerl_policy::data::load;
use valuerl_policy::{train, PolicyConfig, Variant};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};
use valuerl_value::ValueConfig;

/// `n` rendered chip demonstrations (mixed operators) at `dir`.
fn dataset(dir: &Path, n: usize) -> PathBuf {
    let opts = SimOptions::default();
    let spec = valuerl_sim::task::spec(Task::ChipInsertion, &opts);
    let mix: OperatorMix = "expert=0.5,novice=0.5".parse().unwrap();
    let mut w = DatasetWriter::create(dir, &spec, false).unwrap();
    for i in 0..n {
        let ep = demonstration(Task::ChipInsertion, &opts, 11, i, &mix, None);
        w.append(&encode_episode(ep).unwrap()).unwrap();
    }
    w.finish().unwrap().root
}

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    inputs: OnlineInputs,
}

/// The deployed weights of a policy run directory, every member's in order for an ensemble
/// (the `tiny` preset's three networks).
fn policy_weights(dir: &std::path::Path) -> Vec<u8> {
    let p = valuerl_policy::Policy::load(dir).unwrap();
    let files: Vec<std::path::PathBuf> = if p.members() > 1 {
        (0..p.members())
            .map(|m| valuerl_policy::train::member_dir(dir, m).join("model.safetensors"))
            .collect()
    } else {
        vec![dir.join("model.safetensors")]
    };
    files
        .iter()
        .flat_map(|f| std::fs::read(f).unwrap())
        .collect()
}

/// A tiny BC base policy (the `tiny` preset's ensemble) and a tiny value estimator trained
/// for a few steps on 6 episodes.
fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_path_buf();
    let ds = dataset(&root.join("offline"), 6);
    let mut pcfg = PolicyConfig::preset("tiny").unwrap();
    pcfg.variant = Variant::Bc;
    pcfg.train.steps = 30;
    pcfg.train.checkpoint_every = 30;
    let data = load(std::slice::from_ref(&ds), &mut pcfg).unwrap();
    let policy = root.join("policy");
    train(&pcfg, &data, &policy, false, &mut |_| {
        valuerl_policy::Control::Continue
    })
    .unwrap();
    let mut vcfg = ValueConfig::preset("tiny").unwrap();
    vcfg.train.steps = 20;
    vcfg.train.val_every = 20;
    vcfg.train.checkpoint_every = 20;
    vcfg.target.t_max = 600.0;
    vcfg.target.c_fail = 300.0;
    vcfg.model.cameras = vec!["scene".into(), "closeup".into()];
    valuerl_value::data::resolve_cameras(&mut vcfg, &Dataset::open(&ds).unwrap()).unwrap();
    let vdata = valuerl_value::data::load_dataset(&ds, &vcfg).unwrap();
    let value = root.join("value");
    valuerl_value::train::train(&vcfg, &[vdata], &[1.0], &value, false, &mut |_| {
        valuerl_value::train::Control::Continue
    })
    .unwrap();
    Fixture {
        _tmp: tmp,
        root,
        inputs: OnlineInputs {
            policy,
            value: Some(value),
            offline: vec![ds],
            base_eval: None,
        },
    }
}

fn small(variant: OnlineVariant) -> OnlineConfig {
    let mut c = OnlineConfig {
        variant,
        rounds: 1,
        eval_episodes: 3,
        value_steps: 10,
        dagger_steps: 10,
        ..OnlineConfig::default()
    };
    c.collect.rollouts = 3;
    c.collect.threads = 2;
    // Intervene quickly so that three short rollouts hold human frames.
    c.collect.intervene.stuck_steps = 10;
    c.train.steps = 12;
    c.train.batch_size = 8;
    c.train.checkpoint_every = 5;
    c.train.log_every = 4;
    c.adapter = valuerl_online::AdapterConfig::preset("tiny").unwrap();
    c
}

fn files_under(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let mut entries: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn one_value_guided_round_trains_an_adapter_evaluates_and_resumes_exactly() {
    let f = fixture();
    let cfg = small(OnlineVariant::OnlineStrict);
    let base_before = policy_weights(&f.inputs.policy);

    // Uninterrupted.
    let full = f.root.join("full");
    let s = run_online(&cfg, &f.inputs, &full, &mut |_| Control::Continue, &|| {})
        .unwrap()
        .expect("finished");
    assert_eq!(s.rounds.len(), 2, "round 0 (base) and round 1");
    let r1 = &s.rounds[1];
    let c = r1.collected.as_ref().unwrap();
    assert_eq!(c.rollouts, 3);
    assert!(c.intervention_frames > 0, "the human intervened: {c:?}");
    // The default human is an average operator: some of its corrections are flawed.
    assert_eq!(cfg.collect.human, valuerl_core::OperatorProfile::Average);
    assert!(c.suboptimal_intervention_frames <= c.intervention_frames);
    assert!(c.suboptimal_share().is_some());
    assert!(r1.online_high_fraction.is_some());
    assert_eq!(r1.episodes, 3);
    assert!(full.join("round-1/adapter/model.safetensors").exists());
    assert!(full.join("round-1/eval.json").exists());

    // The rollouts are a LeRobot dataset with interventions, executed and policy actions.
    let ds = Dataset::open(&full.join("round-1/rollouts")).unwrap();
    assert_eq!(ds.len(), 3);
    for name in [
        "human_intervention",
        "action",
        POLICY_ACTION,
        "value",
        "quality",
    ] {
        assert!(ds.info.feature(name).is_some(), "missing {name}");
    }
    let mut human = 0;
    for m in &ds.episodes {
        let ep = ds.episode(m.episode_index, false).unwrap();
        let prop = ds.frame_column_vec(m.episode_index, POLICY_ACTION).unwrap();
        assert_eq!(prop.len(), ep.frames.len());
        for (f, p) in ep.frames.iter().zip(&prop) {
            if f.intervention {
                human += 1;
            } else {
                assert_eq!(
                    &f.action, p,
                    "where the policy acted its action was executed"
                );
            }
        }
    }
    assert_eq!(human, c.intervention_frames);
    // Only the adapter trained: the base policy's file is unchanged.
    assert_eq!(policy_weights(&f.inputs.policy), base_before);

    // Interrupted twice (after collection, then mid-adapter training), then resumed.
    let part = f.root.join("part");
    let mut seen_adapter_ticks = 0;
    let mut in_adapter = false;
    let out = run_online(
        &cfg,
        &f.inputs,
        &part,
        &mut |e| match e {
            RunEvent::Done {
                unit: "collect", ..
            } => Control::Stop,
            _ => Control::Continue,
        },
        &|| {},
    )
    .unwrap();
    assert!(out.is_none(), "stopped after collection");
    let out = run_online(
        &cfg,
        &f.inputs,
        &part,
        &mut |e| {
            match e {
                RunEvent::Start {
                    unit: "adapter", ..
                } => in_adapter = true,
                RunEvent::Tick if in_adapter => {
                    seen_adapter_ticks += 1;
                    if seen_adapter_ticks == 7 {
                        return Control::Stop;
                    }
                }
                _ => {}
            }
            Control::Continue
        },
        &|| {},
    )
    .unwrap();
    assert!(out.is_none(), "stopped mid-adapter");
    assert!(part.join("round-1/adapter/checkpoint/state.json").exists());
    let resumed = run_online(&cfg, &f.inputs, &part, &mut |_| Control::Continue, &|| {})
        .unwrap()
        .expect("finished");
    assert_eq!(
        resumed, s,
        "resumed run has the uninterrupted run's results"
    );
    let a = files_under(&full.join("round-1/rollouts"));
    let b = files_under(&part.join("round-1/rollouts"));
    assert_eq!(
        a, b,
        "rollout datasets are byte-identical (none duplicated or lost)"
    );
    assert_eq!(
        std::fs::read(full.join("round-1/adapter/model.safetensors")).unwrap(),
        std::fs::read(part.join("round-1/adapter/model.safetensors")).unwrap(),
        "resumed adapter training gives the same weights"
    );

    // Another configuration in the same directory is refused, naming online.json.
    let mut other = cfg.clone();
    other.seed = 5;
    let err = run_online(&other, &f.inputs, &full, &mut |_| Control::Continue, &|| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("online.json"), "{err}");
}

#[test]
fn one_dagger_round_retrains_the_policy() {
    let f = fixture();
    let cfg = small(OnlineVariant::Dagger);
    let mut inputs = f.inputs.clone();
    inputs.value = None;
    let out = f.root.join("dagger");
    let s = run_online(&cfg, &inputs, &out, &mut |_| Control::Continue, &|| {})
        .unwrap()
        .expect("finished");
    assert_eq!(s.rounds.len(), 2);
    assert!(out.join("round-1/policy/policy.json").exists());
    assert!(!out.join("round-1/adapter").exists());
    assert_ne!(
        policy_weights(&out.join("round-1/policy")),
        policy_weights(&inputs.policy),
        "DAgger retrained the policy"
    );
    // The offline evaluation of the base policy with the run's settings (what `valuerl run`
    // passes) is round 0 as the run evaluates it, field for field but the subject.
    let ecfg = valuerl_policy::EvalConfig {
        task: cfg.task,
        episodes: cfg.eval_episodes,
        seed: cfg.eval_seed,
        threads: 2,
        ..valuerl_policy::EvalConfig::default()
    };
    let subject = valuerl_policy::EvalSubject::Policy(inputs.policy.clone());
    let (mut offline, _) = valuerl_policy::evaluate(&subject, &ecfg, &|_| {}).unwrap();
    let own: valuerl_policy::EvalReport =
        serde_json::from_slice(&std::fs::read(out.join("round-0/eval.json")).unwrap()).unwrap();
    offline.subject = own.subject.clone();
    assert_eq!(offline, own);
    let given = f.root.join("base-eval.json");
    std::fs::write(&given, serde_json::to_vec(&offline).unwrap()).unwrap();
    let mut with = inputs.clone();
    with.base_eval = Some(given.clone());
    let reused = f.root.join("dagger-reused");
    let s2 = run_online(&cfg, &with, &reused, &mut |_| Control::Continue, &|| {})
        .unwrap()
        .expect("finished");
    assert_eq!(
        s2, s,
        "the same run, round 0 taken from the given evaluation"
    );
    // An evaluation with other settings is refused, naming the file and the field.
    offline.episodes += 1;
    std::fs::write(&given, serde_json::to_vec(&offline).unwrap()).unwrap();
    let err = run_online(
        &cfg,
        &with,
        &f.root.join("y"),
        &mut |_| Control::Continue,
        &|| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("base-eval.json") && err.contains("episodes"),
        "{err}"
    );

    // Value-guided variants need a value estimator.
    let err = run_online(
        &small(OnlineVariant::OnlineSoft),
        &inputs,
        &f.root.join("x"),
        &mut |_| Control::Continue,
        &|| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("value"), "{err}");
}
