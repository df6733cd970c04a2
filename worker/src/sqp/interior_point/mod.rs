//! An interior point on the NLP itself, IPOPT's method (Wächter and Biegler, Math. Program.
//! 106, 2006), on the structured backend's stage factorisation.
//!
//! Where the SQP solves a QP (several interior-point iterations) per step, this solves the
//! barrier problems `min f − μ Σ ln(z − l) − μ Σ ln(u − z) s.t. c(z) = 0` for a falling μ
//! with one primal-dual Newton step per iteration: one factorisation of
//! `[W + Σ + δ_w I, Jᵀ; J, −δ_c I]`, W the exact Lagrangian Hessian. Its pieces:
//! * Inertia correction ([`newton`]): the factorisation succeeds exactly when the system's
//!   inertia is (n, m, 0); otherwise δ_w grows as IPOPT's does.
//! * The filter line search ([`filter`]) with its switching condition and reset heuristic,
//!   and one second-order correction of a rejected full step.
//! * Monotone (Fiacco–McCormick) barrier updates, the fraction-to-boundary rule, and the
//!   reset of bound multipliers that leave `[μ/(κ s), κ μ/s]`.
//! * IPOPT's feasibility restoration ([`restoration`]) where the line search finds no step.
//! * Unlike IPOPT, a step radius on the first steps from a poor guess
//!   ([`InteriorPointSettings::step_radius_initial`]).
//!
//! Where the restoration or the factorisation gives up, the status says so and the caller's
//! next rung (the SQP) takes over. A problem with fixed variables (`l = u`) or without the
//! stage structure is declined before the first iteration ([`Declined`]).
//!
//! Each iteration of [`solve_inner`] reads as its steps (the methods of `Solver`): the
//! optimality errors and the termination test, the barrier update, the Newton step, the
//! step's bounds, the line search (or the restoration), the multipliers' update.

mod filter;
mod newton;
mod restoration;

use super::solver::kkt_residuals;
use super::workspace::StructureKey;
use super::{Nlp, SqpResult, SqpStatus, norm_1, norm_inf};
use filter::{Filter, Rejection};
pub(super) use newton::NewtonSystem;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Settings of [`solve`]; the defaults are IPOPT's where it has the same setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct InteriorPointSettings {
    /// Iteration cap (Newton steps). Default 1000 (IPOPT's is 3000): the planar quadrotor's
    /// task 402 of seed 0, a pole upside down and rising at 3 m/s, takes 523 (IPOPT 236-285).
    pub max_iterations: usize,
    /// Tolerance of the scaled NLP error (IPOPT's `tol` on its E₀, multipliers scaled
    /// beyond 100). Default 1e-8.
    pub tol: f64,
    /// Infinity norm of c(z) at convergence, in the constraints' own units. Default 1e-9,
    /// the SQP's.
    pub tol_feasibility: f64,
    /// First barrier parameter μ. Default 0.1.
    pub mu_initial: f64,
    /// How far the start is pushed inside its bounds, relative to max(1, |bound|) and to the
    /// range (IPOPT's bound_push and bound_frac). Default 1e-2.
    pub bound_push: f64,
    /// Largest move of a variable bounded on both sides in the first step, as a fraction of
    /// its range; doubled after every step it did not cut, inactive from 1 on. From a poor
    /// guess (a straight line) the first full Newton steps run into the bounds, and the
    /// iterates then crawl along them at the fraction-to-boundary rule's pace (as IPOPT's
    /// do, until its restoration). Not an IPOPT setting. Default 0.1.
    pub step_radius_initial: f64,
}

impl Default for InteriorPointSettings {
    fn default() -> Self {
        Self {
            max_iterations: 1000,
            tol: 1e-8,
            tol_feasibility: 1e-9,
            mu_initial: 0.1,
            bound_push: 1e-2,
            step_radius_initial: 0.1,
        }
    }
}

