//! A policy's closed-loop rollout as the NLP's first point (issue 28, warm starts): the
//! network flown from x0 (towards the task's goal where goals are sampled), its controls
//! clipped to their bounds, integrated by a fixed-step RK4, and resampled on the
//! Hermite–Simpson grid of the final time at which it arrives.

use std::path::Path;

use super::law::NetworkLaw;
use crate::WorkerError;
use crate::problem::{Goal, Problem};
use crate::transcription::HermiteSimpson;

/// The RK4 step of the rollout, s. The guess only has to be near the optimum for the
/// solver to polish it, and the network's evaluations are the rollout's whole cost
/// (docs/TUNING.md, issue 28, warm starts).
pub const STEP_S: f64 = 0.04;

/// A trained policy handed to the solver: the network's law, checked to be `problem`'s.
#[derive(Clone, Debug)]
pub struct WarmStart {
    law: NetworkLaw,
    problem: &'static str,
}

impl WarmStart {
    /// The policy of the model in `dir` (`model.json` + `model.safetensors`), refused unless
    /// it is `problem`'s.
    pub fn load(dir: &Path, problem: &dyn Problem) -> Result<Self, WorkerError> {
        Ok(Self {
            law: NetworkLaw::load_for(dir, problem.name())?,
            problem: problem.name(),
        })
    }

    /// `law` as `problem`'s policy; its inputs must be the problem's state (and goal, where
    /// goals are sampled).
    pub fn new(law: NetworkLaw, problem: &dyn Problem) -> Result<Self, WorkerError> {
        let wanted = problem.nx() * if sampled(problem) { 2 } else { 1 };
        if law.inputs() != wanted {
            return Err(WorkerError::invalid(
                "warm_start",
                format!(
                    "the network takes {} inputs, problem {}'s policy {wanted}",
                    law.inputs(),
                    problem.name()
                ),
            ));
        }
        Ok(Self {
            law,
            problem: problem.name(),
        })
    }

    /// The problem the policy flies.
    pub fn problem(&self) -> &'static str {
        self.problem
    }

    /// The policy's controls at `x` towards `goal`, clipped to the problem's control box.
    pub fn control(&self, problem: &dyn Problem, x: &[f64], goal: &[f64]) -> Vec<f64> {
        let input: Vec<f64> = if sampled(problem) {
            x.iter().chain(goal).copied().collect()
        } else {
            x.to_vec()
        };
        let mut u = self.law.forward(&input);
        for (u, c) in u.iter_mut().zip(&problem.spec().controls) {
            *u = u.clamp(c.lower, c.upper);
        }
        u
    }

    /// The NLP's first point from the policy's rollout ([`Rollout::fly`]): states and
    /// controls on `nlp`'s grid of the arrival time T ([`Rollout::final_time`]), the states
    /// bent linearly in time so that they end on the goal, which the NLP's terminal
    /// condition asks for. `None` where the rollout is not finite.
    pub fn guess(&self, nlp: &HermiteSimpson) -> Option<Vec<f64>> {
        let problem = nlp.problem();
        let started = std::time::Instant::now();
        let rollout = Rollout::fly(self, problem, &nlp.x0, &nlp.target, nlp.final_time.max);
        let t_final = rollout.final_time(problem, &nlp.target, nlp.final_time.min);
        tracing::debug!(
            flown_s = rollout.duration(),
            t_final,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "rollout of the policy"
        );
        let end = rollout.state_at(t_final);
        let miss: Vec<f64> = nlp.target.iter().zip(&end).map(|(g, e)| g - e).collect();
        let grid = nlp.grid(t_final);
        let mut x = Vec::with_capacity(grid.len());
        let mut u = Vec::with_capacity(grid.len());
        for &t in &grid {
            let s = t / t_final;
            let flown = rollout.state_at(t);
            // The controls the policy gives on the rollout (not on the bent states), so that
            // the guess's dynamics defects are the bend's alone.
            u.push(self.control(problem, &flown, &nlp.target));
            x.push(
                flown
                    .iter()
                    .zip(&miss)
                    .map(|(v, m)| v + s * m)
                    .collect::<Vec<f64>>(),
            );
        }
        let z = nlp.pack(&x, &u, t_final);
        z.iter().all(|v| v.is_finite()).then_some(z)
    }
}

