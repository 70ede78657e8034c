//! Small statistics on slices: correlations, AUROC, least squares, Wilson interval.
//!
//! All functions return `None` where the quantity is undefined (too few
//! points, a constant input, mismatched lengths, non-finite numbers) instead
//! of NaN.

use crate::MetricsError;

fn all_finite(x: &[f64]) -> bool {
    x.iter().all(|v| v.is_finite())
}

/// Exactly constant (all entries equal); the mean of such a slice may differ
/// from its entries by rounding, so this is tested directly.
fn is_constant(x: &[f64]) -> bool {
    x.iter().all(|v| *v == x[0])
}

/// Arithmetic mean; `None` for an empty slice.
pub fn mean(x: &[f64]) -> Option<f64> {
    if x.is_empty() {
        None
    } else {
        Some(x.iter().sum::<f64>() / x.len() as f64)
    }
}

/// Mean of the defined entries; `None` if none is defined.
pub fn mean_defined<I: IntoIterator<Item = Option<f64>>>(x: I) -> Option<f64> {
    let v: Vec<f64> = x.into_iter().flatten().collect();
    mean(&v)
}

/// Ranks `1..=n` of `x`, ties get the average of the ranks they span
/// (scipy's `rankdata(method="average")`).
pub fn average_ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut ranks = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        // positions i..=j (0-based) share ranks i+1 ..= j+1, average (i + j)/2 + 1
        let r = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            ranks[k] = r;
        }
        i = j + 1;
    }
    ranks
}

/// Pearson correlation
/// `r = sum (x_i - x̄)(y_i - ȳ) / sqrt(sum (x_i - x̄)^2 · sum (y_i - ȳ)^2)`.
///
/// `None` when the lengths differ, `n < 2`, a value is not finite, or either
/// input is constant (zero variance).
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len()
        || x.len() < 2
        || !all_finite(x)
        || !all_finite(y)
        || is_constant(x)
        || is_constant(y)
    {
        return None;
    }
    let mx = mean(x)?;
    let my = mean(y)?;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        let (dx, dy) = (a - mx, b - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    if sxx <= 0.0 || syy <= 0.0 {
        return None;
    }
    Some((sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
}

/// Spearman rank correlation: the Pearson correlation of the average ranks
/// (ties get average ranks, as scipy's `spearmanr`). `None` as for [`pearson`].
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || !all_finite(x) || !all_finite(y) {
        return None;
    }
    pearson(&average_ranks(x), &average_ranks(y))
}

/// Kendall's tau-b: `(n_c - n_d) / sqrt((n_0 - n_1)(n_0 - n_2))`, with `n_c`/`n_d`
/// the concordant/discordant pairs, `n_0 = n(n-1)/2`, and `n_1`/`n_2` the pairs
/// tied in `x`/`y` (scipy's `kendalltau`, variant b). O(n²).
///
/// `None` when the lengths differ, `n < 2`, a value is not finite, or either
/// input is constant.
pub fn kendall_tau_b(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 2 || !all_finite(x) || !all_finite(y) {
        return None;
    }
    let n = x.len();
    let (mut nc, mut nd, mut tx, mut ty) = (0u64, 0u64, 0u64, 0u64);
    for i in 0..n {
        for j in (i + 1)..n {
            let dx = x[i] - x[j];
            let dy = y[i] - y[j];
            if dx == 0.0 {
                tx += 1;
            }
            if dy == 0.0 {
                ty += 1;
            }
            let s = dx * dy;
            if s > 0.0 {
                nc += 1;
            } else if s < 0.0 {
                nd += 1;
            }
        }
    }
    let n0 = (n * (n - 1) / 2) as u64;
    let denom = ((n0 - tx) as f64 * (n0 - ty) as f64).sqrt();
    if denom <= 0.0 {
        return None;
    }
    Some(((nc as f64 - nd as f64) / denom).clamp(-1.0, 1.0))
}

/// Area under the ROC curve of `scores` for `labels` (true = positive):
/// `AUROC = (1 / (P·N)) sum_{i pos} sum_{j neg} (1[s_i > s_j] + ½·1[s_i = s_j])`,
/// the probability that a random positive scores above a random negative,
/// ties counting one half (the Mann-Whitney U statistic divided by `P·N`).
///
/// `None` when the lengths differ, a score is not finite, or there is no
/// positive or no negative.
pub fn auroc(scores: &[f64], labels: &[bool]) -> Option<f64> {
    if scores.len() != labels.len() || !all_finite(scores) {
        return None;
    }
    let ranks = average_ranks(scores);
    let p = labels.iter().filter(|&&l| l).count();
    let n = labels.len() - p;
    if p == 0 || n == 0 {
        return None;
    }
    let rank_sum: f64 = ranks
        .iter()
        .zip(labels)
        .filter(|(_, &l)| l)
        .map(|(r, _)| r)
        .sum();
    let u = rank_sum - (p * (p + 1)) as f64 / 2.0;
    Some(u / (p as f64 * n as f64))
}

/// Least-squares line `y ≈ a + b·x`; returns `(a, b)`.
/// `b = sum (x_i - x̄)(y_i - ȳ) / sum (x_i - x̄)^2`, `a = ȳ - b·x̄`.
///
/// `None` when the lengths differ, `n < 2`, a value is not finite or `x` is constant.
pub fn least_squares_line(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    if x.len() != y.len() || x.len() < 2 || !all_finite(x) || !all_finite(y) || is_constant(x) {
        return None;
    }
    let mx = mean(x)?;
    let my = mean(y)?;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
    }
    if sxx <= 0.0 {
        return None;
    }
    let b = sxy / sxx;
    Some((my - b * mx, b))
}

