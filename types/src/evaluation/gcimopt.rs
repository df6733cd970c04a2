//! GCImOpt's evaluation protocol (its `policies.py evaluate`, `config/config.yaml`), for a
//! goal-conditioned law of any problem whose goals are sampled:
//!
//! 1. `tasks` start → goal pairs drawn from the problem's start and goal boxes
//!    ([`worker::problem::ProblemSpec::sample_tasks`]; GCImOpt: 2,000);
//! 2. a reference optimum per task from the project's own solver ([`worker::ocp::solve_task`])
//!    on `intervals` intervals (GCImOpt: 50);
//! 3. the closed loop from the start to the objective's final-time bound (`t_max`), the
//!    controls clipped to their bounds, integrated by Dormand–Prince 8(5,3) with steps of at
//!    most `step` seconds under error control ([`fly`]): at least as accurate as GCImOpt's
//!    fixed-step Dopri8 (0.005 s for the quadrotors, 0.01 s for the cart-pole). A flight ends
//!    at its first arrival, which settles its task;
//! 4. success: the goal within the problem's tolerances
//!    ([`worker::problem::Arrival::arrived`]) on one of `samples` saved times (GCImOpt: 500),
//!    the first such time at or after the problem's `not_before_s` (`t_min`);
//! 5. the cost error `100 (J_closed_loop − J_opt) / J_opt`, signed, J_closed_loop of the
//!    objective up to the first arrival (its time term included), averaged over the
//!    successful tasks;
//! 6. the law's evaluation time against the solver's.

use std::time::Instant;

use ode_solvers::{DVector, Dop853, OutputType, System};
use serde::{Deserialize, Serialize};
use worker::ocp::{OcpSettings, solve_task};
use worker::problem::{Goal, ObjectiveSpec, Problem};

use super::flight::{ClosedLoop, Plant};
use super::law::ControlLaw;
use super::optimality::Spread;
use super::{parallel_map, thread_count};
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ProtocolSettings {
    /// Tasks drawn (GCImOpt: 2,000).
    pub tasks: usize,
    /// Seed of the task stream; not a dataset's, so that no task is a training trajectory's.
    pub seed: u64,
    /// Intervals of the reference optimum (GCImOpt: 50).
    pub intervals: usize,
    /// Longest integrator step, s (GCImOpt's fixed step: 0.005 s for the quadrotors, 0.01 s
    /// for the cart-pole; the default is the finer for every problem).
    pub step: f64,
    /// Saved times over `[0, t_max]` on which arrival is checked (GCImOpt: 500).
    pub samples: usize,
    /// Error control of the steps: relative and absolute tolerance.
    pub rtol: f64,
    pub atol: f64,
    /// Threads for the tasks (0 = all).
    pub threads: usize,
}

impl Default for ProtocolSettings {
    fn default() -> Self {
        Self {
            tasks: 2000,
            seed: 0x6C1_0E7,
            intervals: 50,
            step: 0.005,
            samples: 500,
            rtol: 1e-8,
            atol: 1e-10,
            threads: 0,
        }
    }
}

impl ProtocolSettings {
    pub fn validate(&self) -> Result<()> {
        let positive = |field: &'static str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(Error::setting(field, format!("{v} is not positive")))
            }
        };
        positive("step", self.step)?;
        positive("rtol", self.rtol)?;
        positive("atol", self.atol)?;
        for (field, v, least) in [
            ("tasks", self.tasks, 1),
            ("intervals", self.intervals, 1),
            ("samples", self.samples, 2),
        ] {
            if v < least {
                return Err(Error::setting(field, format!("{v} is below {least}")));
            }
        }
        Ok(())
    }
}

/// One task's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskOutcome {
    pub x0: Vec<f64>,
    pub goal: Vec<f64>,
    /// First saved time at which the flight had arrived, s; `None`: it never did.
    pub first_arrival: Option<f64>,
    /// Arrived, first at or after `not_before_s`.
    pub success: bool,
    /// J of the flight up to its first arrival; `None` where it never arrived.
    pub closed_loop_cost: Option<f64>,
    /// J of the reference optimum; `None` where the solver did not converge.
    pub optimal_cost: Option<f64>,
    pub solve_ms: f64,
    /// Why the flight could not be flown, if it could not (a failed task).
    pub flight_error: Option<String>,
}

