//! On-policy aggregation's picker (DAgger; Zhang, Long, Hu, E & Han's "progressive optimal
//! path sampling"): the trained law is flown from fresh starts, and of the states it visits
//! those where it did worst become the starts of the next round's optimal trajectories.
//!
//! Each flight lasts the objective's longest final time (as the success test's). Its
//! candidates are the states at `samples` uniform times after t = 0, up to its first arrival
//! at the goal (the states after it are the goal's), and only those inside the problem's
//! state bounds, which an optimal trajectory can start from, and within a quarter of its box
//! of starts' width of that box ([`BOX_REACH`]). Flights are ranked by the pick:
//! - [`Pick::Failure`]: flights that never arrived first, then by how far from the goal each
//!   ended (the largest tolerance-scaled distance of [`Arrival`](worker::problem::Arrival)'s groups);
//! - [`Pick::Cost`]: by the flight's cost up to its arrival (or the whole flight), highest
//!   first;
//! - [`Pick::Drift`]: by the largest distance of a candidate from the training data (the
//!   nearest training state, each state scaled by its box of starts' width), farthest first.
//!
//! At most one state is taken from a flight, so that one bad flight does not fill the round:
//! for drift the farthest candidate, otherwise one candidate drawn uniformly (from `seed` and
//! the start's index, the same on every machine).

use serde::{Deserialize, Serialize};
use worker::problem::{ObjectiveSpec, Problem};

use super::flight::{FlightSettings, Plant, integrate};
use super::law::ControlLaw;
use super::parallel_map;
use crate::error::{Error, Result};

/// How far beyond the box of starts a candidate may lie, as a share of the box's width on
/// each side: a policy that has flown far off is better taught where it left the region it
/// serves, and from far away no trajectory reaches the goal within the final-time bounds.
pub const BOX_REACH: f64 = 0.25;

/// What makes a visited state worth solving from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Pick {
    /// Farthest from the training data.
    Drift,
    /// On the flights that failed to arrive, or ended farthest from the goal.
    Failure,
    /// On the flights that cost the most.
    Cost,
}

impl Pick {
    pub const ALL: [Pick; 3] = [Pick::Drift, Pick::Failure, Pick::Cost];

    pub fn name(self) -> &'static str {
        match self {
            Pick::Drift => "drift",
            Pick::Failure => "failure",
            Pick::Cost => "cost",
        }
    }
}

impl std::fmt::Display for Pick {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Pick {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Pick::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                Error::setting("pick", format!("{s:?} is not one of drift, failure, cost"))
            })
    }
}

/// A fresh start: x0 and, where goals are sampled, its goal (empty for the fixed target).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Start {
    pub x0: Vec<f64>,
    pub goal: Vec<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PickSettings {
    pub pick: Pick,
    /// States to pick, at most one per flight.
    pub count: usize,
    /// Seed of the choice of a state within a flight.
    pub seed: u64,
    /// Candidate times per flight, uniform over the flight after t = 0.
    pub samples: usize,
    pub flight: FlightSettings,
    /// 0 = every core.
    pub threads: usize,
}

/// The picking flights' integrator: they only have to say where the policy goes, not what it
/// costs to the evaluation's precision, and one flight must not hold up a round. A planar
/// quadrotor's network whose clipped thrusts switch within steps kept adaptive steps (at the
/// evaluation's 1e-8, and at 1e-6 with at most 20,000 steps) busy for minutes to over 25 on
/// 1,000 flights (docs/reproduce/aggregation/planar-quadrotor-energy-3000). So RK4 at the
/// fixed step the warm start's rollout flies the same policies at: a flight's work is its
/// horizon over the step, whatever the law does.
fn pick_flight() -> FlightSettings {
    FlightSettings {
        fixed_step_s: Some(worker::policy::rollout::STEP_S),
        ..FlightSettings::default()
    }
}

impl PickSettings {
    pub fn new(pick: Pick, count: usize, seed: u64) -> Self {
        Self {
            pick,
            count,
            seed,
            samples: 20,
            flight: pick_flight(),
            threads: 0,
        }
    }
}

/// A picked state and where it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Picked {
    /// Index of the fresh start whose flight visited it.
    pub start: usize,
    /// The visited state, the next trajectory's x0.
    pub x0: Vec<f64>,
    /// Its flight's goal where goals are sampled; empty for the fixed target.
    pub goal: Vec<f64>,
    /// When the flight visited it, s.
    pub t: f64,
    /// The flight's score under the pick (higher was picked first).
    pub score: f64,
}

