//! A sparse SQP method for `min f(z) s.t. c(z) = 0, l ≤ z ≤ u`, with clarabel solving each QP.
//!
//! Nothing here knows about quadcopters: a problem implements [`Nlp`].
//!
//! * Exact second derivatives, given as a sum of small dense blocks ([`HessianLayout`]).
//!   Each block is made positive definite on its own (eigenvalue projection or mirroring,
//!   as acados does); a sum of positive definite blocks is positive definite, so clarabel
//!   always receives a convex QP, and variables shared by several blocks (a free final
//!   time, say) keep their cross curvature.
//! * Infeasible linearisations (a poor first guess under the trust region) are answered by a
//!   Gauss–Newton restoration QP, with the elastic QP as the fallback.
//! * Globalisation by an augmented-Lagrangian merit function searched jointly in the
//!   primal and multiplier steps (as SNOPT does); being smooth, it does not reject the
//!   full Newton steps near a solution that an ℓ1 merit can (the Maratos effect).
//! * The QP's sparsity never changes, so one clarabel solver is built per NLP and its
//!   data are overwritten in place each iteration, reusing its symbolic factorisation.
//!   QP tolerances tighten with the KKT residual: rough early, exact at the end.
//! * Termination on scaled KKT residuals ([`SqpSettings`] documents the tolerances).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use serde::{Deserialize, Serialize};
use std::time::Instant;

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

/// How an indefinite Hessian block is made positive definite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Convexification {
    /// Eigenvalues below the floor are raised to it.
    Project,
    /// Eigenvalues are replaced by their absolute values, then floored.
    Mirror,
}

/// Solver settings. [`Default`] gives the documented defaults; [`SqpSettings::builder`]
/// changes a few of them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SqpSettings {
    /// Iteration cap (QP solves).
    pub max_iterations: usize,
    /// Infinity norm of the equality residual c(z), in the constraints' own units. Default 1e-9.
    pub tol_feasibility: f64,
    /// Infinity norm of ∇f + Jᵀλ + ν, divided by max(1, ‖∇f‖∞). Default 1e-5: tighter
    /// costs the time-optimal problems (bang-bang thrust) many iterations of active-set
    /// zig-zag for no visible change in J or T.
    pub tol_stationarity: f64,
    /// Largest bound complementarity product ν_i·(distance to bound i). Default 1e-6.
    pub tol_complementarity: f64,
    pub convexification: Convexification,
    /// Floor of the eigenvalues of every Hessian block after convexification. Default 1e-7.
    pub min_curvature: f64,
    /// Armijo sufficient-decrease fraction of the merit line search. Default 1e-4.
    pub armijo: f64,
    /// Smallest step length tried before declaring a line-search failure. Default 1e-10.
    pub min_step: f64,
    /// Loosest and tightest QP tolerances; in between, qp_tol_factor × the current KKT
    /// residual. Defaults 1e-2 and 1e-10.
    pub qp_tol_loose: f64,
    pub qp_tol_tight: f64,
    /// Interior-point iteration cap of each QP.
    pub qp_max_iterations: u32,
    /// Smallest and largest weight ρ of the ρJᵀJ term that makes the exact Hessian
    /// positive definite when the reduced Hessian is. Defaults 1e-2 and 1e4.
    pub augmentation_initial: f64,
    pub augmentation_max: f64,
    /// First and largest curvature δ added on every variable (IPOPT's inertia correction)
    /// when ρJᵀJ alone does not make the Hessian positive definite. Defaults 1e-4 and 1e2.
    pub regularization_initial: f64,
    pub regularization_max: f64,
    /// Floor of the merit function's penalty ρ, relative to max(1, |f|). Default 1.
    pub merit_penalty_min: f64,
    /// Step limit of every variable bounded on both sides, as a fraction of its range: it keeps
    /// the first steps from a poor guess (a linearisation far from valid) from jumping
    /// across the box. Doubled after each full step that reached it (the line search, not
    /// the radius, handles steps that are too long), inactive once above 1. Default 0.05.
    pub trust_radius_initial: f64,
    /// Price of constraint violation in elastic mode, relative to max(1, ‖∇f‖∞); it bounds the
    /// elastic QP's multipliers, so it must not follow them up. Default 100.
    pub elastic_weight: f64,
    /// Factor by which δ grows while P is not yet positive definite. Default 2 (was 10):
    /// the δ that works is then overshot by at most 2×, and in TOC's end game, where some
    /// δ is needed every iteration, the steps are less damped. Measured with sqp_lab:
    /// TOC n=30 seed 5 76.2 SQP / 576 IPM its per case instead of 125.5 / 1010, 30/30
    /// instead of 29/30 after the ladder; QOC n=100 seed 2 76.7 instead of 84.8 IPM its.
    pub regularization_growth: f64,
    /// Factor by which δ falls from one iteration to the next. Default 3.
    pub regularization_decay: f64,
    /// Try δ = 0 first every iteration (IPOPT) instead of starting from the decayed δ.
    pub regularization_first_zero: bool,
    /// Curvature added on variables whose bound was active in the last QP (0: none).
    pub active_bound_curvature: f64,
    /// clarabel's iterative refinement of its KKT solves. Default off: measured with
    /// callgrind on 3 QOC samples, 34% fewer instructions for the same SQP and
    /// interior-point iterations (its extra solves and KKT products were a third of the work).
    pub qp_iterative_refinement: bool,
    /// When positive, an infeasible linearisation is answered by a QP without equality rows
    /// that charges `½ w ‖J d + c‖²`, w = this × max(1, ‖∇f‖∞) (a Gauss–Newton restoration
    /// step inside the trust region), instead of the elastic QP (0). Default 100: measured on
    /// 100 QOC samples (seed 2), 10.4 SQP / 90 interior-point iterations per solve instead of
    /// 18.3 / 181, all converged first try; the elastic QP doubles the variables and its
    /// multipliers (up to the elastic weight) then need δ ≈ 100 for ten iterations.
    /// Flat between 30 and 1000.
    pub restoration_penalty: f64,
    /// Keep the multipliers across a restoration step instead of taking the QP's
    /// (w(Jd + c) in penalty mode). Default true (with false: 16.8 SQP iterations, 98/100).
    pub restoration_keeps_multipliers: bool,
    /// Start with a restoration step when the first point is infeasible and the trust
    /// region is active, without first proving the plain QP infeasible (which it is as a
    /// rule from a straight-line guess; the proof costs ≈ 6 interior-point iterations).
    /// Default true.
    pub restoration_first: bool,
    /// Penalty restoration steps that reduce ‖c‖∞ by less than 10% before the solve starts
    /// again with the elastic QP. Default 5.
    pub restoration_stalls: usize,
    /// clarabel's static regularisation of its KKT matrix. Default 1e-9 (clarabel: 1e-8):
    /// at 1e-8 the QP steps leave ‖c‖ near 2e-9 at the end, above the 1e-9 tolerance, and
    /// some solves ran to the iteration cap there (2 of 1000 QOC samples, seed 0).
    pub qp_static_regularization: f64,
    /// clarabel's fraction of the step to the cone boundary. Default 0.999 (clarabel: 0.99):
    /// 4.5% fewer interior-point iterations on 100 QOC samples, same SQP iterations.
    pub qp_max_step_fraction: f64,
    /// QP tolerance as a fraction of the current KKT residual (within the loose and tight
    /// bounds). Default 0.1 (with qp_tol_loose 1e-2; before 1e-3 and 1e-3): measured, QOC
    /// n=1000 seed 0 74.6 instead of 83.7 interior-point iterations per solve, 998/1000
    /// first try either way; TOC n=20 seed 2 774 instead of 848, 20/20.
    pub qp_tol_factor: f64,
    /// Largest multiple of a full step tried (doubling while the merit keeps falling) once
    /// the trust region is inactive; 1: never longer than the QP's step. Default 16: in TOC's
    /// end game a thrust near a switch walks to its bound by short full steps, damped by the
    /// δ that P needs there (traced: 0.04 N per iteration for 200 iterations). Measured,
    /// `worker solve --objective toc` over `worker sample --n 1000 --seed 0`: 980 instead of
    /// 966 converged first try, 998 instead of 988 after the ladder, 73.9 instead of 95.7
    /// SQP iterations per case; QOC n=100 seed 2 unchanged (10.6 SQP, 76.7 IPM iterations).
    pub max_step_extension: f64,
}

