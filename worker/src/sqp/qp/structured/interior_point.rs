//! The QP's primal-dual interior point (Mehrotra's predictor-corrector), each iteration the
//! steps residuals → termination → barrier terms and factorisation → predictor and
//! corrector directions → step.

use super::kernels::dot;
use super::{Scales, StructuredQp, Work};
use crate::sqp::norm_inf;
use crate::sqp::qp::{QpError, QpMode, QpStep, Subproblem, penalty_multipliers};
use crate::sqp::settings::SqpSettings;

/// The primal residual must fall below `STALL_PROGRESS` times its value `STALL_WINDOW − 1`
/// iterations earlier, from iteration `STALL_START` on, or the QP counts as infeasible.
const STALL_WINDOW: usize = 4;
const STALL_PROGRESS: f64 = 0.5;
const STALL_START: usize = 6;
/// Fraction of the step to the boundary of the box and of the multipliers' orthant.
const STEP_FRACTION: f64 = 0.995;
/// Bound on the equality multipliers beyond which the iterates count as diverging.
const DIVERGED_MULTIPLIERS: f64 = 1e14;

/// How the iteration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum End {
    Converged,
    /// The primal residual stopped falling: the linearisation most likely misses the box.
    Stalled,
    /// The gap or the multipliers ran off to infinity.
    Diverged,
    /// Φ was not positive definite (the Hessian is not convex enough for the regularisation).
    NotDefinite,
    IterationLimit,
}

/// The residuals' summary at the current point (the vectors stay in [`Work`]).
struct Residuals {
    /// Σ slack · multiplier over the bounded sides.
    gap: f64,
    /// ‖Jx + c‖∞ (0 in penalty mode).
    primal: f64,
    objective: f64,
}

impl Residuals {
    fn converged(&self, w: &Work, tol: f64, scales: Scales) -> bool {
        self.primal <= tol * scales.c
            && norm_inf(&w.r_dual) <= tol * scales.q
            && self.gap <= tol * self.objective.abs().max(1.0)
    }
}

/// The primal residuals of the last [`STALL_WINDOW`] iterations.
struct StallWatch {
    history: [f64; STALL_WINDOW],
}

impl StallWatch {
    /// Each Newton step cuts the linear constraints' residual by its step length, so a
    /// residual that has stopped falling is a box that the linearisation misses. Not a
    /// proof: a feasible QP taken for infeasible costs the SQP a restoration step in place of
    /// a plain one, no more (docs/TUNING.md).
    fn stalled(&mut self, iteration: usize, primal: f64) -> bool {
        self.history[iteration % STALL_WINDOW] = primal;
        iteration >= STALL_START
            && primal > STALL_PROGRESS * self.history[(iteration + 1) % STALL_WINDOW]
    }
}

impl StructuredQp {
    /// The start: x at the SQP's current point (d = 0) where it lies well inside the box,
    /// y = 0, and bound multipliers that balance the gradient there, as far as a bounded side
    /// can: a start with unit multipliers against gradients in the hundreds takes steps of 1%
    /// for its first iterations.
    pub(super) fn cold_start(&mut self, qp: &Subproblem<'_>, q: &[f64]) {
        let (lo, hi) = (qp.lower, qp.upper);
        let w = &mut self.work;
        for i in 0..lo.len() {
            let margin = (0.25 * (hi[i] - lo[i])).min(1.0);
            w.x[i] = 0.0_f64.clamp(lo[i] + margin, hi[i] - margin);
        }
        self.multiply(qp);
        let w = &mut self.work;
        for &i in &w.lower_side {
            let i = i as usize;
            let g = w.hx[i] + q[i];
            w.z_lower[i] = if g > 0.0 || !hi[i].is_finite() {
                1.0 + g.max(0.0)
            } else {
                1.0
            };
        }
        for &i in &w.upper_side {
            let i = i as usize;
            let g = w.hx[i] + q[i];
            w.z_upper[i] = if g <= 0.0 || !lo[i].is_finite() {
                1.0 + (-g).max(0.0)
            } else {
                1.0
            };
        }
        w.y.fill(0.0);
    }