/// What one flight offers: its solvable visited states (time, state) and how it went.
struct Candidates {
    states: Vec<(f64, Vec<f64>)>,
    arrived: bool,
    /// Largest tolerance-scaled distance from the goal at the flight's end.
    final_distance: f64,
    /// Cost up to the first arrival (or of the whole flight).
    cost: f64,
}

/// Flies `law` from each of `starts` towards its goal (`target` where it is fixed) and picks
/// `settings.count` visited states. `data` holds training states (nx values each), which only
/// [`Pick::Drift`] reads; flights that cannot be integrated offer nothing.
pub fn pick<L: ControlLaw + ?Sized>(
    law: &L,
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    target: &[f64],
    starts: &[Start],
    data: &[Vec<f64>],
    settings: &PickSettings,
) -> Result<Vec<Picked>> {
    if settings.samples == 0 {
        return Err(Error::setting("samples", "must be at least 1"));
    }
    if settings.pick == Pick::Drift && data.is_empty() {
        return Err(Error::Dataset(
            "no training states to measure drift from".into(),
        ));
    }
    let horizon = objective.final_time.max;
    let threads = super::thread_count(settings.threads);
    let flown = parallel_map(starts, threads, |start| {
        let goal = if start.goal.is_empty() {
            target
        } else {
            &start.goal
        };
        candidates(
            law,
            Plant::new(problem, objective, goal),
            start,
            horizon,
            settings,
        )
    });
    let scale = scales(problem);
    let mut ranked: Vec<Picked> = Vec::new();
    for (i, (start, flight)) in starts.iter().zip(flown).enumerate() {
        let Some(flight) = flight.filter(|f| !f.states.is_empty()) else {
            continue;
        };
        let (score, (t, x0)) = match settings.pick {
            Pick::Drift => flight
                .states
                .into_iter()
                .map(|(t, x)| (nearest(&x, data, &scale), (t, x)))
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .expect("a non-empty candidate list"),
            other => {
                let score = match other {
                    Pick::Failure => {
                        // Any failed flight outranks every arrived one.
                        flight.final_distance + if flight.arrived { 0.0 } else { 1e12 }
                    }
                    _ => flight.cost,
                };
                let k = draw(settings.seed, i as u64, flight.states.len());
                let mut states = flight.states;
                (score, states.swap_remove(k))
            }
        };
        ranked.push(Picked {
            start: i,
            x0,
            goal: start.goal.clone(),
            t,
            score,
        });
    }
    // Highest score first; equal scores in start order, so the pick is reproducible.
    ranked.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.start.cmp(&b.start)));
    ranked.truncate(settings.count);
    Ok(ranked)
}

/// The flight from `start` through `plant` and what it offers; `None` if it cannot be flown.
fn candidates<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    start: &Start,
    horizon: f64,
    settings: &PickSettings,
) -> Option<Candidates> {
    let trajectory = integrate(law, plant, &start.x0, horizon, &settings.flight).ok()?;
    let spec = plant.problem.spec();
    let n = settings.samples;
    let times = (1..=n).map(|k| horizon * k as f64 / n as f64);
    let arrival = times
        .clone()
        .find(|&t| spec.arrival.arrived(&trajectory.state(t), plant.goal));
    let end = arrival.unwrap_or(horizon);
    let b = &spec.initial;
    let within = |x: &[f64]| {
        x.iter().enumerate().all(|(i, v)| {
            let s = &spec.states[i];
            let reach = BOX_REACH * (b.upper[i] - b.lower[i]);
            v.is_finite()
                && s.lower <= *v
                && *v <= s.upper
                && b.lower[i] - reach <= *v
                && *v <= b.upper[i] + reach
        })
    };
    let states = times
        .filter(|&t| t < end)
        .map(|t| (t, trajectory.state(t)))
        .filter(|(_, x)| within(x))
        .collect();
    Some(Candidates {
        states,
        arrived: arrival.is_some(),
        final_distance: spec
            .arrival
            .scaled_distance(&trajectory.state(horizon), plant.goal),
        cost: trajectory.cost_until(end, plant.objective),
    })
}

/// Per state, the width of the problem's box of starts (1 where it is empty), so that
/// distances in metres and radians add up.
fn scales(problem: &dyn Problem) -> Vec<f64> {
    let b = &problem.spec().initial;
    b.lower
        .iter()
        .zip(&b.upper)
        .map(|(l, u)| if u > l { u - l } else { 1.0 })
        .collect()
}