/// Least-squares slope of `y` against `x` (see [`least_squares_line`]).
pub fn least_squares_slope(x: &[f64], y: &[f64]) -> Option<f64> {
    least_squares_line(x, y).map(|(_, b)| b)
}

/// Wilson score interval for a success rate `p̂ = k / n`:
/// `(p̂ + z²/2n ± z·sqrt(p̂(1-p̂)/n + z²/4n²)) / (1 + z²/n)`; `z = 1.96` gives 95 %.
/// Returns `(low, high)`, clamped to `[0, 1]`.
///
/// Errors when `n == 0`, `successes > n`, or `z` is not finite and positive.
pub fn wilson_interval(successes: u64, n: u64, z: f64) -> Result<(f64, f64), MetricsError> {
    let bad = |reason: String| MetricsError::InvalidArgument {
        function: "wilson_interval",
        reason,
    };
    if n == 0 {
        return Err(bad("no trials (n = 0)".to_string()));
    }
    if successes > n {
        return Err(bad(format!("{successes} successes out of {n} trials")));
    }
    if !z.is_finite() || z <= 0.0 {
        return Err(bad(format!("z must be finite and > 0, got {z}")));
    }
    let nf = n as f64;
    let p = successes as f64 / nf;
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let center = p + z2 / (2.0 * nf);
    let half = z * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    Ok((
        ((center - half) / denom).clamp(0.0, 1.0),
        ((center + half) / denom).clamp(0.0, 1.0),
    ))
}

