//! Properties of solved trajectories: KKT conditions, defects, bounds, re-integration,
//! symmetry, bang-bang structure and Pontryagin's free-final-time condition.

use ode_solvers::{Dopri5, System, Vector5};
use worker::dynamics::{NX, QuadcopterParams, State};
use worker::ocp::{self, Objective, OcpSettings, Solution};
use worker::problem::ObjectiveSpec;
use worker::sqp::{self, InteriorPointSettings, Nlp, SqpSettings, SqpStatus};
use worker::state_space::StateSpace;
use worker::transcription::{CostWeights, HermiteSimpson};

const PAPER_X0: State = [-5.0, 2.0, 0.0, 2.0, 0.0];
const ORIGIN: State = [0.0; NX];

/// The paper's quadcopter, the registered one.
fn quadcopter() -> &'static dyn worker::problem::Problem {
    worker::problem::by_name("quadcopter").unwrap()
}

fn settings() -> OcpSettings {
    OcpSettings::default()
}

/// `s`'s J equals `reference`'s within 1e-6 relative.
fn assert_same_cost(s: &Solution, reference: &Solution, what: &str) {
    let relative = (s.cost - reference.cost).abs() / reference.cost;
    assert!(
        relative <= 1e-6,
        "{what}: J {} against {}",
        s.cost,
        reference.cost
    );
}

fn solve_with_nodes(objective: Objective, x0: &State, nodes: usize) -> Solution {
    ocp::solve(
        objective,
        x0,
        &ORIGIN,
        &OcpSettings {
            nodes,
            ..settings()
        },
    )
}

/// The quadcopter's objective of that name.
fn spec(objective: Objective) -> &'static ObjectiveSpec {
    quadcopter()
        .spec()
        .objective(&objective.to_string())
        .unwrap()
}

fn nlp_for(objective: Objective, x0: &State, target: &State) -> HermiteSimpson<'static> {
    let o = spec(objective);
    HermiteSimpson::new(
        quadcopter(),
        settings().nodes,
        x0,
        target,
        CostWeights::of(o),
        o.final_time,
    )
}

fn decision_vector(nlp: &HermiteSimpson, s: &Solution) -> Vec<f64> {
    nlp.pack(&s.x, &s.u, s.final_time)
}

/// A few random problems of each objective, shared by the property tests below.
fn solved(objective: Objective, count: usize, seed: u64) -> Vec<Solution> {
    StateSpace::paper()
        .sample(seed, count)
        .iter()
        .map(|x0| ocp::solve(objective, x0, &ORIGIN, &settings()))
        .collect()
}

#[test]
fn paper_example_matches_the_reference_optimum() {
    let qoc = ocp::solve(Objective::Qoc, &PAPER_X0, &ORIGIN, &settings());
    assert!(qoc.converged(), "{:?}", qoc.status);
    assert!((qoc.cost - 30.343).abs() < 2e-3, "QOC J = {}", qoc.cost);
    assert!(
        (qoc.final_time - 1.993).abs() < 2e-3,
        "QOC T = {}",
        qoc.final_time
    );
    let toc = ocp::solve(Objective::Toc, &PAPER_X0, &ORIGIN, &settings());
    assert!(toc.converged(), "{:?}", toc.status);
    assert!(
        (toc.final_time - 1.659).abs() < 2e-3,
        "TOC T = {}",
        toc.final_time
    );
}

/// Sample 17 of seed 1. From the pure time-optimal stage 1 (`J = T`) the SQP ended in the
/// local optimum J = 3.26511, with a thrust switch one grid point off; IPOPT reaches J =
/// 3.2632127 from either continuation (`tests/ipopt_reference.py reference --n 18 --seed 1
/// --objective toc`). The smoothed stage 1 must lead the final stage to IPOPT's optimum.
#[test]
fn toc_from_the_smoothed_stage_reaches_ipopts_optimum_where_a_time_optimal_start_did_not() {
    const IPOPT_J: f64 = 3.263_212_7;
    let x0 = StateSpace::paper().sample(1, 18)[17];
    let toc = ocp::solve(Objective::Toc, &x0, &ORIGIN, &settings());
    assert!(toc.converged(), "{:?}", toc.status);
    assert!(
        toc.cost <= IPOPT_J * (1.0 + 1e-6),
        "TOC J = {} against IPOPT's {IPOPT_J}",
        toc.cost
    );
}