impl Default for SqpSettings {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            tol_feasibility: 1e-9,
            tol_stationarity: 1e-5,
            tol_complementarity: 1e-6,
            convexification: Convexification::Mirror,
            min_curvature: 1e-7,
            armijo: 1e-4,
            min_step: 1e-10,
            qp_tol_loose: 1e-2,
            qp_tol_tight: 1e-10,
            qp_max_iterations: 100,
            elastic_weight: 100.0,
            trust_radius_initial: 0.05,
            augmentation_initial: 1e-2,
            augmentation_max: 1e4,
            regularization_initial: 1e-4,
            regularization_max: 1e2,
            merit_penalty_min: 1.0,
            regularization_decay: 3.0,
            regularization_growth: 2.0,
            regularization_first_zero: false,
            active_bound_curvature: 0.0,
            qp_iterative_refinement: false,
            restoration_penalty: 100.0,
            restoration_keeps_multipliers: true,
            restoration_first: true,
            restoration_stalls: 5,
            qp_static_regularization: 1e-9,
            qp_max_step_fraction: 0.999,
            qp_tol_factor: 0.1,
            max_step_extension: 16.0,
        }
    }
}

impl SqpSettings {
    pub fn builder() -> SqpSettingsBuilder {
        SqpSettingsBuilder(Self::default())
    }
}

/// Builder over [`SqpSettings::default`].
#[derive(Debug, Clone, Copy)]
pub struct SqpSettingsBuilder(SqpSettings);

/// One chainable setter per named field of [`SqpSettings`].
macro_rules! setters {
    ($($field:ident: $ty:ty),* $(,)?) => {
        $(
            pub fn $field(mut self, v: $ty) -> Self {
                self.0.$field = v;
                self
            }
        )*
    };
}

impl SqpSettingsBuilder {
    setters!(
        max_iterations: usize,
        tol_feasibility: f64,
        tol_stationarity: f64,
        tol_complementarity: f64,
        convexification: Convexification,
        trust_radius_initial: f64,
        min_curvature: f64,
        regularization_decay: f64,
        regularization_first_zero: bool,
        active_bound_curvature: f64,
        qp_iterative_refinement: bool,
        restoration_penalty: f64,
        restoration_keeps_multipliers: bool,
        restoration_first: bool,
        restoration_stalls: usize,
        qp_static_regularization: f64,
        qp_max_step_fraction: f64,
        qp_tol_factor: f64,
        regularization_max: f64,
        regularization_growth: f64,
        augmentation_max: f64,
        qp_tol_loose: f64,
        qp_tol_tight: f64,
        max_step_extension: f64,
    );