/// Mean of `x` with its normal interval `mean ± z·sd/sqrt(n)` (sample standard deviation;
/// zero width for a single value): `(mean, (low, high))`; `z = 1.96` gives 95 %. `None` for
/// an empty slice.
pub fn mean_normal_interval(x: &[f64], z: f64) -> Option<(f64, (f64, f64))> {
    let m = mean(x)?;
    let n = x.len() as f64;
    let var = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let half = z * (var / n).sqrt();
    Some((m, (m - half, m + half)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_normal_interval_hand_computed() {
        // [1, 2, 3]: mean 2, sample sd 1, half width 1.96 / sqrt(3) = 1.131607...
        let (m, (lo, hi)) = mean_normal_interval(&[1.0, 2.0, 3.0], 1.96).unwrap();
        assert!(close(m, 2.0) && close(hi - m, 1.96 / 3f64.sqrt()) && close(m - lo, hi - m));
        assert_eq!(mean_normal_interval(&[4.0], 1.96), Some((4.0, (4.0, 4.0))));
        assert_eq!(mean_normal_interval(&[], 1.96), None);
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn ranks_average_ties() {
        // sorted: 1.0 (rank 1), 2.0, 2.0 (ranks 2,3 -> 2.5), 5.0 (rank 4)
        assert_eq!(
            average_ranks(&[2.0, 1.0, 5.0, 2.0]),
            vec![2.5, 1.0, 4.0, 2.5]
        );
    }

    #[test]
    fn pearson_hand_computed() {
        // x = 1,2,3 (mean 2), y = 1,3,2 (mean 2): dx = -1,0,1, dy = -1,1,0
        // sxy = 1 + 0 + 0 = 1, sxx = 2, syy = 2 -> r = 1/2
        assert!(close(
            pearson(&[1.0, 2.0, 3.0], &[1.0, 3.0, 2.0]).unwrap(),
            0.5
        ));
        assert_eq!(pearson(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        // 0.1 * 10 / 10 != 0.1 in floating point; still constant
        assert_eq!(
            pearson(
                &[0.1; 10],
                &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
            ),
            None
        );
        assert_eq!(pearson(&[1.0], &[1.0]), None);
        assert_eq!(pearson(&[1.0, 2.0], &[1.0]), None);
        assert_eq!(pearson(&[1.0, f64::NAN], &[1.0, 2.0]), None);
    }

    #[test]
    fn spearman_hand_computed_with_ties() {
        // y = 0.1, 0.3, 0.3, 0.2 -> ranks 1, 3.5, 3.5, 2; x ranks 1,2,3,4 (mean 2.5)
        // dx = -1.5,-0.5,0.5,1.5; dy = -1.5,1,1,-0.5 (mean 2.5)
        // sxy = 2.25 - 0.5 + 0.5 - 0.75 = 1.5; sxx = 5; syy = 2.25+1+1+0.25 = 4.5
        // rho = 1.5 / sqrt(22.5) = 0.316227766...
        let r = spearman(&[0.0, 1.0, 2.0, 3.0], &[0.1, 0.3, 0.3, 0.2]).unwrap();
        assert!(close(r, 1.5 / 22.5f64.sqrt()), "{r}");
        // monotone but non-linear -> exactly 1
        assert!(close(
            spearman(&[1.0, 2.0, 3.0], &[1.0, 10.0, 100.0]).unwrap(),
            1.0
        ));
    }

    #[test]
    fn kendall_tau_b_hand_computed() {
        // x = 0.9, 0.8, 0.2, 0.8 ; y = 1, 1, 0, 0
        // pairs (i,j): (0,1) dx=.1 dy=0 tie y; (0,2) dx=.7 dy=1 C; (0,3) dx=.1 dy=1 C;
        // (1,2) dx=.6 dy=1 C; (1,3) dx=0 dy=1 tie x; (2,3) dx=-.6 dy=0 tie y
        // nc = 3, nd = 0, n0 = 6, n1 (x ties) = 1, n2 (y ties) = 2
        // tau_b = 3 / sqrt(5 * 4) = 0.670820393...
        let t = kendall_tau_b(&[0.9, 0.8, 0.2, 0.8], &[1.0, 1.0, 0.0, 0.0]).unwrap();
        assert!(close(t, 3.0 / 20f64.sqrt()), "{t}");
        assert_eq!(kendall_tau_b(&[0.1, 0.2], &[1.0, 1.0]), None);
        assert!(close(
            kendall_tau_b(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap(),
            -1.0
        ));
    }

    #[test]
    fn auroc_hand_computed_with_tie() {
        // positives 0.9, 0.5 ; negatives 0.5, 0.1
        // pairs: (0.9,0.5)=1, (0.9,0.1)=1, (0.5,0.5)=0.5, (0.5,0.1)=1 -> 3.5/4 = 0.875
        let a = auroc(&[0.9, 0.5, 0.5, 0.1], &[true, true, false, false]).unwrap();
        assert!(close(a, 0.875), "{a}");
        assert_eq!(auroc(&[0.9, 0.5], &[true, true]), None);
        assert!(close(auroc(&[0.1, 0.9], &[true, false]).unwrap(), 0.0));
    }

    #[test]
    fn least_squares_hand_computed() {
        // x = 0,1,2 ; y = 1,2,4: x̄ = 1, ȳ = 7/3; sxy = (-1)(-4/3) + 0 + (1)(5/3) = 3; sxx = 2
        // b = 1.5, a = 7/3 - 1.5 = 0.8333...
        let (a, b) = least_squares_line(&[0.0, 1.0, 2.0], &[1.0, 2.0, 4.0]).unwrap();
        assert!(close(b, 1.5) && close(a, 7.0 / 3.0 - 1.5));
        assert_eq!(least_squares_slope(&[1.0, 1.0], &[0.0, 1.0]), None);
    }

    #[test]
    fn wilson_hand_computed() {
        // k = 5, n = 10, z = 2: p = 0.5, z²/n = 0.4, denom = 1.4, centre = 0.5 + 0.2 = 0.7
        // half = 2 * sqrt(0.025 + 4/400) = 2 * sqrt(0.035) = 0.374165738...
        // -> (0.7 ∓ 0.374165738) / 1.4 = (0.232738758, 0.767261242)
        let (lo, hi) = wilson_interval(5, 10, 2.0).unwrap();
        let half = 2.0 * 0.035f64.sqrt();
        assert!(close(lo, (0.7 - half) / 1.4) && close(hi, (0.7 + half) / 1.4));
        let (lo, hi) = wilson_interval(0, 20, 1.96).unwrap();
        assert_eq!(lo, 0.0);
        assert!(hi > 0.1 && hi < 0.2, "{hi}");
        assert!(wilson_interval(0, 0, 1.96).is_err());
        assert!(wilson_interval(3, 2, 1.96).is_err());
        assert!(wilson_interval(1, 2, f64::NAN).is_err());
    }

    #[test]
    fn means() {
        assert_eq!(mean(&[]), None);
        assert_eq!(mean_defined([None, Some(1.0), Some(2.0)]), Some(1.5));
        assert_eq!(mean_defined([None, None]), None);
    }
}
