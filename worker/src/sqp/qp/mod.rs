//! QP subproblem backends behind one trait, and the choice between them.
//!
//! Every SQP iteration solves `min ½dᵀPd + qᵀd` subject to the linearised constraints and
//! the step box `l ≤ d ≤ u` (the variable bounds intersected with the trust region), in one of
//! three forms ([`QpMode`]). [`QpBackend::Structured`] solves the plain and penalty forms with
//! [`structured::StructuredQp`]; clarabel ([`clarabel::ClarabelQp`]) solves the elastic form,
//! every form of a problem whose structure the structured backend declines, and any QP on
//! which the structured backend fails. While the trust region is active, a plain QP whose
//! primal residual stalls counts as infeasible without clarabel's proof: infeasible
//! linearisations are the rule then, a wrong verdict costs one restoration step, and asking
//! clarabel cost more than that saves. Once the trust region is inactive a stall goes to
//! clarabel: restoration steps in the end game cost convergence (docs/TUNING.md).

pub(super) mod clarabel;
pub(super) mod structured;

use super::hessian::Hessian;
use super::settings::{QpBackend, SqpSettings};

/// Which QP a workspace holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum QpMode {
    /// `J d = −c` as equality rows.
    Plain,
    /// `J d + c = p − n`, `p, n ≥ 0`, charged linearly.
    Elastic,
    /// No equality rows: `½ w ‖J d + c‖²` joins the objective (a Gauss–Newton restoration).
    Penalty,
}

/// The data of one subproblem; the step box is ±∞ where a variable is unbounded.
pub(super) struct Subproblem<'a> {
    pub hessian: &'a Hessian,
    pub jac_pattern: &'a [(usize, usize)],
    pub jac: &'a [f64],
    pub q: &'a [f64],
    pub c: &'a [f64],
    pub lower: &'a [f64],
    pub upper: &'a [f64],
    /// Relative tolerance of the QP's residuals and gap.
    pub tol: f64,
    /// The penalty (penalty mode) or the price of violation (elastic mode).
    pub weight: f64,
    /// Whether a trust region cuts the step box: then an infeasible linearisation is the rule,
    /// and a stalled structured solve is taken for one; otherwise clarabel decides.
    pub trust_region_active: bool,
}

pub(super) struct QpStep {
    pub d: Vec<f64>,
    pub lambda: Vec<f64>,
    pub nu: Vec<f64>,
    /// Whether the step came from the elastic QP (and so may not satisfy J d = −c).
    pub elastic: bool,
    /// Interior-point iterations spent on it.
    pub iterations: usize,
}

/// Why a QP backend gave no step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum QpError {
    /// The linearised constraints have no solution in the step box: clarabel's certificate,
    /// or a stall taken for one while the trust region is active.
    Infeasible,
    /// The structured interior point's primal residual stopped falling: most likely an
    /// infeasible linearisation, but no proof.
    Stalled,
    /// No solution for a numerical reason: the iteration limit, a factorisation that failed,
    /// diverging iterates, an empty step box, or clarabel's own failure.
    Failed,
}

/// A solver of the subproblems of one problem in one [`QpMode`].
pub(super) trait QpSolver {
    fn solve(&mut self, qp: &Subproblem<'_>, settings: &SqpSettings) -> Result<QpStep, QpError>;
}

/// The penalty QP's multipliers of the linearised constraints, w(Jd + c).
fn penalty_multipliers(qp: &Subproblem<'_>, d: &[f64]) -> Vec<f64> {
    let mut r = qp.c.to_vec();
    for (&(row, col), v) in qp.jac_pattern.iter().zip(qp.jac) {
        r[row] += v * d[col];
    }
    r.iter().map(|r| qp.weight * r).collect()
}

/// The structured backend of one mode, as far as it is known.
pub(super) enum Structured {
    /// Not built yet: built at the first QP (or definiteness test) of its mode.
    Untried,
    /// The problem lacks the stage structure: clarabel solves every QP of the mode.
    Declined,
    Ready(Box<structured::StructuredQp>),
}

impl Structured {
    /// The solver, built now if untried; `None` where the structure declines it.
    fn get(
        &mut self,
        n: usize,
        m: usize,
        hessian: &Hessian,
        mode: QpMode,
    ) -> Option<&mut structured::StructuredQp> {
        if let Structured::Untried = self {
            *self = match structured::StructuredQp::new(n, m, hessian, mode) {
                Some(solver) => Structured::Ready(Box::new(solver)),
                None => Structured::Declined,
            };
        }
        match self {
            Structured::Ready(solver) => Some(solver),
            _ => None,
        }
    }
}

/// The backends of one QP mode, each built when first needed.
pub(super) struct Backends {
    mode: QpMode,
    n: usize,
    m: usize,
    structured: Structured,
    clarabel: Option<clarabel::ClarabelQp>,
}

impl Backends {
    /// `structured`: the structured solver of an earlier problem of the same structure, as
    /// [`Backends::retire`] gave it back.
    pub(super) fn new(mode: QpMode, n: usize, m: usize, structured: Structured) -> Self {
        Self {
            mode,
            n,
            m,
            structured,
            clarabel: None,
        }
    }

