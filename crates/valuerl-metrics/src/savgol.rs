//! Savitzky-Golay smoothing, bit-for-bit in method (not in rounding) with
//! scipy's `savgol_filter(x, window_length, polyorder, mode="interp")`.

use crate::params::{check_savgol, Smoothing};
use crate::MetricsError;

/// Hat matrix `H = Q Q^T` of a least-squares polynomial fit of degree `order`
/// on `window` equally spaced points: row `p` holds the weights that give the
/// fitted polynomial's value at point `p` of the window from the window's
/// samples. Row `window / 2` is scipy's `savgol_coeffs(window, order)`
/// (reversed, which is the same since it is symmetric).
///
/// Positions are centred and scaled to `[-1, 1]` and orthonormalised with
/// twice-iterated modified Gram-Schmidt, which keeps the fit well conditioned.
fn hat_matrix(window: usize, order: usize) -> Vec<Vec<f64>> {
    let half = (window / 2) as f64;
    let scale = if half > 0.0 { half } else { 1.0 };
    let xs: Vec<f64> = (0..window).map(|p| (p as f64 - half) / scale).collect();
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(order + 1);
    for k in 0..=order {
        let mut col: Vec<f64> = xs.iter().map(|&x| x.powi(k as i32)).collect();
        for _ in 0..2 {
            for prev in &q {
                let dot: f64 = col.iter().zip(prev).map(|(a, b)| a * b).sum();
                for (c, p) in col.iter_mut().zip(prev) {
                    *c -= dot * p;
                }
            }
        }
        let norm = col.iter().map(|c| c * c).sum::<f64>().sqrt();
        if norm > 1e-12 {
            for c in &mut col {
                *c /= norm;
            }
            q.push(col);
        }
    }
    (0..window)
        .map(|p| {
            (0..window)
                .map(|j| q.iter().map(|col| col[p] * col[j]).sum())
                .collect()
        })
        .collect()
}

/// Savitzky-Golay filter with scipy's `mode="interp"` edges.
///
/// For every frame `i` with a full window (`h <= i < T - h`, `h = window / 2`)
/// the output is the value at the centre of the degree-`order` least-squares
/// polynomial through `values[i-h ..= i+h]`:
/// `y_i = sum_{k=-h}^{h} c_k v_{i+k}` with `c = savgol_coeffs(window, order)`.
/// For the first `h` frames, the polynomial fitted to the first `window` frames
/// is evaluated at frames `0 .. h`; likewise the last `h` frames use the fit
/// to the last `window` frames (scipy's `_fit_edges_polyfit`).
///
/// Short sequences (scipy refuses `window > T` in `interp` mode): the window
/// shrinks to the largest odd length `<= T`; if that is not greater than
/// `order` the order shrinks to `window - 1` as well, which makes the fit
/// interpolating, i.e. the values come back unchanged (so `T <= order + 1`
/// means no smoothing). An empty input gives an empty output.
///
/// Errors when `window` is even or zero, or `order >= window`.
pub fn savgol_filter(
    values: &[f64],
    window: usize,
    order: usize,
) -> Result<Vec<f64>, MetricsError> {
    check_savgol(window, order).map_err(|reason| MetricsError::InvalidArgument {
        function: "savgol_filter",
        reason,
    })?;
    let n = values.len();
    if n == 0 {
        return Ok(Vec::new());
    }
    let mut w = window.min(n);
    if w.is_multiple_of(2) {
        w -= 1;
    }
    let ord = order.min(w - 1);
    if ord + 1 >= w {
        // Interpolating fit: the smoothed curve is the curve itself.
        return Ok(values.to_vec());
    }
    let hat = hat_matrix(w, ord);
    let h = w / 2;
    let dot = |row: &[f64], start: usize| -> f64 {
        row.iter()
            .zip(&values[start..start + w])
            .map(|(c, v)| c * v)
            .sum()
    };
    let mut out = vec![0.0; n];
    for (i, o) in out.iter_mut().enumerate() {
        *o = if i < h {
            dot(&hat[i], 0)
        } else if i + h >= n {
            dot(&hat[i + w - n], n - w)
        } else {
            dot(&hat[h], i - h)
        };
    }
    Ok(out)
}

