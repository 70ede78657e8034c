//! Normalisation statistics of a feature, in LeRobot's `stats.json` layout.

use serde::{Deserialize, Serialize};

/// `sign(x) ln(1 + |x|)`: linear near zero, logarithmic far away (DreamerV3's symlog,
/// Hafner et al. 2023). Inputs that span a workspace of hundreds of millimetres but matter to
/// a millimetre near a goal keep that millimetre resolvable after a z-score.
pub fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

/// The inverse of [`symlog`]: `sign(y) (e^|y| - 1)`.
pub fn symexp(y: f32) -> f32 {
    y.signum() * y.abs().exp_m1()
}

/// Per-dimension statistics of one feature: `min`, `max`, `mean`, `std` (population), `count`
/// and the quantiles `q01 .. q99` (linear interpolation between order statistics, as
/// `numpy.quantile`'s default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Per-dimension minimum.
    pub min: Vec<f64>,
    /// Per-dimension maximum.
    pub max: Vec<f64>,
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension population standard deviation.
    pub std: Vec<f64>,
    /// Number of samples (one entry, as LeRobot writes it).
    pub count: Vec<u64>,
    /// 1st percentile.
    pub q01: Vec<f64>,
    /// 10th percentile.
    pub q10: Vec<f64>,
    /// Median.
    pub q50: Vec<f64>,
    /// 90th percentile.
    pub q90: Vec<f64>,
    /// 99th percentile.
    pub q99: Vec<f64>,
}

/// `numpy.quantile(sorted, q)` with linear interpolation; `sorted` must be ascending and non-empty.
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

impl FeatureStats {
    /// Statistics of `columns[d]` for each dimension `d` (each column holds every sample of that
    /// dimension). Non-finite values are ignored.
    pub fn from_columns(columns: &[Vec<f64>]) -> Self {
        let mut s = FeatureStats::empty(columns.len());
        let mut count = 0u64;
        for (d, col) in columns.iter().enumerate() {
            let mut v: Vec<f64> = col.iter().copied().filter(|x| x.is_finite()).collect();
            v.sort_by(f64::total_cmp);
            let n = v.len();
            count = count.max(n as u64);
            if n == 0 {
                continue;
            }
            let mean = v.iter().sum::<f64>() / n as f64;
            let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
            s.min[d] = v[0];
            s.max[d] = v[n - 1];
            s.mean[d] = mean;
            s.std[d] = var.sqrt();
            s.q01[d] = quantile_sorted(&v, 0.01);
            s.q10[d] = quantile_sorted(&v, 0.10);
            s.q50[d] = quantile_sorted(&v, 0.50);
            s.q90[d] = quantile_sorted(&v, 0.90);
            s.q99[d] = quantile_sorted(&v, 0.99);
        }
        s.count = vec![count];
        s
    }

    /// Statistics of 8-bit channels from per-channel histograms of pixel values, scaled to
    /// `[0, 1]` as LeRobot does for images. Quantiles are exact order statistics of the pixels.
    pub fn from_histograms(hist: &[[u64; 256]]) -> Self {
        let mut s = FeatureStats::empty(hist.len());
        let mut count = 0;
        for (c, h) in hist.iter().enumerate() {
            let n: u64 = h.iter().sum();
            count = count.max(n);
            if n == 0 {
                continue;
            }
            let val = |k: usize| k as f64 / 255.0;
            let mean = h
                .iter()
                .enumerate()
                .map(|(k, &m)| val(k) * m as f64)
                .sum::<f64>()
                / n as f64;
            let var = h
                .iter()
                .enumerate()
                .map(|(k, &m)| (val(k) - mean).powi(2) * m as f64)
                .sum::<f64>()
                / n as f64;
            let min = h.iter().position(|&m| m > 0).unwrap_or(0);
            let max = h.iter().rposition(|&m| m > 0).unwrap_or(0);
            // k-th order statistic (0-based) from the cumulative histogram.
            let order = |k: u64| -> f64 {
                let mut acc = 0;
                for (v, &m) in h.iter().enumerate() {
                    acc += m;
                    if acc > k {
                        return val(v);
                    }
                }
                val(max)
            };
            let q = |p: f64| {
                let pos = p * (n - 1) as f64;
                let lo = pos.floor() as u64;
                let a = order(lo);
                let b = order((lo + 1).min(n - 1));
                a + (b - a) * (pos - lo as f64)
            };
            s.min[c] = val(min);
            s.max[c] = val(max);
            s.mean[c] = mean;
            s.std[c] = var.sqrt();
            s.q01[c] = q(0.01);
            s.q10[c] = q(0.10);
            s.q50[c] = q(0.50);
            s.q90[c] = q(0.90);
            s.q99[c] = q(0.99);
        }
        s.count = vec![count];
        s
    }

    fn empty(d: usize) -> Self {
        let z = vec![0.0; d];
        FeatureStats {
            min: z.clone(),
            max: z.clone(),
            mean: z.clone(),
            std: z.clone(),
            count: vec![0],
            q01: z.clone(),
            q10: z.clone(),
            q50: z.clone(),
            q90: z.clone(),
            q99: z,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn symlog_is_linear_near_zero_and_inverted_by_symexp() {
        assert_eq!(symlog(0.0), 0.0);
        assert!((symlog(1e-3) - 1e-3).abs() < 1e-6);
        assert!((symlog(-99.0) + 100f32.ln()).abs() < 1e-5);
        for x in [-250.0f32, -3.5, -0.2, 0.0, 0.7, 12.0, 400.0] {
            assert!(
                (symexp(symlog(x)) - x).abs() <= 1e-4 * x.abs().max(1.0),
                "{x}"
            );
        }
    }

    use super::*;

    #[test]
    fn column_stats_match_numpy() {
        // numpy: x = [1, 2, 3, 4]; mean 2.5, std (ddof=0) sqrt(1.25) = 1.1180..., quantile(x, .5) = 2.5,
        // quantile(x, .1) = 1 + 0.3*(2-1) = 1.3, quantile(x, .99) = 3 + 0.97*(4-3) = 3.97.
        let s = FeatureStats::from_columns(&[vec![4.0, 1.0, 3.0, 2.0]]);
        assert_eq!(s.min, vec![1.0]);
        assert_eq!(s.max, vec![4.0]);
        assert!((s.mean[0] - 2.5).abs() < 1e-12);
        assert!((s.std[0] - 1.25f64.sqrt()).abs() < 1e-12);
        assert!((s.q50[0] - 2.5).abs() < 1e-12);
        assert!((s.q10[0] - 1.3).abs() < 1e-12);
        assert!((s.q99[0] - 3.97).abs() < 1e-12);
        assert_eq!(s.count, vec![4]);
    }

    #[test]
    fn histogram_stats_equal_column_stats() {
        let pixels: Vec<u8> = (0..1000u32).map(|i| ((i * 37) % 251) as u8).collect();
        let mut h = [0u64; 256];
        for &p in &pixels {
            h[p as usize] += 1;
        }
        let a = FeatureStats::from_histograms(&[h]);
        let b = FeatureStats::from_columns(&[pixels.iter().map(|&p| p as f64 / 255.0).collect()]);
        for (x, y) in [
            (a.mean[0], b.mean[0]),
            (a.std[0], b.std[0]),
            (a.q10[0], b.q10[0]),
            (a.q99[0], b.q99[0]),
            (a.min[0], b.min[0]),
        ] {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
    }
}
