//! The `worker solve`, `worker bench`, `worker sample` and `worker problems` commands, as
//! library functions.

use crate::WorkerError;
use crate::ocp::{self, OcpSettings, TaskSolution};
use crate::policy::WarmStart;
use crate::problem::{self, Goal, ObjectiveSpec, Problem, Task};
use crate::sqp::QpBackend;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

/// NLP method of the first try (`--method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The interior point on the NLP; the SQP's ladder follows a failure.
    InteriorPoint,
    /// The SQP and its ladder.
    Sqp,
}

impl Method {
    /// The name `--method` and [`BenchReport::method`] give it.
    pub fn name(self) -> &'static str {
        match self {
            Method::InteriorPoint => "interior-point",
            Method::Sqp => "sqp",
        }
    }

    /// The default settings on `nodes` nodes with this method first.
    pub fn settings(self, nodes: usize) -> OcpSettings {
        OcpSettings {
            nodes,
            interior_point: (self == Method::InteriorPoint)
                .then(crate::sqp::InteriorPointSettings::default),
            ..OcpSettings::default()
        }
    }
}

/// `worker bench --method`: one method, or both one after the other on the same cases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchMethods {
    Both,
    InteriorPoint,
    Sqp,
}

impl BenchMethods {
    pub fn methods(self) -> Vec<Method> {
        match self {
            BenchMethods::Both => vec![Method::InteriorPoint, Method::Sqp],
            BenchMethods::InteriorPoint => vec![Method::InteriorPoint],
            BenchMethods::Sqp => vec![Method::Sqp],
        }
    }
}

/// `worker solve --qp`: the SQP's QP backend, or the settings' own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SolveBackend {
    Default,
    Structured,
    Clarabel,
}

impl SolveBackend {
    /// The backend chosen, `None` for the settings' own.
    pub fn backend(self) -> Option<QpBackend> {
        match self {
            SolveBackend::Default => None,
            SolveBackend::Structured => Some(QpBackend::Structured),
            SolveBackend::Clarabel => Some(QpBackend::Clarabel),
        }
    }
}

/// `worker bench --qp`: one QP backend, or both one after the other on the same cases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchBackends {
    Both,
    Structured,
    Clarabel,
}

impl BenchBackends {
    pub fn backends(self) -> Vec<QpBackend> {
        match self {
            BenchBackends::Both => vec![QpBackend::Structured, QpBackend::Clarabel],
            BenchBackends::Structured => vec![QpBackend::Structured],
            BenchBackends::Clarabel => vec![QpBackend::Clarabel],
        }
    }
}

/// Parse a state given as comma-separated numbers in `problem`'s state order; `field` names
/// the flag in errors.
pub fn parse_state(
    text: &str,
    field: &str,
    problem: &dyn Problem,
) -> Result<Vec<f64>, WorkerError> {
    let names: Vec<&str> = problem.spec().states.iter().map(|v| v.name).collect();
    let values: Vec<&str> = text.split(',').map(str::trim).collect();
    if values.len() != names.len() {
        return Err(WorkerError::invalid(
            field,
            format!(
                "expected {} comma-separated numbers {} ({}), got {}",
                names.len(),
                names.join(","),
                problem.name(),
                values.len()
            ),
        ));
    }
    let x = values
        .iter()
        .zip(&names)
        .map(|(v, name)| {
            v.parse::<f64>().map_err(|_| {
                WorkerError::invalid(format!("{field}.{name}"), format!("{v:?} is not a number"))
            })
        })
        .collect::<Result<Vec<f64>, _>>()?;
    check_state(&x, field, problem)?;
    Ok(x)
}

fn check_state(x: &[f64], field: &str, problem: &dyn Problem) -> Result<(), WorkerError> {
    let states = &problem.spec().states;
    if x.len() != states.len() {
        return Err(WorkerError::invalid(
            field,
            format!(
                "expected {} numbers ({}'s states), got {}",
                states.len(),
                problem.name(),
                x.len()
            ),
        ));
    }
    match x.iter().zip(states).find(|(v, _)| !v.is_finite()) {
        Some((_, s)) => Err(WorkerError::invalid(
            format!("{field}.{}", s.name),
            "must be a finite number",
        )),
        None => Ok(()),
    }
}

/// One task to solve: a start, the goal where the case gives its own, and the caller's id if
/// it gave one.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub id: Option<serde_json::Value>,
    pub x0: Vec<f64>,
    /// The case's own goal; `None`: `--target`, or the problem's fixed target.
    pub target: Option<Vec<f64>>,
}

