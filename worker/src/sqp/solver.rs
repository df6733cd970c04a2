//! The SQP main loop.

use super::hessian::{Hessian, convexify, shared_variables};
use super::merit::merit_along;
use super::qp::clarabel::ClarabelSolvers;
use super::qp::{Backends, QpError, QpMode, QpStep, Structured, Subproblem};
use super::workspace::{self, SqpStructure, StructureKey};
use super::{KktResiduals, Nlp, SqpResult, SqpSettings, SqpStatus, norm_inf};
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

/// The SQP's steps, each iteration: the Hessian made definite → the QP (a restoration QP
/// where the linearisation is infeasible) → the merit's slope and penalty → the line search
/// → the update and the termination test.
fn solve_counting(
    nlp: &dyn Nlp,
    z0: &[f64],
    lambda0: Option<&[f64]>,
    settings: &SqpSettings,
    counters: &mut Counters,
) -> SqpResult {
    let start = Instant::now();
    let key = StructureKey::of(nlp);
    let mut workspace = workspace::check_out_sqp();
    let structure = workspace.structure_for(&key);
    let (mut qps, hessian) = Qps::new(&key, structure, &mut workspace.clarabel);
    let mut sqp = Sqp::start(nlp, z0, lambda0, settings, &key, hessian);
    let (status, iterations) = sqp.iterate(&mut qps, counters);
    let (result, hessian) = sqp.finish(status, iterations, start);
    let structure = qps.retire(hessian);
    workspace.keep_structure(key, structure);
    workspace::check_in_sqp(workspace);
    result
}

/// The QP backends of one solve, by mode, and the clarabel solvers they draw on.
struct Qps<'w> {
    plain: Backends,
    elastic: Backends,
    penalty: Backends,
    solvers: &'w mut ClarabelSolvers,
}

impl<'w> Qps<'w> {
    /// The backends an earlier solve of this structure kept, or new and untried; and the
    /// Hessian's pattern.
    fn new(
        key: &StructureKey,
        structure: Option<SqpStructure>,
        solvers: &'w mut ClarabelSolvers,
    ) -> (Self, Hessian) {
        let (hessian, plain, penalty) = match structure {
            Some(s) => (s.hessian, s.plain, s.penalty),
            None => (
                Hessian::new(key.n, &key.layout, &key.jac_pattern),
                Structured::Untried,
                Structured::Untried,
            ),
        };
        let (n, m) = (key.n, key.m);
        let qps = Self {
            plain: Backends::new(QpMode::Plain, n, m, plain),
            elastic: Backends::new(QpMode::Elastic, n, m, Structured::Untried),
            penalty: Backends::new(QpMode::Penalty, n, m, penalty),
            solvers,
        };
        (qps, hessian)
    }

    /// What the next solve of this structure takes over; clarabel's solvers back to the
    /// workspace.
    fn retire(self, hessian: Hessian) -> SqpStructure {
        let plain = self.plain.retire(self.solvers);
        let penalty = self.penalty.retire(self.solvers);
        self.elastic.retire(self.solvers);
        SqpStructure {
            hessian,
            plain,
            penalty,
        }
    }

    /// Solve `qp` with the backends of `mode`.
    fn solve(
        &mut self,
        mode: QpMode,
        qp: &Subproblem<'_>,
        settings: &SqpSettings,
        counters: &mut Counters,
    ) -> Result<QpStep, QpError> {
        let backends = match mode {
            QpMode::Plain => &mut self.plain,
            QpMode::Elastic => &mut self.elastic,
            QpMode::Penalty => &mut self.penalty,
        };
        backends.solve(qp, settings, &mut counters.qp_fallbacks, self.solvers)
    }
}

/// One SQP solve's problem data, iterate and globalisation.
struct Sqp<'a> {
    nlp: &'a dyn Nlp,
    settings: &'a SqpSettings,
    jac_pattern: &'a [(usize, usize)],
    lower: Vec<f64>,
    upper: Vec<f64>,
    /// Which variables of each Hessian block other blocks share (for the convexification).
    shared: Vec<Vec<bool>>,
    blocks: Vec<Vec<f64>>,
    hessian: Hessian,
    it: Iterate,
    glob: Globalisation,
    /// The QP's linear term and step box.
    q: Vec<f64>,
    step_lower: Vec<f64>,
    step_upper: Vec<f64>,
    /// The line search's trial points and their constraint values.
    trial_z: Vec<f64>,
    trial_c: Vec<f64>,
    extended_z: Vec<f64>,
    extended_c: Vec<f64>,
}

