//! Cubic-spline interpolation of sparse value predictions (annotation, after the released
//! code: predict every n-th frame, fill in by a cubic spline).

/// Interpolate `(xs[i], ys[i])` (strictly increasing `xs`) at every integer frame
/// `0..len` with a cubic spline using scipy's `CubicSpline` default "not-a-knot" end
/// conditions. With 2 knots the spline is the line through them, with 3 the parabola (as
/// scipy). Frames outside `[xs[0], xs[last]]` are extrapolated by the end polynomials.
pub fn cubic_spline_fill(xs: &[f64], ys: &[f64], len: usize) -> Vec<f64> {
    let n = xs.len().min(ys.len());
    if n == 0 {
        return vec![0.0; len];
    }
    if n == 1 {
        return vec![ys[0]; len];
    }
    if n == 2 {
        let slope = (ys[1] - ys[0]) / (xs[1] - xs[0]);
        return (0..len)
            .map(|t| ys[0] + slope * (t as f64 - xs[0]))
            .collect();
    }
    if n == 3 {
        // The interpolating parabola (Newton form).
        let d1 = (ys[1] - ys[0]) / (xs[1] - xs[0]);
        let d2 = ((ys[2] - ys[1]) / (xs[2] - xs[1]) - d1) / (xs[2] - xs[0]);
        return (0..len)
            .map(|t| {
                let x = t as f64;
                ys[0] + d1 * (x - xs[0]) + d2 * (x - xs[0]) * (x - xs[1])
            })
            .collect();
    }
    // Second derivatives M_i with not-a-knot conditions (third derivative continuous at x_1
    // and x_{n-2}): h1 M0 - (h0 + h1) M1 + h0 M2 = 0 and its mirror at the end, with the
    // interior rows h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1} = r_i. Substituting
    // M0 and M_{n-1} from the end conditions into rows 1 and n-2 leaves a tridiagonal system
    // in M_1..M_{n-2} that is strictly diagonally dominant (the first row's diagonal
    // (h0 + h1)(2 + h0 / h1) exceeds its off-diagonal |h1^2 - h0^2| / h1), so elimination
    // without pivoting is stable: O(n) time and memory, whatever the number of knots.
    let h: Vec<f64> = (0..n - 1).map(|i| xs[i + 1] - xs[i]).collect();
    let k = n - 1;
    let m_inner = n - 2; // unknowns M_1..M_{n-2}
    let mut sub = vec![0.0; m_inner];
    let mut diag = vec![0.0; m_inner];
    let mut sup = vec![0.0; m_inner];
    let mut rhs = vec![0.0; m_inner];
    for i in 1..k {
        let j = i - 1;
        sub[j] = h[i - 1];
        diag[j] = 2.0 * (h[i - 1] + h[i]);
        sup[j] = h[i];
        rhs[j] = 6.0 * ((ys[i + 1] - ys[i]) / h[i] - (ys[i] - ys[i - 1]) / h[i - 1]);
    }
    // M0 = ((h0 + h1) M1 - h0 M2) / h1 into row 1.
    diag[0] += h[0] * (h[0] + h[1]) / h[1];
    sup[0] -= h[0] * h[0] / h[1];
    sub[0] = 0.0;
    // M_k = ((h_{k-2} + h_{k-1}) M_{k-1} - h_{k-1} M_{k-2}) / h_{k-2} into row k-1.
    let last = m_inner - 1;
    diag[last] += h[k - 1] * (h[k - 2] + h[k - 1]) / h[k - 2];
    sub[last] -= h[k - 1] * h[k - 1] / h[k - 2];
    sup[last] = 0.0;
    let inner = solve_tridiagonal(&sub, &diag, &sup, &rhs);
    let mut m = Vec::with_capacity(n);
    m.push(((h[0] + h[1]) * inner[0] - h[0] * inner.get(1).copied().unwrap_or(0.0)) / h[1]);
    m.extend_from_slice(&inner);
    let (a, b) = (inner[last], if last > 0 { inner[last - 1] } else { m[0] });
    m.push(((h[k - 2] + h[k - 1]) * a - h[k - 1] * b) / h[k - 2]);
    // Frames in increasing order: the segment index only moves forward.
    let mut p = 0; // first knot strictly right of the frame
    (0..len)
        .map(|t| {
            let x = t as f64;
            while p < n && xs[p] <= x {
                p += 1;
            }
            // Segment index (clamped for extrapolation).
            let i = p.saturating_sub(1).min(n - 2);
            let (x0, x1, hi) = (xs[i], xs[i + 1], h[i]);
            let (a0, b0) = (x1 - x, x - x0);
            m[i] * a0.powi(3) / (6.0 * hi)
                + m[i + 1] * b0.powi(3) / (6.0 * hi)
                + (ys[i] / hi - m[i] * hi / 6.0) * a0
                + (ys[i + 1] / hi - m[i + 1] * hi / 6.0) * b0
        })
        .collect()
}

