//! The reduction of an interior point's regularised Newton system
//! `[H + Σ + εI, Jᵀ; J, −δI] (dx, dy) = (rhs_x, rhs_y)` to Φ = H + Σ + εI + JᵀJ/δ, as PIQP's
//! multistage backend does: `dx = Φ⁻¹ (rhs_x + Jᵀ rhs_y / δ)` ([`StageFactor::solve`] with
//! the push of [`JacobianIndex::push`]), then `dy = (J dx − rhs_y) / δ`
//! ([`JacobianIndex::recover_dy`]).
//!
//! [`StageFactor::solve`]: super::factor::StageFactor::solve

use super::factor::StageFactor;
use crate::sqp::hessian::Hessian;

/// Dual regularisation δ of the Newton systems: Φ carries JᵀJ/δ.
pub(in crate::sqp) const DUAL_REGULARIZATION: f64 = 1e-8;

/// The Jacobian's pattern as rows and columns, in u32: the interior points' products with J
/// and Jᵀ are bound by their index loads.
#[derive(Default)]
pub(in crate::sqp) struct JacobianIndex {
    pub(super) rows: Vec<u32>,
    pub(super) cols: Vec<u32>,
}

impl JacobianIndex {
    /// Index `pattern`, unless this index already holds a pattern of its length (one solver
    /// serves one pattern).
    pub(in crate::sqp) fn index(&mut self, pattern: &[(usize, usize)]) {
        if self.rows.len() != pattern.len() {
            self.rows = pattern.iter().map(|&(r, _)| r as u32).collect();
            self.cols = pattern.iter().map(|&(_, c)| c as u32).collect();
        }
    }

    /// Whether this index holds `pattern`.
    pub(super) fn holds(&self, pattern: &[(usize, usize)]) -> bool {
        pattern
            .iter()
            .zip(self.rows.iter().zip(&self.cols))
            .all(|(&(r, c), (&r32, &c32))| r == r32 as usize && c == c32 as usize)
    }

    /// `push = Jᵀ rhs_y / δ`, the equality rows' share of the reduced right-hand side.
    pub(in crate::sqp) fn push(&self, jac: &[f64], rhs_y: &[f64], push: &mut [f64]) {
        push.fill(0.0);
        for ((&row, &col), v) in self.rows.iter().zip(&self.cols).zip(jac) {
            push[col as usize] += v * rhs_y[row as usize] * (1.0 / DUAL_REGULARIZATION);
        }
    }

    /// The multipliers' step of the reduced system, `dy = (J dx − rhs_y) / δ`.
    pub(in crate::sqp) fn recover_dy(
        &self,
        jac: &[f64],
        rhs_y: &[f64],
        dx: &[f64],
        dy: &mut [f64],
    ) {
        dy.iter_mut().zip(rhs_y).for_each(|(y, r)| *y = -r);
        for ((&r, &c), v) in self.rows.iter().zip(&self.cols).zip(jac) {
            dy[r as usize] += v * dx[c as usize];
        }
        dy.iter_mut().for_each(|y| *y *= 1.0 / DUAL_REGULARIZATION);
    }
}

/// What a factorisation of [`ReducedKkt`] reloads from the Hessian and the Jacobian.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(in crate::sqp) enum Reload {
    /// Everything: a new Hessian or Jacobian.
    All,
    /// Φ's diagonal alone, after an inertia correction changed only the Hessian's
    /// ([`Hessian::reassemble_diagonal`]); the rest of Φ is kept from the last load.
    Diagonal,
}

/// The reduced system of a Newton system with equality rows: Φ's factor, the Jacobian's
/// index and the push's vector. The NLP's interior point solves its systems with it; the QP's
/// fuses the push into its residuals and uses the parts.
pub(in crate::sqp) struct ReducedKkt {
    factor: StageFactor,
    jacobian: JacobianIndex,
    push: Vec<f64>,
}

impl ReducedKkt {
    /// `None` when the Hessian's pattern lacks the stage structure.
    pub(in crate::sqp) fn new(
        n: usize,
        hessian: &Hessian,
        jac_pattern: &[(usize, usize)],
    ) -> Option<Self> {
        let factor = StageFactor::new(n, hessian)?;
        let mut jacobian = JacobianIndex::default();
        jacobian.index(jac_pattern);
        Some(Self {
            factor,
            jacobian,
            push: vec![0.0; n],
        })
    }

    /// Φ = H + JᵀJ/δ + diag(σ + ε), factorised; false when not positive definite, which is
    /// when the system's inertia is not (n, m, 0): Φ is the Schur complement of its −δI block.
    /// `reload` says what changed in the Hessian since the last load.
    pub(in crate::sqp) fn factorise(
        &mut self,
        hessian: &Hessian,
        jac: &[f64],
        sigma: &[f64],
        reload: Reload,
    ) -> bool {
        let weight = 1.0 / DUAL_REGULARIZATION;
        match reload {
            Reload::All => self.factor.load_base(hessian, jac, weight),
            Reload::Diagonal => self.factor.reload_diagonal(hessian, jac, weight),
        }
        self.factor.factorise(sigma)
    }

    /// `(dx, dy)` of the last factorised system for `(rhs_x, rhs_y)`.
    pub(in crate::sqp) fn solve(
        &mut self,
        jac: &[f64],
        (rhs_x, rhs_y): (&[f64], &[f64]),
        dx: &mut [f64],
        dy: &mut [f64],
    ) {
        self.jacobian.push(jac, rhs_y, &mut self.push);
        self.factor.solve(rhs_x, Some(&self.push), dx);
        self.jacobian.recover_dy(jac, rhs_y, dx, dy);
    }
}
