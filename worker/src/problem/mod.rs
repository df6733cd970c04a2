//! Optimal control problems as plug-ins (issue 25): everything that is specific to one system,
//! behind one object-safe trait, so the transcription, the fleet and the evaluation can be
//! given a problem instead of assuming the paper's quadcopter.
//!
//! A [`Problem`] is its [`ProblemSpec`] (variables, objectives, boxes, goal, arrival test; plain
//! data, dimensions only as lengths) and its continuous dynamics `ẋ = f(x, u)` with the two
//! derivatives Hermite–Simpson collocation needs: the Jacobian `[∂f/∂x | ∂f/∂u]` and the
//! Hessian of `ψᵀf` for a multiplier ψ. Everything is f64 and SI (the units are in each
//! [`Variable`]).
//!
//! The problems, by name ([`by_name`], [`registry`]):
//! * `quadcopter` (default): the paper's, an adapter over [`crate::dynamics`] and [`crate::ocp`]'s
//!   settings;
//! * `cartpole`, `planar-quadrotor`, `quadrotor3d`: GCImOpt's benchmark systems with
//!   safe-control-gym's parameters (docs/gcimopt-sources.md has every value with its source).
//!
//! Adding a problem: a module here implementing [`Problem`] (with its `mod` line), and one line
//! in `REGISTRY`. The shared tests below (derivatives against finite differences, boxes inside
//! the bounds, dimensions, sampling) then cover it without another line.
//!
//! The transcription ([`crate::transcription::HermiteSimpson`]), the solver
//! ([`crate::ocp::solve_task`]), the fleet's jobs and their validation, the coordinator's datasets
//! and shards, the trainer and the evaluation take a problem by name; only the paper's own
//! figures (equilibrium, stability time, Fig. 7's profiles) stay the quadcopter's, as the other
//! problems sample their goals and have no single rest state.

mod cartpole;
mod cf2x;
mod dual;
mod flat;
mod planar_quadrotor;
mod quadcopter;
mod quadrotor3d;

pub use quadcopter::{Quadcopter, QuadcopterConfig};

use crate::error::WorkerError;
use crate::sqp::interior_point::InteriorPointSettings;
use crate::state_space::unit_uniform;
use crate::transcription::FinalTimeBounds;
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;
use serde::Serialize;
use std::sync::LazyLock;

/// The final-time window of the first try's held stage ([`Problem::time_hold`]): factors on
/// the guess T₀, each at least 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeHold {
    /// T ≥ T₀ / shorter.
    pub shorter: f64,
    /// T ≤ T₀ · longer.
    pub longer: f64,
}

/// A first guess on the grid ([`Problem::shaped_guess`]): one state and one control per time.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapedGuess {
    pub states: Vec<Vec<f64>>,
    pub controls: Vec<Vec<f64>>,
}

/// A system the pipeline can learn to control: its description ([`ProblemSpec`]) and its
/// dynamics with first and second derivatives.
///
/// Slices are `x`: [`Problem::nx`] states, `u`: [`Problem::nu`] controls, in the order of
/// [`ProblemSpec::states`] and [`ProblemSpec::controls`]; every output is written in full.
pub trait Problem: Send + Sync {
    fn spec(&self) -> &ProblemSpec;

