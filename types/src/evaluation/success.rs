//! GCImOpt's success test: a flight from a test task's start succeeds when it arrives at the
//! task's goal ([`worker::problem::Arrival::arrived`]) within the flight horizon, its first
//! arrival no earlier than the problem's `not_before_s` (an arrival before it fails the flight
//! even if it arrives again later).
//!
//! As in GCImOpt, arrival is checked on saved states (`samples` uniform times over the horizon,
//! GCImOpt's 500), and the horizon is the objective's longest final time (GCImOpt's `t_max`).
//! The rate is reported beside Algorithm 1's optimality, which compares costs, not arrival.

use serde::{Deserialize, Serialize};

use super::flight::{FlightSettings, Plant, integrate};
use super::law::ControlLaw;
use super::optimality::{Spread, TestTrajectory, goal_of};
use super::parallel_map;
use super::stability::FlightFailure;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SuccessSettings {
    /// Saved states per flight on which arrival is checked, the first at t = 0 and the last
    /// at the horizon (GCImOpt's 500).
    pub samples: usize,
}

impl Default for SuccessSettings {
    fn default() -> Self {
        Self { samples: 500 }
    }
}

/// The success rate of a law on its test tasks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Success {
    /// Flights attempted.
    pub flights: usize,
    /// Flights that arrived, first at or after `not_before_s`, within the horizon.
    pub succeeded: usize,
    /// Flights whose first arrival came before `not_before_s`.
    pub early: usize,
    /// `succeeded / flights`.
    pub rate: f64,
    /// Flight length, s.
    pub horizon: f64,
    pub not_before_s: f64,
    /// First arrival times of the successful flights, s; `None` when none succeeded.
    pub arrival_time: Option<Spread>,
    /// Flights the integrator could not complete (counted as failed).
    pub failures: Vec<FlightFailure>,
}

/// The first of `samples` uniform times over `[0, horizon]` at which the flight of `law` from
/// `x0` has arrived at `plant`'s goal, or `None`.
fn first_arrival<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    x0: &[f64],
    horizon: f64,
    samples: usize,
    flight: &FlightSettings,
) -> crate::Result<Option<f64>> {
    let trajectory = integrate(law, plant, x0, horizon, flight)?;
    let arrival = &plant.problem.spec().arrival;
    let n = samples.max(2) - 1;
    Ok((0..=n)
        .map(|k| horizon * k as f64 / n as f64)
        .find(|&t| arrival.arrived(&trajectory.state(t), plant.goal)))
}

/// The success rate of `law` through `plant` (its goal the fixed target, replaced by each
/// trajectory's own where it has one) over `trajectories`, each flown for `horizon` seconds.
pub fn success<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    trajectories: &[TestTrajectory],
    horizon: f64,
    settings: &SuccessSettings,
    flight: &FlightSettings,
    threads: usize,
) -> Success {
    let results = parallel_map(trajectories, threads, |t| {
        let plant = Plant::new(plant.problem, plant.objective, goal_of(t, plant.goal));
        first_arrival(law, plant, &t.x0, horizon, settings.samples, flight)
    });
    let not_before_s = plant.problem.spec().arrival.not_before_s;
    let (mut times, mut early, mut failures) = (Vec::new(), 0, Vec::new());
    for (t, result) in trajectories.iter().zip(results) {
        match result {
            Ok(Some(at)) if at >= not_before_s => times.push(at),
            Ok(Some(_)) => early += 1,
            Ok(None) => {}
            Err(e) => failures.push(FlightFailure {
                id: t.id,
                x0: t.x0.clone(),
                reason: e.to_string(),
            }),
        }
    }
    let flights = trajectories.len();
    Success {
        flights,
        succeeded: times.len(),
        early,
        rate: times.len() as f64 / flights.max(1) as f64,
        horizon,
        not_before_s,
        arrival_time: Spread::of(&times),
        failures,
    }
}