/// IPOPT's constants (its implementation paper's names in the comments).
/// Scaling threshold of the multipliers in the optimality error (s_max).
const MULTIPLIER_SCALE: f64 = 100.0;
/// Barrier problem solved once its error is below this times μ (κ_ε).
const BARRIER_TOL_FACTOR: f64 = 10.0;
/// μ ← max(tol/10, min(κ_μ μ, μ^θ_μ)).
const MU_LINEAR: f64 = 0.2;
const MU_SUPERLINEAR: f64 = 1.5;
/// Fraction-to-boundary floor (τ_min).
const TAU_MIN: f64 = 0.99;
/// Bound multipliers stay within [μ/(κ_Σ s), κ_Σ μ/s].
const MULTIPLIER_RESET: f64 = 1e10;

/// Values of the problem at one point.
struct Point {
    z: Vec<f64>,
    f: f64,
    c: Vec<f64>,
    /// ‖c‖₁ (θ) and the barrier objective φ_μ.
    theta: f64,
    phi: f64,
}

/// The bounded sides, and the barrier terms over them.
struct Sides {
    lower: Vec<usize>,
    upper: Vec<usize>,
    lo: Vec<f64>,
    hi: Vec<f64>,
}

impl Sides {
    fn of(nlp: &dyn Nlp) -> Self {
        let n = nlp.num_variables();
        let (mut lo, mut hi) = (vec![0.0; n], vec![0.0; n]);
        nlp.bounds(&mut lo, &mut hi);
        Self {
            lower: (0..n).filter(|&i| lo[i].is_finite()).collect(),
            upper: (0..n).filter(|&i| hi[i].is_finite()).collect(),
            lo,
            hi,
        }
    }

    fn barrier(&self, z: &[f64], mu: f64) -> f64 {
        let lower: f64 = self.lower.iter().map(|&i| (z[i] - self.lo[i]).ln()).sum();
        let upper: f64 = self.upper.iter().map(|&i| (self.hi[i] - z[i]).ln()).sum();
        -mu * (lower + upper)
    }

    /// `g − μ/(z − l) + μ/(u − z)`: the barrier's gradient added to `g`.
    fn add_barrier_gradient(&self, z: &[f64], mu: f64, g: &mut [f64]) {
        for &i in &self.lower {
            g[i] -= mu / (z[i] - self.lo[i]);
        }
        for &i in &self.upper {
            g[i] += mu / (self.hi[i] - z[i]);
        }
    }

    /// Largest step in (0, 1] along d that moves no variable bounded on both sides by more
    /// than `radius` times its range.
    fn step_to_radius(&self, d: &[f64], radius: f64) -> f64 {
        self.lower
            .iter()
            .filter(|&&i| self.hi[i].is_finite() && d[i] != 0.0)
            .fold(1.0, |alpha: f64, &i| {
                alpha.min(radius * (self.hi[i] - self.lo[i]) / d[i].abs())
            })
    }

    /// Largest step in (0, 1] along d keeping every slack above (1 − τ) of its value.
    fn step_to_boundary(&self, z: &[f64], d: &[f64], tau: f64) -> f64 {
        let mut alpha: f64 = 1.0;
        for &i in &self.lower {
            if d[i] < 0.0 {
                alpha = alpha.min(-tau * (z[i] - self.lo[i]) / d[i]);
            }
        }
        for &i in &self.upper {
            if d[i] > 0.0 {
                alpha = alpha.min(tau * (self.hi[i] - z[i]) / d[i]);
            }
        }
        alpha
    }
}

/// Largest step in (0, 1] along dz keeping every multiplier above (1 − τ) of its value.
fn multiplier_step(z: &[f64], dz: &[f64], sides: &[usize], tau: f64) -> f64 {
    sides
        .iter()
        .filter(|&&i| dz[i] < 0.0)
        .fold(1.0, |alpha: f64, &i| alpha.min(-tau * z[i] / dz[i]))
}

/// The primal-dual iterate: the point, the multipliers of c(z) = 0 and of the bounds, and
/// the derivatives there.
struct Iterate {
    point: Point,
    y: Vec<f64>,
    z_lower: Vec<f64>,
    z_upper: Vec<f64>,
    grad: Vec<f64>,
    jac: Vec<f64>,
}

impl Iterate {
    fn differentiate(&mut self, nlp: &dyn Nlp) {
        nlp.gradient(&self.point.z, &mut self.grad);
        nlp.jacobian_values(&self.point.z, &mut self.jac);
    }