    /// `out = ẋ = f(x, u)`, nx values in the states' units per second.
    fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]);

    /// `out = [∂f/∂x | ∂f/∂u]`, dense and row-major: nx rows × (nx + nu) columns.
    fn jacobian(&self, x: &[f64], u: &[f64], out: &mut [f64]);

    /// `out = ∇²_{(x,u)} (ψᵀ f(x, u))`, dense, symmetric and row-major: (nx + nu)², for the
    /// defect multipliers ψ (nx values) of the collocation's Lagrangian Hessian.
    fn contracted_hessian(&self, x: &[f64], u: &[f64], psi: &[f64], out: &mut [f64]);

    /// The entries `(row, column)` of `[∂f/∂x | ∂f/∂u]` that may be nonzero; the others must
    /// stay exactly zero (the shared test checks it). The collocation's Jacobian and the QP
    /// backends' matrices keep only these. Default: dense.
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        let n = self.nx() + self.nu();
        (0..self.nx())
            .flat_map(|r| (0..n).map(move |c| (r, c)))
            .collect()
    }

    /// The entries `(r, c)`, `r ≤ c`, of the contracted Hessian that may be nonzero for some
    /// ψ; the others must stay exactly zero. Default: the dense upper triangle.
    fn hessian_pattern(&self) -> Vec<(usize, usize)> {
        let n = self.nx() + self.nu();
        (0..n).flat_map(|r| (r..n).map(move |c| (r, c))).collect()
    }

    /// The control of the straight-line initial guess, in the controls' units. Default:
    /// GCImOpt's u = 0, moved into the control box.
    fn nominal_control(&self) -> Vec<f64> {
        self.spec()
            .controls
            .iter()
            .map(|c| 0.0f64.clamp(c.lower, c.upper))
            .collect()
    }

    /// The final time of the straight-line initial guess from `x0` to `goal`, s. Default:
    /// GCImOpt's, the middle of the objective's final-time bounds.
    fn time_guess(&self, _x0: &[f64], _goal: &[f64], final_time: &FinalTimeBounds) -> f64 {
        0.5 * (final_time.min + final_time.max)
    }

    /// The initial guesses the interior point tries from `x0` to `goal`, in order, each as
    /// the states its path passes through on the way (none: the straight line). The first is
    /// the first try; the others follow a failure, before the SQP's ladder. Default: the
    /// straight line alone.
    fn guess_paths(&self, _x0: &[f64], _goal: &[f64]) -> Vec<Vec<Vec<f64>>> {
        vec![Vec::new()]
    }

    /// A first guess that follows the problem's own dynamics, where it has one: the states and
    /// controls at each of `times` (ascending from 0 to the guess's final time) from `x0` to
    /// `goal`, inside the state and control bounds. Where it is given, the first try starts
    /// there and [`Problem::guess_paths`] follow a failure. Default: none.
    fn shaped_guess(&self, _x0: &[f64], _goal: &[f64], _times: &[f64]) -> Option<ShapedGuess> {
        None
    }

    /// The final times, s, that the shaped guess is tried at: the one whose guess breaks the
    /// collocation's constraints least (‖c(z)‖₁) starts the first try. Default: the time guess
    /// alone.
    fn shaped_guess_times(
        &self,
        x0: &[f64],
        goal: &[f64],
        final_time: &FinalTimeBounds,
    ) -> Vec<f64> {
        vec![self.time_guess(x0, goal, final_time)]
    }

    /// The interior point's settings for this problem's first try, from the caller's. Default:
    /// as given. A problem overrides a setting where its own measurements show another works
    /// better (the 3-D quadrotor drops the step radius, the quadcopter doubles it); where a
    /// first try with them fails, the caller's take the same guess before the next one.
    fn interior_point(&self, settings: InteriorPointSettings) -> InteriorPointSettings {
        settings
    }

    /// How far from its guess T₀ the first try holds the final time before freeing it: the
    /// interior point first solves, loosely, the NLP with T ∈ [T₀ / shorter, T₀ · longer],
    /// then the NLP itself from there (`ocp`). Default: not held. From a guess that is nearly
    /// at rest the first Newton steps see T as free to shrink, drive it to its lower bound,
    /// and the iterates then crawl along the control bounds of a too-short manoeuvre; held,
    /// T moves only once the trajectory is near feasible. The hold also picks the basin the
    /// final stage ends in, so its sides are measured per problem.
    fn time_hold(&self) -> Option<TimeHold> {
        None
    }

    fn name(&self) -> &'static str {
        self.spec().name
    }

    /// Number of states.
    fn nx(&self) -> usize {
        self.spec().states.len()
    }

    /// Number of controls.
    fn nu(&self) -> usize {
        self.spec().controls.len()
    }

    /// GCImOpt's input features for a goal-conditioned network of this problem, offered as
    /// an option to training. Default: none declared (the network takes state and goal as
    /// they are).
    fn input_features(&self) -> Option<InputFeatures> {
        None
    }
}

/// Which states a goal-conditioned network sees through GCImOpt's features (its
/// `transform_state_goal`): each position as the goal's minus the state's (the policy is then
/// the same wherever the task is), each angle as its sine and cosine (continuous across
/// ±π), and every other state and goal component as it is. Indices into the state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputFeatures {
    /// Positions, fed as `goal − state` only.
    pub goal_relative: &'static [usize],
    /// Angles, fed as `sin`, `cos` of the state's and of the goal's.
    pub angles: &'static [usize],
}

/// Everything about a problem that is data. Serialised as `worker problems --json` prints it
/// (an infinite bound is `null`, as JSON has no infinity).
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProblemSpec {
    /// The registry's name, e.g. `cartpole`.
    pub name: &'static str,
    /// One line: what the system is and where its values come from.
    pub summary: &'static str,
    /// Bounds are path bounds, held at every grid point (±∞ where the system has none).
    /// GCImOpt bounds only the interior nodes, but its starts and goals lie inside the bounds,
    /// so the two agree.
    pub states: Vec<Variable>,
    /// Bounds are the actuators' box.
    pub controls: Vec<Variable>,
    /// The first is the default.
    pub objectives: Vec<ObjectiveSpec>,
    /// The box that initial states are drawn from, uniformly.
    pub initial: StateBox,
    pub goal: Goal,
    pub arrival: Arrival,
}

/// A state or a control.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Variable {
    pub name: &'static str,
    /// SI unit, e.g. `m/s`, `rad`, `N`.
    pub unit: &'static str,
    /// Lower bound in `unit`; −∞ where there is none.
    pub lower: f64,
    /// Upper bound in `unit`; +∞ where there is none.
    pub upper: f64,
}

impl Variable {
    pub const fn new(name: &'static str, unit: &'static str, lower: f64, upper: f64) -> Self {
        Self {
            name,
            unit,
            lower,
            upper,
        }
    }

