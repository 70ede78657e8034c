//! Online rollouts with human intervention (paper §3.3): the deployed policy acts in the
//! simulated task, the scripted human intervener takes over when it errs or is stuck, and
//! every rollout is written to a per-round LeRobot v3.0 dataset with `human_intervention`
//! per frame, the executed `action`, the policy's own proposal `action.policy`, success and
//! the episode metadata.
//!
//! Rollout `i` of round `r` is a pure function of the run seed, `r`, `i` and the deployed
//! policy, so a round interrupted during collection is collected again identically: nothing
//! is duplicated (the dataset appears only when complete, by rename) and nothing is lost.

use crate::agent::OnlinePolicy;
use crate::error::OnlineError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use valuerl_core::rng::episode_seeds;
use valuerl_core::runner::{run_indexed, RolloutMeta};
use valuerl_core::{Episode, Observation, OperatorProfile};
use valuerl_data::{add_frame_columns, encode_episode, ColumnValues, Dataset, DatasetWriter};
use valuerl_sim::{rollout_intervened, InterveneParams, Intervened, SimOptions, Task};

/// Name of the per-frame column holding the policy's own action (equal to `action` where the
/// policy acted; where the human acted, what the policy would have done in that state).
pub const POLICY_ACTION: &str = "action.policy";

/// How rollouts are collected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// Rollouts per round (paper: 500 on the real robot).
    pub rollouts: usize,
    /// Skill of the scripted human who intervenes: `average` by default, whose corrections
    /// contain hesitation and careless attempts, as people's do (the paper attributes DAgger's
    /// collapse to the suboptimal behaviour in human corrections, section 4.3); `expert` for
    /// nearly ideal corrections, `novice` for worse ones.
    pub human: OperatorProfile,
    /// When the human takes over and hands back.
    pub intervene: InterveneParams,
    /// Worker threads (0 = all cores); results do not depend on it.
    pub threads: usize,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            rollouts: 20,
            human: OperatorProfile::Average,
            intervene: InterveneParams::default(),
            threads: 0,
        }
    }
}

/// What a round's collection produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectSummary {
    /// Rollouts written.
    pub rollouts: usize,
    /// Successful rollouts (with the human's help).
    pub successes: usize,
    /// Frames written.
    pub frames: usize,
    /// Frames the human chose.
    pub intervention_frames: usize,
    /// Rollouts in which the human took over at least once.
    pub rollouts_with_intervention: usize,
    /// Frames the human chose whose action was flawed: a hesitation pause or part of a
    /// careless attempt (`valuerl_core::Agent::suboptimal`).
    #[serde(default)]
    pub suboptimal_intervention_frames: usize,
}

impl CollectSummary {
    /// The share of the human's frames that were flawed (`None` without human frames).
    pub fn suboptimal_share(&self) -> Option<f64> {
        (self.intervention_frames > 0)
            .then(|| self.suboptimal_intervention_frames as f64 / self.intervention_frames as f64)
    }
}

/// The stream name of round `round`'s rollouts (distinct from evaluation layouts).
fn stream(task: Task, round: usize) -> String {
    format!("{}/online-round-{round}", task.name())
}

/// Collect round `round`'s rollouts of `policy` into the dataset at `out` (replacing any
/// partial one). Camera views are always rendered, so the rollouts are datasets of the same
/// format as the offline demonstrations (the value estimator reads them). `on_done` is
/// called once per finished rollout (progress).
pub fn collect(
    policy: &OnlinePolicy,
    task: Task,
    cfg: &CollectConfig,
    seed: u64,
    round: usize,
    out: &Path,
    on_done: &(dyn Fn(bool) + Sync),
) -> Result<CollectSummary, OnlineError> {
    if cfg.rollouts == 0 {
        return Err(OnlineError::config(
            "collect.rollouts",
            "must be at least 1",
        ));
    }
    let uses_images = policy.base.meta().config.model.use_images;
    let opts = SimOptions {
        image_size: if uses_images {
            policy.base.meta().config.model.vit.image_size as u32
        } else {
            SimOptions::default().image_size
        },
        render: true,
        actuation_noise: None,
    };
    let spec = valuerl_sim::task::spec(task, &opts);
    let name = stream(task, round);
    let run = |i: usize| -> Result<(Episode, Vec<Vec<f32>>, usize), OnlineError> {
        let seeds = episode_seeds(seed, &name, i as u64);
        let meta = RolloutMeta {
            episode_index: i,
            operator: Some("policy".into()),
            seeds,
        };
        let Intervened {
            episode: ep,
            policy: mut p,
            suboptimal_frames,
        } = rollout_intervened(task, &opts, meta, policy.clone(), cfg.human, cfg.intervene);
        if let Some(e) = &p.last_error {
            return Err(OnlineError::Rollout {
                index: i,
                message: e.clone(),
            });
        }
        // The policy's own action: the executed one where it acted, its proposal in the
        // same state where the human acted.
        let mut proposals = Vec::with_capacity(ep.frames.len());
        for f in &ep.frames {
            if f.intervention {
                let obs = Observation {
                    state: f.state.clone(),
                    environment_state: f.environment_state.clone(),
                    images: f.images.clone(),
                };
                let (chunk, _) = p.chunk(&obs, &spec.instruction)?;
                let first = chunk
                    .into_iter()
                    .next()
                    .ok_or_else(|| OnlineError::Rollout {
                        index: i,
                        message: "the policy produced an empty chunk".into(),
                    })?;
                proposals.push(first);
            } else {
                proposals.push(f.action.clone());
            }
        }
        Ok((ep, proposals, suboptimal_frames))
    };
    let results = run_indexed(cfg.rollouts, cfg.threads, run, |r| {
        on_done(r.as_ref().is_ok_and(|(ep, _, _)| ep.meta.success))
    });
    let mut summary = CollectSummary {
        rollouts: 0,
        successes: 0,
        frames: 0,
        intervention_frames: 0,
        rollouts_with_intervention: 0,
        suboptimal_intervention_frames: 0,
    };
    let mut w = DatasetWriter::create(out, &spec, true)?;
    let mut proposals = BTreeMap::new();
    for r in results {
        let (ep, prop, suboptimal) = r?;
        summary.suboptimal_intervention_frames += suboptimal;
        summary.rollouts += 1;
        summary.successes += usize::from(ep.meta.success);
        summary.frames += ep.frames.len();
        summary.intervention_frames += ep.meta.intervention_frames;
        summary.rollouts_with_intervention += usize::from(ep.meta.intervention_frames > 0);
        proposals.insert(ep.meta.episode_index, prop);
        w.append(&encode_episode(ep)?)?;
    }
    let root = w.finish()?.root;
    let ds = Dataset::open(&root)?;
    add_frame_columns(
        &ds,
        &[(
            POLICY_ACTION.to_string(),
            ColumnValues::F32Vec {
                dim: spec.action_dim(),
                values: proposals,
            },
        )],
    )?;
    Ok(summary)
}
