//! The structured QP backend: a primal-dual interior point whose Newton systems are solved by
//! a block-tridiagonal-arrow Cholesky factorisation.
//!
//! The subproblem is `min ½dᵀHd + qᵀd` subject to `J d + c = 0` (plain mode; in penalty mode
//! there are no equality rows and `½w‖Jd + c‖²` joins the objective) and `l ≤ d ≤ u`. Only
//! simple bounds are inequalities, so the interior point keeps `d` strictly inside the box and
//! the bound slacks are `d − l` and `u − d` themselves.
//!
//! Each Newton system `[H + Σ, Jᵀ; J, 0]` is regularised to `[H + Σ + εI, Jᵀ; J, −δI]` and
//! reduced ([`kkt`]), as PIQP's multistage backend does, to the positive definite `Φ = H + Σ +
//! εI + JᵀJ/δ`. Φ has the sparsity of the SQP's Hessian, which already holds every JᵀJ pair
//! (the ρJᵀJ augmentation). With the variables grouped into the Hessian layout's private
//! blocks (the grid points) and the variables shared between blocks (the final time) as a
//! border, Φ is block tridiagonal with an arrow ([`layout`]): the collocation rows of an
//! interval couple its three points, so blocks pair up into stages (midpoint, end point)
//! that touch only their neighbours. [`factor::StageFactor`] factorises it stage by stage
//! with the dense [`kernels`]; the NLP's interior point uses the same factorisation.
//!
//! One file per concern: [`layout`] (stages and border), [`kernels`] (dense blocks),
//! [`factor`] (Φ's factorisation and solve), [`kkt`] (the reduction), [`interior_point`]
//! (the QP's iteration), [`hot_start`] (the end game's shortcut).
//!
//! Storage and work vectors are sized when the backend is built; an interior-point
//! iteration allocates nothing.

pub(in crate::sqp) mod factor;
mod hot_start;
mod interior_point;
mod kernels;
pub(in crate::sqp) mod kkt;
mod layout;

use super::{QpError, QpMode, QpSolver, QpStep, Subproblem};
use crate::sqp::hessian::Hessian;
use crate::sqp::settings::SqpSettings;
use factor::StageFactor;
use kkt::{DUAL_REGULARIZATION, JacobianIndex};

/// The structured interior point of one problem size and QP mode.
pub(in crate::sqp) struct StructuredQp {
    mode: QpMode,
    factor: StageFactor,
    jacobian: JacobianIndex,
    work: Work,
    /// The sides held by the last plain solve: −1 at the lower bound, +1 at the upper, 0 free;
    /// empty when there is no guess.
    active: Vec<i8>,
    /// Interior-point iterations of the last solve (a hot start counts its Newton solves).
    pub(super) iterations: usize,
    /// Whether the last solve was a hot start.
    pub(super) hot: bool,
}

/// Vectors of one subproblem solve, in the problem's variable order.
struct Work {
    /// The linear term of the mode's objective.
    q: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    z_lower: Vec<f64>,
    z_upper: Vec<f64>,
    sigma: Vec<f64>,
    r_dual: Vec<f64>,
    r_primal: Vec<f64>,
    dx: Vec<f64>,
    dy: Vec<f64>,
    dz_lower: Vec<f64>,
    dz_upper: Vec<f64>,
    rhs_x: Vec<f64>,
    rhs_y: Vec<f64>,
    hx: Vec<f64>,
    jx: Vec<f64>,
    /// Complementarity right-hand sides of the current pass, and the predictor's step.
    comp_lower: Vec<f64>,
    comp_upper: Vec<f64>,
    affine_dx: Vec<f64>,
    affine_dz_lower: Vec<f64>,
    affine_dz_upper: Vec<f64>,
    /// 1/(x − l) and 1/(u − x) at the current point (0 on an unbounded side): each is used
    /// five times an iteration.
    inv_lower: Vec<f64>,
    inv_upper: Vec<f64>,
    /// `Jᵀ rhs_y / δ`, shared by the predictor's and the corrector's Newton solve.
    dual_push: Vec<f64>,
    /// The variables with a finite lower (upper) bound in this solve: the complementarity
    /// terms run over these only, as the transcription bounds fewer than half its variables.
    lower_side: Vec<u32>,
    upper_side: Vec<u32>,
    /// A hot start's multipliers of the bounds it fixes (z_upper − z_lower, 0 where free).
    fixed_nu: Vec<f64>,
    /// A hot start's x − bound on the sides it fixes (0 where free).
    fixed_gap: Vec<f64>,
}

