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
    // Solve for the second derivatives M_i with not-a-knot conditions (third derivative
    // continuous at x_1 and x_{n-2}) by a dense tridiagonal-like system (n is small).
    let h: Vec<f64> = (0..n - 1).map(|i| xs[i + 1] - xs[i]).collect();
    let mut a = vec![vec![0.0; n]; n];
    let mut r = vec![0.0; n];
    // Not-a-knot at the start: h1 M0 - (h0 + h1) M1 + h0 M2 = 0.
    a[0][0] = h[1];
    a[0][1] = -(h[0] + h[1]);
    a[0][2] = h[0];
    for i in 1..n - 1 {
        a[i][i - 1] = h[i - 1];
        a[i][i] = 2.0 * (h[i - 1] + h[i]);
        a[i][i + 1] = h[i];
        r[i] = 6.0 * ((ys[i + 1] - ys[i]) / h[i] - (ys[i] - ys[i - 1]) / h[i - 1]);
    }
    let k = n - 1;
    a[k][k - 2] = h[k - 1];
    a[k][k - 1] = -(h[k - 2] + h[k - 1]);
    a[k][k] = h[k - 2];
    let m = solve(a, r);
    (0..len)
        .map(|t| {
            let x = t as f64;
            // Segment index (clamped for extrapolation).
            let mut i = match xs.iter().position(|&xi| xi > x) {
                Some(0) => 0,
                Some(p) => p - 1,
                None => n - 2,
            };
            i = i.min(n - 2);
            let (x0, x1, hi) = (xs[i], xs[i + 1], h[i]);
            let (a0, b0) = (x1 - x, x - x0);
            m[i] * a0.powi(3) / (6.0 * hi)
                + m[i + 1] * b0.powi(3) / (6.0 * hi)
                + (ys[i] / hi - m[i] * hi / 6.0) * a0
                + (ys[i + 1] / hi - m[i + 1] * hi / 6.0) * b0
        })
        .collect()
}

/// Gaussian elimination with partial pivoting (the systems here are small and well posed).
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .unwrap_or(col);
        a.swap(col, piv);
        b.swap(col, piv);
        let d = a[col][col];
        if d.abs() < 1e-300 {
            continue;
        }
        for row in col + 1..n {
            let f = a[row][col] / d;
            if f != 0.0 {
                let pivot_row = a[col].clone();
                for (x, p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                    *x -= f * p;
                }
                b[row] -= f * b[col];
            }
        }
    }
    let mut x = vec![0.0; n];
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|c| a[row][c] * x[c]).sum();
        x[row] = if a[row][row].abs() < 1e-300 {
            0.0
        } else {
            (b[row] - s) / a[row][row]
        };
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
