//! The paper's two optimal control problems and how they are solved.
//!
//! * QOC: `J = ∫ (F² + ω²) dt`.
//! * TOC: `J = T + α ∫ ω² dt` (α = 0.1), by continuation as in the paper, but through a
//!   smoothed problem rather than the pure time-optimal one: stage 1 adds `ε ∫ F² dt`, which
//!   gives the bang-bang thrust smooth switches that can slide between grid points, and
//!   stage 2 (the final stage) starts from its solution. With the paper's stage 1 (`J = T`)
//!   the SQP keeps the switch placement of a chattering start and ends in a worse local
//!   optimum than IPOPT's far more often, in more iterations (docs/TUNING.md, issue 14,
//!   fifth pass).
//!
//! Any problem's objective is transcribed by [`HermiteSimpson`] and solved first by the
//! interior point on the NLP ([`interior_point`]) from the problem's shaped guess where it has
//! one ([`Problem::shaped_guess`]), else a straight line; a failed first try
//! climbs the SQP's ladder of other initial guesses ([`crate::sqp`]); a failure after the ladder
//! is returned with its status, never a panic. [`solve_task`] solves a [`Problem`]'s task;
//! [`solve`] is the quadcopter's, typed by its [`Objective`] and giving its [`Solution`]. TOC's
//! continuation is the quadcopter's objective's data ([`ObjectiveSpec::continuation`]), so any
//! problem may declare one.

use crate::dynamics::State;
use crate::policy::WarmStart;
use crate::problem::{self, ObjectiveSpec, Problem, TimeHold};
use crate::sqp::{
    self, Convexification, Declined, InteriorPointSettings, KktResiduals, Nlp, QpBackend,
    SqpResult, SqpSettings, SqpStatus, interior_point,
};
use crate::transcription::{CostWeights, FinalTimeBounds, HermiteSimpson};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// Quadratic control: `∫ (F² + ω²) dt`.
    Qoc,
    /// Regularised time optimal: `T + α ∫ ω² dt`.
    Toc,
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Objective::Qoc => "qoc",
            Objective::Toc => "toc",
        })
    }
}

impl FromStr for Objective {
    type Err = crate::WorkerError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "qoc" => Ok(Objective::Qoc),
            "toc" => Ok(Objective::Toc),
            other => Err(crate::WorkerError::invalid(
                "objective",
                format!("unknown objective {other:?}; expected \"qoc\" or \"toc\""),
            )),
        }
    }
}

/// Outcome of one trajectory optimisation, shared with [`SqpStatus`].
pub type SolveStatus = SqpStatus;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OcpSettings {
    /// Hermite–Simpson nodes K (2K−1 grid points) of [`solve`]'s quadcopter. The paper: 30.
    pub nodes: usize,
    /// Settings of QOC's solves.
    pub sqp: SqpSettings,
    /// Settings of TOC's final stage (stage 2).
    pub toc_final: SqpSettings,
    /// Settings of TOC's stage 1, the smoothed problem solved from the straight line.
    pub toc_stage1: SqpSettings,
    /// First try with the interior point on the NLP ([`interior_point`]), before the SQP's
    /// ladder; `None`: the SQP only. These settings serve the solves from the straight line
    /// (QOC, and TOC's stage 1).
    pub interior_point: Option<InteriorPointSettings>,
    /// The interior point's settings of TOC's final stage, started afresh from stage 1's
    /// point as IPOPT is: without a step radius, which gives IPOPT's optimum (docs/TUNING.md,
    /// issue 14, sixth pass).
    pub toc_final_interior_point: InteriorPointSettings,
    /// Try the other initial guesses of the ladder when the first fails.
    pub retry_ladder: bool,
    /// TOC: start the final stage from the QOC solution first (the ladder's second rung),
    /// and fall back to the continuation (stage 1, the smoothed problem, from the straight line).
    /// Default false (docs/TUNING.md has the comparison).
    pub toc_start_from_qoc: bool,
}