/// Read a cases file for `problem`: a JSON list of states, or `{"problem": .., "cases":
/// [{"id": .., "x0": [..], "target": [..]}]}` as `worker sample --problem` writes it (`id`,
/// `target` and `problem` optional; a `problem` must be this one).
pub fn read_cases(path: &str, problem: &dyn Problem) -> Result<Vec<Case>, WorkerError> {
    let text = std::fs::read_to_string(path).map_err(|e| WorkerError::io(path, e))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|cause| WorkerError::Json {
            path: path.into(),
            expected: "a cases file",
            cause,
        })?;
    let (items, wrapped) = match &value {
        serde_json::Value::Array(items) => (items.as_slice(), false),
        serde_json::Value::Object(map) => {
            if let Some(named) = map.get("problem")
                && named.as_str() != Some(problem.name())
            {
                return Err(WorkerError::invalid(
                    "problem",
                    format!(
                        "{path} holds cases of problem {named}, not {}",
                        problem.name()
                    ),
                ));
            }
            match map.get("cases") {
                Some(serde_json::Value::Array(items)) => (items.as_slice(), true),
                _ => {
                    return Err(WorkerError::invalid(
                        "cases",
                        format!("{path}: expected a list under \"cases\""),
                    ));
                }
            }
        }
        _ => {
            return Err(WorkerError::invalid(
                "cases",
                format!("{path}: expected a JSON list of states"),
            ));
        }
    };
    let vector = |value: &serde_json::Value, field: String| -> Result<Vec<f64>, WorkerError> {
        let x: Vec<f64> = serde_json::from_value(value.clone())
            .map_err(|_| WorkerError::invalid(&field, "expected a list of numbers"))?;
        check_state(&x, &field, problem)?;
        Ok(x)
    };
    items
        .iter()
        .enumerate()
        .map(|(i, item)| {
            let field = format!("cases[{i}]");
            if !wrapped {
                return Ok(Case {
                    id: None,
                    x0: vector(item, format!("{field}.x0"))?,
                    target: None,
                });
            }
            let x0 = item
                .get("x0")
                .ok_or_else(|| WorkerError::invalid(&field, "missing \"x0\""))?;
            Ok(Case {
                id: item.get("id").cloned(),
                x0: vector(x0, format!("{field}.x0"))?,
                target: item
                    .get("target")
                    .map(|t| vector(t, format!("{field}.target")))
                    .transpose()?,
            })
        })
        .collect()
}

/// The goal every case without its own goes to: `--target` where given, else the problem's
/// fixed target; a problem whose goals vary has none, and the error says so.
pub fn default_target(
    problem: &dyn Problem,
    target: Option<&str>,
) -> Result<Option<Vec<f64>>, WorkerError> {
    match (target, &problem.spec().goal) {
        (Some(text), _) => parse_state(text, "--target", problem).map(Some),
        (None, Goal::Fixed { target }) => Ok(Some(target.clone())),
        (None, Goal::Sampled { .. }) => Ok(None),
    }
}

/// Each case's start and goal; a case without a goal, where there is no default one, is an
/// error naming it.
pub fn tasks(cases: &[Case], default: Option<&[f64]>) -> Result<Vec<Task>, WorkerError> {
    cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let goal = c.target.as_deref().or(default).ok_or_else(|| {
                WorkerError::invalid(
                    format!("cases[{i}].target"),
                    "this problem's goals vary: give each case a target (as `worker sample --problem` does) or --target",
                )
            })?;
            Ok(Task {
                x0: c.x0.clone(),
                goal: goal.to_vec(),
            })
        })
        .collect()
}

/// What `worker solve --json` prints for one case: the solution, its inputs and the case's id.
#[derive(Debug, Serialize)]
pub struct CaseResult<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<&'a serde_json::Value>,
    #[serde(flatten)]
    pub solution: &'a TaskSolution,
}

impl<'a> CaseResult<'a> {
    pub fn new(case: &'a Case, solution: &'a TaskSolution) -> Self {
        Self {
            id: case.id.as_ref(),
            solution,
        }
    }
}

