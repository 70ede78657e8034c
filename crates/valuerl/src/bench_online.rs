//! Stage-4 throughput: online rollout collection with the scripted intervener (rollouts/s and
//! frames/s, rendered, written as a LeRobot dataset) and residual-adapter training
//! (samples/s, the frozen base's context and one-step chunk included) for a base policy of
//! the `low-dim` preset with seeded untrained weights (cost does not depend on their values).

use anyhow::Result;
use std::collections::BTreeMap;
use std::time::Instant;
use valuerl_data::{add_frame_columns, ColumnValues, Dataset};
use valuerl_online::{
    collect, train_adapter, AdapterConfig, AdapterData, AdapterTrainConfig, CollectConfig, Control,
    OnlinePolicy,
};
use valuerl_policy::data::load;
use valuerl_policy::Variant;
use valuerl_sim::Task;

/// Rows `(name, value, unit)`.
pub fn run(rollouts: usize, adapter_steps: u64) -> Result<Vec<(String, f64, &'static str)>> {
    let base = crate::bench_policy::random_policy("low-dim")?;
    let policy = OnlinePolicy::new(base.clone(), None);
    let tmp = tempfile::tempdir()?;
    let ds = tmp.path().join("rollouts");
    let cfg = CollectConfig {
        rollouts,
        ..CollectConfig::default()
    };
    let threads = rayon::current_num_threads();
    let t0 = Instant::now();
    let s = collect(&policy, Task::ChipInsertion, &cfg, 0, 1, &ds, &|_| {})?;
    let secs = t0.elapsed().as_secs_f64();
    // Alternate High / Low labels so both D_on+ and D_on- are present.
    let d = Dataset::open(&ds)?;
    let labels: BTreeMap<usize, Vec<i64>> = d
        .episodes
        .iter()
        .map(|m| {
            (
                m.episode_index,
                (0..m.length).map(|t| 2 * ((t / 20) % 2) as i64).collect(),
            )
        })
        .collect();
    add_frame_columns(&d, &[("quality".to_string(), ColumnValues::I64(labels))])?;
    let mut offcfg = base.meta().config.clone();
    offcfg.variant = Variant::Bc;
    let offline = load(std::slice::from_ref(&ds), &mut offcfg)?;
    let mut oncfg = base.meta().config.clone();
    oncfg.quality_column = "quality".into();
    let online = load(std::slice::from_ref(&ds), &mut oncfg)?;
    let data = AdapterData::join(offline, online)?;
    let tr = AdapterTrainConfig {
        steps: adapter_steps,
        checkpoint_every: adapter_steps.max(1),
        ..AdapterTrainConfig::default()
    };
    let acfg = AdapterConfig::default();
    let t1 = Instant::now();
    train_adapter(
        &base,
        &data,
        &acfg,
        &valuerl_online::AdapterLossConfig::default(),
        &tr,
        &tmp.path().join("adapter"),
        false,
        None,
        &mut |_, _| Control::Continue,
    )?;
    let tsecs = t1.elapsed().as_secs_f64();
    Ok(vec![
        (
            format!("online collection (low-dim base, rendered, {threads} threads), rollouts/s"),
            s.rollouts as f64 / secs,
            "/s",
        ),
        (
            format!("online collection (low-dim base, rendered, {threads} threads), frames/s"),
            s.frames as f64 / secs,
            "/s",
        ),
        (
            "online collection: human-chosen frames (untrained base)".into(),
            s.intervention_frames as f64 / s.frames.max(1) as f64 * 100.0,
            "%",
        ),
        (
            format!(
                "adapter training (default adapter on low-dim base, batch {}), samples/s",
                tr.batch_size
            ),
            (adapter_steps as f64 * tr.batch_size as f64) / tsecs,
            "/s",
        ),
    ])
}