/// What the line search accepted: the step length, f and the merit there.
struct Accepted {
    alpha: f64,
    f: f64,
    merit: f64,
}

impl<'a> Sqp<'a> {
    /// The start projected into the bounds, evaluated, with `lambda0` or zero multipliers.
    fn start(
        nlp: &'a dyn Nlp,
        z0: &[f64],
        lambda0: Option<&[f64]>,
        settings: &'a SqpSettings,
        key: &'a StructureKey,
        hessian: Hessian,
    ) -> Self {
        let (n, m) = (key.n, key.m);
        let mut lower = vec![0.0; n];
        let mut upper = vec![0.0; n];
        nlp.bounds(&mut lower, &mut upper);
        let jac_pattern = &key.jac_pattern[..];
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
        it.update_residuals(jac_pattern, &lower, &upper);
        Self {
            nlp,
            settings,
            jac_pattern,
            shared: shared_variables(&key.layout, n),
            blocks: key
                .layout
                .blocks
                .iter()
                .map(|b| vec![0.0; b.len() * b.len()])
                .collect(),
            hessian,
            lower,
            upper,
            it,
            glob: Globalisation {
                rho_augmentation: settings.augmentation_initial,
                delta: 0.0,
                radius: settings.trust_radius_initial,
                rho: 0.0,
                restorations: 0,
                restoration_feasibility: f64::INFINITY,
                stalls: 0,
            },
            q: vec![0.0; n],
            step_lower: vec![0.0; n],
            step_upper: vec![0.0; n],
            trial_z: vec![0.0; n],
            trial_c: vec![0.0; m],
            extended_z: vec![0.0; n],
            extended_c: vec![0.0; m],
        }
    }

    /// The iterations; the status and the iterations taken.
    fn iterate(&mut self, qps: &mut Qps<'_>, counters: &mut Counters) -> (SqpStatus, usize) {
        let settings = self.settings;
        for iteration in 0..settings.max_iterations {
            let exact = self.definite_hessian(qps);
            let qp_tol = self.qp_tolerance();
            self.linearise();
            let (step, plain_step) = match self.qp_step(iteration, qp_tol, qps, counters) {
                Ok(step) => step,
                Err(status) => return (status, iteration),
            };
            let (step, slope) = self.tighten(step, plain_step, qp_tol, qps, counters);
            let (slope, merit0) = self.update_penalty(slope);
            let Some(accepted) = self.line_search(&step, slope, merit0) else {
                return (SqpStatus::LineSearchFailure, iteration + 1);
            };
            self.trace_step(iteration, &step, &accepted, (exact, slope, merit0));
            self.take_step(&step, &accepted);
            if self.it.converged(settings) {
                return (SqpStatus::Converged, iteration + 1);
            }
        }
        (SqpStatus::IterationLimit, settings.max_iterations)
    }

    /// The Lagrangian's Hessian at the iterate, made positive definite for the QP (see
    /// [`Sqp::augment`] and [`Sqp::correct_inertia`]); false where only the convexified
    /// blocks did. ρ and δ start the next iteration lower.
    fn definite_hessian(&mut self, qps: &mut Qps<'_>) -> bool {
        let settings = self.settings;
        self.nlp
            .hessian_values(&self.it.z, 1.0, &self.it.lambda, &mut self.blocks);
        self.hold_bounds();
        let mut delta_try = self.glob.delta;
        let passed = self.augment(qps, delta_try);
        let exact = passed || self.correct_inertia(qps, &mut delta_try);
        self.glob.rho_augmentation =
            (0.5 * self.glob.rho_augmentation).max(settings.augmentation_initial);
        // A fraction of δ carries over: measured, restarting δ from zero each iteration
        // loses convergence (QOC 96% vs 100% first try, TOC 80% vs 100%).
        self.glob.delta = if delta_try > settings.regularization_initial {
            delta_try / settings.regularization_decay
        } else {
            0.0
        };
        exact
    }