    /// A variable without bounds.
    pub const fn free(name: &'static str, unit: &'static str) -> Self {
        Self::new(name, unit, f64::NEG_INFINITY, f64::INFINITY)
    }
}

/// `J = time_weight · T + ∫₀ᵀ Σᵢ control_weights[i] (uᵢ − control_reference[i])² dt` with the
/// final time T free in `final_time`. A constant running cost c is the final-time term with
/// weight c; no problem here has a terminal state cost, as the goal is reached exactly.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectiveSpec {
    /// Short name, e.g. `qoc`.
    pub name: &'static str,
    /// The objective as a formula, for listings.
    pub formula: &'static str,
    /// Weight of each control's square, J's unit per (control unit² · s).
    pub control_weights: Vec<f64>,
    /// The control values the squares are taken from, in the controls' units.
    pub control_reference: Vec<f64>,
    /// Weight of T, J's unit per s.
    pub time_weight: f64,
    /// Bounds on the free final time T, s.
    pub final_time: FinalTimeBounds,
    /// Default Hermite–Simpson nodes K (K − 1 intervals).
    pub nodes: usize,
    /// A continuation: the control weights of a smoothed first stage, solved from the straight
    /// line before this objective is solved from its optimum (the quadcopter's TOC, whose
    /// bang-bang thrust a straight line starts badly). `None`: solved directly.
    pub continuation: Option<Vec<f64>>,
    /// Another objective of the problem whose optimum starts a second try at this one when the
    /// first fails (the quadcopter's TOC from its QOC optimum).
    pub warm_start_from: Option<&'static str>,
}

/// A closed box `lower ≤ x ≤ upper` over the states, in their units; `lower = upper` fixes a
/// component.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StateBox {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

impl StateBox {
    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.lower.len()
            && x.iter()
                .zip(self.lower.iter().zip(&self.upper))
                .all(|(v, (l, u))| l <= v && v <= u)
    }
}

/// Where the trajectories go.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Goal {
    /// One target state for every trajectory (the paper's origin).
    Fixed { target: Vec<f64> },
    /// A goal drawn per trajectory, one range per state.
    Sampled { components: Vec<GoalRange> },
}

/// How one component of a sampled goal is drawn.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GoalRange {
    /// Uniform in `[lower, upper]`; a single value where they are equal.
    Interval { lower: f64, upper: f64 },
    /// One of these values with equal probability (the cart-pole's θ ∈ {0, π}).
    OneOf { values: Vec<f64> },
}

impl GoalRange {
    fn contains(&self, v: f64) -> bool {
        match self {
            GoalRange::Interval { lower, upper } => *lower <= v && v <= *upper,
            GoalRange::OneOf { values } => values.contains(&v),
        }
    }

    /// The smallest interval holding every value this range can draw.
    fn hull(&self) -> (f64, f64) {
        match self {
            GoalRange::Interval { lower, upper } => (*lower, *upper),
            GoalRange::OneOf { values } => values
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, u), &v| {
                    (l.min(v), u.max(v))
                }),
        }
    }
}

impl Goal {
    /// Whether `x` is a goal this problem can give.
    pub fn contains(&self, x: &[f64]) -> bool {
        match self {
            Goal::Fixed { target } => x == target.as_slice(),
            Goal::Sampled { components } => {
                x.len() == components.len() && components.iter().zip(x).all(|(c, &v)| c.contains(v))
            }
        }
    }

    /// The smallest box holding every goal.
    pub fn hull(&self) -> StateBox {
        match self {
            Goal::Fixed { target } => StateBox {
                lower: target.clone(),
                upper: target.clone(),
            },
            Goal::Sampled { components } => {
                let (lower, upper) = components.iter().map(GoalRange::hull).unzip();
                StateBox { lower, upper }
            }
        }
    }
}

/// When a flown state has arrived at its goal: every group's Euclidean distance from the goal,
/// over the group's states, is within its tolerance (a group of one state is `|Δ| ≤ tol`).
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Arrival {
    pub groups: Vec<ToleranceGroup>,
    /// Success needs the first arrival at or after this time, s: an arrival before it fails
    /// the flight even if it arrives again later (GCImOpt's test; 0 where there is no such rule).
    pub not_before_s: f64,
}

/// States whose joint distance from the goal is bounded, e.g. the position's three axes.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToleranceGroup {
    /// Indices into the state.
    pub states: Vec<usize>,
    /// Bound on the Euclidean norm of the group's differences, in the group's (common) unit.
    pub tolerance: f64,
}

impl ToleranceGroup {
    fn one(state: usize, tolerance: f64) -> Self {
        Self {
            states: vec![state],
            tolerance,
        }
    }
}

impl Arrival {
    /// Whether `x` is within every group's tolerance of `goal` (raw differences: angles are
    /// not wrapped, as in GCImOpt).
    pub fn arrived(&self, x: &[f64], goal: &[f64]) -> bool {
        self.group_distances(x, goal)
            .all(|(d, tolerance)| d <= tolerance)
    }

