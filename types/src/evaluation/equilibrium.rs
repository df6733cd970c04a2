//! The equilibrium x_e of the closed loop, f(x_e, clip(π(x_e))) = 0.
//!
//! At rest the velocities vanish (ẋ = vx, ż = vz), ω = θ̇ = 0 and, with v = 0, v̇x = F/m·sin θ
//! forces θ = 0 (F = 0 would leave v̇z = −g). So x_e = [x, 0, z, 0, 0] with the two equations
//!
//! ```text
//! r(x, z) = [F(x, z)/m − g, ω(x, z)] = 0,   (F, ω) = clip(π([x, 0, z, 0, 0]))
//! ```
//!
//! solved by damped Newton from the target, with a central finite-difference Jacobian (the
//! law is a black box: a network, or a test fixture). If Newton fails, the closed loop is
//! flown from the target for `fallback_horizon` seconds and Newton restarts from where it
//! settled: a stable equilibrium, which is the one the stability time measures.

use serde::{Deserialize, Serialize};
use worker::dynamics::{Control, QuadcopterParams, State, idx};

use super::flight::{FlightSettings, integrate};
use super::law::ControlLaw;
use super::optimality::distance;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EquilibriumSettings {
    /// Converged when max |f(x_e, u)| (m/s², rad/s) is below this.
    pub tolerance: f64,
    pub max_iterations: usize,
    /// Finite-difference step in x and z, m.
    pub fd_step: f64,
    /// Flight length of the fallback, s.
    pub fallback_horizon: f64,
}