impl Default for OcpSettings {
    fn default() -> Self {
        Self {
            nodes: 30,
            sqp: SqpSettings::default(),
            // TOC's end game needs some δ every iteration (bang-bang thrust has no
            // curvature), so δ follows its need closely; QOC keeps 2 and 3 (docs/TUNING.md).
            toc_final: SqpSettings::builder()
                .regularization_growth(1.5)
                .regularization_decay(2.0)
                .build()
                .expect("valid by construction"),
            // Stage 1 is solved to the final stage's tolerances, and its multipliers start
            // stage 2. From the straight line it needs no trust region (docs/TUNING.md).
            toc_stage1: SqpSettings::builder()
                .regularization_growth(1.5)
                .regularization_decay(2.0)
                .trust_radius_initial(1.0)
                .build()
                .expect("valid by construction"),
            interior_point: Some(InteriorPointSettings::default()),
            toc_final_interior_point: InteriorPointSettings {
                step_radius_initial: 1.0,
                ..InteriorPointSettings::default()
            },
            retry_ladder: true,
            toc_start_from_qoc: false,
        }
    }
}

impl OcpSettings {
    /// These settings with every stage's QPs solved by `backend`.
    pub fn with_qp_backend(mut self, backend: QpBackend) -> Self {
        for sqp in [&mut self.sqp, &mut self.toc_final, &mut self.toc_stage1] {
            sqp.qp_backend = backend;
        }
        self
    }
}

/// An optimal (or, with a failed status, last-iterate) trajectory on the 2K−1 grid points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solution {
    pub objective: Objective,
    pub x0: State,
    pub target: State,
    pub status: SolveStatus,
    /// J of the objective (for TOC the regularised one), in its own units (N²·s or s).
    pub cost: f64,
    /// T, s.
    pub final_time: f64,
    /// NLP iterations (interior-point Newton steps and SQP iterations) over all stages and
    /// ladder rungs.
    pub iterations: usize,
    /// Ladder rungs tried; 1 means the first guess succeeded.
    pub attempts: usize,
    /// The SQP's QP interior-point iterations and the interior point's factorisations, over
    /// all stages and rungs.
    #[serde(skip)]
    pub qp_iterations: usize,
    /// QPs that the structured backend failed and clarabel solved instead.
    #[serde(skip)]
    pub qp_fallbacks: usize,
    pub solve_ms: f64,
    pub kkt: KktResiduals,
    pub t: Vec<f64>,
    pub x: Vec<State>,
    pub u: Vec<[f64; 2]>,
    /// Multipliers of the final NLP's constraints (L = J + λᵀc, rows as in
    /// [`HermiteSimpson`]): costate estimates, e.g. λ(T) = those of the terminal condition.
    #[serde(skip)]
    pub multipliers: Vec<f64>,
}

impl Solution {
    pub fn converged(&self) -> bool {
        self.status == SolveStatus::Converged
    }
}

/// A problem's optimum (or, with a failed status, last iterate) on the 2K−1 grid points, in
/// its own state and control order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskSolution {
    pub problem: &'static str,
    pub objective: &'static str,
    pub x0: Vec<f64>,
    pub target: Vec<f64>,
    pub status: SolveStatus,
    /// J of the objective, in its own units.
    #[serde(rename = "J")]
    pub cost: f64,
    /// T, s.
    #[serde(rename = "T")]
    pub final_time: f64,
    /// NLP iterations over all stages and ladder rungs, as [`Solution::iterations`].
    pub iterations: usize,
    /// Ladder rungs tried; 1 means the first guess succeeded.
    pub attempts: usize,
    #[serde(skip)]
    pub qp_iterations: usize,
    #[serde(skip)]
    pub qp_fallbacks: usize,
    pub solve_ms: f64,
    pub kkt: KktResiduals,
    pub t: Vec<f64>,
    /// Per grid point, the nx states.
    pub x: Vec<Vec<f64>>,
    /// Per grid point, the nu controls.
    pub u: Vec<Vec<f64>>,
    /// Multipliers of the final NLP's constraints, as [`Solution::multipliers`].
    #[serde(skip)]
    pub multipliers: Vec<f64>,
}

