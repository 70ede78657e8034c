//! Error type of the metrics crate.

use thiserror::Error;

/// Everything that can go wrong when computing value-reliability metrics.
///
/// Messages name the episode (by position, plus its id when it has one) and
/// the offending field, so a user can find the bad record in a large file.
#[derive(Debug, Error)]
pub enum MetricsError {
    /// The input holds no episode at all.
    #[error("input has no episodes (field \"episodes\" is empty)")]
    NoEpisodes,

    /// One episode of the input is invalid.
    #[error("episode {episode}{id}: field {field}: {reason}", id = fmt_id(.id))]
    InvalidEpisode {
        /// Position of the episode in the input's `episodes` array (0-based).
        episode: usize,
        /// The episode's `id` or `episode_index`, when it has one.
        id: Option<String>,
        /// The field, quoted, with an index where relevant, e.g. `"error_segments"[1]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },

    /// A metric parameter is out of its domain (e.g. an even smoothing window).
    #[error("parameter {name}: {reason}")]
    InvalidParameter {
        /// The parameter's name, e.g. `t_max` or `smoothing`.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A parameter given as text could not be parsed.
    #[error("cannot parse {name} from {input:?}: {reason}")]
    ParseParameter {
        /// The parameter's name, e.g. `smoothing`.
        name: &'static str,
        /// The text that was given.
        input: String,
        /// What was expected.
        reason: String,
    },

    /// An argument of one of the lower-level slice functions is invalid.
    #[error("{function}: {reason}")]
    InvalidArgument {
        /// The function that refused its arguments.
        function: &'static str,
        /// What is wrong.
        reason: String,
    },

    /// The input is not valid JSON of the expected shape.
    #[error("cannot read metrics input JSON: {0}")]
    Json(#[from] serde_json::Error),
}

fn fmt_id(id: &Option<String>) -> String {
    match id {
        Some(id) => format!(" ({id:?})"),
        None => String::new(),
    }
}
