//! The SQP main loop.

use super::hessian::{Hessian, convexify, shared_variables};
use super::merit::merit_along;
use super::qp::structured::StructuredQp;
use super::qp::{Backends, QpMode, QpStep, Subproblem};
use super::{HessianLayout, KktResiduals, Nlp, SqpResult, SqpSettings, SqpStatus, norm_inf};
use std::cell::RefCell;
use std::time::Instant;

/// Solve `nlp` from the starting point `z0` (projected into the bounds).
pub fn solve(nlp: &dyn Nlp, z0: &[f64], settings: &SqpSettings) -> SqpResult {
    solve_warm(nlp, z0, None, settings)
}

/// As [`solve`], with optional starting multipliers for c(z) = 0 (e.g. from a related solve).
pub fn solve_warm(
    nlp: &dyn Nlp,
    z0: &[f64],
    lambda0: Option<&[f64]>,
    settings: &SqpSettings,
) -> SqpResult {
    let mut counters = Counters::default();
    let mut result = solve_counting(nlp, z0, lambda0, settings, &mut counters);
    if counters.stalled {
        // The penalty restoration stalled at an infeasible point: start again with the
        // elastic QP, which escapes most of these.
        let elastic = SqpSettings {
            restoration_penalty: 0.0,
            restoration_keeps_multipliers: false,
            ..*settings
        };
        let iterations = result.iterations;
        let spent_ms = result.solve_ms;
        result = solve_counting(nlp, z0, lambda0, &elastic, &mut counters);
        result.iterations += iterations;
        result.solve_ms += spent_ms;
    }
    result.qp_iterations = counters.qp_iterations;
    result.qp_fallbacks = counters.qp_fallbacks;
    result
}

/// What one NLP solve tells its caller besides its result.
#[derive(Debug, Default)]
struct Counters {
    qp_iterations: usize,
    /// QPs the structured backend failed and clarabel solved.
    qp_fallbacks: usize,
    /// The penalty restoration stalled at an infeasible point.
    stalled: bool,
}