/// Applies a [`Smoothing`] to a value curve, giving `v~`.
pub fn smooth(values: &[f64], smoothing: &Smoothing) -> Result<Vec<f64>, MetricsError> {
    match *smoothing {
        Smoothing::None => Ok(values.to_vec()),
        Smoothing::SavGol { window, order } => savgol_filter(values, window, order),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_close(a: &[f64], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol, "index {i}: {x} vs {y}");
        }
    }

    #[test]
    fn five_point_quadratic_coefficients_match_textbook() {
        // The classic 5-point quadratic smoothing weights are (-3, 12, 17, 12, -3) / 35.
        let hat = hat_matrix(5, 2);
        let expected = [
            -3.0 / 35.0,
            12.0 / 35.0,
            17.0 / 35.0,
            12.0 / 35.0,
            -3.0 / 35.0,
        ];
        assert_close(&hat[2], &expected, 1e-14);
    }

    #[test]
    fn polynomials_up_to_order_are_preserved_exactly() {
        // A cubic is reproduced by any cubic (or higher) least-squares fit, edges included.
        let v: Vec<f64> = (0..40)
            .map(|t| {
                let x = t as f64 / 10.0;
                0.1 + 0.2 * x - 0.05 * x * x + 0.01 * x * x * x
            })
            .collect();
        let y = savgol_filter(&v, 21, 3).unwrap();
        assert_close(&y, &v, 1e-12);
    }

    #[test]
    fn short_inputs_shrink_the_window() {
        // T = 4 < 21: window shrinks to 3, order to 2 -> interpolating, unchanged.
        let v = [0.1, 0.5, 0.2, 0.9];
        assert_eq!(savgol_filter(&v, 21, 3).unwrap(), v.to_vec());
        // T = 6: window 5, order 3 -> a real fit; a quadratic stays unchanged.
        let q: Vec<f64> = (0..6).map(|t| (t * t) as f64 / 100.0).collect();
        assert_close(&savgol_filter(&q, 21, 3).unwrap(), &q, 1e-14);
        assert!(savgol_filter(&[], 21, 3).unwrap().is_empty());
    }

    #[test]
    fn bad_window_is_an_error() {
        assert!(savgol_filter(&[0.0; 30], 20, 3).is_err());
        assert!(savgol_filter(&[0.0; 30], 3, 3).is_err());
        assert!(savgol_filter(&[0.0; 30], 0, 0).is_err());
    }

    #[test]
    fn matches_scipy_interp_mode() {
        // Golden values from scipy 1.17.1:
        //   import numpy as np
        //   from scipy.signal import savgol_filter
        //   x = np.array([0.0, 0.1, 0.05, 0.3, 0.2, 0.45, 0.4, 0.6, 0.55, 0.8, 0.7])
        //   print(repr(savgol_filter(x, 5, 2, mode="interp")))
        // (interior frames use the weights (-3, 12, 17, 12, -3)/35, e.g. frame 2:
        //  (-3*0 + 12*0.1 + 17*0.05 + 12*0.3 - 3*0.2)/35 = 5.05/35 = 0.1442857...)
        let x = [0.0, 0.1, 0.05, 0.3, 0.2, 0.45, 0.4, 0.6, 0.55, 0.8, 0.7];
        let y = savgol_filter(&x, 5, 2).unwrap();
        let scipy = [
            -0.004285714285714379,
            0.07714285714285703,
            0.1442857142857142,
            0.18428571428571416,
            0.3157142857142855,
            0.347142857142857,
            0.4899999999999997,
            0.5099999999999996,
            0.6528571428571425,
            0.711428571428571,
            0.7271428571428566,
        ];
        assert_close(&y, &scipy, 1e-12);
        assert!((y[2] - 5.05 / 35.0).abs() < 1e-14);
    }

    #[test]
    fn matches_scipy_default_21_3() {
        // Golden values from scipy 1.17.1 (window 21, order 3, the metric default):
        //   t = np.arange(50)
        //   v = np.clip(t/49 + 0.05*np.sin(t*0.7), 0, 1).round(4)
        //   print(repr(savgol_filter(v, 21, 3, mode="interp").tolist()))
        // The first and last 10 frames come from the cubic fitted to the first/last
        // 21 frames, the rest from the centred 21-frame cubic fit.
        let v = [
            0.0, 0.0526, 0.0901, 0.1044, 0.0984, 0.0845, 0.0789, 0.0937, 0.1317, 0.1845, 0.2369,
            0.2739, 0.2876, 0.2813, 0.2674, 0.2621, 0.2776, 0.316, 0.369, 0.4212, 0.4577, 0.4709,
            0.4641, 0.4503, 0.4454, 0.4614, 0.5004, 0.5535, 0.6055, 0.6415, 0.6541, 0.647, 0.6332,
            0.6287, 0.6453, 0.6847, 0.7381, 0.7898, 0.8252, 0.8373, 0.8299, 0.8161, 0.812, 0.8292,
            0.8691, 0.9226, 0.9741, 1.0, 1.0, 1.0,
        ];
        let scipy = [
            0.021412384716732548,
            0.04020555241859591,
            0.05831953500351672,
            0.07590079711795963,
            0.09309580340838927,
            0.11005101852127028,
            0.12691290710306735,
            0.14382793380024508,
            0.16094256325926815,
            0.17840326012660115,
            0.19635648904870615,
            0.21286796338672492,
            0.2348455704478557,
            0.26154508009152977,
            0.29001173586138884,
            0.3164535469107511,
            0.3380286041189887,
            0.3541995423340915,
            0.3669474011114696,
            0.37987963386727197,
            0.3965131415495208,
            0.41862278522392393,
            0.4454079110820472,
            0.4738681595292517,
            0.5002202353710297,
            0.5216675057208171,
            0.5377144164759655,
            0.5504276560967565,
            0.5634168028767498,
            0.5801702190258178,
            0.6024094475318653,
            0.6292774109185927,
            0.6577371690094717,
            0.6839908139914916,
            0.7053012749264375,
            0.7212381170317003,
            0.733907061131079,
            0.7474552468126742,
            0.7651971559333016,
            0.7873965675057106,
            0.8099455882789975,
            0.8329476132690088,
            0.8562255893356576,
            0.8796024633388475,
            0.9029011821384816,
            0.9259446925944634,
            0.9485559415666964,
            0.9705578759150837,
            0.991773442499529,
            1.0120255881799356,
        ];
        let y = savgol_filter(&v, 21, 3).unwrap();
        assert_close(&y, &scipy, 1e-12);
    }
}
