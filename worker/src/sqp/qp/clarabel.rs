//! The general QP backend: clarabel.

use super::{QpError, QpMode, QpSolver, QpStep, Subproblem, penalty_multipliers};
use crate::sqp::hessian::{CscPattern, csc_from_entries};
use crate::sqp::settings::SqpSettings;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// One problem's QP in clarabel form, kept across iterations so that only values change.
///
/// When a linearisation is infeasible, a restoration QP takes over: by default the penalty
/// QP ([`QpMode::Penalty`]: no equality rows, `½ w ‖J d + c‖²` in the objective, a
/// Gauss–Newton step inside the trust region); if that stalls, the elastic QP (as SNOPT
/// does), where the equalities become `J d + c = p − n` with `p, n ≥ 0` charged
/// `weight · Σ(p + n)`. Both always have a solution and drive the violation down.
pub(in crate::sqp) struct ClarabelQp {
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

/// The structure of a QP: two with equal keys differ only in their values.
#[derive(PartialEq)]
struct QpKey {
    mode: QpMode,
    p: (Vec<usize>, Vec<usize>),
    a: (Vec<usize>, Vec<usize>),
    upper_rows: Vec<usize>,
    lower_rows: Vec<usize>,
}

/// clarabel solvers left by finished NLP solves, by QP structure: the next NLP of the same
/// structure (every trajectory of a bench or a dataset) takes one over through its
/// data-update API instead of building a new one (a symbolic factorisation, ≈ 4.5 M
/// instructions, 5% of a QOC solve). Part of the thread's [`crate::sqp::workspace`].
#[derive(Default)]
pub(in crate::sqp) struct ClarabelSolvers {
    solvers: Vec<(QpKey, DefaultSolver<f64>)>,
}

/// Solvers kept per thread (plain, penalty, elastic QPs of one or two problem sizes).
const SOLVER_CACHE_SIZE: usize = 6;

impl ClarabelSolvers {
    /// A solver of `qp`'s structure, if one is left.
    fn take(&mut self, qp: &ClarabelQp) -> Option<DefaultSolver<f64>> {
        let found = self
            .solvers
            .iter()
            .position(|(key, _)| qp.key_matches(key))?;
        Some(self.solvers.swap_remove(found).1)
    }

    /// Keep `solver`, dropping the oldest kept one where the cache is full.
    fn keep(&mut self, key: QpKey, solver: DefaultSolver<f64>) {
        if self.solvers.len() >= SOLVER_CACHE_SIZE {
            self.solvers.remove(0);
        }
        self.solvers.push((key, solver));
    }
}

impl ClarabelQp {
    fn key_matches(&self, key: &QpKey) -> bool {
        key.mode == self.mode
            && key.p.0 == self.p_pattern.colptr
            && key.p.1 == self.p_pattern.rowval
            && key.a.0 == self.a_pattern.colptr
            && key.a.1 == self.a_pattern.rowval
            && key.upper_rows == self.upper_rows
            && key.lower_rows == self.lower_rows
    }

    /// Leave the solver, if one was built, to `solvers` for the next QP of this structure.
    pub(in crate::sqp) fn retire(self, solvers: &mut ClarabelSolvers) {
        let Some(solver) = self.solver else {
            return;
        };
        let key = QpKey {
            mode: self.mode,
            p: (self.p_pattern.colptr, self.p_pattern.rowval),
            a: (self.a_pattern.colptr, self.a_pattern.rowval),
            upper_rows: self.upper_rows,
            lower_rows: self.lower_rows,
        };
        solvers.keep(key, solver);
    }
}

impl ClarabelQp {
    /// The workspace of `qp`'s structure: its Hessian's and Jacobian's patterns, and which
    /// sides of its step box are finite.
    pub(in crate::sqp) fn new(
        n: usize,
        m: usize,
        qp: &Subproblem<'_>,
        mode: QpMode,
        solvers: &mut ClarabelSolvers,
    ) -> Self {
        let (hessian, jac_pattern) = (qp.hessian, qp.jac_pattern);
        let (lower, upper) = (qp.lower, qp.upper);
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
            p_values: vec![0.0; p_nnz],
            a_values,
            jac_map,
            q: vec![0.0; vars],
            b: vec![0.0; rows],
            upper_rows,
            lower_rows,
        };
        workspace.solver = solvers.take(&workspace);
        workspace
    }
}

impl QpSolver for ClarabelQp {
    fn solve(&mut self, qp: &Subproblem<'_>, settings: &SqpSettings) -> Result<QpStep, QpError> {
        let (n, m) = (self.n, self.m);
        let tol = qp.tol;
        let penalty = self.mode == QpMode::Penalty;
        let base = qp.hessian.values.len();
        self.p_values[..base].copy_from_slice(&qp.hessian.values);
        self.p_values[base..].fill(settings.min_curvature);
        self.q[..n].copy_from_slice(qp.q);
        if penalty {
            // ½w‖Jd + c‖²: P gains wJᵀJ and q gains wJᵀc.
            qp.hessian
                .add_jtj(&mut self.p_values[..base], qp.jac, qp.weight);
            for (&(row, col), v) in qp.jac_pattern.iter().zip(qp.jac) {
                self.q[col] += qp.weight * v * qp.c[row];
            }
        } else {
            for (&pos, v) in self.jac_map.iter().zip(qp.jac) {
                self.a_values[pos] = *v;
            }
            self.q[n..].fill(qp.weight);
            for (b, c) in self.b.iter_mut().zip(qp.c) {
                *b = -c;
            }
        }
        let m_eq = self.eq_rows;
        for (k, &i) in self.upper_rows.iter().enumerate() {
            self.b[m_eq + k] = qp.upper[i];
        }
        let offset = m_eq + self.upper_rows.len();
        for (k, &i) in self.lower_rows.iter().enumerate() {
            self.b[offset + k] = if i < n { -qp.lower[i] } else { 0.0 };
        }
        let solver = match &mut self.solver {
            Some(solver) => {
                let updated = solver
                    .update_P(&self.p_values)
                    .and_then(|_| solver.update_A(&self.a_values))
                    .and_then(|_| solver.update_q(&self.q))
                    .and_then(|_| solver.update_b(&self.b));
                if updated.is_err() || solver.update_settings(qp_settings(settings, tol)).is_err() {
                    return Err(QpError::Failed);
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
                    Err(_) => return Err(QpError::Failed),
                }
            }
        };
        solver.solve();
        tracing::trace!(
            mode = ?self.mode,
            iterations = solver.info.iterations,
            status = ?solver.solution.status,
            "qp"
        );
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(QpError::Infeasible);
            }
            _ => return Err(QpError::Failed),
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
            penalty_multipliers(qp, &d)
        } else {
            sol.z[..m].to_vec()
        };
        Ok(QpStep {
            d,
            lambda,
            nu,
            elastic: self.mode != QpMode::Plain,
            iterations: solver.info.iterations as usize,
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
        // Refinement costs a third of the work and changes no iteration count (docs/TUNING.md).
        .iterative_refinement_enable(false)
        .max_step_fraction(settings.qp_max_step_fraction)
        .static_regularization_constant(settings.qp_static_regularization)
        .build()
        .expect("QP settings are valid by construction")
}
