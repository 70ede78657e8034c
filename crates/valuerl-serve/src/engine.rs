//! The served models: the policy (optionally refined by its residual adapter) and the value
//! estimator, loaded from their run directories, the [`ServeSpec`] they imply, and one
//! inference. An [`Engine`] is cloned onto every inference worker; the state of a
//! connection (its request count and the value estimator's history) lives in a [`Session`]
//! the connection owns.

use crate::spec::{Request, ServeSpec, ENV_STATE, STATE};
use crate::ServeError;
use std::path::Path;
use valuerl_core::Observation;
use valuerl_online::{load_adapter, OnlinePolicy};
use valuerl_policy::Policy;
use valuerl_value::live::{LiveEpisode, LiveFrame, LiveValue};
use valuerl_value::{ValueConfig, ValueEstimator};

/// The value estimator and its configuration.
#[derive(Debug, Clone)]
pub struct ValueModel {
    /// The estimator.
    pub model: ValueEstimator,
    /// Its resolved configuration (cameras, history, state features, `T_max`).
    pub cfg: ValueConfig,
    /// The control rate of its data, for the remaining time in seconds.
    pub fps: f64,
}

/// Everything a worker needs to answer a request.
#[derive(Debug, Clone)]
pub struct Engine {
    /// The policy, with its adapter when one is served.
    pub policy: OnlinePolicy,
    /// The value estimator, when one is served.
    pub value: Option<ValueModel>,
    /// The base seed of the sampling noise.
    pub seed: u64,
}

/// The per-connection state.
#[derive(Debug, Clone)]
pub struct Session {
    /// Requests answered since the connection opened or was reset.
    pub requests: u64,
    /// The value estimator's frames (when a value model is served).
    pub live: Option<LiveEpisode>,
}

/// One answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    /// The action chunk `[H, D]` in dataset units (the adapted one with an adapter).
    pub actions: Vec<Vec<f32>>,
    /// The adapter's gate `[H]` (with an adapter).
    pub gate: Option<Vec<f32>>,
    /// The value of the observation (with a value model).
    pub value: Option<LiveValue>,
    /// Milliseconds spent in the models.
    pub infer_ms: f64,
}

impl Engine {
    /// Loads the policy in `policy_dir`, the adapter in `adapter_dir` (trained on that
    /// policy) and the value estimator in `value_dir`; `fps` is the value data's control rate.
    pub fn load(
        policy_dir: &Path,
        adapter_dir: Option<&Path>,
        value_dir: Option<&Path>,
        fps: f64,
        seed: u64,
    ) -> Result<Engine, ServeError> {
        let base = Policy::load(policy_dir)?;
        let adapter = match adapter_dir {
            Some(d) => Some(load_adapter(d)?),
            None => None,
        };
        if let Some(a) = &adapter {
            let m = base.meta();
            let want = (
                m.config.model.width,
                m.dims.state,
                m.dims.action,
                m.config.model.horizon,
            );
            let have = (
                a.net.context_width(),
                a.net.state_dim(),
                a.net.action_dim(),
                a.net.horizon(),
            );
            if want != have {
                return Err(ServeError::Setup(format!(
                    "the adapter in {} was built for (context width, state, action, horizon) \
                     {have:?}, the policy in {} has {want:?}",
                    adapter_dir
                        .map(|p| p.display().to_string())
                        .unwrap_or_default(),
                    policy_dir.display()
                )));
            }
        }
        let value = match value_dir {
            Some(d) => {
                let (model, _store, cfg) =
                    valuerl_value::train::load_model(d, &valuerl_nn::Device::Cpu)?;
                Some(ValueModel { model, cfg, fps })
            }
            None => None,
        };
        let engine = Engine {
            policy: OnlinePolicy::new(base, adapter),
            value,
            seed,
        };
        engine.spec()?;
        Ok(engine)
    }