    /// The structured solver, for the next problem of this structure, and clarabel's solver
    /// back to `solvers`.
    pub(super) fn retire(self, solvers: &mut clarabel::ClarabelSolvers) -> Structured {
        if let Some(clarabel) = self.clarabel {
            clarabel.retire(solvers);
        }
        self.structured
    }

    /// Whether the Hessian is positive definite, by the structured factorisation when the
    /// settings choose that backend and the problem has its structure; `None` otherwise.
    pub(super) fn is_positive_definite(
        &mut self,
        hessian: &Hessian,
        settings: &SqpSettings,
    ) -> Option<bool> {
        if settings.qp_backend != QpBackend::Structured || self.mode == QpMode::Elastic {
            return None;
        }
        let (n, m, mode) = (self.n, self.m, self.mode);
        self.structured
            .get(n, m, hessian, mode)
            .map(|solver| solver.is_positive_definite(hessian))
    }

    /// Solve with the backend `settings` chooses; `fallbacks` counts the QPs handed from the
    /// structured backend to clarabel, whose solvers come from `solvers`. Only
    /// [`QpError::Infeasible`] and [`QpError::Failed`] come back.
    pub(super) fn solve(
        &mut self,
        qp: &Subproblem<'_>,
        settings: &SqpSettings,
        fallbacks: &mut usize,
        solvers: &mut clarabel::ClarabelSolvers,
    ) -> Result<QpStep, QpError> {
        let (n, m, mode) = (self.n, self.m, self.mode);
        let mut spent = None;
        if settings.qp_backend == QpBackend::Structured
            && mode != QpMode::Elastic
            && let Some(solver) = self.structured.get(n, m, qp.hessian, mode)
        {
            match solver.solve(qp, settings) {
                Err(QpError::Stalled) if qp.trust_region_active => {
                    return Err(QpError::Infeasible);
                }
                Err(_) => {
                    *fallbacks += 1;
                    spent = Some(solver.iterations);
                }
                solved => return solved,
            }
        }
        let clarabel = self
            .clarabel
            .get_or_insert_with(|| clarabel::ClarabelQp::new(n, m, qp, mode, solvers));
        clarabel.solve(qp, settings).map(|mut step| {
            step.iterations += spent.unwrap_or(0);
            step
        })
    }
}

#[cfg(test)]
pub(in crate::sqp) mod tests {
    use super::*;
    use crate::sqp::Nlp;
    use crate::transcription::{CostWeights, FinalTimeBounds, HermiteSimpson};
    use rand_chacha::ChaCha8Rng;
    use rand_core::{RngCore, SeedableRng};

    /// A uniform draw in [lo, hi).
    pub(in crate::sqp) fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The QP data of one random SQP iterate of a TOC-like transcription: a perturbed
    /// straight line, random multipliers, the convexified-by-δ Hessian, and a linear term and
    /// constraint offset for which a known step inside the box is feasible.
    struct Random {
        hessian: Hessian,
        jac_pattern: Vec<(usize, usize)>,
        jac: Vec<f64>,
        q: Vec<f64>,
        c: Vec<f64>,
        lower: Vec<f64>,
        upper: Vec<f64>,
    }

