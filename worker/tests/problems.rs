//! Every registered problem through the generic transcription and solver: tasks drawn from its
//! boxes are solved, and the trajectories meet the boundary conditions, the dynamics and the
//! bounds by the problem's own functions (not by the solver's word).

use worker::ocp::{OcpSettings, solve_task};
use worker::problem::{Problem, registry};

/// Largest defect of `x' = f(x, u)` by Simpson's rule over each interval, relative to the
/// state's scale: the collocation's own condition, recomputed from the printed trajectory.
fn simpson_defect(p: &dyn Problem, t: &[f64], x: &[Vec<f64>], u: &[Vec<f64>]) -> f64 {
    let nx = p.nx();
    let f: Vec<Vec<f64>> = x
        .iter()
        .zip(u)
        .map(|(x, u)| {
            let mut out = vec![0.0; nx];
            p.dynamics(x, u, &mut out);
            out
        })
        .collect();
    let mut worst = 0.0f64;
    for k in (0..x.len() - 1).step_by(2) {
        let h = t[k + 2] - t[k];
        for r in 0..nx {
            let integral = h / 6.0 * (f[k][r] + 4.0 * f[k + 1][r] + f[k + 2][r]);
            let defect = x[k + 2][r] - x[k][r] - integral;
            worst = worst.max(defect.abs() / (1.0 + x[k][r].abs()));
        }
    }
    worst
}

#[test]
fn every_problem_solves_tasks_from_its_boxes() {
    let settings = OcpSettings::default();
    for p in registry() {
        let spec = p.spec();
        let objective = &spec.objectives[0];
        for task in spec.sample_tasks(5, 3) {
            let s = solve_task(
                p,
                objective,
                &task.x0,
                &task.goal,
                objective.nodes,
                &settings,
            );
            let what = format!("{} from {:?} to {:?}", p.name(), task.x0, task.goal);
            assert!(s.converged(), "{what}: {:?}", s.status);
            assert_eq!(s.x.len(), 2 * objective.nodes - 1, "{what}");
            assert!(s.cost.is_finite() && s.cost > 0.0, "{what}: J = {}", s.cost);
            let (first, last) = (&s.x[0], s.x.last().unwrap());
            for r in 0..p.nx() {
                assert!(
                    (first[r] - task.x0[r]).abs() < 1e-6,
                    "{what}: x0[{r}] {}",
                    first[r]
                );
                assert!(
                    (last[r] - task.goal[r]).abs() < 1e-6,
                    "{what}: x(T)[{r}] {}",
                    last[r]
                );
            }
            assert!(
                simpson_defect(p, &s.t, &s.x, &s.u) < 1e-6,
                "{what}: defects"
            );
            let tol = 1e-7;
            for (x, u) in s.x.iter().zip(&s.u) {
                for (v, b) in x
                    .iter()
                    .chain(u)
                    .zip(spec.states.iter().chain(&spec.controls))
                {
                    assert!(
                        b.lower - tol <= *v && *v <= b.upper + tol,
                        "{what}: {} = {v}",
                        b.name
                    );
                }
            }
            let (t_min, t_max) = (objective.final_time.min, objective.final_time.max);
            assert!(
                (t_min..=t_max).contains(&s.final_time),
                "{what}: T = {}",
                s.final_time
            );
        }
    }
}

/// The quadcopter through the generic entry point is the quadcopter of `ocp::solve`.
#[test]
fn the_quadcopter_by_name_is_the_papers() {
    let settings = OcpSettings::default();
    let p = worker::problem::by_name("quadcopter").unwrap();
    let x0 = [-5.0, 2.0, 0.0, 2.0, 0.0];
    for (name, objective) in [
        ("qoc", worker::ocp::Objective::Qoc),
        ("toc", worker::ocp::Objective::Toc),
    ] {
        let spec = p.spec().objective(name).unwrap();
        let generic = solve_task(p, spec, &x0, &[0.0; 5], 30, &settings);
        let typed = worker::ocp::solve(objective, &x0, &[0.0; 5], &settings);
        assert_eq!(generic.cost, typed.cost, "{name}");
        assert_eq!(generic.final_time, typed.final_time, "{name}");
        assert_eq!(generic.iterations, typed.iterations, "{name}");
    }
}

/// Cart-pole tasks of seed 0 whose first try failed before the final time was held near its
/// guess: from a start near the hanging pole the first Newton steps drove T to its 0.5 s bound,
/// and the iterates crawled along the force bounds until the line search gave up (the SQP's
/// ladder solved them). Held first, each converges at the first try.
#[test]
fn the_cartpoles_first_try_holds_the_final_time_near_its_guess() {
    let settings = OcpSettings::default();
    let p = worker::problem::by_name("cartpole").unwrap();
    let objective = &p.spec().objectives[0];
    let tasks = p.spec().sample_tasks(0, 1000);
    for id in [96, 143, 247, 351, 858] {
        let task = &tasks[id];
        let s = solve_task(
            p,
            objective,
            &task.x0,
            &task.goal,
            objective.nodes,
            &settings,
        );
        assert!(s.converged(), "task {id}: {:?}", s.status);
        assert_eq!(s.attempts, 1, "task {id}: {} attempts", s.attempts);
    }
}
