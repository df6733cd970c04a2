//! Two methods for the sparse NLP `min f(z) s.t. c(z) = 0, l ≤ z ≤ u`: an interior point on
//! the NLP itself ([`interior_point`], IPOPT's method, the first try of every solve) and an
//! SQP ([`solve`], the fallback and its retry ladder). Both factorise the problem's stage
//! structure with the same code (`qp::structured`).
//!
//! Nothing here knows about quadcopters: a problem implements [`Nlp`].
//!
//! The SQP:
//! * Exact second derivatives, given as a sum of small dense blocks ([`HessianLayout`]).
//!   Each block is made positive definite on its own (eigenvalue projection or mirroring,
//!   as acados does); a sum of positive definite blocks is positive definite, so every QP
//!   is convex, and variables shared by several blocks (a free final
//!   time, say) keep their cross curvature.
//! * Infeasible linearisations (a poor first guess under the trust region) are answered by a
//!   Gauss–Newton restoration QP, with the elastic QP as the fallback.
//! * Globalisation by an augmented-Lagrangian merit function searched jointly in the
//!   primal and multiplier steps (as SNOPT does); being smooth, it does not reject the
//!   full Newton steps near a solution that an ℓ1 merit can (the Maratos effect).
//! * QPs go to a backend chosen in [`SqpSettings::qp_backend`] (`qp`): by default an interior
//!   point that factorises stage by stage, with clarabel as the general fallback. Their
//!   sparsity never changes, so each backend is built once per structure and thread (a solve
//!   takes over the previous solve's when its structure is the same) and only values change.
//!   QP tolerances tighten with the KKT residual: rough early, exact at the end.
//!
//! Layout, as Clarabel's solver: `settings`, `hessian` (assembly, inertia correction,
//! convexification), `qp` (the backends; `qp::structured` one file per concern, its
//! `factor::StageFactor` shared with the interior point), `merit` (merit function), `solver`
//! (the main loop, one method per step), `workspace` (what solves keep per thread).
//! * Termination on scaled KKT residuals ([`SqpSettings`] documents the tolerances).

#[cfg(test)]
mod derivative_check;
mod hessian;
pub mod interior_point;
mod merit;
mod qp;
mod settings;
mod solver;
mod workspace;

#[cfg(test)]
pub(crate) use derivative_check::assert_derivatives;
pub use hessian::convexify;
pub use interior_point::{Declined, InteriorPointSettings};
pub use settings::{Convexification, QpBackend, SqpSettings, SqpSettingsBuilder};
pub use solver::{solve, solve_warm};

use serde::{Deserialize, Serialize};