/// Solve every task on `threads` threads, from `policy`'s rollout where one is given
/// ([`ocp::solve_task_from`]), and hand each solution to `emit` in input order, as soon as it
/// and all before it are done (so memory stays bounded by the threads' lag).
#[allow(clippy::too_many_arguments)]
pub fn solve_cases(
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    tasks: &[Task],
    nodes: usize,
    settings: &OcpSettings,
    threads: usize,
    policy: Option<&WarmStart>,
    mut emit: impl FnMut(usize, &TaskSolution) -> Result<(), WorkerError>,
) -> Result<(), WorkerError> {
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::sync_channel::<(usize, TaskSolution)>(4 * threads.max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            let tx = tx.clone();
            let next = &next;
            scope.spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= tasks.len() {
                        break;
                    }
                    let Task { x0, goal } = &tasks[i];
                    let s =
                        ocp::solve_task_from(policy, problem, objective, x0, goal, nodes, settings);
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
                emit(expected, &s)?;
                expected += 1;
            }
        }
        Ok(())
    })
}

/// Write one human-readable line per solution.
pub fn write_summary_line(out: &mut impl Write, s: &TaskSolution) -> std::io::Result<()> {
    writeln!(
        out,
        "{} x0={:?} status={:?} J={:.6} T={:.6} s iterations={} attempts={} {:.1} ms",
        s.objective, s.x0, s.status, s.cost, s.final_time, s.iterations, s.attempts, s.solve_ms
    )
}

/// Statistics of `worker bench`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub problem: &'static str,
    pub objective: &'static str,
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
    /// The SQP's QP interior-point iterations per trajectory (the interior point on the NLP
    /// solves no QPs).
    pub mean_qp_iterations: f64,
    /// QPs per trajectory that the structured backend failed and clarabel solved.
    pub mean_qp_fallbacks: f64,
    /// Trajectories per second on one thread, over the whole run.
    pub rate_per_s: f64,
    /// The tasks (index among the `n` of `seed`) that did not converge after the ladder.
    pub failed: Vec<usize>,
}

/// The first try's NLP method of `settings`, as [`Method::name`] gives it.
fn method_name(settings: &OcpSettings) -> &'static str {
    if settings.interior_point.is_some() {
        Method::InteriorPoint.name()
    } else {
        Method::Sqp.name()
    }
}

/// Solve the first `n` tasks of `seed` ([`problem::ProblemSpec::sample_tasks`]; the
/// quadcopter's are its datasets' states) one after another on this thread, every QP solved
/// by `backend`.
pub fn bench(
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    n: usize,
    seed: u64,
    nodes: usize,
    settings: &OcpSettings,
    backend: QpBackend,
) -> BenchReport {
    let settings = settings.with_qp_backend(backend);
    let started = std::time::Instant::now();
    let tasks = problem.spec().sample_tasks(seed, n);
    let mut ms = Vec::with_capacity(n);
    let (mut first, mut iterations) = (0usize, 0usize);
    let (mut qp_iterations, mut fallbacks) = (0usize, 0usize);
    let mut failed = Vec::new();
    for (i, task) in tasks.iter().enumerate() {
        let s = ocp::solve_task(problem, objective, &task.x0, &task.goal, nodes, &settings);
        ms.push(s.solve_ms);
        iterations += s.iterations;
        qp_iterations += s.qp_iterations;
        fallbacks += s.qp_fallbacks;
        if !s.converged() {
            failed.push(i);
        } else if s.attempts == 1 {
            first += 1;
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    let quantile = |q: f64| quantile(&ms, q);
    let n_f = n.max(1) as f64;
    BenchReport {
        problem: problem.name(),
        objective: objective.name,
        method: method_name(&settings),
        qp_backend: backend,
        n,
        seed,
        nodes,
        converged_first_try: first as f64 / n_f,
        converged: (n - failed.len()) as f64 / n_f,
        median_ms: quantile(0.5),
        p90_ms: quantile(0.9),
        max_ms: quantile(1.0),
        mean_iterations: iterations as f64 / n_f,
        mean_qp_iterations: qp_iterations as f64 / n_f,
        mean_qp_fallbacks: fallbacks as f64 / n_f,
        rate_per_s: n as f64 / elapsed,
        failed,
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "problem {}  objective {}  method {}  QP backend {:?}  n {}  seed {}  K {}",
            self.problem,
            self.objective,
            self.method,
            self.qp_backend,
            self.n,
            self.seed,
            self.nodes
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
            "per trajectory: {:.1} NLP iterations, {:.1} QP iterations, {:.2} QPs handed to clarabel",
            self.mean_iterations, self.mean_qp_iterations, self.mean_qp_fallbacks
        )?;
        if !self.failed.is_empty() {
            writeln!(f, "not converged after the ladder: tasks {:?}", self.failed)?;
        }
        Ok(())
    }
}

/// One side of `worker bench --warm-start`: the solves from one kind of first point.
#[derive(Debug, Clone, Serialize)]
pub struct WarmBenchSide {
    /// Fraction converged (after every fallback).
    pub converged: f64,
    pub median_iterations: f64,
    pub mean_iterations: f64,
    pub median_ms: f64,
    pub mean_ms: f64,
    pub p90_ms: f64,
}

impl WarmBenchSide {
    fn of(solutions: &[TaskSolution]) -> Self {
        let n = solutions.len().max(1) as f64;
        let iterations: Vec<f64> = solutions.iter().map(|s| s.iterations as f64).collect();
        let ms: Vec<f64> = solutions.iter().map(|s| s.solve_ms).collect();
        Self {
            converged: solutions.iter().filter(|s| s.converged()).count() as f64 / n,
            median_iterations: quantile(&iterations, 0.5),
            mean_iterations: iterations.iter().sum::<f64>() / n,
            median_ms: quantile(&ms, 0.5),
            mean_ms: ms.iter().sum::<f64>() / n,
            p90_ms: quantile(&ms, 0.9),
        }
    }
}

/// The `q`-quantile of `values` (nearest rank), NaN for none.
fn quantile(values: &[f64], q: f64) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    if sorted.is_empty() {
        f64::NAN
    } else {
        sorted[((sorted.len() - 1) as f64 * q).round() as usize]
    }
}

