//! The quality prompt (appendix B): the action-quality indicator, its label in a dataset
//! column, and the instruction with "Quality: ..." appended. Shared by the training data
//! ([`crate::data`]) and the policy ([`crate::policy`]); it knows neither.

use crate::error::PolicyError;

/// The action-quality indicator `q^act_t` (§3.1), shared with the labelling crate.
pub use valuerl_quality::Quality;

/// The label stored in a dataset column (0, 1 or 2, as a float), if it is one.
pub fn quality_of_label(v: f64) -> Option<Quality> {
    if v.fract() == 0.0 && (0.0..=2.0).contains(&v) {
        Quality::from_index(v as i64)
    } else {
        None
    }
}

/// Parse `low`, `medium` or `high` (any case).
pub fn parse_quality(s: &str) -> Result<Quality, PolicyError> {
    Quality::ALL
        .into_iter()
        .find(|q| q.name().eq_ignore_ascii_case(s))
        .ok_or_else(|| {
            PolicyError::config("quality", format!("{s:?} (expected low, medium or high)"))
        })
}

/// `l^qc_t = [l; l^act_t]`: the instruction with "Quality: Low|Medium|High" appended
/// (appendix B); `None` leaves the instruction alone (BC).
pub fn prompt(instruction: &str, quality: Option<Quality>) -> String {
    match quality {
        Some(q) => format!("{instruction} Quality: {}", q.name()),
        None => instruction.to_string(),
    }
}