impl TaskSolution {
    pub fn converged(&self) -> bool {
        self.status == SolveStatus::Converged
    }
}

/// The straight-line initial guess: states linear from x0 to the target over the grid, the
/// problem's nominal control, and its final-time guess scaled by `time_scale`.
pub fn initial_guess(nlp: &HermiteSimpson, time_scale: f64) -> Vec<f64> {
    guess_through(nlp, &[], time_scale)
}

/// [`initial_guess`] along the polygon x0 → each of `via` → target, its legs over equal
/// shares of the grid.
fn guess_through(nlp: &HermiteSimpson, via: &[Vec<f64>], time_scale: f64) -> Vec<f64> {
    let problem = nlp.problem();
    let t0 = problem.time_guess(&nlp.x0, &nlp.target, &nlp.final_time) * time_scale;
    let corners: Vec<&[f64]> = std::iter::once(nlp.x0.as_slice())
        .chain(via.iter().map(Vec::as_slice))
        .chain([nlp.target.as_slice()])
        .collect();
    let legs = (corners.len() - 1) as f64;
    let points = nlp.points();
    let x: Vec<Vec<f64>> = (0..points)
        .map(|j| {
            let s = legs * j as f64 / (points - 1) as f64;
            let leg = (s as usize).min(corners.len() - 2);
            let (a, b, s) = (corners[leg], corners[leg + 1], s - leg as f64);
            a.iter().zip(b).map(|(a, b)| a + s * (b - a)).collect()
        })
        .collect();
    nlp.pack(&x, &vec![problem.nominal_control(); points], t0)
}

/// The interior point's starts, in the order its first try takes them: the problem's shaped
/// guess where it has one, then its guess paths (by default the straight line alone).
fn first_guesses<'n>(nlp: &'n HermiteSimpson) -> impl Iterator<Item = Vec<f64>> + 'n {
    let mut paths = nlp.problem().guess_paths(&nlp.x0, &nlp.target);
    if paths.is_empty() {
        paths.push(Vec::new());
    }
    shaped_guess(nlp)
        .into_iter()
        .chain(paths.into_iter().map(|via| guess_through(nlp, &via, 1.0)))
}

/// [`Problem::shaped_guess`] on the grid of each of [`Problem::shaped_guess_times`] (inside
/// the final-time bounds): the one whose ‖c(z)‖₁ is least, where there are several.
fn shaped_guess(nlp: &HermiteSimpson) -> Option<Vec<f64>> {
    let problem = nlp.problem();
    let bounds = nlp.final_time;
    let times = problem.shaped_guess_times(&nlp.x0, &nlp.target, &bounds);
    let at = |t: f64| {
        let t = t.clamp(bounds.min, bounds.max);
        let guess = problem.shaped_guess(&nlp.x0, &nlp.target, &nlp.grid(t))?;
        Some(nlp.pack(&guess.states, &guess.controls, t))
    };
    if let [t] = times[..] {
        return at(t);
    }
    let mut c = vec![0.0; nlp.num_constraints()];
    let mut violation = |z: &[f64]| {
        nlp.constraints(z, &mut c);
        c.iter().map(|v| v.abs()).sum::<f64>()
    };
    times
        .into_iter()
        .filter_map(at)
        .map(|z| (violation(&z), z))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, z)| z)
}

/// Where a rung of the retry ladder starts from.
#[derive(Debug, Clone, Copy)]
enum Start {
    /// [`initial_guess`] with this final-time scale.
    StraightLine(f64),
    /// The optimum of the objective's [`ObjectiveSpec::warm_start_from`] (TOC: QOC's), smooth
    /// and feasible.
    WarmStart,
}

/// One rung of the retry ladder.
#[derive(Debug, Clone, Copy)]
struct Rung {
    start: Start,
    convexification: Convexification,
    /// The rung's QP backend; `None`: the settings' own.
    qp_backend: Option<QpBackend>,
}

