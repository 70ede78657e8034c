//! Operator profiles: how a scripted teleoperator of a given skill deviates from the ideal
//! controller. The deviations are those of real teleoperation: a position error that drifts
//! (an Ornstein-Uhlenbeck process, so it is correlated over seconds), hesitation pauses,
//! mistakes at set rates, retries, and giving up after failures.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use valuerl_core::OperatorProfile;

/// Parameters of one operator profile. Rates are per opportunity (per grasp, per insertion
/// attempt, ...) unless they say per step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProfileParams {
    /// Stationary standard deviation of the drifting position error (mm).
    pub drift_mm: f32,
    /// Stationary standard deviation of the drifting tilt error (degrees).
    pub tilt_drift_deg: f32,
    /// Correlation time of the drift (steps).
    pub drift_tau_steps: f32,
    /// Largest translation per step when moving freely (mm per step).
    pub speed_mm: f32,
    /// Probability per step of starting a hesitation pause.
    pub pause_rate: f32,
    /// Longest pause (steps); lengths are uniform in `[3, pause_max_steps]`.
    pub pause_max_steps: u32,
    /// Probability that a grasp is attempted before the gripper is aligned.
    pub premature_grasp_rate: f32,
    /// Probability that the precise alignment phase is rushed (a coarse estimate is used).
    pub rush_rate: f32,
    /// Probability that an object is released at a wrong place or pose.
    pub misplace_rate: f32,
    /// Probability of giving up after each failed attempt.
    pub give_up_rate: f32,
}

impl ProfileParams {
    /// The built-in parameters of `profile`. `Policy` uses the expert's (it is only used by the
    /// intervener, who is a skilled human that still corrects imperfectly).
    pub fn of(profile: OperatorProfile) -> Self {
        match profile {
            OperatorProfile::Expert | OperatorProfile::Policy => ProfileParams {
                drift_mm: 0.08,
                tilt_drift_deg: 0.25,
                drift_tau_steps: 30.0,
                speed_mm: 12.0,
                pause_rate: 0.002,
                pause_max_steps: 6,
                premature_grasp_rate: 0.01,
                rush_rate: 0.01,
                misplace_rate: 0.01,
                give_up_rate: 0.0,
            },
            OperatorProfile::Average => ProfileParams {
                drift_mm: 0.3,
                tilt_drift_deg: 0.8,
                drift_tau_steps: 25.0,
                speed_mm: 11.0,
                pause_rate: 0.02,
                pause_max_steps: 12,
                premature_grasp_rate: 0.08,
                rush_rate: 0.12,
                misplace_rate: 0.08,
                give_up_rate: 0.03,
            },
            OperatorProfile::Novice => ProfileParams {
                drift_mm: 0.5,
                tilt_drift_deg: 1.2,
                drift_tau_steps: 20.0,
                speed_mm: 15.0,
                pause_rate: 0.04,
                pause_max_steps: 20,
                premature_grasp_rate: 0.2,
                rush_rate: 0.3,
                misplace_rate: 0.18,
                give_up_rate: 0.06,
            },
        }
    }
}

impl ProfileParams {
    /// The long-run share of an operator's steps spent in hesitation pauses: a free step
    /// starts a pause with probability `r = pause_rate`, and a pause lasts that step plus a
    /// uniform `[3, pause_max_steps]` more (mean `m` in all), so the share is
    /// `r m / ((1 - r) + r m)` (expert 1.1%, average 14.8%, novice 34.2%). Careless attempts
    /// come on top of it in [`valuerl_core::Agent::suboptimal`].
    pub fn hesitation_share(&self) -> f64 {
        let r = f64::from(self.pause_rate);
        let m = 1.0 + (3.0 + f64::from(self.pause_max_steps.max(3))) / 2.0;
        r * m / ((1.0 - r) + r * m)
    }
}

/// The operator's perception and motor noise: drifting offsets, pauses.
#[derive(Debug, Clone)]
pub struct Noise {
    /// Profile parameters.
    pub p: ProfileParams,
    /// Current position error (mm) per axis.
    pub drift: [f32; 3],
    /// Current tilt error (degrees).
    pub tilt: f32,
    pause_left: u32,
}

fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let x: f64 = StandardNormal.sample(rng);
    x as f32
}

impl Noise {
    /// Noise at its stationary distribution.
    pub fn new(p: ProfileParams, rng: &mut ChaCha8Rng) -> Self {
        let drift = [
            normal(rng) * p.drift_mm,
            normal(rng) * p.drift_mm,
            normal(rng) * p.drift_mm * 0.5,
        ];
        let tilt = normal(rng) * p.tilt_drift_deg;
        Noise {
            p,
            drift,
            tilt,
            pause_left: 0,
        }
    }

    /// Advance the drift one step: `x <- a x + sqrt(1 - a^2) sigma n`, `a = exp(-1/tau)`, which
    /// keeps the stationary standard deviation at `sigma`.
    pub fn advance(&mut self, rng: &mut ChaCha8Rng) {
        let a = (-1.0 / self.p.drift_tau_steps.max(1.0)).exp();
        let b = (1.0 - a * a).sqrt();
        for (i, d) in self.drift.iter_mut().enumerate() {
            let s = if i == 2 {
                self.p.drift_mm * 0.5
            } else {
                self.p.drift_mm
            };
            *d = a * *d + b * s * normal(rng);
        }
        self.tilt = a * self.tilt + b * self.p.tilt_drift_deg * normal(rng);
    }

    /// Whether the operator hesitates this step (starting a pause at `pause_rate`).
    pub fn paused(&mut self, rng: &mut ChaCha8Rng) -> bool {
        if self.pause_left > 0 {
            self.pause_left -= 1;
            return true;
        }
        if rng.gen::<f32>() < self.p.pause_rate {
            self.pause_left = rng.gen_range(3..=self.p.pause_max_steps.max(3));
            return true;
        }
        false
    }

    /// Draw a fresh drift (after a retry the operator re-perceives the scene).
    pub fn resample(&mut self, rng: &mut ChaCha8Rng) {
        *self = Noise::new(self.p, rng);
    }
}

/// `true` with probability `p`.
pub fn chance(rng: &mut ChaCha8Rng, p: f32) -> bool {
    rng.gen::<f32>() < p
}

/// A standard normal draw as `f32`.
pub fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    normal(rng)
}