#[test]
fn converged_solutions_satisfy_kkt_defects_and_bounds() {
    let p = QuadcopterParams::default();
    for objective in [Objective::Qoc, Objective::Toc] {
        for s in solved(objective, 6, 11) {
            assert!(s.converged(), "{objective} from {:?}: {:?}", s.x0, s.status);
            let tol = settings().sqp;
            assert!(s.kkt.feasibility <= tol.tol_feasibility);
            assert!(s.kkt.stationarity <= tol.tol_stationarity);
            assert!(s.kkt.complementarity <= tol.tol_complementarity);
            let nlp = nlp_for(objective, &s.x0, &ORIGIN);
            let z = decision_vector(&nlp, &s);
            let mut c = vec![0.0; nlp.num_constraints()];
            nlp.constraints(&z, &mut c);
            let worst = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(worst <= 1e-8, "{objective}: defect {worst:e}");
            for (x, u) in s.x.iter().zip(&s.u) {
                assert!(x[4].abs() <= p.theta_max + 1e-12);
                assert!((0.0..=p.thrust_max).contains(&u[0]));
                assert!(u[1].abs() <= p.omega_max);
            }
            let bounds = spec(objective).final_time;
            assert!(s.final_time >= bounds.min && s.final_time <= bounds.max);
        }
    }
}

/// The flight of the solved controls over one interval, where Hermite–Simpson's control is
/// the quadratic through the node, midpoint and node values.
struct IntervalFlight {
    params: QuadcopterParams,
    start: f64,
    h: f64,
    u: [[f64; 2]; 3],
}

impl System<f64, Vector5<f64>> for IntervalFlight {
    fn system(&self, t: f64, y: &Vector5<f64>, dy: &mut Vector5<f64>) {
        let tau = (t - self.start) / self.h;
        // Lagrange basis on τ = 0, ½, 1.
        let l = [
            2.0 * (tau - 0.5) * (tau - 1.0),
            -4.0 * tau * (tau - 1.0),
            2.0 * tau * (tau - 0.5),
        ];
        let u = [0, 1].map(|c| (0..3).map(|p| l[p] * self.u[p][c]).sum::<f64>());
        let f = self.params.f(&[y[0], y[1], y[2], y[3], y[4]], &u);
        for i in 0..NX {
            dy[i] = f[i];
        }
    }
}

/// Re-fly the solved controls, interval by interval (the control is smooth inside each),
/// with an adaptive 5th-order Dormand–Prince method at 1e-11 tolerances; returns the miss
/// distance from the target, max norm (m, m/s, rad).
fn reintegration_miss(s: &Solution) -> f64 {
    let params = QuadcopterParams::default();
    let intervals = (s.t.len() - 1) / 2;
    let h = s.final_time / intervals as f64;
    let mut y = Vector5::from_column_slice(&s.x0);
    for k in 0..intervals {
        let flight = IntervalFlight {
            params,
            start: k as f64 * h,
            h,
            u: [s.u[2 * k], s.u[2 * k + 1], s.u[2 * k + 2]],
        };
        let mut stepper = Dopri5::new(flight, k as f64 * h, (k + 1) as f64 * h, h, y, 1e-11, 1e-11);
        stepper.integrate().expect("integration succeeds");
        y = *stepper.y_out().last().unwrap();
    }
    (0..NX).fold(0.0f64, |m, i| m.max((y[i] - s.target[i]).abs()))
}

/// The re-flown controls land within 0.1 of the target at K = 30 (measured: 1e-6 to 5e-2,
/// the largest where thrust saturates and the quadratic control cannot follow the
/// corner), and the miss shrinks by at least 3× when K doubles: the transcription
/// converges to the continuous dynamics (O(h⁴) where smooth, O(h²) at corners).
#[test]
fn reintegrated_controls_reach_the_target() {
    for x0 in StateSpace::paper().sample(23, 4) {
        let coarse = ocp::solve(Objective::Qoc, &x0, &ORIGIN, &settings());
        let fine = solve_with_nodes(Objective::Qoc, &x0, 60);
        assert!(coarse.converged() && fine.converged());
        let (a, b) = (reintegration_miss(&coarse), reintegration_miss(&fine));
        assert!(a < 0.1, "from {x0:?}: missed the target by {a:e}");
        assert!(
            b <= a / 3.0 || b < 1e-6,
            "from {x0:?}: K=30 miss {a:e}, K=60 miss {b:e}"
        );
    }
}

