//! Integration tests of the simulated tasks and scripted operators: success rates per
//! operator profile over 200 episodes, and consistent ground truth on every episode.

use valuerl_core::rng::episode_seeds;
use valuerl_core::runner::{rollout, RolloutMeta};
use valuerl_core::{Agent, Env, OperatorProfile};
use valuerl_sim::block::{BlockConfig, BlockEnv, BlockOperator};
use valuerl_sim::chip::{ChipConfig, ChipEnv, ChipOperator};

/// Successes, mean length and error segments of `n` episodes of `op` in `env`; every episode's
/// annotations must validate, and a successful episode must end near its last subgoal with one
/// boundary per subgoal reached.
fn stats<E: Env, A: Agent<E>>(env: &mut E, op: &mut A, n: usize) -> (usize, f64, usize) {
    let task = env.spec().task.clone();
    let (mut succ, mut len, mut errs) = (0, 0, 0);
    for i in 0..n {
        let seeds = episode_seeds(1, &task, i as u64);
        let ep = rollout(
            env,
            op,
            RolloutMeta {
                episode_index: i,
                operator: None,
                seeds,
            },
        );
        ep.validate().unwrap();
        succ += ep.meta.success as usize;
        len += ep.meta.length;
        errs += ep.meta.error_segments.len();
        if ep.meta.success {
            // The plan pointer advances one subgoal per step, so each boundary starts the
            // subgoal of its index; after out-of-order progress (both arms placing at once,
            // a block placed before its turn) it may still be catching up when the task
            // completes, by a few subgoals at most.
            let last = ep.frames.last().unwrap().stage;
            let n_sub = ep.meta.stage_names.len();
            assert!(
                last + 4 >= n_sub,
                "{task} episode {i}: ends at stage {last} of {n_sub}"
            );
            assert_eq!(
                ep.meta.subgoal_boundaries.len(),
                last + 1,
                "{task} episode {i}"
            );
        }
        if std::env::var("VALUERL_DEBUG").is_ok() && !ep.meta.success {
            eprintln!(
                "{task} episode {i} failed: length {}, errors {:?}",
                ep.meta.length, ep.meta.error_segments
            );
        }
    }
    (succ, len as f64 / n as f64, errs)
}

#[test]
fn chip_profiles_success_rates() {
    let mut env = ChipEnv::new(ChipConfig {
        render: false,
        ..ChipConfig::default()
    });
    let mut run = |p| stats(&mut env, &mut ChipOperator::new(p), 200);
    let (se, le, ee) = run(OperatorProfile::Expert);
    let (sa, la, ea) = run(OperatorProfile::Average);
    let (sn, ln, en) = run(OperatorProfile::Novice);
    eprintln!("chip expert {se}/200 len {le:.0} errs {ee}; average {sa} len {la:.0} errs {ea}; novice {sn} len {ln:.0} errs {en}");
    assert!(se >= 198, "expert succeeded in {se}/200");
    assert!(sn <= 180, "novice succeeded in {sn}/200");
}

#[test]
fn block_profiles_success_rates() {
    let mut env = BlockEnv::new(BlockConfig {
        render: false,
        ..BlockConfig::default()
    });
    let mut run = |p| stats(&mut env, &mut BlockOperator::new(p), 200);
    let (se, le, ee) = run(OperatorProfile::Expert);
    let (sa, la, ea) = run(OperatorProfile::Average);
    let (sn, ln, en) = run(OperatorProfile::Novice);
    eprintln!("block expert {se}/200 len {le:.0} errs {ee}; average {sa} len {la:.0} errs {ea}; novice {sn} len {ln:.0} errs {en}");
    assert!(se >= 198, "expert succeeded in {se}/200");
    assert!(sn <= 180, "novice succeeded in {sn}/200");
}

/// `SimOptions::actuation_noise` reaches chip insertion's dynamics: `Some(default)` records
/// exactly the default demonstrations, a larger value records the same commands' first step
/// but executes them with a different tracking error, and bad values are rejected.
#[test]
fn demonstration_actuation_noise_override() {
    use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};
    let mix: OperatorMix = "expert=1.0".parse().unwrap();
    let base = SimOptions {
        render: false,
        ..SimOptions::default()
    };
    let same = SimOptions {
        actuation_noise: Some(ChipConfig::default().actuation_noise),
        ..base.clone()
    };
    let perturbed = SimOptions {
        actuation_noise: Some(0.6),
        ..base.clone()
    };
    let a = demonstration(Task::ChipInsertion, &base, 3, 0, &mix, None);
    let b = demonstration(Task::ChipInsertion, &same, 3, 0, &mix, None);
    let c = demonstration(Task::ChipInsertion, &perturbed, 3, 0, &mix, None);
    let states = |e: &valuerl_core::Episode| -> Vec<Vec<f32>> {
        e.frames.iter().map(|f| f.state.clone()).collect()
    };
    assert_eq!(states(&a), states(&b));
    assert_ne!(states(&a), states(&c));
    // The first frame (before any motion) is the same layout.
    assert_eq!(a.frames[0].state, c.frames[0].state);
    for bad in [f32::NAN, -0.1, 3.0] {
        let o = SimOptions {
            actuation_noise: Some(bad),
            ..base.clone()
        };
        assert!(o.validate().is_err(), "{bad} accepted");
    }
    assert!(perturbed.validate().is_ok());
}