const LADDER: [Rung; 7] = [
    Rung {
        start: Start::StraightLine(1.0),
        convexification: Convexification::Mirror,
        qp_backend: None,
    },
    Rung {
        start: Start::WarmStart,
        convexification: Convexification::Mirror,
        qp_backend: None,
    },
    Rung {
        start: Start::StraightLine(1.6),
        convexification: Convexification::Mirror,
        qp_backend: None,
    },
    Rung {
        start: Start::StraightLine(0.6),
        convexification: Convexification::Mirror,
        qp_backend: None,
    },
    Rung {
        start: Start::StraightLine(1.0),
        convexification: Convexification::Project,
        qp_backend: None,
    },
    Rung {
        start: Start::StraightLine(2.5),
        convexification: Convexification::Project,
        qp_backend: None,
    },
    // clarabel, which proves infeasible QPs where the structured backend only sees a stall.
    Rung {
        start: Start::StraightLine(1.0),
        convexification: Convexification::Mirror,
        qp_backend: Some(QpBackend::Clarabel),
    },
];

/// One task of a problem as the ladder solves it: the objective's NLP, its continuation's
/// smoothed first stage, and the objective that can warm-start it.
struct Ocp<'p> {
    objective: &'p ObjectiveSpec,
    nlp: HermiteSimpson<'p>,
    smoothed: Option<HermiteSimpson<'p>>,
    warm_start_from: Option<&'p ObjectiveSpec>,
    settings: &'p OcpSettings,
}

impl<'p> Ocp<'p> {
    fn new(
        problem: &'p dyn Problem,
        objective: &'p ObjectiveSpec,
        x0: &[f64],
        goal: &[f64],
        nodes: usize,
        settings: &'p OcpSettings,
    ) -> Self {
        let transcribe =
            |cost| HermiteSimpson::new(problem, nodes, x0, goal, cost, objective.final_time);
        let smoothed = objective.continuation.as_ref().map(|weights| {
            transcribe(CostWeights {
                control_sq: weights.clone(),
                ..CostWeights::of(objective)
            })
        });
        // A name that the problem does not have starts nothing (the spec tests forbid it).
        let warm_start_from = objective
            .warm_start_from
            .and_then(|name| problem.spec().objective(name).ok());
        Self {
            objective,
            nlp: transcribe(CostWeights::of(objective)),
            smoothed,
            warm_start_from,
            settings,
        }
    }

    /// The SQP's settings of the final stage: a continuation's end game needs some δ every
    /// iteration, and has its own.
    fn final_sqp(&self) -> SqpSettings {
        if self.smoothed.is_some() {
            self.settings.toc_final
        } else {
            self.settings.sqp
        }
    }

    /// The rungs this objective climbs, in order.
    fn rungs(&self) -> Vec<&'static Rung> {
        let own_backend = self.final_sqp().qp_backend;
        let mut rungs: Vec<&Rung> = LADDER
            .iter()
            .filter(|r| self.warm_start_from.is_some() || !matches!(r.start, Start::WarmStart))
            // A clarabel rung repeats the first one when every QP is clarabel's already.
            .filter(|r| r.qp_backend.is_none_or(|b| b != own_backend))
            .collect();
        if self.warm_start_from.is_some() && self.settings.toc_start_from_qoc {
            rungs.swap(0, 1);
        }
        rungs.truncate(if self.settings.retry_ladder {
            rungs.len()
        } else {
            1
        });
        rungs
    }
}

/// What the stages and rungs of one solve spent, summed.
#[derive(Debug, Default)]
struct Effort {
    iterations: usize,
    qp_iterations: usize,
    qp_fallbacks: usize,
    attempts: usize,
}

impl Effort {
    fn add(&mut self, result: &SqpResult) {
        self.iterations += result.iterations;
        self.qp_iterations += result.qp_iterations;
        self.qp_fallbacks += result.qp_fallbacks;
    }
}