    /// The interior-point iterations from the cold start, until one of [`End`]'s.
    pub(super) fn iterate(
        &mut self,
        qp: &Subproblem<'_>,
        q: &[f64],
        scales: Scales,
        settings: &SqpSettings,
    ) -> End {
        let plain = self.mode == QpMode::Plain;
        let bounds = (self.work.lower_side.len() + self.work.upper_side.len()).max(1) as f64;
        let mut stall = StallWatch {
            history: [f64::INFINITY; STALL_WINDOW],
        };
        self.iterations = 0;
        while self.iterations < settings.qp_max_iterations as usize {
            let residuals = self.residuals(qp, q);
            if residuals.converged(&self.work, qp.tol, scales) {
                return End::Converged;
            }
            if !(residuals.gap.is_finite() && norm_inf(&self.work.y) < DIVERGED_MULTIPLIERS) {
                return End::Diverged;
            }
            if plain && stall.stalled(self.iterations, residuals.primal) {
                return End::Stalled;
            }
            self.iterations += 1;
            self.barrier_terms(qp);
            if !self.factor.factorise(&self.work.sigma) {
                return End::NotDefinite;
            }
            let mu = residuals.gap / bounds;
            let alpha = self.predictor_corrector(qp, residuals.gap, mu);
            self.take_step(alpha);
        }
        End::IterationLimit
    }

    /// `r_dual = Hx + q − z_l + z_u (+ Jᵀy)`, `r_primal = Jx + c` and the gap at the current
    /// point.
    fn residuals(&mut self, qp: &Subproblem<'_>, q: &[f64]) -> Residuals {
        let (lo, hi) = (qp.lower, qp.upper);
        self.multiply(qp);
        let w = &mut self.work;
        for (i, (r, q)) in w.r_dual.iter_mut().zip(q).enumerate() {
            *r = w.hx[i] + q - w.z_lower[i] + w.z_upper[i];
        }
        let mut gap = 0.0;
        for &i in &w.lower_side {
            let i = i as usize;
            gap += (w.x[i] - lo[i]) * w.z_lower[i];
        }
        for &i in &w.upper_side {
            let i = i as usize;
            gap += (hi[i] - w.x[i]) * w.z_upper[i];
        }
        if self.mode == QpMode::Plain {
            w.equality_residuals(&self.jacobian, qp.c, qp.jac);
        }
        Residuals {
            gap,
            primal: norm_inf(&w.r_primal),
            objective: 0.5 * dot(&w.x, &w.hx) + dot(q, &w.x),
        }
    }

    /// Σ = z_l/(x − l) + z_u/(u − x), the inverse slacks, and `rhs_y = −r_primal`.
    fn barrier_terms(&mut self, qp: &Subproblem<'_>) {
        let (lo, hi) = (qp.lower, qp.upper);
        let w = &mut self.work;
        w.sigma.fill(0.0);
        for &i in &w.lower_side {
            let i = i as usize;
            w.inv_lower[i] = 1.0 / (w.x[i] - lo[i]);
            w.sigma[i] += w.z_lower[i] * w.inv_lower[i];
        }
        for &i in &w.upper_side {
            let i = i as usize;
            w.inv_upper[i] = 1.0 / (hi[i] - w.x[i]);
            w.sigma[i] += w.z_upper[i] * w.inv_upper[i];
        }
        for i in 0..w.rhs_y.len() {
            w.rhs_y[i] = -w.r_primal[i];
        }
    }

    /// Predictor (centring target 0), then Mehrotra's corrector with the same factor: its
    /// target σμ from the predictor's progress and its second-order term. The corrector's
    /// largest step to the boundary.
    fn predictor_corrector(&mut self, qp: &Subproblem<'_>, gap: f64, mu: f64) -> f64 {
        let alpha = self.direction(qp, 0.0, false);
        let target = self.centring_target(qp, alpha, gap, mu);
        self.direction(qp, target, true)
    }

    /// The Newton direction towards complementarity `target` (with the predictor's
    /// second-order term for the `corrector`), and its largest step to the boundary.
    fn direction(&mut self, qp: &Subproblem<'_>, target: f64, corrector: bool) -> f64 {
        let (lo, hi) = (qp.lower, qp.upper);
        let w = &mut self.work;
        for i in 0..lo.len() {
            w.rhs_x[i] = -w.r_dual[i];
        }
        for &i in &w.lower_side {
            let i = i as usize;
            let second = if corrector {
                w.affine_dx[i] * w.affine_dz_lower[i]
            } else {
                0.0
            };
            w.comp_lower[i] = target - (w.x[i] - lo[i]) * w.z_lower[i] - second;
            w.rhs_x[i] += w.comp_lower[i] * w.inv_lower[i];
        }
        for &i in &w.upper_side {
            let i = i as usize;
            let second = if corrector {
                -w.affine_dx[i] * w.affine_dz_upper[i]
            } else {
                0.0
            };
            w.comp_upper[i] = target - (hi[i] - w.x[i]) * w.z_upper[i] - second;
            w.rhs_x[i] -= w.comp_upper[i] * w.inv_upper[i];
        }
        self.newton_solve(qp.jac, corrector);
        let w = &mut self.work;
        for &i in &w.lower_side {
            let i = i as usize;
            w.dz_lower[i] = (w.comp_lower[i] - w.z_lower[i] * w.dx[i]) * w.inv_lower[i];
        }
        for &i in &w.upper_side {
            let i = i as usize;
            w.dz_upper[i] = (w.comp_upper[i] + w.z_upper[i] * w.dx[i]) * w.inv_upper[i];
        }
        step_to_boundary(w, lo, hi)
    }