fn solve_counting(
    nlp: &dyn Nlp,
    z0: &[f64],
    lambda0: Option<&[f64]>,
    settings: &SqpSettings,
    counters: &mut Counters,
) -> SqpResult {
    let start = Instant::now();
    let n = nlp.num_variables();
    let m = nlp.num_constraints();
    let mut lower = vec![0.0; n];
    let mut upper = vec![0.0; n];
    nlp.bounds(&mut lower, &mut upper);

    let layout = nlp.hessian_layout();
    let shared = shared_variables(&layout, n);
    let jac_pattern = nlp.jacobian_pattern();
    let mut blocks: Vec<Vec<f64>> = layout
        .blocks
        .iter()
        .map(|b| vec![0.0; b.len() * b.len()])
        .collect();
    let z: Vec<f64> = (0..n).map(|i| z0[i].clamp(lower[i], upper[i])).collect();
    let mut it = Iterate {
        f: nlp.objective(&z),
        z,
        lambda: lambda0.map_or_else(|| vec![0.0; m], <[f64]>::to_vec),
        nu: vec![0.0; n],
        grad: vec![0.0; n],
        c: vec![0.0; m],
        jac: vec![0.0; jac_pattern.len()],
        residuals: KktResiduals::default(),
    };
    nlp.gradient(&it.z, &mut it.grad);
    nlp.constraints(&it.z, &mut it.c);
    nlp.jacobian_values(&it.z, &mut it.jac);
    it.update_residuals(&jac_pattern, &lower, &upper);
    let mut glob = Globalisation {
        rho_augmentation: settings.augmentation_initial,
        delta: 0.0,
        radius: settings.trust_radius_initial,
        rho: 0.0,
        restorations: 0,
        restoration_feasibility: f64::INFINITY,
        stalls: 0,
    };

    let cached = STRUCTURE
        .with(|cache| cache.borrow_mut().take())
        .filter(|s| s.n == n && s.m == m && s.layout == layout && s.jac_pattern == jac_pattern);
    let (mut hessian, plain, penalty) = match cached {
        Some(s) => (s.hessian, s.plain, s.penalty),
        None => (Hessian::new(n, &layout, &jac_pattern), None, None),
    };
    let mut q = vec![0.0; n];
    let mut step_lower = vec![0.0; n];
    let mut step_upper = vec![0.0; n];
    let mut qp = Backends::new(QpMode::Plain, n, m, plain);
    let mut elastic_qp = Backends::new(QpMode::Elastic, n, m, None);
    let mut penalty_qp = Backends::new(QpMode::Penalty, n, m, penalty);
    let mut trial_z = vec![0.0; n];
    let mut trial_c = vec![0.0; m];
    let mut extended_z = vec![0.0; n];
    let mut extended_c = vec![0.0; m];
    let result = 'solve: {
        for iteration in 0..settings.max_iterations {
            nlp.hessian_values(&it.z, 1.0, &it.lambda, &mut blocks);
            // While a bound holds its variable, the QP keeps that variable's step at zero, so
            // the Lagrangian's curvature there (TOC's thrust against pitch) does not matter;
            // left negative, it makes the inertia correction add δ on every variable, which
            // damps the free ones into slow, zig-zagging end games. Curvature on the held
            // variables alone leaves the step as it is while the bounds hold.
            for i in 0..n {
                let near = |distance: f64| distance <= BOUND_HOLD * (upper[i] - lower[i]).min(1.0);
                let held = (it.nu[i] > 0.0 && near(upper[i] - it.z[i]))
                    || (it.nu[i] < 0.0 && near(it.z[i] - lower[i]));
                hessian.held[i] = if held {
                    settings.active_bound_curvature
                } else {
                    0.0
                };
            }
            // Exact Hessian plus ρJᵀJ, with ρ raised to its cap until a Cholesky factorisation
            // succeeds; then δ on every variable (the inertia correction of IPOPT); convexified
            // blocks only when even the largest δ fails. ρ and δ start the next iteration lower.
            let mut exact = true;
            let mut delta_try = glob.delta;
            let mut definite =
                |hessian: &mut Hessian, blocks: &[Vec<f64>], rho: f64, delta: f64| {
                    hessian.assemble(blocks, &it.jac, rho, settings.min_curvature + delta);
                    qp.is_positive_definite(hessian, settings)
                        .unwrap_or_else(|| hessian.is_positive_definite())
                };
            let mut passed = definite(&mut hessian, &blocks, glob.rho_augmentation, delta_try);
            if !passed && glob.rho_augmentation < settings.augmentation_max {
                // P grows with ρ (JᵀJ ⪰ 0), so along the ladder ρ, 10ρ, … up to the cap the
                // factorisations fail up to some rung and succeed from there: the cap says
                // whether any rung will do, and bisection finds the first, as climbing rung by
                // rung would, in a few tests instead of up to seven.
                let rung = |k: usize| {
                    (0..k).fold(glob.rho_augmentation, |r, _| {
                        (10.0 * r).min(settings.augmentation_max)
                    })
                };
                let top = (1..)
                    .find(|&k| rung(k) >= settings.augmentation_max)
                    .expect("the ladder reaches its cap");
                if definite(&mut hessian, &blocks, rung(top), delta_try) {
                    let (mut failing, mut passing) = (0, top);
                    let mut assembled = top;
                    while passing - failing > 1 {
                        let mid = (failing + passing) / 2;
                        assembled = mid;
                        if definite(&mut hessian, &blocks, rung(mid), delta_try) {
                            passing = mid;
                        } else {
                            failing = mid;
                        }
                    }
                    if assembled != passing {
                        hessian.assemble(
                            &blocks,
                            &it.jac,
                            rung(passing),
                            settings.min_curvature + delta_try,
                        );
                    }
                    passed = true;
                    glob.rho_augmentation = rung(passing);
                } else {
                    glob.rho_augmentation = settings.augmentation_max;
                }
            }
            while !passed {
                if delta_try < settings.regularization_max {
                    delta_try = if delta_try == 0.0 {
                        (glob.delta / settings.regularization_decay)
                            .max(settings.regularization_initial)
                    } else {
                        settings.regularization_growth * delta_try
                    };
                    passed = definite(&mut hessian, &blocks, glob.rho_augmentation, delta_try);
                } else {
                    exact = false;
                    for (block, shared) in blocks.iter_mut().zip(&shared) {
                        convexify(
                            block,
                            shared.len(),
                            shared,
                            settings.convexification,
                            settings.min_curvature,
                        );
                    }
                    hessian.assemble(
                        &blocks,
                        &it.jac,
                        glob.rho_augmentation,
                        settings.min_curvature,
                    );
                    break;
                }
            }
            glob.rho_augmentation =
                (0.5 * glob.rho_augmentation).max(settings.augmentation_initial);
            // A fraction of δ carries over: measured, restarting δ from zero each iteration
            // loses convergence (QOC 96% vs 100% first try, TOC 80% vs 100%).
            glob.delta = if delta_try > settings.regularization_initial {
                delta_try / settings.regularization_decay
            } else {
                0.0
            };
            let kkt = it
                .residuals
                .feasibility
                .max(it.residuals.stationarity)
                .max(it.residuals.complementarity);
            let qp_tol =
                (settings.qp_tol_factor * kkt).clamp(settings.qp_tol_tight, settings.qp_tol_loose);
            // ½ρ‖Jd + it.c‖² vanishes on the QP's feasible set, so adding it changes neither the
            // step nor the multipliers: P gains ρJᵀJ and the linear term ρJᵀc.
            q.copy_from_slice(&it.grad);
            for (&(row, col), v) in jac_pattern.iter().zip(&it.jac) {
                q[col] += hessian.rho * v * it.c[row];
            }
            // A first step inside a small trust region from a guess that violates the
            // constraints is infeasible as a rule; proving it costs a QP solve.
            // The step box: the bounds, and the trust region on variables bounded both sides.
            for i in 0..n {
                let limit = glob.radius * (upper[i] - lower[i]);
                step_lower[i] = -(it.z[i] - lower[i]).min(limit);
                step_upper[i] = (upper[i] - it.z[i]).min(limit);
            }
            let subproblem = |weight: f64, qp_tol: f64| Subproblem {
                hessian: &hessian,
                jac_pattern: &jac_pattern,
                jac: &it.jac,
                q: &q,
                c: &it.c,
                lower: &step_lower,
                upper: &step_upper,
                tol: qp_tol,
                weight,
                trust_region_active: glob.radius < 1.0,
            };
            let restore_now = iteration == 0
                && glob.radius < 1.0
                && it.residuals.feasibility > settings.tol_feasibility;
            let plain = if restore_now {
                Err(SqpStatus::Infeasible)
            } else {
                qp.solve(
                    &subproblem(0.0, qp_tol),
                    settings,
                    &mut counters.qp_fallbacks,
                )
            };
            let plain_step = plain.is_ok();
            let mut step = match plain {
                Ok(step) => {
                    glob.restorations = 0;
                    step
                }
                Err(SqpStatus::Infeasible) => {
                    // Gauss–Newton restoration first; the elastic QP once that has not reached a
                    // feasible linearisation after a few steps (a fixed quadratic penalty can
                    // stall where it.c = −λ/w).
                    // A restoration step that left ‖it.c‖ nearly where the last one did has stalled.
                    let penalty = settings.restoration_penalty > 0.0;
                    if penalty
                        && glob.restorations > 0
                        && it.residuals.feasibility > 0.9 * glob.restoration_feasibility
                    {
                        glob.stalls += 1;
                        if glob.stalls >= settings.restoration_stalls {
                            counters.stalled = true;
                            break 'solve it.finish(SqpStatus::Infeasible, iteration, start);
                        }
                    }
                    glob.restoration_feasibility = it.residuals.feasibility;
                    let (workspace, weight) = if penalty {
                        (
                            &mut penalty_qp,
                            settings.restoration_penalty * norm_inf(&it.grad).max(1.0),
                        )
                    } else {
                        (
                            &mut elastic_qp,
                            settings.elastic_weight * norm_inf(&it.grad).max(1.0),
                        )
                    };
                    match workspace.solve(
                        &subproblem(weight, qp_tol),
                        settings,
                        &mut counters.qp_fallbacks,
                    ) {
                        Ok(mut step) => {
                            if penalty && settings.restoration_keeps_multipliers {
                                step.lambda.copy_from_slice(&it.lambda);
                            }
                            glob.restorations += 1;
                            step
                        }
                        Err(status) => {
                            break 'solve it.finish(status, iteration, start);
                        }
                    }
                }
                Err(status) => {
                    break 'solve it.finish(status, iteration, start);
                }
            };

            counters.qp_iterations += step.iterations;

            // Merit φ(it.z, λ) = it.f + λᵀc + ρ/2 ‖it.c‖², searched along (d, λ_qp − λ). Its slope is
            // gᵀd + λᵀJd + (λ_qp − λ)ᵀc + ρ cᵀJd, with Jd = −it.c except after an elastic step.
            let c_sq: f64 = it.c.iter().map(|v| v * v).sum();
            let mut slope = MeritSlope::along(&it, &step, &jac_pattern, &hessian);
            // The exact plain QP step has gᵀd + dᵀPd − ρ_a‖c‖² − λ_qpᵀc = −νᵀd ≤ 0 (P and q
            // carry ρ_aJᵀJ and ρ_aJᵀc, and ν pushes d towards the bound it holds). An interior
            // point stops short of its bounds by its gap, which can make this positive and the
            // merit's slope with it; near feasibility the penalty that covers it grows as
            // 1/‖c‖² and then cuts every step to nothing (docs/TUNING.md). A QP whose surplus
            // would raise ρ is solved again at the tight tolerance.
            let surplus = dot(&it.grad, &step.d) + slope.curvature
                - hessian.rho * c_sq
                - dot(&step.lambda, &it.c);
            if plain_step
                && qp_tol > settings.qp_tol_tight
                && surplus > 0.0
                && slope.needed() > glob.rho
            {
                let exact = subproblem(0.0, settings.qp_tol_tight);
                if let Ok(tighter) = qp.solve(&exact, settings, &mut counters.qp_fallbacks) {
                    counters.qp_iterations += tighter.iterations;
                    step = tighter;
                    slope = MeritSlope::along(&it, &step, &jac_pattern, &hessian);
                }
            }
            let d = &step.d;
            // ρ is halved only when far more than needed, since a ρ kept at its largest past
            // value makes the merit all about feasibility and the steps tiny, while one that
            // follows every iteration's need oscillates and stalls the line search.
            let needed = slope.needed();
            if needed > glob.rho {
                glob.rho = needed;
            } else if needed < 0.25 * glob.rho {
                glob.rho *= 0.5;
            }
            glob.rho = glob
                .rho
                .max(settings.merit_penalty_min * it.f.abs().max(1.0));
            let slope = slope.without_rho + glob.rho * slope.c_jd;
            let merit0 = it.f + dot(&it.lambda, &it.c) + 0.5 * glob.rho * c_sq;

            let mut alpha = 1.0;
            // A step at rounding level (a start at the solution) cannot show a merit decrease.
            let negligible = norm_inf(d) <= 1e-12 * norm_inf(&it.z).max(1.0);
            let accepted = loop {
                let (trial_f, merit) = merit_along(
                    nlp,
                    &it.z,
                    d,
                    alpha,
                    (&lower, &upper),
                    (&it.lambda, &step.lambda),
                    glob.rho,
                    (&mut trial_z, &mut trial_c),
                );
                if negligible
                    || (merit.is_finite()
                        && merit <= merit0 + settings.armijo * alpha * slope.min(0.0))
                {
                    break Some((trial_f, merit));
                }
                alpha *= 0.5;
                if alpha < settings.min_step {
                    break None;
                }
            };
            // A full step that the model trusts but that stops short (flat directions, such as a
            // bang-bang thrust walking to its bound under δ) is tried longer, bounds clamping it.
            let accepted = match accepted {
                Some((mut best_f, mut best_merit))
                    if alpha == 1.0 && glob.radius >= 1.0 && !negligible =>
                {
                    let mut longer = 2.0;
                    while longer <= settings.max_step_extension {
                        let (ext_f, ext_merit) = merit_along(
                            nlp,
                            &it.z,
                            d,
                            longer,
                            (&lower, &upper),
                            (&it.lambda, &step.lambda),
                            glob.rho,
                            (&mut extended_z, &mut extended_c),
                        );
                        // NaN counts as no better.
                        if ext_merit.partial_cmp(&best_merit) != Some(std::cmp::Ordering::Less) {
                            break;
                        }
                        std::mem::swap(&mut trial_z, &mut extended_z);
                        std::mem::swap(&mut trial_c, &mut extended_c);
                        (best_f, best_merit, alpha) = (ext_f, ext_merit, longer);
                        longer *= 2.0;
                    }
                    Some((best_f, best_merit))
                }
                other => other,
            };
            let Some((trial_f, trial_merit)) = accepted else {
                break 'solve it.finish(SqpStatus::LineSearchFailure, iteration + 1, start);
            };

            tracing::trace!(
                iteration,
                qp_iterations = step.iterations,
                alpha,
                glob.rho,
                exact,
                augmentation = hessian.rho,
                glob.delta,
                glob.radius,
                elastic = step.elastic,
                feasibility = it.residuals.feasibility,
                stationarity = it.residuals.stationarity,
                ratio = (merit0 - trial_merit) / (-alpha * slope),
                step = norm_inf(d),
                "sqp step"
            );
            let at_limit = (0..n).any(|i| {
                lower[i].is_finite()
                    && upper[i].is_finite()
                    && d[i].abs() >= 0.99 * glob.radius * (upper[i] - lower[i])
            });
            if alpha == 1.0 && at_limit {
                glob.radius *= 2.0;
            }
            std::mem::swap(&mut it.z, &mut trial_z);
            std::mem::swap(&mut it.c, &mut trial_c);
            it.f = trial_f;
            let multiplier_step = alpha.min(1.0);
            for (l, lq) in it.lambda.iter_mut().zip(&step.lambda) {
                *l += multiplier_step * (lq - *l);
            }
            for (v, vq) in it.nu.iter_mut().zip(&step.nu) {
                *v += multiplier_step * (vq - *v);
            }
            nlp.gradient(&it.z, &mut it.grad);
            nlp.jacobian_values(&it.z, &mut it.jac);
            it.update_residuals(&jac_pattern, &lower, &upper);
            if it.residuals.feasibility <= settings.tol_feasibility
                && it.residuals.stationarity <= settings.tol_stationarity
                && it.residuals.complementarity <= settings.tol_complementarity
            {
                break 'solve it.finish(SqpStatus::Converged, iteration + 1, start);
            }
        }
        it.finish(SqpStatus::IterationLimit, settings.max_iterations, start)
    };
    STRUCTURE.with(|cache| {
        *cache.borrow_mut() = Some(Structure {
            n,
            m,
            layout,
            jac_pattern,
            hessian,
            plain: qp.into_structured(),
            penalty: penalty_qp.into_structured(),
        })
    });
    result
}

