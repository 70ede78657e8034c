//! How well a trained chip-insertion policy's first action fits the demonstrations, per action
//! dimension and per phase (diagnostic): R^2 and regression slope of the one-step prediction
//! against the recorded action on every `k`-th frame. Phases come from the object state:
//! carrying the PCB, holding the chip more than 5 mm from the slot (coarse) or within it
//! (fine), everything else. A good fit here with failures in closed loop points at drift into
//! states the demonstrations never show (what DART-style perturbed demonstrations address).
//! `cargo run --release --example policy_fit -- <policy-dir> <dataset> [k]`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use valuerl_core::Observation;
use valuerl_policy::policy::Policy;
use valuerl_sim::chip::ENV_STATE_NAMES;

fn idx(name: &str) -> usize {
    ENV_STATE_NAMES.iter().position(|n| *n == name).unwrap()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut policy = Policy::load(std::path::Path::new(&args[1])).unwrap();
    let root = std::path::PathBuf::from(&args[2]);
    let k: usize = args.get(3).map_or(5, |s| s.parse().unwrap());
    let mut cfg = policy.meta().config.clone();
    let data = valuerl_policy::data::load(&[root], &mut cfg).unwrap();
    policy.reset(0);
    let (pcb_held, pcb_mounted, chip_held) =
        (idx("pcb_held"), idx("pcb_mounted"), idx("chip_held"));
    let (to_slot_x, to_slot_y) = (idx("chip_to_slot_x_mm"), idx("chip_to_slot_y_mm"));
    // Per phase and action dimension: (predictions, recorded actions).
    let phases = ["carry-pcb", "chip-coarse", "chip-fine", "other"];
    let mut acc: Vec<Vec<(Vec<f64>, Vec<f64>)>> = vec![vec![(vec![], vec![]); 6]; 4];
    for ep in &data.episodes {
        for t in (0..ep.action.len()).step_by(k) {
            let e = &ep.environment_state[t];
            let obs = Observation {
                state: ep.state[t].clone(),
                environment_state: e.clone(),
                images: Vec::new(),
            };
            let chunk = policy
                .predict_action_chunk(&obs, &ep.meta.instruction)
                .unwrap();
            let ph = if e[pcb_held] > 0.5 && e[pcb_mounted] < 0.5 {
                0
            } else if e[chip_held] > 0.5 && e[pcb_mounted] > 0.5 {
                if e[to_slot_x].abs() < 5.0 && e[to_slot_y].abs() < 5.0 {
                    2
                } else {
                    1
                }
            } else {
                3
            };
            for d in 0..6 {
                acc[ph][d].0.push(f64::from(chunk[0][d]));
                acc[ph][d].1.push(f64::from(ep.action[t][d]));
            }
        }
    }
    for (p, name) in phases.iter().enumerate() {
        let r2: Vec<String> = (0..6)
            .map(|d| {
                let (pr, ta) = &acc[p][d];
                let n = ta.len().max(1) as f64;
                let mean = ta.iter().sum::<f64>() / n;
                let ss_tot: f64 = ta.iter().map(|v| (v - mean).powi(2)).sum();
                let ss_res: f64 = pr.iter().zip(ta).map(|(a, b)| (a - b).powi(2)).sum();
                let pm = pr.iter().sum::<f64>() / n;
                let cov: f64 = pr.iter().zip(ta).map(|(a, b)| (a - pm) * (b - mean)).sum();
                format!(
                    "{:.2}/{:.2}",
                    1.0 - ss_res / ss_tot.max(1e-12),
                    cov / ss_tot.max(1e-12)
                )
            })
            .collect();
        println!(
            "{name:12} n={:6} R2/slope per dim {:?}",
            acc[p][0].0.len(),
            r2
        );
    }
}
