//! Diagnostic: a policy's first actions beside the expert operator's in the same states.
//! `cargo run --release -p valuerl-policy --example diag -- RUN_DIR [STEPS]`
#![allow(clippy::unwrap_used, clippy::expect_used)]
use valuerl_core::{Agent, Env, OperatorProfile};
use valuerl_policy::{Policy, PolicyAgent};
use valuerl_sim::chip::{ChipConfig, ChipEnv, ChipOperator};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let steps: usize = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(80);
    let mut agent = PolicyAgent::new(Policy::load(&dir).unwrap());
    let mut env = ChipEnv::new(ChipConfig {
        render: false,
        ..ChipConfig::default()
    });
    let mut op = ChipOperator::new(OperatorProfile::Expert);
    let (mut obs, mut info) = env.reset(7);
    Agent::<ChipEnv>::reset(&mut agent, 1);
    Agent::<ChipEnv>::reset(&mut op, 1);
    for t in 0..steps {
        let a = Agent::<ChipEnv>::act(&mut agent, &env, &obs, &info)
            .unwrap()
            .actions[0]
            .clone();
        let e = op
            .act(&env, &obs, &info)
            .map(|c| c.actions[0].clone())
            .unwrap_or_default();
        if t % 4 == 0 {
            println!(
                "t={t:3} stage={} state={:?}\n      env={:?}\n      policy={:?}\n      expert={:?}",
                info.stage,
                obs.state
                    .iter()
                    .map(|v| (v * 10.0).round() / 10.0)
                    .collect::<Vec<_>>(),
                obs.environment_state
                    .iter()
                    .map(|v| (v * 10.0).round() / 10.0)
                    .collect::<Vec<_>>(),
                a.iter()
                    .map(|v| (v * 100.0).round() / 100.0)
                    .collect::<Vec<_>>(),
                e.iter()
                    .map(|v| (v * 100.0).round() / 100.0)
                    .collect::<Vec<_>>()
            );
        }
        let r = env.step(&a);
        obs = r.obs;
        info = r.info;
    }
}
