//! Local fluency: Bump Ratio and Bump Magnitude.

/// Bump Ratio of one curve:
/// `(1 / (T - 1)) sum_{t=0}^{T-2} 1[v_{t+1} < v_t - eps_v]`,
/// the fraction of steps that drop by more than the noise tolerance `eps_v`.
///
/// `None` for `T < 2`. Non-finite values never count as a drop (callers that
/// need guarantees validate first, as [`crate::compute`] does).
pub fn bump_ratio(values: &[f64], eps_v: f64) -> Option<f64> {
    if values.len() < 2 {
        return None;
    }
    let n = values.windows(2).filter(|w| w[1] < w[0] - eps_v).count();
    Some(n as f64 / (values.len() - 1) as f64)
}

/// Bump Magnitude of one curve, in value units:
/// `(1 / (T - 1)) sum_{t=0}^{T-2} max(0, v_t - v_{t+1})`, the mean downward drop per step.
/// Multiply by `T_max` for frame units. `None` for `T < 2`.
pub fn bump_magnitude(values: &[f64]) -> Option<f64> {
    if values.len() < 2 {
        return None;
    }
    let s: f64 = values.windows(2).map(|w| (w[0] - w[1]).max(0.0)).sum();
    Some(s / (values.len() - 1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bumps_hand_computed() {
        // v = 0.1, 0.3, 0.25, 0.2999, 0.4 ; steps: +0.2, -0.05, +0.0499, +0.1001
        // with eps 0.01: one drop (0.25 < 0.3 - 0.01) over T-1 = 4 steps -> 0.25
        // magnitude: (0 + 0.05 + 0 + 0) / 4 = 0.0125
        let v = [0.1, 0.3, 0.25, 0.2999, 0.4];
        assert_eq!(bump_ratio(&v, 0.01), Some(0.25));
        assert!((bump_magnitude(&v).unwrap() - 0.0125).abs() < 1e-15);
        // with eps 0.1 the 0.05 drop is tolerated, but the magnitude ignores eps
        assert_eq!(bump_ratio(&v, 0.1), Some(0.0));
    }

    #[test]
    fn eps_tolerates_small_noise() {
        // drop of 0.0001 < eps 0.0002 -> not a bump; drop of 0.0005 -> a bump
        // (0.0005 > 0.0002 + float slack); 1 of 2 steps
        let v = [0.5, 0.4999, 0.4994];
        assert_eq!(bump_ratio(&v, 0.0002), Some(0.5));
    }

    #[test]
    fn too_short() {
        assert_eq!(bump_ratio(&[0.3], 0.0), None);
        assert_eq!(bump_magnitude(&[]), None);
    }
}
