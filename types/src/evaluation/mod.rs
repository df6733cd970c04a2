//! Evaluating a trained network the way the paper does (sections "Policy evaluation" and
//! "Softplus units"): a low MAE does not make a good controller, so the policy is flown.
//!
//! [`evaluate`] runs, for one control law on the test trajectories of its dataset:
//! - [`optimality`]: Algorithm 1, the relative optimality (j^π − j*) / j*;
//! - [`equilibrium`]: the closed loop's rest state x_e and its distance from the target;
//! - [`stability`]: Table 1's stability time per ball radius;
//! - [`profiles`]: Fig. 7's control profiles and the smoothness of the flown controls.
//!
//! Laws are anything implementing [`law::ControlLaw`]; a trained network becomes one through
//! [`law::NetworkLaw`]. Every result is `Serialize + Deserialize` for the coordinator.

pub mod equilibrium;
pub mod flight;
pub mod law;
pub mod optimality;
pub mod profiles;
pub mod stability;

use std::time::Instant;

use serde::{Deserialize, Serialize};
use worker::dynamics::State;
use worker::ocp::{Objective, OcpSettings};

use crate::error::{Error, Result};
use equilibrium::{Equilibrium, EquilibriumSettings};
use flight::FlightSettings;
use law::ControlLaw;
use optimality::{Optimality, TestTrajectory};
use profiles::{ControlProfiles, ProfileSettings, Smoothness};
use stability::{Stability, StabilitySettings};

/// Sampling step of the flown controls for the smoothness figures, s.
pub const DEFAULT_CONTROL_DT: f64 = 1e-2;

/// What an evaluation needs to know of the dataset the law was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvaluationInput {
    pub objective: Objective,
    pub target: State,
    /// Hermite–Simpson nodes K of the dataset, used for the re-solves.
    pub nodes: usize,
    /// The test trajectories; the evaluation takes the `settings.trajectories` of them with
    /// the smallest ids.
    pub trajectories: Vec<TestTrajectory>,
}

/// Settings of [`evaluate`]; `Default` is the paper's protocol where it states one. Every
/// evaluation stores them; a field missing from a stored one (it predates the field) reads as
/// its default, as in the nested settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EvaluationSettings {
    /// N, test trajectories flown (the smallest ids; fewer if the test set is smaller).
    pub trajectories: usize,
    /// Worker threads; 0 = all available.
    pub threads: usize,
    pub flight: FlightSettings,
    /// Sampling step of the flown controls (smoothness figures), s.
    pub control_dt: f64,
    /// Optimiser settings of the re-solves; `nodes` is replaced by the input's.
    pub ocp: OcpSettings,
    pub equilibrium: EquilibriumSettings,
    pub stability: StabilitySettings,
    pub profiles: ProfileSettings,
}

impl Default for EvaluationSettings {
    fn default() -> Self {
        Self {
            trajectories: 100,
            threads: 0,
            flight: FlightSettings::default(),
            control_dt: DEFAULT_CONTROL_DT,
            ocp: OcpSettings::default(),
            equilibrium: EquilibriumSettings::default(),
            stability: StabilitySettings::default(),
            profiles: ProfileSettings::default(),
        }
    }
}

impl EvaluationSettings {
    pub fn with_trajectories(mut self, n: usize) -> Self {
        self.trajectories = n;
        self
    }

    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads;
        self
    }

    pub fn with_flight(mut self, flight: FlightSettings) -> Self {
        self.flight = flight;
        self
    }

    pub fn with_ocp(mut self, ocp: OcpSettings) -> Self {
        self.ocp = ocp;
        self
    }

    pub fn with_stability(mut self, stability: StabilitySettings) -> Self {
        self.stability = stability;
        self
    }

    pub fn with_profiles(mut self, profiles: ProfileSettings) -> Self {
        self.profiles = profiles;
        self
    }

    pub fn validate(&self) -> Result<()> {
        if self.trajectories == 0 {
            return Err(Error::setting("trajectories", "must be at least 1"));
        }
        let positive = [
            ("flight.rtol", self.flight.rtol),
            ("flight.atol", self.flight.atol),
            ("control_dt", self.control_dt),
            ("stability.horizon", self.stability.horizon),
            ("stability.scan_dt", self.stability.scan_dt),
            ("equilibrium.fd_step", self.equilibrium.fd_step),
            (
                "equilibrium.fallback_horizon",
                self.equilibrium.fallback_horizon,
            ),
        ];
        for (field, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(Error::setting(field, format!("{value} is not positive")));
            }
        }
        if self.stability.radii.iter().any(|r| r.is_nan() || *r <= 0.0) {
            return Err(Error::setting(
                "stability.radii",
                "every radius must be positive",
            ));
        }
        Ok(())
    }

    fn thread_count(&self) -> usize {
        if self.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            self.threads
        }
    }
}