    pub fn build(self) -> SqpSettings {
        self.0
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
    /// clarabel failed on a QP for a numerical reason.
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
    /// Interior-point iterations of clarabel over all QPs.
    pub qp_iterations: usize,
    pub residuals: KktResiduals,
    pub solve_ms: f64,
}

/// One problem's QP in clarabel form, kept across iterations so that only values change.
///
/// When a linearisation is infeasible, a restoration QP takes over: by default the penalty
/// QP ([`QpMode::Penalty`]: no equality rows, `½ w ‖J d + c‖²` in the objective, a
/// Gauss–Newton step inside the trust region); if that stalls, the elastic QP (as SNOPT
/// does), where the equalities become `J d + c = p − n` with `p, n ≥ 0` charged
/// `weight · Σ(p + n)`. Both always have a solution and drive the violation down.
struct QpWorkspace {
    /// Built at the first solve, so that clarabel's equilibration sees real data.
    solver: Option<DefaultSolver<f64>>,
    p_pattern: CscPattern,
    a_pattern: CscPattern,
    cones: Vec<SupportedConeT<f64>>,
    n: usize,
    m: usize,
    mode: QpMode,
    /// Equality rows in A: m, or 0 in penalty mode.
    eq_rows: usize,
    /// The Jacobian's pattern, kept in penalty mode only.
    jac_pattern: Vec<(usize, usize)>,
    /// P's values: the Hessian's (same pattern on the first n columns), then the elastic diagonal.
    p_values: Vec<f64>,
    a_values: Vec<f64>,
    /// Position in A's values of each Jacobian entry.
    jac_map: Vec<usize>,
    q: Vec<f64>,
    b: Vec<f64>,
    /// Variable of each upper-bound row, then of each lower-bound row.
    upper_rows: Vec<usize>,
    lower_rows: Vec<usize>,
}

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
    let mut qp_iterations = 0;
    let mut stalled = false;
    let mut result = solve_counting(nlp, z0, lambda0, settings, &mut qp_iterations, &mut stalled);
    if stalled {
        // The penalty restoration stalled at an infeasible point: start again with the
        // elastic QP, which escapes most of these.
        let elastic = SqpSettings {
            restoration_penalty: 0.0,
            restoration_keeps_multipliers: false,
            ..*settings
        };
        let iterations = result.iterations;
        let spent_ms = result.solve_ms;
        result = solve_counting(nlp, z0, lambda0, &elastic, &mut qp_iterations, &mut stalled);
        result.iterations += iterations;
        result.solve_ms += spent_ms;
    }
    result.qp_iterations = qp_iterations;
    result
}