impl Work {
    /// `m` equality rows (none in penalty mode) of a Jacobian with `rows` rows.
    fn new(n: usize, m: usize, rows: usize) -> Self {
        let v = |len| vec![0.0; len];
        Self {
            q: v(n),
            x: v(n),
            y: v(m),
            z_lower: v(n),
            z_upper: v(n),
            sigma: v(n),
            r_dual: v(n),
            r_primal: v(m),
            dx: v(n),
            dy: v(m),
            dz_lower: v(n),
            dz_upper: v(n),
            rhs_x: v(n),
            rhs_y: v(m),
            hx: v(n),
            jx: v(rows),
            comp_lower: v(n),
            comp_upper: v(n),
            affine_dx: v(n),
            affine_dz_lower: v(n),
            affine_dz_upper: v(n),
            inv_lower: v(n),
            inv_upper: v(n),
            dual_push: v(n),
            lower_side: Vec::with_capacity(n),
            upper_side: Vec::with_capacity(n),
            fixed_nu: v(n),
            fixed_gap: v(n),
        }
    }

    /// `r_primal = Jx + c` (from `jx`), `r_dual += Jᵀy`, and `dual_push = Jᵀ rhs_y / δ` for
    /// the Newton systems' `rhs_y = −r_primal`: one pass over the pattern for both products.
    fn equality_residuals(&mut self, jacobian: &JacobianIndex, c: &[f64], jac: &[f64]) {
        for ((r, jx), c) in self.r_primal.iter_mut().zip(&self.jx).zip(c) {
            *r = jx + c;
        }
        self.dual_push.fill(0.0);
        for ((&row, &col), v) in jacobian.rows.iter().zip(&jacobian.cols).zip(jac) {
            let (row, col) = (row as usize, col as usize);
            self.r_dual[col] += v * self.y[row];
            self.dual_push[col] -= v * self.r_primal[row] * (1.0 / DUAL_REGULARIZATION);
        }
    }
}

impl StructuredQp {
    /// `None` when the problem's structure does not fit (see [`StageFactor::new`]); clarabel
    /// then solves its QPs.
    pub(in crate::sqp) fn new(n: usize, m: usize, hessian: &Hessian, mode: QpMode) -> Option<Self> {
        debug_assert!(mode != QpMode::Elastic, "elastic QPs are clarabel's");
        let factor = StageFactor::new(n, hessian)?;
        tracing::debug!(?mode, "structured qp");
        Some(Self {
            mode,
            factor,
            jacobian: JacobianIndex::default(),
            work: Work::new(n, if mode == QpMode::Plain { m } else { 0 }, m),
            active: Vec::new(),
            iterations: 0,
            hot: false,
        })
    }

    /// Whether the Hessian alone is positive definite, by the stage factorisation (far cheaper
    /// than a profile Cholesky over the arrow).
    pub(super) fn is_positive_definite(&mut self, hessian: &Hessian) -> bool {
        self.factor.scatter(hessian);
        self.work.sigma.fill(0.0);
        self.factor.factorise(&self.work.sigma)
    }

    /// `hx = H x` with H the mode's Hessian (the penalty's wJᵀJ included), `jx = J x`.
    fn multiply(&mut self, qp: &Subproblem<'_>) {
        let (w, jacobian) = (&mut self.work, &self.jacobian);
        let x = &w.x;
        w.hx.fill(0.0);
        qp.hessian.multiply(x, &mut w.hx);
        w.jx.fill(0.0);
        for ((&r, &c), v) in jacobian.rows.iter().zip(&jacobian.cols).zip(qp.jac) {
            w.jx[r as usize] += v * x[c as usize];
        }
        if self.mode == QpMode::Penalty {
            for ((&r, &c), v) in jacobian.rows.iter().zip(&jacobian.cols).zip(qp.jac) {
                w.hx[c as usize] += qp.weight * v * w.jx[r as usize];
            }
        }
    }