/// Solve one task of a problem: from `x0` to `goal` for `objective` on `nodes` nodes.
pub fn solve_task(
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    x0: &[f64],
    goal: &[f64],
    nodes: usize,
    settings: &OcpSettings,
) -> TaskSolution {
    solve_task_from(None, problem, objective, x0, goal, nodes, settings)
}

/// [`solve_task`] started from `policy`'s closed-loop rollout ([`WarmStart::guess`]) where
/// one is given: the interior point from the rollout as from a near-solution
/// ([`freed_time`]), then, where that fails, every try [`solve_task`] makes cold, so a warm
/// start cannot converge less often. TOC's continuation is skipped:
/// the rollout starts its final stage.
pub fn solve_task_from(
    policy: Option<&WarmStart>,
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    x0: &[f64],
    goal: &[f64],
    nodes: usize,
    settings: &OcpSettings,
) -> TaskSolution {
    let start = Instant::now();
    let ocp = &Ocp::new(problem, objective, x0, goal, nodes, settings);
    if let Some(result) = outside_the_bounds(&ocp.nlp) {
        let effort = Effort {
            attempts: 1,
            ..Effort::default()
        };
        return to_task_solution(ocp, &result, effort, start);
    }
    let mut effort = Effort::default();
    if let Some(result) = policy.and_then(|p| policy_first(ocp, p, &mut effort))
        && result.status == SqpStatus::Converged
    {
        return to_task_solution(ocp, &result, effort, start);
    }
    let mut rungs = ocp.rungs();
    let mut last = None;
    if let Some(caller) = &settings.interior_point {
        let own = problem.interior_point(*caller);
        match interior_point_tries(ocp, (&own, caller), settings.retry_ladder, &mut effort) {
            Ok(result) => {
                if result.status == SqpStatus::Converged || !settings.retry_ladder {
                    rungs.clear();
                }
                last = Some(result);
            }
            Err(declined) => {
                tracing::debug!(%declined, "interior point declined; the SQP's ladder takes the task");
            }
        }
    }
    let last_rung = rungs.len().saturating_sub(1);
    for (i, &rung) in rungs.iter().enumerate() {
        let Some(result) = climb(ocp, rung, i < last_rung, &mut effort) else {
            continue;
        };
        effort.attempts += 1;
        effort.add(&result);
        tracing::debug!(status = ?result.status, iterations = result.iterations, attempt = effort.attempts, "final stage");
        let done = result.status == SqpStatus::Converged;
        last = Some(result);
        if done {
            break;
        }
    }
    let result = last.expect("the ladder has at least one rung");
    to_task_solution(ocp, &result, effort, start)
}

/// The interior point from `policy`'s rollout on the objective's own NLP, as from the held
/// stage's iterate ([`freed_time`]); `None` where the rollout gives no finite guess or the
/// interior point declines the problem. With the SQP first (`interior_point: None`) the
/// interior point's defaults serve.
fn policy_first(ocp: &Ocp, policy: &WarmStart, effort: &mut Effort) -> Option<SqpResult> {
    let guess = policy.guess(&ocp.nlp)?;
    let problem = ocp.nlp.problem();
    let ip = problem.interior_point(ocp.settings.interior_point.unwrap_or_default());
    let warm = InteriorPointSettings {
        mu_initial: WARM_MU_INITIAL,
        bound_push: WARM_BOUND_PUSH,
        ..freed_time(&ip)
    };
    let result = interior_point::solve(&ocp.nlp, &guess, &warm).ok()?;
    tracing::debug!(status = ?result.status, iterations = result.iterations, "interior point, from the policy");
    effort.attempts += 1;
    effort.iterations += result.iterations;
    effort.qp_iterations += result.qp_iterations;
    Some(result)
}

