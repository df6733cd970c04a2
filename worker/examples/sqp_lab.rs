//! Tuning aid: solves seeded uniform samples with SQP settings taken from environment
//! variables (LAB_*), and prints convergence, SQP and interior-point iteration counts.
//!
//! `LAB_OBJ=qoc LAB_N=100 LAB_SEED=0 cargo run --release -p worker --example sqp_lab`
//!
//! With `LAB_REFERENCE=F` (from `tests/ipopt_reference.py reference --out F`) it solves F's
//! cases and counts those whose J is no worse than IPOPT's (1e-6 relative).

use std::str::FromStr;
use worker::dynamics::NX;
use worker::ocp::{self, Objective, OcpSettings};
use worker::problem::{ObjectiveSpec, Problem, Quadcopter, QuadcopterConfig};
use worker::sqp::{InteriorPointSettings, QpBackend, SqpSettings};
use worker::state_space::StateSpace;
use worker::transcription::{CostWeights, HermiteSimpson};

fn env<T: FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn tune(mut s: SqpSettings) -> SqpSettings {
    s.regularization_decay = env("LAB_DECAY", s.regularization_decay);
    s.qp_tol_loose = env("LAB_QP_LOOSE", s.qp_tol_loose);
    s.qp_tol_tight = env("LAB_QP_TIGHT", s.qp_tol_tight);
    s.trust_radius_initial = env("LAB_RADIUS", s.trust_radius_initial);
    s.restoration_penalty = env("LAB_PENALTY", s.restoration_penalty);
    s.restoration_keeps_multipliers = env("LAB_KEEP", s.restoration_keeps_multipliers);
    s.restoration_stalls = env("LAB_STALLS", s.restoration_stalls);
    s.qp_static_regularization = env("LAB_STATIC", s.qp_static_regularization);
    s.qp_max_step_fraction = env("LAB_MSF", s.qp_max_step_fraction);
    s.qp_tol_factor = env("LAB_QP_FACTOR", s.qp_tol_factor);
    s.regularization_max = env("LAB_DMAX", s.regularization_max);
    s.regularization_growth = env("LAB_DGROW", s.regularization_growth);
    s.augmentation_max = env("LAB_RHOMAX", s.augmentation_max);
    s.min_curvature = env("LAB_MINCURV", s.min_curvature);
    s.max_step_extension = env("LAB_EXTEND", s.max_step_extension);
    s.active_bound_curvature = env("LAB_HELD", s.active_bound_curvature);
    s.max_iterations = env("LAB_MAXIT", s.max_iterations);
    s
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let objective: Objective = env("LAB_OBJ", "qoc".to_string()).parse().unwrap();
    let n = env("LAB_N", 100usize);
    let seed = env("LAB_SEED", 0u64);
    let ladder = env("LAB_LADDER", true);
    let verbose = env("LAB_VERBOSE", false);
    // One line per case, `J T status`, for comparing J with a reference solver case by case.
    let per_case_j = env("LAB_PRINT_J", false);
    // LAB_QP=structured|clarabel for every stage; unset, each stage's default.
    let backend = match env("LAB_QP", String::new()).as_str() {
        "clarabel" => Some(QpBackend::Clarabel),
        "structured" => Some(QpBackend::Structured),
        _ => None,
    };
    let defaults = OcpSettings::default();
    let settings = OcpSettings {
        sqp: tune(defaults.sqp),
        // LAB_FINAL=false (LAB_STAGE1=false) leaves TOC's final stage (stage 1) at its defaults.
        toc_final: if env("LAB_FINAL", true) {
            tune(defaults.toc_final)
        } else {
            defaults.toc_final
        },
        toc_stage1: {
            let mut s1 = if env("LAB_STAGE1", true) {
                tune(defaults.toc_stage1)
            } else {
                defaults.toc_stage1
            };
            s1.max_iterations = env("LAB_S1_MAX", s1.max_iterations);
            s1.tol_feasibility = env("LAB_S1_FEAS", s1.tol_feasibility);
            s1.tol_stationarity = env("LAB_S1_STAT", s1.tol_stationarity);
            s1.tol_complementarity = env("LAB_S1_COMP", s1.tol_complementarity);
            s1.restoration_penalty = env("LAB_S1_PENALTY", s1.restoration_penalty);
            s1
        },
        retry_ladder: ladder,
        // LAB_IP=true tries the interior point on the NLP first, as the defaults do; unset,
        // the SQP alone is tuned.
        interior_point: defaults
            .interior_point
            .filter(|_| env("LAB_IP", false))
            .map(|ip| InteriorPointSettings {
                step_radius_initial: env("LAB_IP_RADIUS", ip.step_radius_initial),
                mu_initial: env("LAB_IP_MU0", ip.mu_initial),
                ..ip
            }),
        toc_start_from_qoc: env("LAB_TOC_QOC", false),
        ..defaults
    };
    let paper = QuadcopterConfig::default();
    let quadcopter = Quadcopter::new(&QuadcopterConfig {
        toc_thrust_smoothing: env("LAB_SMOOTH", paper.toc_thrust_smoothing),
        ..paper
    });
    let spec = quadcopter
        .spec()
        .objective(&objective.to_string())
        .expect("the quadcopter has both objectives");
    let settings = match backend {
        Some(backend) => settings.with_qp_backend(backend),
        None => settings,
    };
    if let Ok(file) = std::env::var("LAB_STARTS") {
        restart_at(&file, &quadcopter, spec, &settings);
        return;
    }
    let reference: Option<Vec<Reference>> = std::env::var("LAB_REFERENCE")
        .ok()
        .map(|file| serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap());
    let states: Vec<[f64; NX]> = match (&reference, std::env::var("LAB_CASES")) {
        (Some(cases), _) => cases.iter().map(|c| c.x0).collect(),
        (None, Ok(file)) => serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap(),
        (None, Err(_)) => StateSpace::paper().sample(seed, n),
    };
    let n = states.len();
    let (mut first, mut any, mut its, mut qp_its) = (0, 0, 0, 0);
    let mut ms = Vec::new();
    let mut per_case = Vec::new();
    let (mut no_worse, mut better, mut worse) = (0, 0, Vec::new());
    for (i, x0) in states.iter().enumerate() {
        let s = ocp::solve_task(&quadcopter, spec, x0, &[0.0; NX], settings.nodes, &settings);
        if let Some(r) = reference.as_ref().map(|cases| &cases[i]) {
            let rel = (s.cost - r.j) / r.j.abs();
            if s.converged() && r.status == "converged" {
                no_worse += (rel <= 1e-6) as usize;
                better += (rel < -1e-6) as usize;
                if rel > 1e-6 {
                    worse.push(i);
                }
            }
        }
        its += s.iterations;
        qp_its += s.qp_iterations;
        ms.push(s.solve_ms);
        per_case.push(s.iterations);
        if per_case_j {
            println!("J {:.10} {:.10} {:?}", s.cost, s.final_time, s.status);
        }
        if s.converged() {
            any += 1;
            if s.attempts == 1 {
                first += 1;
            }
        } else if verbose {
            println!(
                "failed {:?}: {:?} {:?} its {}",
                x0, s.status, s.kkt, s.iterations
            );
        }
    }
    if reference.is_some() {
        println!(
            "J against IPOPT's: no worse {no_worse}/{n} (better {better}), worse on {worse:?}"
        );
    }
    ms.sort_by(f64::total_cmp);
    per_case.sort_unstable();
    if verbose {
        println!("SQP iterations per case, sorted: {per_case:?}");
    }
    println!(
        "{objective} n {n}: first {first} any {any}  sqp it {:.1}  ipm it {:.1}  median {:.1} ms  total {:.0} ms",
        its as f64 / n as f64,
        qp_its as f64 / n as f64,
        ms[n / 2],
        ms.iter().sum::<f64>()
    );
}