    fn random_subproblem(seed: u64) -> Random {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let nlp = HermiteSimpson::new(
            crate::problem::by_name("quadcopter").unwrap(),
            8,
            &[-5.0, 2.0, 0.0, 2.0, 0.1],
            &[0.0; 5],
            CostWeights {
                time: 1.0,
                control_sq: vec![0.5, 0.1],
                control_reference: vec![0.0, 0.0],
            },
            FinalTimeBounds::default(),
        );
        let (n, m) = (nlp.num_variables(), nlp.num_constraints());
        let (mut lo, mut hi) = (vec![0.0; n], vec![0.0; n]);
        nlp.bounds(&mut lo, &mut hi);
        let mut z = crate::ocp::initial_guess(&nlp, 1.0);
        for (i, v) in z.iter_mut().enumerate() {
            let range = if (hi[i] - lo[i]).is_finite() {
                hi[i] - lo[i]
            } else {
                2.0
            };
            *v = (*v + 0.1 * range * uniform(&mut rng, -1.0, 1.0)).clamp(lo[i], hi[i]);
        }
        let lambda: Vec<f64> = (0..m).map(|_| uniform(&mut rng, -3.0, 3.0)).collect();
        let layout = nlp.hessian_layout();
        let jac_pattern = nlp.jacobian_pattern();
        let mut jac = vec![0.0; jac_pattern.len()];
        nlp.jacobian_values(&z, &mut jac);
        let mut blocks: Vec<Vec<f64>> = layout
            .blocks
            .iter()
            .map(|b| vec![0.0; b.len() * b.len()])
            .collect();
        nlp.hessian_values(&z, 1.0, &lambda, &mut blocks);
        let mut hessian = Hessian::new(n, &layout, &jac_pattern);
        let mut delta = 1e-4;
        loop {
            hessian.assemble(&blocks, &jac, 1.0, delta);
            if hessian.is_positive_definite() {
                break;
            }
            delta *= 10.0;
        }
        let radius = uniform(&mut rng, 0.05, 1.0);
        let (mut lower, mut upper) = (vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            let limit = radius * (hi[i] - lo[i]);
            lower[i] = -(z[i] - lo[i]).min(limit);
            upper[i] = (hi[i] - z[i]).min(limit);
        }
        // c = −J d° for a step d° inside the box, so that the plain QP is feasible.
        let inside: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (lower[i].max(-1.0), upper[i].min(1.0));
                a + (b - a) * uniform(&mut rng, 0.1, 0.9)
            })
            .collect();
        let mut c = vec![0.0; m];
        for (&(r, col), v) in jac_pattern.iter().zip(&jac) {
            c[r] -= v * inside[col];
        }
        let q = (0..n).map(|_| uniform(&mut rng, -300.0, 300.0)).collect();
        Random {
            hessian,
            jac_pattern,
            jac,
            q,
            c,
            lower,
            upper,
        }
    }

    #[test]
    fn structured_and_clarabel_give_the_same_qp_solution_on_random_subproblems() {
        let settings = SqpSettings::default();
        for seed in 0..12 {
            let r = random_subproblem(seed);
            let (n, m) = (r.q.len(), r.c.len());
            for mode in [QpMode::Plain, QpMode::Penalty] {
                let qp = Subproblem {
                    hessian: &r.hessian,
                    jac_pattern: &r.jac_pattern,
                    jac: &r.jac,
                    q: &r.q,
                    c: &r.c,
                    lower: &r.lower,
                    upper: &r.upper,
                    tol: 1e-10,
                    weight: 100.0,
                    trust_region_active: true,
                };
                let mut structured = structured::StructuredQp::new(n, m, &r.hessian, mode)
                    .expect("the transcription has the stage structure");
                let a = structured.solve(&qp, &settings).expect("structured solve");
                let b = clarabel::ClarabelQp::new(n, m, &qp, mode, &mut Default::default())
                    .solve(&qp, &settings)
                    .expect("clarabel solve");
                let close = |x: &[f64], y: &[f64], what: &str| {
                    let scale = y.iter().fold(1.0_f64, |s, v| s.max(v.abs()));
                    for (i, (u, v)) in x.iter().zip(y).enumerate() {
                        assert!(
                            (u - v).abs() <= 1e-6 * scale,
                            "seed {seed} {mode:?} {what}[{i}]: structured {u} clarabel {v}"
                        );
                    }
                };
                close(&a.d, &b.d, "d");
                close(&a.lambda, &b.lambda, "lambda");
                close(&a.nu, &b.nu, "nu");
                if mode == QpMode::Plain {
                    // The same QP again starts hot from the bounds the first solve held.
                    let again = structured.solve(&qp, &settings).expect("hot solve");
                    assert!(
                        structured.hot,
                        "seed {seed}: the re-solve took no hot start"
                    );
                    close(&again.d, &b.d, "hot d");
                    close(&again.lambda, &b.lambda, "hot lambda");
                    close(&again.nu, &b.nu, "hot nu");
                    // A QP whose minimiser leaves a held bound: the hot start must give way.
                    let mut lower = r.lower.clone();
                    if let Some(i) = (0..n).find(|&i| a.d[i] < r.lower[i] + 1e-9) {
                        lower[i] -= 1.0;
                        let moved = Subproblem {
                            lower: &lower,
                            ..qp
                        };
                        let cold =
                            clarabel::ClarabelQp::new(n, m, &moved, mode, &mut Default::default())
                                .solve(&moved, &settings)
                                .expect("clarabel solve");
                        let hot = structured.solve(&moved, &settings).expect("moved solve");
                        close(&hot.d, &cold.d, "moved d");
                        close(&hot.nu, &cold.nu, "moved nu");
                    }
                }
                let active =
                    a.d.iter()
                        .zip(&r.upper)
                        .zip(&r.lower)
                        .filter(|((d, u), l)| **d > **u - 1e-6 || **d < **l + 1e-6)
                        .count();
                assert!(
                    active > 0,
                    "seed {seed} {mode:?}: no bound active, a weak test"
                );
            }
        }
    }
}