    /// Bound multipliers on the central path of μ, `μ/s`.
    fn centre(&mut self, sides: &Sides, mu: f64) {
        for &i in &sides.lower {
            self.z_lower[i] = mu / (self.point.z[i] - sides.lo[i]);
        }
        for &i in &sides.upper {
            self.z_upper[i] = mu / (sides.hi[i] - self.point.z[i]);
        }
    }

    /// `∇f + Jᵀy − z_l + z_u`.
    fn dual_residual(&self, pattern: &[(usize, usize)], dual: &mut [f64]) {
        for (i, d) in dual.iter_mut().enumerate() {
            *d = self.grad[i] - self.z_lower[i] + self.z_upper[i];
        }
        for (&(row, col), v) in pattern.iter().zip(&self.jac) {
            dual[col] += v * self.y[row];
        }
    }

    /// Largest deviation of a bound's complementarity product from `target`.
    fn complementarity(&self, sides: &Sides, target: f64) -> f64 {
        let z = &self.point.z;
        let lower = sides
            .lower
            .iter()
            .map(|&i| (z[i] - sides.lo[i]) * self.z_lower[i]);
        let upper = sides
            .upper
            .iter()
            .map(|&i| (sides.hi[i] - z[i]) * self.z_upper[i]);
        lower
            .chain(upper)
            .fold(0.0_f64, |e, p| e.max((p - target).abs()))
    }

    /// IPOPT's scaled optimality errors: the dual residual's (scaled by s_d), the primal's,
    /// and the complementarity's scale s_c.
    fn errors(&self, sides: &Sides, dual: &[f64]) -> Errors {
        let bounded = (sides.lower.len() + sides.upper.len()).max(1) as f64;
        let bound_sum = norm_1(&self.z_lower) + norm_1(&self.z_upper);
        let s_d = ((norm_1(&self.y) + bound_sum) / (self.y.len() as f64 + bounded))
            .max(MULTIPLIER_SCALE)
            / MULTIPLIER_SCALE;
        Errors {
            dual: norm_inf(dual) / s_d,
            primal: norm_inf(&self.point.c),
            complementarity_scale: (bound_sum / bounded).max(MULTIPLIER_SCALE) / MULTIPLIER_SCALE,
        }
    }
}

struct Errors {
    dual: f64,
    primal: f64,
    complementarity_scale: f64,
}

/// The Newton step and the work vectors that make it.
struct Step {
    dx: Vec<f64>,
    dy: Vec<f64>,
    dz_lower: Vec<f64>,
    dz_upper: Vec<f64>,
    rhs_x: Vec<f64>,
    rhs_y: Vec<f64>,
    sigma: Vec<f64>,
    /// ∇φ_μ, for the slope ∇φ_μᵀdx.
    barrier_grad: Vec<f64>,
    dual: Vec<f64>,
    soc_dx: Vec<f64>,
    soc_dy: Vec<f64>,
}

impl Step {
    fn new(n: usize, m: usize) -> Self {
        let v = |len| vec![0.0; len];
        Self {
            dx: v(n),
            dy: v(m),
            dz_lower: v(n),
            dz_upper: v(n),
            rhs_x: v(n),
            rhs_y: v(m),
            sigma: v(n),
            barrier_grad: v(n),
            dual: v(n),
            soc_dx: v(n),
            soc_dy: v(m),
        }
    }

    /// The bound multipliers' step along `dx`.
    fn bound_multiplier_step(&mut self, iterate: &Iterate, sides: &Sides, mu: f64) {
        let z = &iterate.point.z;
        for &i in &sides.lower {
            let s = z[i] - sides.lo[i];
            self.dz_lower[i] = (mu - iterate.z_lower[i] * (s + self.dx[i])) / s;
        }
        for &i in &sides.upper {
            let s = sides.hi[i] - z[i];
            self.dz_upper[i] = (mu - iterate.z_upper[i] * (s - self.dx[i])) / s;
        }
    }
}

/// What the line search found.
struct Accepted {
    trial: Point,
    /// The step length of the primal step and of y.
    alpha: f64,
    armijo: bool,
    last_rejection: Option<Rejection>,
}

