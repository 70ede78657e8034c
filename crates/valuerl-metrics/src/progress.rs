//! Global task-level progress: Midpoint Ordering Rate (MOR).

use serde::{Deserialize, Serialize};

use crate::MetricsError;

/// The midpoint of one subgoal interval `[b_j, b_{j+1})`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Midpoint {
    /// Interval number `j` (0-based).
    pub interval: usize,
    /// First frame of the interval, `b_j`.
    pub start: usize,
    /// One past the last frame of the interval, `b_{j+1}`.
    pub end: usize,
    /// The midpoint frame `floor((b_j + b_{j+1}) / 2)`.
    pub frame: usize,
    /// The value there, `m_j = v[frame]`.
    pub value: f64,
}

/// A problem with one entry of a boundary list (index into the list, reason).
pub(crate) struct BoundaryIssue {
    pub index: usize,
    pub reason: String,
}

/// Turns a list of subgoal start frames into intervals `[b_j, b_{j+1})`.
///
/// Convention: the list holds the start frame of every subgoal, so `b_0` is its
/// first entry (normally 0; frames before it belong to no interval). The episode
/// length `T` closes the last interval: it is appended as `b_K` unless the list
/// already ends with `T`. Entries must be strictly increasing and `< T`
/// (a final entry equal to `T` is accepted as an explicit `b_K`).
pub(crate) fn intervals(
    boundaries: &[usize],
    n_frames: usize,
) -> Result<Vec<(usize, usize)>, BoundaryIssue> {
    for (i, &b) in boundaries.iter().enumerate() {
        if i > 0 && b <= boundaries[i - 1] {
            return Err(BoundaryIssue {
                index: i,
                reason: format!(
                    "boundary {b} is not greater than the previous boundary {} (boundaries must be strictly increasing)",
                    boundaries[i - 1]
                ),
            });
        }
        let explicit_end = i + 1 == boundaries.len() && b == n_frames && i > 0;
        if b >= n_frames && !explicit_end {
            return Err(BoundaryIssue {
                index: i,
                reason: format!("boundary {b} is outside the episode ({n_frames} frames, valid start frames 0..{n_frames})"),
            });
        }
    }
    let mut b: Vec<usize> = boundaries.to_vec();
    if let Some(&last) = b.last() {
        if last < n_frames {
            b.push(n_frames);
        }
    }
    Ok(b.windows(2).map(|w| (w[0], w[1])).collect())
}

fn boundary_error(issue: BoundaryIssue, function: &'static str) -> MetricsError {
    MetricsError::InvalidArgument {
        function,
        reason: format!("boundaries[{}]: {}", issue.index, issue.reason),
    }
}

/// Midpoints `m_j = v[floor((b_j + b_{j+1}) / 2)]` of every subgoal interval
/// (boundary convention as in [`mor`]).
pub fn midpoints(values: &[f64], boundaries: &[usize]) -> Result<Vec<Midpoint>, MetricsError> {
    let iv = intervals(boundaries, values.len()).map_err(|e| boundary_error(e, "midpoints"))?;
    Ok(iv
        .iter()
        .enumerate()
        .map(|(j, &(start, end))| {
            let frame = (start + end) / 2;
            Midpoint {
                interval: j,
                start,
                end,
                frame,
                value: values[frame],
            }
        })
        .collect())
}

/// Midpoint Ordering Rate of one episode:
/// `MOR = (1 / (K - 1)) sum_{j=0}^{K-2} 1[m_{j+1} > m_j]`, with
/// `m_j = v[floor((b_j + b_{j+1}) / 2)]` the value at the midpoint of interval
/// `[b_j, b_{j+1})` and `K` the number of intervals.
///
/// `boundaries` holds the start frame of every subgoal (`b_0` first, normally 0);
/// the episode length `T = values.len()` is appended as `b_K` (unless the list
/// already ends with `T`). So `K = boundaries.len()` (or one less with an explicit `T`).
/// Returns `Ok(None)` when `K < 2` (nothing to order). Ties count as not ordered.
///
/// Errors when the boundaries are not strictly increasing or fall outside the episode.
pub fn mor(values: &[f64], boundaries: &[usize]) -> Result<Option<f64>, MetricsError> {
    let m = midpoints(values, boundaries).map_err(|e| match e {
        MetricsError::InvalidArgument { reason, .. } => MetricsError::InvalidArgument {
            function: "mor",
            reason,
        },
        other => other,
    })?;
    Ok(mor_from_midpoints(&m))
}

/// Stages shorter than this many frames are left out of [`stage_voc`].
pub const STAGE_VOC_MIN_FRAMES: usize = 5;

/// Within-stage Value-Order Correlation of one episode: the mean over subgoal intervals
/// `[b_j, b_{j+1})` of at least `min_frames` frames of the Spearman correlation of `v_t` with
/// `t` inside the interval (boundary convention as in [`mor`]). An interval whose values are
/// constant has no correlation and is left out, so a curve flat within every stage gives
/// `Ok(None)`, as does an episode with no interval long enough.
///
/// It says whether a curve rises within stages (1 when it rises strictly in every stage, -1
/// when it falls) or only steps at the stage changes (undefined or near 0), which [`mor`]
/// and the whole-episode VOC cannot tell apart.
pub fn stage_voc(
    values: &[f64],
    boundaries: &[usize],
    min_frames: usize,
) -> Result<Option<f64>, MetricsError> {
    let iv = intervals(boundaries, values.len()).map_err(|e| boundary_error(e, "stage_voc"))?;
    let per_stage: Vec<f64> = iv
        .iter()
        .filter(|(s, e)| e - s >= min_frames.max(2))
        .filter_map(|&(s, e)| crate::voc_spearman(&values[s..e]))
        .collect();
    Ok(crate::stats::mean(&per_stage))
}

