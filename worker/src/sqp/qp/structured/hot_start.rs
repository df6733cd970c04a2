//! **Hot start.** In the SQP's end game consecutive QPs hold the same bounds, and a cold
//! interior point spends 5 to 10 factorisations finding them again. A plain solve that
//! converged leaves the sides it held (a multiplier above its slack); the next plain solve
//! first fixes those variables at their new bounds and solves the equality-constrained QP that
//! remains: one factorisation, with `1/ε` on the fixed variables' diagonal in place of Σ, and
//! Newton solves on the exact residuals. The point stands when every free variable lies in its
//! box and every fixed one's multiplier pushes against its bound, which makes it the QP's
//! solution; otherwise the interior point starts cold (docs/TUNING.md, issue 14, fourth pass).

use super::{Scales, StructuredQp};
use crate::sqp::norm_inf;
use crate::sqp::qp::{QpStep, Subproblem};

/// Regularisation of the bound rows a hot start fixes (ε of its Newton system, as δ for J's).
const FIXED_REGULARIZATION: f64 = 1e-8;
/// Newton solves a hot start may take before it gives way to the interior point, and the
/// relative residual it solves to: the interior point's last iterations overshoot its
/// tolerance, and a step that stops at the tolerance leaves a component along a flat
/// direction that the SQP cannot converge past.
const HOT_START_SOLVES: usize = 5;
const HOT_START_TOL: f64 = 1e-11;

impl StructuredQp {
    /// The QP solved on the sides the last plain solve held, as an equality-constrained QP:
    /// those variables fixed at their (new) bounds, one factorisation, and Newton solves on
    /// the exact residuals until they meet the tolerance. It stands when the free variables
    /// lie inside their box and the fixed ones' multipliers push against their bounds; `None`
    /// sends the QP to the interior point. In the end game consecutive QPs hold the same
    /// bounds, and a cold interior point takes 5 to 10 factorisations to find them again.
    pub(super) fn hot_start(
        &mut self,
        qp: &Subproblem<'_>,
        q: &[f64],
        scales: Scales,
    ) -> Option<QpStep> {
        let (lo, hi) = (qp.lower, qp.upper);
        let n = lo.len();
        let w = &mut self.work;
        w.sigma.fill(0.0);
        w.x.fill(0.0);
        for (i, &side) in self.active.iter().enumerate() {
            let bound = match side {
                -1 => lo[i],
                1 => hi[i],
                _ => continue,
            };
            if !bound.is_finite() {
                return None;
            }
            w.sigma[i] = 1.0 / FIXED_REGULARIZATION;
            w.x[i] = bound;
        }
        if !self.factor.factorise(&self.work.sigma) {
            return None;
        }
        let w = &mut self.work;
        w.y.fill(0.0);
        w.fixed_nu.fill(0.0);
        for solves in 1..=HOT_START_SOLVES {
            self.multiply(qp);
            let w = &mut self.work;
            for (((r, hx), q), nu) in w.r_dual.iter_mut().zip(&w.hx).zip(q).zip(&w.fixed_nu) {
                *r = hx + q + nu;
            }
            w.equality_residuals(&self.jacobian, qp.c, qp.jac);
            // rhs_x = −r_dual − (x − bound)/ε on the fixed sides.
            let mut fixed_residual: f64 = 0.0;
            for i in 0..n {
                w.fixed_gap[i] = match self.active[i] {
                    -1 => w.x[i] - lo[i],
                    1 => w.x[i] - hi[i],
                    _ => 0.0,
                };
                fixed_residual = fixed_residual.max(w.fixed_gap[i].abs());
                w.rhs_x[i] = -w.r_dual[i] - w.fixed_gap[i] * w.sigma[i];
            }
            let tol = qp.tol.min(HOT_START_TOL);
            if norm_inf(&w.r_primal) <= tol * scales.c
                && norm_inf(&w.r_dual) <= tol * scales.q
                && fixed_residual <= tol * scales.c
            {
                return self.hot_step(qp, solves - 1);
            }
            for i in 0..w.rhs_y.len() {
                w.rhs_y[i] = -w.r_primal[i];
            }
            self.newton_solve(qp.jac, true);
            let w = &mut self.work;
            for i in 0..n {
                w.x[i] += w.dx[i];
                if self.active[i] != 0 {
                    w.fixed_nu[i] += (w.dx[i] + w.fixed_gap[i]) * w.sigma[i];
                }
            }
            for (y, dy) in w.y.iter_mut().zip(&w.dy) {
                *y += dy;
            }
        }
        None
    }

    /// The hot start's point as a step, if it is the QP's solution: free variables inside
    /// their box, fixed ones' multipliers pushing against their bounds. The sign is strict: a
    /// bound held against its multiplier, however slightly, is one the QP's minimiser leaves,
    /// and its step is no descent direction for the SQP's merit.
    fn hot_step(&mut self, qp: &Subproblem<'_>, solves: usize) -> Option<QpStep> {
        let (lo, hi) = (qp.lower, qp.upper);
        let w = &mut self.work;
        for (i, &side) in self.active.iter().enumerate() {
            let fits = match side {
                -1 => w.fixed_nu[i] <= 0.0,
                1 => w.fixed_nu[i] >= 0.0,
                _ => lo[i] <= w.x[i] && w.x[i] <= hi[i],
            };
            if !fits {
                return None;
            }
            match side {
                -1 => w.x[i] = lo[i],
                1 => w.x[i] = hi[i],
                _ => {}
            }
        }
        self.iterations = solves.max(1);
        self.hot = true;
        tracing::trace!(solves, "structured qp hot start");
        Some(QpStep {
            d: w.x.clone(),
            lambda: w.y.clone(),
            nu: w.fixed_nu.clone(),
            elastic: false,
            iterations: self.iterations,
        })
    }
}