fn solve_counting(
    nlp: &dyn Nlp,
    z0: &[f64],
    lambda0: Option<&[f64]>,
    settings: &SqpSettings,
    qp_iterations: &mut usize,
    stalled: &mut bool,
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
    let mut extra_diagonal = vec![0.0; n];
    let mut qp = QpWorkspace::new(n, m, &hessian, &jac_pattern, &lower, &upper, QpMode::Plain);
    // Built the first time each is needed, then kept.
    let mut elastic_qp: Option<QpWorkspace> = None;
    let mut penalty_qp: Option<QpWorkspace> = None;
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
        // Bounds active in the last QP pin their variables, so curvature there changes
        // neither the step nor the multipliers while the active set holds.
        extra_diagonal.fill(0.0);
        if settings.active_bound_curvature > 0.0 {
            for i in 0..n {
                let at_upper = nu[i] > 0.0 && z[i] >= upper[i] - 1e-9 * (1.0 + upper[i].abs());
                let at_lower = nu[i] < 0.0 && z[i] <= lower[i] + 1e-9 * (1.0 + lower[i].abs());
                if at_upper || at_lower {
                    extra_diagonal[i] = settings.active_bound_curvature;
                }
            }
        }
        let mut delta_try = if settings.regularization_first_zero {
            0.0
        } else {
            delta
        };
        loop {
            hessian.assemble(
                &blocks,
                &jac,
                rho_augmentation,
                settings.min_curvature + delta_try,
                &extra_diagonal,
            );
            if hessian.is_positive_definite() {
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
                hessian.assemble(
                    &blocks,
                    &jac,
                    rho_augmentation,
                    settings.min_curvature,
                    &extra_diagonal,
                );
                break;
            }
        }
        rho_augmentation = (0.5 * rho_augmentation).max(settings.augmentation_initial);
        if settings.regularization_first_zero {
            if delta_try > 0.0 {
                delta = delta_try;
            }
        } else {
            // A fraction of δ carries over: measured, restarting δ from zero each iteration
            // loses convergence (QOC 96% vs 100% first try, TOC 80% vs 100%).
            delta = if delta_try > settings.regularization_initial {
                delta_try / settings.regularization_decay
            } else {
                0.0
            };
        }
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
        let restore_now = iteration == 0
            && settings.restoration_first
            && radius < 1.0
            && residuals.feasibility > settings.tol_feasibility;
        let plain = if restore_now {
            Err(SqpStatus::Infeasible)
        } else {
            qp.solve(
                &hessian,
                &jac,
                &q,
                &c,
                &z,
                &lower,
                &upper,
                qp_tol,
                0.0,
                radius,
                settings,
                qp_iterations,
            )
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
                        *stalled = true;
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
                let (workspace, mode, weight) = if penalty {
                    (
                        &mut penalty_qp,
                        QpMode::Penalty,
                        settings.restoration_penalty * norm_inf(&grad).max(1.0),
                    )
                } else {
                    (
                        &mut elastic_qp,
                        QpMode::Elastic,
                        settings.elastic_weight * norm_inf(&grad).max(1.0),
                    )
                };
                let workspace = workspace.get_or_insert_with(|| {
                    QpWorkspace::new(n, m, &hessian, &jac_pattern, &lower, &upper, mode)
                });
                match workspace.solve(
                    &hessian,
                    &jac,
                    &q,
                    &c,
                    &z,
                    &lower,
                    &upper,
                    qp_tol,
                    weight,
                    radius,
                    settings,
                    qp_iterations,
                ) {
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
            qp_iterations = qp.solver.as_ref().map_or(0, |s| s.info.iterations),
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

/// Objective and merit `f + λ(α)ᵀc + ρ/2 ‖c‖²` at `z + α d` clamped into the bounds, with the
/// multipliers stepped by min(α, 1) towards the QP's; the point and its constraints are left
/// in `trial`.
#[allow(clippy::too_many_arguments)]
fn merit_along(
    nlp: &dyn Nlp,
    z: &[f64],
    d: &[f64],
    alpha: f64,
    (lower, upper): (&[f64], &[f64]),
    (lambda, qp_lambda): (&[f64], &[f64]),
    rho: f64,
    (trial_z, trial_c): (&mut [f64], &mut [f64]),
) -> (f64, f64) {
    for i in 0..z.len() {
        trial_z[i] = (z[i] + alpha * d[i]).clamp(lower[i], upper[i]);
    }
    let f = nlp.objective(trial_z);
    nlp.constraints(trial_z, trial_c);
    let multiplier_step = alpha.min(1.0);
    let lambda_dot_c: f64 = trial_c
        .iter()
        .zip(lambda.iter().zip(qp_lambda))
        .map(|(c, (l, lq))| (l + multiplier_step * (lq - l)) * c)
        .sum();
    let c_sq: f64 = trial_c.iter().map(|v| v * v).sum();
    (f, f + lambda_dot_c + 0.5 * rho * c_sq)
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
        residuals,
        solve_ms: start.elapsed().as_secs_f64() * 1e3,
    }
}

/// The local upper-triangle entries `(r, s)`, `r ≤ s`, of a block of size `k` that can be
/// nonzero after [`convexify`]: all of them when `given` is `None`; otherwise `given` plus
/// the diagonal, each connected component of the private part made dense, a component's
/// rows to every shared variable it touches, and the shared block dense.
fn block_structure(
    k: usize,
    shared: &[bool],
    given: Option<&[(usize, usize)]>,
) -> Vec<(usize, usize)> {
    let Some(given) = given else {
        return (0..k).flat_map(|r| (r..k).map(move |s| (r, s))).collect();
    };
    let mut mask = vec![false; k * k];
    for &(r, s) in given {
        mask[r * k + s] = true;
        mask[s * k + r] = true;
    }
    let mut component = vec![usize::MAX; k];
    for seed in 0..k {
        if shared[seed] || component[seed] != usize::MAX {
            continue;
        }
        let mut members = vec![seed];
        component[seed] = seed;
        let mut head = 0;
        while head < members.len() {
            let r = members[head];
            head += 1;
            for s in 0..k {
                if !shared[s] && component[s] == usize::MAX && mask[r * k + s] {
                    component[s] = seed;
                    members.push(s);
                }
            }
        }
        let touched: Vec<usize> = (0..k)
            .filter(|&t| shared[t] && members.iter().any(|&r| mask[r * k + t]))
            .collect();
        for &r in &members {
            for &s in members.iter().chain(&touched) {
                mask[r * k + s] = true;
                mask[s * k + r] = true;
            }
        }
    }
    for r in 0..k {
        mask[r * k + r] = true;
        for s in 0..k {
            if shared[r] && shared[s] {
                mask[r * k + s] = true;
            }
        }
    }
    (0..k)
        .flat_map(|r| (r..k).map(move |s| (r, s)))
        .filter(|&(r, s)| mask[r * k + s])
        .collect()
}

/// For each block, which of its variables appear in other blocks too.
fn shared_variables(layout: &HessianLayout, n: usize) -> Vec<Vec<bool>> {
    let mut count = vec![0usize; n];
    for vars in &layout.blocks {
        for &v in vars {
            count[v] += 1;
        }
    }
    layout
        .blocks
        .iter()
        .map(|vars| vars.iter().map(|&v| count[v] > 1).collect())
        .collect()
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

/// Make the dense symmetric `k × k` block positive semidefinite in place.
///
/// `shared[r]` marks local variables that other blocks use too (a free final time, say).
/// The private part is split into the connected components of its nonzero pattern, and
/// each component's eigenvalues are projected or mirrored to at least `floor` (the
/// quadcopter's blocks are mostly zero, and small components decompose cheaply). The
/// shared part is then handled through the Schur complement: cross curvature along
/// well-curved private directions is kept and paid for on the shared diagonal (the
/// smallest change that keeps the block semidefinite), and cross terms along directions
/// with too little curvature ([`SCHUR_CURVATURE_RATIO`]) are dropped, since keeping them would
/// need an unbounded shared curvature.
pub fn convexify(block: &mut [f64], k: usize, shared: &[bool], how: Convexification, floor: f64) {
    let fix = |lambda: f64| match how {
        Convexification::Project => lambda.max(floor),
        Convexification::Mirror => lambda.abs().max(floor),
    };
    let shared_vars: Vec<usize> = (0..k).filter(|&r| shared[r]).collect();
    let ns = shared_vars.len();
    let mut schur = vec![0.0; ns * ns];
    let mut component = vec![usize::MAX; k];
    let mut members = Vec::with_capacity(k);
    for seed in 0..k {
        if shared[seed] || component[seed] != usize::MAX {
            continue;
        }
        members.clear();
        members.push(seed);
        component[seed] = seed;
        let mut head = 0;
        while head < members.len() {
            let r = members[head];
            head += 1;
            for s in 0..k {
                if !shared[s] && component[s] == usize::MAX && block[r * k + s] != 0.0 {
                    component[s] = seed;
                    members.push(s);
                }
            }
        }
        let size = members.len();
        let (values, vectors) = if size == 1 {
            let i = members[0];
            (
                nalgebra::DVector::from_element(1, block[i * k + i]),
                nalgebra::DMatrix::from_element(1, 1, 1.0),
            )
        } else {
            let sub =
                nalgebra::DMatrix::from_fn(size, size, |r, s| block[members[r] * k + members[s]]);
            let eig = sub.symmetric_eigen();
            (eig.eigenvalues, eig.eigenvectors)
        };
        let fixed = values.map(fix);
        let scale = fixed.max();
        for r in 0..size {
            for s in 0..size {
                block[members[r] * k + members[s]] = (0..size)
                    .map(|e| vectors[(r, e)] * fixed[e] * vectors[(s, e)])
                    .sum();
            }
        }
        for e in 0..size {
            // a = vᵀC: the cross curvature between eigen-direction e and each shared variable.
            let a: Vec<f64> = shared_vars
                .iter()
                .map(|&t| {
                    (0..size)
                        .map(|r| vectors[(r, e)] * block[members[r] * k + t])
                        .sum()
                })
                .collect();
            if a.iter().all(|v| *v == 0.0) {
                continue;
            }
            if fixed[e] >= SCHUR_CURVATURE_RATIO * scale && fixed[e] > floor {
                for (i, ai) in a.iter().enumerate() {
                    for (j, aj) in a.iter().enumerate() {
                        schur[i * ns + j] += ai * aj / fixed[e];
                    }
                }
            } else {
                for (i, &t) in shared_vars.iter().enumerate() {
                    for r in 0..size {
                        let v = block[members[r] * k + t] - vectors[(r, e)] * a[i];
                        block[members[r] * k + t] = v;
                        block[t * k + members[r]] = v;
                    }
                }
            }
        }
    }
    if ns == 0 {
        return;
    }
    // The shared diagonal block must dominate the Schur term: D' = S + fix(D − S).
    let gap = nalgebra::DMatrix::from_fn(ns, ns, |i, j| {
        block[shared_vars[i] * k + shared_vars[j]] - schur[i * ns + j]
    });
    let eig = gap.symmetric_eigen();
    let needs_change = eig.eigenvalues.iter().any(|&l| l < floor);
    if needs_change {
        let fixed = eig.eigenvalues.map(|l| l.max(floor));
        for i in 0..ns {
            for j in 0..ns {
                let g: f64 = (0..ns)
                    .map(|e| eig.eigenvectors[(i, e)] * fixed[e] * eig.eigenvectors[(j, e)])
                    .sum();
                block[shared_vars[i] * k + shared_vars[j]] = schur[i * ns + j] + g;
            }
        }
    }
}

/// Cross terms with shared variables are kept only along private directions whose
/// curvature is at least this fraction of the block's largest.
const SCHUR_CURVATURE_RATIO: f64 = 1e-3;

/// Which QP a workspace holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum QpMode {
    /// `J d = −c` as equality rows.
    Plain,
    /// `J d + c = p − n`, `p, n ≥ 0`, charged linearly.
    Elastic,
    /// No equality rows: `½ w ‖J d + c‖²` joins the objective (a Gauss–Newton restoration).
    Penalty,
}

/// The structure of a QP: two with equal keys differ only in their values.
#[derive(PartialEq)]
struct QpKey {
    mode: QpMode,
    p: (Vec<usize>, Vec<usize>),
    a: (Vec<usize>, Vec<usize>),
    upper_rows: Vec<usize>,
    lower_rows: Vec<usize>,
}

thread_local! {
    /// clarabel solvers left by finished NLP solves on this thread, by QP structure: the
    /// next NLP of the same structure (every trajectory of a bench or a dataset) takes one
    /// over through its data-update API instead of building a new one (a symbolic
    /// factorisation, ≈ 4.5 M instructions, 5% of a QOC solve).
    static SOLVER_CACHE: std::cell::RefCell<Vec<(QpKey, DefaultSolver<f64>)>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Solvers kept per thread (plain, penalty, elastic QPs of one or two problem sizes).
const SOLVER_CACHE_SIZE: usize = 6;

impl QpWorkspace {
    fn key_matches(&self, key: &QpKey) -> bool {
        key.mode == self.mode
            && key.p.0 == self.p_pattern.colptr
            && key.p.1 == self.p_pattern.rowval
            && key.a.0 == self.a_pattern.colptr
            && key.a.1 == self.a_pattern.rowval
            && key.upper_rows == self.upper_rows
            && key.lower_rows == self.lower_rows
    }

    /// A cached solver of this structure, if one is left.
    fn take_cached_solver(&mut self) {
        self.solver = SOLVER_CACHE.with(|cache| {
            let mut cache = cache.borrow_mut();
            let found = cache.iter().position(|(key, _)| self.key_matches(key))?;
            Some(cache.swap_remove(found).1)
        });
    }
}

impl Drop for QpWorkspace {
    fn drop(&mut self) {
        let Some(solver) = self.solver.take() else {
            return;
        };
        let key = QpKey {
            mode: self.mode,
            p: (
                std::mem::take(&mut self.p_pattern.colptr),
                std::mem::take(&mut self.p_pattern.rowval),
            ),
            a: (
                std::mem::take(&mut self.a_pattern.colptr),
                std::mem::take(&mut self.a_pattern.rowval),
            ),
            upper_rows: std::mem::take(&mut self.upper_rows),
            lower_rows: std::mem::take(&mut self.lower_rows),
        };
        // try_with: a thread being torn down has no cache left to fill.
        let _ = SOLVER_CACHE.try_with(|cache| {
            let mut cache = cache.borrow_mut();
            if cache.len() >= SOLVER_CACHE_SIZE {
                cache.remove(0);
            }
            cache.push((key, solver));
        });
    }
}

struct QpStep {
    d: Vec<f64>,
    lambda: Vec<f64>,
    nu: Vec<f64>,
    /// Whether the step came from the elastic QP (and so may not satisfy J d = −c).
    elastic: bool,
}

impl QpWorkspace {
    #[allow(clippy::too_many_arguments)]
    fn new(
        n: usize,
        m: usize,
        hessian: &Hessian,
        jac_pattern: &[(usize, usize)],
        lower: &[f64],
        upper: &[f64],
        mode: QpMode,
    ) -> Self {
        let elastic = mode == QpMode::Elastic;
        let eq_rows = if mode == QpMode::Penalty { 0 } else { m };
        let vars = if elastic { n + 2 * m } else { n };
        // P: the Hessian's pattern, then the elastic variables' diagonal in columns n.. .
        let elastic_vars = n..vars;
        let mut p_entries = hessian.pattern.entries();
        p_entries.extend(elastic_vars.clone().map(|v| (v, v)));
        let p = csc_from_entries(vars, vars, &mut p_entries);

        // A: the Jacobian (with −I, +I on the elastic variables), then +I rows for finite
        // upper bounds, −I rows for finite lower bounds, −I rows for p, n ≥ 0.
        let upper_rows: Vec<usize> = (0..n).filter(|&i| upper[i].is_finite()).collect();
        let mut lower_rows: Vec<usize> = (0..n).filter(|&i| lower[i].is_finite()).collect();
        lower_rows.extend(elastic_vars.clone());
        let m_eq = eq_rows;
        let rows = m_eq + upper_rows.len() + lower_rows.len();
        let mut a_entries: Vec<(usize, usize)> = if mode == QpMode::Penalty {
            Vec::new()
        } else {
            jac_pattern.to_vec()
        };
        if elastic {
            a_entries.extend((0..m).flat_map(|r| [(r, n + r), (r, n + m + r)]));
        }
        a_entries.extend(upper_rows.iter().enumerate().map(|(k, &i)| (m_eq + k, i)));
        a_entries.extend(
            lower_rows
                .iter()
                .enumerate()
                .map(|(k, &i)| (m_eq + upper_rows.len() + k, i)),
        );
        let a = csc_from_entries(rows, vars, &mut a_entries);
        let jac_map: Vec<usize> = if mode == QpMode::Penalty {
            Vec::new()
        } else {
            jac_pattern.iter().map(|&(r, c)| a.position(r, c)).collect()
        };
        let mut a_values = vec![0.0; a.nnz()];
        if elastic {
            for r in 0..m {
                a_values[a.position(r, n + r)] = -1.0;
                a_values[a.position(r, n + m + r)] = 1.0;
            }
        }
        for (k, &i) in upper_rows.iter().enumerate() {
            a_values[a.position(m_eq + k, i)] = 1.0;
        }
        for (k, &i) in lower_rows.iter().enumerate() {
            a_values[a.position(m_eq + upper_rows.len() + k, i)] = -1.0;
        }

        let p_nnz = p.nnz();
        tracing::debug!(?mode, vars, rows, p_nnz, a_nnz = a.nnz(), "qp workspace");
        let mut cones = Vec::new();
        if m_eq > 0 {
            cones.push(SupportedConeT::ZeroConeT(m_eq));
        }
        cones.push(SupportedConeT::NonnegativeConeT(rows - m_eq));
        let mut workspace = Self {
            solver: None,
            p_pattern: p,
            a_pattern: a,
            cones,
            n,
            m,
            mode,
            eq_rows,
            jac_pattern: if mode == QpMode::Penalty {
                jac_pattern.to_vec()
            } else {
                Vec::new()
            },
            p_values: vec![0.0; p_nnz],
            a_values,
            jac_map,
            q: vec![0.0; vars],
            b: vec![0.0; rows],
            upper_rows,
            lower_rows,
        };
        workspace.take_cached_solver();
        workspace
    }

    /// Solve the QP `min ½dᵀPd + gradᵀd` at `z`. `elastic_weight` is the price of constraint
    /// violation in elastic mode.
    #[allow(clippy::too_many_arguments)]
    fn solve(
        &mut self,
        hessian: &Hessian,
        jac: &[f64],
        grad: &[f64],
        c: &[f64],
        z: &[f64],
        lower: &[f64],
        upper: &[f64],
        tol: f64,
        elastic_weight: f64,
        radius: f64,
        settings: &SqpSettings,
        qp_iterations: &mut usize,
    ) -> Result<QpStep, SqpStatus> {
        let (n, m) = (self.n, self.m);
        let penalty = self.mode == QpMode::Penalty;
        let base = hessian.values.len();
        self.p_values[..base].copy_from_slice(&hessian.values);
        self.p_values[base..].fill(settings.min_curvature);
        self.q[..n].copy_from_slice(grad);
        if penalty {
            // ½w‖Jd + c‖²: P gains wJᵀJ and q gains wJᵀc.
            hessian.add_jtj(&mut self.p_values[..base], jac, elastic_weight);
            for (&(row, col), v) in self.jac_pattern.iter().zip(jac) {
                self.q[col] += elastic_weight * v * c[row];
            }
        } else {
            for (&pos, v) in self.jac_map.iter().zip(jac) {
                self.a_values[pos] = *v;
            }
            self.q[n..].fill(elastic_weight);
            for (b, c) in self.b.iter_mut().zip(c) {
                *b = -c;
            }
        }
        let m_eq = self.eq_rows;
        let step_limit = |i: usize| radius * (upper[i] - lower[i]);
        for (k, &i) in self.upper_rows.iter().enumerate() {
            self.b[m_eq + k] = (upper[i] - z[i]).min(step_limit(i));
        }
        let offset = m_eq + self.upper_rows.len();
        for (k, &i) in self.lower_rows.iter().enumerate() {
            self.b[offset + k] = if i < n {
                (z[i] - lower[i]).min(step_limit(i))
            } else {
                0.0
            };
        }
        let solver = match &mut self.solver {
            Some(solver) => {
                let updated = solver
                    .update_P(&self.p_values)
                    .and_then(|_| solver.update_A(&self.a_values))
                    .and_then(|_| solver.update_q(&self.q))
                    .and_then(|_| solver.update_b(&self.b));
                if updated.is_err() || solver.update_settings(qp_settings(settings, tol)).is_err() {
                    return Err(SqpStatus::QpFailure);
                }
                solver
            }
            None => {
                let built = DefaultSolver::new(
                    &self.p_pattern.to_clarabel(self.p_values.clone()),
                    &self.q,
                    &self.a_pattern.to_clarabel(self.a_values.clone()),
                    &self.b,
                    &self.cones,
                    qp_settings(settings, tol),
                );
                match built {
                    Ok(solver) => self.solver.insert(solver),
                    Err(_) => return Err(SqpStatus::QpFailure),
                }
            }
        };
        solver.solve();
        *qp_iterations += solver.info.iterations as usize;
        tracing::trace!(
            mode = ?self.mode,
            iterations = solver.info.iterations,
            status = ?solver.solution.status,
            "qp"
        );
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(SqpStatus::Infeasible);
            }
            _ => return Err(SqpStatus::QpFailure),
        }
        let sol = &solver.solution;
        let mut nu = vec![0.0; n];
        for (k, &i) in self.upper_rows.iter().enumerate() {
            nu[i] += sol.z[m_eq + k];
        }
        for (k, &i) in self.lower_rows.iter().enumerate() {
            if i < n {
                nu[i] -= sol.z[offset + k];
            }
        }
        let d = sol.x[..n].to_vec();
        let lambda = if penalty {
            // The penalty's multipliers, w(Jd + c).
            let mut r = c.to_vec();
            for (&(row, col), v) in self.jac_pattern.iter().zip(jac) {
                r[row] += v * d[col];
            }
            r.iter().map(|r| elastic_weight * r).collect()
        } else {
            sol.z[..m].to_vec()
        };
        Ok(QpStep {
            d,
            lambda,
            nu,
            elastic: self.mode != QpMode::Plain,
        })
    }
}

fn qp_settings(settings: &SqpSettings, tol: f64) -> DefaultSettings<f64> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        // Equilibration is computed once, from the first QP, and reapplied to every later one;
        // measured over 100 QOC problems, no scaling converges far more reliably (100% vs 80%)
        // than a scaling fitted to the first, atypical iterate.
        .equilibrate_enable(false)
        .input_sparse_dropzeros(false)
        .max_iter(settings.qp_max_iterations)
        .tol_gap_abs(tol)
        .tol_gap_rel(tol)
        .tol_feas(tol)
        .tol_ktratio(tol.max(1e-8))
        // Refining the KKT solves (when enabled) beyond the QP's own tolerance buys nothing.
        .iterative_refinement_enable(settings.qp_iterative_refinement)
        .iterative_refinement_reltol(1e-10)
        .iterative_refinement_abstol(1e-11)
        .max_step_fraction(settings.qp_max_step_fraction)
        .static_regularization_constant(settings.qp_static_regularization)
        .build()
        .expect("QP settings are valid by construction")
}