/// The interior point from the first of [`first_guesses`] with the problem's `own` settings
/// ([`Problem::interior_point`]), then (with `retry`) from the same guess with the `caller`'s
/// where they differ, then from each next guess with the problem's, until one converges; the
/// last result, or why the interior point declines the problem. A problem's own settings are
/// tuned for the common task (the quadcopter's bolder step radius); the caller's are the
/// cautious ones that the rare task they fail still needs.
fn interior_point_tries(
    ocp: &Ocp,
    (own, caller): (&InteriorPointSettings, &InteriorPointSettings),
    retry: bool,
    effort: &mut Effort,
) -> Result<SqpResult, Declined> {
    let mut guesses = first_guesses(&ocp.nlp);
    let first = guesses.next().expect("a guess path at least");
    let mut result = interior_point_first(ocp, &first, own, effort)?;
    if retry && result.status != SqpStatus::Converged && own != caller {
        result = interior_point_first(ocp, &first, caller, effort)?;
    }
    // The next guess is built only once the last try has failed: most tasks never need it.
    while retry && result.status != SqpStatus::Converged {
        let Some(guess) = guesses.next() else { break };
        result = interior_point_first(ocp, &guess, own, effort)?;
    }
    Ok(result)
}

/// The interior point from `guess` (one of [`first_guesses`]), through the stage that
/// holds T near its guess where the problem asks for one ([`Problem::time_hold`]), and the
/// continuation's smoothed stage where the objective has one.
fn interior_point_first(
    ocp: &Ocp,
    guess: &[f64],
    ip: &InteriorPointSettings,
    effort: &mut Effort,
) -> Result<SqpResult, Declined> {
    let held = ocp
        .nlp
        .problem()
        .time_hold()
        .and_then(|hold| hold_time(ocp, guess, hold, ip, effort));
    let (guess, ip) = match &held {
        Some(z) => (z.as_slice(), &freed_time(ip)),
        None => (guess, ip),
    };
    let result = match &ocp.smoothed {
        None => interior_point::solve(&ocp.nlp, guess, ip)?,
        Some(stage1) => {
            let first = interior_point::solve(stage1, guess, ip)?;
            tracing::debug!(status = ?first.status, iterations = first.iterations, "interior point, stage 1");
            effort.iterations += first.iterations;
            effort.qp_iterations += first.qp_iterations;
            if first.status == SqpStatus::Converged {
                interior_point::solve(&ocp.nlp, &first.z, &ocp.settings.toc_final_interior_point)?
            } else {
                first
            }
        }
    };
    effort.attempts += 1;
    effort.iterations += result.iterations;
    effort.qp_iterations += result.qp_iterations;
    tracing::debug!(status = ?result.status, iterations = result.iterations, "interior point");
    Ok(result)
}

/// The held stage's tolerances: it only has to bring the iterate near a feasible trajectory
/// of about the right duration, which the final stage then polishes (scaled NLP error, and
/// c(z) in the constraints' units).
const HELD_TOLERANCE: f64 = 1e-2;
const HELD_FEASIBILITY: f64 = 1e-4;
/// The first barrier parameter once T is freed: the held stage's iterate is near an optimum,
/// and a barrier of 0.1 would push it back off its active bounds (23.1 NLP iterations per
/// cart-pole task against 24.3 with μ₀ = 0.1 on 300 tasks, T held within 1.3 of its guess;
/// docs/TUNING.md, issue 25).
const FREED_MU_INITIAL: f64 = 1e-5;

/// The first barrier parameter from a policy's rollout: the final one (the tolerance's
/// tenth), so that the one barrier problem solved is the NLP's own, as IPOPT's warm starts
/// do; and how little the rollout is pushed off its bounds (a control the policy holds at
/// its bound stays there). With [`FREED_MU_INITIAL`]'s 1e-5 and the default push of 1e-2
/// the interior point takes 13 iterations even from the optimum itself, with these 2
/// (docs/TUNING.md, issue 28).
const WARM_MU_INITIAL: f64 = 1e-9;
const WARM_BOUND_PUSH: f64 = 1e-8;