/// Scaled Euclidean distance from `x` to the nearest of `data`.
fn nearest(x: &[f64], data: &[Vec<f64>], scale: &[f64]) -> f64 {
    data.iter()
        .map(|d| {
            d.iter()
                .zip(x)
                .zip(scale)
                .map(|((a, b), s)| ((a - b) / s).powi(2))
                .sum::<f64>()
        })
        .fold(f64::INFINITY, f64::min)
        .sqrt()
}

/// A seed of its own for each `stream` of `seed` (SplitMix64's finaliser, the same on every
/// platform): neighbouring streams give unrelated values.
pub fn mix(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform index below `n` from `seed` and `stream` (multiply-shift of [`mix`]).
fn draw(seed: u64, stream: u64, n: usize) -> usize {
    ((mix(seed, stream) as u128 * n as u128) >> 64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use worker::problem::by_name;

    /// A law that holds the quadcopter's weight (m g ≈ 3.82 N) and never turns: tilted, it
    /// drifts away from its start and never arrives.
    fn drifting(_: f64, _: &[f64]) -> Vec<f64> {
        vec![3.82, 0.0]
    }

    fn starts(n: usize) -> Vec<Start> {
        let problem = by_name("quadcopter").unwrap();
        problem
            .spec()
            .sample_tasks(7, n)
            .into_iter()
            .map(|t| Start {
                x0: t.x0,
                goal: Vec::new(),
            })
            .collect()
    }

    #[test]
    fn picks_at_most_one_solvable_state_per_flight_reproducibly() {
        let problem = by_name("quadcopter").unwrap();
        let objective = problem.spec().objective("qoc").unwrap();
        let target = vec![0.0; 5];
        let starts = starts(6);
        let data: Vec<Vec<f64>> = starts.iter().map(|s| s.x0.clone()).collect();
        for pick in Pick::ALL {
            let settings = PickSettings::new(pick, 4, 3);
            let picked = pick_states(problem, objective, &target, &starts, &data, &settings);
            assert_eq!(picked.len(), 4, "{pick}");
            let mut from: Vec<usize> = picked.iter().map(|p| p.start).collect();
            from.dedup();
            assert_eq!(from.len(), 4, "{pick}: one state per flight: {picked:?}");
            for p in &picked {
                assert!(p.t > 0.0, "{pick}: a visited state, not the start: {p:?}");
                assert!(
                    p.x0.iter()
                        .zip(&problem.spec().states)
                        .all(|(v, s)| s.lower <= *v && *v <= s.upper),
                    "{pick}: inside the state bounds: {p:?}"
                );
            }
            assert!(picked.windows(2).all(|w| w[0].score >= w[1].score));
            assert_eq!(
                picked,
                pick_states(problem, objective, &target, &starts, &data, &settings),
                "{pick}: the same pick twice"
            );
        }
        assert!(matches!(
            "worst".parse::<Pick>(),
            Err(Error::Setting { field: "pick", .. })
        ));
    }

    fn pick_states(
        problem: &dyn Problem,
        objective: &ObjectiveSpec,
        target: &[f64],
        starts: &[Start],
        data: &[Vec<f64>],
        settings: &PickSettings,
    ) -> Vec<Picked> {
        pick(
            &drifting, problem, objective, target, starts, data, settings,
        )
        .unwrap()
    }

    #[test]
    fn drift_takes_the_state_farthest_from_the_data() {
        let problem = by_name("quadcopter").unwrap();
        let objective = problem.spec().objective("qoc").unwrap();
        let starts = starts(1);
        let data = vec![starts[0].x0.clone()];
        let settings = PickSettings::new(Pick::Drift, 1, 0);
        let picked = pick_states(problem, objective, &[0.0; 5], &starts, &data, &settings);
        let flight = candidates(
            &drifting,
            Plant::new(problem, objective, &[0.0; 5]),
            &starts[0],
            objective.final_time.max,
            &settings,
        )
        .unwrap();
        // The state picked is the candidate farthest from the one training state, by the
        // distance scaled by the box of starts (x, z: 20 m; vx, vz: 10 m/s; θ: its range).
        let b = &problem.spec().initial;
        let far = flight
            .states
            .iter()
            .map(|(t, x)| {
                let d: f64 = (0..5)
                    .map(|i| ((x[i] - data[0][i]) / (b.upper[i] - b.lower[i])).powi(2))
                    .sum();
                (d.sqrt(), *t)
            })
            .max_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        assert!(far.0 > 0.0);
        assert_eq!((picked[0].score, picked[0].t), far);
        assert!(!flight.arrived);
    }
}