fn mirror(x: &State) -> State {
    [-x[0], -x[1], x[2], x[3], -x[4]]
}

#[test]
fn mirrored_initial_state_gives_the_mirrored_trajectory_and_the_same_cost() {
    for objective in [Objective::Qoc, Objective::Toc] {
        let x0 = [3.2, -1.4, -2.5, 0.8, 0.3];
        let a = ocp::solve(objective, &x0, &ORIGIN, &settings());
        let b = ocp::solve(objective, &mirror(&x0), &ORIGIN, &settings());
        assert!(a.converged() && b.converged());
        assert!(
            (a.cost - b.cost).abs() <= 1e-6 * a.cost.abs(),
            "{objective}: {} vs {}",
            a.cost,
            b.cost
        );
        assert!((a.final_time - b.final_time).abs() <= 1e-6);
        for j in 0..a.x.len() {
            for (i, (m, v)) in mirror(&a.x[j]).iter().zip(&b.x[j]).enumerate() {
                assert!((m - v).abs() < 1e-4, "{objective}: point {j} state {i}");
            }
            assert!((a.u[j][0] - b.u[j][0]).abs() < 1e-3);
            assert!((a.u[j][1] + b.u[j][1]).abs() < 1e-3);
        }
    }
}

#[test]
fn time_optimal_thrust_is_bang_bang() {
    let fmax = QuadcopterParams::default().thrust_max;
    for s in solved(Objective::Toc, 4, 31) {
        assert!(s.converged());
        let at_bound =
            s.u.iter()
                .filter(|u| u[0] < 1e-3 * fmax || u[0] > (1.0 - 1e-3) * fmax)
                .count();
        // Only the grid points next to a switch may take intermediate values.
        assert!(
            at_bound as f64 >= 0.85 * s.u.len() as f64,
            "from {:?}: {at_bound}/{} at a bound",
            s.x0,
            s.u.len()
        );
    }
}

/// H = L + λᵀf at the first and last grid points, with the costates taken from the
/// multipliers of the boundary conditions (λ(0) = −ν₀, λ(T) = ν_T for L = J + νᵀc), in
/// units of the running cost L there.
fn boundary_hamiltonians(objective: Objective, s: &Solution, nodes: usize) -> [f64; 2] {
    let params = QuadcopterParams::default();
    let o = spec(objective);
    let w = CostWeights::of(o);
    let nlp = HermiteSimpson::new(
        quadcopter(),
        nodes,
        &s.x0,
        &s.target,
        w.clone(),
        o.final_time,
    );
    let z = decision_vector(&nlp, s);
    let (first, last) = nlp.boundary_rows();
    let end = nlp.points() - 1;
    [(0, first, -1.0), (end, last, 1.0)].map(|(point, row, sign)| {
        let x: State = nlp.state(&z, point).try_into().unwrap();
        let u = nlp.control(&z, point);
        let f = params.f(&x, &[u[0], u[1]]);
        let l = w.time + w.control_sq[0] * u[0] * u[0] + w.control_sq[1] * u[1] * u[1];
        let costate_term: f64 = (0..NX).map(|i| sign * s.multipliers[row + i] * f[i]).sum();
        (l + costate_term) / l
    })
}

/// With a free final time and autonomous dynamics, Pontryagin's principle makes the
/// Hamiltonian vanish along the optimal trajectory. The NLP only enforces its average
/// (stationarity in T), so H at the two ends is an independent check; it holds to
/// discretisation accuracy: under 10% of L at K = 30 and at K = 60 (the boundary-multiplier
/// costate estimate is first order in h; measured 0.002% to 5%), and on average it shrinks
/// when K doubles.
#[test]
fn hamiltonian_vanishes_at_both_ends() {
    for objective in [Objective::Qoc, Objective::Toc] {
        let (mut coarse_sum, mut fine_sum) = (0.0, 0.0);
        for x0 in StateSpace::paper().sample(47, 3) {
            let coarse = ocp::solve(objective, &x0, &ORIGIN, &settings());
            let fine = solve_with_nodes(objective, &x0, 60);
            assert!(coarse.converged() && fine.converged());
            let a = boundary_hamiltonians(objective, &coarse, 30);
            let b = boundary_hamiltonians(objective, &fine, 60);
            for end in 0..2 {
                assert!(
                    a[end].abs() < 0.1,
                    "{objective} from {x0:?}: H/L = {} at K=30",
                    a[end]
                );
                assert!(
                    b[end].abs() < 0.1,
                    "{objective} from {x0:?}: H/L = {} at K=60",
                    b[end]
                );
                coarse_sum += a[end].abs();
                fine_sum += b[end].abs();
            }
        }
        assert!(
            fine_sum < coarse_sum,
            "{objective}: mean |H/L| {} at K=30, {} at K=60",
            coarse_sum / 6.0,
            fine_sum / 6.0
        );
    }
}

