//! Temporal error discrimination: Error Sensitivity and Error Slope.

use serde::{Deserialize, Serialize};

use crate::params::VRef;
use crate::stats::least_squares_line;
use crate::MetricsError;

/// Which reference was actually used for a segment (extrapolation falls back
/// to nominal when fewer than two frames precede the onset).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceUsed {
    /// `v_ref_i = v~_start + (i - start) / T_max`.
    Nominal,
    /// Least-squares line through `v~` on frames `[fit_start, start)`.
    Extrapolate,
}

/// Everything computed for one error segment `E = [start, end)`; the plot
/// crate draws these arrays so figures and numbers cannot disagree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentAnalysis {
    /// First frame of the segment (the error onset).
    pub start: usize,
    /// One past its last frame.
    pub end: usize,
    /// The reference actually used.
    pub reference_used: ReferenceUsed,
    /// First frame of the fitted pre-onset window (extrapolation only).
    pub fit_start: Option<usize>,
    /// `v_ref_i` for `i = start .. end` (value units).
    pub reference: Vec<f64>,
    /// `v~_i` for `i = start .. end` (value units).
    pub smoothed: Vec<f64>,
    /// `delta_i = v_ref_i - v~_i` for `i = start .. end` (value units; > 0 means
    /// the estimator values the frame lower than normal progress would).
    pub delta: Vec<f64>,
    /// Error Sensitivity `S = max_{i in E} delta_i` (value units).
    pub sensitivity: f64,
    /// Error Slope: least-squares slope of `delta_i` against `i`
    /// (value units per frame); 0 for a one-frame segment.
    pub slope: f64,
}

/// Analyses one error segment `[start, end)` of a smoothed curve `v~`.
///
/// * reference `Nominal`: `v_ref_i = v~_start + (i - start) / T_max`.
/// * reference `Extrapolate { window: W }`: `v_ref_i = a + b·i` where `(a, b)` is the
///   least-squares line through `(j, v~_j)`, `j in [max(0, start - W), start)`;
///   with fewer than 2 such frames it falls back to nominal.
/// * `delta_i = v_ref_i - v~_i`, Error Sensitivity `S = max_{i in E} delta_i`,
///   Error Slope `alpha = sum (i - ī)(delta_i - δ̄) / sum (i - ī)^2` (0 if `|E| = 1`).
///
/// Errors when `end <= start`, `end > v~.len()` or `t_max == 0`.
pub fn analyze_error_segment(
    smoothed: &[f64],
    start: usize,
    end: usize,
    vref: VRef,
    t_max: u32,
) -> Result<SegmentAnalysis, MetricsError> {
    let bad = |reason: String| MetricsError::InvalidArgument {
        function: "analyze_error_segment",
        reason,
    };
    if end <= start {
        return Err(bad(format!(
            "segment [{start}, {end}) is empty (end <= start)"
        )));
    }
    if end > smoothed.len() {
        return Err(bad(format!(
            "segment [{start}, {end}) ends after the curve ({} frames)",
            smoothed.len()
        )));
    }
    if t_max == 0 {
        return Err(bad("t_max must be at least 1".to_string()));
    }
    let nominal_step = 1.0 / f64::from(t_max);
    let (reference_used, fit_start, line) = match vref {
        VRef::Extrapolate { window } if start >= 2 && window >= 2 => {
            let fs = start.saturating_sub(window);
            let xs: Vec<f64> = (fs..start).map(|j| j as f64).collect();
            match least_squares_line(&xs, &smoothed[fs..start]) {
                Some((a, b)) => (ReferenceUsed::Extrapolate, Some(fs), (a, b)),
                None => nominal_line(smoothed, start, nominal_step),
            }
        }
        _ => nominal_line(smoothed, start, nominal_step),
    };
    let (a, b) = line;
    let reference: Vec<f64> = (start..end).map(|i| a + b * i as f64).collect();
    let sm = smoothed[start..end].to_vec();
    let delta: Vec<f64> = reference.iter().zip(&sm).map(|(r, s)| r - s).collect();
    let sensitivity = delta.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let slope = if delta.len() < 2 {
        0.0
    } else {
        let xs: Vec<f64> = (start..end).map(|i| i as f64).collect();
        least_squares_line(&xs, &delta)
            .map(|(_, b)| b)
            .unwrap_or(0.0)
    };
    Ok(SegmentAnalysis {
        start,
        end,
        reference_used,
        fit_start,
        reference,
        smoothed: sm,
        delta,
        sensitivity,
        slope,
    })
}

