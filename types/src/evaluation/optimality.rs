//! Relative optimality, the paper's Algorithm 1: fly the policy from a test trajectory's x0
//! for that trajectory's final time t_f, re-solve the optimal control problem from x0 to the
//! state x_f the flight reached, and compare the objective of the flight j^π with the
//! re-solved optimum j*: `(j^π − j*) / j*`.
//!
//! The re-solve makes the comparison fair to a policy that misses the target: j* is the best
//! cost of reaching where the policy actually went. Its final time is free (as in the
//! dataset), while the flight's is t_f; for TOC a policy that dawdles pays in T. The re-solve
//! is [`worker::ocp::solve_task`] on the problem, so any problem is evaluated the same way.

use serde::{Deserialize, Serialize};
use worker::ocp::{OcpSettings, SolveStatus, solve_task};

use super::flight::{Flight, FlightSettings, Plant, fly};
use super::law::ControlLaw;
use super::parallel_map;

/// A test trajectory as the dataset gives it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestTrajectory {
    pub id: i64,
    pub x0: Vec<f64>,
    /// The trajectory's goal where the problem's goals are sampled; empty where the target is
    /// fixed (the evaluation's `target`).
    #[serde(default)]
    pub goal: Vec<f64>,
    /// t_f of the optimal trajectory, s.
    pub final_time: f64,
    /// J of the optimal trajectory to the dataset's target (for reference; Algorithm 1
    /// compares with the re-solve to the reached state).
    pub cost: f64,
}

/// Algorithm 1 on one test trajectory that flew and re-solved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryOptimality {
    pub id: i64,
    pub x0: Vec<f64>,
    /// The goal where goals are sampled (empty for a fixed target).
    #[serde(default)]
    pub goal: Vec<f64>,
    pub final_time: f64,
    /// x_f, the state the flight reached at t_f.
    pub reached: Vec<f64>,
    /// Euclidean distance of x_f from the goal (the dataset's target where it is fixed).
    pub miss_distance: f64,
    /// j^π, the objective on the flight.
    pub policy_cost: f64,
    /// j*, the re-solved optimum from x0 to x_f.
    pub optimal_cost: f64,
    /// Final time of the re-solve, s.
    pub optimal_final_time: f64,
    /// J of the dataset's trajectory to the target.
    pub dataset_cost: f64,
    /// (j^π − j*) / j*.
    pub relative_error: f64,
    pub solve_ms: f64,
}

/// Where Algorithm 1 failed for one trajectory: the flight, or the re-solve (with its
/// status). Counted and listed, never averaged in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimalityFailure {
    pub id: i64,
    pub x0: Vec<f64>,
    /// `flight` or `resolve`.
    pub stage: String,
    /// The re-solve's status when it did not converge.
    pub status: Option<SolveStatus>,
    pub reason: String,
}

/// Spread of a sample; `percentiles` are (p, value) with linear interpolation between order
/// statistics (numpy's default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub count: usize,
    pub mean: f64,
    /// Mean of |value|.
    pub mean_abs: f64,
    pub median: f64,
    /// Population standard deviation.
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub percentiles: Vec<(f64, f64)>,
}

impl Spread {
    /// `None` for an empty sample.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Some(Self {
            count: values.len(),
            mean,
            mean_abs: values.iter().map(|v| v.abs()).sum::<f64>() / n,
            median: percentile(&sorted, 50.0),
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            percentiles: [5.0, 25.0, 75.0, 95.0]
                .into_iter()
                .map(|p| (p, percentile(&sorted, p)))
                .collect(),
        })
    }
}