#[test]
fn an_unreachable_target_is_a_failed_status_not_a_panic() {
    // 500 m away with at most 10 s and 9.1 N: no trajectory exists.
    let s = ocp::solve(
        Objective::Qoc,
        &PAPER_X0,
        &[500.0, 0.0, 0.0, 0.0, 0.0],
        &settings(),
    );
    assert!(!s.converged());
    assert!(s.cost.is_nan());
    assert_eq!(s.x.len(), 2 * settings().nodes - 1);
}

/// A target pitched beyond θ_max (where a poor network's flight may end) is infeasible at
/// once, for both objectives, where the solvers would spend hundreds of iterations to say so.
#[test]
fn a_target_beyond_the_pitch_bound_is_infeasible_without_a_solve() {
    let theta_max = QuadcopterParams::default().theta_max;
    for objective in [Objective::Qoc, Objective::Toc] {
        for (x0, target) in [
            (PAPER_X0, [0.0, 0.0, 0.0, 0.0, 1.5 * theta_max]),
            ([0.0, 0.0, 0.0, 0.0, -1.01 * theta_max], ORIGIN),
        ] {
            let s = ocp::solve(objective, &x0, &target, &settings());
            assert_eq!(
                s.status,
                SqpStatus::Infeasible,
                "{objective} {x0:?} -> {target:?}"
            );
            assert_eq!(s.iterations, 0);
            assert!(s.cost.is_nan());
            assert_eq!(s.x.len(), 2 * settings().nodes - 1);
        }
    }
    // Just inside the bound the problem is solved as any other.
    let inside = [0.0, 0.0, 0.0, 0.0, 0.99 * theta_max];
    let edge = ocp::solve(Objective::Qoc, &PAPER_X0, &inside, &settings());
    assert!(edge.converged(), "{:?}", edge.status);
}

/// Started from the QOC solution alone (the SQP, no retry ladder), a TOC solve whose QOC
/// start fails still answers, from the straight line, instead of having nothing to report.
#[test]
fn a_toc_start_whose_qoc_solve_fails_falls_back_to_the_straight_line() {
    let mut s = OcpSettings {
        nodes: 12,
        retry_ladder: false,
        toc_start_from_qoc: true,
        interior_point: None,
        ..settings()
    };
    s.sqp.max_iterations = 1;
    let toc = ocp::solve(Objective::Toc, &PAPER_X0, &ORIGIN, &s);
    assert!(
        toc.converged(),
        "{:?} after {} iterations",
        toc.status,
        toc.iterations
    );
    assert_eq!(toc.attempts, 1);
}

/// Restarted at a converged solution with its multipliers forgotten (λ = 0, as when starting
/// from another solver's point), the SQP certifies it within a few iterations. Near a feasible
/// point the merit penalty that would cover a rough QP's slope error grows as 1/‖c‖²; if it is
/// let grow, every step is cut to α ≈ 1e-6 and the multipliers never reach the QP's.
#[test]
fn a_restart_at_a_solution_without_its_multipliers_converges_in_a_few_iterations() {
    let s = settings();
    let warm = SqpSettings {
        trust_radius_initial: 1.0,
        ..s.toc_final
    };
    for x0 in StateSpace::paper().sample(7, 4) {
        let toc = ocp::solve(Objective::Toc, &x0, &ORIGIN, &s);
        assert!(toc.converged(), "{x0:?}: {:?}", toc.status);
        let nlp = nlp_for(Objective::Toc, &x0, &ORIGIN);
        let restart = sqp::solve(&nlp, &decision_vector(&nlp, &toc), &warm);
        assert_eq!(
            restart.status,
            SqpStatus::Converged,
            "{x0:?}: {:?} after {} iterations",
            restart.residuals,
            restart.iterations
        );
        assert!(
            restart.iterations <= 6,
            "{x0:?}: {} iterations",
            restart.iterations
        );
        assert!(
            (restart.objective - toc.cost).abs() <= 1e-6 * toc.cost,
            "{x0:?}: J {} after the restart, {} before",
            restart.objective,
            toc.cost
        );
    }
}