/// The equilibrium, or why there is none.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EquilibriumOutcome {
    Found(Equilibrium),
    NotFound(String),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub objective: Objective,
    pub target: State,
    pub nodes: usize,
    /// Ids of the test trajectories flown, ascending.
    pub trajectory_ids: Vec<i64>,
    pub optimality: Optimality,
    pub equilibrium: EquilibriumOutcome,
    /// `None` when there is no equilibrium to stabilise at.
    pub stability: Option<Stability>,
    pub profiles: ControlProfiles,
    /// Of the controls flown by Algorithm 1's flights (0..t_f); `None` if none flew.
    pub smoothness: Option<Smoothness>,
    pub settings: EvaluationSettings,
    pub seconds: f64,
}

/// Evaluates `law` on `input`'s test trajectories.
pub fn evaluate<L: ControlLaw + ?Sized>(
    law: &L,
    input: &EvaluationInput,
    settings: &EvaluationSettings,
) -> Result<Evaluation> {
    let start = Instant::now();
    settings.validate()?;
    if input.nodes < 2 {
        return Err(Error::setting("nodes", "must be at least 2"));
    }
    let mut chosen = input.trajectories.clone();
    chosen.sort_by_key(|t| t.id);
    chosen.dedup_by_key(|t| t.id);
    chosen.truncate(settings.trajectories);
    if chosen.is_empty() {
        return Err(Error::Dataset("no test trajectories to evaluate on".into()));
    }
    let threads = settings.thread_count();
    let ocp = OcpSettings {
        nodes: input.nodes,
        ..settings.ocp
    };
    let params = ocp.params;

    let (optimality, flights) = optimality::run(
        law,
        input.objective,
        &input.target,
        &chosen,
        &ocp,
        &settings.flight,
        settings.control_dt,
        threads,
    );
    let equilibrium = match equilibrium::equilibrium(
        law,
        &params,
        &input.target,
        &settings.equilibrium,
        &settings.flight,
    ) {
        Ok(e) => EquilibriumOutcome::Found(e),
        Err(e) => EquilibriumOutcome::NotFound(e.to_string()),
    };
    let stability = match &equilibrium {
        EquilibriumOutcome::Found(e) => {
            let initial: Vec<(i64, State)> = chosen.iter().map(|t| (t.id, t.x0)).collect();
            Some(stability::stability(
                law,
                &params,
                &e.state,
                &initial,
                &settings.stability,
                &settings.flight,
                threads,
            ))
        }
        EquilibriumOutcome::NotFound(_) => None,
    };
    Ok(Evaluation {
        objective: input.objective,
        target: input.target,
        nodes: input.nodes,
        trajectory_ids: chosen.iter().map(|t| t.id).collect(),
        optimality,
        equilibrium,
        stability,
        profiles: profiles::control_profiles(law, &params, &input.target, &settings.profiles),
        smoothness: profiles::smoothness(&flights),
        settings: settings.clone(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// `f` over `items` on up to `threads` scoped threads, results in the items' order. Work is
/// handed out one item at a time, so long and short items balance.
pub(crate) fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    results.lock().expect("no worker panics holding the lock")[i] = Some(r);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("no worker panics holding the lock")
        .into_iter()
        .map(|r| r.expect("every index was taken by a worker"))
        .collect()
}
