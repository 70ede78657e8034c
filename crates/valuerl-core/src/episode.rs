//! Recorded episodes and their ground-truth annotations.
//!
//! Frame `t` follows LeRobot's convention: the observation at `t`, the action taken from it, and
//! the reward / done flag that action produced (`next.reward`, `next.done`). The stage and error
//! flags of frame `t` describe the world as observed at `t`.

use crate::env::Image;
use crate::rng::EpisodeSeeds;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Who recorded an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "kebab-case")]
pub enum OperatorProfile {
    /// Skilled teleoperator: small noise, rare mistakes, never gives up.
    Expert,
    /// Typical teleoperator: some drift, hesitations and mistakes.
    Average,
    /// Unskilled teleoperator: large drift, frequent mistakes, sometimes gives up.
    Novice,
    /// A learned policy (online rollouts), possibly with human intervention.
    Policy,
}

impl OperatorProfile {
    /// All teleoperator profiles (not [`OperatorProfile::Policy`]).
    pub const HUMAN: [OperatorProfile; 3] = [
        OperatorProfile::Expert,
        OperatorProfile::Average,
        OperatorProfile::Novice,
    ];

    /// The name used on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            OperatorProfile::Expert => "expert",
            OperatorProfile::Average => "average",
            OperatorProfile::Novice => "novice",
            OperatorProfile::Policy => "policy",
        }
    }
}

impl std::fmt::Display for OperatorProfile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for OperatorProfile {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "expert" => Ok(OperatorProfile::Expert),
            "average" => Ok(OperatorProfile::Average),
            "novice" => Ok(OperatorProfile::Novice),
            "policy" => Ok(OperatorProfile::Policy),
            other => Err(format!(
                "unknown operator profile {other:?} (expected expert, average, novice or policy)"
            )),
        }
    }
}

/// One recorded time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// `observation.state`.
    pub state: Vec<f32>,
    /// `observation.environment_state` (empty when the task has none).
    pub environment_state: Vec<f32>,
    /// `action`: the executed action.
    pub action: Vec<f32>,
    /// `observation.images.<camera>` in camera order (may be empty when not rendered).
    pub images: Vec<Image>,
    /// `next.reward`.
    pub reward: f32,
    /// `next.done`: true on the last frame of the episode.
    pub done: bool,
    /// `subgoal_index`: the stage being worked on.
    pub stage: usize,
    /// `is_error`: the frame lies inside an error segment.
    pub is_error: bool,
    /// `human_intervention`: the action was chosen by a human.
    pub intervention: bool,
}

/// A span of frames `[start, end)` during which an error was unresolved.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorSegment {
    /// First frame of the error.
    pub start: usize,
    /// One past the last frame of the error.
    pub end: usize,
    /// Task-specific error type, e.g. `jam-on-rim`.
    pub kind: String,
}

/// Per-episode ground truth, stored in LeRobot's episodes metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Index of the episode in its dataset.
    pub episode_index: usize,
    /// Task name, e.g. `chip-insertion`.
    pub task: String,
    /// The language instruction.
    pub instruction: String,
    /// Who recorded it (`expert`, `average`, `novice`, `policy`), when known.
    pub operator: Option<String>,
    /// Whether the task was completed.
    pub success: bool,
    /// Frame whose action completed the task.
    pub success_frame: Option<usize>,
    /// First frame of each subgoal reached, strictly increasing, starting at 0.
    pub subgoal_boundaries: Vec<usize>,
    /// Names of this episode's subgoals (its plan), at least as many as boundaries.
    pub stage_names: Vec<String>,
    /// Error segments, in order of start.
    pub error_segments: Vec<ErrorSegment>,
    /// Seeds that reproduce the episode, when it was simulated.
    pub seeds: Option<EpisodeSeeds>,
    /// Number of frames.
    pub length: usize,
    /// Number of frames whose action a human chose.
    #[serde(default)]
    pub intervention_frames: usize,
}

/// A recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Ground truth.
    pub meta: EpisodeMeta,
    /// The frames.
    pub frames: Vec<Frame>,
}

/// An inconsistency in an episode's annotations.
#[derive(Debug, Error, PartialEq)]
#[error("episode {episode}: field {field:?}: {message}")]
pub struct AnnotationError {
    /// Episode index.
    pub episode: usize,
    /// The offending field.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl Episode {
    /// Check that annotations agree with each other and with the frames: boundaries strictly
    /// increasing from 0 and inside the episode, error segments inside the episode and ordered,
    /// frame flags consistent with the segments, success frame inside the episode.
    pub fn validate(&self) -> Result<(), AnnotationError> {
        let m = &self.meta;
        let err = |field: &'static str, message: String| AnnotationError {
            episode: m.episode_index,
            field,
            message,
        };
        if m.length != self.frames.len() {
            return Err(err(
                "length",
                format!(
                    "says {} but the episode has {} frames",
                    m.length,
                    self.frames.len()
                ),
            ));
        }
        validate_meta(m)?;
        for (t, f) in self.frames.iter().enumerate() {
            let in_seg = m.error_segments.iter().any(|s| s.start <= t && t < s.end);
            if in_seg != f.is_error {
                return Err(err(
                    "is_error",
                    format!(
                        "frame {t} is_error={} disagrees with the error segments",
                        f.is_error
                    ),
                ));
            }
            if f.stage >= m.stage_names.len().max(1) {
                return Err(err(
                    "subgoal_index",
                    format!(
                        "frame {t} has stage {} but the plan has {}",
                        f.stage,
                        m.stage_names.len()
                    ),
                ));
            }
        }
        if let Some(last) = self.frames.last() {
            if !last.done {
                return Err(err("next.done", "the last frame is not marked done".into()));
            }
        }
        Ok(())
    }
}