/// The QP's P: the Lagrangian Hessian blocks plus ρJᵀJ plus a small diagonal, in clarabel's
/// upper-triangular CSC, with a profile Cholesky factorisation to test definiteness.
struct Hessian {
    pattern: CscPattern,
    /// For block k, each structural upper-triangle entry: (r·size + s, its position in P).
    block_map: Vec<Vec<(usize, usize)>>,
    /// Pairs of Jacobian entries in one row, (entry a, entry b, position of their product).
    jtj: Vec<(usize, usize, usize)>,
    diagonal: Vec<usize>,
    values: Vec<f64>,
    rho: f64,
    /// Row i of the lower-triangular profile holds columns first[i]..=i at offset[i].
    first: Vec<usize>,
    offset: Vec<usize>,
    factor: Vec<f64>,
}

impl Hessian {
    fn new(n: usize, layout: &HessianLayout, jac_pattern: &[(usize, usize)]) -> Self {
        let shared = shared_variables(layout, n);
        let local: Vec<Vec<(usize, usize)>> = layout
            .blocks
            .iter()
            .enumerate()
            .map(|(b, vars)| {
                let given = layout.nonzeros.as_ref().map(|nz| nz[b].as_slice());
                block_structure(vars.len(), &shared[b], given)
            })
            .collect();
        let mut entries: Vec<(usize, usize)> = (0..n).map(|i| (i, i)).collect();
        for (block, local) in layout.blocks.iter().zip(&local) {
            for &(r, s) in local {
                let (vr, vs) = (block[r], block[s]);
                entries.push((vr.min(vs), vr.max(vs)));
            }
        }
        let mut rows: Vec<Vec<(usize, usize)>> = Vec::new();
        for (k, &(row, col)) in jac_pattern.iter().enumerate() {
            if rows.len() <= row {
                rows.resize(row + 1, Vec::new());
            }
            rows[row].push((k, col));
        }
        for row in &rows {
            for (i, &(_, a)) in row.iter().enumerate() {
                for &(_, b) in &row[i..] {
                    entries.push((a.min(b), a.max(b)));
                }
            }
        }
        let pattern = csc_from_entries(n, n, &mut entries);
        let block_map = layout
            .blocks
            .iter()
            .zip(&local)
            .map(|(block, local)| {
                let k = block.len();
                local
                    .iter()
                    .map(|&(r, s)| {
                        let (vr, vs) = (block[r], block[s]);
                        (r * k + s, pattern.position(vr.min(vs), vr.max(vs)))
                    })
                    .collect()
            })
            .collect();
        let mut jtj = Vec::new();
        for row in &rows {
            for (i, &(ka, a)) in row.iter().enumerate() {
                for &(kb, b) in &row[i..] {
                    jtj.push((ka, kb, pattern.position(a.min(b), a.max(b))));
                }
            }
        }
        let diagonal = (0..n).map(|i| pattern.position(i, i)).collect();
        // Column j of the upper triangle is row j of the lower one; its first row index
        // is where that row's profile starts.
        let first: Vec<usize> = (0..n).map(|j| pattern.rowval[pattern.colptr[j]]).collect();
        let mut offset = Vec::with_capacity(n + 1);
        offset.push(0);
        for (j, &f) in first.iter().enumerate() {
            offset.push(offset[j] + (j - f + 1));
        }
        let factor = vec![0.0; offset[n]];
        let values = vec![0.0; pattern.nnz()];
        Self {
            pattern,
            block_map,
            jtj,
            diagonal,
            values,
            rho: 0.0,
            first,
            offset,
            factor,
        }
    }

