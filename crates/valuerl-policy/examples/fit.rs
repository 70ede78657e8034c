//! Diagnostic: a policy's first action on recorded frames of a dataset episode (teacher
//! forcing) beside the recorded action.
//! `cargo run --release -p valuerl-policy --example fit -- RUN_DIR DATASET [EPISODE]`
#![allow(clippy::unwrap_used, clippy::expect_used)]
use valuerl_core::Observation;
use valuerl_policy::Policy;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut p = Policy::load(std::path::Path::new(&args[1])).unwrap();
    let ds = valuerl_data::Dataset::open(std::path::Path::new(&args[2])).unwrap();
    let e: usize = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(0);
    let ep = ds.episode(e, false).unwrap();
    let mut err = [0f64; 6];
    for (t, f) in ep.frames.iter().enumerate() {
        let obs = Observation {
            state: f.state.clone(),
            environment_state: f.environment_state.clone(),
            images: vec![],
        };
        p.reset(t as u64);
        let a = p.predict_action_chunk(&obs, &ep.meta.instruction).unwrap()[0].clone();
        for d in 0..6 {
            err[d] += f64::from((a[d] - f.action[d]).powi(2));
        }
        if t % 6 == 0 && t < 120 {
            println!(
                "t={t:3} policy={:?}\n      data  ={:?}",
                a.iter()
                    .map(|v| (v * 100.0).round() / 100.0)
                    .collect::<Vec<_>>(),
                f.action
                    .iter()
                    .map(|v| (v * 100.0).round() / 100.0)
                    .collect::<Vec<_>>()
            );
        }
    }
    let n = ep.frames.len() as f64;
    println!(
        "rmse per dim: {:?}",
        err.iter().map(|s| (s / n).sqrt()).collect::<Vec<_>>()
    );
}