    /// The largest of the groups' distances from `goal`, each over its tolerance: at most 1
    /// where `x` has arrived, and a measure of how far off it is where it has not.
    pub fn scaled_distance(&self, x: &[f64], goal: &[f64]) -> f64 {
        self.group_distances(x, goal)
            .map(|(d, tolerance)| d / tolerance)
            .fold(0.0, f64::max)
    }

    /// Per group, the Euclidean distance of its states from the goal's, and its tolerance.
    fn group_distances<'a>(
        &'a self,
        x: &'a [f64],
        goal: &'a [f64],
    ) -> impl Iterator<Item = (f64, f64)> + 'a {
        self.groups.iter().map(|g| {
            let squared: f64 = g.states.iter().map(|&i| (x[i] - goal[i]).powi(2)).sum();
            (squared.sqrt(), g.tolerance)
        })
    }
}

/// One start → goal pair.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Task {
    pub x0: Vec<f64>,
    pub goal: Vec<f64>,
}

/// The endless stream of one seed's tasks ([`ProblemSpec::tasks`]): per task the nx
/// components of x0, then one draw per sampled goal component, from one ChaCha8 stream.
pub struct Tasks {
    initial: StateBox,
    goal: Goal,
    rng: ChaCha8Rng,
}

impl Iterator for Tasks {
    type Item = Task;

    fn next(&mut self) -> Option<Task> {
        let rng = &mut self.rng;
        let (lower, upper) = (&self.initial.lower, &self.initial.upper);
        let x0 = lower
            .iter()
            .zip(upper)
            .map(|(l, u)| l + (u - l) * unit_uniform(rng))
            .collect();
        let goal = match &self.goal {
            Goal::Fixed { target } => target.clone(),
            Goal::Sampled { components } => components
                .iter()
                .map(|c| match c {
                    GoalRange::Interval { lower, upper } => {
                        lower + (upper - lower) * unit_uniform(rng)
                    }
                    GoalRange::OneOf { values } => {
                        // floor(n·U) is uniform over the n indices; min guards against n·U
                        // rounding up to n.
                        let i = (unit_uniform(rng) * values.len() as f64) as usize;
                        values[i.min(values.len() - 1)]
                    }
                })
                .collect(),
        };
        Some(Task { x0, goal })
    }
}

impl ProblemSpec {
    /// The tasks of `seed`, drawn one at a time, so that a dataset of any size is stored
    /// without holding its tasks. With a fixed goal the starts are
    /// [`crate::state_space::StateSpace::sampler`]'s, so the quadcopter's datasets keep their
    /// states.
    pub fn tasks(&self, seed: u64) -> Tasks {
        Tasks {
            initial: self.initial.clone(),
            goal: self.goal.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The first `count` of [`ProblemSpec::tasks`].
    pub fn sample_tasks(&self, seed: u64, count: usize) -> Vec<Task> {
        self.tasks(seed).take(count).collect()
    }

    /// The objective called `name`; the error names the field `objective` and lists this
    /// problem's objectives.
    pub fn objective(&self, name: &str) -> Result<&ObjectiveSpec, WorkerError> {
        self.objectives
            .iter()
            .find(|o| o.name == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.objectives.iter().map(|o| o.name).collect();
                WorkerError::invalid(
                    "objective",
                    format!(
                        "problem {} has no objective {name:?}; it has {}",
                        self.name,
                        known.join(", ")
                    ),
                )
            })
    }
}

/// Every problem, the default first. Adding a problem is its module and one line here.
static REGISTRY: LazyLock<Vec<Box<dyn Problem>>> = LazyLock::new(|| {
    vec![
        Box::new(quadcopter::Quadcopter::paper()),
        Box::new(cartpole::Cartpole::safe_control_gym()),
        Box::new(planar_quadrotor::PlanarQuadrotor::safe_control_gym()),
        Box::new(quadrotor3d::Quadrotor3d::safe_control_gym()),
    ]
});

/// The name of the default problem, the paper's quadcopter.
pub const DEFAULT: &str = "quadcopter";

/// Every registered problem, the default first.
pub fn registry() -> impl Iterator<Item = &'static dyn Problem> {
    REGISTRY.iter().map(|p| &**p)
}