    /// While a bound holds its variable, the QP keeps that variable's step at zero, so the
    /// Lagrangian's curvature there (TOC's thrust against pitch) does not matter; left
    /// negative, it makes the inertia correction add δ on every variable, which damps the
    /// free ones into slow, zig-zagging end games. Curvature on the held variables alone
    /// leaves the step as it is while the bounds hold.
    fn hold_bounds(&mut self) {
        let (lower, upper, it) = (&self.lower, &self.upper, &self.it);
        for i in 0..lower.len() {
            let near = |distance: f64| distance <= BOUND_HOLD * (upper[i] - lower[i]).min(1.0);
            let held = (it.nu[i] > 0.0 && near(upper[i] - it.z[i]))
                || (it.nu[i] < 0.0 && near(it.z[i] - lower[i]));
            self.hessian.held[i] = if held {
                self.settings.active_bound_curvature
            } else {
                0.0
            };
        }
    }

    /// Assemble P = exact Hessian + ρJᵀJ + (min curvature + δ)I and test it for definiteness
    /// (by the structured factorisation where the plain QP has it).
    fn definite(&mut self, qps: &mut Qps<'_>, rho: f64, delta: f64) -> bool {
        let settings = self.settings;
        self.hessian.assemble(
            &self.blocks,
            &self.it.jac,
            rho,
            settings.min_curvature + delta,
        );
        qps.plain
            .is_positive_definite(&self.hessian, settings)
            .unwrap_or_else(|| self.hessian.is_positive_definite())
    }

    /// The exact Hessian plus ρJᵀJ, with ρ raised towards its cap until P is definite;
    /// whether it is, P then assembled with the ρ found.
    ///
    /// P grows with ρ (JᵀJ ⪰ 0), so along the ladder ρ, 10ρ, … up to the cap the
    /// factorisations fail up to some rung and succeed from there: the cap says whether any
    /// rung will do, and bisection finds the first, as climbing rung by rung would, in a few
    /// tests instead of up to seven.
    fn augment(&mut self, qps: &mut Qps<'_>, delta: f64) -> bool {
        let settings = self.settings;
        let rho = self.glob.rho_augmentation;
        if self.definite(qps, rho, delta) {
            return true;
        }
        if rho >= settings.augmentation_max {
            return false;
        }
        let rung = |k: usize| (0..k).fold(rho, |r, _| (10.0 * r).min(settings.augmentation_max));
        let top = (1..)
            .find(|&k| rung(k) >= settings.augmentation_max)
            .expect("the ladder reaches its cap");
        if !self.definite(qps, rung(top), delta) {
            self.glob.rho_augmentation = settings.augmentation_max;
            return false;
        }
        let (mut failing, mut passing) = (0, top);
        let mut assembled = top;
        while passing - failing > 1 {
            let mid = (failing + passing) / 2;
            assembled = mid;
            if self.definite(qps, rung(mid), delta) {
                passing = mid;
            } else {
                failing = mid;
            }
        }
        if assembled != passing {
            self.hessian.assemble(
                &self.blocks,
                &self.it.jac,
                rung(passing),
                settings.min_curvature + delta,
            );
        }
        self.glob.rho_augmentation = rung(passing);
        true
    }

    /// δ on every variable (the inertia correction of IPOPT), grown until P is definite;
    /// convexified blocks when even the largest δ fails (then false: the Hessian is not the
    /// exact one).
    fn correct_inertia(&mut self, qps: &mut Qps<'_>, delta_try: &mut f64) -> bool {
        let settings = self.settings;
        while *delta_try < settings.regularization_max {
            *delta_try = if *delta_try == 0.0 {
                (self.glob.delta / settings.regularization_decay)
                    .max(settings.regularization_initial)
            } else {
                settings.regularization_growth * *delta_try
            };
            if self.definite(qps, self.glob.rho_augmentation, *delta_try) {
                return true;
            }
        }
        for (block, shared) in self.blocks.iter_mut().zip(&self.shared) {
            convexify(
                block,
                shared.len(),
                shared,
                settings.convexification,
                settings.min_curvature,
            );
        }
        self.hessian.assemble(
            &self.blocks,
            &self.it.jac,
            self.glob.rho_augmentation,
            settings.min_curvature,
        );
        false
    }

    /// The QPs' tolerance, tightening with the KKT residual: rough early, exact at the end.
    fn qp_tolerance(&self) -> f64 {
        let settings = self.settings;
        let r = &self.it.residuals;
        let kkt = r.feasibility.max(r.stationarity).max(r.complementarity);
        (settings.qp_tol_factor * kkt).clamp(settings.qp_tol_tight, settings.qp_tol_loose)
    }

