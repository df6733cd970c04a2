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
//! Both are transcribed by [`HermiteSimpson`] and solved first by the interior point on the
//! NLP ([`interior_point`]) from a straight line; a failed first try climbs the SQP's ladder
//! of other initial guesses ([`crate::sqp`]); a failure after the ladder is returned as a
//! [`Solution`] with its status, never a panic.

use crate::dynamics::{NX, NXU, QuadcopterParams, State};
use crate::sqp::{
    self, Convexification, InteriorPointSettings, KktResiduals, Nlp, QpBackend, SqpResult,
    SqpSettings, SqpStatus, interior_point,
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

/// The fleet protocol's enum, for the jobs the coordinator sends.
impl From<Objective> for fleet_proto::v1::Objective {
    fn from(objective: Objective) -> Self {
        match objective {
            Objective::Qoc => Self::Qoc,
            Objective::Toc => Self::Toc,
        }
    }
}

/// A job's `objective` as it comes off the wire: an `i32` that may be unspecified or a
/// value this build does not know, which no job can be solved for.
impl TryFrom<i32> for Objective {
    type Error = crate::WorkerError;
    fn try_from(wire: i32) -> Result<Self, Self::Error> {
        match fleet_proto::v1::Objective::try_from(wire) {
            Ok(fleet_proto::v1::Objective::Qoc) => Ok(Objective::Qoc),
            Ok(fleet_proto::v1::Objective::Toc) => Ok(Objective::Toc),
            _ => Err(crate::WorkerError::invalid(
                "objective",
                format!("unknown objective {wire}"),
            )),
        }
    }
}

/// Outcome of one trajectory optimisation, shared with [`SqpStatus`].
pub type SolveStatus = SqpStatus;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OcpSettings {
    /// Hermite–Simpson nodes K (2K−1 grid points). The paper: 30.
    pub nodes: usize,
    pub params: QuadcopterParams,
    /// Weight α of `∫ω²` in the regularised time-optimal objective. The paper: 0.1.
    pub toc_alpha: f64,
    pub final_time: FinalTimeBounds,
    /// Settings of QOC's solves.
    pub sqp: SqpSettings,
    /// Settings of TOC's final stage (stage 2).
    pub toc_final: SqpSettings,
    /// Settings of TOC's stage 1, the smoothed problem solved from the straight line.
    pub toc_stage1: SqpSettings,
    /// Weight ε of `∫F²` in TOC's stage 1, s/N². Large enough that thrust switches are smooth
    /// over a few grid points, small enough that stage 1's switches lie where stage 2's do.
    pub toc_thrust_smoothing: f64,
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
            params: QuadcopterParams::default(),
            toc_alpha: 0.1,
            final_time: FinalTimeBounds::default(),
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
            toc_thrust_smoothing: 1e-3,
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

/// The straight-line initial guess: states linear from x0 to the target over the grid,
/// hover thrust, no pitch rate, and a final time growing with the distance to cover,
/// `T0 = (1 + 0.15‖Δ(x, z)‖ + 0.1‖Δ(vx, vz)‖) · time_scale` seconds.
pub fn initial_guess(nlp: &HermiteSimpson, time_scale: f64) -> Vec<f64> {
    let (x0, xf) = (nlp.x0, nlp.target);
    let d_pos = ((xf[0] - x0[0]).powi(2) + (xf[2] - x0[2]).powi(2)).sqrt();
    let d_vel = ((xf[1] - x0[1]).powi(2) + (xf[3] - x0[3]).powi(2)).sqrt();
    let t0 = (1.0 + 0.15 * d_pos + 0.1 * d_vel) * time_scale;
    let points = nlp.points();
    let mut z = vec![0.0; nlp.num_variables()];
    for j in 0..points {
        let s = j as f64 / (points - 1) as f64;
        for r in 0..NX {
            z[NXU * j + r] = x0[r] + s * (xf[r] - x0[r]);
        }
        z[NXU * j + NX] = nlp.params.hover_thrust();
        z[NXU * j + NX + 1] = 0.0;
    }
    z[nlp.time_index()] = t0;
    z
}

/// Where a rung of the retry ladder starts from.
#[derive(Debug, Clone, Copy)]
enum Start {
    /// [`initial_guess`] with this final-time scale.
    StraightLine(f64),
    /// TOC only: the QOC solution of the same problem, smooth and feasible.
    QocSolution,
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
        start: Start::QocSolution,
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

fn transcription(
    objective_weights: CostWeights,
    x0: &State,
    target: &State,
    settings: &OcpSettings,
) -> HermiteSimpson {
    HermiteSimpson::new(
        settings.params,
        settings.nodes,
        *x0,
        *target,
        objective_weights,
        settings.final_time,
    )
}

/// TOC's stage 1: the regularised problem smoothed by `ε ∫ F² dt`.
fn smoothed_stage(x0: &State, target: &State, settings: &OcpSettings) -> HermiteSimpson {
    let weights = CostWeights {
        thrust_sq: settings.toc_thrust_smoothing,
        ..cost_weights(Objective::Toc, settings)
    };
    transcription(weights, x0, target, settings)
}

/// The cost weights of an objective's final stage.
pub fn cost_weights(objective: Objective, settings: &OcpSettings) -> CostWeights {
    match objective {
        Objective::Qoc => CostWeights {
            time: 0.0,
            thrust_sq: 1.0,
            pitch_rate_sq: 1.0,
        },
        Objective::Toc => CostWeights {
            time: 1.0,
            thrust_sq: 0.0,
            pitch_rate_sq: settings.toc_alpha,
        },
    }
}

/// Solve one optimal control problem from `x0` to `target`.
pub fn solve(objective: Objective, x0: &State, target: &State, settings: &OcpSettings) -> Solution {
    let start = Instant::now();
    let nlp = transcription(cost_weights(objective, settings), x0, target, settings);
    if let Some(result) = outside_the_bounds(&nlp) {
        return to_solution(objective, &nlp, &result);
    }
    let own_backend = match objective {
        Objective::Qoc => settings.sqp.qp_backend,
        Objective::Toc => settings.toc_final.qp_backend,
    };
    // QOC has no QOC solution to start from; TOC may start from it first.
    let mut rungs: Vec<&Rung> = LADDER
        .iter()
        .filter(|r| objective == Objective::Toc || !matches!(r.start, Start::QocSolution))
        // A clarabel rung repeats the first one when every QP is clarabel's already.
        .filter(|r| r.qp_backend.is_none_or(|b| b != own_backend))
        .collect();
    if objective == Objective::Toc && settings.toc_start_from_qoc {
        rungs.swap(0, 1);
    }
    rungs.truncate(if settings.retry_ladder {
        rungs.len()
    } else {
        1
    });
    let mut iterations = 0;
    let mut qp_iterations = 0;
    let mut qp_fallbacks = 0;
    let mut last: Option<SqpResult> = None;
    let mut attempts = 0;
    if let Some(ip) = &settings.interior_point {
        let guess = initial_guess(&nlp, 1.0);
        let result = match objective {
            Objective::Qoc => interior_point::solve(&nlp, &guess, ip),
            Objective::Toc => {
                let stage1 = smoothed_stage(x0, target, settings);
                let first = interior_point::solve(&stage1, &guess, ip);
                tracing::debug!(status = ?first.status, iterations = first.iterations, "interior point, toc stage 1");
                iterations += first.iterations;
                qp_iterations += first.qp_iterations;
                if first.status == SqpStatus::Converged {
                    interior_point::solve(&nlp, &first.z, &settings.toc_final_interior_point)
                } else {
                    first
                }
            }
        };
        attempts += 1;
        iterations += result.iterations;
        qp_iterations += result.qp_iterations;
        tracing::debug!(status = ?result.status, iterations = result.iterations, "interior point");
        if result.status == SqpStatus::Converged || !settings.retry_ladder {
            rungs.clear();
        }
        last = Some(result);
    }
    let last_rung = rungs.len().saturating_sub(1);
    for (i, &rung) in rungs.iter().enumerate() {
        let mut sqp_settings = match objective {
            Objective::Qoc => settings.sqp,
            Objective::Toc => settings.toc_final,
        };
        sqp_settings.convexification = rung.convexification;
        sqp_settings.qp_backend = rung.qp_backend.unwrap_or(sqp_settings.qp_backend);
        let result = match (objective, rung.start) {
            (Objective::Qoc, Start::QocSolution) => continue,
            (Objective::Qoc, Start::StraightLine(scale)) => {
                sqp::solve(&nlp, &initial_guess(&nlp, scale), &sqp_settings)
            }
            (Objective::Toc, Start::QocSolution) => {
                let qoc_settings = OcpSettings {
                    retry_ladder: false,
                    ..*settings
                };
                let qoc = solve(Objective::Qoc, x0, target, &qoc_settings);
                iterations += qoc.iterations;
                qp_iterations += qoc.qp_iterations;
                qp_fallbacks += qoc.qp_fallbacks;
                if qoc.converged() {
                    let qoc_nlp =
                        transcription(cost_weights(Objective::Qoc, settings), x0, target, settings);
                    let z = qoc_nlp.pack(&qoc.x, &qoc.u, qoc.final_time);
                    sqp::solve(
                        &nlp,
                        &z,
                        &SqpSettings {
                            trust_radius_initial: 1.0,
                            ..sqp_settings
                        },
                    )
                } else if i < last_rung {
                    continue;
                } else {
                    // No rung follows to answer instead: the straight line, without stage 1.
                    sqp::solve(&nlp, &initial_guess(&nlp, 1.0), &sqp_settings)
                }
            }
            (Objective::Toc, Start::StraightLine(scale)) => {
                let guess = initial_guess(&nlp, scale);
                let stage1 = smoothed_stage(x0, target, settings);
                let mut stage1_settings = settings.toc_stage1;
                stage1_settings.convexification = rung.convexification;
                stage1_settings.qp_backend = rung.qp_backend.unwrap_or(stage1_settings.qp_backend);
                let first = sqp::solve(&stage1, &guess, &stage1_settings);
                iterations += first.iterations;
                qp_iterations += first.qp_iterations;
                qp_fallbacks += first.qp_fallbacks;
                tracing::debug!(status = ?first.status, iterations = first.iterations, "toc stage 1");
                // Stage 1's iterate helps whenever it is near feasible, and then needs no
                // trust region; its multipliers only help when it converged.
                let near =
                    first.z.iter().all(|v| v.is_finite()) && first.residuals.feasibility < 1e-2;
                let warm = SqpSettings {
                    trust_radius_initial: 1.0,
                    ..sqp_settings
                };
                if first.status == SqpStatus::Converged {
                    sqp::solve_warm(&nlp, &first.z, Some(&first.lambda), &warm)
                } else if near {
                    sqp::solve(&nlp, &first.z, &warm)
                } else {
                    sqp::solve(&nlp, &guess, &sqp_settings)
                }
            }
        };
        attempts += 1;
        iterations += result.iterations;
        qp_iterations += result.qp_iterations;
        qp_fallbacks += result.qp_fallbacks;
        tracing::debug!(status = ?result.status, iterations = result.iterations, attempt = attempts, "final stage");
        let done = result.status == SqpStatus::Converged;
        last = Some(result);
        if done {
            break;
        }
    }
    let result = last.expect("the ladder has at least one rung");
    let mut solution = to_solution(objective, &nlp, &result);
    solution.iterations = iterations;
    solution.attempts = attempts;
    solution.qp_iterations = qp_iterations;
    solution.qp_fallbacks = qp_fallbacks;
    solution.solve_ms = start.elapsed().as_secs_f64() * 1e3;
    solution
}

/// An infeasible result, without a solve, where x0 or the target lies outside the state's
/// bounds (a pitch beyond θ_max): no iterate can meet both the boundary condition and the
/// bound, and the solvers would take hundreds of iterations to say so (the evaluation's
/// re-solves towards states that a poor network flew to).
fn outside_the_bounds(nlp: &HermiteSimpson) -> Option<SqpResult> {
    let n = nlp.num_variables();
    let (mut lower, mut upper) = (vec![0.0; n], vec![0.0; n]);
    nlp.bounds(&mut lower, &mut upper);
    let last = NXU * (nlp.points() - 1);
    let outside = |state: &State, offset: usize| {
        (0..NX).any(|i| !(lower[offset + i]..=upper[offset + i]).contains(&state[i]))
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

fn to_solution(objective: Objective, nlp: &HermiteSimpson, result: &SqpResult) -> Solution {
    let z = &result.z;
    let final_time = z[nlp.time_index()];
    let points = nlp.points();
    Solution {
        objective,
        x0: nlp.x0,
        target: nlp.target,
        status: result.status,
        cost: if result.status == SqpStatus::Converged {
            result.objective
        } else {
            f64::NAN
        },
        final_time,
        iterations: result.iterations,
        attempts: 1,
        qp_iterations: result.qp_iterations,
        qp_fallbacks: result.qp_fallbacks,
        solve_ms: result.solve_ms,
        kkt: result.residuals,
        t: nlp.grid(final_time),
        x: (0..points).map(|j| nlp.state(z, j)).collect(),
        u: (0..points).map(|j| nlp.control(z, j)).collect(),
        multipliers: result.lambda.clone(),
    }
}
