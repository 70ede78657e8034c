//! Diagnostic rollouts of a trained chip-insertion policy: per episode, where it failed and
//! the world state at each release / block event (the privileged state a policy does not
//! see). `cargo run --release --example chip_diag -- <policy-dir> [episodes] [seed] [trace]`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use valuerl_core::rng::episode_seeds;
use valuerl_core::runner::{rollout, RolloutMeta};
use valuerl_core::{ActionChunk, Agent, Observation, StepInfo};
use valuerl_policy::policy::{Policy, PolicyAgent};
use valuerl_sim::chip::{ChipConfig, ChipEnv, ChipWorld};

struct Logger {
    inner: PolicyAgent,
    prev: Option<ChipWorld>,
    events: Vec<String>,
    trace: bool,
    t: usize,
}

fn fmt(w: &ChipWorld) -> String {
    let s = w.slot();
    format!(
        "st{} ee=({:.1},{:.1},{:.1}) yaw={:.2} tilt={:.2} grip={:.2} pcb_fix=({:.2},{:.2}) pcb_yaw={:.2} pcbH={} M={} chip_slot=({:.2},{:.2}) chipz_rim={:.2} ctilt={:.2} chipH={} blk={:?}",
        w.stage(),
        w.ee[0], w.ee[1], w.ee[2], w.yaw, w.tilt, w.grip,
        w.pcb[0] - 80.0, w.pcb[1], w.pcb_yaw, w.pcb_held() as u8, w.pcb_mounted() as u8,
        w.chip[0] - s[0], w.chip[1] - s[1], w.chip_bottom() - w.rim_z(), w.chip_tilt,
        w.chip_held() as u8, w.blocked()
    )
}

impl Agent<ChipEnv> for Logger {
    fn reset(&mut self, seed: u64) {
        Agent::<ChipEnv>::reset(&mut self.inner, seed);
        self.prev = None;
        self.events.clear();
        self.t = 0;
    }
    fn act(&mut self, env: &ChipEnv, obs: &Observation, info: &StepInfo) -> Option<ActionChunk> {
        let w = env.world().clone();
        if let Some(p) = &self.prev {
            let ev = if p.pcb_held() && !w.pcb_held() {
                Some("pcb-release")
            } else if !p.pcb_held() && w.pcb_held() {
                Some("pcb-grasp")
            } else if p.chip_held() && !w.chip_held() {
                Some("chip-release")
            } else if !p.chip_held() && w.chip_held() {
                Some("chip-grasp")
            } else if p.blocked().is_none() && w.blocked().is_some() {
                Some("blocked")
            } else {
                None
            };
            if let Some(ev) = ev {
                self.events.push(format!("  t={} {ev}: {}", self.t, fmt(p)));
            }
        }
        if self.trace {
            println!("t={} {}", self.t, fmt(&w));
        }
        self.prev = Some(w);
        let c = self.inner.act(env, obs, info);
        if let Some(c) = &c {
            if self.trace {
                for a in &c.actions {
                    println!("    a={a:.2?}");
                }
            }
            self.t += c.actions.len();
        }
        c
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let n: usize = args.get(2).map_or(30, |s| s.parse().unwrap());
    let seed: u64 = args.get(3).map_or(1, |s| s.parse().unwrap());
    let trace: Option<usize> = args.get(4).map(|s| s.parse().unwrap());
    let policy = Policy::load(&dir).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut wins = 0;
    for i in 0..n {
        let seeds = episode_seeds(seed, "chip-insertion", i as u64);
        let meta = RolloutMeta {
            episode_index: i,
            operator: Some("policy".into()),
            seeds,
        };
        let mut env = ChipEnv::new(ChipConfig {
            render: false,
            ..ChipConfig::default()
        });
        let mut agent = Logger {
            inner: PolicyAgent::new(policy.clone()),
            prev: None,
            events: Vec::new(),
            trace: trace == Some(i),
            t: 0,
        };
        let ep = pool.install(|| rollout(&mut env, &mut agent, meta));
        let stage = ep.frames.iter().map(|f| f.stage).max().unwrap_or(0);
        wins += usize::from(ep.meta.success);
        println!(
            "ep {i}: success={} max_stage={stage} len={} final: {}",
            ep.meta.success,
            ep.frames.len(),
            fmt(env.world())
        );
        for e in &agent.events {
            println!("{e}");
        }
    }
    println!("success {wins}/{n}");
}