/// The problem registered as `name`; the error names the field `problem` and lists the names.
pub fn by_name(name: &str) -> Result<&'static dyn Problem, WorkerError> {
    registry().find(|p| p.name() == name).ok_or_else(|| {
        let known: Vec<&str> = registry().map(|p| p.name()).collect();
        WorkerError::invalid(
            "problem",
            format!("unknown problem {name:?}; known: {}", known.join(", ")),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sqp::{HessianLayout, Nlp};

    /// One point's dynamics as an NLP with `c(x, u) = f(x, u)` and no objective, so the crate's
    /// one finite-difference checker ([`crate::sqp::assert_derivatives`]) checks the Jacobian
    /// as ∂c/∂z and the contracted Hessian as the Lagrangian Hessian ∇²(λᵀc) with λ = ψ.
    struct PointDynamics<'a>(&'a dyn Problem);

    impl PointDynamics<'_> {
        fn split<'z>(&self, z: &'z [f64]) -> (&'z [f64], &'z [f64]) {
            z.split_at(self.0.nx())
        }
    }

    impl Nlp for PointDynamics<'_> {
        fn num_variables(&self) -> usize {
            self.0.nx() + self.0.nu()
        }
        fn num_constraints(&self) -> usize {
            self.0.nx()
        }
        fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
            lower.fill(f64::NEG_INFINITY);
            upper.fill(f64::INFINITY);
        }
        fn objective(&self, _: &[f64]) -> f64 {
            0.0
        }
        fn gradient(&self, _: &[f64], grad: &mut [f64]) {
            grad.fill(0.0);
        }
        fn constraints(&self, z: &[f64], c: &mut [f64]) {
            let (x, u) = self.split(z);
            self.0.dynamics(x, u, c);
        }
        fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
            let n = self.num_variables();
            (0..self.0.nx())
                .flat_map(|r| (0..n).map(move |c| (r, c)))
                .collect()
        }
        fn jacobian_values(&self, z: &[f64], values: &mut [f64]) {
            let (x, u) = self.split(z);
            self.0.jacobian(x, u, values);
        }
        fn hessian_layout(&self) -> HessianLayout {
            HessianLayout::dense(vec![(0..self.num_variables()).collect()])
        }
        fn hessian_values(&self, z: &[f64], _: f64, lambda: &[f64], blocks: &mut [Vec<f64>]) {
            let (x, u) = self.split(z);
            self.0.contracted_hessian(x, u, lambda, &mut blocks[0]);
        }
    }

    /// Uniform draws of (x, u) inside the bounds, near where trajectories fly, and ψ in
    /// [−1, 1]ⁿˣ. A state is drawn within its path bounds and within the hull of the starts and
    /// goals widened on each side by the hull's width plus one unit (the quadcopter's position
    /// has no bounds at all); a control within its box. The whole bound range would put the 3-D
    /// quadrotor's pitch at W(φ, θ)'s singularity θ = ±π/2 (inside its ±15 rad bounds), where
    /// central differences themselves lose the checker's 1e-6 relative accuracy.
    fn random_points(p: &dyn Problem, seed: u64, count: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
        let spec = p.spec();
        let hull = spec.goal.hull();
        let ranges: Vec<(f64, f64)> = spec
            .states
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let lower = spec.initial.lower[i].min(hull.lower[i]);
                let upper = spec.initial.upper[i].max(hull.upper[i]);
                let margin = upper - lower + 1.0;
                (s.lower.max(lower - margin), s.upper.min(upper + margin))
            })
            .chain(spec.controls.iter().map(|c| (c.lower, c.upper)))
            .chain((0..p.nx()).map(|_| (-1.0, 1.0)))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = p.nx() + p.nu();
        (0..count)
            .map(|_| {
                let v: Vec<f64> = ranges
                    .iter()
                    .map(|(l, u)| l + (u - l) * unit_uniform(&mut rng))
                    .collect();
                (v[..n].to_vec(), v[n..].to_vec())
            })
            .collect()
    }

    /// The Jacobian and the ψ-contracted Hessian of `p` at `z = [x, u]` against central
    /// differences (step 1e-6), with the crate's checker and its tolerances:
    /// |analytic − fd| < 1e-6 (1 + |fd|) for the Jacobian and < 1e-5 (1 + |fd|) for the Hessian.
    pub(super) fn assert_point_derivatives(p: &dyn Problem, z: &[f64], psi: &[f64]) {
        // The checker panics with the entry that failed; this names the problem and point.
        let check = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            crate::sqp::assert_derivatives(&PointDynamics(p), z, psi, 1.0)
        }));
        assert!(check.is_ok(), "{} at z = {z:?}, ψ = {psi:?}", p.name());
    }

    /// `s`'s hand-written Jacobian and Hessian agree with num-dual's derivatives of its `rhs` to
    /// round-off (1e-12 of the largest entry), at `count` random points: a far tighter check
    /// than differences, for problems whose derivatives are typed by hand for speed.
    pub(super) fn assert_matches_dual<S, const NX: usize, const N: usize>(s: &S, count: usize)
    where
        S: Problem + super::dual::Dynamics<NX, N>,
    {
        let close = |what: &str, hand: &[f64], ad: &[f64]| {
            let scale = 1.0 + ad.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (i, (h, a)) in hand.iter().zip(ad).enumerate() {
                assert!(
                    (h - a).abs() <= 1e-12 * scale,
                    "{} {what} entry {i}: hand-written {h} vs num-dual {a}",
                    s.name()
                );
            }
        };
        for (z, psi) in random_points(s, 7, count) {
            let (x, u) = z.split_at(NX);
            let (mut hand, mut ad) = (vec![f64::NAN; NX * N], vec![f64::NAN; NX * N]);
            s.jacobian(x, u, &mut hand);
            super::dual::jacobian(s, x, u, &mut ad);
            close("Jacobian", &hand, &ad);
            let (mut hand, mut ad) = (vec![f64::NAN; N * N], vec![f64::NAN; N * N]);
            s.contracted_hessian(x, u, &psi, &mut hand);
            super::dual::contracted_hessian(s, x, u, &psi, &mut ad);
            close("Hessian", &hand, &ad);
        }
    }

    /// Every registered problem's derivatives at 25 random points ([`random_points`]); a new
    /// problem is checked here without another line.
    #[test]
    fn every_problems_derivatives_match_central_differences() {
        for p in registry() {
            for (z, psi) in random_points(p, 25, 25) {
                assert_point_derivatives(p, &z, &psi);
            }
        }
    }

    /// Entries outside a problem's declared Jacobian and Hessian patterns are exactly zero at
    /// 25 random points, and the patterns hold no duplicates (the collocation keeps only the
    /// declared entries, so a missing one would be a wrong derivative).
    #[test]
    fn every_problems_derivatives_stay_inside_their_patterns() {
        for p in registry() {
            let (nx, n) = (p.nx(), p.nx() + p.nu());
            let (jp, hp) = (p.jacobian_pattern(), p.hessian_pattern());
            let mut in_j = vec![false; nx * n];
            for &(r, c) in &jp {
                assert!(
                    r < nx && c < n && !in_j[r * n + c],
                    "{} Jacobian ({r},{c})",
                    p.name()
                );
                in_j[r * n + c] = true;
            }
            let mut in_h = vec![false; n * n];
            for &(r, c) in &hp {
                assert!(
                    r <= c && c < n && !in_h[r * n + c],
                    "{} Hessian ({r},{c})",
                    p.name()
                );
                in_h[r * n + c] = true;
                in_h[c * n + r] = true;
            }
            for (z, psi) in random_points(p, 17, 25) {
                let (x, u) = z.split_at(nx);
                let mut j = vec![f64::NAN; nx * n];
                p.jacobian(x, u, &mut j);
                let mut h = vec![f64::NAN; n * n];
                p.contracted_hessian(x, u, &psi, &mut h);
                for (i, v) in j.iter().enumerate() {
                    assert!(
                        in_j[i] || *v == 0.0,
                        "{} Jacobian ({}, {}) = {v}",
                        p.name(),
                        i / n,
                        i % n
                    );
                }
                for (i, v) in h.iter().enumerate() {
                    assert!(
                        in_h[i] || *v == 0.0,
                        "{} Hessian ({}, {}) = {v}",
                        p.name(),
                        i / n,
                        i % n
                    );
                }
            }
        }
    }

    /// The Hessian is symmetric and its dimensions are the spec's.
    #[test]
    fn every_problems_hessian_is_symmetric() {
        for p in registry() {
            let n = p.nx() + p.nu();
            for (z, psi) in random_points(p, 3, 5) {
                let mut h = vec![f64::NAN; n * n];
                p.contracted_hessian(&z[..p.nx()], &z[p.nx()..], &psi, &mut h);
                for r in 0..n {
                    for c in 0..n {
                        assert_eq!(h[r * n + c], h[c * n + r], "{} ({r},{c})", p.name());
                    }
                }
            }
        }
    }

    #[test]
    fn every_spec_is_consistent_in_its_dimensions() {
        for p in registry() {
            let s = p.spec();
            let (nx, nu) = (p.nx(), p.nu());
            assert_eq!(s.initial.lower.len(), nx, "{}", s.name);
            assert_eq!(s.initial.upper.len(), nx, "{}", s.name);
            assert_eq!(s.goal.hull().lower.len(), nx, "{}", s.name);
            assert!(!s.objectives.is_empty(), "{}", s.name);
            for o in &s.objectives {
                assert_eq!(o.control_weights.len(), nu, "{} {}", s.name, o.name);
                assert_eq!(o.control_reference.len(), nu, "{} {}", s.name, o.name);
                assert!(0.0 < o.final_time.min && o.final_time.min < o.final_time.max);
                assert!(o.nodes >= 3, "{} {}", s.name, o.name);
                if let Some(weights) = &o.continuation {
                    assert_eq!(weights.len(), nu, "{} {}", s.name, o.name);
                }
                if let Some(from) = o.warm_start_from {
                    assert!(
                        from != o.name && s.objective(from).is_ok(),
                        "{} {}",
                        s.name,
                        o.name
                    );
                }
            }
            assert_eq!(p.nominal_control().len(), nu, "{}", s.name);
            for (i, (c, v)) in s.controls.iter().zip(p.nominal_control()).enumerate() {
                assert!(
                    c.lower <= v && v <= c.upper,
                    "{} nominal control {i}",
                    s.name
                );
            }
            assert!(!s.arrival.groups.is_empty(), "{}", s.name);
            for g in &s.arrival.groups {
                assert!(g.states.iter().all(|&i| i < nx), "{}", s.name);
                assert!(g.tolerance > 0.0);
            }
            for v in s.states.iter().chain(&s.controls) {
                assert!(v.lower < v.upper, "{} {}", s.name, v.name);
            }
            assert!(
                s.controls
                    .iter()
                    .all(|c| c.lower.is_finite() && c.upper.is_finite())
            );
        }
    }

    /// The starts and goals a problem draws are feasible for its path bounds.
    #[test]
    fn every_box_lies_within_the_state_bounds() {
        for p in registry() {
            let s = p.spec();
            let hull = s.goal.hull();
            for (i, v) in s.states.iter().enumerate() {
                for (what, b) in [("initial", &s.initial), ("goal", &hull)] {
                    assert!(
                        v.lower <= b.lower[i] && b.upper[i] <= v.upper && b.lower[i] <= b.upper[i],
                        "{}: {what} box of {} [{}, {}] is outside [{}, {}]",
                        s.name,
                        v.name,
                        b.lower[i],
                        b.upper[i],
                        v.lower,
                        v.upper
                    );
                }
            }
        }
    }

    /// Every problem's shaped guess, where it has one, starts at the task's start, ends at its
    /// goal, has one state and control per time, and stays inside every bound.
    #[test]
    fn every_shaped_guess_flies_from_start_to_goal_within_the_bounds() {
        use crate::transcription::{CostWeights, HermiteSimpson};
        let mut shaped = 0;
        for p in registry() {
            let spec = p.spec();
            let objective = &spec.objectives[0];
            for task in spec.sample_tasks(7, 50) {
                let bounds = &objective.final_time;
                let nlp = HermiteSimpson::new(
                    p,
                    objective.nodes,
                    &task.x0,
                    &task.goal,
                    CostWeights::of(objective),
                    *bounds,
                );
                for t_final in p.shaped_guess_times(&task.x0, &task.goal, bounds) {
                    let times = nlp.grid(t_final);
                    let Some(guess) = p.shaped_guess(&task.x0, &task.goal, &times) else {
                        continue;
                    };
                    shaped += 1;
                    let near =
                        |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-12);
                    let name = spec.name;
                    assert_eq!(
                        (guess.states.len(), guess.controls.len()),
                        (times.len(), times.len())
                    );
                    assert!(
                        near(&guess.states[0], &task.x0),
                        "{name}: {:?}",
                        guess.states[0]
                    );
                    assert!(near(guess.states.last().unwrap(), &task.goal), "{name}");
                    for (x, u) in guess.states.iter().zip(&guess.controls) {
                        assert!(
                            spec.states
                                .iter()
                                .zip(x)
                                .all(|(b, v)| b.lower <= *v && *v <= b.upper),
                            "{name}: {x:?}"
                        );
                        assert!(
                            spec.controls
                                .iter()
                                .zip(u)
                                .all(|(b, v)| b.lower <= *v && *v <= b.upper),
                            "{name}: {u:?}"
                        );
                    }
                }
            }
        }
        assert!(shaped > 0, "no problem has a shaped guess");
    }

    #[test]
    fn sampled_tasks_lie_in_their_boxes_and_are_reproducible() {
        for p in registry() {
            let s = p.spec();
            let tasks = s.sample_tasks(11, 500);
            assert_eq!(tasks, s.sample_tasks(11, 500), "{}", s.name);
            assert_ne!(tasks, s.sample_tasks(12, 500), "{}", s.name);
            for t in &tasks {
                assert!(s.initial.contains(&t.x0), "{}: x0 {:?}", s.name, t.x0);
                assert!(s.goal.contains(&t.goal), "{}: goal {:?}", s.name, t.goal);
                assert!(s.arrival.arrived(&t.goal, &t.goal));
            }
        }
    }

    #[test]
    fn the_cartpoles_goals_are_upright_and_hanging_both() {
        let s = by_name("cartpole").unwrap().spec();
        let tasks = s.sample_tasks(0, 200);
        let upright = tasks.iter().filter(|t| t.goal[2] == 0.0).count();
        let down = tasks
            .iter()
            .filter(|t| t.goal[2] == std::f64::consts::PI)
            .count();
        assert_eq!(upright + down, 200);
        assert!((60..140).contains(&upright), "{upright} upright of 200");
    }

    #[test]
    fn an_unknown_problem_names_the_field_and_lists_the_names() {
        let err = by_name("pendulum")
            .err()
            .expect("no such problem")
            .to_string();
        assert!(err.starts_with("invalid problem:"), "{err}");
        for name in ["quadcopter", "cartpole", "planar-quadrotor", "quadrotor3d"] {
            assert!(err.contains(name), "{err}");
        }
        assert_eq!(by_name(DEFAULT).unwrap().name(), "quadcopter");
        assert_eq!(registry().next().unwrap().name(), DEFAULT);
    }

    #[test]
    fn names_are_unique_and_each_found_by_name() {
        let names: Vec<&str> = registry().map(|p| p.name()).collect();
        for (i, n) in names.iter().enumerate() {
            assert!(!names[..i].contains(n), "{n} twice");
            assert_eq!(by_name(n).unwrap().name(), *n);
        }
    }

    #[test]
    fn an_unknown_objective_names_the_field_and_lists_the_problems_objectives() {
        let s = by_name("quadcopter").unwrap().spec();
        let err = s.objective("energy").unwrap_err().to_string();
        assert!(err.starts_with("invalid objective:"), "{err}");
        assert!(err.contains("qoc, toc"), "{err}");
        assert_eq!(s.objective("toc").unwrap().name, "toc");
    }

    #[test]
    fn arrival_takes_the_euclidean_norm_of_a_group() {
        let arrival = by_name("planar-quadrotor").unwrap().spec().arrival.clone();
        let goal = [1.0, 0.0, 2.0, 0.0, 0.0, 0.0];
        // 0.03 and 0.03 per axis: within 0.05 each, but 0.0424 jointly: arrived.
        assert!(arrival.arrived(&[1.03, 0.0, 2.03, 0.0, 0.0, 0.0], &goal));
        // 0.04 and 0.04: 0.0566 jointly, beyond the position's 0.05.
        assert!(!arrival.arrived(&[1.04, 0.0, 2.04, 0.0, 0.0, 0.0], &goal));
        // θ off by 0.11 > 0.1.
        assert!(!arrival.arrived(&[1.0, 0.0, 2.0, 0.0, 0.11, 0.0], &goal));
    }

    /// One timed call: `(x, u, ψ, out)`.
    type Eval<'a> = dyn FnMut(&[f64], &[f64], &[f64], &mut [f64]) + 'a;

    /// Nanoseconds per call of `eval` over 64 points inside the bounds, the median of 5
    /// rounds of 4,000 calls (the machine is shared; the median keeps a busy round out).
    fn nanoseconds(p: &dyn Problem, eval: &mut Eval) -> f64 {
        use std::hint::black_box;
        let (nx, n) = (p.nx(), p.nx() + p.nu());
        let points = random_points(p, 1, 64);
        let mut out = vec![0.0; n * n];
        let mut rounds: Vec<f64> = (0..5)
            .map(|_| {
                let reps = 4_000;
                let start = std::time::Instant::now();
                for r in 0..reps {
                    let (z, psi) = &points[r % points.len()];
                    eval(
                        black_box(&z[..nx]),
                        black_box(&z[nx..]),
                        black_box(psi),
                        &mut out,
                    );
                    black_box(&out);
                }
                start.elapsed().as_secs_f64() * 1e9 / reps as f64
            })
            .collect();
        rounds.sort_by(f64::total_cmp);
        rounds[2]
    }

    /// f, the Jacobian and the contracted Hessian per point: each problem's own (what the
    /// solver gets), and num-dual's of the same `rhs` (docs/TUNING.md, "Issue 25: problem
    /// derivatives"). Run with `cargo test -p worker --lib problem::tests::derivative_timings
    /// -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing, not a check"]
    fn derivative_timings() {
        fn own(p: &dyn Problem) -> [f64; 3] {
            let nx = p.nx();
            let n = nx + p.nu();
            [
                nanoseconds(p, &mut |x, u, _, o| p.dynamics(x, u, &mut o[..nx])),
                nanoseconds(p, &mut |x, u, _, o| p.jacobian(x, u, &mut o[..nx * n])),
                nanoseconds(p, &mut |x, u, psi, o| p.contracted_hessian(x, u, psi, o)),
            ]
        }
        fn num_dual<S: Problem + dual::Dynamics<NX, N>, const NX: usize, const N: usize>(
            s: &S,
        ) -> [f64; 2] {
            [
                nanoseconds(s, &mut |x, u, _, o| {
                    dual::jacobian(s, x, u, &mut o[..NX * N])
                }),
                nanoseconds(s, &mut |x, u, psi, o| {
                    dual::contracted_hessian(s, x, u, psi, o)
                }),
            ]
        }
        let duals = [
            (
                "cartpole",
                num_dual::<_, { cartpole::NX }, { cartpole::N }>(
                    &cartpole::Cartpole::safe_control_gym(),
                ),
            ),
            (
                "planar-quadrotor",
                num_dual::<_, { planar_quadrotor::NX }, { planar_quadrotor::N }>(
                    &planar_quadrotor::PlanarQuadrotor::safe_control_gym(),
                ),
            ),
            (
                "quadrotor3d",
                num_dual::<_, { quadrotor3d::NX }, { quadrotor3d::N }>(
                    &quadrotor3d::Quadrotor3d::safe_control_gym(),
                ),
            ),
        ];
        println!(
            "| problem | nx + nu | f | Jacobian | Hessian | num-dual Jacobian | num-dual Hessian |"
        );
        println!("|---|---|---|---|---|---|---|");
        for p in registry() {
            let [f, j, h] = own(p);
            let dual = duals.iter().find(|(name, _)| *name == p.name());
            let [dj, dh] = dual.map_or(["–".to_string(), "–".to_string()], |(_, t)| {
                t.map(|v| format!("{v:.0} ns"))
            });
            println!(
                "| {} | {} | {f:.0} ns | {j:.0} ns | {h:.0} ns | {dj} | {dh} |",
                p.name(),
                p.nx() + p.nu()
            );
        }
    }
}