/// One classical RK4 step of ẋ = f(t, x) from `x` at `t` over `h` s, given `k1 = f(t, x)`
/// (which a caller that keeps the derivative along the steps has computed already).
pub fn rk4_step(
    f: &impl Fn(f64, &[f64]) -> Vec<f64>,
    t: f64,
    x: &[f64],
    k1: &[f64],
    h: f64,
) -> Vec<f64> {
    let axpy =
        |k: &[f64], h: f64| -> Vec<f64> { x.iter().zip(k).map(|(x, k)| x + h * k).collect() };
    let k2 = f(t + h / 2.0, &axpy(k1, h / 2.0));
    let k3 = f(t + h / 2.0, &axpy(&k2, h / 2.0));
    let k4 = f(t + h, &axpy(&k3, h));
    (0..x.len())
        .map(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
        .collect()
}

fn sampled(problem: &dyn Problem) -> bool {
    matches!(problem.spec().goal, Goal::Sampled { .. })
}

/// The states of a closed-loop flight every [`STEP_S`] from t = 0, up to its first arrival
/// at the goal (or the horizon, or the first state that is not finite).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    pub x: Vec<Vec<f64>>,
}

impl Rollout {
    /// Flies `policy` from `x0` towards `goal` by RK4 until it first arrives within the
    /// problem's tolerances (at or after the arrival's earliest time) or `horizon` s pass.
    pub fn fly(
        policy: &WarmStart,
        problem: &dyn Problem,
        x0: &[f64],
        goal: &[f64],
        horizon: f64,
    ) -> Self {
        let arrival = &problem.spec().arrival;
        let steps = (horizon / STEP_S).ceil() as usize;
        let nx = problem.nx();
        let f = |_: f64, x: &[f64]| {
            let u = policy.control(problem, x, goal);
            let mut dx = vec![0.0; nx];
            problem.dynamics(x, &u, &mut dx);
            dx
        };
        let mut states = vec![x0.to_vec()];
        for step in 0..steps {
            let x = states.last().expect("the flight starts at x0");
            let t = step as f64 * STEP_S;
            if t >= arrival.not_before_s && arrival.arrived(x, goal) {
                break;
            }
            let next = rk4_step(&f, t, x, &f(t, x), STEP_S);
            if next.iter().any(|v| !v.is_finite()) {
                break;
            }
            states.push(next);
        }
        Self { x: states }
    }

    /// The flight's duration, s.
    pub fn duration(&self) -> f64 {
        (self.x.len() - 1) as f64 * STEP_S
    }

    /// The final time of the guess: the flight's first arrival where it arrived, else the
    /// time it came closest to the goal (the arrival test's
    /// [`scaled_distance`](crate::problem::Arrival::scaled_distance)), and at least `t_min`.
    pub fn final_time(&self, problem: &dyn Problem, goal: &[f64], t_min: f64) -> f64 {
        let closest = self
            .x
            .iter()
            .map(|x| problem.spec().arrival.scaled_distance(x, goal))
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |(k, _)| k);
        (closest as f64 * STEP_S).max(t_min)
    }

    /// The state at `t`, linear between steps, the last one held after the flight's end.
    pub fn state_at(&self, t: f64) -> Vec<f64> {
        let s = (t / STEP_S).max(0.0);
        let k = (s.floor() as usize).min(self.x.len() - 1);
        let Some(next) = self.x.get(k + 1) else {
            return self.x[k].clone();
        };
        let w = s - k as f64;
        self.x[k]
            .iter()
            .zip(next)
            .map(|(a, b)| a + w * (b - a))
            .collect()
    }
}
