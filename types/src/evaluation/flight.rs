//! Closed-loop flight: ẋ = f(x, clip(π(t, x ⊕ goal))) from an initial state, integrated by
//! ode_solvers' Dopri5 (Dormand–Prince 5(4), adaptive step, 4th-order dense output) on a
//! dynamic-size state, for any problem's `dynamics`; the law sees the goal only where the
//! problem's goals are sampled.
//!
//! The state is augmented with the running cost of each clipped control, `∫(uᵢ − rᵢ)² dt`
//! with the objective's reference rᵢ, so the objective of a flight is integrated to the same
//! tolerance as the flight itself rather than by quadrature of sampled controls.

use ode_solvers::continuous_output_model::ContinuousOutputModel;
use ode_solvers::{DVector, Dopri5, OutputType, System};
use serde::{Deserialize, Serialize};
use worker::problem::{Goal, ObjectiveSpec, Problem};

use super::law::ControlLaw;
use crate::error::{Error, Result};

/// The state, then `∫(uᵢ − rᵢ)² dt` per control.
type Augmented = DVector<f64>;

/// What a flight flies through: a problem's dynamics and control bounds, the objective whose
/// running cost it integrates, and the goal.
#[derive(Clone, Copy)]
pub struct Plant<'a> {
    pub problem: &'a dyn Problem,
    pub objective: &'a ObjectiveSpec,
    /// The goal of this flight (the problem's target where it is fixed).
    pub goal: &'a [f64],
    /// Whether the law's input holds the goal after the state (sampled goals).
    goal_input: bool,
}

impl<'a> Plant<'a> {
    pub fn new(problem: &'a dyn Problem, objective: &'a ObjectiveSpec, goal: &'a [f64]) -> Self {
        Self {
            problem,
            objective,
            goal,
            goal_input: matches!(problem.spec().goal, Goal::Sampled { .. }),
        }
    }

    /// The law's input at state `x`: `x`, then the goal where goals are sampled.
    pub fn law_input(&self, x: &[f64]) -> Vec<f64> {
        let goal: &[f64] = if self.goal_input { self.goal } else { &[] };
        x.iter().chain(goal).copied().collect()
    }

    /// `u` clipped to the problem's control bounds.
    pub fn clip(&self, mut u: Vec<f64>) -> Vec<f64> {
        for (v, c) in u.iter_mut().zip(&self.problem.spec().controls) {
            *v = v.clamp(c.lower, c.upper);
        }
        u
    }

    /// clip(π(t, x ⊕ goal)).
    pub fn control<L: ControlLaw + ?Sized>(&self, law: &L, t: f64, x: &[f64]) -> Vec<f64> {
        self.clip(law.control(t, &self.law_input(x)))
    }
}

/// Integrator settings. The defaults, relative tolerance 1e-8 and absolute tolerance 1e-10
/// (per component, on the state in m, m/s, rad and the cost integrals in N²·s, rad²/s), keep
/// the flown final state and cost far below the discretisation error of the optimiser's
/// 30-node transcription that they are compared with.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FlightSettings {
    pub rtol: f64,
    pub atol: f64,
    /// Cap on integrator steps per flight; an exhausted cap fails the flight.
    pub max_steps: u32,
}

impl Default for FlightSettings {
    fn default() -> Self {
        Self {
            rtol: 1e-8,
            atol: 1e-10,
            max_steps: 1_000_000,
        }
    }
}

/// A flight sampled on a uniform grid `t_k = k·dt`, `k = 0..=n`, ending exactly at `t_end`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Flight {
    pub t: Vec<f64>,
    /// The nx states per sample.
    pub x: Vec<Vec<f64>>,
    /// The clipped controls applied at the sampled states, nu per sample.
    pub u: Vec<Vec<f64>>,
    pub dt: f64,
    /// `∫(uᵢ − rᵢ)² dt` per control over `[0, t_end]`, of the clipped controls, with the
    /// objective's reference rᵢ.
    pub control_integrals: Vec<f64>,
    /// Accepted integrator steps.
    pub steps: u32,
}

impl Flight {
    pub fn final_state(&self) -> &[f64] {
        self.x
            .last()
            .expect("a flight has at least its initial point")
    }

    pub fn final_time(&self) -> f64 {
        *self
            .t
            .last()
            .expect("a flight has at least its initial point")
    }

    /// J of `objective` on this flight: `time_weight · T + Σᵢ wᵢ ∫(uᵢ − rᵢ)² dt` with
    /// `T = t_end` (the quadcopter's QOC `∫(F² + ω²) dt`, TOC `T + α ∫ω² dt`).
    pub fn cost(&self, objective: &ObjectiveSpec) -> f64 {
        let running: f64 = objective
            .control_weights
            .iter()
            .zip(&self.control_integrals)
            .map(|(w, i)| w * i)
            .sum();
        objective.time_weight * self.final_time() + running
    }
}

/// The augmented closed loop: ẋ = f(x, clip(π(t, x ⊕ goal))), then the running costs.
pub(crate) struct ClosedLoop<'a, L: ?Sized> {
    pub(crate) law: &'a L,
    pub(crate) plant: Plant<'a>,
}

impl<L: ControlLaw + ?Sized> System<f64, Augmented> for ClosedLoop<'_, L> {
    fn system(&self, t: f64, y: &Augmented, dy: &mut Augmented) {
        let nx = self.plant.problem.nx();
        let x = &y.as_slice()[..nx];
        let u = self.plant.control(self.law, t, x);
        let dy = dy.as_mut_slice();
        self.plant.problem.dynamics(x, &u, &mut dy[..nx]);
        for ((d, u), r) in dy[nx..]
            .iter_mut()
            .zip(&u)
            .zip(&self.plant.objective.control_reference)
        {
            let e = u - r;
            *d = e * e;
        }
    }
}