    /// P = Σ blocks + ρJᵀJ + diagonal·I.
    fn assemble(
        &mut self,
        blocks: &[Vec<f64>],
        jac: &[f64],
        rho: f64,
        diagonal: f64,
        extra_diagonal: &[f64],
    ) {
        self.rho = rho;
        self.values.fill(0.0);
        for (block, map) in blocks.iter().zip(&self.block_map) {
            for &(e, pos) in map {
                self.values[pos] += block[e];
            }
        }
        for &(a, b, pos) in &self.jtj {
            // Off-diagonal pairs appear once in the upper triangle, as JᵀJ's symmetric entry.
            self.values[pos] += rho * jac[a] * jac[b];
        }
        for (&pos, extra) in self.diagonal.iter().zip(extra_diagonal) {
            self.values[pos] += diagonal + extra;
        }
    }

    /// Profile Cholesky: succeeds exactly when P is positive definite (to rounding).
    fn is_positive_definite(&mut self) -> bool {
        let n = self.first.len();
        self.factor.fill(0.0);
        for j in 0..n {
            for idx in self.pattern.colptr[j]..self.pattern.colptr[j + 1] {
                let i = self.pattern.rowval[idx];
                self.factor[self.offset[j] + (i - self.first[j])] = self.values[idx];
            }
        }
        for i in 0..n {
            let (fi, oi) = (self.first[i], self.offset[i]);
            for j in fi..=i {
                let (fj, oj) = (self.first[j], self.offset[j]);
                let start = fi.max(fj);
                let mut sum = self.factor[oi + (j - fi)];
                for k in start..j {
                    sum -= self.factor[oi + (k - fi)] * self.factor[oj + (k - fj)];
                }
                if j < i {
                    self.factor[oi + (j - fi)] = sum / self.factor[oj + (j - fj)];
                } else if sum > 0.0 && sum.is_finite() {
                    self.factor[oi + (i - fi)] = sum.sqrt();
                } else {
                    return false;
                }
            }
        }
        true
    }