/// What a solve builds from the problem's structure alone: the Hessian's pattern and the
/// structured QP solvers. The next solve on the same thread takes it over when its structure
/// is the same (every transcription of one K has the same): building it anew was 5% of a QOC
/// solve.
struct Structure {
    n: usize,
    m: usize,
    layout: HessianLayout,
    jac_pattern: Vec<(usize, usize)>,
    hessian: Hessian,
    plain: Option<Option<StructuredQp>>,
    penalty: Option<Option<StructuredQp>>,
}

thread_local! {
    static STRUCTURE: RefCell<Option<Structure>> = const { RefCell::new(None) };
}

/// A variable within this fraction of its range (at most 1) of a bound that its multiplier
/// pushes it against is held there (gets `active_bound_curvature`).
const BOUND_HOLD: f64 = 1e-6;

/// The merit's slope along a QP step, in its parts.
#[derive(Debug, Clone, Copy)]
struct MeritSlope {
    /// gᵀd + λᵀJd + (λ_qp − λ)ᵀc: the slope without the penalty's ρcᵀJd.
    without_rho: f64,
    /// cᵀJd: negative when the step reduces the linearised violation.
    c_jd: f64,
    /// dᵀPd, clamped at zero.
    curvature: f64,
}

impl MeritSlope {
    fn along(
        it: &Iterate,
        step: &QpStep,
        jac_pattern: &[(usize, usize)],
        hessian: &Hessian,
    ) -> Self {
        let d = &step.d;
        let mut jd = vec![0.0; it.c.len()];
        if step.elastic {
            for (&(row, col), v) in jac_pattern.iter().zip(&it.jac) {
                jd[row] += v * d[col];
            }
        } else {
            for (jd, ci) in jd.iter_mut().zip(&it.c) {
                *jd = -ci;
            }
        }
        let without_rho = dot(&it.grad, d)
            + dot(&it.lambda, &jd)
            + it.c
                .iter()
                .zip(&step.lambda)
                .zip(&it.lambda)
                .map(|((ci, lq), l)| (lq - l) * ci)
                .sum::<f64>();
        Self {
            without_rho,
            c_jd: dot(&it.c, &jd),
            curvature: hessian.quadratic_form(d).max(0.0),
        }
    }