pub(crate) fn mor_from_midpoints(m: &[Midpoint]) -> Option<f64> {
    if m.len() < 2 {
        return None;
    }
    let ordered = m.windows(2).filter(|w| w[1].value > w[0].value).count();
    Some(ordered as f64 / (m.len() - 1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_voc_on_hand_made_curves() {
        // Three stages of 6 frames: [0,6) [6,12) [12,18).
        let b = [0, 6, 12];
        let rising: Vec<f64> = (0..18)
            .map(|t| (t % 6) as f64 * 0.01 + (t / 6) as f64)
            .collect();
        assert_eq!(stage_voc(&rising, &b, 5).unwrap(), Some(1.0));
        let falling: Vec<f64> = rising.iter().map(|v| -v).collect();
        assert_eq!(stage_voc(&falling, &b, 5).unwrap(), Some(-1.0));
        // Flat within every stage (steps at the changes only): undefined.
        let steps: Vec<f64> = (0..18).map(|t| (t / 6) as f64).collect();
        assert_eq!(stage_voc(&steps, &b, 5).unwrap(), None);
        // A flat stage is skipped, the others count: rising, flat, falling -> mean(1, -1) = 0.
        let mut mixed = rising.clone();
        for v in &mut mixed[6..12] {
            *v = 1.0;
        }
        for (k, v) in mixed[12..18].iter_mut().enumerate() {
            *v = 2.0 - k as f64 * 0.01;
        }
        assert_eq!(stage_voc(&mixed, &b, 5).unwrap(), Some(0.0));
        // Stages shorter than min_frames are skipped: only [0,6) is long enough here.
        let b2 = [0, 6, 9, 12, 15];
        let mut v2 = rising.clone();
        for v in &mut v2[6..] {
            *v = -*v;
        }
        assert_eq!(stage_voc(&v2, &b2, 5).unwrap(), Some(1.0));
        assert!(stage_voc(&rising, &[0, 20], 5).is_err());
    }

    #[test]
    fn mor_hand_computed() {
        // T = 12, boundaries 0, 4, 8 (+ implicit 12): intervals [0,4) [4,8) [8,12)
        // midpoint frames 2, 6, 10 -> values 0.2, 0.1, 0.9
        // m1 > m0? 0.1 > 0.2 no; m2 > m1? 0.9 > 0.1 yes -> MOR = 1/2
        let v = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.1, 0.6, 0.7, 0.8, 0.9, 1.0];
        assert_eq!(mor(&v, &[0, 4, 8]).unwrap(), Some(0.5));
        // an explicit final T is the same
        assert_eq!(mor(&v, &[0, 4, 8, 12]).unwrap(), Some(0.5));
        let m = midpoints(&v, &[0, 4, 8]).unwrap();
        assert_eq!(
            m.iter().map(|m| m.frame).collect::<Vec<_>>(),
            vec![2, 6, 10]
        );
        assert_eq!(m[2].start, 8);
        assert_eq!(m[2].end, 12);
    }

    #[test]
    fn mor_first_boundary_after_zero_and_odd_midpoints() {
        // T = 7, boundaries 1, 2 -> intervals [1,2) [2,7): midpoints floor(3/2)=1, floor(9/2)=4
        // v[1] = 0.5, v[4] = 0.4 -> not ordered -> MOR 0
        let v = [0.0, 0.5, 0.1, 0.2, 0.4, 0.6, 0.9];
        assert_eq!(mor(&v, &[1, 2]).unwrap(), Some(0.0));
    }

    #[test]
    fn mor_ties_are_not_ordered() {
        // midpoints 1 and 3 both 0.5 -> 0/1
        assert_eq!(mor(&[0.0, 0.5, 0.0, 0.5], &[0, 2]).unwrap(), Some(0.0));
    }

    #[test]
    fn mor_undefined_with_fewer_than_two_intervals() {
        assert_eq!(mor(&[0.1, 0.2, 0.3], &[0]).unwrap(), None);
        assert_eq!(mor(&[0.1, 0.2, 0.3], &[]).unwrap(), None);
        assert_eq!(mor(&[0.1, 0.2, 0.3], &[0, 3]).unwrap(), None);
    }

    #[test]
    fn mor_rejects_bad_boundaries() {
        let e = mor(&[0.0; 10], &[0, 5, 5]).unwrap_err().to_string();
        assert!(
            e.contains("boundaries[2]") && e.contains("strictly increasing"),
            "{e}"
        );
        let e = mor(&[0.0; 10], &[0, 11]).unwrap_err().to_string();
        assert!(
            e.contains("boundaries[1]") && e.contains("outside the episode"),
            "{e}"
        );
        assert!(mor(&[0.0; 10], &[10]).is_err());
    }
}
