//! Input format: per-episode value sequences with optional annotations.

use serde::{Deserialize, Serialize};

use crate::progress::intervals;
use crate::MetricsError;

/// The whole input: `{"episodes": [ ... ]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct MetricsInput {
    /// The episodes, in any order.
    pub episodes: Vec<EpisodeValues>,
}

/// One episode: its predicted value per frame and its annotations.
///
/// JSON: `{"values": [..], "success": true, "subgoal_boundaries": [..],
/// "error_segments": [[start, end], ..], "id": "..", "episode_index": 3,
/// "subgoal_names": [..]}`; all but `values` and `success` may be left out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeValues {
    /// Predicted value `v_t` for every frame `t = 0 .. T-1`, normally in `[0, 1]`
    /// (other finite numbers are accepted; NaN and infinities are refused).
    pub values: Vec<f64>,
    /// Whether the episode succeeded.
    pub success: bool,
    /// Start frame of every subgoal, strictly increasing, `b_0` first (normally 0);
    /// the episode length `T` is implied as the end of the last subgoal.
    #[serde(default)]
    pub subgoal_boundaries: Vec<usize>,
    /// Optional names of the subgoals, one per boundary (used by figures and tables).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub subgoal_names: Vec<String>,
    /// Annotated error segments `[start, end)` in frames (end exclusive).
    #[serde(default)]
    pub error_segments: Vec<[usize; 2]>,
    /// Optional free-form name of the episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    /// Optional index of the episode in its dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_index: Option<u64>,
}

impl EpisodeValues {
    /// A successful or failed episode with values only.
    pub fn new(values: Vec<f64>, success: bool) -> Self {
        EpisodeValues {
            values,
            success,
            subgoal_boundaries: Vec::new(),
            subgoal_names: Vec::new(),
            error_segments: Vec::new(),
            id: None,
            episode_index: None,
        }
    }

    /// The name used in reports and messages: `id`, else `episode_index`, else none.
    pub fn label(&self) -> Option<String> {
        self.id
            .clone()
            .or_else(|| self.episode_index.map(|i| format!("episode_index {i}")))
    }

    /// Checks this episode; `index` is its position in the input, used in messages.
    pub fn validate(&self, index: usize) -> Result<(), MetricsError> {
        let err = |field: String, reason: String| MetricsError::InvalidEpisode {
            episode: index,
            id: self.label(),
            field,
            reason,
        };
        let n = self.values.len();
        if n == 0 {
            return Err(err(
                "\"values\"".into(),
                "is empty (an episode needs at least one frame)".into(),
            ));
        }
        if let Some((t, v)) = self.values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(err(
                format!("\"values\"[{t}]"),
                format!("is {v}, values must be finite numbers"),
            ));
        }
        intervals(&self.subgoal_boundaries, n)
            .map_err(|e| err(format!("\"subgoal_boundaries\"[{}]", e.index), e.reason))?;
        if !self.subgoal_names.is_empty()
            && self.subgoal_names.len() != self.subgoal_boundaries.len()
        {
            return Err(err(
                "\"subgoal_names\"".into(),
                format!(
                    "has {} names for {} subgoal boundaries (give one name per boundary, or none)",
                    self.subgoal_names.len(),
                    self.subgoal_boundaries.len()
                ),
            ));
        }
        for (k, &[start, end]) in self.error_segments.iter().enumerate() {
            let field = format!("\"error_segments\"[{k}]");
            if end <= start {
                return Err(err(
                    field,
                    format!("segment [{start}, {end}) is empty: end must be greater than start"),
                ));
            }
            if end > n {
                return Err(err(
                    field,
                    format!("segment [{start}, {end}) ends after the episode ({n} frames)"),
                ));
            }
        }
        Ok(())
    }
}

impl MetricsInput {
    /// Parses the JSON input format.
    pub fn from_json(text: &str) -> Result<Self, MetricsError> {
        Ok(serde_json::from_str(text)?)
    }

    /// Checks every episode; the first problem found is returned.
    pub fn validate(&self) -> Result<(), MetricsError> {
        if self.episodes.is_empty() {
            return Err(MetricsError::NoEpisodes);
        }
        for (i, ep) in self.episodes.iter().enumerate() {
            ep.validate(i)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_defaults() {
        let inp =
            MetricsInput::from_json(r#"{"episodes": [{"values": [0.1, 0.2], "success": false}]}"#)
                .unwrap();
        let ep = &inp.episodes[0];
        assert!(ep.subgoal_boundaries.is_empty() && ep.error_segments.is_empty());
        assert_eq!(ep.label(), None);
        assert!(inp.validate().is_ok());
    }

    #[test]
    fn json_missing_success_is_an_error() {
        let e = MetricsInput::from_json(r#"{"episodes": [{"values": [0.1]}]}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("success"), "{e}");
    }

    #[test]
    fn label_prefers_id() {
        let mut ep = EpisodeValues::new(vec![0.0], true);
        ep.episode_index = Some(7);
        assert_eq!(ep.label().as_deref(), Some("episode_index 7"));
        ep.id = Some("run-a".into());
        assert_eq!(ep.label().as_deref(), Some("run-a"));
    }
}