pub(in crate::sqp) fn norm_inf(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

pub(in crate::sqp) fn norm_1(v: &[f64]) -> f64 {
    v.iter().map(|x| x.abs()).sum()
}

/// A smooth nonlinear program with simple bounds and equality constraints.
pub trait Nlp {
    /// Number of variables n.
    fn num_variables(&self) -> usize;
    /// Number of equality constraints m.
    fn num_constraints(&self) -> usize;
    /// Simple bounds; ±∞ where a variable is free on that side.
    fn bounds(&self, lower: &mut [f64], upper: &mut [f64]);
    fn objective(&self, z: &[f64]) -> f64;
    fn gradient(&self, z: &[f64], grad: &mut [f64]);
    fn constraints(&self, z: &[f64], c: &mut [f64]);
    /// Structural nonzeros `(row, column)` of ∂c/∂z; fixed, without duplicates.
    fn jacobian_pattern(&self) -> Vec<(usize, usize)>;
    /// Values of ∂c/∂z in the order of [`Nlp::jacobian_pattern`].
    fn jacobian_values(&self, z: &[f64], values: &mut [f64]);
    /// How the Hessian of the Lagrangian splits into dense blocks.
    fn hessian_layout(&self) -> HessianLayout;
    /// `∇²(σ f + λᵀ c)` as the blocks of [`Nlp::hessian_layout`]; `blocks[k]` is the full
    /// (symmetric, row-major) square of block `k`. The Hessian is the sum of the blocks.
    fn hessian_values(&self, z: &[f64], sigma: f64, lambda: &[f64], blocks: &mut [Vec<f64>]);
}

/// The Lagrangian Hessian as `Σ_k E_kᵀ B_k E_k`: block `k` is dense over the variables
/// `blocks[k]`. Blocks may share variables; their contributions add.
///
/// `nonzeros`, when given, lists for each block the local entries `(r, s)`, `r ≤ s`, that
/// may be nonzero; the others must stay exactly zero. The solver closes the list under
/// convexification (each connected private part becomes dense, with its rows to the shared
/// variables), so it only has to name what the problem itself fills. `None`: dense blocks.
/// Fewer structural entries make clarabel's P, and so every interior-point iteration, cheaper.
#[derive(Debug, Clone, PartialEq)]
pub struct HessianLayout {
    pub blocks: Vec<Vec<usize>>,
    pub nonzeros: Option<Vec<Vec<(usize, usize)>>>,
}

impl HessianLayout {
    /// Dense blocks over these variables.
    pub fn dense(blocks: Vec<Vec<usize>>) -> Self {
        Self {
            blocks,
            nonzeros: None,
        }
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SqpStatus {
    Converged,
    IterationLimit,
    /// The linearised constraints had no solution within the bounds.
    Infeasible,
    /// A QP, or the interior point's Newton system, failed for a numerical reason.
    QpFailure,
    /// No step along the search direction decreased the merit function.
    LineSearchFailure,
}

/// Scaled KKT residuals at a point, as compared with the tolerances of [`SqpSettings`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct KktResiduals {
    pub feasibility: f64,
    pub stationarity: f64,
    pub complementarity: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SqpResult {
    pub status: SqpStatus,
    pub z: Vec<f64>,
    /// Multipliers of c(z) = 0 in the convention L = f + λᵀc.
    pub lambda: Vec<f64>,
    /// Bound multipliers, ν = ν_upper − ν_lower (positive at an active upper bound).
    pub bound_multipliers: Vec<f64>,
    pub objective: f64,
    pub iterations: usize,
    /// Interior-point iterations over all QPs (0 from the interior point on the NLP, which
    /// solves none).
    pub qp_iterations: usize,
    /// QPs the structured backend failed and clarabel solved instead.
    pub qp_fallbacks: usize,
    pub residuals: KktResiduals,
    pub solve_ms: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A banana valley cut by a circle: min (z0 − 3)² + 10 (z1 − z0²)² s.t. z0² + z1² = 4,
    /// 0 ≤ z0 ≤ z0_max (10). Its Lagrangian Hessian is indefinite away from the solution.
    struct Circle {
        z0_max: f64,
    }

    const CIRCLE: Circle = Circle { z0_max: 10.0 };

    impl Nlp for Circle {
        fn num_variables(&self) -> usize {
            2
        }
        fn num_constraints(&self) -> usize {
            1
        }
        fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
            lower.copy_from_slice(&[0.0, f64::NEG_INFINITY]);
            upper.copy_from_slice(&[self.z0_max, f64::INFINITY]);
        }
        fn objective(&self, z: &[f64]) -> f64 {
            // Rosenbrock-like valley: nonconvex Lagrangian along the circle.
            (z[0] - 3.0).powi(2) + 10.0 * (z[1] - z[0] * z[0]).powi(2)
        }
        fn gradient(&self, z: &[f64], g: &mut [f64]) {
            let r = z[1] - z[0] * z[0];
            g[0] = 2.0 * (z[0] - 3.0) - 40.0 * z[0] * r;
            g[1] = 20.0 * r;
        }
        fn constraints(&self, z: &[f64], c: &mut [f64]) {
            c[0] = z[0] * z[0] + z[1] * z[1] - 4.0;
        }
        fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
            vec![(0, 0), (0, 1)]
        }
        fn jacobian_values(&self, z: &[f64], v: &mut [f64]) {
            v[0] = 2.0 * z[0];
            v[1] = 2.0 * z[1];
        }
        fn hessian_layout(&self) -> HessianLayout {
            HessianLayout::dense(vec![vec![0, 1]])
        }
        fn hessian_values(&self, z: &[f64], sigma: f64, lambda: &[f64], blocks: &mut [Vec<f64>]) {
            let r = z[1] - z[0] * z[0];
            let b = &mut blocks[0];
            b[0] = sigma * (2.0 - 40.0 * r + 80.0 * z[0] * z[0]) + 2.0 * lambda[0];
            b[1] = sigma * (-40.0 * z[0]);
            b[2] = b[1];
            b[3] = sigma * 20.0 + 2.0 * lambda[0];
        }
    }

    #[test]
    fn converges_on_a_small_nonconvex_problem_from_a_poor_start() {
        let result = solve(&CIRCLE, &[4.0, -3.0], &SqpSettings::default());
        assert_eq!(result.status, SqpStatus::Converged, "{result:?}");
        let z = &result.z;
        assert!((z[0] * z[0] + z[1] * z[1] - 4.0).abs() < 1e-9);
        assert!(result.residuals.stationarity < 1e-6);
        // Stationarity of the Lagrangian holds with the reported multiplier.
        let mut g = [0.0; 2];
        CIRCLE.gradient(z, &mut g);
        let l = result.lambda[0];
        assert!((g[0] + 2.0 * z[0] * l + result.bound_multipliers[0]).abs() < 1e-5);
        assert!((g[1] + 2.0 * z[1] * l).abs() < 1e-5);
    }

    #[test]
    fn the_interior_point_declines_a_fixed_variable_which_the_sqp_solves() {
        let pinned = Circle { z0_max: 0.0 };
        let declined = interior_point::solve(&pinned, &[0.0, -3.0], &Default::default());
        assert_eq!(declined, Err(Declined::FixedVariable));
        let sqp = solve(&pinned, &[0.0, -3.0], &SqpSettings::default());
        assert_eq!(sqp.status, SqpStatus::Converged, "{sqp:?}");
        assert!(
            sqp.z[0].abs() < 1e-12 && (sqp.z[1].abs() - 2.0).abs() < 1e-9,
            "{sqp:?}"
        );
    }

    #[test]
    fn the_interior_point_reaches_a_local_minimum_of_the_small_nonconvex_problem() {
        let ip = interior_point::solve(&CIRCLE, &[4.0, -3.0], &InteriorPointSettings::default())
            .expect("the circle has the stage structure");
        assert_eq!(ip.status, SqpStatus::Converged, "{ip:?}");
        let z = &ip.z;
        assert!((z[0] * z[0] + z[1] * z[1] - 4.0).abs() < 1e-9, "{ip:?}");
        let mut g = [0.0; 2];
        CIRCLE.gradient(z, &mut g);
        let l = ip.lambda[0];
        assert!((g[0] + 2.0 * z[0] * l + ip.bound_multipliers[0]).abs() < 1e-6);
        assert!((g[1] + 2.0 * z[1] * l).abs() < 1e-6);
        // Not a saddle or a maximum: no feasible point nearby on the circle is lower.
        let angle = z[1].atan2(z[0]);
        for step in [-1e-3, 1e-3] {
            let near = [2.0 * (angle + step).cos(), 2.0 * (angle + step).sin()];
            if near[0] >= 0.0 {
                assert!(CIRCLE.objective(&near) >= ip.objective - 1e-9, "{ip:?}");
            }
        }
    }

    /// min −ln z0 s.t. z0 − z1 = 0, 1 ≤ z0 ≤ 100: each Newton step only doubles z0 (the
    /// model's curvature 1/z0² overstates the flattening objective), the optimum is the bound.
    struct Flattening;

    impl Nlp for Flattening {
        fn num_variables(&self) -> usize {
            2
        }
        fn num_constraints(&self) -> usize {
            1
        }
        fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
            lower.copy_from_slice(&[1.0, f64::NEG_INFINITY]);
            upper.copy_from_slice(&[100.0, f64::INFINITY]);
        }
        fn objective(&self, z: &[f64]) -> f64 {
            -z[0].ln()
        }
        fn gradient(&self, z: &[f64], g: &mut [f64]) {
            g.copy_from_slice(&[-1.0 / z[0], 0.0]);
        }
        fn constraints(&self, z: &[f64], c: &mut [f64]) {
            c[0] = z[0] - z[1];
        }
        fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
            vec![(0, 0), (0, 1)]
        }
        fn jacobian_values(&self, _: &[f64], v: &mut [f64]) {
            v.copy_from_slice(&[1.0, -1.0]);
        }
        fn hessian_layout(&self) -> HessianLayout {
            HessianLayout::dense(vec![vec![0, 1]])
        }
        fn hessian_values(&self, z: &[f64], sigma: f64, _: &[f64], blocks: &mut [Vec<f64>]) {
            blocks[0].copy_from_slice(&[sigma / (z[0] * z[0]), 0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn a_full_step_that_stops_short_is_extended_to_the_bound() {
        let run = |extension: f64| {
            let settings = SqpSettings::builder()
                .trust_radius_initial(1.0)
                .max_step_extension(extension)
                .build()
                .unwrap();
            let result = solve(&Flattening, &[1.0, 1.0], &settings);
            assert_eq!(result.status, SqpStatus::Converged, "{result:?}");
            assert!((result.z[0] - 100.0).abs() < 1e-5, "{result:?}");
            assert!(
                (result.bound_multipliers[0] - 0.01).abs() < 1e-6,
                "{result:?}"
            );
            result.iterations
        };
        // Plain Newton: 1, 2, 4, …, 64, 100, then the bound's multiplier settles.
        let (plain, extended) = (run(1.0), run(16.0));
        assert!(plain >= 7, "{plain} iterations without extension");
        assert!(
            extended + 4 <= plain,
            "{extended} iterations with extension, {plain} without"
        );
    }

    #[test]
    fn convexify_gives_positive_definite_blocks_and_keeps_definite_ones() {
        for how in [Convexification::Project, Convexification::Mirror] {
            let mut b = vec![0.0, 3.0, 0.0, 3.0, 1.0, 0.0, 0.0, 0.0, -2.0];
            convexify(&mut b, 3, &[false; 3], how, 1e-6);
            let m = nalgebra::DMatrix::from_row_slice(3, 3, &b);
            let min = m.symmetric_eigen().eigenvalues.min();
            assert!(min >= 1e-6 - 1e-12, "{how:?}: {min}");
            let mut pd = vec![2.0, 0.5, 0.5, 1.0];
            let before = pd.clone();
            convexify(&mut pd, 2, &[false; 2], how, 1e-6);
            for (a, b) in pd.iter().zip(&before) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }
}
