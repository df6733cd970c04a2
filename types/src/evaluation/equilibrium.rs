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
//!
//! Two figures explain the Table 1 columns beside it. The paper ties x_e's distance from the
//! target to the control the policy gives *at* the target, clip(π(x_f)), which the data set
//! there to the mean of the trajectories' final controls. And the stability time at small radii
//! is set by the slowest mode of the closed loop linearised at x_e: once that mode dominates,
//! each tenfold smaller ball costs ln 10 / rate more seconds.
//!
//! The rest-state equations above are the quadcopter's (its vehicle's `QuadcopterParams`), the
//! only problem with a fixed target: the others' goals are sampled, so a network has no one
//! rest state to find. A generic Newton over all nx states would need a nonsingular nx × nx
//! Jacobian, which the quadcopter's free horizontal position does not give, and would move
//! the figures Table 1 compares with; so this stays the quadcopter's.

use serde::{Deserialize, Serialize};
use worker::dynamics::{Control, NX, QuadcopterParams, State, idx};

use super::flight::{FlightSettings, Plant, integrate};
use super::law::ControlLaw;
use super::optimality::distance;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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
    /// clip(π(target)) (N, rad/s): against [m g, 0] it says how far the policy is from resting
    /// at the target. `None` in evaluations stored before it was recorded.
    #[serde(default)]
    pub control_at_target: Option<Control>,
    /// min over the eigenvalues λ of ∂/∂x f(x, clip(π(x))) at x_e of −Re λ, 1/s: the decay
    /// rate of the closed loop's slowest mode (negative when x_e is unstable). `None` in
    /// evaluations stored before it was recorded.
    #[serde(default)]
    pub slowest_decay_rate: Option<f64>,
}

/// clip(π(0, x)) of a law of the quadcopter's state.
fn clipped<L: ControlLaw + ?Sized>(law: &L, params: &QuadcopterParams, x: &State) -> Control {
    let u = law.control(0.0, x);
    params.clip_control(&[u[0], u[1]])
}

/// Central-difference Jacobian of the closed loop f(x, clip(π(x))) at `x` (1/s).
fn closed_loop_jacobian<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    x: &State,
    h: f64,
) -> [[f64; NX]; NX] {
    let closed = |x: &State| params.f(x, &clipped(law, params, x));
    let mut j = [[0.0; NX]; NX];
    for c in 0..NX {
        let (mut plus, mut minus) = (*x, *x);
        plus[c] += h;
        minus[c] -= h;
        let (fp, fm) = (closed(&plus), closed(&minus));
        for r in 0..NX {
            j[r][c] = (fp[r] - fm[r]) / (2.0 * h);
        }
    }
    j
}

/// min −Re λ over the eigenvalues of `j`.
fn slowest_decay_rate(j: &[[f64; NX]; NX]) -> f64 {
    let m = nalgebra::SMatrix::<f64, NX, NX>::from_fn(|r, c| j[r][c]);
    m.complex_eigenvalues()
        .iter()
        .map(|l| -l.re)
        .fold(f64::INFINITY, f64::min)
}