/// Check the per-episode annotations on their own (no frames needed), as for metadata read from
/// disk.
pub fn validate_meta(m: &EpisodeMeta) -> Result<(), AnnotationError> {
    let err = |field: &'static str, message: String| AnnotationError {
        episode: m.episode_index,
        field,
        message,
    };
    let b = &m.subgoal_boundaries;
    if let Some(&first) = b.first() {
        if first != 0 {
            return Err(err(
                "subgoal_boundaries",
                format!("first boundary is {first}, expected 0"),
            ));
        }
    }
    for w in b.windows(2) {
        if w[1] <= w[0] {
            return Err(err(
                "subgoal_boundaries",
                format!("not strictly increasing: {} then {}", w[0], w[1]),
            ));
        }
    }
    if let Some(&last) = b.last() {
        if m.length > 0 && last >= m.length {
            return Err(err(
                "subgoal_boundaries",
                format!(
                    "boundary {last} is not inside the episode ({} frames)",
                    m.length
                ),
            ));
        }
    }
    if b.len() > m.stage_names.len().max(1) {
        return Err(err(
            "stage_names",
            format!(
                "{} boundaries but only {} stage names",
                b.len(),
                m.stage_names.len()
            ),
        ));
    }
    let mut prev_end = 0;
    for (i, s) in m.error_segments.iter().enumerate() {
        if s.start >= s.end || s.end > m.length {
            return Err(err(
                "error_segments",
                format!(
                    "segment {i} [{}, {}) is empty or outside the episode ({} frames)",
                    s.start, s.end, m.length
                ),
            ));
        }
        if s.start < prev_end {
            return Err(err(
                "error_segments",
                format!(
                    "segment {i} starts at {} before the previous one ends ({prev_end})",
                    s.start
                ),
            ));
        }
        prev_end = s.end;
    }
    match (m.success, m.success_frame) {
        (true, Some(f)) if f < m.length => {}
        (true, Some(f)) => {
            return Err(err(
                "success_frame",
                format!("{f} is outside the episode ({} frames)", m.length),
            ))
        }
        (true, None) => {
            return Err(err(
                "success_frame",
                "missing for a successful episode".into(),
            ))
        }
        (false, Some(f)) => {
            return Err(err(
                "success_frame",
                format!("{f} given for a failed episode"),
            ))
        }
        (false, None) => {}
    }
    Ok(())
}

/// Subgoal boundaries from a per-frame stage sequence: `b_j` is the first frame at which the
/// running maximum of the stage reaches `j` (so regressions after an error do not create new
/// boundaries). Stages that are skipped over get no boundary.
pub fn boundaries_from_stages(stages: &[usize]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut best: Option<usize> = None;
    for (t, &s) in stages.iter().enumerate() {
        if best.is_none_or(|b| s > b) {
            out.push(t);
            best = Some(s);
        }
    }
    out
}

/// Error segments from per-frame flags and the kind of error that opened each run of flags.
pub fn segments_from_flags(flags: &[bool], kinds: &[Option<String>]) -> Vec<ErrorSegment> {
    let mut out = Vec::new();
    let mut open: Option<(usize, String)> = None;
    for (t, &f) in flags.iter().enumerate() {
        match (&open, f) {
            (None, true) => {
                let kind = kinds
                    .get(t)
                    .cloned()
                    .flatten()
                    .unwrap_or_else(|| "error".to_string());
                open = Some((t, kind));
            }
            (Some((s, k)), false) => {
                out.push(ErrorSegment {
                    start: *s,
                    end: t,
                    kind: k.clone(),
                });
                open = None;
            }
            _ => {}
        }
    }
    if let Some((s, k)) = open {
        out.push(ErrorSegment {
            start: s,
            end: flags.len(),
            kind: k,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundaries_follow_running_max() {
        assert_eq!(
            boundaries_from_stages(&[0, 0, 1, 1, 0, 1, 2, 2, 3]),
            vec![0, 2, 6, 8]
        );
        assert_eq!(boundaries_from_stages(&[]), Vec::<usize>::new());
    }

    #[test]
    fn segments_from_runs() {
        let flags = [false, true, true, false, true];
        let kinds = [
            None,
            Some("jam".to_string()),
            None,
            None,
            Some("drop".to_string()),
        ];
        let s = segments_from_flags(&flags, &kinds);
        assert_eq!(
            s,
            vec![
                ErrorSegment {
                    start: 1,
                    end: 3,
                    kind: "jam".into()
                },
                ErrorSegment {
                    start: 4,
                    end: 5,
                    kind: "drop".into()
                }
            ]
        );
    }

    fn meta() -> EpisodeMeta {
        EpisodeMeta {
            episode_index: 4,
            task: "t".into(),
            instruction: "do".into(),
            operator: None,
            success: true,
            success_frame: Some(9),
            subgoal_boundaries: vec![0, 3, 6],
            stage_names: vec!["a".into(), "b".into(), "c".into()],
            error_segments: vec![ErrorSegment {
                start: 2,
                end: 4,
                kind: "x".into(),
            }],
            seeds: None,
            length: 10,
            intervention_frames: 0,
        }
    }

    #[test]
    fn meta_validation_names_field() {
        assert!(validate_meta(&meta()).is_ok());
        let mut m = meta();
        m.subgoal_boundaries = vec![0, 6, 3];
        let e = validate_meta(&m).unwrap_err();
        assert_eq!(e.field, "subgoal_boundaries");
        assert!(e.to_string().contains("episode 4"));
        let mut m = meta();
        m.error_segments[0].end = 11;
        assert_eq!(validate_meta(&m).unwrap_err().field, "error_segments");
        let mut m = meta();
        m.success_frame = None;
        assert_eq!(validate_meta(&m).unwrap_err().field, "success_frame");
    }
}
