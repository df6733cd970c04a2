//! Tuning aid: solves seeded uniform samples with SQP settings taken from environment
//! variables (LAB_*), and prints convergence, SQP and interior-point iteration counts.
//!
//! `LAB_OBJ=qoc LAB_N=100 LAB_SEED=0 cargo run --release -p worker --example sqp_lab`

use std::str::FromStr;
use worker::dynamics::NX;
use worker::ocp::{self, Objective, OcpSettings};
use worker::sqp::SqpSettings;
use worker::state_space::StateSpace;

fn env<T: FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn tune(mut s: SqpSettings) -> SqpSettings {
    s.regularization_decay = env("LAB_DECAY", s.regularization_decay);
    s.regularization_first_zero = env("LAB_ZERO", s.regularization_first_zero);
    s.active_bound_curvature = env("LAB_ACTIVE", s.active_bound_curvature);
    s.qp_iterative_refinement = env("LAB_REFINE", s.qp_iterative_refinement);
    s.qp_tol_loose = env("LAB_QP_LOOSE", s.qp_tol_loose);
    s.trust_radius_initial = env("LAB_RADIUS", s.trust_radius_initial);
    s
}

fn main() {
    let objective: Objective = env("LAB_OBJ", "qoc".to_string()).parse().unwrap();
    let n = env("LAB_N", 100usize);
    let seed = env("LAB_SEED", 0u64);
    let ladder = env("LAB_LADDER", true);
    let verbose = env("LAB_VERBOSE", false);
    let defaults = OcpSettings::default();
    let settings = OcpSettings {
        sqp: tune(defaults.sqp),
        toc_stage1: tune(defaults.toc_stage1),
        retry_ladder: ladder,
        ..defaults
    };
    let states = StateSpace::paper().sample(seed, n);
    let (mut first, mut any, mut its, mut qp_its) = (0, 0, 0, 0);
    let mut ms = Vec::new();
    let mut per_case = Vec::new();
    for x0 in &states {
        let s = ocp::solve(objective, x0, &[0.0; NX], &settings);
        its += s.iterations;
        qp_its += s.qp_iterations;
        ms.push(s.solve_ms);
        per_case.push(s.iterations);
        if s.converged() {
            any += 1;
            if s.attempts == 1 {
                first += 1;
            }
        } else if verbose {
            println!("failed {:?}: {:?}", x0, s.status);
        }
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