    /// `values += w JᵀJ` on P's pattern.
    fn add_jtj(&self, values: &mut [f64], jac: &[f64], w: f64) {
        for &(a, b, pos) in &self.jtj {
            values[pos] += w * jac[a] * jac[b];
        }
    }

    /// dᵀPd.
    fn quadratic_form(&self, d: &[f64]) -> f64 {
        let mut total = 0.0;
        for j in 0..self.first.len() {
            for idx in self.pattern.colptr[j]..self.pattern.colptr[j + 1] {
                let i = self.pattern.rowval[idx];
                let v = self.values[idx] * d[i] * d[j];
                total += if i == j { v } else { 2.0 * v };
            }
        }
        total
    }
}

/// A sparsity pattern in compressed-column form, before values are attached.
struct CscPattern {
    rows: usize,
    cols: usize,
    colptr: Vec<usize>,
    rowval: Vec<usize>,
}

fn csc_from_entries(rows: usize, cols: usize, entries: &mut Vec<(usize, usize)>) -> CscPattern {
    entries.sort_unstable_by_key(|&(r, c)| (c, r));
    entries.dedup();
    let mut colptr = vec![0; cols + 1];
    for &(_, c) in entries.iter() {
        colptr[c + 1] += 1;
    }
    for c in 0..cols {
        colptr[c + 1] += colptr[c];
    }
    CscPattern {
        rows,
        cols,
        colptr,
        rowval: entries.iter().map(|&(r, _)| r).collect(),
    }
}

