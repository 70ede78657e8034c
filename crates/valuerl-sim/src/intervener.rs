//! The scripted human intervener of online rollouts (paper section 3.3).
//!
//! It watches a policy act. When an error starts, or when the policy makes no progress for
//! [`InterveneParams::stuck_steps`] steps, it takes over after a reaction delay, acts with a
//! scripted operator (whose drift and mistakes make the correction imperfect), and hands back
//! once the next subgoal is reached with no error unresolved. It counts the human frames
//! that were flawed ([`Agent::suboptimal`]: hesitation, careless attempts).

use crate::profile::chance;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use valuerl_core::rng::stream_rng;
use valuerl_core::{ActionChunk, Agent, Env, Observation, StepInfo};

/// When and how the intervener acts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InterveneParams {
    /// Steps without subgoal progress after which the robot counts as stuck.
    pub stuck_steps: usize,
    /// Shortest reaction delay (steps).
    pub reaction_min_steps: usize,
    /// Longest reaction delay (steps).
    pub reaction_max_steps: usize,
    /// Probability of reacting to an error at all (a person sometimes lets the robot retry).
    pub react_to_error: f32,
}

impl Default for InterveneParams {
    fn default() -> Self {
        InterveneParams {
            stuck_steps: 40,
            reaction_min_steps: 3,
            reaction_max_steps: 10,
            react_to_error: 0.9,
        }
    }
}

/// A policy `P` watched by a human `H` who takes over when needed.
#[derive(Debug, Clone)]
pub struct Intervener<P, H> {
    /// The robot's policy.
    pub policy: P,
    /// The scripted human.
    pub human: H,
    params: InterveneParams,
    rng: ChaCha8Rng,
    t: usize,
    best_stage: usize,
    last_progress: usize,
    countdown: Option<usize>,
    takeover_stage: Option<usize>,
    acting: bool,
    was_error: bool,
    interventions: usize,
    suboptimal_frames: usize,
    /// Steps covered by the last returned chunk (time advances by it).
    last_len: usize,
}

impl<P, H> Intervener<P, H> {
    /// Watch `policy` with `human`.
    pub fn new(policy: P, human: H, params: InterveneParams) -> Self {
        Intervener {
            policy,
            human,
            params,
            rng: stream_rng(0),
            t: 0,
            best_stage: 0,
            last_progress: 0,
            countdown: None,
            takeover_stage: None,
            acting: false,
            was_error: false,
            interventions: 0,
            suboptimal_frames: 0,
            last_len: 0,
        }
    }

    /// Number of take-overs in the current episode.
    pub fn interventions(&self) -> usize {
        self.interventions
    }

    /// Frames of the current episode in which the human acted and the action was flawed
    /// (the human acts one frame per call).
    pub fn suboptimal_frames(&self) -> usize {
        self.suboptimal_frames
    }
}

impl<E: Env, P: Agent<E>, H: Agent<E>> Agent<E> for Intervener<P, H> {
    /// `seed` is the episode's intervener stream; the policy and the human derive theirs from it.
    fn reset(&mut self, seed: u64) {
        self.rng = stream_rng(seed);
        let policy_seed: u64 = self.rng.gen();
        let human_seed: u64 = self.rng.gen();
        self.policy.reset(policy_seed);
        self.human.reset(human_seed);
        self.t = 0;
        self.best_stage = 0;
        self.last_progress = 0;
        self.countdown = None;
        self.takeover_stage = None;
        self.acting = false;
        self.was_error = false;
        self.interventions = 0;
        self.suboptimal_frames = 0;
        self.last_len = 0;
    }

    fn act(&mut self, env: &E, obs: &Observation, info: &StepInfo) -> Option<ActionChunk> {
        let elapsed = self.last_len;
        self.t += elapsed;
        if info.stage > self.best_stage {
            self.best_stage = info.stage;
            self.last_progress = self.t;
        }
        if let Some(s0) = self.takeover_stage {
            if info.stage > s0 && !info.in_error {
                // Hand back after the next subgoal.
                self.takeover_stage = None;
                self.last_progress = self.t;
            }
        } else if self.countdown.is_none() {
            let error_started = info.in_error
                && !self.was_error
                && chance(&mut self.rng, self.params.react_to_error);
            let stuck = self.t - self.last_progress > self.params.stuck_steps;
            if error_started || stuck {
                let lo = self.params.reaction_min_steps;
                let hi = self.params.reaction_max_steps.max(lo);
                self.countdown = Some(self.rng.gen_range(lo..=hi));
            }
        }
        self.was_error = info.in_error;
        if let Some(c) = self.countdown {
            if c == 0 {
                self.countdown = None;
                self.takeover_stage = Some(info.stage);
                self.interventions += 1;
            } else {
                self.countdown = Some(c.saturating_sub(elapsed.max(1)));
            }
        }
        if self.takeover_stage.is_some() {
            if let Some(chunk) = self.human.act(env, obs, info) {
                self.acting = true;
                self.last_len = 1;
                self.suboptimal_frames += usize::from(self.human.suboptimal());
                // The human acts one step at a time.
                return Some(ActionChunk {
                    actions: chunk.actions.into_iter().take(1).collect(),
                });
            }
            // The human gives up correcting: hand back.
            self.takeover_stage = None;
            self.last_progress = self.t;
        }
        self.acting = false;
        let chunk = self.policy.act(env, obs, info)?;
        // Keep chunks short enough that a take-over can happen within the reaction delay.
        let actions: Vec<Vec<f32>> = chunk
            .actions
            .into_iter()
            .take(self.params.reaction_min_steps.max(1))
            .collect();
        self.last_len = actions.len();
        Some(ActionChunk { actions })
    }

