//! The deployed policy of an online round: the frozen base policy, optionally refined by a
//! trained residual adapter (paper §3.3, eq. for `x_adapt = x_base + g ⊙ r`), acting in the
//! simulated tasks. It records the gate of every executed step, for the gate trace
//! (paper Figure 7).

use crate::adapter::ResidualAdapter;
use crate::error::OnlineError;
use std::sync::Arc;
use valuerl_core::{ActionChunk, Agent, Env, Observation, StepInfo};
use valuerl_nn::{DType, ParamStore};
use valuerl_policy::Policy;

/// A trained adapter with its parameters.
#[derive(Debug, Clone)]
pub struct TrainedAdapter {
    /// The network.
    pub net: ResidualAdapter,
    /// Its parameters.
    pub store: Arc<ParamStore>,
}

/// The base policy, optionally with a residual adapter; see the module documentation.
#[derive(Debug, Clone)]
pub struct OnlinePolicy {
    /// The frozen base policy.
    pub base: Policy,
    /// The adapter (none: the base policy acts alone).
    pub adapter: Option<TrainedAdapter>,
    /// The gate `g_t` of each action handed out since the last reset, in order (empty
    /// without an adapter). In an uninterrupted rollout this is the gate of every executed
    /// step (the last chunk may run past the episode's end).
    pub gate_trace: Vec<f32>,
    /// The error that ended the last episode, if any.
    pub last_error: Option<String>,
}

impl OnlinePolicy {
    /// The base policy acting alone.
    pub fn new(base: Policy, adapter: Option<TrainedAdapter>) -> Self {
        OnlinePolicy {
            base,
            adapter,
            gate_trace: Vec::new(),
            last_error: None,
        }
    }

    /// The adapted chunk for `obs` in dataset units (`H` rows) and the gate of each step.
    pub fn chunk(
        &mut self,
        obs: &Observation,
        instruction: &str,
    ) -> Result<(Vec<Vec<f32>>, Vec<f32>), OnlineError> {
        let out = self.base.base_output(obs, instruction)?;
        match &self.adapter {
            None => Ok((self.base.unnormalize_chunk(&out.chunk)?, Vec::new())),
            Some(a) => {
                let y = valuerl_nn::inference(|| {
                    a.net
                        .forward(&out.context, Some(&out.mask), &out.state, &out.chunk)
                })?;
                let gate = y.gate.squeeze(0)?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
                Ok((self.base.unnormalize_chunk(&y.adapted)?, gate))
            }
        }
    }
}

impl<E: Env> Agent<E> for OnlinePolicy {
    fn reset(&mut self, seed: u64) {
        self.base.reset(seed);
        self.gate_trace.clear();
        self.last_error = None;
    }

    fn act(&mut self, env: &E, obs: &Observation, _info: &StepInfo) -> Option<ActionChunk> {
        let n = self.base.meta().config.model.n_action_steps;
        match self.chunk(obs, &env.spec().instruction) {
            Ok((chunk, gate)) => {
                let actions: Vec<Vec<f32>> = chunk.into_iter().take(n).collect();
                if self.adapter.is_some() {
                    self.gate_trace
                        .extend(gate.iter().take(actions.len()).copied());
                }
                Some(ActionChunk { actions })
            }
            Err(e) => {
                self.last_error = Some(e.to_string());
                None
            }
        }
    }
}