    /// The QP's linear term and step box.
    ///
    /// ½ρ‖Jd + c‖² vanishes on the QP's feasible set, so adding it changes neither the step
    /// nor the multipliers: P gains ρJᵀJ and the linear term ρJᵀc. The step box: the bounds,
    /// and the trust region on variables bounded both sides.
    fn linearise(&mut self) {
        let it = &self.it;
        self.q.copy_from_slice(&it.grad);
        for (&(row, col), v) in self.jac_pattern.iter().zip(&it.jac) {
            self.q[col] += self.hessian.rho * v * it.c[row];
        }
        for i in 0..self.lower.len() {
            let limit = self.glob.radius * (self.upper[i] - self.lower[i]);
            self.step_lower[i] = -(it.z[i] - self.lower[i]).min(limit);
            self.step_upper[i] = (self.upper[i] - it.z[i]).min(limit);
        }
    }

    /// The subproblem at the iterate, with the restoration's `weight` (0 for the plain QP).
    fn subproblem(&self, weight: f64, tol: f64) -> Subproblem<'_> {
        Subproblem {
            hessian: &self.hessian,
            jac_pattern: self.jac_pattern,
            jac: &self.it.jac,
            q: &self.q,
            c: &self.it.c,
            lower: &self.step_lower,
            upper: &self.step_upper,
            tol,
            weight,
            trust_region_active: self.glob.radius < 1.0,
        }
    }

    /// The plain QP's step, or a restoration step where the linearisation is infeasible;
    /// whether it is the plain one. A first step inside a small trust region from a guess
    /// that violates the constraints is infeasible as a rule, and proving it costs a QP
    /// solve: that one restores at once.
    fn qp_step(
        &mut self,
        iteration: usize,
        qp_tol: f64,
        qps: &mut Qps<'_>,
        counters: &mut Counters,
    ) -> Result<(QpStep, bool), SqpStatus> {
        let settings = self.settings;
        let restore_now = iteration == 0
            && self.glob.radius < 1.0
            && self.it.residuals.feasibility > settings.tol_feasibility;
        let plain = if restore_now {
            Err(QpError::Infeasible)
        } else {
            qps.solve(
                QpMode::Plain,
                &self.subproblem(0.0, qp_tol),
                settings,
                counters,
            )
        };
        let (step, plain_step) = match plain {
            Ok(step) => {
                self.glob.restorations = 0;
                (step, true)
            }
            Err(QpError::Infeasible) => (self.restoration_step(qp_tol, qps, counters)?, false),
            Err(QpError::Stalled | QpError::Failed) => return Err(SqpStatus::QpFailure),
        };
        counters.qp_iterations += step.iterations;
        Ok((step, plain_step))
    }

    /// The restoration QP's step: the Gauss–Newton (penalty) QP first, the elastic QP once
    /// that has not reached a feasible linearisation after a few steps (a fixed quadratic
    /// penalty can stall where c = −λ/w). A restoration step that left ‖c‖ nearly where the
    /// last one did has stalled; too many stalls end the solve, and [`solve_warm`] starts
    /// again with the elastic QP.
    fn restoration_step(
        &mut self,
        qp_tol: f64,
        qps: &mut Qps<'_>,
        counters: &mut Counters,
    ) -> Result<QpStep, SqpStatus> {
        let settings = self.settings;
        let (glob, feasibility) = (&mut self.glob, self.it.residuals.feasibility);
        let penalty = settings.restoration_penalty > 0.0;
        if penalty && glob.restorations > 0 && feasibility > 0.9 * glob.restoration_feasibility {
            glob.stalls += 1;
            if glob.stalls >= settings.restoration_stalls {
                counters.stalled = true;
                return Err(SqpStatus::Infeasible);
            }
        }
        glob.restoration_feasibility = feasibility;
        let scale = norm_inf(&self.it.grad).max(1.0);
        let (mode, weight) = if penalty {
            (QpMode::Penalty, settings.restoration_penalty * scale)
        } else {
            (QpMode::Elastic, settings.elastic_weight * scale)
        };
        match qps.solve(mode, &self.subproblem(weight, qp_tol), settings, counters) {
            Ok(mut step) => {
                if penalty && settings.restoration_keeps_multipliers {
                    step.lambda.copy_from_slice(&self.it.lambda);
                }
                self.glob.restorations += 1;
                Ok(step)
            }
            Err(QpError::Infeasible) => Err(SqpStatus::Infeasible),
            Err(QpError::Stalled | QpError::Failed) => Err(SqpStatus::QpFailure),
        }
    }

    /// The merit's slope along the step, after solving the plain QP again at the tight
    /// tolerance where its surplus would raise ρ.
    ///
    /// The exact plain QP step has gᵀd + dᵀPd − ρ_a‖c‖² − λ_qpᵀc = −νᵀd ≤ 0 (P and q carry
    /// ρ_aJᵀJ and ρ_aJᵀc, and ν pushes d towards the bound it holds). An interior point stops
    /// short of its bounds by its gap, which can make this positive and the merit's slope
    /// with it; near feasibility the penalty that covers it grows as 1/‖c‖² and then cuts
    /// every step to nothing (docs/TUNING.md).
    fn tighten(
        &self,
        mut step: QpStep,
        plain_step: bool,
        qp_tol: f64,
        qps: &mut Qps<'_>,
        counters: &mut Counters,
    ) -> (QpStep, MeritSlope) {
        let settings = self.settings;
        let it = &self.it;
        let mut slope = MeritSlope::along(it, &step, self.jac_pattern, &self.hessian);
        let c_sq: f64 = it.c.iter().map(|v| v * v).sum();
        let surplus = dot(&it.grad, &step.d) + slope.curvature
            - self.hessian.rho * c_sq
            - dot(&step.lambda, &it.c);
        if plain_step
            && qp_tol > settings.qp_tol_tight
            && surplus > 0.0
            && slope.needed() > self.glob.rho
        {
            let exact = self.subproblem(0.0, settings.qp_tol_tight);
            if let Ok(tighter) = qps.solve(QpMode::Plain, &exact, settings, counters) {
                counters.qp_iterations += tighter.iterations;
                step = tighter;
                slope = MeritSlope::along(it, &step, self.jac_pattern, &self.hessian);
            }
        }
        (step, slope)
    }

    /// The merit φ(z, λ) = f + λᵀc + ρ/2 ‖c‖², searched along (d, λ_qp − λ): its penalty ρ
    /// for this step, and its slope and value at the iterate. Its slope is gᵀd + λᵀJd +
    /// (λ_qp − λ)ᵀc + ρ cᵀJd, with Jd = −c except after an elastic step.
    ///
    /// ρ is halved only when far more than needed, since a ρ kept at its largest past value
    /// makes the merit all about feasibility and the steps tiny, while one that follows every
    /// iteration's need oscillates and stalls the line search.
    fn update_penalty(&mut self, slope: MeritSlope) -> (f64, f64) {
        let (glob, it) = (&mut self.glob, &self.it);
        let needed = slope.needed();
        if needed > glob.rho {
            glob.rho = needed;
        } else if needed < 0.25 * glob.rho {
            glob.rho *= 0.5;
        }
        glob.rho = glob
            .rho
            .max(self.settings.merit_penalty_min * it.f.abs().max(1.0));
        let c_sq: f64 = it.c.iter().map(|v| v * v).sum();
        let slope = slope.without_rho + glob.rho * slope.c_jd;
        let merit0 = it.f + dot(&it.lambda, &it.c) + 0.5 * glob.rho * c_sq;
        (slope, merit0)
    }

    /// The merit at `z + α d`, the trial point left in `trial` (or in `extended`).
    fn merit_at(&mut self, step: &QpStep, alpha: f64, extended: bool) -> (f64, f64) {
        let trial = if extended {
            (&mut self.extended_z[..], &mut self.extended_c[..])
        } else {
            (&mut self.trial_z[..], &mut self.trial_c[..])
        };
        merit_along(
            self.nlp,
            &self.it.z,
            &step.d,
            alpha,
            (&self.lower, &self.upper),
            (&self.it.lambda, &step.lambda),
            self.glob.rho,
            trial,
        )
    }

    /// Backtracking (Armijo) on the merit from the full step; a full step that the model
    /// trusts is then tried longer ([`Sqp::extend`]). `None` below the shortest step.
    fn line_search(&mut self, step: &QpStep, slope: f64, merit0: f64) -> Option<Accepted> {
        let settings = self.settings;
        let mut alpha = 1.0;
        // A step at rounding level (a start at the solution) cannot show a merit decrease.
        let negligible = norm_inf(&step.d) <= 1e-12 * norm_inf(&self.it.z).max(1.0);
        let accepted = loop {
            let (f, merit) = self.merit_at(step, alpha, false);
            if negligible
                || (merit.is_finite() && merit <= merit0 + settings.armijo * alpha * slope.min(0.0))
            {
                break Accepted { alpha, f, merit };
            }
            alpha *= 0.5;
            if alpha < settings.min_step {
                return None;
            }
        };
        Some(if alpha == 1.0 && self.glob.radius >= 1.0 && !negligible {
            self.extend(step, accepted)
        } else {
            accepted
        })
    }

    /// A full step that the model trusts but that stops short (flat directions, such as a
    /// bang-bang thrust walking to its bound under δ) is tried longer, bounds clamping it,
    /// doubling while the merit falls.
    fn extend(&mut self, step: &QpStep, mut best: Accepted) -> Accepted {
        let mut longer = 2.0;
        while longer <= self.settings.max_step_extension {
            let (f, merit) = self.merit_at(step, longer, true);
            // NaN counts as no better.
            if merit.partial_cmp(&best.merit) != Some(std::cmp::Ordering::Less) {
                break;
            }
            std::mem::swap(&mut self.trial_z, &mut self.extended_z);
            std::mem::swap(&mut self.trial_c, &mut self.extended_c);
            best = Accepted {
                alpha: longer,
                f,
                merit,
            };
            longer *= 2.0;
        }
        best
    }

    fn trace_step(
        &self,
        iteration: usize,
        step: &QpStep,
        accepted: &Accepted,
        (exact, slope, merit0): (bool, f64, f64),
    ) {
        let glob = &self.glob;
        tracing::trace!(
            iteration,
            qp_iterations = step.iterations,
            alpha = accepted.alpha,
            glob.rho,
            exact,
            augmentation = self.hessian.rho,
            glob.delta,
            glob.radius,
            elastic = step.elastic,
            feasibility = self.it.residuals.feasibility,
            stationarity = self.it.residuals.stationarity,
            ratio = (merit0 - accepted.merit) / (-accepted.alpha * slope),
            step = norm_inf(&step.d),
            "sqp step"
        );
    }

    /// Move to the trial point, the multipliers by min(α, 1) towards the QP's, the trust
    /// region doubled where a full step reached it; the derivatives and residuals there.
    fn take_step(&mut self, step: &QpStep, accepted: &Accepted) {
        let (d, alpha, glob) = (&step.d, accepted.alpha, &mut self.glob);
        let (lower, upper) = (&self.lower, &self.upper);
        let at_limit = (0..d.len()).any(|i| {
            lower[i].is_finite()
                && upper[i].is_finite()
                && d[i].abs() >= 0.99 * glob.radius * (upper[i] - lower[i])
        });
        if alpha == 1.0 && at_limit {
            glob.radius *= 2.0;
        }
        let it = &mut self.it;
        std::mem::swap(&mut it.z, &mut self.trial_z);
        std::mem::swap(&mut it.c, &mut self.trial_c);
        it.f = accepted.f;
        let multiplier_step = alpha.min(1.0);
        for (l, lq) in it.lambda.iter_mut().zip(&step.lambda) {
            *l += multiplier_step * (lq - *l);
        }
        for (v, vq) in it.nu.iter_mut().zip(&step.nu) {
            *v += multiplier_step * (vq - *v);
        }
        self.nlp.gradient(&it.z, &mut it.grad);
        self.nlp.jacobian_values(&it.z, &mut it.jac);
        it.update_residuals(self.jac_pattern, lower, upper);
    }

    /// The result, and the Hessian's pattern for the next solve of this structure.
    fn finish(self, status: SqpStatus, iterations: usize, start: Instant) -> (SqpResult, Hessian) {
        (self.it.finish(status, iterations, start), self.hessian)
    }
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
    fn converged(&self, settings: &SqpSettings) -> bool {
        self.residuals.feasibility <= settings.tol_feasibility
            && self.residuals.stationarity <= settings.tol_stationarity
            && self.residuals.complementarity <= settings.tol_complementarity
    }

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