    /// The smallest ρ for which the merit falls at least by ½dᵀPd along the step, doubled;
    /// 0 when the step does not reduce the linearised violation.
    fn needed(&self) -> f64 {
        if self.c_jd < 0.0 {
            2.0 * (self.without_rho + 0.5 * self.curvature) / -self.c_jd
        } else {
            0.0
        }
    }
}

/// The current point and everything evaluated there.
struct Iterate {
    z: Vec<f64>,
    lambda: Vec<f64>,
    nu: Vec<f64>,
    f: f64,
    grad: Vec<f64>,
    c: Vec<f64>,
    jac: Vec<f64>,
    residuals: KktResiduals,
}

impl Iterate {
    fn update_residuals(&mut self, jac_pattern: &[(usize, usize)], lower: &[f64], upper: &[f64]) {
        self.residuals = kkt_residuals(
            &self.grad,
            jac_pattern,
            &self.jac,
            &self.c,
            &self.lambda,
            &self.nu,
            &self.z,
            lower,
            upper,
        );
    }

    fn finish(self, status: SqpStatus, iterations: usize, start: Instant) -> SqpResult {
        SqpResult {
            status,
            z: self.z,
            lambda: self.lambda,
            bound_multipliers: self.nu,
            objective: self.f,
            iterations,
            qp_iterations: 0,
            qp_fallbacks: 0,
            residuals: self.residuals,
            solve_ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }
}

/// The globalisation's state, carried from one iteration to the next.
struct Globalisation {
    /// Weight of ρJᵀJ in the QP's Hessian.
    rho_augmentation: f64,
    /// Inertia correction δ carried over.
    delta: f64,
    /// Trust radius, a fraction of each doubly bounded variable's range.
    radius: f64,
    /// Penalty of the augmented-Lagrangian merit.
    rho: f64,
    /// Restoration steps in a row, the ‖c‖∞ at the last one, and how many stalled.
    restorations: usize,
    restoration_feasibility: f64,
    stalls: usize,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(a, b)| a * b).sum()
}

/// Residuals of the first-order conditions at (z, λ, ν).
#[allow(clippy::too_many_arguments)]
pub(crate) fn kkt_residuals(
    grad: &[f64],
    jac_pattern: &[(usize, usize)],
    jac: &[f64],
    c: &[f64],
    lambda: &[f64],
    nu: &[f64],
    z: &[f64],
    lower: &[f64],
    upper: &[f64],
) -> KktResiduals {
    let mut r: Vec<f64> = grad.iter().zip(nu).map(|(g, v)| g + v).collect();
    for (&(row, col), v) in jac_pattern.iter().zip(jac) {
        r[col] += v * lambda[row];
    }
    let complementarity = (0..z.len())
        .map(|i| {
            if nu[i] > 0.0 {
                nu[i] * (upper[i] - z[i]).min(1e20)
            } else {
                -nu[i] * (z[i] - lower[i]).min(1e20)
            }
        })
        .fold(0.0, f64::max);
    KktResiduals {
        feasibility: norm_inf(c),
        stationarity: norm_inf(&r) / norm_inf(grad).max(1.0),
        complementarity,
    }
}
