//! Checks that a trajectory someone claims to have solved is a solution of the job it was
//! leased for: the coordinator cannot trust a worker's word, but it can re-evaluate the
//! claim with the very NLP the solver solves ([`HermiteSimpson`] of the job's problem, built
//! as [`crate::ocp::solve_task`] builds it), which costs one pass over the 2K−1 points
//! instead of a solve. Any registered problem is checked the same way.
//!
//! A claim passes when, within [`Tolerances`]:
//! * it has 2K−1 finite points, t runs uniformly from 0 to T and T lies within the
//!   objective's final-time bounds (`time_grid`, `final_time`);
//! * x(0) is the job's x0 and x(T) its goal (`initial_state`, `final_state`);
//! * every state and control bound of the problem holds (`bounds`);
//! * every Hermite–Simpson defect is below the tolerance (`defects`);
//! * J recomputed from the grid agrees with the reported cost, when there is one (`cost`).
//!
//! A failure is a [`WorkerError::Invalid`] whose `field` is the name of the failed check.

use crate::WorkerError;
use crate::problem::{ObjectiveSpec, Problem};
use crate::sqp::Nlp;
use crate::transcription::{CostWeights, HermiteSimpson};

/// How far a claim may be from exact. The solver meets its constraints to 1e-9 (sup norm),
/// so these leave three orders of margin for a genuine solution while a corrupted one (a
/// shifted control, another x0, a made-up cost) misses by far more.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    /// Defects and boundary conditions: |c| ≤ constraint · max(1, |largest value of that state
    /// on the grid|), so rows of large positions are not held to a tighter relative standard.
    pub constraint: f64,
    /// Absolute slack beyond a state, control or final-time bound.
    pub bound: f64,
    /// |t_j − j·T/(2K−2)| ≤ time · max(1, T).
    pub time: f64,
    /// |J_reported − J_recomputed| ≤ cost · max(1, |J_recomputed|).
    pub cost: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Self {
            constraint: 1e-6,
            bound: 1e-6,
            time: 1e-9,
            cost: 1e-6,
        }
    }
}

/// What a solver result claims, in the wire layout: t per point, x row-major (the problem's
/// nx states per point), u row-major (its nu controls per point).
#[derive(Debug, Clone, Copy)]
pub struct Claim<'a> {
    pub t: &'a [f64],
    pub x: &'a [f64],
    pub u: &'a [f64],
    pub final_time: f64,
    /// The reported J; `None` for a grid that comes without one (a sealed shard's), which
    /// then skips the cost check.
    pub cost: Option<f64>,
}

/// The task a job poses: the one `ocp::solve_task(problem, objective, x0, goal, nodes, _)`
/// solves.
#[derive(Clone, Copy)]
pub struct Job<'a> {
    pub problem: &'a dyn Problem,
    pub objective: &'a ObjectiveSpec,
    pub nodes: usize,
    /// The problem's nx states.
    pub x0: &'a [f64],
    /// The trajectory's goal (the fixed target where the problem has one), nx states.
    pub goal: &'a [f64],
}

impl std::fmt::Debug for Job<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Job")
            .field("problem", &self.problem.name())
            .field("objective", &self.objective.name)
            .field("nodes", &self.nodes)
            .field("x0", &self.x0)
            .field("goal", &self.goal)
            .finish()
    }
}

fn fail(check: &str, reason: String) -> WorkerError {
    WorkerError::invalid(check, reason)
}

