//! Closed-loop flight: ẋ = f(x, clip(π(t, x ⊕ goal))) from an initial state, integrated by
//! ode_solvers' Dopri5 (Dormand–Prince 5(4), adaptive step, 4th-order dense output) on a
//! dynamic-size state, for any problem's `dynamics`; the law sees the goal only where the
//! problem's goals are sampled. Where only where the policy goes matters (the aggregation's
//! picking), the classical RK4 at a fixed step serves instead
//! ([`FlightSettings::fixed_step_s`]), its output cubic Hermite between the steps.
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
use worker::policy::rollout::rk4_step;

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
    /// The longest step of the classical RK4 at a fixed step, s, instead of Dopri5's error
    /// control (which then leaves `rtol`, `atol` and `max_steps` unused); the steps are
    /// equal and end exactly at the flight's end. `None` (the default): adaptive. A fixed
    /// step bounds a flight's work where a law's clipped controls switch within steps and
    /// the adaptive step collapses.
    pub fixed_step_s: Option<f64>,
}

impl Default for FlightSettings {
    fn default() -> Self {
        Self {
            rtol: 1e-8,
            atol: 1e-10,
            max_steps: 1_000_000,
            fixed_step_s: None,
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

/// An integrator's continuous output over `[0, t_end]`.
enum Output {
    /// Dopri5's dense output.
    Dense(ContinuousOutputModel<f64, Augmented>),
    /// RK4's states and their derivatives every `step` s from 0.
    Steps {
        step: f64,
        y: Vec<Augmented>,
        dy: Vec<Augmented>,
    },
}

impl Output {
    /// The augmented state at `t`, inside the integrated interval.
    fn evaluate(&self, t: f64) -> Augmented {
        match self {
            Output::Dense(model) => model
                .evaluate(t)
                .expect("t is clamped into the integrated interval"),
            Output::Steps { step, y, dy } => {
                // Cubic Hermite on the step's end states and derivatives: fourth order,
                // as the steps themselves are.
                let k = ((t / step).floor() as usize).min(y.len() - 2);
                let s = (t / step - k as f64).clamp(0.0, 1.0);
                let (h00, h10) = ((1.0 + 2.0 * s) * (1.0 - s).powi(2), s * (1.0 - s).powi(2));
                let (h01, h11) = (s * s * (3.0 - 2.0 * s), s * s * (s - 1.0));
                &y[k] * h00 + &dy[k] * (h10 * step) + &y[k + 1] * h01 + &dy[k + 1] * (h11 * step)
            }
        }
    }
}

/// An integrated flight: the integrator's continuous output over `[0, t_end]`.
pub(crate) struct Trajectory<'a, L: ?Sized> {
    closed_loop: ClosedLoop<'a, L>,
    output: Output,
    t_end: f64,
    steps: u32,
}

impl<L: ControlLaw + ?Sized> Trajectory<'_, L> {
    /// The augmented state at `t ∈ [0, t_end]`.
    fn augmented(&self, t: f64) -> Augmented {
        self.output.evaluate(t.clamp(0.0, self.t_end))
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
    let (output, steps) = match settings.fixed_step_s {
        Some(step) => {
            if !(step > 0.0 && step.is_finite()) {
                return Err(Error::setting(
                    "fixed_step_s",
                    format!("{step} is not a positive finite number of seconds"),
                ));
            }
            rk4(&closed_loop, y0, t_end, step)
        }
        None => dopri5(law, plant, y0, t_end, settings)?,
    };
    let trajectory = Trajectory {
        closed_loop,
        output,
        t_end,
        steps,
    };
    let end = trajectory.augmented(t_end);
    if end.iter().any(|v| !v.is_finite()) {
        return Err(Error::Evaluation(format!(
            "flight from {x0:?} left the finite numbers (the law returned NaN or ∞?)"
        )));
    }
    Ok(trajectory)
}

/// The closed loop from `y0` over `[0, t_end]` by the classical RK4 in equal steps of at
/// most `max_step` s; the output and the number of steps.
fn rk4<L: ControlLaw + ?Sized>(
    closed_loop: &ClosedLoop<'_, L>,
    y0: Augmented,
    t_end: f64,
    max_step: f64,
) -> (Output, u32) {
    let n = (t_end / max_step).ceil().max(1.0) as usize;
    let h = t_end / n as f64;
    let f = |t: f64, y: &[f64]| {
        let mut d = Augmented::zeros(y.len());
        closed_loop.system(t, &Augmented::from_column_slice(y), &mut d);
        d.as_slice().to_vec()
    };
    let (mut y, mut dy) = (Vec::with_capacity(n + 1), Vec::with_capacity(n + 1));
    y.push(y0);
    for k in 0..n {
        let (t, yk) = (k as f64 * h, y[k].as_slice());
        let k1 = f(t, yk);
        let next = rk4_step(&f, t, yk, &k1, h);
        dy.push(Augmented::from_vec(k1));
        y.push(Augmented::from_vec(next));
    }
    dy.push(Augmented::from_vec(f(t_end, y[n].as_slice())));
    (Output::Steps { step: h, y, dy }, n as u32)
}

/// The closed loop from `y0` over `[0, t_end]` by Dopri5 to `settings`' tolerances; the
/// output and the accepted steps.
fn dopri5<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    y0: Augmented,
    t_end: f64,
    settings: &FlightSettings,
) -> Result<(Output, u32)> {
    let x0 = y0.as_slice()[..plant.problem.nx()].to_vec();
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
    Ok((Output::Dense(model), stats.accepted_steps))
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

#[cfg(test)]
mod tests {
    use super::*;
    use worker::problem::by_name;

    /// A smooth feedback on the quadcopter (thrust about its weight, the pitch damped) that
    /// stays inside the control bounds from the start below.
    fn hover(_: f64, x: &[f64]) -> Vec<f64> {
        vec![3.82 - 0.3 * x[2] - 0.5 * x[3], -x[4]]
    }

    const X0: [f64; 5] = [1.0, 0.0, 1.0, 0.0, 0.3];

    #[test]
    fn the_fixed_step_flight_follows_the_adaptive_one_at_fourth_order() {
        let problem = by_name("quadcopter").unwrap();
        let objective = problem.spec().objective("qoc").unwrap();
        let plant = Plant::new(problem, objective, &[0.0; 5]);
        let t_end = 3.0;
        let adaptive = integrate(&hover, plant, &X0, t_end, &FlightSettings::default()).unwrap();
        let error_at = |step: f64| {
            let settings = FlightSettings {
                fixed_step_s: Some(step),
                ..FlightSettings::default()
            };
            let fixed = integrate(&hover, plant, &X0, t_end, &settings).unwrap();
            assert_eq!(fixed.steps, (t_end / step).ceil() as u32);
            // Between the steps as well as on them (0.7 s is no multiple of either step).
            let state = [0.7, 1.5, t_end]
                .iter()
                .flat_map(|&t| {
                    let (a, b) = (adaptive.state(t), fixed.state(t));
                    a.into_iter().zip(b).map(|(a, b)| (a - b).abs())
                })
                .fold(0.0, f64::max);
            let cost =
                (adaptive.cost_until(t_end, objective) - fixed.cost_until(t_end, objective)).abs();
            state.max(cost)
        };
        let (fine, coarse) = (error_at(0.01), error_at(0.04));
        assert!(fine < 1e-6, "RK4 at 0.01 s is off by {fine:e}");
        assert!(coarse < 1e-4, "RK4 at 0.04 s is off by {coarse:e}");
        // Halving and halving again the step: the error falls by about 2⁴ each time, down to
        // the adaptive reference's own error.
        assert!(
            coarse / fine > 30.0,
            "{coarse:e} at 0.04 s against {fine:e} at 0.01 s"
        );
    }

    #[test]
    fn a_fixed_step_that_is_not_positive_is_refused_by_name() {
        let problem = by_name("quadcopter").unwrap();
        let objective = problem.spec().objective("qoc").unwrap();
        let plant = Plant::new(problem, objective, &[0.0; 5]);
        for step in [0.0, -0.01, f64::NAN, f64::INFINITY] {
            let settings = FlightSettings {
                fixed_step_s: Some(step),
                ..FlightSettings::default()
            };
            let Err(e) = integrate(&hover, plant, &X0, 1.0, &settings) else {
                panic!("a step of {step} was taken");
            };
            assert!(e.to_string().contains("fixed_step_s"), "{e}");
        }
    }
}
