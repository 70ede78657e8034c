//! What a served model reads and returns: the observation keys with their shapes and dtypes
//! (LeRobot's feature names), the action chunk's shape, and the metadata frame built from
//! them; and the parsing of one request against that specification.
//!
//! Requests are dicts keyed by feature name, as `openpi_client` sends an observation:
//! `observation.state` (float32 `[S]`), `observation.environment_state` (float32 `[E]`,
//! when a served model reads it), `observation.images.<camera>` (uint8 `[H, W, 3]`), and
//! optionally `prompt` (or LeRobot's `task`), the instruction. Float features also accept
//! float64 arrays (NumPy's default); every shape must match exactly; a key the server does
//! not read is an error (a misspelt camera would otherwise be ignored silently). The dict
//! `{"reset": True}` clears the connection's history instead.

use crate::msgpack::{Dtype, Item, NdArray};
use std::collections::BTreeSet;
use thiserror::Error;
use valuerl_core::{Image, Observation};

/// The robot-state feature.
pub const STATE: &str = "observation.state";
/// The object-state feature.
pub const ENV_STATE: &str = "observation.environment_state";
/// The prefix of camera features.
pub const IMAGE_PREFIX: &str = "observation.images.";

/// A request that does not fit the served model.
#[derive(Debug, Error, PartialEq)]
#[error("{0}")]
pub struct RequestError(pub String);

fn bad(msg: impl Into<String>) -> RequestError {
    RequestError(msg.into())
}

/// One observation feature a client must send.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureSpec {
    /// LeRobot's feature name.
    pub key: String,
    /// Exact shape.
    pub shape: Vec<usize>,
    /// Element type on the wire (float32 features also accept float64).
    pub dtype: Dtype,
}

/// Everything the served models read and what they return.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeSpec {
    /// Robot-state width.
    pub state_dim: usize,
    /// Object-state width, when a served model reads it.
    pub env_dim: Option<usize>,
    /// Cameras, in the order the models take them, and the square image side.
    pub cameras: Vec<String>,
    /// Image side in pixels (when there are cameras).
    pub image_size: usize,
    /// Action-chunk horizon H.
    pub horizon: usize,
    /// Action width D.
    pub action_dim: usize,
    /// The instruction used when a request carries no prompt.
    pub instruction: String,
}

impl ServeSpec {
    /// The observation features, in the order of [`ServeSpec::parse`]'s observation.
    pub fn features(&self) -> Vec<FeatureSpec> {
        let mut out = vec![FeatureSpec {
            key: STATE.into(),
            shape: vec![self.state_dim],
            dtype: Dtype::F32,
        }];
        if let Some(e) = self.env_dim {
            out.push(FeatureSpec {
                key: ENV_STATE.into(),
                shape: vec![e],
                dtype: Dtype::F32,
            });
        }
        for c in &self.cameras {
            out.push(FeatureSpec {
                key: format!("{IMAGE_PREFIX}{c}"),
                shape: vec![self.image_size, self.image_size, 3],
                dtype: Dtype::U8,
            });
        }
        out
    }

    /// The `observation` and `action` entries of the metadata frame:
    /// `{"observation": {KEY: {"shape": [..], "dtype": ".."}}, "action": {"shape": [H, D],
    /// "dtype": "float32"}}`, the prompt listed as a string feature.
    pub fn metadata_entries(&self) -> Vec<(String, Item)> {
        let shape = |s: &[usize]| Item::List(s.iter().map(|&d| Item::Int(d as i64)).collect());
        let mut obs: Vec<(String, Item)> = self
            .features()
            .into_iter()
            .map(|f| {
                (
                    f.key,
                    Item::map([
                        ("shape", shape(&f.shape)),
                        ("dtype", Item::Str(f.dtype.name().into())),
                    ]),
                )
            })
            .collect();
        obs.push((
            "prompt".into(),
            Item::map([
                ("shape", Item::List(Vec::new())),
                ("dtype", Item::Str("string".into())),
                ("optional", Item::Bool(true)),
                ("default", Item::Str(self.instruction.clone())),
            ]),
        ));
        vec![
            ("observation".into(), Item::Map(obs)),
            (
                "action".into(),
                Item::map([
                    ("shape", shape(&[self.horizon, self.action_dim])),
                    ("dtype", Item::Str("float32".into())),
                ]),
            ),
        ]
    }

