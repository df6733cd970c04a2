//! Evaluating a trained network the way the paper does (sections "Policy evaluation" and
//! "Softplus units"): a low MAE does not make a good controller, so the policy is flown.
//!
//! [`evaluate`] runs, for one control law on the test trajectories of its dataset, of any
//! registered problem:
//! - [`optimality`]: Algorithm 1, the relative optimality (j^π − j*) / j*;
//! - [`success`]: GCImOpt's success rate (arrival at the goal within the horizon);
//! - where the target is fixed (the quadcopter): [`equilibrium`], the closed loop's rest state
//!   x_e and its distance from the target; [`stability`], Table 1's stability time per ball
//!   radius; [`profiles`], Fig. 7's control profiles;
//! - the smoothness of the flown controls ([`profiles::smoothness`]).
//!
//! [`aggregation::pick`] flies a law from fresh starts and picks the visited states that an
//! on-policy aggregation round solves from.
//!
//! [`gcimopt::evaluate`] is GCImOpt's own protocol instead: fresh tasks from the problem's
//! boxes, each against its reference optimum.
//!
//! Laws are anything implementing [`law::ControlLaw`]; a trained network becomes one through
//! [`law::NetworkLaw`]. Every result is `Serialize + Deserialize` for the coordinator.

pub mod aggregation;
pub mod equilibrium;
pub mod flight;
pub mod gcimopt;
pub mod law;
pub mod optimality;
pub mod profiles;
pub mod stability;
pub mod success;

use std::time::Instant;

use serde::{Deserialize, Serialize};
use worker::ocp::OcpSettings;
use worker::problem::{self, Goal, Problem, Quadcopter};

use crate::dataset::default_problem;
use crate::error::{Error, Result};
use equilibrium::{Equilibrium, EquilibriumSettings};
use flight::{FlightSettings, Plant};
use law::ControlLaw;
use optimality::{Optimality, TestTrajectory};
use profiles::{ControlProfiles, ProfileSettings, Smoothness};
use stability::{Stability, StabilitySettings};
use success::{Success, SuccessSettings};

/// Sampling step of the flown controls for the smoothness figures, s.
pub const DEFAULT_CONTROL_DT: f64 = 1e-2;

/// What an evaluation needs to know of the dataset the law was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvaluationInput {
    /// The problem's registry name.
    #[serde(default = "default_problem")]
    pub problem: String,
    /// One of the problem's objective names.
    pub objective: String,
    /// The fixed target; empty where the problem's goals are sampled (each trajectory has its
    /// own).
    pub target: Vec<f64>,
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
    pub success: SuccessSettings,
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
            success: SuccessSettings::default(),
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
        if self.success.samples < 2 {
            return Err(Error::setting("success.samples", "must be at least 2"));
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
        thread_count(self.threads)
    }
}

/// `threads`, or every core for 0.
pub(crate) fn thread_count(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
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
    #[serde(default = "default_problem")]
    pub problem: String,
    pub objective: String,
    /// The fixed target; empty where the problem's goals are sampled.
    pub target: Vec<f64>,
    pub nodes: usize,
    /// Ids of the test trajectories flown, ascending.
    pub trajectory_ids: Vec<i64>,
    pub optimality: Optimality,
    /// GCImOpt's success rate; `None` in evaluations stored before it was recorded.
    #[serde(default)]
    pub success: Option<Success>,
    pub equilibrium: EquilibriumOutcome,
    /// `None` when there is no equilibrium to stabilise at.
    pub stability: Option<Stability>,
    /// Fig. 7's profiles, the quadcopter's; `None` for a problem whose goals are sampled.
    pub profiles: Option<ControlProfiles>,
    /// Of the controls flown by Algorithm 1's flights (0..t_f); `None` if none flew.
    pub smoothness: Option<Smoothness>,
    pub settings: EvaluationSettings,
    pub seconds: f64,
}

