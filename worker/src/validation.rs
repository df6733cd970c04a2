//! Checks that a trajectory someone claims to have solved is a solution of the job it was
//! leased for: the coordinator cannot trust a worker's word, but it can re-evaluate the
//! claim with the very NLP the solver solves ([`HermiteSimpson`] built as [`crate::ocp`]
//! builds it), which costs one pass over the 2K−1 points instead of a solve.
//!
//! A claim passes when, within [`Tolerances`]:
//! * it has 2K−1 finite points, t runs uniformly from 0 to T and T lies within the
//!   transcription's final-time bounds (`time_grid`, `final_time`);
//! * x(0) is the job's x0 and x(T) its target (`initial_state`, `final_state`);
//! * every control and θ bound of the transcription holds (`bounds`);
//! * every Hermite–Simpson defect is below the tolerance (`defects`);
//! * J recomputed from the grid agrees with the reported cost, when there is one (`cost`).
//!
//! A failure is a [`WorkerError::Invalid`] whose `field` is the name of the failed check.

use crate::WorkerError;
use crate::dynamics::{Control, NU, NX, NXU, State};
use crate::ocp::{Objective, OcpSettings, cost_weights};
use crate::problem::Quadcopter;
use crate::sqp::Nlp;
use crate::state_space::STATE_NAMES;
use crate::transcription::HermiteSimpson;

/// How far a claim may be from exact. The solver meets its constraints to 1e-9 (sup norm),
/// so these leave three orders of margin for a genuine solution while a corrupted one (a
/// shifted control, another x0, a made-up cost) misses by far more.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    /// Defects and boundary conditions: |c| ≤ constraint · max(1, |largest value of that state
    /// on the grid|), so rows of large positions are not held to a tighter relative standard.
    pub constraint: f64,
    /// Absolute slack beyond a control, θ or final-time bound.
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

/// What a solver result claims, in the wire layout: t per point, x row-major (5 per point),
/// u row-major (2 per point).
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

/// The problem a job poses: the one `ocp::solve(objective, x0, target, settings)` solves
/// with the default settings at `nodes` nodes.
#[derive(Debug, Clone, Copy)]
pub struct Problem {
    pub objective: Objective,
    pub nodes: usize,
    pub x0: State,
    pub target: State,
}

fn fail(check: &str, reason: String) -> WorkerError {
    WorkerError::invalid(check, reason)
}

