//! Error type of the quality crate.

use thiserror::Error;

/// Everything that can go wrong when labelling action quality. Messages name the episode
/// (by position in the input, 0-based) and the frame or configuration field at fault.
#[derive(Debug, Error, PartialEq)]
pub enum QualityError {
    /// The input has no episodes, or only empty ones.
    #[error("no frames to label: the input has {episodes} episodes and no frames")]
    Empty {
        /// Number of episodes given.
        episodes: usize,
    },
    /// A value is NaN or infinite.
    #[error("episode {episode} frame {frame}: value {value} is not finite")]
    NonFinite {
        /// Position of the episode in the input.
        episode: usize,
        /// Frame index inside the episode.
        frame: usize,
        /// The offending value.
        value: f64,
    },
    /// A fraction (percentile) is outside `[0, 1]`.
    #[error("{field} = {value}: must be a fraction in [0, 1]")]
    Fraction {
        /// The configuration field, e.g. `rule.top`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// The look-ahead `D` is zero (every `delta_v` would be 0).
    #[error("delta = 0: the look-ahead D must be at least one frame")]
    ZeroDelta,
    /// Another configuration field is out of its domain.
    #[error("{field} = {value}: {reason}")]
    InvalidConfig {
        /// The configuration field, e.g. `t_max`.
        field: &'static str,
        /// The value given, as text.
        value: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Intervention flags were given for a different number of episodes.
    #[error("intervention flags for {found} episodes, but {expected} episodes of values")]
    InterventionEpisodes {
        /// Number of value curves.
        expected: usize,
        /// Number of flag vectors.
        found: usize,
    },
    /// An episode's intervention flags have the wrong length.
    #[error("episode {episode}: {found} intervention flags for {expected} frames")]
    InterventionLength {
        /// Position of the episode in the input.
        episode: usize,
        /// Number of frames (values) of the episode.
        expected: usize,
        /// Number of flags given.
        found: usize,
    },
}