impl TaskOutcome {
    /// `100 (J_closed_loop − J_opt) / J_opt` of a successful task with a reference.
    pub fn cost_error_percent(&self) -> Option<f64> {
        match (self.success, self.closed_loop_cost, self.optimal_cost) {
            (true, Some(j), Some(opt)) if opt > 0.0 => Some(100.0 * (j - opt) / opt),
            _ => None,
        }
    }
}

/// The protocol's figures for one law.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProtocolReport {
    pub problem: String,
    pub objective: String,
    pub settings: ProtocolSettings,
    /// `t_max`, the flights' length, s.
    pub horizon: f64,
    pub not_before_s: f64,
    pub succeeded: usize,
    /// Tasks whose first arrival came before `not_before_s`.
    pub early: usize,
    /// `succeeded / tasks`.
    pub success_rate: f64,
    /// Signed cost error, %, over the successful tasks with a converged reference.
    pub cost_error_percent: Option<Spread>,
    /// Tasks whose reference optimum did not converge (flown, but without a cost error).
    pub reference_failures: usize,
    /// Tasks whose flight could not be integrated (failed).
    pub flight_failures: usize,
    /// Mean time of one evaluation of the law, µs (one thread).
    pub law_us: f64,
    /// Mean wall time of one reference solve, ms (one thread each).
    pub solve_ms: f64,
    /// `solve_ms / law_us`: how many law evaluations one solve takes.
    pub speedup: f64,
    pub seconds: f64,
    pub tasks: Vec<TaskOutcome>,
}

/// The flight of `law` from `x0`, saved at `samples` uniform times over `[0, horizon]` and
/// ended at the first saved time it has arrived at its goal (all the protocol asks of a
/// flight): the times, and per time the state, then `∫(uᵢ − rᵢ)² dt` per control.
pub fn fly<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    x0: &[f64],
    horizon: f64,
    settings: &ProtocolSettings,
) -> Result<(Vec<f64>, Vec<Vec<f64>>)> {
    let (nx, nu) = (plant.problem.nx(), plant.problem.nu());
    let mut y0 = DVector::zeros(nx + nu);
    y0.as_mut_slice()[..nx].copy_from_slice(x0);
    let arrival = &plant.problem.spec().arrival;
    saved_flight(
        || ClosedLoop { law, plant },
        y0,
        horizon,
        settings,
        &format!("flight from {x0:?}"),
        |y| arrival.arrived(&y[..nx], plant.goal),
    )
}

/// Dop853 from `y0` between consecutive saved times of `[0, horizon]` (`settings.samples`
/// of them), each interval in steps of at most `settings.step` under error control and
/// ended exactly on the saved time, so that no saved state is an interpolation; stops after
/// the first saved state where `stop` holds. Stiffness detection is off, as in
/// [`super::flight`]: a clipped feedback can look stiff at its kinks.
fn saved_flight<S: System<f64, DVector<f64>>>(
    system: impl Fn() -> S,
    y0: DVector<f64>,
    horizon: f64,
    settings: &ProtocolSettings,
    what: &str,
    stop: impl Fn(&[f64]) -> bool,
) -> Result<(Vec<f64>, Vec<Vec<f64>>)> {
    let n = settings.samples - 1;
    let mut times = vec![0.0];
    let mut saved = vec![y0.as_slice().to_vec()];
    let mut y = y0;
    for k in 1..=n {
        if stop(&saved[saved.len() - 1]) {
            break;
        }
        let (a, b) = (
            horizon * (k - 1) as f64 / n as f64,
            horizon * k as f64 / n as f64,
        );
        // Hairer's defaults but for the step bound and the first step.
        let mut solver = Dop853::from_param(
            system(),
            a,
            b,
            b - a,
            y,
            settings.rtol,
            settings.atol,
            0.9,
            0.0,
            0.333,
            6.0,
            settings.step,
            settings.step.min(b - a),
            u32::MAX,
            u32::MAX,
            OutputType::Sparse,
        );
        solver
            .integrate()
            .map_err(|e| Error::Evaluation(format!("{what}: {e}")))?;
        y = solver
            .y_out()
            .last()
            .expect("an integration saves its end point")
            .clone();
        if y.iter().any(|v| !v.is_finite()) {
            return Err(Error::Evaluation(format!(
                "{what} left the finite numbers at t = {b} s (the law returned NaN or ∞?)"
            )));
        }
        times.push(b);
        saved.push(y.as_slice().to_vec());
    }
    Ok((times, saved))
}

