//! The `worker solve`, `worker bench`, `worker sample` and `worker problems` commands, as
//! library functions.

use crate::WorkerError;
use crate::dynamics::{NX, State};
use crate::ocp::{self, Objective, OcpSettings, Solution};
use crate::problem;
use crate::sqp::QpBackend;
use crate::state_space::{STATE_NAMES, StateSpace};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

/// Parse `x,vx,z,vz,theta`; `field` names the flag in errors.
pub fn parse_state(text: &str, field: &str) -> Result<State, WorkerError> {
    let values: Vec<&str> = text.split(',').map(str::trim).collect();
    if values.len() != NX {
        return Err(WorkerError::invalid(
            field,
            format!(
                "expected {NX} comma-separated numbers x,vx,z,vz,theta, got {}",
                values.len()
            ),
        ));
    }
    let mut x = [0.0; NX];
    for (i, v) in values.iter().enumerate() {
        x[i] = v.parse::<f64>().map_err(|_| {
            WorkerError::invalid(
                format!("{field}.{}", STATE_NAMES[i]),
                format!("{v:?} is not a number"),
            )
        })?;
    }
    check_state(&x, field)?;
    Ok(x)
}

fn check_state(x: &State, field: &str) -> Result<(), WorkerError> {
    for (i, v) in x.iter().enumerate() {
        if !v.is_finite() {
            return Err(WorkerError::invalid(
                format!("{field}.{}", STATE_NAMES[i]),
                "must be a finite number",
            ));
        }
    }
    Ok(())
}

/// One initial state to solve from, with the caller's id if it gave one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Case {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<serde_json::Value>,
    pub x0: State,
}

/// Read a cases file: a JSON list of 5-vectors, or `{"cases": [{"id": .., "x0": [..]}]}`.
pub fn read_cases(path: &str) -> Result<Vec<Case>, WorkerError> {
    let text = std::fs::read_to_string(path).map_err(|e| WorkerError::io(path, e))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|cause| WorkerError::Json {
            path: path.into(),
            expected: "a cases file",
            cause,
        })?;
    let (items, wrapped) = match &value {
        serde_json::Value::Array(items) => (items.as_slice(), false),
        serde_json::Value::Object(map) => match map.get("cases") {
            Some(serde_json::Value::Array(items)) => (items.as_slice(), true),
            _ => {
                return Err(WorkerError::invalid(
                    "cases",
                    format!("{path}: expected a list under \"cases\""),
                ));
            }
        },
        _ => {
            return Err(WorkerError::invalid(
                "cases",
                format!("{path}: expected a JSON list of states"),
            ));
        }
    };
    items
        .iter()
        .enumerate()
        .map(|(i, item)| {
            let field = format!("cases[{i}]");
            let (id, x0) = if wrapped {
                let x0 = item
                    .get("x0")
                    .ok_or_else(|| WorkerError::invalid(&field, "missing \"x0\""))?;
                (item.get("id").cloned(), x0)
            } else {
                (None, item)
            };
            let x0: Vec<f64> = serde_json::from_value(x0.clone()).map_err(|_| {
                WorkerError::invalid(format!("{field}.x0"), "expected a list of 5 numbers")
            })?;
            let x0: State = x0.try_into().map_err(|v: Vec<f64>| {
                WorkerError::invalid(
                    format!("{field}.x0"),
                    format!("expected 5 numbers, got {}", v.len()),
                )
            })?;
            check_state(&x0, &format!("{field}.x0"))?;
            Ok(Case { id, x0 })
        })
        .collect()
}

/// What `worker solve --json` prints for one case: the solution and its inputs.
#[derive(Debug, Serialize)]
pub struct CaseResult<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<&'a serde_json::Value>,
    pub x0: State,
    pub target: State,
    pub objective: Objective,
    pub status: ocp::SolveStatus,
    #[serde(rename = "J")]
    pub cost: f64,
    #[serde(rename = "T")]
    pub final_time: f64,
    pub iterations: usize,
    pub attempts: usize,
    pub solve_ms: f64,
    pub kkt: crate::sqp::KktResiduals,
    pub t: &'a [f64],
    pub x: &'a [State],
    pub u: &'a [[f64; 2]],
}

impl<'a> CaseResult<'a> {
    pub fn new(case: &'a Case, s: &'a Solution) -> Self {
        Self {
            id: case.id.as_ref(),
            x0: s.x0,
            target: s.target,
            objective: s.objective,
            status: s.status,
            cost: s.cost,
            final_time: s.final_time,
            iterations: s.iterations,
            attempts: s.attempts,
            solve_ms: s.solve_ms,
            kkt: s.kkt,
            t: &s.t,
            x: &s.x,
            u: &s.u,
        }
    }
}