/// When an inner solve (a restoration) stops early.
#[derive(Clone, Copy)]
enum Stop<'a> {
    /// Run to convergence, restoring where the line search fails.
    Never,
    /// Stop at the first accepted point that this takes; never restore.
    When(&'a dyn Fn(&[f64]) -> bool),
}

/// Why the interior point declines a problem before its first iteration: not a failed solve
/// but a problem outside its method, which the caller's SQP takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Declined {
    /// A variable with `l = u`: the barrier has no interior there.
    #[error("a variable is fixed (l = u): the barrier has no interior")]
    FixedVariable,
    /// The Hessian's pattern lacks the stage structure the factorisation needs.
    #[error("the Hessian's pattern lacks the stage structure")]
    NoStageStructure,
}

/// How the iterations ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    Converged,
    IterationLimit,
    /// No δ_w up to its limit gave the Newton system the right inertia.
    InertiaUncorrectable,
    /// The line search found no step and the restoration no point (or was not allowed).
    LineSearchFailure,
    /// [`Stop::When`] took the point.
    Stopped,
}

enum Outcome {
    Declined(Declined),
    /// The result, the restorations it took and the factorisations.
    Finished {
        result: SqpResult,
        restorations: usize,
        factorisations: usize,
    },
    /// The point at which [`Stop::When`] stopped, and the iterations and factorisations
    /// taken.
    Stopped(Vec<f64>, usize, usize),
}

/// Solve `nlp` from `z0` (pushed inside the bounds), multipliers from least squares; a
/// problem outside the method comes back as the reason it was [`Declined`].
///
/// The result's `qp_iterations` is 0: the interior point solves no QPs (its factorisations
/// are in its debug trace).
pub fn solve(
    nlp: &dyn Nlp,
    z0: &[f64],
    settings: &InteriorPointSettings,
) -> Result<SqpResult, Declined> {
    match solve_inner(nlp, z0, settings, Stop::Never) {
        Outcome::Finished {
            result,
            restorations,
            factorisations,
        } => {
            tracing::debug!(
                status = ?result.status,
                iterations = result.iterations,
                factorisations,
                restorations,
                "interior point"
            );
            Ok(result)
        }
        Outcome::Declined(why) => Err(why),
        Outcome::Stopped(..) => unreachable!("only a restoration stops early"),
    }
}

/// The problem's values at `z`, φ for barrier parameter μ.
fn evaluate(nlp: &dyn Nlp, sides: &Sides, z: Vec<f64>, mu: f64) -> Point {
    let mut c = vec![0.0; nlp.num_constraints()];
    nlp.constraints(&z, &mut c);
    let f = nlp.objective(&z);
    Point {
        theta: norm_1(&c),
        phi: f + sides.barrier(&z, mu),
        f,
        c,
        z,
    }
}

/// `z + α d`.
fn along(z: &[f64], d: &[f64], alpha: f64) -> Vec<f64> {
    z.iter().zip(d).map(|(z, d)| z + alpha * d).collect()
}

/// One solve's state between iterations: the iterate, the Newton system, the barrier
/// parameter and fraction to the boundary, the filter and the step radius.
struct Solver<'a> {
    nlp: &'a dyn Nlp,
    settings: &'a InteriorPointSettings,
    sides: Sides,
    newton: NewtonSystem,
    iterate: Iterate,
    step: Step,
    filter: Filter,
    mu: f64,
    tau: f64,
    radius: f64,
    iterations: usize,
    restorations: usize,
}