    /// Parses one request (see the module documentation).
    pub fn parse(&self, msg: &Item) -> Result<Message, RequestError> {
        let Item::Map(entries) = msg else {
            return Err(bad(format!(
                "a request is a dict of observation features, got {}",
                msg.kind()
            )));
        };
        if entries.len() == 1 && entries[0].0 == "reset" {
            return match entries[0].1 {
                Item::Bool(true) => Ok(Message::Reset),
                _ => Err(bad("\"reset\" must be True")),
            };
        }
        let features = self.features();
        let mut seen = BTreeSet::new();
        for (k, _) in entries {
            if !seen.insert(k.as_str()) {
                return Err(bad(format!("key {k:?} appears twice")));
            }
            let known = k == "prompt" || k == "task" || features.iter().any(|f| f.key == *k);
            if !known {
                let expected: Vec<&str> = features.iter().map(|f| f.key.as_str()).collect();
                return Err(bad(format!(
                    "unknown key {k:?}: this server reads {expected:?} and \"prompt\""
                )));
            }
        }
        if seen.contains("prompt") && seen.contains("task") {
            return Err(bad(
                "give the instruction as \"prompt\" or \"task\", not both",
            ));
        }
        let get = |key: &str| msg.get(key).ok_or_else(|| bad(format!("missing {key:?}")));
        let floats = |f: &FeatureSpec| -> Result<Vec<f32>, RequestError> {
            let a = array(get(&f.key)?, f)?;
            let v = match a.dtype {
                Dtype::F32 | Dtype::F64 => a.to_f32().unwrap_or_default(),
                other => {
                    return Err(bad(format!(
                        "{:?} is {}, expected float32 (or float64)",
                        f.key,
                        other.name()
                    )))
                }
            };
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("{:?}[{i}] is {}", f.key, v[i])));
            }
            Ok(v)
        };
        let mut obs = Observation {
            state: Vec::new(),
            environment_state: Vec::new(),
            images: Vec::new(),
        };
        for f in &features {
            if f.key == STATE {
                obs.state = floats(f)?;
            } else if f.key == ENV_STATE {
                obs.environment_state = floats(f)?;
            } else {
                let a = array(get(&f.key)?, f)?;
                if a.dtype != Dtype::U8 {
                    return Err(bad(format!(
                        "{:?} is {}, expected uint8 [H, W, 3]",
                        f.key,
                        a.dtype.name()
                    )));
                }
                obs.images.push(Image {
                    width: self.image_size as u32,
                    height: self.image_size as u32,
                    rgb: a.data.clone(),
                });
            }
        }
        let prompt = match msg.get("prompt").or_else(|| msg.get("task")) {
            None => None,
            Some(Item::Str(s)) => Some(s.clone()),
            Some(other) => {
                return Err(bad(format!(
                    "the prompt must be a string, got {}",
                    other.kind()
                )))
            }
        };
        Ok(Message::Infer(Request {
            obs,
            prompt: prompt.unwrap_or_else(|| self.instruction.clone()),
        }))
    }
}

fn array<'a>(item: &'a Item, f: &FeatureSpec) -> Result<&'a NdArray, RequestError> {
    let Item::Array(a) = item else {
        return Err(bad(format!(
            "{:?} must be a NumPy array of shape {:?}, got {}",
            f.key,
            f.shape,
            item.kind()
        )));
    };
    if a.shape != f.shape {
        return Err(bad(format!(
            "{:?} has shape {:?}, the server expects {:?}",
            f.key, a.shape, f.shape
        )));
    }
    Ok(a)
}

/// One parsed request.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// Clear the connection's history (the value estimator's past frames) and its request
    /// count.
    Reset,
    /// Act on an observation.
    Infer(Request),
}

