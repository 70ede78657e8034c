//! Integration tests of the simulated tasks and scripted operators.

use valuerl_core::rng::episode_seeds;
use valuerl_core::runner::{rollout, RolloutMeta};
use valuerl_core::OperatorProfile;
use valuerl_sim::chip::{ChipConfig, ChipEnv, ChipOperator};

fn chip_stats(profile: OperatorProfile, n: usize) -> (usize, f64, usize) {
    let cfg = ChipConfig {
        render: false,
        ..ChipConfig::default()
    };
    let mut env = ChipEnv::new(cfg);
    let mut op = ChipOperator::new(profile);
    let mut succ = 0;
    let mut len = 0;
    let mut errs = 0;
    for i in 0..n {
        let seeds = episode_seeds(1, "chip-insertion", i as u64);
        let ep = rollout(
            &mut env,
            &mut op,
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
        if std::env::var("VALUERL_DEBUG").is_ok() && !ep.meta.success {
            eprintln!(
                "ep {i} failed len {} stage {:?} errs {:?}",
                ep.meta.length,
                ep.frames.last().map(|f| f.stage),
                ep.meta.error_segments
            );
        }
    }
    (succ, len as f64 / n as f64, errs)
}

#[test]
fn chip_profiles_success_rates() {
    let (se, le, ee) = chip_stats(OperatorProfile::Expert, 200);
    let (sa, la, ea) = chip_stats(OperatorProfile::Average, 200);
    let (sn, ln, en) = chip_stats(OperatorProfile::Novice, 200);
    eprintln!("expert {se}/200 len {le:.0} errs {ee}; average {sa} len {la:.0} errs {ea}; novice {sn} len {ln:.0} errs {en}");
    assert!(se >= 198, "expert succeeded in {se}/200");
    assert!(sn <= 180, "novice succeeded in {sn}/200");
}

fn block_stats(profile: OperatorProfile, n: usize) -> (usize, f64, usize) {
    use valuerl_sim::block::{BlockConfig, BlockEnv, BlockOperator};
    let mut env = BlockEnv::new(BlockConfig {
        render: false,
        ..BlockConfig::default()
    });
    let mut op = BlockOperator::new(profile);
    let (mut succ, mut len, mut errs) = (0, 0, 0);
    for i in 0..n {
        let seeds = episode_seeds(1, "block-disassembly", i as u64);
        let ep = rollout(
            &mut env,
            &mut op,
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
        if std::env::var("VALUERL_DEBUG").is_ok() && !ep.meta.success {
            eprintln!(
                "block ep {i} failed len {} stage {:?} errs {:?}",
                ep.meta.length,
                ep.frames.last().map(|f| f.stage),
                ep.meta.error_segments
            );
        }
    }
    (succ, len as f64 / n as f64, errs)
}

#[test]
fn block_profiles_success_rates() {
    let (se, le, ee) = block_stats(OperatorProfile::Expert, 200);
    let (sa, la, ea) = block_stats(OperatorProfile::Average, 200);
    let (sn, ln, en) = block_stats(OperatorProfile::Novice, 200);
    eprintln!("block expert {se}/200 len {le:.0} errs {ee}; average {sa} len {la:.0} errs {ea}; novice {sn} len {ln:.0} errs {en}");
    assert!(se >= 198, "expert succeeded in {se}/200");
    assert!(sn <= 180, "novice succeeded in {sn}/200");
}
