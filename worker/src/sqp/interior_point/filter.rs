//! The filter of the line search (Wächter and Biegler's section 2.3, IPOPT's constants): which
//! trial points it takes, and when it is reset.

use super::Point;

/// Filter margins (γ_θ, γ_φ), the Armijo fraction (η_φ), the switching condition (δ, s_θ,
/// s_φ), the minimum step factor (γ_α), and θ_max, θ_min relative to max(1, θ₀).
const GAMMA_THETA: f64 = 1e-5;
const GAMMA_PHI: f64 = 1e-8;
const ETA_PHI: f64 = 1e-8;
const SWITCH_DELTA: f64 = 1.0;
const SWITCH_S_THETA: f64 = 1.1;
const SWITCH_S_PHI: f64 = 2.3;
const GAMMA_ALPHA: f64 = 0.05;
const THETA_MAX_FACTOR: f64 = 1e4;
const THETA_MIN_FACTOR: f64 = 1e-4;
/// IPOPT's filter reset: after this many iterations in a row whose last trial the filter
/// rejected, the filter holds back progress more than it guards against cycling, and is
/// emptied; at most `MAX_RESETS` times.
const RESET_TRIGGER: usize = 5;
const MAX_RESETS: usize = 5;

/// Why a trial point was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Rejection {
    /// Too little decrease of θ or φ against the current iterate, or θ above θ_max.
    Decrease,
    /// Dominated by an entry of the filter.
    Filter,
}

pub(super) struct Filter {
    /// (θ, φ) pairs no trial may dominate.
    entries: Vec<(f64, f64)>,
    theta_max: f64,
    theta_min: f64,
    /// Iterations in a row whose last rejected trial the filter rejected, and resets so far.
    blocked: usize,
    resets: usize,
}

impl Filter {
    /// The filter of a solve whose start has constraint violation `theta0`.
    pub(super) fn new(theta0: f64) -> Self {
        Self {
            entries: Vec::new(),
            theta_max: THETA_MAX_FACTOR * theta0.max(1.0),
            theta_min: THETA_MIN_FACTOR * theta0.max(1.0),
            blocked: 0,
            resets: 0,
        }
    }

    /// Whether (θ, φ) is acceptable to the filter: not dominated by any of its entries.
    pub(super) fn admits(&self, theta: f64, phi: f64) -> bool {
        self.entries.iter().all(|&(t, p)| theta < t || phi < p)
    }

    /// A new barrier problem starts with an empty filter.
    pub(super) fn clear(&mut self) {
        self.entries.clear();
    }

    /// Bar the region of (θ, φ) itself, as on entering the restoration.
    pub(super) fn bar(&mut self, theta: f64, phi: f64) {
        self.entries.push((theta, phi));
    }

    /// After an accepted step from (θ, φ): bar the region it left unless Armijo took it, and
    /// apply the reset heuristic.
    pub(super) fn after_step(
        &mut self,
        (theta, phi): (f64, f64),
        armijo: bool,
        last: Option<Rejection>,
    ) {
        self.blocked = if last == Some(Rejection::Filter) {
            self.blocked + 1
        } else {
            0
        };
        if self.blocked >= RESET_TRIGGER && self.resets < MAX_RESETS {
            self.entries.clear();
            self.resets += 1;
            self.blocked = 0;
        }
        if !armijo {
            self.entries
                .push(((1.0 - GAMMA_THETA) * theta, phi - GAMMA_PHI * theta));
        }
    }

    /// The acceptance test of the trial points from the current iterate (θ, φ) along a
    /// direction of barrier slope ∇φᵀd.
    pub(super) fn test(&self, current: &Point, slope: f64) -> Acceptance<'_> {
        Acceptance {
            filter: self,
            theta: current.theta,
            phi: current.phi,
            slope,
        }
    }
}

pub(super) struct Acceptance<'a> {
    filter: &'a Filter,
    theta: f64,
    phi: f64,
    slope: f64,
}

impl Acceptance<'_> {
    /// The switching condition: the step promises enough decrease of φ against θ that φ
    /// alone (Armijo) decides.
    fn switching(&self, alpha: f64) -> bool {
        self.theta <= self.filter.theta_min
            && self.slope < 0.0
            && alpha * (-self.slope).powf(SWITCH_S_PHI)
                > SWITCH_DELTA * self.theta.powf(SWITCH_S_THETA)
    }

    /// The shortest step worth trying before the restoration.
    pub(super) fn alpha_min(&self) -> f64 {
        let (theta, slope) = (self.theta, self.slope);
        GAMMA_ALPHA
            * if slope < 0.0 {
                let mut a = GAMMA_THETA.min(GAMMA_PHI * theta / -slope);
                if theta <= self.filter.theta_min {
                    a = a.min(
                        SWITCH_DELTA * theta.powf(SWITCH_S_THETA) / (-slope).powf(SWITCH_S_PHI),
                    );
                }
                a
            } else {
                GAMMA_THETA
            }
    }

    /// Whether the trial point for step length α is taken (`Ok`: whether by Armijo).
    pub(super) fn check(&self, trial: &Point, alpha: f64) -> Result<bool, Rejection> {
        if !(trial.theta.is_finite() && trial.phi.is_finite())
            || trial.theta > self.filter.theta_max
        {
            return Err(Rejection::Decrease);
        }
        let armijo = self.switching(alpha);
        let decreases = if armijo {
            trial.phi <= self.phi + ETA_PHI * alpha * self.slope
        } else {
            trial.theta <= (1.0 - GAMMA_THETA) * self.theta
                || trial.phi <= self.phi - GAMMA_PHI * self.theta
        };
        if !decreases {
            return Err(Rejection::Decrease);
        }
        if !self.filter.admits(trial.theta, trial.phi) {
            return Err(Rejection::Filter);
        }
        Ok(armijo)
    }
}