/// An observation to act on.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The observation in the models' order.
    pub obs: Observation,
    /// The instruction.
    pub prompt: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ServeSpec {
        ServeSpec {
            state_dim: 2,
            env_dim: Some(3),
            cameras: vec!["wrist".into()],
            image_size: 2,
            horizon: 4,
            action_dim: 2,
            instruction: "insert the chip".into(),
        }
    }

    fn request() -> Vec<(String, Item)> {
        vec![
            (
                STATE.into(),
                Item::Array(NdArray::f32(vec![2], &[0.5, 1.0])),
            ),
            (
                ENV_STATE.into(),
                Item::Array(NdArray::f32(vec![3], &[1.0, 2.0, 3.0])),
            ),
            (
                "observation.images.wrist".into(),
                Item::Array(NdArray {
                    dtype: Dtype::U8,
                    shape: vec![2, 2, 3],
                    data: (0..12).collect(),
                }),
            ),
        ]
    }

    #[test]
    fn a_request_becomes_an_observation() {
        let m = spec().parse(&Item::Map(request())).unwrap();
        let Message::Infer(r) = m else {
            panic!("not an inference request")
        };
        assert_eq!(r.obs.state, vec![0.5, 1.0]);
        assert_eq!(r.obs.environment_state, vec![1.0, 2.0, 3.0]);
        assert_eq!(r.obs.images[0].rgb, (0..12).collect::<Vec<u8>>());
        assert_eq!(r.prompt, "insert the chip");
        // float64 state is accepted; a prompt or task overrides the instruction.
        let mut req = request();
        req[0].1 = Item::Array(NdArray {
            dtype: Dtype::F64,
            shape: vec![2],
            data: [0.5f64, 1.0].iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
        req.push(("task".into(), Item::Str("other".into())));
        let Message::Infer(r) = spec().parse(&Item::Map(req)).unwrap() else {
            panic!()
        };
        assert_eq!((r.obs.state, r.prompt.as_str()), (vec![0.5, 1.0], "other"));
        assert_eq!(
            spec().parse(&Item::map([("reset", Item::Bool(true))])),
            Ok(Message::Reset)
        );
    }

    type Edit<'a> = &'a dyn Fn(&mut Vec<(String, Item)>);

    #[test]
    fn a_request_that_does_not_fit_names_the_problem() {
        let err = |f: Edit<'_>| {
            let mut r = request();
            f(&mut r);
            spec().parse(&Item::Map(r)).unwrap_err().0
        };
        assert!(
            err(&|r| r[0].1 = Item::Array(NdArray::f32(vec![3], &[0.0; 3])))
                .contains("has shape [3], the server expects [2]")
        );
        assert!(
            err(&|r| r.push(("observation.images.head".into(), Item::Nil)))
                .contains("unknown key \"observation.images.head\"")
        );
        assert!(err(&|r| {
            r.remove(2);
        })
        .contains("missing \"observation.images.wrist\""));
        assert!(
            err(&|r| r[1].1 = Item::Array(NdArray::f32(vec![3], &[f32::NAN, 0.0, 0.0])))
                .contains("is NaN")
        );
        assert!(err(&|r| r[0].1 = Item::List(vec![])).contains("must be a NumPy array"));
        assert!(err(&|r| r.push(("prompt".into(), Item::Int(3)))).contains("must be a string"));
        assert!(
            err(&|r| r[2].1 = Item::Array(NdArray::f32(vec![2, 2, 3], &[0.0; 12])))
                .contains("expected uint8")
        );
        assert!(spec().parse(&Item::Int(1)).is_err());
        assert!(spec().parse(&Item::map([("reset", Item::Int(1))])).is_err());
    }

    #[test]
    fn the_metadata_lists_every_feature_and_the_action_shape() {
        let m = Item::Map(spec().metadata_entries());
        let obs = m.get("observation").unwrap();
        let wrist = obs.get("observation.images.wrist").unwrap();
        assert_eq!(
            wrist.get("shape"),
            Some(&Item::List(vec![Item::Int(2), Item::Int(2), Item::Int(3)]))
        );
        assert_eq!(wrist.get("dtype"), Some(&Item::Str("uint8".into())));
        assert_eq!(
            m.get("action").unwrap().get("shape"),
            Some(&Item::List(vec![Item::Int(4), Item::Int(2)]))
        );
        assert!(obs.get("prompt").is_some() && obs.get(ENV_STATE).is_some());
    }
}