    /// What the served models read and return. The policy's and the value estimator's
    /// observations are merged: the robot state always, the object state when either reads
    /// it, the value estimator's cameras (or the policy's, at one image size).
    pub fn spec(&self) -> Result<ServeSpec, ServeError> {
        let m = self.policy.base.meta();
        let model = &m.config.model;
        let mut env_dim = model.use_environment_state.then_some(m.dims.env);
        let mut cameras = if model.use_images {
            model.cameras.clone()
        } else {
            Vec::new()
        };
        let mut image_size = model.vit.image_size;
        if let Some(v) = &self.value {
            let vm = &v.cfg.model;
            for n in &vm.state_norm {
                let width = n.dim();
                let clash = match n.feature.as_str() {
                    STATE => (width != m.dims.state).then_some(m.dims.state),
                    ENV_STATE => match env_dim {
                        Some(e) if e != width => Some(e),
                        _ => {
                            env_dim = Some(width);
                            None
                        }
                    },
                    other => {
                        return Err(ServeError::Setup(format!(
                            "the value estimator reads the feature {other:?}, which the server \
                             cannot take (it takes {STATE} and {ENV_STATE})"
                        )))
                    }
                };
                if let Some(p) = clash {
                    return Err(ServeError::Setup(format!(
                        "{}: the value estimator reads width {width}, the policy {p}",
                        n.feature
                    )));
                }
            }
            if !cameras.is_empty() && vm.vit.image_size != image_size {
                return Err(ServeError::Setup(format!(
                    "the policy reads {image_size} px images, the value estimator {} px",
                    vm.vit.image_size
                )));
            }
            image_size = vm.vit.image_size;
            for c in &vm.cameras {
                if !cameras.contains(c) {
                    cameras.push(c.clone());
                }
            }
        }
        Ok(ServeSpec {
            state_dim: m.dims.state,
            env_dim,
            cameras,
            image_size,
            horizon: model.horizon,
            action_dim: m.dims.action,
            instruction: m.instructions.first().cloned().unwrap_or_default(),
        })
    }

    /// A fresh connection's state.
    pub fn session(&self) -> Session {
        Session {
            requests: 0,
            live: self.value.as_ref().map(|v| LiveEpisode::new(&v.cfg)),
        }
    }

    /// The noise seed of request `k` of a session: the `k`-th chunk since a connection
    /// opened (or was reset) is sampled after `Policy::reset(noise_seed(seed, k))`, so a
    /// reply depends only on the observation, the prompt and `k`.
    pub fn noise_seed(seed: u64, k: u64) -> u64 {
        valuerl_core::rng::mix64(seed ^ valuerl_core::rng::mix64(k.wrapping_add(1)))
    }

    /// Answers `req` as request number `k` of a session whose value history (already holding
    /// this frame) is `live`.
    pub fn infer(
        &mut self,
        req: &Request,
        spec: &ServeSpec,
        k: u64,
        live: Option<&LiveEpisode>,
    ) -> Result<Reply, ServeError> {
        let start = std::time::Instant::now();
        let obs = self.policy_observation(&req.obs, spec);
        self.policy.base.reset(Engine::noise_seed(self.seed, k));
        let (actions, gate) = self.policy.chunk(&obs, &req.prompt)?;
        let gate = self.policy.adapter.is_some().then_some(gate);
        let value = match (&self.value, live) {
            (Some(v), Some(l)) => Some(l.estimate(&v.model, &v.cfg, &req.prompt)?),
            _ => None,
        };
        Ok(Reply {
            actions,
            gate,
            value,
            infer_ms: start.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// The frame the value estimator reads from a request's observation (in `spec`'s order).
    pub fn live_frame(&self, obs: &Observation, spec: &ServeSpec) -> Option<LiveFrame> {
        let v = self.value.as_ref()?;
        let views = v
            .cfg
            .model
            .cameras
            .iter()
            .filter_map(|c| spec.cameras.iter().position(|s| s == c))
            .filter_map(|i| obs.images.get(i).map(|im| im.rgb.clone()))
            .collect();
        let state = v
            .cfg
            .model
            .state_norm
            .iter()
            .map(|n| match n.feature.as_str() {
                ENV_STATE => obs.environment_state.clone(),
                _ => obs.state.clone(),
            })
            .collect();
        Some(LiveFrame { views, state })
    }

    /// The policy's view of an observation: its own cameras, in its order, and the object
    /// state only when it reads it.
    fn policy_observation(&self, obs: &Observation, spec: &ServeSpec) -> Observation {
        let model = &self.policy.base.meta().config.model;
        let images = if model.use_images {
            model
                .cameras
                .iter()
                .filter_map(|c| spec.cameras.iter().position(|s| s == c))
                .filter_map(|i| obs.images.get(i).cloned())
                .collect()
        } else {
            Vec::new()
        };
        Observation {
            state: obs.state.clone(),
            environment_state: if model.use_environment_state {
                obs.environment_state.clone()
            } else {
                Vec::new()
            },
            images,
        }
    }
}