/// The SQP, which takes over where the interior point on the NLP fails, reaches the same QOC
/// optimum as the interior point, and the same TOC optimum on the paper's example.
#[test]
fn the_sqp_fallback_reaches_the_interior_points_optimum() {
    let sqp_only = OcpSettings {
        interior_point: None,
        ..settings()
    };
    let mut cases: Vec<(Objective, State)> = StateSpace::paper()
        .sample(5, 4)
        .into_iter()
        .map(|x0| (Objective::Qoc, x0))
        .collect();
    cases.push((Objective::Toc, PAPER_X0));
    for (objective, x0) in cases {
        let ip = ocp::solve(objective, &x0, &ORIGIN, &settings());
        let sqp = ocp::solve(objective, &x0, &ORIGIN, &sqp_only);
        assert!(ip.converged() && sqp.converged(), "{objective} {x0:?}");
        assert_eq!(
            ip.attempts, 1,
            "{objective} {x0:?}: the interior point failed"
        );
        assert_same_cost(&sqp, &ip, &format!("{objective} {x0:?}, the SQP"));
    }
}

/// An interior point that stops short (here at its iteration cap) is answered by the SQP's
/// ladder, which reaches the optimum the interior point reaches when it is not cut off.
#[test]
fn a_failed_interior_point_is_answered_by_the_sqps_ladder() {
    let defaults = settings();
    let cut_off = OcpSettings {
        interior_point: defaults.interior_point.map(|ip| InteriorPointSettings {
            max_iterations: 2,
            ..ip
        }),
        ..defaults
    };
    for objective in [Objective::Qoc, Objective::Toc] {
        let full = ocp::solve(objective, &PAPER_X0, &ORIGIN, &defaults);
        let s = ocp::solve(objective, &PAPER_X0, &ORIGIN, &cut_off);
        assert!(
            full.converged() && s.converged(),
            "{objective}: {:?}",
            s.status
        );
        assert!(s.attempts >= 2, "{objective}: the ladder was not climbed");
        assert_same_cost(&s, &full, &format!("{objective}, after the ladder"));
    }
}

/// Seed 2's task 716: the quadcopter's bolder first step (twice the caller's step radius)
/// ends in a line-search failure there, and the caller's radius from the same guess converges,
/// before any other guess or the SQP's ladder, to the optimum that radius reaches alone.
#[test]
fn a_first_try_the_problems_own_settings_fail_is_retried_with_the_callers_from_the_same_guess() {
    let x0: State = [
        -0.31039778513081195,
        3.311247865855675,
        -0.22741232479722484,
        1.238941282419482,
        0.6631295761576614,
    ];
    let solve = |caller: InteriorPointSettings, retry_ladder: bool| {
        ocp::solve_task(
            quadcopter(),
            spec(Objective::Qoc),
            &x0,
            &ORIGIN,
            settings().nodes,
            &OcpSettings {
                interior_point: Some(caller),
                retry_ladder,
                ..settings()
            },
        )
    };
    let default = InteriorPointSettings::default();
    let own_alone = solve(default, false);
    assert_ne!(
        own_alone.status,
        ocp::SolveStatus::Converged,
        "the bolder step alone fails"
    );
    let retried = solve(default, true);
    assert_eq!(retried.status, ocp::SolveStatus::Converged);
    assert_eq!(
        retried.attempts, 2,
        "the own settings' try, then the caller's"
    );
    // Half the caller's radius: the quadcopter's own first try is then the default radius.
    let cautious = solve(
        InteriorPointSettings {
            step_radius_initial: default.step_radius_initial / 2.0,
            ..default
        },
        false,
    );
    assert_eq!(cautious.status, ocp::SolveStatus::Converged);
    assert!((retried.cost - cautious.cost).abs() <= 1e-9 * cautious.cost);
}