/// Statistics of `worker bench --warm-start`: the same tasks solved cold (from the problem's
/// own first guess: its shaped guess where it has one, else the straight line) and from the
/// policy's rollout, alternately per task on this thread.
#[derive(Debug, Clone, Serialize)]
pub struct WarmBenchReport {
    pub problem: &'static str,
    pub objective: &'static str,
    pub method: &'static str,
    pub qp_backend: QpBackend,
    pub n: usize,
    pub seed: u64,
    pub nodes: usize,
    /// The model directory the policy was read from.
    pub model: String,
    pub cold: WarmBenchSide,
    pub warm_start: WarmBenchSide,
    /// Tasks that both sides solved.
    pub both_converged: usize,
    /// Of those, the tasks whose J agree to a relative 1e-6.
    pub same_optimum: usize,
    /// The largest relative difference of J over the tasks both sides solved.
    pub max_relative_dj: f64,
    /// Warm-started tasks whose solve from the rollout failed and that the cold start's tries
    /// then solved (or not).
    pub fell_back: usize,
    /// The tasks (index among the `n` of `seed`) whose two J differ by more than 1e-6.
    pub other_optimum: Vec<usize>,
    /// Of those, the tasks where the warm start found the lower J.
    pub lower_from_warm_start: usize,
}

/// `worker bench --warm-start`: the first `n` tasks of `seed` ([`bench`]'s) each solved cold
/// and from `policy`'s rollout, the order of the two alternating per task,
/// so that neither side gains from a warmer cache or a quieter machine.
#[allow(clippy::too_many_arguments)]
pub fn bench_warm(
    problem: &dyn Problem,
    objective: &ObjectiveSpec,
    n: usize,
    seed: u64,
    nodes: usize,
    settings: &OcpSettings,
    backend: QpBackend,
    policy: (&WarmStart, &str),
) -> WarmBenchReport {
    let settings = settings.with_qp_backend(backend);
    let (policy, model) = policy;
    let tasks = problem.spec().sample_tasks(seed, n);
    let (mut cold_runs, mut warm) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for (i, task) in tasks.iter().enumerate() {
        let cold = || ocp::solve_task(problem, objective, &task.x0, &task.goal, nodes, &settings);
        let hot = || {
            ocp::solve_task_from(
                Some(policy),
                problem,
                objective,
                &task.x0,
                &task.goal,
                nodes,
                &settings,
            )
        };
        if i % 2 == 0 {
            cold_runs.push(cold());
            warm.push(hot());
        } else {
            warm.push(hot());
            cold_runs.push(cold());
        }
    }
    let mut report = WarmBenchReport {
        problem: problem.name(),
        objective: objective.name,
        method: method_name(&settings),
        qp_backend: backend,
        n,
        seed,
        nodes,
        model: model.to_owned(),
        cold: WarmBenchSide::of(&cold_runs),
        warm_start: WarmBenchSide::of(&warm),
        both_converged: 0,
        same_optimum: 0,
        max_relative_dj: 0.0,
        fell_back: warm.iter().filter(|s| s.attempts > 1).count(),
        other_optimum: Vec::new(),
        lower_from_warm_start: 0,
    };
    for (i, (a, b)) in cold_runs.iter().zip(&warm).enumerate() {
        if !(a.converged() && b.converged()) {
            continue;
        }
        report.both_converged += 1;
        let dj = (a.cost - b.cost).abs() / a.cost.abs().max(f64::MIN_POSITIVE);
        report.max_relative_dj = report.max_relative_dj.max(dj);
        if dj <= SAME_OPTIMUM {
            report.same_optimum += 1;
        } else {
            report.other_optimum.push(i);
            report.lower_from_warm_start += usize::from(b.cost < a.cost);
        }
    }
    report
}