/// Checks `claim` against `problem`; the error's field names the failed check.
pub fn check(problem: &Problem, claim: &Claim<'_>, tol: &Tolerances) -> Result<(), WorkerError> {
    if problem.nodes < 2 {
        return Err(fail("shape", format!("{} nodes", problem.nodes)));
    }
    let settings = OcpSettings {
        nodes: problem.nodes,
        ..OcpSettings::default()
    };
    let quadcopter = Quadcopter::new(&settings);
    let nlp = HermiteSimpson::new(
        &quadcopter,
        settings.nodes,
        &problem.x0,
        &problem.target,
        cost_weights(problem.objective, &settings),
        settings.final_time,
    );
    let points = nlp.points();
    for (name, values, width) in [("t", claim.t, 1), ("x", claim.x, NX), ("u", claim.u, NU)] {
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

    let states: Vec<State> = claim
        .x
        .chunks_exact(NX)
        .map(|c| c.try_into().expect("chunks of NX"))
        .collect();
    let controls: Vec<Control> = claim
        .u
        .chunks_exact(NU)
        .map(|c| c.try_into().expect("chunks of NU"))
        .collect();
    let z = nlp.pack(&states, &controls, t_final);
    check_bounds(&nlp, &z, tol)?;

    // Each state's scale over the grid, for the rows (defects, boundary) of that state.
    let mut scale = [1.0f64; NX];
    for x in &states {
        for r in 0..NX {
            scale[r] = scale[r].max(x[r].abs());
        }
    }
    let mut c = vec![0.0; nlp.num_constraints()];
    nlp.constraints(&z, &mut c);
    // Boundary rows first: a wrong x0 or target also breaks the defects next to it, and
    // the boundary condition is the more telling name for that.
    let (first, last) = nlp.boundary_rows();
    let rows = (first..c.len()).chain(0..first);
    for row in rows {
        let (value, r) = (c[row], row % NX);
        let allowed = tol.constraint * scale[r];
        if value.abs() <= allowed {
            continue;
        }
        let state = STATE_NAMES[r];
        return Err(if row >= last {
            fail(
                "final_state",
                format!(
                    "{state}(T) is {value} off the target {} (tolerance {allowed:e})",
                    problem.target[r]
                ),
            )
        } else if row >= first {
            fail(
                "initial_state",
                format!(
                    "{state}(0) is {value} off the job's x0 {} (tolerance {allowed:e})",
                    problem.x0[r]
                ),
            )
        } else {
            let interval = row / (2 * NX);
            let block = if (row / NX).is_multiple_of(2) {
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
    const NAMES: [&str; NXU] = ["x", "vx", "z", "vz", "theta", "thrust", "pitch_rate"];
    for i in 0..n {
        if lower[i] - tol.bound <= z[i] && z[i] <= upper[i] + tol.bound {
            continue;
        }
        let (check, what) = if i == nlp.time_index() {
            ("final_time", "T".to_owned())
        } else {
            ("bounds", format!("{} at point {}", NAMES[i % NXU], i / NXU))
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
    use crate::ocp::{self, Solution};
    use proptest::prelude::*;
    use std::sync::OnceLock;

    const NODES: usize = 12;

    /// Genuine converged solutions: QOC and TOC from the paper's example, and QOC from
    /// another start.
    fn solutions() -> &'static [(Problem, Solution)] {
        static SOLUTIONS: OnceLock<Vec<(Problem, Solution)>> = OnceLock::new();
        SOLUTIONS.get_or_init(|| {
            let settings = OcpSettings {
                nodes: NODES,
                ..OcpSettings::default()
            };
            let target = [0.0; NX];
            [
                (Objective::Qoc, [-5.0, 2.0, 0.0, 2.0, 0.0]),
                (Objective::Toc, [-5.0, 2.0, 0.0, 2.0, 0.0]),
                (Objective::Qoc, [3.0, -1.0, 4.0, 0.5, 0.3]),
            ]
            .into_iter()
            .map(|(objective, x0)| {
                let s = ocp::solve(objective, &x0, &target, &settings);
                assert!(s.converged(), "{objective} from {x0:?}: {:?}", s.status);
                let problem = Problem {
                    objective,
                    nodes: NODES,
                    x0,
                    target,
                };
                (problem, s)
            })
            .collect()
        })
    }

    /// The wire form of a solution: (t, x, u, T, J).
    type Wire = (Vec<f64>, Vec<f64>, Vec<f64>, f64, f64);

    fn wire(s: &Solution) -> Wire {
        (
            s.t.clone(),
            s.x.iter().flatten().copied().collect(),
            s.u.iter().flatten().copied().collect(),
            s.final_time,
            s.cost,
        )
    }

    fn verdict(problem: &Problem, (t, x, u, final_time, cost): &Wire) -> Result<(), WorkerError> {
        let claim = Claim {
            t,
            x,
            u,
            final_time: *final_time,
            cost: Some(*cost),
        };
        check(problem, &claim, &Tolerances::default())
    }

    fn failed_check(result: Result<(), WorkerError>) -> String {
        match result {
            Err(WorkerError::Invalid { field, .. }) => field,
            other => panic!("expected a failed check, got {other:?}"),
        }
    }

    #[test]
    fn genuine_solutions_pass() {
        for (problem, s) in solutions() {
            verdict(problem, &wire(s)).unwrap();
        }
    }

    #[test]
    fn each_kind_of_wrong_result_fails_its_own_check() {
        let (problem, s) = &solutions()[0];
        let (other_problem, other) = &solutions()[2];
        let good = wire(s);
        let with = |f: &dyn Fn(&mut Wire)| {
            let mut w = good.clone();
            f(&mut w);
            failed_check(verdict(problem, &w))
        };
        // A genuine solution of another x0, labelled as this job's.
        assert_eq!(
            failed_check(verdict(problem, &wire(other))),
            "initial_state"
        );
        verdict(other_problem, &wire(other)).unwrap();
        assert_eq!(with(&|w| w.1[0] += 0.5), "initial_state");
        let last = w_last_state(&good);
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

    fn w_last_state(w: &Wire) -> usize {
        w.1.len() - NX
    }

    /// Which number of a claim a perturbation changes.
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
            (0..points, 0..NX).prop_map(|(point, r)| Target::State { point, r }),
            (0..points, 0..NU).prop_map(|(point, r)| Target::Control { point, r }),
            Just(Target::FinalTime),
            Just(Target::Cost),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// Any one number of a genuine solution moved by far more than the tolerances (a state
        /// by 1e-3 or more, a control by 1e-2 or more, T or J by 1e-4 relative or more) is
        /// refused; the solution itself passes.
        #[test]
        fn perturbations_beyond_the_tolerances_are_refused(
            which in 0..3usize,
            target in target(),
            magnitude in -4.0f64..0.0,
            negative in any::<bool>(),
        ) {
            let (problem, s) = &solutions()[which];
            let good = wire(s);
            prop_assert!(verdict(problem, &good).is_ok());
            let sign = if negative { -1.0 } else { 1.0 };
            let mut w = good.clone();
            match target {
                Target::State { point, r } => {
                    w.1[NX * point + r] += sign * 10f64.powf(magnitude.max(-3.0));
                }
                Target::Control { point, r } => {
                    w.2[NU * point + r] += sign * 10f64.powf(magnitude.max(-2.0));
                }
                Target::FinalTime => w.3 *= 1.0 + sign * 10f64.powf(magnitude),
                Target::Cost => w.4 += sign * 10f64.powf(magnitude) * w.4.abs().max(1.0),
            }
            prop_assert!(verdict(problem, &w).is_err(), "{target:?} by 1e{magnitude} passed");
        }
    }
}
