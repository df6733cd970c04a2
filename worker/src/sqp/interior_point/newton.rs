//! The interior point's Newton systems on the structured backend's stage factorisation:
//! inertia correction, the regularised solve, and least-squares multipliers.

use crate::sqp::hessian::Hessian;
use crate::sqp::qp::structured::kkt::{ReducedKkt, Reload};
use crate::sqp::workspace::{self, StructureKey};
use crate::sqp::{Nlp, norm_inf};

/// Inertia correction (IPOPT's δ_w): the first δ_w, its growth while the factorisation fails
/// (the first time it is needed, later), its decay from the last iteration's, and limits.
const DELTA_W_FIRST: f64 = 1e-4;
const DELTA_W_GROWTH_FIRST: f64 = 100.0;
const DELTA_W_GROWTH: f64 = 8.0;
const DELTA_W_DECAY: f64 = 1.0 / 3.0;
const DELTA_W_MIN: f64 = 1e-20;
const DELTA_W_MAX: f64 = 1e40;
/// Least-squares multipliers larger than this are dropped for zeros.
const MULTIPLIER_INIT_MAX: f64 = 1e3;

/// `[W + Σ + δ_w I, Jᵀ; J, 0]` of the current iterate, factorised as its regularisation
/// `[W + Σ + δ_w I, Jᵀ; J, −δ_c I]`.
pub(in crate::sqp) struct NewtonSystem {
    kkt: ReducedKkt,
    hessian: Hessian,
    blocks: Vec<Vec<f64>>,
    pattern: Vec<(usize, usize)>,
    sigma: Vec<f64>,
    /// δ_w of the last iteration that needed one; 0 while none has.
    delta_w_last: f64,
    pub(super) factorisations: usize,
}

impl NewtonSystem {
    /// The system of the structure `key`, the one the thread's workspace keeps if it has that
    /// structure; `None` when the problem lacks the stage structure.
    pub(super) fn check_out(key: &StructureKey) -> Option<Self> {
        match workspace::check_out_newton(key) {
            Some(mut system) => {
                system.delta_w_last = 0.0;
                system.factorisations = 0;
                Some(system)
            }
            None => Self::new(key),
        }
    }

    /// Leave the system to the thread's next solve of the structure `key`.
    pub(super) fn check_in(self, key: StructureKey) {
        workspace::check_in_newton(key, self);
    }

    fn new(key: &StructureKey) -> Option<Self> {
        let n = key.n;
        let hessian = Hessian::new(n, &key.layout, &key.jac_pattern);
        let kkt = ReducedKkt::new(n, &hessian, &key.jac_pattern)?;
        let blocks = key
            .layout
            .blocks
            .iter()
            .map(|b| vec![0.0; b.len() * b.len()])
            .collect();
        Some(Self {
            kkt,
            hessian,
            blocks,
            pattern: key.jac_pattern.clone(),
            sigma: vec![0.0; n],
            delta_w_last: 0.0,
            factorisations: 0,
        })
    }

    pub(super) fn pattern(&self) -> &[(usize, usize)] {
        &self.pattern
    }

    /// Factorise at `z` with multipliers `y` and barrier term `sigma`, δ_w raised until the
    /// inertia is right; the δ_w used, or `None` when no δ_w up to its limit gives it.
    pub(super) fn factorise(
        &mut self,
        nlp: &dyn Nlp,
        z: &[f64],
        y: &[f64],
        jac: &[f64],
        sigma: &[f64],
    ) -> Option<f64> {
        nlp.hessian_values(z, 1.0, y, &mut self.blocks);
        self.sigma.copy_from_slice(sigma);
        let mut delta_w = 0.0;
        self.hessian.assemble(&self.blocks, jac, 0.0, delta_w);
        let mut factorised = self
            .kkt
            .factorise(&self.hessian, jac, &self.sigma, Reload::All);
        self.factorisations += 1;
        while !factorised {
            delta_w = self.next_delta_w(delta_w);
            if delta_w > DELTA_W_MAX {
                return None;
            }
            // Only the diagonal moves with δ_w: the Hessian and Φ keep everything else.
            self.hessian.reassemble_diagonal(delta_w);
            factorised = self
                .kkt
                .factorise(&self.hessian, jac, &self.sigma, Reload::Diagonal);
            self.factorisations += 1;
        }
        if delta_w > 0.0 {
            self.delta_w_last = delta_w;
        }
        Some(delta_w)
    }

    /// The δ_w to try after `delta_w` failed: IPOPT's first value, or a third of the last
    /// iteration's, then growth while it fails (faster the first time one is needed).
    fn next_delta_w(&self, delta_w: f64) -> f64 {
        if delta_w > 0.0 {
            delta_w
                * if self.delta_w_last == 0.0 {
                    DELTA_W_GROWTH_FIRST
                } else {
                    DELTA_W_GROWTH
                }
        } else if self.delta_w_last == 0.0 {
            DELTA_W_FIRST
        } else {
            (DELTA_W_DECAY * self.delta_w_last).max(DELTA_W_MIN)
        }
    }

    /// Solve the last factorised system for `(rhs_x, rhs_y)`: the regularised system's
    /// solution, whose error against the exact one is δ_c times the multipliers' step (and
    /// rounding that 1/δ_c amplifies). The interior point takes these steps as they are:
    /// refined against the exact system (up to three passes, to 1e-12 of the right-hand
    /// side), every registered problem took the same iterations to the same optima, and the
    /// refinement was a fifth of the quadcopter's instructions (docs/TUNING.md, issue 26).
    pub(super) fn solve(
        &mut self,
        jac: &[f64],
        rhs: (&[f64], &[f64]),
        dx: &mut [f64],
        dy: &mut [f64],
    ) {
        self.kkt.solve(jac, rhs, dx, dy);
    }

    /// Least-squares multipliers of c(z) = 0 at the gradient `grad` and the bound
    /// multipliers: `[I, Jᵀ; J, 0] (w, y) = (z_l − z_u − ∇f, 0)`; zeros when they come out
    /// larger than [`MULTIPLIER_INIT_MAX`].
    pub(super) fn least_squares_multipliers(
        &mut self,
        jac: &[f64],
        grad: &[f64],
        (z_lower, z_upper): (&[f64], &[f64]),
        y: &mut [f64],
    ) {
        let n = grad.len();
        self.hessian.values.fill(0.0);
        y.fill(0.0);
        let ones = vec![1.0; n];
        self.factorisations += 1;
        if !self.kkt.factorise(&self.hessian, jac, &ones, Reload::All) {
            return;
        }
        let rhs: Vec<f64> = (0..n).map(|i| z_lower[i] - z_upper[i] - grad[i]).collect();
        let (mut w, mut estimate) = (vec![0.0; n], vec![0.0; y.len()]);
        let zeros = vec![0.0; y.len()];
        self.kkt.solve(jac, (&rhs, &zeros), &mut w, &mut estimate);
        if norm_inf(&estimate) <= MULTIPLIER_INIT_MAX && estimate.iter().all(|v| v.is_finite()) {
            y.copy_from_slice(&estimate);
        }
    }
}