/// Checks `claim` against `job`; the error's field names the failed check.
pub fn check(job: &Job<'_>, claim: &Claim<'_>, tol: &Tolerances) -> Result<(), WorkerError> {
    let (nx, nu) = (job.problem.nx(), job.problem.nu());
    if job.nodes < 2 {
        return Err(fail("shape", format!("{} nodes", job.nodes)));
    }
    for (name, values) in [("x0", job.x0), ("goal", job.goal)] {
        if values.len() != nx {
            return Err(fail(
                "shape",
                format!(
                    "the job's {name} has {} values, the problem {nx} states",
                    values.len()
                ),
            ));
        }
    }
    let nlp = HermiteSimpson::new(
        job.problem,
        job.nodes,
        job.x0,
        job.goal,
        CostWeights::of(job.objective),
        job.objective.final_time,
    );
    let points = nlp.points();
    for (name, values, width) in [("t", claim.t, 1), ("x", claim.x, nx), ("u", claim.u, nu)] {
        if values.len() != points * width {
            return Err(fail(
                "shape",
                format!(
                    "{name} has {} values, expected {} ({points} points × {width})",
                    values.len(),
                    points * width
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(fail("shape", format!("{name}[{i}] is {}", values[i])));
        }
    }
    let t_final = claim.final_time;
    if !t_final.is_finite() {
        return Err(fail("final_time", format!("T = {t_final}")));
    }
    check_time_grid(&nlp, claim.t, t_final, tol)?;

    let states: Vec<&[f64]> = claim.x.chunks_exact(nx).collect();
    let controls: Vec<&[f64]> = claim.u.chunks_exact(nu).collect();
    let z = nlp.pack(&states, &controls, t_final);
    check_bounds(&nlp, &z, tol)?;
    check_constraints(job, &nlp, &z, &states, tol)?;

    let Some(cost) = claim.cost else {
        return Ok(());
    };
    let recomputed = nlp.objective(&z);
    let allowed = tol.cost * recomputed.abs().max(1.0);
    // A NaN cost fails too: it is within no distance of anything.
    let within = (cost - recomputed).abs() <= allowed;
    if !within {
        return Err(fail(
            "cost",
            format!("reported J = {cost} but the grid gives {recomputed} (tolerance {allowed:e})"),
        ));
    }
    Ok(())
}

/// The defects and the boundary conditions, each row within the tolerance scaled by its
/// state's largest magnitude on the grid.
fn check_constraints(
    job: &Job<'_>,
    nlp: &HermiteSimpson,
    z: &[f64],
    states: &[&[f64]],
    tol: &Tolerances,
) -> Result<(), WorkerError> {
    let nx = job.problem.nx();
    let names = &job.problem.spec().states;
    let mut scale = vec![1.0f64; nx];
    for x in states {
        for r in 0..nx {
            scale[r] = scale[r].max(x[r].abs());
        }
    }
    let mut c = vec![0.0; nlp.num_constraints()];
    nlp.constraints(z, &mut c);
    // Boundary rows first: a wrong x0 or goal also breaks the defects next to it, and
    // the boundary condition is the more telling name for that.
    let (first, last) = nlp.boundary_rows();
    let rows = (first..c.len()).chain(0..first);
    for row in rows {
        let (value, r) = (c[row], row % nx);
        let allowed = tol.constraint * scale[r];
        if value.abs() <= allowed {
            continue;
        }
        let state = names[r].name;
        return Err(if row >= last {
            fail(
                "final_state",
                format!(
                    "{state}(T) is {value} off the goal {} (tolerance {allowed:e})",
                    job.goal[r]
                ),
            )
        } else if row >= first {
            fail(
                "initial_state",
                format!(
                    "{state}(0) is {value} off the job's x0 {} (tolerance {allowed:e})",
                    job.x0[r]
                ),
            )
        } else {
            let interval = row / (2 * nx);
            let block = if (row / nx).is_multiple_of(2) {
                "midpoint"
            } else {
                "Simpson"
            };
            fail(
                "defects",
                format!(
                    "the {block} defect of {state} in interval {interval} is {value:e} (tolerance {allowed:e})"
                ),
            )
        });
    }
    Ok(())
}

fn check_time_grid(
    nlp: &HermiteSimpson,
    t: &[f64],
    t_final: f64,
    tol: &Tolerances,
) -> Result<(), WorkerError> {
    let allowed = tol.time * t_final.abs().max(1.0);
    for (j, (&claimed, exact)) in t.iter().zip(nlp.grid(t_final)).enumerate() {
        if (claimed - exact).abs() > allowed {
            return Err(fail(
                "time_grid",
                format!(
                    "t[{j}] = {claimed}, but a uniform grid from 0 to T = {t_final} has {exact} there"
                ),
            ));
        }
    }
    Ok(())
}

fn check_bounds(nlp: &HermiteSimpson, z: &[f64], tol: &Tolerances) -> Result<(), WorkerError> {
    let n = nlp.num_variables();
    let (mut lower, mut upper) = (vec![0.0; n], vec![0.0; n]);
    nlp.bounds(&mut lower, &mut upper);
    let spec = nlp.problem().spec();
    // Per point: the states, then the controls, as the decision vector lays them out.
    let names: Vec<&str> = spec
        .states
        .iter()
        .chain(&spec.controls)
        .map(|v| v.name)
        .collect();
    let nxu = names.len();
    for i in 0..n {
        if lower[i] - tol.bound <= z[i] && z[i] <= upper[i] + tol.bound {
            continue;
        }
        let (check, what) = if i == nlp.time_index() {
            ("final_time", "T".to_owned())
        } else {
            ("bounds", format!("{} at point {}", names[i % nxu], i / nxu))
        };
        return Err(fail(
            check,
            format!("{what} is {}, outside [{}, {}]", z[i], lower[i], upper[i]),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ocp::{self, OcpSettings, TaskSolution};
    use crate::problem;
    use proptest::prelude::*;
    use std::sync::OnceLock;

    const NODES: usize = 12;

    /// A genuine converged solution and the job it solves.
    struct Case {
        problem: &'static dyn Problem,
        objective: &'static ObjectiveSpec,
        x0: Vec<f64>,
        goal: Vec<f64>,
        solution: TaskSolution,
    }

    impl Case {
        fn job(&self) -> Job<'_> {
            Job {
                problem: self.problem,
                objective: self.objective,
                nodes: NODES,
                x0: &self.x0,
                goal: &self.goal,
            }
        }
    }

    fn solve(problem: &'static dyn Problem, objective: &str, x0: &[f64], goal: &[f64]) -> Case {
        let objective = problem.spec().objective(objective).unwrap();
        let settings = OcpSettings {
            nodes: NODES,
            ..OcpSettings::default()
        };
        let solution = ocp::solve_task(problem, objective, x0, goal, NODES, &settings);
        Case {
            problem,
            objective,
            x0: x0.to_vec(),
            goal: goal.to_vec(),
            solution,
        }
    }

    /// Genuine converged solutions: the quadcopter's QOC and TOC from the paper's example and
    /// QOC from another start (the first three), then, for every other registered problem, each
    /// of its objectives on the first of its sampled tasks that converges at `NODES`.
    fn solutions() -> &'static [Case] {
        static SOLUTIONS: OnceLock<Vec<Case>> = OnceLock::new();
        SOLUTIONS.get_or_init(|| {
            let quadcopter = problem::by_name("quadcopter").unwrap();
            let origin = [0.0; 5];
            let mut cases: Vec<Case> = [
                ("qoc", [-5.0, 2.0, 0.0, 2.0, 0.0]),
                ("toc", [-5.0, 2.0, 0.0, 2.0, 0.0]),
                ("qoc", [3.0, -1.0, 4.0, 0.5, 0.3]),
            ]
            .into_iter()
            .map(|(objective, x0)| solve(quadcopter, objective, &x0, &origin))
            .collect();
            for p in problem::registry().filter(|p| p.name() != "quadcopter") {
                for objective in &p.spec().objectives {
                    let case = p
                        .spec()
                        .sample_tasks(11, 8)
                        .into_iter()
                        .map(|task| solve(p, objective.name, &task.x0, &task.goal))
                        .find(|case| case.solution.converged());
                    cases.push(case.unwrap_or_else(|| {
                        panic!("{} {}: no task converged", p.name(), objective.name)
                    }));
                }
            }
            for case in &cases {
                assert!(
                    case.solution.converged(),
                    "{} {} from {:?}: {:?}",
                    case.problem.name(),
                    case.objective.name,
                    case.x0,
                    case.solution.status
                );
            }
            cases
        })
    }

    /// The wire form of a solution: (t, x, u, T, J).
    type Wire = (Vec<f64>, Vec<f64>, Vec<f64>, f64, f64);

    fn wire(s: &TaskSolution) -> Wire {
        (
            s.t.clone(),
            s.x.iter().flatten().copied().collect(),
            s.u.iter().flatten().copied().collect(),
            s.final_time,
            s.cost,
        )
    }

    fn verdict(job: &Job<'_>, (t, x, u, final_time, cost): &Wire) -> Result<(), WorkerError> {
        let claim = Claim {
            t,
            x,
            u,
            final_time: *final_time,
            cost: Some(*cost),
        };
        check(job, &claim, &Tolerances::default())
    }

    fn failed_check(result: Result<(), WorkerError>) -> String {
        match result {
            Err(WorkerError::Invalid { field, .. }) => field,
            other => panic!("expected a failed check, got {other:?}"),
        }
    }

    #[test]
    fn genuine_solutions_of_every_problem_pass() {
        let names: Vec<&str> = solutions().iter().map(|c| c.problem.name()).collect();
        for p in problem::registry() {
            assert!(names.contains(&p.name()), "{} has no case", p.name());
        }
        for case in solutions() {
            verdict(&case.job(), &wire(&case.solution)).unwrap();
        }
    }

    #[test]
    fn each_kind_of_wrong_result_fails_its_own_check() {
        let (case, other) = (&solutions()[0], &solutions()[2]);
        let good = wire(&case.solution);
        let with = |f: &dyn Fn(&mut Wire)| {
            let mut w = good.clone();
            f(&mut w);
            failed_check(verdict(&case.job(), &w))
        };
        // A genuine solution of another x0, labelled as this job's.
        assert_eq!(
            failed_check(verdict(&case.job(), &wire(&other.solution))),
            "initial_state"
        );
        verdict(&other.job(), &wire(&other.solution)).unwrap();
        assert_eq!(with(&|w| w.1[0] += 0.5), "initial_state");
        let last = good.1.len() - 5;
        assert_eq!(with(&|w| w.1[last] += 1.0), "final_state");
        assert_eq!(with(&|w| w.2[2] = 20.0), "bounds");
        assert_eq!(with(&|w| w.2[2] = -3.0), "bounds");
        assert_eq!(with(&|w| w.2[3] = 100.0), "bounds");
        assert_eq!(with(&|w| w.1[5 + 4] = 2.0), "bounds");
        assert_eq!(with(&|w| w.3 = 1e6), "time_grid");
        assert_eq!(
            with(&|w| {
                w.3 = 1e6;
                w.0 = (0..w.0.len())
                    .map(|j| 1e6 * j as f64 / (w.0.len() - 1) as f64)
                    .collect();
            }),
            "final_time"
        );
        assert_eq!(
            with(&|w| w.2.iter_mut().step_by(2).for_each(|f| *f += 0.5)),
            "defects"
        );
        assert_eq!(with(&|w| w.4 = -1.0), "cost");
        assert_eq!(with(&|w| w.4 = 1e9), "cost");
        assert_eq!(with(&|w| w.0.truncate(3)), "shape");
        assert_eq!(with(&|w| w.1[7] = f64::NAN), "shape");
    }

    /// The same checks on every problem, with perturbations chosen from its own bounds.
    #[test]
    fn every_problems_wrong_results_fail_their_own_checks() {
        for case in solutions() {
            let (spec, job) = (case.problem.spec(), case.job());
            let (nx, nu) = (case.problem.nx(), case.problem.nu());
            let good = wire(&case.solution);
            let with = |f: &dyn Fn(&mut Wire)| {
                let mut w = good.clone();
                f(&mut w);
                failed_check(verdict(&job, &w))
            };
            let name = format!("{} {}", spec.name, case.objective.name);
            assert_eq!(with(&|w| w.1[0] += 0.5), "initial_state", "{name}");
            let last = good.1.len() - nx;
            assert_eq!(with(&|w| w.1[last] += 1.0), "final_state", "{name}");
            let (i, bounded) = spec
                .controls
                .iter()
                .enumerate()
                .find(|(_, c)| c.upper.is_finite())
                .expect("every problem bounds a control");
            assert_eq!(
                with(&|w| w.2[nu + i] = bounded.upper + 1.0),
                "bounds",
                "{name}"
            );
            // The state with the widest bounds, moved at the first midpoint: inside its
            // bounds, outside the collocation.
            let widest = (0..nx)
                .max_by(|&a, &b| {
                    let span = |v: &crate::problem::Variable| v.upper - v.lower;
                    span(&spec.states[a]).total_cmp(&span(&spec.states[b]))
                })
                .unwrap();
            assert_eq!(with(&|w| w.1[nx + widest] += 1e-2), "defects", "{name}");
            assert_eq!(with(&|w| w.3 = 1e6), "time_grid", "{name}");
            assert_eq!(
                with(&|w| w.4 += 1e-3 * w.4.abs().max(1.0)),
                "cost",
                "{name}"
            );
            assert_eq!(with(&|w| w.2.truncate(nu)), "shape", "{name}");
            let wrong_goal: Vec<f64> = case.goal.iter().map(|g| g + 1.0).collect();
            let job = Job {
                goal: &wrong_goal,
                ..job
            };
            assert_eq!(failed_check(verdict(&job, &good)), "final_state", "{name}");
            let short = Job {
                x0: &case.x0[1..],
                ..job
            };
            assert_eq!(failed_check(verdict(&short, &good)), "shape", "{name}");
        }
    }

    /// Which number of a claim a perturbation changes; indices are reduced modulo the
    /// problem's points, states and controls.
    #[derive(Debug, Clone, Copy)]
    enum Target {
        State { point: usize, r: usize },
        Control { point: usize, r: usize },
        FinalTime,
        Cost,
    }

    fn target() -> impl Strategy<Value = Target> {
        let points = 2 * NODES - 1;
        prop_oneof![
            (0..points, 0..64usize).prop_map(|(point, r)| Target::State { point, r }),
            (0..points, 0..64usize).prop_map(|(point, r)| Target::Control { point, r }),
            Just(Target::FinalTime),
            Just(Target::Cost),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// Any one number of a genuine solution moved by far more than the tolerances (a state
        /// by 1e-3 or more, a control by 1e-2 or more, T or J by 1e-4 relative or more) is
        /// refused; the solution itself passes. Over every problem's cases.
        #[test]
        fn perturbations_beyond_the_tolerances_are_refused(
            which in 0..64usize,
            target in target(),
            magnitude in -4.0f64..0.0,
            negative in any::<bool>(),
        ) {
            let case = &solutions()[which % solutions().len()];
            let (nx, nu) = (case.problem.nx(), case.problem.nu());
            let good = wire(&case.solution);
            prop_assert!(verdict(&case.job(), &good).is_ok());
            let sign = if negative { -1.0 } else { 1.0 };
            let mut w = good.clone();
            match target {
                Target::State { point, r } => {
                    w.1[nx * point + r % nx] += sign * 10f64.powf(magnitude.max(-3.0));
                }
                Target::Control { point, r } => {
                    w.2[nu * point + r % nu] += sign * 10f64.powf(magnitude.max(-2.0));
                }
                Target::FinalTime => w.3 *= 1.0 + sign * 10f64.powf(magnitude),
                Target::Cost => w.4 += sign * 10f64.powf(magnitude) * w.4.abs().max(1.0),
            }
            prop_assert!(
                verdict(&case.job(), &w).is_err(),
                "{} {}: {target:?} by 1e{magnitude} passed",
                case.problem.name(),
                case.objective.name
            );
        }
    }
}