/// `[F/m − g, ω]` at `[x, 0, z, 0, 0]`.
fn residual<L: ControlLaw + ?Sized>(law: &L, params: &QuadcopterParams, p: [f64; 2]) -> [f64; 2] {
    let u = clipped(law, params, &rest(p));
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

/// Finds the equilibrium of `law` nearest (in Newton's sense) the target, `plant`'s goal: the
/// quadcopter's (`plant.problem` is the quadcopter of vehicle `params`).
pub fn equilibrium<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    params: &QuadcopterParams,
    settings: &EquilibriumSettings,
    flight: &FlightSettings,
) -> Result<Equilibrium> {
    let target: State = plant.goal.try_into().map_err(|_| {
        Error::Evaluation(format!(
            "equilibrium: target {:?} is not the quadcopter's {NX} states",
            plant.goal
        ))
    })?;
    let target = &target;
    let finish = |p: [f64; 2], method, iterations| {
        let state = rest(p);
        let control = clipped(law, params, &state);
        let f = params.f(&state, &control);
        let jacobian = closed_loop_jacobian(law, params, &state, settings.fd_step);
        Equilibrium {
            state,
            control,
            distance_from_target: distance(&state, target),
            residual: f.iter().fold(0.0f64, |m, v| m.max(v.abs())),
            method,
            iterations,
            control_at_target: Some(clipped(law, params, target)),
            slowest_decay_rate: Some(slowest_decay_rate(&jacobian)),
        }
    };
    let start = [target[idx::X], target[idx::Z]];
    let first = match newton(law, params, start, settings) {
        Ok((p, iterations)) => return Ok(finish(p, EquilibriumMethod::Newton, iterations)),
        Err(e) => e,
    };
    tracing::debug!(reason = %first, "equilibrium: Newton from the target failed; flying");
    let settled = integrate(law, plant, target, settings.fallback_horizon, flight)?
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
        let law = move |_t: f64, s: &[f64]| -> Vec<f64> {
            vec![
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
        let law = |_t: f64, _s: &[f64]| -> Vec<f64> { vec![1.0, 0.0] };
        let err = newton(&law, &params, [0.0, 0.0], &EquilibriumSettings::default());
        assert!(err.unwrap_err().contains("singular"));
    }

    /// A linear state feedback u = [m g, 0] − K x on the linearised quadcopter at rest: the
    /// closed loop's Jacobian is A − B K, so its finite differences and eigenvalues can be
    /// checked against the ones computed from A and B by hand.
    #[test]
    fn the_closed_loop_jacobian_and_its_slowest_mode_match_the_linear_feedback() {
        let params = QuadcopterParams::default();
        let (m, g, beta) = (params.mass, params.gravity, params.drag);
        // Hover thrust kept away from the bounds; F reacts to z and vz, ω to θ only.
        let (kz, kvz, kth) = (2.0, 3.0, 4.0);
        let law = move |_t: f64, s: &[f64]| -> Vec<f64> {
            vec![
                m * g - kz * s[idx::Z] - kvz * s[idx::VZ],
                -kth * s[idx::THETA],
            ]
        };
        let x_e = [0.0; NX];
        let j = closed_loop_jacobian(&law, &params, &x_e, 1e-6);
        // ẋ = vx; v̇x = F/m sin θ − β vx ≈ g θ − β vx; ż = vz; v̇z = F/m cos θ − g − β vz;
        // θ̇ = ω.
        let mut expected = [[0.0; NX]; NX];
        expected[idx::X][idx::VX] = 1.0;
        expected[idx::VX][idx::VX] = -beta;
        expected[idx::VX][idx::THETA] = g;
        expected[idx::Z][idx::VZ] = 1.0;
        expected[idx::VZ][idx::Z] = -kz / m;
        expected[idx::VZ][idx::VZ] = -kvz / m - beta;
        expected[idx::THETA][idx::THETA] = -kth;
        for r in 0..NX {
            for c in 0..NX {
                assert!(
                    (j[r][c] - expected[r][c]).abs() < 1e-6,
                    "({r}, {c}): {} vs {}",
                    j[r][c],
                    expected[r][c]
                );
            }
        }
        // Block triangular: the eigenvalues are 0 (x has no feedback), −β, −kθ and those of
        // the z block, λ² + (kvz/m + β) λ + kz/m = 0. The slowest is the undamped x.
        assert!(slowest_decay_rate(&j).abs() < 1e-6);
        // The z block alone.
        let mut z_block = [[0.0; NX]; NX];
        z_block[0][1] = 1.0;
        z_block[1][0] = -kz / m;
        z_block[1][1] = -kvz / m - beta;
        for (i, row) in z_block.iter_mut().enumerate().skip(2) {
            row[i] = -10.0;
        }
        let b = kvz / m + beta;
        let disc = b * b - 4.0 * kz / m;
        let slowest = if disc >= 0.0 {
            (b - disc.sqrt()) / 2.0
        } else {
            b / 2.0
        };
        assert!(
            (slowest_decay_rate(&z_block) - slowest).abs() < 1e-9,
            "{} vs {slowest}",
            slowest_decay_rate(&z_block)
        );
    }
}