/// An integrated flight: the integrator's continuous (dense) output over `[0, t_end]`.
pub(crate) struct Trajectory<'a, L: ?Sized> {
    closed_loop: ClosedLoop<'a, L>,
    model: ContinuousOutputModel<f64, Augmented>,
    t_end: f64,
    steps: u32,
}

impl<L: ControlLaw + ?Sized> Trajectory<'_, L> {
    /// The augmented state at `t ∈ [0, t_end]`.
    fn augmented(&self, t: f64) -> Augmented {
        let t = t.clamp(0.0, self.t_end);
        self.model
            .evaluate(t)
            .expect("t is clamped into the integrated interval")
    }

    pub(crate) fn state(&self, t: f64) -> Vec<f64> {
        let y = self.augmented(t);
        y.as_slice()[..self.closed_loop.plant.problem.nx()].to_vec()
    }

    /// J of `objective` over `[0, t]`: `time_weight · t` plus the weighted running costs
    /// integrated so far.
    pub(crate) fn cost_until(&self, t: f64, objective: &ObjectiveSpec) -> f64 {
        let y = self.augmented(t);
        let running = &y.as_slice()[self.closed_loop.plant.problem.nx()..];
        let weighted: f64 = objective
            .control_weights
            .iter()
            .zip(running)
            .map(|(w, i)| w * i)
            .sum();
        objective.time_weight * t.clamp(0.0, self.t_end) + weighted
    }

    /// Samples the flight on `n` uniform intervals.
    pub(crate) fn sample(&self, n: usize) -> Flight {
        let n = n.max(1);
        let dt = self.t_end / n as f64;
        let mut t = Vec::with_capacity(n + 1);
        let mut x = Vec::with_capacity(n + 1);
        let mut u = Vec::with_capacity(n + 1);
        let plant = &self.closed_loop.plant;
        for k in 0..=n {
            let tk = if k == n { self.t_end } else { k as f64 * dt };
            let xk = self.state(tk);
            u.push(plant.control(self.closed_loop.law, tk, &xk));
            t.push(tk);
            x.push(xk);
        }
        let end = self.augmented(self.t_end);
        Flight {
            t,
            x,
            u,
            dt,
            control_integrals: end.as_slice()[plant.problem.nx()..].to_vec(),
            steps: self.steps,
        }
    }
}

/// Integrates the closed loop from `x0` over `[0, t_end]`.
pub(crate) fn integrate<'a, L: ControlLaw + ?Sized>(
    law: &'a L,
    plant: Plant<'a>,
    x0: &[f64],
    t_end: f64,
    settings: &FlightSettings,
) -> Result<Trajectory<'a, L>> {
    if !(t_end > 0.0 && t_end.is_finite()) {
        return Err(Error::Evaluation(format!(
            "flight duration {t_end} is not a positive finite number of seconds"
        )));
    }
    let (nx, nu) = (plant.problem.nx(), plant.problem.nu());
    if x0.len() != nx || x0.iter().any(|v| !v.is_finite()) {
        return Err(Error::Evaluation(format!(
            "initial state {x0:?} is not {nx} finite values of problem {:?}",
            plant.problem.name()
        )));
    }
    let mut y0 = Augmented::zeros(nx + nu);
    y0.as_mut_slice()[..nx].copy_from_slice(x0);
    let closed_loop = ClosedLoop { law, plant };
    // Stiffness detection is off (n_stiff = u32::MAX): a clipped, piecewise-linear feedback
    // can look stiff to Hairer's heuristic at its kinks without being so; the step cap bounds
    // the work instead. The other parameters are Hairer's defaults.
    let mut solver = Dopri5::from_param(
        ClosedLoop { law, plant },
        0.0,
        t_end,
        t_end,
        y0,
        settings.rtol,
        settings.atol,
        0.9,
        0.04,
        0.2,
        10.0,
        t_end,
        0.0,
        settings.max_steps,
        u32::MAX,
        OutputType::Continuous,
    );
    let mut model = ContinuousOutputModel::default();
    let stats = solver
        .integrate_with_continuous_output_model(&mut model)
        .map_err(|e| Error::Evaluation(format!("flight from {x0:?}: {e}")))?;
    let trajectory = Trajectory {
        closed_loop,
        model,
        t_end,
        steps: stats.accepted_steps,
    };
    let end = trajectory.augmented(t_end);
    if end.iter().any(|v| !v.is_finite()) {
        return Err(Error::Evaluation(format!(
            "flight from {x0:?} left the finite numbers (the law returned NaN or ∞?)"
        )));
    }
    Ok(trajectory)
}

/// Flies `law` through `plant` from `x0` for `t_end` seconds and samples the flight every
/// `dt` (rounded so that a whole number of intervals ends exactly at `t_end`).
pub fn fly<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    x0: &[f64],
    t_end: f64,
    dt: f64,
    settings: &FlightSettings,
) -> Result<Flight> {
    if dt.is_nan() || dt <= 0.0 {
        return Err(Error::setting("dt", format!("{dt} is not positive")));
    }
    let trajectory = integrate(law, plant, x0, t_end, settings)?;
    Ok(trajectory.sample((t_end / dt).round().max(1.0) as usize))
}