    /// Mehrotra's centring target σμ, σ = (gap after the predictor's step / gap)³; keeps the
    /// predictor's direction for the corrector's second-order term.
    fn centring_target(&mut self, qp: &Subproblem<'_>, alpha: f64, gap: f64, mu: f64) -> f64 {
        let (lo, hi) = (qp.lower, qp.upper);
        let w = &mut self.work;
        let mut gap_affine = 0.0;
        for &i in &w.lower_side {
            let i = i as usize;
            gap_affine +=
                (w.x[i] + alpha * w.dx[i] - lo[i]) * (w.z_lower[i] + alpha * w.dz_lower[i]);
        }
        for &i in &w.upper_side {
            let i = i as usize;
            gap_affine +=
                (hi[i] - w.x[i] - alpha * w.dx[i]) * (w.z_upper[i] + alpha * w.dz_upper[i]);
        }
        w.affine_dx.copy_from_slice(&w.dx);
        w.affine_dz_lower.copy_from_slice(&w.dz_lower);
        w.affine_dz_upper.copy_from_slice(&w.dz_upper);
        (gap_affine / gap).clamp(0.0, 1.0).powi(3) * mu
    }

    /// Move (x, z, y) a fraction of the way to the boundary along the corrector's direction.
    fn take_step(&mut self, alpha: f64) {
        let w = &mut self.work;
        let alpha = (STEP_FRACTION * alpha).min(1.0);
        for (x, dx) in w.x.iter_mut().zip(&w.dx) {
            *x += alpha * dx;
        }
        for &i in &w.lower_side {
            let i = i as usize;
            w.z_lower[i] += alpha * w.dz_lower[i];
        }
        for &i in &w.upper_side {
            let i = i as usize;
            w.z_upper[i] += alpha * w.dz_upper[i];
        }
        for (y, dy) in w.y.iter_mut().zip(&w.dy) {
            *y += alpha * dy;
        }
    }

    /// The step of a converged solve, and in plain mode the sides it holds for the next
    /// solve's hot start; a stalled solve is one the linearisation likely misses.
    pub(super) fn finish(&mut self, qp: &Subproblem<'_>, end: End) -> Result<QpStep, QpError> {
        tracing::trace!(?self.mode, self.iterations, ?end, "structured qp solve");
        self.active.clear();
        match end {
            End::Converged => {}
            End::Stalled => return Err(QpError::Stalled),
            End::Diverged | End::NotDefinite | End::IterationLimit => {
                return Err(QpError::Failed);
            }
        }
        let (lo, hi) = (qp.lower, qp.upper);
        let n = lo.len();
        let plain = self.mode == QpMode::Plain;
        let w = &self.work;
        if plain {
            // A side is held where its multiplier exceeds its slack.
            self.active.extend((0..n).map(|i| {
                if lo[i].is_finite() && w.z_lower[i] > w.x[i] - lo[i] {
                    -1
                } else if hi[i].is_finite() && w.z_upper[i] > hi[i] - w.x[i] {
                    1
                } else {
                    0
                }
            }));
        }
        let d = w.x.clone();
        let nu: Vec<f64> = (0..n).map(|i| w.z_upper[i] - w.z_lower[i]).collect();
        let lambda = if plain {
            w.y.clone()
        } else {
            penalty_multipliers(qp, &d)
        };
        Ok(QpStep {
            d,
            lambda,
            nu,
            elastic: !plain,
            iterations: self.iterations,
        })
    }
}

/// Largest step in (0, 1] along (dx, dz) that keeps the slacks and bound multipliers positive.
fn step_to_boundary(w: &Work, lo: &[f64], hi: &[f64]) -> f64 {
    let mut alpha: f64 = 1.0;
    let mut limit = |value: f64, change: f64| {
        if change < 0.0 {
            alpha = alpha.min(-value / change);
        }
    };
    for &i in &w.lower_side {
        let i = i as usize;
        limit(w.x[i] - lo[i], w.dx[i]);
        limit(w.z_lower[i], w.dz_lower[i]);
    }
    for &i in &w.upper_side {
        let i = i as usize;
        limit(hi[i] - w.x[i], -w.dx[i]);
        limit(w.z_upper[i], w.dz_upper[i]);
    }
    alpha
}