/// Linear interpolation between the order statistics of an ascending, non-empty sample.
pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = p / 100.0 * (sorted.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    sorted[lo] + (rank - lo as f64) * (sorted[hi] - sorted[lo])
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Optimality {
    /// The objective's name (`qoc`, `energy`, ...).
    pub objective: String,
    /// Test trajectories attempted.
    pub trajectories: usize,
    /// Spread of the relative errors (j^π − j*) / j* of the trajectories that flew and
    /// re-solved; `None` when none did.
    pub relative_error: Option<Spread>,
    pub failures: Vec<OptimalityFailure>,
    pub per_trajectory: Vec<TrajectoryOptimality>,
}

/// Per-trajectory outcome and, when it flew, the flight (kept for the smoothness figures).
pub(crate) type Outcome = (
    Result<TrajectoryOptimality, OptimalityFailure>,
    Option<Flight>,
);

/// Algorithm 1 on one trajectory through `plant` (whose goal is the trajectory's); the flight
/// is sampled every `dt`.
pub(crate) fn one<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    trajectory: &TestTrajectory,
    ocp: &OcpSettings,
    flight_settings: &FlightSettings,
    dt: f64,
) -> Outcome {
    let fail = |stage: &str, status, reason: String| OptimalityFailure {
        id: trajectory.id,
        x0: trajectory.x0.clone(),
        stage: stage.into(),
        status,
        reason,
    };
    let flight = match fly(
        law,
        plant,
        &trajectory.x0,
        trajectory.final_time,
        dt,
        flight_settings,
    ) {
        Ok(flight) => flight,
        Err(e) => return (Err(fail("flight", None, e.to_string())), None),
    };
    let reached = flight.final_state().to_vec();
    let policy_cost = flight.cost(plant.objective);
    let solution = solve_task(
        plant.problem,
        plant.objective,
        &trajectory.x0,
        &reached,
        ocp.nodes,
        ocp,
    );
    let outcome = if !solution.converged() {
        Err(fail(
            "resolve",
            Some(solution.status),
            format!(
                "re-solve from x0 to the reached state {reached:?} ended {:?} after {} iterations",
                solution.status, solution.iterations
            ),
        ))
    } else if solution.cost.is_nan() || solution.cost <= 0.0 {
        Err(fail(
            "resolve",
            Some(solution.status),
            format!(
                "re-solved cost {} is not positive, no relative error",
                solution.cost
            ),
        ))
    } else {
        Ok(TrajectoryOptimality {
            id: trajectory.id,
            x0: trajectory.x0.clone(),
            goal: trajectory.goal.clone(),
            final_time: trajectory.final_time,
            miss_distance: distance(&reached, plant.goal),
            reached,
            policy_cost,
            optimal_cost: solution.cost,
            optimal_final_time: solution.final_time,
            dataset_cost: trajectory.cost,
            relative_error: (policy_cost - solution.cost) / solution.cost,
            solve_ms: solution.solve_ms,
        })
    };
    (outcome, Some(flight))
}

/// The goal of `trajectory`: its own where goals are sampled, else the fixed `target`.
pub(crate) fn goal_of<'a>(trajectory: &'a TestTrajectory, target: &'a [f64]) -> &'a [f64] {
    if trajectory.goal.is_empty() {
        target
    } else {
        &trajectory.goal
    }
}

/// Algorithm 1 over `trajectories` on `threads` threads (each flight and re-solve is
/// independent). `plant`'s goal is the fixed target, replaced by each trajectory's own where
/// it has one.
pub(crate) fn run<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    trajectories: &[TestTrajectory],
    ocp: &OcpSettings,
    flight_settings: &FlightSettings,
    dt: f64,
    threads: usize,
) -> (Optimality, Vec<Flight>) {
    let outcomes = parallel_map(trajectories, threads, |t| {
        let plant = Plant::new(plant.problem, plant.objective, goal_of(t, plant.goal));
        one(law, plant, t, ocp, flight_settings, dt)
    });
    let mut per_trajectory = Vec::new();
    let mut failures = Vec::new();
    let mut flights = Vec::new();
    for (outcome, flight) in outcomes {
        match outcome {
            Ok(r) => per_trajectory.push(r),
            Err(f) => failures.push(f),
        }
        flights.extend(flight);
    }
    let errors: Vec<f64> = per_trajectory.iter().map(|r| r.relative_error).collect();
    (
        Optimality {
            objective: plant.objective.name.to_owned(),
            trajectories: trajectories.len(),
            relative_error: Spread::of(&errors),
            failures,
            per_trajectory,
        },
        flights,
    )
}

/// Algorithm 1 over `trajectories`: the public entry for a law and a list of trajectories.
/// `plant`'s goal is the fixed target (ignored for trajectories with a goal of their own);
/// the re-solves use `ocp` with its `nodes`.
pub fn optimality<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    trajectories: &[TestTrajectory],
    ocp: &OcpSettings,
    flight_settings: &FlightSettings,
    threads: usize,
) -> Optimality {
    run(
        law,
        plant,
        trajectories,
        ocp,
        flight_settings,
        super::DEFAULT_CONTROL_DT,
        threads,
    )
    .0
}

pub(crate) fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_matches_numpy() {
        // numpy: mean 2.5, median 2.5, std 1.118034, percentile 5 → 1.15, 25 → 1.75, 95 → 3.85
        let s = Spread::of(&[4.0, 1.0, 3.0, 2.0]).unwrap();
        assert_eq!(
            (s.count, s.mean, s.median, s.min, s.max),
            (4, 2.5, 2.5, 1.0, 4.0)
        );
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        let p: Vec<f64> = s.percentiles.iter().map(|p| p.1).collect();
        for (a, b) in p.iter().zip([1.15, 1.75, 3.25, 3.85]) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert_eq!(Spread::of(&[-2.0]).unwrap().mean_abs, 2.0);
        assert!(Spread::of(&[]).is_none());
    }
}