/// Checks `input` against its problem: a fixed target has nx values (a dataset may move the
/// problem's own, as the quadcopter's `target` overrides do), and is empty where goals are
/// sampled; every start, and every goal where goals are sampled, has nx values.
fn check_input(problem: &dyn Problem, input: &EvaluationInput) -> Result<()> {
    let nx = problem.nx();
    let (target_len, goal_len) = match &problem.spec().goal {
        Goal::Fixed { .. } => (nx, 0),
        Goal::Sampled { .. } => (0, nx),
    };
    if input.target.len() != target_len {
        return Err(Error::setting(
            "target",
            format!(
                "{} values, problem {:?} needs {target_len} (none where goals are sampled)",
                input.target.len(),
                problem.name()
            ),
        ));
    }
    for t in &input.trajectories {
        if t.x0.len() != nx || t.goal.len() != goal_len {
            return Err(Error::Dataset(format!(
                "test trajectory {}: x0 has {} values and goal {}, problem {:?} needs {nx} and {goal_len}",
                t.id,
                t.x0.len(),
                t.goal.len(),
                problem.name()
            )));
        }
    }
    Ok(())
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
    let ocp = OcpSettings {
        nodes: input.nodes,
        ..settings.ocp
    };
    let problem =
        problem::by_name(&input.problem).map_err(|e| Error::setting("problem", e.to_string()))?;
    let objective = problem
        .spec()
        .objective(&input.objective)
        .map_err(|e| Error::setting("objective", e.to_string()))?;
    check_input(problem, input)?;
    let mut chosen = input.trajectories.clone();
    chosen.sort_by_key(|t| t.id);
    chosen.dedup_by_key(|t| t.id);
    chosen.truncate(settings.trajectories);
    if chosen.is_empty() {
        return Err(Error::Dataset("no test trajectories to evaluate on".into()));
    }
    let threads = settings.thread_count();
    let plant = Plant::new(problem, objective, &input.target);

    let (optimality, flights) = optimality::run(
        law,
        plant,
        &chosen,
        &ocp,
        &settings.flight,
        settings.control_dt,
        threads,
    );
    let success = success::success(
        law,
        plant,
        &chosen,
        objective.final_time.max,
        &settings.success,
        &settings.flight,
        threads,
    );
    let (equilibrium, stability, profiles) = fixed_target(law, plant, &chosen, settings, threads);
    Ok(Evaluation {
        problem: input.problem.clone(),
        objective: input.objective.clone(),
        target: input.target.clone(),
        nodes: input.nodes,
        trajectory_ids: chosen.iter().map(|t| t.id).collect(),
        optimality,
        success: Some(success),
        equilibrium,
        stability,
        profiles,
        smoothness: profiles::smoothness(&flights),
        settings: settings.clone(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The equilibrium, the stability times about it and Fig. 7's profiles: the quadcopter's,
/// about its fixed target (module docs of [`equilibrium`] and [`profiles`] say why only its).
/// Elsewhere the equilibrium is `NotFound` with the reason, and the others are `None`.
fn fixed_target<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    chosen: &[TestTrajectory],
    settings: &EvaluationSettings,
    threads: usize,
) -> (
    EquilibriumOutcome,
    Option<Stability>,
    Option<ControlProfiles>,
) {
    let name = plant.problem.name();
    let reason = match plant.problem.spec().goal {
        Goal::Sampled { .. } => Some(format!(
            "problem {name:?} samples its goals: there is no fixed target to rest at"
        )),
        Goal::Fixed { .. } if name != problem::DEFAULT => Some(format!(
            "the rest-state equations are the quadcopter's, not problem {name:?}'s"
        )),
        Goal::Fixed { .. } => None,
    };
    if let Some(reason) = reason {
        return (EquilibriumOutcome::NotFound(reason), None, None);
    }
    // The registered quadcopter's vehicle, Table 2's.
    let params = *Quadcopter::paper().params();
    let equilibrium = match equilibrium::equilibrium(
        law,
        plant,
        &params,
        &settings.equilibrium,
        &settings.flight,
    ) {
        Ok(e) => EquilibriumOutcome::Found(e),
        Err(e) => EquilibriumOutcome::NotFound(e.to_string()),
    };
    let stability = match &equilibrium {
        EquilibriumOutcome::Found(e) => {
            let initial: Vec<(i64, Vec<f64>)> =
                chosen.iter().map(|t| (t.id, t.x0.clone())).collect();
            Some(stability::stability(
                law,
                plant,
                &e.state,
                &initial,
                &settings.stability,
                &settings.flight,
                threads,
            ))
        }
        EquilibriumOutcome::NotFound(_) => None,
    };
    let target: Option<worker::dynamics::State> = plant.goal.try_into().ok();
    let profiles =
        target.map(|target| profiles::control_profiles(law, &params, &target, &settings.profiles));
    (equilibrium, stability, profiles)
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
