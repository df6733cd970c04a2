//! The SQP main loop.

use super::hessian::{Hessian, convexify, shared_variables};
use super::merit::merit_along;
use super::qp::{Backends, QpMode, Subproblem};
use super::{KktResiduals, Nlp, SqpResult, SqpSettings, SqpStatus};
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

    let mut z: Vec<f64> = (0..n).map(|i| z0[i].clamp(lower[i], upper[i])).collect();
    let mut lambda = lambda0.map_or_else(|| vec![0.0; m], <[f64]>::to_vec);
    let mut nu = vec![0.0; n];

    let layout = nlp.hessian_layout();
    let shared = shared_variables(&layout, n);
    let jac_pattern = nlp.jacobian_pattern();
    let mut blocks: Vec<Vec<f64>> = layout
        .blocks
        .iter()
        .map(|b| vec![0.0; b.len() * b.len()])
        .collect();
    let mut jac = vec![0.0; jac_pattern.len()];
    let mut grad = vec![0.0; n];
    let mut c = vec![0.0; m];

    let mut f = nlp.objective(&z);
    nlp.gradient(&z, &mut grad);
    nlp.constraints(&z, &mut c);
    nlp.jacobian_values(&z, &mut jac);

    let mut hessian = Hessian::new(n, &layout, &jac_pattern);
    let mut rho_augmentation = settings.augmentation_initial;
    let mut delta = 0.0;
    let mut radius = settings.trust_radius_initial;
    let mut q = vec![0.0; n];
    let mut step_lower = vec![0.0; n];
    let mut step_upper = vec![0.0; n];
    let mut qp = Backends::new(QpMode::Plain, n, m);
    let mut elastic_qp = Backends::new(QpMode::Elastic, n, m);
    let mut penalty_qp = Backends::new(QpMode::Penalty, n, m);
    // Restoration steps in a row.
    let mut restorations = 0usize;
    let mut restoration_feasibility = f64::INFINITY;
    let mut stalls = 0usize;

    let mut rho = 0.0_f64;
    let mut residuals = kkt_residuals(
        &grad,
        &jac_pattern,
        &jac,
        &c,
        &lambda,
        &nu,
        &z,
        &lower,
        &upper,
    );
    let mut trial_z = vec![0.0; n];
    let mut trial_c = vec![0.0; m];
    let mut extended_z = vec![0.0; n];
    let mut extended_c = vec![0.0; m];
    for iteration in 0..settings.max_iterations {
        nlp.hessian_values(&z, 1.0, &lambda, &mut blocks);
        // Exact Hessian plus ρJᵀJ, with ρ raised to its cap until a Cholesky factorisation
        // succeeds; then δ on every variable (the inertia correction of IPOPT); convexified
        // blocks only when even the largest δ fails. ρ and δ start the next iteration lower.
        let mut exact = true;
        let mut delta_try = delta;
        loop {
            hessian.assemble(
                &blocks,
                &jac,
                rho_augmentation,
                settings.min_curvature + delta_try,
            );
            let definite = qp.is_positive_definite(&hessian, settings);
            if definite.unwrap_or_else(|| hessian.is_positive_definite()) {
                break;
            }
            if rho_augmentation < settings.augmentation_max {
                rho_augmentation = (10.0 * rho_augmentation).min(settings.augmentation_max);
            } else if delta_try < settings.regularization_max {
                delta_try = if delta_try == 0.0 {
                    (delta / settings.regularization_decay).max(settings.regularization_initial)
                } else {
                    settings.regularization_growth * delta_try
                };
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
                hessian.assemble(&blocks, &jac, rho_augmentation, settings.min_curvature);
                break;
            }
        }
        rho_augmentation = (0.5 * rho_augmentation).max(settings.augmentation_initial);
        // A fraction of δ carries over: measured, restarting δ from zero each iteration
        // loses convergence (QOC 96% vs 100% first try, TOC 80% vs 100%).
        delta = if delta_try > settings.regularization_initial {
            delta_try / settings.regularization_decay
        } else {
            0.0
        };
        let kkt = residuals
            .feasibility
            .max(residuals.stationarity)
            .max(residuals.complementarity);
        let qp_tol =
            (settings.qp_tol_factor * kkt).clamp(settings.qp_tol_tight, settings.qp_tol_loose);
        // ½ρ‖Jd + c‖² vanishes on the QP's feasible set, so adding it changes neither the
        // step nor the multipliers: P gains ρJᵀJ and the linear term ρJᵀc.
        q.copy_from_slice(&grad);
        for (&(row, col), v) in jac_pattern.iter().zip(&jac) {
            q[col] += hessian.rho * v * c[row];
        }
        // A first step inside a small trust region from a guess that violates the
        // constraints is infeasible as a rule; proving it costs a QP solve.
        // The step box: the bounds, and the trust region on variables bounded both sides.
        for i in 0..n {
            let limit = radius * (upper[i] - lower[i]);
            step_lower[i] = -(z[i] - lower[i]).min(limit);
            step_upper[i] = (upper[i] - z[i]).min(limit);
        }
        let subproblem = |weight: f64| Subproblem {
            hessian: &hessian,
            jac_pattern: &jac_pattern,
            jac: &jac,
            q: &q,
            c: &c,
            lower: &step_lower,
            upper: &step_upper,
            tol: qp_tol,
            weight,
        };
        let restore_now =
            iteration == 0 && radius < 1.0 && residuals.feasibility > settings.tol_feasibility;
        let plain = if restore_now {
            Err(SqpStatus::Infeasible)
        } else {
            qp.solve(&subproblem(0.0), settings, &mut counters.qp_fallbacks)
        };
        let step = match plain {
            Ok(step) => {
                restorations = 0;
                step
            }
            Err(SqpStatus::Infeasible) => {
                // Gauss–Newton restoration first; the elastic QP once that has not reached a
                // feasible linearisation after a few steps (a fixed quadratic penalty can
                // stall where c = −λ/w).
                // A restoration step that left ‖c‖ nearly where the last one did has stalled.
                let penalty = settings.restoration_penalty > 0.0;
                if penalty
                    && restorations > 0
                    && residuals.feasibility > 0.9 * restoration_feasibility
                {
                    stalls += 1;
                    if stalls >= settings.restoration_stalls {
                        counters.stalled = true;
                        return finish(
                            SqpStatus::Infeasible,
                            z,
                            lambda,
                            nu,
                            f,
                            iteration,
                            residuals,
                            start,
                        );
                    }
                }
                restoration_feasibility = residuals.feasibility;
                let (workspace, weight) = if penalty {
                    (
                        &mut penalty_qp,
                        settings.restoration_penalty * norm_inf(&grad).max(1.0),
                    )
                } else {
                    (
                        &mut elastic_qp,
                        settings.elastic_weight * norm_inf(&grad).max(1.0),
                    )
                };
                match workspace.solve(&subproblem(weight), settings, &mut counters.qp_fallbacks) {
                    Ok(mut step) => {
                        if penalty && settings.restoration_keeps_multipliers {
                            step.lambda.copy_from_slice(&lambda);
                        }
                        restorations += 1;
                        step
                    }
                    Err(status) => {
                        return finish(status, z, lambda, nu, f, iteration, residuals, start);
                    }
                }
            }
            Err(status) => {
                return finish(status, z, lambda, nu, f, iteration, residuals, start);
            }
        };

        counters.qp_iterations += step.iterations;

        // Merit φ(z, λ) = f + λᵀc + ρ/2 ‖c‖², searched along (d, λ_qp − λ). Its slope is
        // gᵀd + λᵀJd + (λ_qp − λ)ᵀc + ρ cᵀJd, with Jd = −c except after an elastic step.
        let d = &step.d;
        let mut jd = vec![0.0; m];
        if step.elastic {
            for (&(row, col), v) in jac_pattern.iter().zip(&jac) {
                jd[row] += v * d[col];
            }
        } else {
            for (jd, c) in jd.iter_mut().zip(&c) {
                *jd = -c;
            }
        }
        let c_sq: f64 = c.iter().map(|v| v * v).sum();
        let c_jd = dot(&c, &jd);
        let slope_without_rho = dot(&grad, d)
            + dot(&lambda, &jd)
            + c.iter()
                .zip(&step.lambda)
                .zip(&lambda)
                .map(|((c, lq), l)| (lq - l) * c)
                .sum::<f64>();
        let curvature = hessian.quadratic_form(d).max(0.0);
        // The smallest ρ that makes (d, λ_qp − λ) a descent direction, doubled. ρ is halved
        // only when far more than needed, since a ρ kept at its largest past value makes the
        // merit all about feasibility and the steps tiny, while one that follows every
        // iteration's need oscillates and stalls the line search.
        let needed = if c_jd < 0.0 {
            2.0 * (slope_without_rho + 0.5 * curvature) / -c_jd
        } else {
            0.0
        };
        if needed > rho {
            rho = needed;
        } else if needed < 0.25 * rho {
            rho *= 0.5;
        }
        rho = rho.max(settings.merit_penalty_min * f.abs().max(1.0));
        let slope = slope_without_rho + rho * c_jd;
        let merit0 = f + dot(&lambda, &c) + 0.5 * rho * c_sq;

        let mut alpha = 1.0;
        // A step at rounding level (a start at the solution) cannot show a merit decrease.
        let negligible = norm_inf(d) <= 1e-12 * norm_inf(&z).max(1.0);
        let accepted = loop {
            let (trial_f, merit) = merit_along(
                nlp,
                &z,
                d,
                alpha,
                (&lower, &upper),
                (&lambda, &step.lambda),
                rho,
                (&mut trial_z, &mut trial_c),
            );
            if negligible
                || (merit.is_finite() && merit <= merit0 + settings.armijo * alpha * slope.min(0.0))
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
            Some((mut best_f, mut best_merit)) if alpha == 1.0 && radius >= 1.0 && !negligible => {
                let mut longer = 2.0;
                while longer <= settings.max_step_extension {
                    let (ext_f, ext_merit) = merit_along(
                        nlp,
                        &z,
                        d,
                        longer,
                        (&lower, &upper),
                        (&lambda, &step.lambda),
                        rho,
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
            return finish(
                SqpStatus::LineSearchFailure,
                z,
                lambda,
                nu,
                f,
                iteration + 1,
                residuals,
                start,
            );
        };

        tracing::trace!(
            iteration,
            qp_iterations = step.iterations,
            alpha,
            rho,
            exact,
            augmentation = hessian.rho,
            delta,
            radius,
            elastic = step.elastic,
            feasibility = residuals.feasibility,
            stationarity = residuals.stationarity,
            ratio = (merit0 - trial_merit) / (-alpha * slope),
            step = norm_inf(d),
            "sqp step"
        );
        let at_limit = (0..n).any(|i| {
            lower[i].is_finite()
                && upper[i].is_finite()
                && d[i].abs() >= 0.99 * radius * (upper[i] - lower[i])
        });
        if alpha == 1.0 && at_limit {
            radius *= 2.0;
        }
        std::mem::swap(&mut z, &mut trial_z);
        std::mem::swap(&mut c, &mut trial_c);
        f = trial_f;
        let multiplier_step = alpha.min(1.0);
        for (l, lq) in lambda.iter_mut().zip(&step.lambda) {
            *l += multiplier_step * (lq - *l);
        }
        for (v, vq) in nu.iter_mut().zip(&step.nu) {
            *v += multiplier_step * (vq - *v);
        }
        nlp.gradient(&z, &mut grad);
        nlp.jacobian_values(&z, &mut jac);
        residuals = kkt_residuals(
            &grad,
            &jac_pattern,
            &jac,
            &c,
            &lambda,
            &nu,
            &z,
            &lower,
            &upper,
        );
        if residuals.feasibility <= settings.tol_feasibility
            && residuals.stationarity <= settings.tol_stationarity
            && residuals.complementarity <= settings.tol_complementarity
        {
            return finish(
                SqpStatus::Converged,
                z,
                lambda,
                nu,
                f,
                iteration + 1,
                residuals,
                start,
            );
        }
    }
    finish(
        SqpStatus::IterationLimit,
        z,
        lambda,
        nu,
        f,
        settings.max_iterations,
        residuals,
        start,
    )
}

#[allow(clippy::too_many_arguments)]
fn finish(
    status: SqpStatus,
    z: Vec<f64>,
    lambda: Vec<f64>,
    bound_multipliers: Vec<f64>,
    objective: f64,
    iterations: usize,
    residuals: KktResiduals,
    start: Instant,
) -> SqpResult {
    SqpResult {
        status,
        z,
        lambda,
        bound_multipliers,
        objective,
        iterations,
        qp_iterations: 0,
        qp_fallbacks: 0,
        residuals,
        solve_ms: start.elapsed().as_secs_f64() * 1e3,
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(a, b)| a * b).sum()
}

fn norm_inf(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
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