impl CscPattern {
    fn entries(&self) -> Vec<(usize, usize)> {
        (0..self.cols)
            .flat_map(|c| {
                self.rowval[self.colptr[c]..self.colptr[c + 1]]
                    .iter()
                    .map(move |&r| (r, c))
            })
            .collect()
    }

    fn nnz(&self) -> usize {
        self.rowval.len()
    }

    fn position(&self, row: usize, col: usize) -> usize {
        let range = self.colptr[col]..self.colptr[col + 1];
        let offset = self.rowval[range.clone()]
            .binary_search(&row)
            .expect("entry belongs to the pattern");
        range.start + offset
    }

    fn to_clarabel(&self, values: Vec<f64>) -> CscMatrix<f64> {
        CscMatrix::new(
            self.rows,
            self.cols,
            self.colptr.clone(),
            self.rowval.clone(),
            values,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A banana valley cut by a circle: min (z0 − 3)² + 10 (z1 − z0²)² s.t. z0² + z1² = 4,
    /// 0 ≤ z0 ≤ 10. Its Lagrangian Hessian is indefinite away from the solution.
    struct Circle;

    impl Nlp for Circle {
        fn num_variables(&self) -> usize {
            2
        }
        fn num_constraints(&self) -> usize {
            1
        }
        fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
            lower.copy_from_slice(&[0.0, f64::NEG_INFINITY]);
            upper.copy_from_slice(&[10.0, f64::INFINITY]);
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
        let result = solve(&Circle, &[4.0, -3.0], &SqpSettings::default());
        assert_eq!(result.status, SqpStatus::Converged, "{result:?}");
        let z = &result.z;
        assert!((z[0] * z[0] + z[1] * z[1] - 4.0).abs() < 1e-9);
        assert!(result.residuals.stationarity < 1e-6);
        // Stationarity of the Lagrangian holds with the reported multiplier.
        let mut g = [0.0; 2];
        Circle.gradient(z, &mut g);
        let l = result.lambda[0];
        assert!((g[0] + 2.0 * z[0] * l + result.bound_multipliers[0]).abs() < 1e-5);
        assert!((g[1] + 2.0 * z[1] * l).abs() < 1e-5);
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
                .build();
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
