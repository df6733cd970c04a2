//! Closed-loop flight: ẋ = f(x, clip(π(t, x))) from an initial state, integrated by
//! ode_solvers' Dopri5 (Dormand–Prince 5(4), adaptive step, 4th-order dense output).
//!
//! The state is augmented with the running costs `∫F² dt` and `∫ω² dt` of the clipped
//! controls, so the objective of a flight is integrated to the same tolerance as the flight
//! itself rather than by quadrature of sampled controls.

use ode_solvers::continuous_output_model::ContinuousOutputModel;
use ode_solvers::{Dopri5, OutputType, SVector, System};
use serde::{Deserialize, Serialize};
use worker::dynamics::{Control, NX, QuadcopterParams, State};
use worker::ocp::Objective;

use super::law::ControlLaw;
use crate::error::{Error, Result};

/// State, then `∫F² dt`, then `∫ω² dt`.
type Augmented = SVector<f64, 7>;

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
    pub x: Vec<State>,
    /// The clipped controls applied at the sampled states.
    pub u: Vec<Control>,
    pub dt: f64,
    /// `[∫F² dt, ∫ω² dt]` over `[0, t_end]`, of the clipped controls.
    pub control_integrals: [f64; 2],
    /// Accepted integrator steps.
    pub steps: u32,
}

impl Flight {
    pub fn final_state(&self) -> State {
        *self
            .x
            .last()
            .expect("a flight has at least its initial point")
    }

    pub fn final_time(&self) -> f64 {
        *self
            .t
            .last()
            .expect("a flight has at least its initial point")
    }

    /// J of `objective` on this flight: QOC `∫(F² + ω²) dt`; TOC `T + α ∫ω² dt` with
    /// `T = t_end`.
    pub fn cost(&self, objective: Objective, toc_alpha: f64) -> f64 {
        let [f2, w2] = self.control_integrals;
        match objective {
            Objective::Qoc => f2 + w2,
            Objective::Toc => self.final_time() + toc_alpha * w2,
        }
    }
}

struct ClosedLoop<'a, L: ?Sized> {
    law: &'a L,
    params: &'a QuadcopterParams,
}

impl<L: ControlLaw + ?Sized> ClosedLoop<'_, L> {
    fn control(&self, t: f64, x: &State) -> Control {
        self.params.clip_control(&self.law.control(t, x))
    }
}

impl<L: ControlLaw + ?Sized> System<f64, Augmented> for ClosedLoop<'_, L> {
    fn system(&self, t: f64, y: &Augmented, dy: &mut Augmented) {
        let x: State = std::array::from_fn(|i| y[i]);
        let u = self.control(t, &x);
        let f = self.params.f(&x, &u);
        for i in 0..NX {
            dy[i] = f[i];
        }
        dy[5] = u[0] * u[0];
        dy[6] = u[1] * u[1];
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

    pub(crate) fn state(&self, t: f64) -> State {
        let y = self.augmented(t);
        std::array::from_fn(|i| y[i])
    }

    /// Samples the flight on `n` uniform intervals.
    pub(crate) fn sample(&self, n: usize) -> Flight {
        let n = n.max(1);
        let dt = self.t_end / n as f64;
        let mut t = Vec::with_capacity(n + 1);
        let mut x = Vec::with_capacity(n + 1);
        let mut u = Vec::with_capacity(n + 1);
        for k in 0..=n {
            let tk = if k == n { self.t_end } else { k as f64 * dt };
            let xk = self.state(tk);
            u.push(self.closed_loop.control(tk, &xk));
            t.push(tk);
            x.push(xk);
        }
        let end = self.augmented(self.t_end);
        Flight {
            t,
            x,
            u,
            dt,
            control_integrals: [end[5], end[6]],
            steps: self.steps,
        }
    }
}

/// Integrates the closed loop from `x0` over `[0, t_end]`.
pub(crate) fn integrate<'a, L: ControlLaw + ?Sized>(
    law: &'a L,
    params: &'a QuadcopterParams,
    x0: &State,
    t_end: f64,
    settings: &FlightSettings,
) -> Result<Trajectory<'a, L>> {
    if !(t_end > 0.0 && t_end.is_finite()) {
        return Err(Error::Evaluation(format!(
            "flight duration {t_end} is not a positive finite number of seconds"
        )));
    }
    if x0.iter().any(|v| !v.is_finite()) {
        return Err(Error::Evaluation(format!(
            "initial state {x0:?} is not finite"
        )));
    }
    let mut y0 = Augmented::zeros();
    for i in 0..NX {
        y0[i] = x0[i];
    }
    let closed_loop = ClosedLoop { law, params };
    // Stiffness detection is off (n_stiff = u32::MAX): a clipped, piecewise-linear feedback
    // can look stiff to Hairer's heuristic at its kinks without being so; the step cap bounds
    // the work instead. The other parameters are Hairer's defaults.
    let mut solver = Dopri5::from_param(
        ClosedLoop { law, params },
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

/// Flies `law` from `x0` for `t_end` seconds and samples the flight every `dt` (rounded so
/// that a whole number of intervals ends exactly at `t_end`).
pub fn fly<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    x0: &State,
    t_end: f64,
    dt: f64,
    settings: &FlightSettings,
) -> Result<Flight> {
    if dt.is_nan() || dt <= 0.0 {
        return Err(Error::setting("dt", format!("{dt} is not positive")));
    }
    let trajectory = integrate(law, params, x0, t_end, settings)?;
    Ok(trajectory.sample((t_end / dt).round().max(1.0) as usize))
}