/// The objective's NLP with T held near the guess's T (and inside the objective's own
/// bounds), solved loosely from `guess`; its iterate where it converged.
fn hold_time(
    ocp: &Ocp,
    guess: &[f64],
    hold: TimeHold,
    ip: &InteriorPointSettings,
    effort: &mut Effort,
) -> Option<Vec<f64>> {
    let nlp = &ocp.nlp;
    let t0 = guess[nlp.time_index()];
    let bounds = ocp.objective.final_time;
    let held = HermiteSimpson::new(
        nlp.problem(),
        nlp.nodes,
        &nlp.x0,
        &nlp.target,
        CostWeights::of(ocp.objective),
        FinalTimeBounds {
            min: (t0 / hold.shorter).max(bounds.min),
            max: (t0 * hold.longer).min(bounds.max),
        },
    );
    let loose = InteriorPointSettings {
        tol: HELD_TOLERANCE,
        tol_feasibility: HELD_FEASIBILITY,
        ..*ip
    };
    let result = interior_point::solve(&held, guess, &loose).ok()?;
    tracing::debug!(status = ?result.status, iterations = result.iterations, "interior point, T held");
    effort.iterations += result.iterations;
    effort.qp_iterations += result.qp_iterations;
    (result.status == SqpStatus::Converged).then_some(result.z)
}

/// The interior point's settings from the held stage's iterate: a small first barrier, and
/// no step radius (the iterate is no poor guess).
fn freed_time(ip: &InteriorPointSettings) -> InteriorPointSettings {
    InteriorPointSettings {
        mu_initial: FREED_MU_INITIAL,
        step_radius_initial: 1.0,
        ..*ip
    }
}

/// One rung of the SQP's ladder; `None` where it has nothing to try and a later rung answers.
fn climb(ocp: &Ocp, rung: &Rung, more_follow: bool, effort: &mut Effort) -> Option<SqpResult> {
    let mut sqp_settings = ocp.final_sqp();
    sqp_settings.convexification = rung.convexification;
    sqp_settings.qp_backend = rung.qp_backend.unwrap_or(sqp_settings.qp_backend);
    let nlp = &ocp.nlp;
    let warm = SqpSettings {
        trust_radius_initial: 1.0,
        ..sqp_settings
    };
    match (rung.start, &ocp.smoothed) {
        (Start::WarmStart, _) => {
            let from = ocp.warm_start_from?;
            let settings = OcpSettings {
                retry_ladder: false,
                ..*ocp.settings
            };
            let other = solve_task(
                nlp.problem(),
                from,
                &nlp.x0,
                &nlp.target,
                nlp.nodes,
                &settings,
            );
            effort.iterations += other.iterations;
            effort.qp_iterations += other.qp_iterations;
            effort.qp_fallbacks += other.qp_fallbacks;
            if other.converged() {
                let z = nlp.pack(&other.x, &other.u, other.final_time);
                Some(sqp::solve(nlp, &z, &warm))
            } else if more_follow {
                None
            } else {
                // No rung follows to answer instead: the straight line, without stage 1.
                Some(sqp::solve(nlp, &initial_guess(nlp, 1.0), &sqp_settings))
            }
        }
        (Start::StraightLine(scale), None) => {
            Some(sqp::solve(nlp, &initial_guess(nlp, scale), &sqp_settings))
        }
        (Start::StraightLine(scale), Some(stage1)) => {
            let guess = initial_guess(nlp, scale);
            let mut stage1_settings = ocp.settings.toc_stage1;
            stage1_settings.convexification = rung.convexification;
            stage1_settings.qp_backend = rung.qp_backend.unwrap_or(stage1_settings.qp_backend);
            let first = sqp::solve(stage1, &guess, &stage1_settings);
            effort.add(&first);
            tracing::debug!(status = ?first.status, iterations = first.iterations, "stage 1");
            // Stage 1's iterate helps whenever it is near feasible, and then needs no
            // trust region; its multipliers only help when it converged.
            let near = first.z.iter().all(|v| v.is_finite()) && first.residuals.feasibility < 1e-2;
            Some(if first.status == SqpStatus::Converged {
                sqp::solve_warm(nlp, &first.z, Some(&first.lambda), &warm)
            } else if near {
                sqp::solve(nlp, &first.z, &warm)
            } else {
                sqp::solve(nlp, &guess, &sqp_settings)
            })
        }
    }
}