/// The Thomas algorithm for a tridiagonal system `sub[i] x[i-1] + diag[i] x[i] + sup[i]
/// x[i+1] = rhs[i]` (`sub[0]` and `sup[last]` unused), for diagonally dominant systems.
fn solve_tridiagonal(sub: &[f64], diag: &[f64], sup: &[f64], rhs: &[f64]) -> Vec<f64> {
    let n = diag.len();
    let mut c = vec![0.0; n];
    let mut d = vec![0.0; n];
    for i in 0..n {
        let below = if i > 0 { sub[i] } else { 0.0 };
        let denom = diag[i] - below * if i > 0 { c[i - 1] } else { 0.0 };
        c[i] = if i + 1 < n { sup[i] / denom } else { 0.0 };
        d[i] = (rhs[i] - below * if i > 0 { d[i - 1] } else { 0.0 }) / denom;
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        x[i] = d[i] - if i + 1 < n { c[i] * x[i + 1] } else { 0.0 };
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reproduces_cubics_exactly() {
        // Not-a-knot splines reproduce any cubic polynomial exactly.
        let f = |x: f64| 0.5 + 0.01 * x - 0.0003 * x * x + 0.000002 * x * x * x;
        let xs: Vec<f64> = vec![0.0, 10.0, 20.0, 30.0, 40.0, 47.0];
        let ys: Vec<f64> = xs.iter().map(|&x| f(x)).collect();
        let out = cubic_spline_fill(&xs, &ys, 48);
        for (t, v) in out.iter().enumerate() {
            assert!(
                (v - f(t as f64)).abs() < 1e-9,
                "t {t}: {v} vs {}",
                f(t as f64)
            );
        }
    }

    #[test]
    fn matches_scipy() {
        // python3 -c "from scipy.interpolate import CubicSpline; import numpy as np;
        //   print(CubicSpline([0,10,20,30,35],[0.1,0.3,0.2,0.6,0.65])(np.array([5,15,25,33,36])))"
        // scipy 1.17.1: [0.31842105 0.20657895 0.38026316 0.66375789 0.62122105]
        let xs = [0.0, 10.0, 20.0, 30.0, 35.0];
        let ys = [0.1, 0.3, 0.2, 0.6, 0.65];
        let out = cubic_spline_fill(&xs, &ys, 37);
        for (t, want) in [
            (5, 0.31842105),
            (15, 0.20657895),
            (25, 0.38026316),
            (33, 0.66375789),
            (36, 0.62122105),
        ] {
            assert!((out[t] - want).abs() < 1e-7, "t {t}: {} vs {want}", out[t]);
        }
        for (x, y) in xs.iter().zip(ys) {
            assert!((out[*x as usize] - y).abs() < 1e-12);
        }
    }

    /// Uniform spacing (where the end conditions alone would put a zero on the diagonal)
    /// and many knots: still exact on a cubic, in linear time.
    #[test]
    fn many_uniform_knots_reproduce_a_cubic() {
        let f = |x: f64| 1.0 - 2e-4 * x + 3e-8 * x * x - 1e-12 * x * x * x;
        let xs: Vec<f64> = (0..20_000).map(|i| (i * 5) as f64).collect();
        let ys: Vec<f64> = xs.iter().map(|&x| f(x)).collect();
        let len = 100_000;
        let out = cubic_spline_fill(&xs, &ys, len);
        for t in (0..len).step_by(997) {
            assert!((out[t] - f(t as f64)).abs() < 1e-8, "t {t}");
        }
        let four = cubic_spline_fill(&[0.0, 2.0, 4.0, 6.0], &[1.0, 0.0, 2.0, 5.0], 7);
        assert!((four[6] - 5.0).abs() < 1e-12 && (four[2] - 0.0).abs() < 1e-12);
    }

    #[test]
    fn few_knots() {
        assert_eq!(
            cubic_spline_fill(&[0.0, 4.0], &[0.0, 1.0], 5),
            vec![0.0, 0.25, 0.5, 0.75, 1.0]
        );
        let p = cubic_spline_fill(&[0.0, 1.0, 2.0], &[0.0, 1.0, 4.0], 4);
        assert!((p[3] - 9.0).abs() < 1e-12); // x^2 extrapolated
        assert_eq!(cubic_spline_fill(&[3.0], &[0.7], 3), vec![0.7; 3]);
    }
}