/// The steps of every iteration: the optimality errors and the termination test → the
/// barrier update → the Newton step (factorisation with inertia correction, solve) → the
/// step's bounds → the filter line search, or the restoration where it fails → the update of
/// the multipliers.
fn solve_inner(
    nlp: &dyn Nlp,
    z0: &[f64],
    settings: &InteriorPointSettings,
    stop: Stop<'_>,
) -> Outcome {
    let start = Instant::now();
    let key = StructureKey::of(nlp);
    let sides = Sides::of(nlp);
    if (0..key.n).any(|i| sides.lo[i] >= sides.hi[i]) {
        return Outcome::Declined(Declined::FixedVariable);
    }
    let Some(newton) = NewtonSystem::check_out(&key) else {
        return Outcome::Declined(Declined::NoStageStructure);
    };
    let mut solver = Solver::start(nlp, z0, settings, sides, newton);
    let end = loop {
        if solver.iterations >= settings.max_iterations {
            break End::IterationLimit;
        }
        let errors = solver.optimality_errors();
        if solver.converged(&errors) {
            break End::Converged;
        }
        solver.update_barrier(&errors);
        solver.iterations += 1;
        let Some(delta_w) = solver.newton_step() else {
            break End::InertiaUncorrectable;
        };
        let (alpha_max, slope) = solver.step_bounds();
        let Some(accepted) = solver.line_search(alpha_max, slope) else {
            solver.trace_line_search_failure(slope, alpha_max, delta_w);
            if matches!(stop, Stop::When(_)) || !solver.restore() {
                break End::LineSearchFailure;
            }
            continue;
        };
        solver.accept(accepted, (alpha_max, delta_w), &errors);
        if let Stop::When(done) = stop
            && done(&solver.iterate.point.z)
        {
            break End::Stopped;
        }
        solver.iterate.differentiate(nlp);
    };
    solver.finish(key, end, start)
}

impl<'a> Solver<'a> {
    /// The start, pushed inside its bounds as IPOPT's is, unit bound multipliers and
    /// least-squares multipliers of c(z) = 0.
    fn start(
        nlp: &'a dyn Nlp,
        z0: &[f64],
        settings: &'a InteriorPointSettings,
        sides: Sides,
        mut newton: NewtonSystem,
    ) -> Self {
        let (n, m) = (nlp.num_variables(), nlp.num_constraints());
        let kappa = settings.bound_push;
        let mut z = z0.to_vec();
        for (i, z) in z.iter_mut().enumerate() {
            let (lo, hi) = (sides.lo[i], sides.hi[i]);
            if lo.is_finite() {
                *z = z.max(lo + (kappa * lo.abs().max(1.0)).min(kappa * (hi - lo)));
            }
            if hi.is_finite() {
                *z = z.min(hi - (kappa * hi.abs().max(1.0)).min(kappa * (hi - lo)));
            }
        }
        let mu = settings.mu_initial;
        let mut iterate = Iterate {
            point: evaluate(nlp, &sides, z, mu),
            y: vec![0.0; m],
            z_lower: vec![0.0; n],
            z_upper: vec![0.0; n],
            grad: vec![0.0; n],
            jac: vec![0.0; newton.pattern().len()],
        };
        iterate.differentiate(nlp);
        for &i in &sides.lower {
            iterate.z_lower[i] = 1.0;
        }
        for &i in &sides.upper {
            iterate.z_upper[i] = 1.0;
        }
        newton.least_squares_multipliers(
            &iterate.jac,
            &iterate.grad,
            (&iterate.z_lower, &iterate.z_upper),
            &mut iterate.y,
        );
        Self {
            nlp,
            settings,
            filter: Filter::new(iterate.point.theta),
            step: Step::new(n, m),
            sides,
            newton,
            iterate,
            mu,
            tau: TAU_MIN.max(1.0 - mu),
            radius: settings.step_radius_initial,
            iterations: 0,
            restorations: 0,
        }
    }

    /// The dual residual (kept in `step.dual` for the Newton step) and IPOPT's scaled errors.
    fn optimality_errors(&mut self) -> Errors {
        self.iterate
            .dual_residual(self.newton.pattern(), &mut self.step.dual);
        self.iterate.errors(&self.sides, &self.step.dual)
    }

    /// The scaled optimality error of the barrier problem of `mu` (0: of the NLP).
    fn overall_error(&self, errors: &Errors, mu: f64) -> f64 {
        errors
            .dual
            .max(errors.primal)
            .max(self.iterate.complementarity(&self.sides, mu) / errors.complementarity_scale)
    }

    fn converged(&self, errors: &Errors) -> bool {
        self.overall_error(errors, 0.0) <= self.settings.tol
            && errors.primal <= self.settings.tol_feasibility
    }