/// Solve the quadcopter's optimal control problem from `x0` to `target`.
pub fn solve(objective: Objective, x0: &State, target: &State, settings: &OcpSettings) -> Solution {
    let quadcopter = problem::by_name(problem::DEFAULT).expect("the quadcopter is registered");
    let spec = quadcopter
        .spec()
        .objective(&objective.to_string())
        .expect("the quadcopter has both objectives");
    let s = solve_task(quadcopter, spec, x0, target, settings.nodes, settings);
    let state = |x: &[f64]| -> State { x.try_into().expect("the quadcopter has 5 states") };
    Solution {
        objective,
        x0: *x0,
        target: *target,
        status: s.status,
        cost: s.cost,
        final_time: s.final_time,
        iterations: s.iterations,
        attempts: s.attempts,
        qp_iterations: s.qp_iterations,
        qp_fallbacks: s.qp_fallbacks,
        solve_ms: s.solve_ms,
        kkt: s.kkt,
        t: s.t,
        x: s.x.iter().map(|x| state(x)).collect(),
        u: s.u.iter().map(|u| [u[0], u[1]]).collect(),
        multipliers: s.multipliers,
    }
}

/// An infeasible result, without a solve, where x0 or the target lies outside the state's
/// bounds (a pitch beyond θ_max): no iterate can meet both the boundary condition and the
/// bound, and the solvers would take hundreds of iterations to say so (the evaluation's
/// re-solves towards states that a poor network flew to).
fn outside_the_bounds(nlp: &HermiteSimpson) -> Option<SqpResult> {
    let n = nlp.num_variables();
    let (mut lower, mut upper) = (vec![0.0; n], vec![0.0; n]);
    nlp.bounds(&mut lower, &mut upper);
    let last = nlp.point_offset(nlp.points() - 1);
    let outside = |state: &[f64], offset: usize| {
        state
            .iter()
            .enumerate()
            .any(|(i, v)| !(lower[offset + i]..=upper[offset + i]).contains(v))
    };
    if !(outside(&nlp.x0, 0) || outside(&nlp.target, last)) {
        return None;
    }
    Some(SqpResult {
        status: SqpStatus::Infeasible,
        z: initial_guess(nlp, 1.0),
        lambda: vec![0.0; nlp.num_constraints()],
        bound_multipliers: vec![0.0; n],
        objective: f64::NAN,
        iterations: 0,
        qp_iterations: 0,
        qp_fallbacks: 0,
        residuals: KktResiduals::default(),
        solve_ms: 0.0,
    })
}

fn to_task_solution(ocp: &Ocp, result: &SqpResult, effort: Effort, start: Instant) -> TaskSolution {
    let nlp = &ocp.nlp;
    let z = &result.z;
    let final_time = z[nlp.time_index()];
    let points = nlp.points();
    TaskSolution {
        problem: nlp.problem().name(),
        objective: ocp.objective.name,
        x0: nlp.x0.clone(),
        target: nlp.target.clone(),
        status: result.status,
        cost: if result.status == SqpStatus::Converged {
            result.objective
        } else {
            f64::NAN
        },
        final_time,
        iterations: effort.iterations,
        attempts: effort.attempts,
        qp_iterations: effort.qp_iterations,
        qp_fallbacks: effort.qp_fallbacks,
        solve_ms: start.elapsed().as_secs_f64() * 1e3,
        kkt: result.residuals,
        t: nlp.grid(final_time),
        x: (0..points).map(|j| nlp.state(z, j).to_vec()).collect(),
        u: (0..points).map(|j| nlp.control(z, j).to_vec()).collect(),
        multipliers: result.lambda.clone(),
    }
}
