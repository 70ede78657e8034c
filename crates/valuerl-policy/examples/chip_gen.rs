//! Write `n` chip-insertion demonstrations with a synthetic `quality` column (High on expert
//! episodes, Low on novice ones, Medium otherwise; the policy tests' helper) for policy
//! experiments. `cargo run --release --example chip_gen -- <out> <n> <mix> <seed> [render]`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use valuerl_data::{add_frame_columns, encode_episode, ColumnValues, Dataset, DatasetWriter};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(&args[1]);
    let n: usize = args[2].parse().unwrap();
    let mix: OperatorMix = args[3].parse().unwrap();
    let seed: u64 = args[4].parse().unwrap();
    let render = args.get(5).is_some_and(|s| s == "render");
    // `CHIP_GEN_ACTUATION_NOISE`: DART-style perturbed demonstrations (as `--actuation-noise`).
    let actuation_noise = std::env::var("CHIP_GEN_ACTUATION_NOISE")
        .ok()
        .map(|s| s.parse().unwrap());
    let opts = SimOptions {
        render,
        actuation_noise,
        ..SimOptions::default()
    };
    let task = Task::ChipInsertion;
    let mut spec = valuerl_sim::task::spec(task, &opts);
    if !render {
        spec.cameras.clear();
    }
    let mut w = DatasetWriter::create(&out, &spec, true).unwrap();
    let mut ok = 0;
    for i in 0..n {
        let ep = demonstration(task, &opts, seed, i, &mix, None);
        ok += usize::from(ep.meta.success);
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
    println!("{n} episodes, {ok} successful, at {}", root.display());
}