impl Default for EquilibriumSettings {
    fn default() -> Self {
        Self {
            tolerance: 1e-10,
            max_iterations: 50,
            fd_step: 1e-6,
            fallback_horizon: 60.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EquilibriumMethod {
    /// Newton from the target.
    Newton,
    /// Newton from the end of a flight from the target.
    FlightThenNewton,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Equilibrium {
    pub state: State,
    /// clip(π(x_e)): about [m g, 0].
    pub control: Control,
    /// ‖x_e − target‖₂ (the paper's Table 1 column).
    pub distance_from_target: f64,
    /// max |f(x_e, clip(π(x_e)))|.
    pub residual: f64,
    pub method: EquilibriumMethod,
    pub iterations: usize,
}

/// `[F/m − g, ω]` at `[x, 0, z, 0, 0]`.
fn residual<L: ControlLaw + ?Sized>(law: &L, params: &QuadcopterParams, p: [f64; 2]) -> [f64; 2] {
    let u = params.clip_control(&law.control(0.0, &rest(p)));
    [u[0] / params.mass - params.gravity, u[1]]
}

fn rest(p: [f64; 2]) -> State {
    let mut x = [0.0; 5];
    x[idx::X] = p[0];
    x[idx::Z] = p[1];
    x
}

fn norm(r: [f64; 2]) -> f64 {
    r[0].abs().max(r[1].abs())
}

/// Central-difference Jacobian of the residual in (x, z).
fn jacobian<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    p: [f64; 2],
    h: f64,
) -> [[f64; 2]; 2] {
    let mut j = [[0.0; 2]; 2];
    for c in 0..2 {
        let (mut plus, mut minus) = (p, p);
        plus[c] += h;
        minus[c] -= h;
        let (rp, rm) = (residual(law, params, plus), residual(law, params, minus));
        for r in 0..2 {
            j[r][c] = (rp[r] - rm[r]) / (2.0 * h);
        }
    }
    j
}

/// Damped Newton from `p`; `Ok((p, iterations))` once the residual is below tolerance.
fn newton<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    mut p: [f64; 2],
    settings: &EquilibriumSettings,
) -> std::result::Result<([f64; 2], usize), String> {
    let mut r = residual(law, params, p);
    for iteration in 0..=settings.max_iterations {
        if norm(r) < settings.tolerance {
            return Ok((p, iteration));
        }
        if iteration == settings.max_iterations {
            break;
        }
        let j = jacobian(law, params, p, settings.fd_step);
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if !det.is_normal() {
            return Err(format!(
                "singular Jacobian {j:?} at (x, z) = {p:?} (a saturated control?)"
            ));
        }
        let step = [
            -(j[1][1] * r[0] - j[0][1] * r[1]) / det,
            -(-j[1][0] * r[0] + j[0][0] * r[1]) / det,
        ];
        // Backtrack until the residual decreases (halving up to 30 times).
        let mut lambda = 1.0;
        loop {
            let trial = [p[0] + lambda * step[0], p[1] + lambda * step[1]];
            let rt = residual(law, params, trial);
            if norm(rt) < norm(r) {
                p = trial;
                r = rt;
                break;
            }
            lambda *= 0.5;
            if lambda < 1e-9 {
                return Err(format!(
                    "no decrease along the Newton direction at (x, z) = {p:?}, residual {:e}",
                    norm(r)
                ));
            }
        }
    }
    Err(format!(
        "residual {:e} after {} iterations",
        norm(r),
        settings.max_iterations
    ))
}

/// Finds the equilibrium of `law` nearest (in Newton's sense) the target.
pub fn equilibrium<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    target: &State,
    settings: &EquilibriumSettings,
    flight: &FlightSettings,
) -> Result<Equilibrium> {
    let finish = |p: [f64; 2], method, iterations| {
        let state = rest(p);
        let control = params.clip_control(&law.control(0.0, &state));
        let f = params.f(&state, &control);
        Equilibrium {
            state,
            control,
            distance_from_target: distance(&state, target),
            residual: f.iter().fold(0.0f64, |m, v| m.max(v.abs())),
            method,
            iterations,
        }
    };
    let start = [target[idx::X], target[idx::Z]];
    let first = match newton(law, params, start, settings) {
        Ok((p, iterations)) => return Ok(finish(p, EquilibriumMethod::Newton, iterations)),
        Err(e) => e,
    };
    tracing::debug!(reason = %first, "equilibrium: Newton from the target failed; flying");
    let settled = integrate(law, params, target, settings.fallback_horizon, flight)?
        .state(settings.fallback_horizon);
    match newton(law, params, [settled[idx::X], settled[idx::Z]], settings) {
        Ok((p, iterations)) => Ok(finish(p, EquilibriumMethod::FlightThenNewton, iterations)),
        Err(second) => Err(Error::Evaluation(format!(
            "no equilibrium: Newton from the target: {first}; from the state a {} s flight settled at ({settled:?}): {second}",
            settings.fallback_horizon
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_difference_jacobian_matches_the_analytic_one() {
        let params = QuadcopterParams::default();
        let m = params.mass;
        let law = move |_t: f64, s: &State| -> Control {
            [
                m * params.gravity + 2.0 * s[0].sin() + 3.0 * s[2] * s[2],
                s[0] * s[2],
            ]
        };
        let (x, z) = (0.3, -0.4);
        let j = jacobian(&law, &params, [x, z], 1e-6);
        let analytic = [[2.0 * x.cos() / m, 6.0 * z / m], [z, x]];
        for r in 0..2 {
            for c in 0..2 {
                assert!(
                    (j[r][c] - analytic[r][c]).abs() < 1e-7,
                    "({r}, {c}): {} vs {}",
                    j[r][c],
                    analytic[r][c]
                );
            }
        }
    }

    #[test]
    fn newton_reports_a_law_without_rest_state() {
        let params = QuadcopterParams::default();
        // Never enough thrust to hover: the residual cannot vanish.
        let law = |_t: f64, _s: &State| -> Control { [1.0, 0.0] };
        let err = newton(&law, &params, [0.0, 0.0], &EquilibriumSettings::default());
        assert!(err.unwrap_err().contains("singular"));
    }
}