    /// Barrier updates while the current barrier problem is solved.
    fn update_barrier(&mut self, errors: &Errors) {
        loop {
            let mu = self.mu;
            let next =
                (self.settings.tol / 10.0).max((MU_LINEAR * mu).min(mu.powf(MU_SUPERLINEAR)));
            if self.overall_error(errors, mu) > BARRIER_TOL_FACTOR * mu || next >= mu {
                break;
            }
            self.mu = next;
            self.tau = TAU_MIN.max(1.0 - next);
            self.filter.clear();
            let point = &mut self.iterate.point;
            point.phi = point.f + self.sides.barrier(&point.z, next);
        }
    }

    /// The Newton step of the barrier problem, in `step`: Σ, the factorisation with its
    /// inertia correction, the right-hand side and the solve. The δ_w it took, or
    /// `None` when no δ_w gives the right inertia.
    fn newton_step(&mut self) -> Option<f64> {
        let (iterate, step, sides, mu) = (&self.iterate, &mut self.step, &self.sides, self.mu);
        let z = &iterate.point.z;
        step.sigma.fill(0.0);
        for &i in &sides.lower {
            step.sigma[i] += iterate.z_lower[i] / (z[i] - sides.lo[i]);
        }
        for &i in &sides.upper {
            step.sigma[i] += iterate.z_upper[i] / (sides.hi[i] - z[i]);
        }
        let delta_w = self
            .newton
            .factorise(self.nlp, z, &iterate.y, &iterate.jac, &step.sigma)?;
        step.barrier_grad.copy_from_slice(&iterate.grad);
        sides.add_barrier_gradient(z, mu, &mut step.barrier_grad);
        // −(∇φ_μ + Jᵀy): the dual residual's −(∇f + Jᵀy), less the barrier's gradient.
        for i in 0..z.len() {
            step.rhs_x[i] = -(step.dual[i] + iterate.z_lower[i] - iterate.z_upper[i]);
        }
        sides.add_barrier_gradient(z, -mu, &mut step.rhs_x);
        for (r, c) in step.rhs_y.iter_mut().zip(&iterate.point.c) {
            *r = -c;
        }
        self.newton.solve(
            &iterate.jac,
            (&step.rhs_x, &step.rhs_y),
            &mut step.dx,
            &mut step.dy,
        );
        Some(delta_w)
    }

    /// The largest step along dx (the fraction to the boundary, and the step radius while it
    /// is below 1, which doubles after every step it did not cut), and the barrier
    /// objective's slope ∇φ_μᵀdx.
    fn step_bounds(&mut self) -> (f64, f64) {
        let step = &self.step;
        let slope: f64 = step
            .barrier_grad
            .iter()
            .zip(&step.dx)
            .map(|(g, d)| g * d)
            .sum();
        let mut alpha_max = self
            .sides
            .step_to_boundary(&self.iterate.point.z, &step.dx, self.tau);
        if self.radius < 1.0 {
            let cap = self.sides.step_to_radius(&step.dx, self.radius);
            if cap < alpha_max {
                alpha_max = cap;
            } else {
                self.radius *= 2.0;
            }
        }
        (alpha_max, slope)
    }

    /// The backtracking filter line search along `step.dx` from α_max, with a second-order
    /// correction of the first trial; `None` below the shortest step worth trying.
    fn line_search(&mut self, alpha_max: f64, slope: f64) -> Option<Accepted> {
        let (nlp, sides, iterate, filter) = (self.nlp, &self.sides, &self.iterate, &self.filter);
        let (newton, step, mu, tau) = (&mut self.newton, &mut self.step, self.mu, self.tau);
        let current = &iterate.point;
        let test = filter.test(current, slope);
        let alpha_min = test.alpha_min();
        let mut alpha = alpha_max;
        let mut last_rejection = None;
        let mut first = true;
        while alpha >= alpha_min {
            let trial = evaluate(nlp, sides, along(&current.z, &step.dx, alpha), mu);
            match test.check(&trial, alpha) {
                Ok(armijo) => {
                    return Some(Accepted {
                        trial,
                        alpha,
                        armijo,
                        last_rejection,
                    });
                }
                Err(why) => last_rejection = Some(why),
            }
            if first && trial.theta >= current.theta {
                // Second-order correction: the same system with the constraints' curvature along
                // the step, c_soc = α c(z) + c(z + α d).
                for ((r, c), ct) in step.rhs_y.iter_mut().zip(&current.c).zip(&trial.c) {
                    *r = -(alpha * c + ct);
                }
                newton.solve(
                    &iterate.jac,
                    (&step.rhs_x, &step.rhs_y),
                    &mut step.soc_dx,
                    &mut step.soc_dy,
                );
                let alpha_soc = sides.step_to_boundary(&current.z, &step.soc_dx, tau);
                let soc = evaluate(nlp, sides, along(&current.z, &step.soc_dx, alpha_soc), mu);
                if let Ok(armijo) = test.check(&soc, alpha) {
                    std::mem::swap(&mut step.dx, &mut step.soc_dx);
                    std::mem::swap(&mut step.dy, &mut step.soc_dy);
                    return Some(Accepted {
                        trial: soc,
                        alpha: alpha_soc,
                        armijo,
                        last_rejection,
                    });
                }
            }
            first = false;
            alpha *= 0.5;
        }
        None
    }