    fn intervening(&self) -> bool {
        self.acting
    }

    fn suboptimal(&self) -> bool {
        self.acting && self.human.suboptimal()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chip::{ChipConfig, ChipEnv, ChipOperator};
    use valuerl_core::rng::episode_seeds;
    use valuerl_core::runner::{rollout, RolloutMeta};
    use valuerl_core::OperatorProfile;

    /// A policy that never moves (it is always stuck).
    struct Idle;
    impl Agent<ChipEnv> for Idle {
        fn reset(&mut self, _seed: u64) {}
        fn act(
            &mut self,
            _env: &ChipEnv,
            _obs: &Observation,
            _info: &StepInfo,
        ) -> Option<ActionChunk> {
            Some(ActionChunk {
                actions: vec![vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0]; 8],
            })
        }
    }

    /// The share of the human's frames flagged suboptimal over intervened rollouts of a
    /// stuck policy, and the number of human frames.
    fn suboptimal_share(profile: OperatorProfile, episodes: u64) -> (f64, usize) {
        let mut env = ChipEnv::new(ChipConfig {
            render: false,
            ..Default::default()
        });
        let (mut flawed, mut human) = (0, 0);
        for i in 0..episodes {
            let mut agent =
                Intervener::new(Idle, ChipOperator::new(profile), InterveneParams::default());
            let seeds = episode_seeds(11, "chip-insertion", i);
            let meta = RolloutMeta {
                episode_index: i as usize,
                operator: Some("policy".into()),
                seeds: valuerl_core::EpisodeSeeds {
                    operator: seeds.intervener,
                    ..seeds
                },
            };
            let ep = rollout(&mut env, &mut agent, meta);
            flawed += agent.suboptimal_frames();
            human += ep.meta.intervention_frames;
        }
        (flawed as f64 / human.max(1) as f64, human)
    }

    /// Corrections carry the profile's flaws: an average human's share of flagged frames is at
    /// least its hesitation share (14.8%, less a tolerance for the pauses' correlation) and
    /// includes careless attempts on top (measured: 17.1% of 3362 frames); an expert's is a
    /// few percent (1.4%); a novice's is higher (41.7%).
    #[test]
    fn corrections_are_suboptimal_at_the_profiles_rate() {
        use crate::profile::ProfileParams;
        let (average, n) = suboptimal_share(OperatorProfile::Average, 60);
        assert!(n > 2000, "{n} human frames");
        let hesitation = ProfileParams::of(OperatorProfile::Average).hesitation_share();
        assert!((hesitation - 0.148).abs() < 0.001, "{hesitation}");
        assert!(
            average > hesitation - 0.04 && average < hesitation + 0.15,
            "average: {average} of {n} human frames flagged (hesitation alone {hesitation})"
        );
        let (expert, _) = suboptimal_share(OperatorProfile::Expert, 60);
        assert!(expert < 0.06, "expert: {expert}");
        let (novice, _) = suboptimal_share(OperatorProfile::Novice, 60);
        assert!(novice > average, "novice {novice} vs average {average}");
    }

    #[test]
    fn intervener_takes_over_a_stuck_policy_and_hands_back() {
        let params = InterveneParams::default();
        let mut env = ChipEnv::new(ChipConfig {
            render: false,
            ..Default::default()
        });
        let mut agent = Intervener::new(Idle, ChipOperator::new(OperatorProfile::Average), params);
        let seeds = episode_seeds(5, "chip-insertion", 0);
        let meta = RolloutMeta {
            episode_index: 0,
            operator: Some("policy".into()),
            seeds: valuerl_core::EpisodeSeeds {
                operator: seeds.intervener,
                ..seeds
            },
        };
        let ep = rollout(&mut env, &mut agent, meta);
        ep.validate().unwrap();
        let flags: Vec<bool> = ep.frames.iter().map(|f| f.intervention).collect();
        let first = flags.iter().position(|&f| f).expect("the intervener acted");
        // Nothing happens before the robot has been stuck for stuck_steps plus the reaction delay.
        assert!(
            first > params.stuck_steps + params.reaction_min_steps - 1,
            "first intervention at {first}"
        );
        assert!(
            first <= params.stuck_steps + params.reaction_max_steps + 10,
            "first intervention at {first}"
        );
        // Frames flagged as human carry the human's actions; the others the idle policy's.
        for (t, f) in ep.frames.iter().enumerate() {
            if !f.intervention {
                assert_eq!(&f.action[..5], &[0.0; 5], "frame {t} is the policy's");
            }
        }
        assert!(ep
            .frames
            .iter()
            .filter(|f| f.intervention)
            .any(|f| f.action[..3].iter().any(|v| *v != 0.0)));
        // The human hands back after a subgoal: some policy frame follows an intervention.
        let handed_back = flags.windows(2).any(|w| w[0] && !w[1]);
        assert!(handed_back, "the intervener never handed back");
        // (The idle policy opens the gripper after the hand-back, so progress may be lost again.)
        assert!(
            ep.frames.iter().any(|f| f.stage >= 1),
            "the human made progress"
        );
        assert_eq!(
            ep.meta.intervention_frames,
            flags.iter().filter(|&&f| f).count()
        );
    }
}