/// One case of `ipopt_reference.py reference`: IPOPT's J at its best start.
#[derive(serde::Deserialize)]
struct Reference {
    x0: [f64; NX],
    #[serde(rename = "J")]
    j: f64,
    status: String,
}

/// One case of `ipopt_reference.py crosscheck --dump`: IPOPT's solution and J, and the worker's
/// J from its own start.
#[derive(serde::Deserialize)]
struct Dumped {
    x0: [f64; NX],
    w: Vec<f64>,
    /// TOC: IPOPT's stage-1 solution (J = T), started from with LAB_FROM_STAGE1.
    w_stage1: Vec<f64>,
    #[serde(rename = "J")]
    j: f64,
    #[serde(rename = "J_worker")]
    j_worker: Option<f64>,
}

/// The final stage started at IPOPT's solution (no trust region, as the warm final stage): a
/// local optimum of the worker's NLP keeps the worker there. With LAB_FROM_STAGE1, from
/// IPOPT's stage-1 solution instead: whether stage 1's solution picks stage 2's optimum.
fn restart_at(file: &str, quadcopter: &Quadcopter, spec: &ObjectiveSpec, settings: &OcpSettings) {
    let cases: Vec<Dumped> = serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    let sqp_settings = match spec.continuation {
        None => settings.sqp,
        Some(_) => settings.toc_final,
    };
    let warm = SqpSettings {
        trust_radius_initial: 1.0,
        ..sqp_settings
    };
    let (mut stays, mut worse_own, mut converged) = (0, 0, 0);
    for (i, case) in cases.iter().enumerate() {
        let nlp = HermiteSimpson::new(
            quadcopter,
            settings.nodes,
            &case.x0,
            &[0.0; NX],
            CostWeights::of(spec),
            spec.final_time,
        );
        let start = if env("LAB_FROM_STAGE1", false) {
            &case.w_stage1
        } else {
            &case.w
        };
        let r = worker::sqp::solve(&nlp, start, &warm);
        let ok = r.status == worker::sqp::SqpStatus::Converged;
        converged += ok as usize;
        let rel = (r.objective - case.j) / case.j.abs();
        let own = case
            .j_worker
            .map_or(f64::NAN, |j| (j - case.j) / case.j.abs());
        stays += (ok && rel.abs() <= 1e-6) as usize;
        worse_own += (own > 1e-6) as usize;
        println!(
            "case {i}: from IPOPT's solution {:?} its {} J {:.8} (dJ/J vs IPOPT {rel:.2e}); worker's own start dJ/J {own:.2e}",
            r.status, r.iterations, r.objective
        );
    }
    println!(
        "{} cases: worker converged from IPOPT's solution {converged}, stays (|dJ|/J <= 1e-6) {stays}; worker's own J worse than IPOPT's on {worse_own}",
        cases.len()
    );
}