/// J of `objective` at a saved point `y` (state, then the control integrals) at time `t`.
fn cost_at(objective: &ObjectiveSpec, t: f64, y: &[f64], nx: usize) -> f64 {
    let running: f64 = objective
        .control_weights
        .iter()
        .zip(&y[nx..])
        .map(|(w, i)| w * i)
        .sum();
    objective.time_weight * t + running
}

/// One task: its reference optimum and its flight.
fn task<L: ControlLaw + ?Sized>(
    law: &L,
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    (x0, goal): (&[f64], &[f64]),
    ocp: &OcpSettings,
    settings: &ProtocolSettings,
) -> TaskOutcome {
    let reference = solve_task(problem, objective, x0, goal, ocp.nodes, ocp);
    let plant = Plant::new(problem, objective, goal);
    let horizon = objective.final_time.max;
    let spec = problem.spec();
    let (mut first_arrival, mut closed_loop_cost, mut flight_error) = (None, None, None);
    match fly(law, plant, x0, horizon, settings) {
        Ok((t, y)) => {
            if let Some(k) = y
                .iter()
                .position(|y| spec.arrival.arrived(&y[..problem.nx()], goal))
            {
                first_arrival = Some(t[k]);
                closed_loop_cost = Some(cost_at(objective, t[k], &y[k], problem.nx()));
            }
        }
        Err(e) => flight_error = Some(e.to_string()),
    }
    TaskOutcome {
        x0: x0.to_vec(),
        goal: goal.to_vec(),
        success: first_arrival.is_some_and(|t| t >= spec.arrival.not_before_s),
        first_arrival,
        closed_loop_cost,
        optimal_cost: reference.converged().then_some(reference.cost),
        solve_ms: reference.solve_ms,
        flight_error,
    }
}

/// Mean time of one evaluation of `law` over `inputs`, µs, repeated to at least 0.2 s.
fn time_law<L: ControlLaw + ?Sized>(law: &L, inputs: &[Vec<f64>]) -> f64 {
    let started = Instant::now();
    let mut calls = 0usize;
    let mut sink = 0.0;
    while calls == 0 || started.elapsed().as_secs_f64() < 0.2 {
        for input in inputs {
            sink += law.control(0.0, input)[0];
            calls += 1;
        }
    }
    std::hint::black_box(sink);
    started.elapsed().as_secs_f64() * 1e6 / calls as f64
}