    /// Solve the regularised Newton system `[H + Σ + εI, Jᵀ; J, −δI] (dx, dy) = (rhs_x,
    /// rhs_y)` through Φ. No iterative refinement: the regularisation only perturbs the
    /// direction, while every iterate's residuals are the exact ones, so the QP's solution is
    /// unperturbed (refinement changed no iteration count; docs/TUNING.md).
    ///
    /// `dual_push` must hold `Jᵀ rhs_y / δ`; `dy` is computed only `with_dy` (the predictor's
    /// is never used).
    fn newton_solve(&mut self, jac: &[f64], with_dy: bool) {
        let plain = self.mode == QpMode::Plain;
        let w = &mut self.work;
        let push = plain.then_some(&w.dual_push[..]);
        self.factor.solve(&w.rhs_x, push, &mut w.dx);
        if plain && with_dy {
            self.jacobian.recover_dy(jac, &w.rhs_y, &w.dx, &mut w.dy);
        }
    }

    /// The finite sides of the step box and, on the first solve, the Jacobian's indices.
    fn prepare(&mut self, qp: &Subproblem<'_>) {
        self.jacobian.index(qp.jac_pattern);
        debug_assert!(
            self.jacobian.holds(qp.jac_pattern),
            "one structured solver serves one Jacobian pattern"
        );
        let w = &mut self.work;
        w.lower_side.clear();
        w.upper_side.clear();
        for i in 0..qp.lower.len() {
            if qp.lower[i].is_finite() {
                w.lower_side.push(i as u32);
            }
            if qp.upper[i].is_finite() {
                w.upper_side.push(i as u32);
            }
        }
        // Zero on the unbounded sides for the whole solve.
        for v in [
            &mut w.z_lower,
            &mut w.z_upper,
            &mut w.inv_lower,
            &mut w.inv_upper,
            &mut w.dz_lower,
            &mut w.dz_upper,
            &mut w.comp_lower,
            &mut w.comp_upper,
            &mut w.affine_dz_lower,
            &mut w.affine_dz_upper,
        ] {
            v.fill(0.0);
        }
    }

    /// Φ's base (the Hessian and the mode's JᵀJ) and the mode's linear term: q, plus wJᵀc in
    /// penalty mode. The linear term is taken out of the work vectors for the solve.
    fn load_objective(&mut self, qp: &Subproblem<'_>) -> Vec<f64> {
        let plain = self.mode == QpMode::Plain;
        let jtj_weight = if plain {
            1.0 / DUAL_REGULARIZATION
        } else {
            qp.weight
        };
        self.factor.load_base(qp.hessian, qp.jac, jtj_weight);
        let mut q = std::mem::take(&mut self.work.q);
        q.copy_from_slice(qp.q);
        if !plain {
            for (&(r, c), v) in qp.jac_pattern.iter().zip(qp.jac) {
                q[c] += qp.weight * v * qp.c[r];
            }
        }
        q
    }
}

/// The scales of the QP's convergence test: of the linear term and of the constraints.
#[derive(Clone, Copy)]
struct Scales {
    q: f64,
    c: f64,
}

impl QpSolver for StructuredQp {
    /// The hot start where the last plain solve left its active sides, else the interior
    /// point from a cold start; then the step and, in plain mode, the sides it holds.
    fn solve(&mut self, qp: &Subproblem<'_>, settings: &SqpSettings) -> Result<QpStep, QpError> {
        self.hot = false;
        let (lo, hi) = (qp.lower, qp.upper);
        if (0..lo.len()).any(|i| lo[i] >= hi[i] || lo[i].is_nan() || hi[i].is_nan()) {
            return Err(QpError::Failed);
        }
        self.prepare(qp);
        let q = self.load_objective(qp);
        let scales = Scales {
            q: crate::sqp::norm_inf(&q).max(1.0),
            c: crate::sqp::norm_inf(qp.c).max(1.0),
        };
        if self.mode == QpMode::Plain
            && self.active.len() == lo.len()
            && let Some(step) = self.hot_start(qp, &q, scales)
        {
            self.work.q = q;
            return Ok(step);
        }
        self.cold_start(qp, &q);
        let end = self.iterate(qp, &q, scales, settings);
        self.work.q = q;
        self.finish(qp, end)
    }
}