    fn trace_line_search_failure(&self, slope: f64, alpha_max: f64, delta_w: f64) {
        tracing::trace!(
            iterations = self.iterations,
            mu = self.mu,
            theta = self.iterate.point.theta,
            slope,
            alpha_max,
            delta_w,
            "interior point line search failed"
        );
    }

    /// IPOPT's feasibility restoration from the current point, which the filter then bars;
    /// false when it finds no acceptable point. The restored point starts afresh: centred
    /// bound multipliers, least-squares multipliers of c(z) = 0.
    fn restore(&mut self) -> bool {
        let (nlp, mu) = (self.nlp, self.mu);
        let (theta, phi) = (self.iterate.point.theta, self.iterate.point.phi);
        self.filter.bar(theta, phi);
        let (sides, filter) = (&self.sides, &self.filter);
        let acceptable = |z: &[f64]| {
            let restored = evaluate(nlp, sides, z.to_vec(), mu);
            restored.theta <= restoration::REQUIRED_REDUCTION * theta
                && filter.admits(restored.theta, restored.phi)
        };
        let Some((z, spent, factorised)) = restoration::restore(
            nlp,
            &self.iterate.point.z,
            &self.iterate.point.c,
            mu,
            self.settings,
            &acceptable,
        ) else {
            return false;
        };
        self.restorations += 1;
        self.iterations += spent;
        self.newton.factorisations += factorised;
        let iterate = &mut self.iterate;
        iterate.point = evaluate(nlp, &self.sides, z, mu);
        iterate.differentiate(nlp);
        iterate.centre(&self.sides, mu);
        self.newton.least_squares_multipliers(
            &iterate.jac,
            &iterate.grad,
            (&iterate.z_lower, &iterate.z_upper),
            &mut iterate.y,
        );
        true
    }

    /// Take the accepted point: the filter's update, y along its step, and the bound
    /// multipliers along theirs (fraction to the boundary), reset into [μ/(κ s), κ μ/s].
    fn accept(&mut self, accepted: Accepted, (alpha_max, delta_w): (f64, f64), errors: &Errors) {
        let (sides, mu, tau) = (&self.sides, self.mu, self.tau);
        let (iterate, step) = (&mut self.iterate, &mut self.step);
        step.bound_multiplier_step(iterate, sides, mu);
        let alpha_z = multiplier_step(&iterate.z_lower, &step.dz_lower, &sides.lower, tau).min(
            multiplier_step(&iterate.z_upper, &step.dz_upper, &sides.upper, tau),
        );
        let (theta, phi) = (iterate.point.theta, iterate.point.phi);
        self.filter
            .after_step((theta, phi), accepted.armijo, accepted.last_rejection);
        tracing::trace!(
            iterations = self.iterations,
            mu,
            theta,
            phi,
            dual_error = errors.dual,
            delta_w,
            alpha = accepted.alpha,
            alpha_max,
            armijo = accepted.armijo,
            "interior point step"
        );
        iterate.point = accepted.trial;
        for (v, d) in iterate.y.iter_mut().zip(&step.dy) {
            *v += accepted.alpha * d;
        }
        let z = &iterate.point.z;
        for &i in &sides.lower {
            let s = z[i] - sides.lo[i];
            iterate.z_lower[i] = (iterate.z_lower[i] + alpha_z * step.dz_lower[i])
                .clamp(mu / (MULTIPLIER_RESET * s), MULTIPLIER_RESET * mu / s);
        }
        for &i in &sides.upper {
            let s = sides.hi[i] - z[i];
            iterate.z_upper[i] = (iterate.z_upper[i] + alpha_z * step.dz_upper[i])
                .clamp(mu / (MULTIPLIER_RESET * s), MULTIPLIER_RESET * mu / s);
        }
    }

