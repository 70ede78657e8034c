//! Print the world state of one scripted episode step by step (debugging aid).
use valuerl_core::{rng::episode_seeds, Agent, Env, OperatorProfile};
use valuerl_sim::chip::{ChipConfig, ChipEnv, ChipOperator};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ep: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let from: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut env = ChipEnv::new(ChipConfig {
        render: false,
        ..Default::default()
    });
    let prof: OperatorProfile = args
        .get(3)
        .map(|s| s.parse().unwrap())
        .unwrap_or(OperatorProfile::Expert);
    let mut op = ChipOperator::new(prof);
    let s = episode_seeds(1, "chip-insertion", ep);
    let (mut obs, mut info) = env.reset(s.layout);
    op.reset(s.operator);
    for t in 0..600 {
        let Some(c) = op.act(&env, &obs, &info) else {
            println!("gave up");
            break;
        };
        let r = env.step(&c.actions[0]);
        let w = env.world();
        if t >= from && t < from + 40 {
            println!("{t} a={:?} ee={:?} tilt={:.2} grip={:.2} chip={:?} ctilt={:.2} stage={} blocked={:?} err={}", c.actions[0].iter().map(|v| (v*100.0).round()/100.0).collect::<Vec<_>>(), w.ee, w.tilt, w.grip, w.chip, w.chip_tilt, w.stage(), w.blocked(), w.in_error());
        }
        obs = r.obs;
        info = r.info;
        if r.terminated || r.truncated {
            println!("end {t} success {}", info.success);
            break;
        }
    }
}
