//! The noise side of consistency training and sampling (§3.2, appendix B):
//! the Karras grid, the discretisation curriculum, Consistency Policy's preconditioning and
//! the one-step Euler solver shared by training and DDIM sampling.

use crate::config::ConsistencyConfig;

/// Karras et al. (2022) grid of `n` noise levels, **descending** from `sigma_max` to
/// `sigma_min`: `sigma_i = (max^(1/rho) + i/(n-1) (min^(1/rho) - max^(1/rho)))^rho`.
/// `n = 1` gives `[sigma_max]`; `n = 0` an empty grid.
pub fn karras_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f64> {
    if n == 0 {
        return Vec::new();
    }
    if n == 1 {
        return vec![sigma_max];
    }
    let (lo, hi) = (sigma_min.powf(1.0 / rho), sigma_max.powf(1.0 / rho));
    (0..n)
        .map(|i| (hi + i as f64 / (n - 1) as f64 * (lo - hi)).powf(rho))
        .collect()
}

/// Discretisation points at training step `step`: N grows linearly from `n_start` to `n_end`
/// over `curriculum_steps` (the release's noise-level curriculum), rounded up.
pub fn curriculum_n(cfg: &ConsistencyConfig, step: u64) -> usize {
    if cfg.curriculum_steps == 0 || step >= cfg.curriculum_steps {
        return cfg.n_end;
    }
    let p = step as f64 / cfg.curriculum_steps as f64;
    let n = cfg.n_start as f64 + p * (cfg.n_end as f64 - cfg.n_start as f64);
    (n.ceil() as usize).clamp(cfg.n_start, cfg.n_end)
}

/// Preconditioning coefficients `(c_skip, c_out, c_in)` at noise level `sigma`
/// (Consistency Policy, Prasad et al. 2024):
/// `c_skip = sd^2 / ((s - s_min)^2 + sd^2)`, `c_out = (s - s_min) sd / sqrt(s^2 + sd^2)`,
/// `c_in = 1 / sqrt(s^2 + sd^2)`. At `s = s_min`, `c_skip = 1` and `c_out = 0`.
pub fn precondition(sigma: f64, sigma_min: f64, sigma_data: f64) -> (f64, f64, f64) {
    let sd2 = sigma_data * sigma_data;
    let d = sigma - sigma_min;
    let c_skip = sd2 / (d * d + sd2);
    let c_out = d * sigma_data / (sigma * sigma + sd2).sqrt();
    let c_in = 1.0 / (sigma * sigma + sd2).sqrt();
    (c_skip, c_out, c_in)
}

/// The probability-flow ODE's Euler step from `sigma` to `sigma_next` given the clean
/// estimate `x0`: `x + (sigma_next - sigma) (x - x0) / sigma = x0 + (sigma_next / sigma)(x - x0)`.
/// Deterministic DDIM in the sigma parameterisation is this step.
pub fn euler_step(x: &[f32], x0: &[f32], sigma: f64, sigma_next: f64) -> Vec<f32> {
    let r = (sigma_next / sigma) as f32;
    x.iter().zip(x0).map(|(&x, &c)| c + r * (x - c)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn karras_grid_hand_values() {
        // n = 3, sigma_min 0.002, sigma_max 80, rho 7; the middle point is
        // ((80^(1/7) + 0.002^(1/7)) / 2)^7 = ((1.8698 + 0.4115) / 2)^7 = 2.5152 (computed with
        // python: ((80**(1/7) + 0.002**(1/7)) / 2) ** 7).
        let s = karras_sigmas(3, 0.002, 80.0, 7.0);
        assert_eq!(s.len(), 3);
        assert!((s[0] - 80.0).abs() < 1e-9);
        assert!((s[1] - 2.515_2).abs() < 1e-3, "{}", s[1]);
        assert!((s[2] - 0.002).abs() < 1e-12);
        assert_eq!(karras_sigmas(1, 0.002, 80.0, 7.0), vec![80.0]);
        assert!(karras_sigmas(0, 0.002, 80.0, 7.0).is_empty());
        let g = karras_sigmas(80, 0.002, 80.0, 7.0);
        assert!(g.windows(2).all(|w| w[0] > w[1]));
    }

    #[test]
    fn curriculum_grows_from_2_to_80() {
        let c = ConsistencyConfig::default();
        assert_eq!(curriculum_n(&c, 0), 2);
        // Halfway: 2 + 0.5 * 78 = 41.
        assert_eq!(curriculum_n(&c, 5_000), 41);
        assert_eq!(curriculum_n(&c, 10_000), 80);
        assert_eq!(curriculum_n(&c, 1_000_000), 80);
    }

    #[test]
    fn preconditioning_boundary_condition() {
        let (skip, out, c_in) = precondition(0.002, 0.002, 0.5);
        assert_eq!((skip, out), (1.0, 0.0));
        assert!((c_in - 1.0 / (0.002f64 * 0.002 + 0.25).sqrt()).abs() < 1e-12);
        // At sigma = 80: c_skip = 0.25 / (79.998^2 + 0.25) ~ 3.9e-5, c_out ~ 0.5.
        let (skip, out, _) = precondition(80.0, 0.002, 0.5);
        assert!(skip < 4e-5 && (out - 0.5).abs() < 1e-3);
    }

    #[test]
    fn euler_step_lands_on_x0_at_zero_noise() {
        let x = [1.0, -2.0];
        let x0 = [0.5, 0.5];
        assert_eq!(euler_step(&x, &x0, 2.0, 0.0), vec![0.5, 0.5]);
        assert_eq!(euler_step(&x, &x0, 2.0, 1.0), vec![0.75, -0.75]);
    }
}