/// The protocol for `law` on problem `problem` (registry name) and its objective `objective`.
pub fn evaluate<L: ControlLaw + ?Sized>(
    law: &L,
    problem: &str,
    objective: &str,
    settings: &ProtocolSettings,
) -> Result<ProtocolReport> {
    let started = Instant::now();
    settings.validate()?;
    let ocp = OcpSettings {
        nodes: settings.intervals + 1,
        ..OcpSettings::default()
    };
    let problem =
        worker::problem::by_name(problem).map_err(|e| Error::setting("problem", e.to_string()))?;
    let spec = problem.spec();
    if !matches!(spec.goal, Goal::Sampled { .. }) {
        return Err(Error::setting(
            "protocol",
            format!(
                "GCImOpt's protocol draws goals; problem {:?} has a fixed target",
                problem.name()
            ),
        ));
    }
    let objective = spec
        .objective(objective)
        .map_err(|e| Error::setting("objective", e.to_string()))?;
    let tasks = spec.sample_tasks(settings.seed, settings.tasks);
    let outcomes = parallel_map(&tasks, thread_count(settings.threads), |t| {
        task(law, problem, objective, (&t.x0, &t.goal), &ocp, settings)
    });
    let inputs: Vec<Vec<f64>> = tasks
        .iter()
        .map(|t| t.x0.iter().chain(&t.goal).copied().collect())
        .collect();
    let law_us = time_law(law, &inputs);
    let errors: Vec<f64> = outcomes
        .iter()
        .filter_map(TaskOutcome::cost_error_percent)
        .collect();
    let succeeded = outcomes.iter().filter(|o| o.success).count();
    let solve_ms = outcomes.iter().map(|o| o.solve_ms).sum::<f64>() / outcomes.len() as f64;
    Ok(ProtocolReport {
        problem: problem.name().to_owned(),
        objective: objective.name.to_owned(),
        settings: *settings,
        horizon: objective.final_time.max,
        not_before_s: spec.arrival.not_before_s,
        succeeded,
        early: outcomes
            .iter()
            .filter(|o| o.first_arrival.is_some() && !o.success)
            .count(),
        success_rate: succeeded as f64 / outcomes.len() as f64,
        cost_error_percent: Spread::of(&errors),
        reference_failures: outcomes.iter().filter(|o| o.optimal_cost.is_none()).count(),
        flight_failures: outcomes.iter().filter(|o| o.flight_error.is_some()).count(),
        law_us,
        solve_ms,
        speedup: solve_ms * 1e3 / law_us,
        seconds: started.elapsed().as_secs_f64(),
        tasks: outcomes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ẏ = (y₂, −y₁) from (0, 1): y = (sin t, cos t).
    struct Oscillator;

    impl System<f64, DVector<f64>> for Oscillator {
        fn system(&self, _t: f64, y: &DVector<f64>, dy: &mut DVector<f64>) {
            dy[0] = y[1];
            dy[1] = -y[0];
        }
    }

    fn error_at(step: f64, rtol: f64) -> f64 {
        let settings = ProtocolSettings {
            step,
            rtol,
            atol: rtol,
            samples: 21,
            ..ProtocolSettings::default()
        };
        let (t, y) = saved_flight(
            || Oscillator,
            DVector::from_vec(vec![0.0, 1.0]),
            10.0,
            &settings,
            "oscillator",
            |_| false,
        )
        .unwrap();
        assert_eq!(t.len(), 21);
        t.iter()
            .zip(&y)
            .map(|(t, y)| (y[0] - t.sin()).abs().max((y[1] - t.cos()).abs()))
            .fold(0.0, f64::max)
    }

    /// Without error control (tolerances of 1) the steps are the bound, a fixed-step Dopri8:
    /// halving the step divides the error by about 2⁸. Under the protocol's tolerances the
    /// error is no larger than the fixed step's.
    #[test]
    fn the_integrator_is_eighth_order_and_error_control_only_refines_it() {
        // Saved every 0.5 s: whole numbers of steps between saved times.
        let coarse = error_at(0.25, 1.0);
        let fine = error_at(0.125, 1.0);
        let order = (coarse / fine).log2();
        assert!(
            (7.5..9.0).contains(&order),
            "order {order}: {coarse:e} {fine:e}"
        );
        let controlled = error_at(0.25, 1e-12);
        assert!(controlled <= coarse, "{controlled:e} > {coarse:e}");
        assert!(controlled < 1e-10, "{controlled:e}");
    }

    fn planar() -> &'static dyn Problem {
        worker::problem::by_name("planar-quadrotor").unwrap()
    }

    /// A law holding the hover thrust from a hover at the goal arrives at t = 0, before
    /// t_min, which fails the task (GCImOpt's rule); the cost error follows the definition.
    #[test]
    fn an_arrival_before_t_min_fails_and_the_cost_error_is_signed() {
        let problem = planar();
        let objective = &problem.spec().objectives[0];
        let hover = problem.nominal_control();
        let law = move |_: f64, _: &[f64]| hover.clone();
        let goal = vec![1.0, 0.0, 2.0, 0.0, 0.0, 0.0];
        let settings = ProtocolSettings {
            intervals: 10,
            samples: 50,
            ..ProtocolSettings::default()
        };
        let ocp = OcpSettings {
            nodes: 11,
            ..OcpSettings::default()
        };
        let outcome = task(&law, problem, objective, (&goal, &goal), &ocp, &settings);
        assert_eq!(outcome.first_arrival, Some(0.0));
        assert!(!outcome.success && outcome.cost_error_percent().is_none());
        let done = TaskOutcome {
            success: true,
            closed_loop_cost: Some(1.1),
            optimal_cost: Some(1.0),
            ..outcome
        };
        let e = done.cost_error_percent().unwrap();
        assert!((e - 10.0).abs() < 1e-12, "{e}");
        let settings = ProtocolSettings {
            step: 0.0,
            ..settings
        };
        let err = settings.validate().unwrap_err().to_string();
        assert!(err.contains("`step`"), "{err}");
        let quadcopter = evaluate(&law, "quadcopter", "qoc", &ProtocolSettings::default());
        assert!(quadcopter.unwrap_err().to_string().contains("fixed target"));
    }
}