/// Two optima are the same where their J agree to this relative difference.
pub const SAME_OPTIMUM: f64 = 1e-6;

impl std::fmt::Display for WarmBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "problem {}  objective {}  method {}  QP backend {:?}  n {}  seed {}  K {}  policy {}",
            self.problem,
            self.objective,
            self.method,
            self.qp_backend,
            self.n,
            self.seed,
            self.nodes,
            self.model
        )?;
        writeln!(
            f,
            "                 converged  iterations median / mean   ms median / mean / p90"
        )?;
        for (name, side) in [("cold start", &self.cold), ("warm start", &self.warm_start)] {
            writeln!(
                f,
                "{name:16} {:8.1}%  {:10.1} / {:<8.2} {:10.2} / {:.2} / {:.2}",
                100.0 * side.converged,
                side.median_iterations,
                side.mean_iterations,
                side.median_ms,
                side.mean_ms,
                side.p90_ms
            )?;
        }
        let (s, w) = (&self.cold, &self.warm_start);
        writeln!(
            f,
            "ratios (cold / warm): median iterations {:.2}×, median time {:.2}×, mean time {:.2}×",
            s.median_iterations / w.median_iterations,
            s.median_ms / w.median_ms,
            s.mean_ms / w.mean_ms
        )?;
        writeln!(
            f,
            "same optimum (|ΔJ|/J ≤ 1e-6): {} of {} solved both ways (max |ΔJ|/J {:.1e}); {} warm starts fell back",
            self.same_optimum, self.both_converged, self.max_relative_dj, self.fell_back
        )?;
        if !self.other_optimum.is_empty() {
            writeln!(
                f,
                "another optimum ({} of them lower from the warm start): tasks {:?}",
                self.lower_from_warm_start, self.other_optimum
            )?;
        }
        Ok(())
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

    fn file(name: &str, text: &str) -> String {
        let path = std::env::temp_dir().join(format!("worker-cli-{}-{name}", std::process::id()));
        std::fs::write(&path, text).unwrap();
        path.to_string_lossy().into_owned()
    }

    /// `worker sample --problem` writes what `worker solve --cases` reads, goals included.
    #[test]
    fn sampled_tasks_read_back_as_cases_with_their_goals() {
        let cartpole = problem::by_name("cartpole").unwrap();
        let mut out = Vec::new();
        write_tasks(&mut out, cartpole, 4, 2).unwrap();
        let path = file("sampled.json", std::str::from_utf8(&out).unwrap());
        let cases = read_cases(&path, cartpole).unwrap();
        let default = default_target(cartpole, None).unwrap();
        assert_eq!(default, None, "the cart-pole's goals vary");
        let read = tasks(&cases, default.as_deref()).unwrap();
        assert_eq!(read, cartpole.spec().sample_tasks(2, 4));
        // Another problem's cases file is refused by name.
        let err = read_cases(&path, problem::by_name("quadcopter").unwrap()).unwrap_err();
        assert!(err.to_string().starts_with("invalid problem:"), "{err}");
    }

    #[test]
    fn a_bad_case_names_its_field() {
        let cartpole = problem::by_name("cartpole").unwrap();
        let short = file(
            "short.json",
            r#"{"cases": [{"x0": [0, 0, 1, 0], "target": [0, 0, 0]}]}"#,
        );
        let err = read_cases(&short, cartpole).unwrap_err().to_string();
        assert!(err.starts_with("invalid cases[0].target:"), "{err}");
        let list = file("list.json", "[[0, 0, 1, 0]]");
        let cases = read_cases(&list, cartpole).unwrap();
        let err = tasks(&cases, None).unwrap_err().to_string();
        assert!(err.starts_with("invalid cases[0].target:"), "{err}");
        let err = parse_state("1,0,x,0", "--x0", cartpole)
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("invalid --x0.theta:"), "{err}");
        let quadcopter = problem::by_name("quadcopter").unwrap();
        let origin = default_target(quadcopter, None).unwrap();
        assert_eq!(origin, Some(vec![0.0; 5]));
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