/// Solve every case on `threads` threads and hand each solution to `emit` in input order,
/// as soon as it and all before it are done (so memory stays bounded by the threads' lag).
pub fn solve_cases(
    objective: Objective,
    cases: &[Case],
    target: &State,
    settings: &OcpSettings,
    threads: usize,
    mut emit: impl FnMut(&Case, &Solution) -> Result<(), WorkerError>,
) -> Result<(), WorkerError> {
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::sync_channel::<(usize, Solution)>(4 * threads.max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            let tx = tx.clone();
            let next = &next;
            scope.spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= cases.len() {
                        break;
                    }
                    let s = ocp::solve(objective, &cases[i].x0, target, settings);
                    if tx.send((i, s)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending = BTreeMap::new();
        let mut expected = 0;
        for (i, s) in rx {
            pending.insert(i, s);
            while let Some(s) = pending.remove(&expected) {
                emit(&cases[expected], &s)?;
                expected += 1;
            }
        }
        Ok(())
    })
}

/// Write one human-readable line per solution.
pub fn write_summary_line(out: &mut impl Write, s: &Solution) -> std::io::Result<()> {
    writeln!(
        out,
        "{} x0={:?} status={:?} J={:.6} T={:.6} s iterations={} attempts={} {:.1} ms",
        s.objective, s.x0, s.status, s.cost, s.final_time, s.iterations, s.attempts, s.solve_ms
    )
}

/// Statistics of `worker bench`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub objective: Objective,
    /// The first try's NLP method: "interior-point" or "sqp".
    pub method: &'static str,
    /// The SQP's QP backend (the interior point factorises its own Newton systems).
    pub qp_backend: QpBackend,
    pub n: usize,
    pub seed: u64,
    pub nodes: usize,
    /// Fraction converged on the first initial guess.
    pub converged_first_try: f64,
    /// Fraction converged after the retry ladder.
    pub converged: f64,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub max_ms: f64,
    /// NLP iterations (interior-point Newton steps and SQP iterations), per trajectory.
    pub mean_iterations: f64,
    /// The SQP's QP interior-point iterations and the interior point's factorisations, per
    /// trajectory.
    pub mean_qp_iterations: f64,
    /// QPs per trajectory that the structured backend failed and clarabel solved.
    pub mean_qp_fallbacks: f64,
    /// Trajectories per second on one thread, over the whole run.
    pub rate_per_s: f64,
}

/// Solve `n` uniform samples one after another on this thread, every QP solved by `backend`.
pub fn bench(
    objective: Objective,
    n: usize,
    seed: u64,
    settings: &OcpSettings,
    backend: QpBackend,
) -> BenchReport {
    let settings = settings.with_qp_backend(backend);
    let started = std::time::Instant::now();
    let states = StateSpace::paper().sample(seed, n);
    let mut ms = Vec::with_capacity(n);
    let (mut first, mut any, mut iterations) = (0usize, 0usize, 0usize);
    let (mut qp_iterations, mut fallbacks) = (0usize, 0usize);
    for x0 in &states {
        let s = ocp::solve(objective, x0, &[0.0; NX], &settings);
        ms.push(s.solve_ms);
        iterations += s.iterations;
        qp_iterations += s.qp_iterations;
        fallbacks += s.qp_fallbacks;
        if s.converged() {
            any += 1;
            if s.attempts == 1 {
                first += 1;
            }
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    ms.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        if ms.is_empty() {
            f64::NAN
        } else {
            ms[((ms.len() - 1) as f64 * q).round() as usize]
        }
    };
    let n_f = n.max(1) as f64;
    BenchReport {
        objective,
        method: if settings.interior_point.is_some() {
            "interior-point"
        } else {
            "sqp"
        },
        qp_backend: backend,
        n,
        seed,
        nodes: settings.nodes,
        converged_first_try: first as f64 / n_f,
        converged: any as f64 / n_f,
        median_ms: quantile(0.5),
        p90_ms: quantile(0.9),
        max_ms: quantile(1.0),
        mean_iterations: iterations as f64 / n_f,
        mean_qp_iterations: qp_iterations as f64 / n_f,
        mean_qp_fallbacks: fallbacks as f64 / n_f,
        rate_per_s: n as f64 / elapsed,
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "objective {}  method {}  QP backend {:?}  n {}  seed {}  K {}",
            self.objective, self.method, self.qp_backend, self.n, self.seed, self.nodes
        )?;
        writeln!(
            f,
            "converged: {:.1}% first try, {:.1}% after the ladder",
            100.0 * self.converged_first_try,
            100.0 * self.converged
        )?;
        writeln!(
            f,
            "ms per trajectory: median {:.2}  p90 {:.2}  max {:.2}   ({:.1} trajectories/s on one thread)",
            self.median_ms, self.p90_ms, self.max_ms, self.rate_per_s
        )?;
        writeln!(
            f,
            "per trajectory: {:.1} NLP iterations, {:.1} QP iterations or Newton factorisations, {:.2} QPs handed to clarabel",
            self.mean_iterations, self.mean_qp_iterations, self.mean_qp_fallbacks
        )
    }
}