    /// The result (or the stopped point), the Newton system back to the thread's workspace.
    fn finish(self, key: StructureKey, end: End, start: Instant) -> Outcome {
        let factorisations = self.newton.factorisations;
        let iterate = self.iterate;
        if end == End::Stopped {
            self.newton.check_in(key);
            return Outcome::Stopped(iterate.point.z, self.iterations, factorisations);
        }
        let n = iterate.point.z.len();
        let nu: Vec<f64> = (0..n)
            .map(|i| iterate.z_upper[i] - iterate.z_lower[i])
            .collect();
        let residuals = kkt_residuals(
            &iterate.grad,
            self.newton.pattern(),
            &iterate.jac,
            &iterate.point.c,
            &iterate.y,
            &nu,
            &iterate.point.z,
            &self.sides.lo,
            &self.sides.hi,
        );
        self.newton.check_in(key);
        let status = match end {
            End::Converged => SqpStatus::Converged,
            End::IterationLimit => SqpStatus::IterationLimit,
            End::InertiaUncorrectable => SqpStatus::QpFailure,
            End::LineSearchFailure | End::Stopped => SqpStatus::LineSearchFailure,
        };
        Outcome::Finished {
            result: SqpResult {
                status,
                objective: iterate.point.f,
                z: iterate.point.z,
                lambda: iterate.y,
                bound_multipliers: nu,
                iterations: self.iterations,
                qp_iterations: 0,
                qp_fallbacks: 0,
                residuals,
                solve_ms: start.elapsed().as_secs_f64() * 1e3,
            },
            restorations: self.restorations,
            factorisations,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ocp::{OcpSettings, initial_guess};
    use crate::problem;
    use crate::state_space::StateSpace;
    use crate::transcription::{CostWeights, HermiteSimpson};

    #[test]
    fn restoration_rescues_a_stalled_line_search_and_reaches_the_sqps_optimum() {
        // Seed 0, sample 10 of the paper's state space: from the straight line, without the
        // step radius (as IPOPT), the iterates crawl along the bounds until the filter
        // takes no step.
        let x0 = StateSpace::paper().sample(0, 11)[10];
        let settings = OcpSettings::default();
        let quadcopter = problem::by_name(problem::DEFAULT).unwrap();
        let qoc = quadcopter.spec().objective("qoc").unwrap();
        let nlp = HermiteSimpson::new(
            quadcopter,
            settings.nodes,
            &x0,
            &[0.0; 5],
            CostWeights::of(qoc),
            qoc.final_time,
        );
        let guess = initial_guess(&nlp, 1.0);
        let ipopt_like = InteriorPointSettings {
            step_radius_initial: 1.0,
            ..InteriorPointSettings::default()
        };
        let Outcome::Finished {
            result: ip,
            restorations,
            ..
        } = solve_inner(&nlp, &guess, &ipopt_like, Stop::Never)
        else {
            panic!("the quadcopter's problem is neither declined nor stopped");
        };
        assert_eq!(ip.status, SqpStatus::Converged, "{:?}", ip.residuals);
        assert!(restorations >= 1, "no restoration: a weak test");
        assert!(ip.residuals.feasibility <= 1e-9, "{:?}", ip.residuals);
        let sqp = crate::sqp::solve(&nlp, &guess, &settings.sqp);
        assert_eq!(sqp.status, SqpStatus::Converged);
        let relative = (ip.objective - sqp.objective).abs() / sqp.objective;
        assert!(
            relative <= 1e-6,
            "interior point J {} against the SQP's {}",
            ip.objective,
            sqp.objective
        );
    }
}
