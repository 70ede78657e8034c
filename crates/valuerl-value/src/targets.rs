//! Value targets of appendix A: remaining time with a failure penalty, normalised to a
//! progress-style value, and HL-Gauss soft targets over `K` bins.

use serde::{Deserialize, Serialize};

/// Remaining-time target `r*_t` (appendix A, first equation): `T - t` on a successful episode,
/// `T - t + C_fail` on a failed one, for `t = 0..T-1`.
pub fn remaining_time(len: usize, success: bool, c_fail: f64) -> Vec<f64> {
    (0..len)
        .map(|t| (len - t) as f64 + if success { 0.0 } else { c_fail })
        .collect()
}

/// Value target `v*_t = clip(1 - r*_t / T_max, 0, 1)` (appendix A, second equation).
pub fn value_target(remaining: f64, t_max: f64) -> f64 {
    (1.0 - remaining / t_max).clamp(0.0, 1.0)
}

/// Standard deviation of the HL-Gauss soft target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "unit", content = "value")]
pub enum Sigma {
    /// In value units (the paper: `1 / (K - 1)`, one bin width).
    Value(f64),
    /// In bin widths (HL-Gauss literature: 0.75).
    Bins(f64),
    /// In frames of remaining time (the released code: 3 frames with `T_max` = 5000).
    Frames(f64),
}

impl Sigma {
    /// Sigma in value units, given `K` bins and `T_max` frames.
    pub fn in_value_units(self, bins: usize, t_max: f64) -> f64 {
        match self {
            Sigma::Value(s) => s,
            Sigma::Bins(b) => b / (bins.max(2) - 1) as f64,
            Sigma::Frames(f) => f / t_max,
        }
    }
}

/// Bin centres `c_k = k / (K - 1)`, `k = 0..K-1`.
pub fn bin_centers(bins: usize) -> Vec<f64> {
    let d = (bins.max(2) - 1) as f64;
    (0..bins).map(|k| k as f64 / d).collect()
}

/// HL-Gauss soft target (appendix A, third equation):
/// `p_k = exp(-(v - c_k)^2 / (2 sigma^2)) / sum_j exp(-(v - c_j)^2 / (2 sigma^2))`.
/// Computed with the maximum subtracted, so a sigma far below a bin width gives a one-hot
/// vector instead of NaN.
pub fn hl_gauss(v: f64, bins: usize, sigma: f64) -> Vec<f32> {
    let c = bin_centers(bins);
    let s2 = 2.0 * sigma * sigma;
    let logits: Vec<f64> = c.iter().map(|ck| -(v - ck).powi(2) / s2).collect();
    let m = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|l| (l - m).exp()).collect();
    let z: f64 = e.iter().sum();
    e.iter().map(|x| (x / z) as f32).collect()
}

/// Decode a distribution over bins by expectation: `v = sum_k p_k c_k`.
pub fn decode_expectation(p: &[f32]) -> f64 {
    let c = bin_centers(p.len());
    p.iter().zip(&c).map(|(pk, ck)| f64::from(*pk) * ck).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remaining_time_hand_computed() {
        // Successful episode of 4 frames: r* = 4, 3, 2, 1.
        assert_eq!(remaining_time(4, true, 2500.0), vec![4.0, 3.0, 2.0, 1.0]);
        // Failed: + C_fail = 2500.
        assert_eq!(
            remaining_time(3, false, 2500.0),
            vec![2503.0, 2502.0, 2501.0]
        );
        // v* = 1 - 4/5000 = 0.9992; failed first frame: 1 - 2503/5000 = 0.4994; clipped at 0.
        assert!((value_target(4.0, 5000.0) - 0.9992).abs() < 1e-12);
        assert!((value_target(2503.0, 5000.0) - 0.4994).abs() < 1e-12);
        assert_eq!(value_target(9000.0, 5000.0), 0.0);
    }

    #[test]
    fn soft_targets_sum_to_one_and_decode_within_a_bin() {
        for sigma in [
            Sigma::Value(1.0 / 255.0),
            Sigma::Bins(0.75),
            Sigma::Frames(3.0),
        ] {
            let s = sigma.in_value_units(256, 5000.0);
            for v in [0.0, 0.1234, 0.5, 0.87654, 0.9992, 1.0] {
                let p = hl_gauss(v, 256, s);
                let sum: f64 = p.iter().map(|x| f64::from(*x)).sum();
                assert!((sum - 1.0).abs() < 1e-5, "sum {sum}");
                let d = decode_expectation(&p);
                // Within one bin width (1/255) of the target; edges are biased inwards.
                assert!(
                    (d - v).abs() < 1.0 / 255.0,
                    "sigma {sigma:?} v {v} decoded {d}"
                );
            }
        }
    }

    #[test]
    fn sigma_units() {
        // 0.75 bin widths of 256 bins = 0.75/255; 3 frames at T_max 5000 = 0.0006.
        assert!((Sigma::Bins(0.75).in_value_units(256, 5000.0) - 0.75 / 255.0).abs() < 1e-15);
        assert!((Sigma::Frames(3.0).in_value_units(256, 5000.0) - 0.0006).abs() < 1e-15);
    }
}