/// `worker problems`: every registered problem with its states, controls (name, unit,
/// bounds), objectives and final-time bounds; `json`: one JSON list of the specs.
pub fn write_problems(out: &mut impl Write, json: bool) -> std::io::Result<()> {
    let specs: Vec<&problem::ProblemSpec> = problem::registry().map(|p| p.spec()).collect();
    if json {
        serde_json::to_writer(&mut *out, &specs).map_err(std::io::Error::other)?;
        return writeln!(out);
    }
    let bound = |v: f64| {
        if v.is_finite() {
            format!("{v}")
        } else if v > 0.0 {
            "∞".into()
        } else {
            "-∞".into()
        }
    };
    for (i, s) in specs.iter().enumerate() {
        let default = if s.name == problem::DEFAULT {
            " (default)"
        } else {
            ""
        };
        // A blank line between problems.
        if i > 0 {
            writeln!(out)?;
        }
        writeln!(out, "{}{default}", s.name)?;
        writeln!(out, "  {}", s.summary)?;
        for (what, vars) in [("states", &s.states), ("controls", &s.controls)] {
            writeln!(out, "  {what}:")?;
            for v in vars {
                writeln!(
                    out,
                    "    {:10} {:6} [{}, {}]",
                    v.name,
                    v.unit,
                    bound(v.lower),
                    bound(v.upper)
                )?;
            }
        }
        writeln!(out, "  objectives:")?;
        for o in &s.objectives {
            writeln!(
                out,
                "    {:12} {}   T in [{}, {}] s, K = {} nodes",
                o.name, o.formula, o.final_time.min, o.final_time.max, o.nodes
            )?;
        }
    }
    Ok(())
}

/// `worker sample --problem NAME`: the problem's first `n` tasks of `seed` (start and goal,
/// [`problem::ProblemSpec::sample_tasks`]) as a cases file, `{"problem", "states", "cases":
/// [{"id", "x0", "target"}]}`, each vector in the problem's own state order.
pub fn write_tasks(
    out: &mut impl Write,
    problem: &dyn problem::Problem,
    n: usize,
    seed: u64,
) -> std::io::Result<()> {
    let spec = problem.spec();
    let cases: Vec<serde_json::Value> = spec
        .sample_tasks(seed, n)
        .into_iter()
        .enumerate()
        .map(|(id, t)| serde_json::json!({"id": id, "x0": t.x0, "target": t.goal}))
        .collect();
    let states: Vec<&str> = spec.states.iter().map(|v| v.name).collect();
    let file = serde_json::json!({"problem": spec.name, "states": states, "cases": cases});
    serde_json::to_writer(&mut *out, &file).map_err(std::io::Error::other)?;
    writeln!(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_are_a_cases_file_in_the_problems_own_order() {
        let cartpole = problem::by_name("cartpole").unwrap();
        let mut out = Vec::new();
        write_tasks(&mut out, cartpole, 3, 7).unwrap();
        let file: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(file["problem"], "cartpole");
        assert_eq!(file["states"][2], "theta");
        let cases = file["cases"].as_array().unwrap();
        let tasks = cartpole.spec().sample_tasks(7, 3);
        assert_eq!(cases.len(), 3);
        for (i, (case, task)) in cases.iter().zip(&tasks).enumerate() {
            assert_eq!(case["id"], i);
            let read = |v: &serde_json::Value| -> Vec<f64> {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            };
            // serde_json writes f64 exactly, so the file reads back bit for bit.
            assert_eq!(read(&case["x0"]), task.x0);
            assert_eq!(read(&case["target"]), task.goal);
            assert!(cartpole.spec().initial.contains(&task.x0));
        }
        // Goals vary between tasks (the cart-pole's goal position is drawn per task).
        assert_ne!(tasks[0].goal, tasks[1].goal);
    }

    #[test]
    fn problems_are_listed_as_json_with_their_variables_and_objectives() {
        let mut out = Vec::new();
        write_problems(&mut out, true).unwrap();
        let list: Vec<serde_json::Value> = serde_json::from_slice(&out).unwrap();
        let names: Vec<&str> = list.iter().map(|p| p["name"].as_str().unwrap()).collect();
        assert_eq!(
            names,
            ["quadcopter", "cartpole", "planar-quadrotor", "quadrotor3d"]
        );
        let drone = &list[3];
        assert_eq!(drone["states"].as_array().unwrap().len(), 12);
        assert_eq!(drone["controls"][0]["unit"], "N");
        assert_eq!(drone["objectives"][0]["final_time"]["max"], 6.0);
        // JSON has no infinity: the quadcopter's unbounded position reads as null.
        assert!(list[0]["states"][0]["lower"].is_null());
        assert_eq!(list[0]["states"][4]["upper"], std::f64::consts::FRAC_PI_4);
    }

    #[test]
    fn problems_are_listed_as_text_with_the_default_marked() {
        let mut out = Vec::new();
        write_problems(&mut out, false).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.starts_with("quadcopter (default)\n"), "{text}");
        assert!(text.contains("    x          m      [-∞, ∞]"), "{text}");
        assert!(
            text.contains(
                "energy-time  J = ∫ 0.05 u² dt + 0.95 T   T in [0.5, 20] s, K = 36 nodes"
            ),
            "{text}"
        );
    }
}