/// The nominal reference as a line `a + b·i` with `b = 1 / T_max` through `(start, v~_start)`.
fn nominal_line(
    smoothed: &[f64],
    start: usize,
    step: f64,
) -> (ReferenceUsed, Option<usize>, (f64, f64)) {
    let a = smoothed[start] - step * start as f64;
    (ReferenceUsed::Nominal, None, (a, step))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn nominal_hand_computed() {
        // t_max = 10 -> nominal step 0.1. Segment [2, 5) of v~ = 0.0, 0.1, 0.2, 0.2, 0.1, 0.5
        // v_ref = 0.2, 0.3, 0.4 ; v~ = 0.2, 0.2, 0.1 ; delta = 0.0, 0.1, 0.3
        // S = 0.3 ; slope of (0, .1, .3) vs (2, 3, 4): mean 4/30; sxy = (-1)(-4/30)+0+(1)(5/30) = 0.3, sxx = 2 -> 0.15
        let v = [0.0, 0.1, 0.2, 0.2, 0.1, 0.5];
        let s = analyze_error_segment(&v, 2, 5, VRef::Nominal, 10).unwrap();
        assert_eq!(s.reference_used, ReferenceUsed::Nominal);
        assert!(close(s.reference[2], 0.4));
        assert!(close(s.delta[1], 0.1) && close(s.delta[2], 0.3));
        assert!(close(s.sensitivity, 0.3));
        assert!(close(s.slope, 0.15), "{}", s.slope);
    }

    #[test]
    fn extrapolate_hand_computed() {
        // W = 3 frames before onset 4: frames 1,2,3 with v~ = 0.1, 0.3, 0.5 -> line a + b i, b = 0.2, a = -0.1
        // segment [4, 6): v_ref = 0.7, 0.9 ; v~ = 0.6, 0.4 -> delta = 0.1, 0.5 ; S = 0.5 ; slope = 0.4
        let v = [9.0, 0.1, 0.3, 0.5, 0.6, 0.4, 0.0];
        let s = analyze_error_segment(&v, 4, 6, VRef::Extrapolate { window: 3 }, 5000).unwrap();
        assert_eq!(s.reference_used, ReferenceUsed::Extrapolate);
        assert_eq!(s.fit_start, Some(1));
        assert!(close(s.reference[0], 0.7) && close(s.reference[1], 0.9));
        assert!(close(s.sensitivity, 0.5));
        assert!(close(s.slope, 0.4));
    }

    #[test]
    fn extrapolate_falls_back_to_nominal_near_the_start() {
        // onset 1: only frame 0 precedes it -> nominal with t_max = 4 (step 0.25)
        // v_ref = v~_1 + 0 = 0.5, then 0.75 ; v~ = 0.5, 0.5 -> delta 0, 0.25 -> S 0.25, slope 0.25
        let v = [0.0, 0.5, 0.5];
        let s = analyze_error_segment(&v, 1, 3, VRef::Extrapolate { window: 20 }, 4).unwrap();
        assert_eq!(s.reference_used, ReferenceUsed::Nominal);
        assert!(close(s.sensitivity, 0.25) && close(s.slope, 0.25));
    }

    #[test]
    fn one_frame_segment_has_zero_slope() {
        let s = analyze_error_segment(&[0.2, 0.1, 0.3], 1, 2, VRef::Nominal, 100).unwrap();
        assert_eq!(s.slope, 0.0);
        assert_eq!(s.sensitivity, 0.0);
    }

    #[test]
    fn bad_segments_are_errors() {
        assert!(analyze_error_segment(&[0.0; 5], 3, 3, VRef::Nominal, 10).is_err());
        assert!(analyze_error_segment(&[0.0; 5], 3, 6, VRef::Nominal, 10).is_err());
        assert!(analyze_error_segment(&[0.0; 5], 0, 2, VRef::Nominal, 0).is_err());
    }
}
