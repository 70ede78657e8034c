//! Print the world state of one scripted block-disassembly episode (debugging aid).
use valuerl_core::{rng::episode_seeds, Agent, Env, OperatorProfile};
use valuerl_sim::block::{BlockConfig, BlockEnv, BlockOperator};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ep: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let from: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let prof: OperatorProfile = args
        .get(3)
        .and_then(|s| s.parse().ok())
        .unwrap_or(OperatorProfile::Expert);
    let mut env = BlockEnv::new(BlockConfig {
        render: false,
        ..Default::default()
    });
    let mut op = BlockOperator::new(prof);
    let s = episode_seeds(1, "block-disassembly", ep);
    let (mut obs, mut info) = env.reset(s.layout);
    op.reset(s.operator);
    println!(
        "stacks {:?} homes {:?} plates {:?}",
        env.world().stacks,
        env.world().homes,
        env.world().plates
    );
    for t in 0..1500 {
        let Some(c) = op.act(&env, &obs, &info) else {
            println!("gave up");
            break;
        };
        let r = env.step(&c.actions[0]);
        let w = env.world();
        if t >= from && t < from + 40 {
            println!(
                "{t} a={:?} L={:?} {:.2} {:?} R={:?} {:.2} {:?} stage={} err={} groups={:?}",
                c.actions[0]
                    .iter()
                    .map(|v| (v * 10.0).round() / 10.0)
                    .collect::<Vec<_>>(),
                w.arms[0].pos.map(|v| v.round()),
                w.arms[0].grip,
                w.arms[0].held,
                w.arms[1].pos.map(|v| v.round()),
                w.arms[1].grip,
                w.arms[1].held,
                w.stage(),
                w.in_error(),
                w.groups
                    .iter()
                    .map(|g| (g.blocks.clone(), g.base.map(|v| v.round())))
                    .collect::<Vec<_>>()
            );
        }
        obs = r.obs;
        info = r.info;
        if r.terminated || r.truncated {
            println!("end {t} success {}", info.success);
            break;
        }
    }
}
