//! The structured QP backend: a primal-dual interior point whose Newton systems are solved by
//! a block-tridiagonal-arrow Cholesky factorisation.
//!
//! The subproblem is `min ½dᵀHd + qᵀd` subject to `J d + c = 0` (plain mode; in penalty mode
//! there are no equality rows and `½w‖Jd + c‖²` joins the objective) and `l ≤ d ≤ u`. Only
//! simple bounds are inequalities, so the interior point keeps `d` strictly inside the box and
//! the bound slacks are `d − l` and `u − d` themselves.
//!
//! Each Newton system `[H + Σ, Jᵀ; J, 0]` is regularised to `[H + Σ + εI, Jᵀ; J, −δI]` and
//! reduced, as PIQP's multistage backend does, to the positive definite `Φ = H + Σ + εI +
//! JᵀJ/δ`. Φ has the sparsity of the SQP's Hessian, which already holds every JᵀJ pair (the
//! ρJᵀJ augmentation). With the variables grouped into the Hessian layout's private blocks
//! (the grid points) and the variables shared between blocks (the final time) as a border,
//! Φ is block tridiagonal with an arrow: the collocation rows of an interval couple its
//! three points, so blocks pair up into stages (midpoint, end point) that touch only their
//! neighbours.
//!
//! Storage and work vectors are sized when the backend is built; an interior-point
//! iteration allocates nothing.
//!
//! **Hot start.** In the SQP's end game consecutive QPs hold the same bounds, and a cold
//! interior point spends 5 to 10 factorisations finding them again. A plain solve that
//! converged leaves the sides it held (a multiplier above its slack); the next plain solve
//! first fixes those variables at their new bounds and solves the equality-constrained QP that
//! remains: one factorisation, with `1/ε` on the fixed variables' diagonal in place of Σ, and
//! Newton solves on the exact residuals. The point stands when every free variable lies in its
//! box and every fixed one's multiplier pushes against its bound, which makes it the QP's
//! solution; otherwise the interior point starts cold (docs/TUNING.md, issue 14, fourth pass).

use super::{QpMode, QpSolver, QpStep, Subproblem, penalty_multipliers};
use crate::sqp::hessian::Hessian;
use crate::sqp::settings::SqpSettings;
use crate::sqp::{SqpStatus, norm_inf};

/// Largest border (variables shared by several Hessian blocks): its rows are dense, so a
/// wide border is a dense matrix, which clarabel's sparse LDLᵀ handles better.
const MAX_BORDER: usize = 8;
/// Largest stage the dense kernels are meant for, for the same reason.
const MAX_STAGE: usize = 64;
/// Primal and dual regularisation of the Newton system (ε, δ above).
const PRIMAL_REGULARIZATION: f64 = 1e-10;
const DUAL_REGULARIZATION: f64 = 1e-8;
/// The primal residual must fall below `STALL_PROGRESS` times its value `STALL_WINDOW − 1`
/// iterations earlier, from iteration `STALL_START` on, or the QP counts as infeasible.
const STALL_WINDOW: usize = 4;
const STALL_PROGRESS: f64 = 0.5;
const STALL_START: usize = 6;
/// Fraction of the step to the boundary of the box and of the multipliers' orthant.
const STEP_FRACTION: f64 = 0.995;
/// Regularisation of the bound rows a hot start fixes (ε of its Newton system, as δ for J's).
const FIXED_REGULARIZATION: f64 = 1e-8;
/// Newton solves a hot start may take before it gives way to the interior point, and the
/// relative residual it solves to: the interior point's last iterations overshoot its
/// tolerance, and a step that stops at the tolerance leaves a component along a flat
/// direction that the SQP cannot converge past.
const HOT_START_SOLVES: usize = 5;
const HOT_START_TOL: f64 = 1e-11;

/// Where Φ's stages and border lie in the flat factor storage.
#[derive(Debug, Clone)]
struct Layout {
    /// Variables in factorisation order: stage by stage, then the border.
    order: Vec<usize>,
    /// First position (in `order`) and size of every stage.
    stages: Vec<(usize, usize)>,
    border: usize,
    /// Offsets of each stage's diagonal block D_k (size b_k²), its coupling to the next stage
    /// C_k (b_{k+1} × b_k) and its border rows E_k (border × b_k); then the border block F.
    diag: Vec<usize>,
    next: Vec<usize>,
    edge: Vec<usize>,
    corner: usize,
    len: usize,
    /// Leading columns of each C_k that are structurally zero: a stage's first variables
    /// (the midpoint) do not reach the next stage, and the factorisation keeps those zeros.
    lead: Vec<usize>,
}

impl Layout {
    /// Group the variables into stages and a border, or `None` when Φ's pattern is not
    /// block tridiagonal with a narrow arrow.
    fn new(n: usize, hessian: &Hessian) -> Option<Self> {
        let (atom_of, atoms, is_border) = hessian.stage_atoms(n);
        let border_vars: Vec<usize> = (0..n).filter(|&v| is_border[v]).collect();
        if border_vars.len() > MAX_BORDER || border_vars.len() == n {
            return None;
        }
        // reach[a]: the furthest atom that atom a is coupled to.
        let mut reach: Vec<usize> = (0..atoms.len()).collect();
        for (r, c) in hessian.pattern_entries() {
            if is_border[r] || is_border[c] {
                continue;
            }
            let (a, b) = (atom_of[r], atom_of[c]);
            let (lo, hi) = (a.min(b), a.max(b));
            reach[lo] = reach[lo].max(hi);
        }
        // Each stage holds every atom its predecessor reaches beyond it, so that couplings
        // never skip a stage.
        let mut stage_atoms: Vec<std::ops::Range<usize>> = Vec::new();
        let mut start = 0;
        let mut end = 1;
        while start < atoms.len() {
            stage_atoms.push(start..end);
            let furthest = (start..end).map(|a| reach[a]).max().unwrap_or(start);
            start = end;
            end = (furthest + 1).max(end + 1).min(atoms.len());
        }
        let mut order = Vec::with_capacity(n);
        let mut stages = Vec::with_capacity(stage_atoms.len());
        for range in &stage_atoms {
            let first = order.len();
            for a in range.clone() {
                order.extend_from_slice(&atoms[a]);
            }
            let size = order.len() - first;
            if size > MAX_STAGE {
                return None;
            }
            stages.push((first, size));
        }
        order.extend_from_slice(&border_vars);
        let border = border_vars.len();
        let (mut diag, mut next, mut edge) = (Vec::new(), Vec::new(), Vec::new());
        let mut len = 0;
        for (k, &(_, b)) in stages.iter().enumerate() {
            diag.push(len);
            len += b * b;
            next.push(len);
            len += stages.get(k + 1).map_or(0, |&(_, b1)| b1 * b);
            edge.push(len);
            len += border * b;
        }
        let corner = len;
        len += border * border;
        Some(Self {
            order,
            stages,
            border,
            diag,
            next,
            edge,
            corner,
            len,
            lead: Vec::new(),
        })
    }

    /// Position in the factor storage of the lower-triangle entry of variables at positions
    /// `i` and `j` of `order`, or `None` if the layout has no room for it.
    fn position(&self, i: usize, j: usize, stage_of: &[usize]) -> Option<usize> {
        let (i, j) = (i.max(j), i.min(j));
        let nb = self.order.len() - self.border;
        if j >= nb {
            let (bi, bj) = (i - nb, j - nb);
            return Some(self.corner + bi * self.border + bj);
        }
        let sj = stage_of[j];
        let (first_j, bj) = self.stages[sj];
        let lj = j - first_j;
        if i >= nb {
            return Some(self.edge[sj] + (i - nb) * bj + lj);
        }
        let si = stage_of[i];
        let (first_i, bi) = self.stages[si];
        let li = i - first_i;
        if si == sj {
            Some(self.diag[si] + li * bi + lj)
        } else if si == sj + 1 {
            Some(self.next[sj] + li * bj + lj)
        } else {
            None
        }
    }
}

/// The structured interior point of one problem size and QP mode.
pub(in crate::sqp) struct StructuredQp {
    mode: QpMode,
    layout: Layout,
    /// For each entry of the Hessian's upper-triangle storage, its position in the factor.
    map: Vec<usize>,
    /// The Hessian's JᵀJ pairs with their stage slots: (entry a, entry b, slot), so that
    /// [`StructuredQp::load_base`] streams one compact list.
    jtj: Vec<[u32; 3]>,
    /// Factor positions of the diagonal, in `layout.order`.
    diagonal: Vec<usize>,
    /// The Hessian's values with the JᵀJ term of this mode, and Φ without Σ.
    base: Vec<f64>,
    factor: Vec<f64>,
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
    /// A right-hand side in factorisation order.
    permuted: Vec<f64>,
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
    /// The Jacobian's pattern as rows and columns, in u32: its four products an iteration are
    /// bound by their index loads.
    jac_rows: Vec<u32>,
    jac_cols: Vec<u32>,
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
            permuted: v(n),
            inv_lower: v(n),
            inv_upper: v(n),
            dual_push: v(n),
            lower_side: Vec::with_capacity(n),
            upper_side: Vec::with_capacity(n),
            jac_rows: Vec::new(),
            jac_cols: Vec::new(),
            fixed_nu: v(n),
            fixed_gap: v(n),
        }
    }
}

impl Work {
    /// The Jacobian's indices, on the first solve of the pattern.
    fn index_jacobian(&mut self, pattern: &[(usize, usize)]) {
        if self.jac_rows.len() != pattern.len() {
            self.jac_rows = pattern.iter().map(|&(r, _)| r as u32).collect();
            self.jac_cols = pattern.iter().map(|&(_, c)| c as u32).collect();
        }
    }

    /// `r_primal = Jx + c` (from `jx`), `r_dual += Jᵀy`, and `dual_push = Jᵀ rhs_y / δ` for
    /// the Newton systems' `rhs_y = −r_primal`: one pass over the pattern for both products.
    fn equality_residuals(&mut self, c: &[f64], jac: &[f64]) {
        for ((r, jx), c) in self.r_primal.iter_mut().zip(&self.jx).zip(c) {
            *r = jx + c;
        }
        self.dual_push.fill(0.0);
        for ((&row, &col), v) in self.jac_rows.iter().zip(&self.jac_cols).zip(jac) {
            let (row, col) = (row as usize, col as usize);
            self.r_dual[col] += v * self.y[row];
            self.dual_push[col] -= v * self.r_primal[row] * (1.0 / DUAL_REGULARIZATION);
        }
    }
}

impl StructuredQp {
    /// `None` when the problem's structure does not fit (see [`Layout::new`]); clarabel then
    /// solves its QPs.
    pub(in crate::sqp) fn new(n: usize, m: usize, hessian: &Hessian, mode: QpMode) -> Option<Self> {
        debug_assert!(mode != QpMode::Elastic, "elastic QPs are clarabel's");
        let layout = Layout::new(n, hessian)?;
        let nb = n - layout.border;
        let mut position_of = vec![0; n];
        for (p, &v) in layout.order.iter().enumerate() {
            position_of[v] = p;
        }
        let mut stage_of = vec![0; nb];
        for (k, &(first, size)) in layout.stages.iter().enumerate() {
            stage_of[first..first + size].fill(k);
        }
        let map = hessian
            .pattern_entries()
            .map(|(r, c)| layout.position(position_of[r], position_of[c], &stage_of))
            .collect::<Option<Vec<usize>>>()?;
        let diagonal = (0..n)
            .map(|p| layout.position(p, p, &stage_of))
            .collect::<Option<Vec<usize>>>()?;
        let jtj = hessian
            .jtj_pairs()
            .map(|(a, b, pos)| [a, b, map[pos]].map(|i| i as u32))
            .collect();
        let mut layout = layout;
        layout.lead = layout.stages.iter().map(|&(_, b)| b).collect();
        for (r, c) in hessian.pattern_entries() {
            let (i, j) = (position_of[r], position_of[c]);
            let (i, j) = (i.max(j), i.min(j));
            if i < nb && stage_of[i] == stage_of[j] + 1 {
                let k = stage_of[j];
                layout.lead[k] = layout.lead[k].min(j - layout.stages[k].0);
            }
        }
        let storage = layout.len;
        tracing::debug!(
            ?mode,
            stages = ?layout.stages.iter().map(|s| s.1).collect::<Vec<_>>(),
            border = layout.border,
            storage,
            "structured qp"
        );
        Some(Self {
            mode,
            layout,
            map,
            jtj,
            diagonal,
            base: vec![0.0; storage],
            factor: vec![0.0; storage],
            work: Work::new(n, if mode == QpMode::Plain { m } else { 0 }, m),
            active: Vec::new(),
            iterations: 0,
            hot: false,
        })
    }

    /// Whether the Hessian alone is positive definite, by the stage factorisation (far cheaper
    /// than a profile Cholesky over the arrow).
    pub(super) fn is_positive_definite(&mut self, hessian: &Hessian) -> bool {
        self.scatter(hessian);
        self.work.sigma.fill(0.0);
        self.factorise()
    }

    /// `base` = the Hessian's values in their stage slots, zero elsewhere.
    fn scatter(&mut self, hessian: &Hessian) {
        self.base.fill(0.0);
        for (&pos, v) in self.map.iter().zip(&hessian.values) {
            self.base[pos] += v;
        }
    }

    /// Φ without Σ: the Hessian plus `jtj_weight`·JᵀJ, scattered into the stage blocks.
    ///
    /// Every entry of P has a slot of its own (`map` is one-to-one), so the sums are P's entry
    /// then its JᵀJ terms in order, as if P and JᵀJ were added first.
    fn load_base(&mut self, hessian: &Hessian, jac: &[f64], jtj_weight: f64) {
        self.scatter(hessian);
        for &[a, b, slot] in &self.jtj {
            self.base[slot as usize] += jtj_weight * jac[a as usize] * jac[b as usize];
        }
    }

    /// Factorise the Newton system `[H + Σ + εI, Jᵀ; J, −δI]` of another interior point (the
    /// NLP's, [`crate::sqp::interior_point`]) with this backend's reduction; false when
    /// `H + Σ` is not positive definite on the null space of J, i.e. when the system's
    /// inertia is not (n, m, 0): Φ is the Schur complement of its −δI block.
    pub(in crate::sqp) fn factorise_newton(
        &mut self,
        hessian: &Hessian,
        jac: &[f64],
        sigma: &[f64],
        jac_pattern: &[(usize, usize)],
    ) -> bool {
        self.work.index_jacobian(jac_pattern);
        self.load_base(hessian, jac, 1.0 / DUAL_REGULARIZATION);
        self.work.sigma.copy_from_slice(sigma);
        self.factorise()
    }

    /// Solve the system of the last [`StructuredQp::factorise_newton`] for the right-hand
    /// side `(rhs_x, rhs_y)`.
    pub(in crate::sqp) fn solve_newton(
        &mut self,
        jac: &[f64],
        rhs_x: &[f64],
        rhs_y: &[f64],
        dx: &mut [f64],
        dy: &mut [f64],
    ) {
        let w = &mut self.work;
        w.rhs_x.copy_from_slice(rhs_x);
        w.rhs_y.copy_from_slice(rhs_y);
        w.dual_push.fill(0.0);
        for ((&row, &col), v) in w.jac_rows.iter().zip(&w.jac_cols).zip(jac) {
            w.dual_push[col as usize] += v * rhs_y[row as usize] * (1.0 / DUAL_REGULARIZATION);
        }
        self.newton_solve(jac, true);
        dx.copy_from_slice(&self.work.dx);
        dy.copy_from_slice(&self.work.dy);
    }

    /// Φ = base + diag(σ + ε), factorised in place; false if not positive definite.
    ///
    /// Each stage's blocks are copied from `base` just before the previous stage updates them,
    /// so that they are factorised while still in cache: the whole factor does not fit in L1.
    fn factorise(&mut self) -> bool {
        let l = &self.layout;
        let f = &mut self.factor;
        let nb = l.border;
        let border_at = l.order.len() - nb;
        let load =
            |f: &mut [f64], range: std::ops::Range<usize>, positions: std::ops::Range<usize>| {
                f[range.clone()].copy_from_slice(&self.base[range]);
                for p in positions {
                    f[self.diagonal[p]] += self.work.sigma[l.order[p]] + PRIMAL_REGULARIZATION;
                }
            };
        load(f, l.corner..l.len, border_at..l.order.len());
        let stage_range = |k: usize| l.diag[k]..l.diag.get(k + 1).copied().unwrap_or(l.corner);
        let stage_positions = |k: usize| l.stages[k].0..l.stages[k].0 + l.stages[k].1;
        if !l.stages.is_empty() {
            load(f, stage_range(0), stage_positions(0));
        }
        for k in 0..l.stages.len() {
            if k + 1 < l.stages.len() {
                load(f, stage_range(k + 1), stage_positions(k + 1));
            }
            let b = l.stages[k].1;
            let (head, tail) = f.split_at_mut(l.next[k]);
            let d = &mut head[l.diag[k]..l.diag[k] + b * b];
            if !cholesky(d, b) {
                return false;
            }
            let e_len = nb * b;
            let (c, rest) = tail.split_at_mut(l.edge[k] - l.next[k]);
            let e = &mut rest[..e_len];
            solve_rows(d, b, e, nb, 0);
            let lead = l.lead[k];
            solve_rows(d, b, c, c.len() / b, lead);
            if let Some(&(_, b1)) = l.stages.get(k + 1) {
                // D_{k+1} −= C_k C_kᵀ, E_{k+1} −= E_k C_kᵀ, F −= E_k E_kᵀ.
                let (before, after) = rest.split_at_mut(l.diag[k + 1] - l.edge[k]);
                let e = &before[..e_len];
                let d1 = &mut after[..b1 * b1];
                subtract_products(d1, b1, (c, c), b, lead, true);
                let e1 = l.edge[k + 1] - l.diag[k + 1];
                let e1 = &mut after[e1..e1 + nb * b1];
                subtract_products(e1, nb, (e, c), b, lead, false);
                let corner = l.corner - l.diag[k + 1];
                subtract_products(&mut after[corner..corner + nb * nb], nb, (e, e), b, 0, true);
            } else {
                let corner = l.corner - l.edge[k];
                let (e, fc) = rest.split_at_mut(corner);
                let e = &e[..e_len];
                subtract_products(&mut fc[..nb * nb], nb, (e, e), b, 0, true);
            }
        }
        cholesky(&mut f[l.corner..l.corner + nb * nb], nb)
    }

    /// `v ← Φ⁻¹ v` with the factor, `v` in factorisation order.
    fn substitute(&self, v: &mut [f64]) {
        let l = &self.layout;
        let f = &self.factor;
        let nb = l.border;
        let border_at = l.order.len() - nb;
        let stages = l.stages.len();
        for k in 0..stages {
            let (first, b) = l.stages[k];
            if k > 0 {
                let (prev, pb) = l.stages[k - 1];
                let c = &f[l.next[k - 1]..l.next[k - 1] + b * pb];
                let (done, rest) = v.split_at_mut(first);
                multiply_subtract(&mut rest[..b], c, &done[prev..prev + pb], pb);
            }
            forward(&f[l.diag[k]..], b, &mut v[first..first + b], 0);
            let e = &f[l.edge[k]..l.edge[k] + nb * b];
            let (head, border) = v.split_at_mut(border_at);
            multiply_subtract(border, e, &head[first..first + b], b);
        }
        let corner = &f[l.corner..l.corner + nb * nb];
        forward(corner, nb, &mut v[border_at..], 0);
        backward(corner, nb, &mut v[border_at..]);
        for k in (0..stages).rev() {
            let (first, b) = l.stages[k];
            let (head, tail) = v.split_at_mut(first + b);
            let own = &mut head[first..];
            let e = &f[l.edge[k]..l.edge[k] + nb * b];
            transpose_multiply_subtract(own, e, &tail[tail.len() - nb..], b);
            if let Some(&(_, b1)) = l.stages.get(k + 1) {
                let c = &f[l.next[k]..l.next[k] + b1 * b];
                transpose_multiply_subtract(own, c, &tail[..b1], b);
            }
            backward(&f[l.diag[k]..], b, own);
        }
    }
}

/// Lower Cholesky factor of the dense row-major `n × n` block, in place (upper part unused),
/// with the reciprocals of its diagonal on the diagonal: every use of a pivot divides by it,
/// and the divisions were a third of the factorisation's time.
#[inline(always)]
fn cholesky_sized(a: &mut [f64], n: usize) -> bool {
    for i in 0..n {
        let (above, rest) = a.split_at_mut(i * n);
        let row = &mut rest[..n];
        // Two entries of the row at a time: their dot products share the row's loads.
        let mut j = 0;
        while j + 2 <= i {
            let l0 = &above[j * n..j * n + j + 1];
            let l1 = &above[(j + 1) * n..(j + 1) * n + j + 2];
            let (s0, s1) = dot2(&row[..j], &l0[..j], &l1[..j]);
            let v0 = (row[j] - s0) * l0[j];
            row[j] = v0;
            row[j + 1] = (row[j + 1] - s1 - v0 * l1[j]) * l1[j + 1];
            j += 2;
        }
        if j < i {
            let other = &above[j * n..j * n + j + 1];
            let sum = row[j] - dot(&row[..j], &other[..j]);
            row[j] = sum * other[j];
        }
        let sum = row[i] - dot(&row[..i], &row[..i]);
        if !(sum > 0.0 && sum.is_finite()) {
            return false;
        }
        row[i] = sum.sqrt().recip();
    }
    true
}

/// `v ← L⁻¹ v` for the lower factor `l` of [`cholesky`] (row-major, leading dimension n),
/// where the first `from` entries of v are zero (and stay so).
#[inline(always)]
fn forward_sized(l: &[f64], n: usize, v: &mut [f64], from: usize) {
    for i in from..n {
        let row = &l[i * n..i * n + i + 1];
        v[i] = (v[i] - dot(&row[from..i], &v[from..i])) * row[i];
    }
}

/// `v ← L⁻ᵀ v`, by rows of L: once x_i is known, its terms leave the equations above it.
#[inline(always)]
fn backward_sized(l: &[f64], n: usize, v: &mut [f64]) {
    for i in (0..n).rev() {
        let row = &l[i * n..i * n + i + 1];
        let x = v[i] * row[i];
        v[i] = x;
        for (vk, lk) in v[..i].iter_mut().zip(&row[..i]) {
            *vk -= lk * x;
        }
    }
}

/// `X ← X L⁻ᵀ` for the `rows × n` row-major X whose first `from` columns are zero.
#[inline(always)]
fn solve_rows_sized(l: &[f64], n: usize, x: &mut [f64], rows: usize, from: usize) {
    // Two rows at a time: they share the factor's loads and their substitutions interleave.
    let mut r = 0;
    while r + 2 <= rows {
        let (x0, x1) = x[r * n..(r + 2) * n].split_at_mut(n);
        for i in from..n {
            let row = &l[i * n..i * n + i + 1];
            let (s0, s1) = dot2(&row[from..i], &x0[from..i], &x1[from..i]);
            x0[i] = (x0[i] - s0) * row[i];
            x1[i] = (x1[i] - s1) * row[i];
        }
        r += 2;
    }
    if r < rows {
        forward_sized(l, n, &mut x[r * n..(r + 1) * n], from);
    }
}

/// `T −= A Bᵀ` for row-major `A` (t_rows × inner) and `B` (cols × inner) whose first `from`
/// columns are zero, T having t_rows rows of `T.len() / t_rows` columns; only the lower
/// triangle when `lower`.
#[inline(always)]
fn subtract_products_sized(
    t: &mut [f64],
    t_rows: usize,
    (a, b): (&[f64], &[f64]),
    inner: usize,
    from: usize,
    lower: bool,
) {
    if t_rows == 0 || inner == 0 {
        return;
    }
    let cols = t.len() / t_rows;
    for i in 0..t_rows {
        let ai = &a[i * inner + from..(i + 1) * inner];
        let last = if lower { i + 1 } else { cols };
        for (j, tij) in t[i * cols..i * cols + last].iter_mut().enumerate() {
            *tij -= dot(ai, &b[j * inner + from..(j + 1) * inner]);
        }
    }
}

/// The transcription's stages are 14 wide (a midpoint and an end point, 7 each) after a
/// first one of 7, and the next stage's coupling skips the midpoint: the kernels are
/// compiled for these sizes as constants, so that their loops unroll.
fn cholesky(a: &mut [f64], n: usize) -> bool {
    match n {
        14 => cholesky_sized(a, 14),
        7 => cholesky_sized(a, 7),
        _ => cholesky_sized(a, n),
    }
}

fn forward(l: &[f64], n: usize, v: &mut [f64], from: usize) {
    match (n, from) {
        (14, 0) => forward_sized(l, 14, v, 0),
        (7, 0) => forward_sized(l, 7, v, 0),
        _ => forward_sized(l, n, v, from),
    }
}

fn backward(l: &[f64], n: usize, v: &mut [f64]) {
    match n {
        14 => backward_sized(l, 14, v),
        7 => backward_sized(l, 7, v),
        _ => backward_sized(l, n, v),
    }
}

fn solve_rows(l: &[f64], n: usize, x: &mut [f64], rows: usize, from: usize) {
    match (n, from) {
        (14, 7) => solve_rows_sized(l, 14, x, rows, 7),
        (14, 0) => solve_rows_sized(l, 14, x, rows, 0),
        (7, 0) => solve_rows_sized(l, 7, x, rows, 0),
        _ => solve_rows_sized(l, n, x, rows, from),
    }
}

fn subtract_products(
    t: &mut [f64],
    t_rows: usize,
    (a, b): (&[f64], &[f64]),
    inner: usize,
    from: usize,
    lower: bool,
) {
    match (inner, from) {
        (14, 7) => subtract_products_sized(t, t_rows, (a, b), 14, 7, lower),
        (14, 0) => subtract_products_sized(t, t_rows, (a, b), 14, 0, lower),
        (7, 0) => subtract_products_sized(t, t_rows, (a, b), 7, 0, lower),
        _ => subtract_products_sized(t, t_rows, (a, b), inner, from, lower),
    }
}

/// `y −= A x` for row-major A (y.len() × cols).
fn multiply_subtract(y: &mut [f64], a: &[f64], x: &[f64], cols: usize) {
    for (i, yi) in y.iter_mut().enumerate() {
        *yi -= a[i * cols..(i + 1) * cols]
            .iter()
            .zip(x)
            .map(|(a, x)| a * x)
            .sum::<f64>();
    }
}

/// `y −= Aᵀ x` for row-major A (x.len() × cols), cols = y.len().
fn transpose_multiply_subtract(y: &mut [f64], a: &[f64], x: &[f64], cols: usize) {
    for (r, xr) in x.iter().enumerate() {
        for (yi, a) in y.iter_mut().zip(&a[r * cols..(r + 1) * cols]) {
            *yi -= a * xr;
        }
    }
}

impl StructuredQp {
    /// `hx = H x` with H the mode's Hessian (the penalty's wJᵀJ included), `jx = J x`.
    fn multiply(&mut self, qp: &Subproblem<'_>) {
        let w = &mut self.work;
        let x = &w.x;
        w.hx.fill(0.0);
        qp.hessian.multiply(x, &mut w.hx);
        w.jx.fill(0.0);
        for ((&r, &c), v) in w.jac_rows.iter().zip(&w.jac_cols).zip(qp.jac) {
            w.jx[r as usize] += v * x[c as usize];
        }
        if self.mode == QpMode::Penalty {
            for ((&r, &c), v) in w.jac_rows.iter().zip(&w.jac_cols).zip(qp.jac) {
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
        for (p, &v) in self.layout.order.iter().enumerate() {
            w.permuted[p] = w.rhs_x[v] + if plain { w.dual_push[v] } else { 0.0 };
        }
        let mut permuted = std::mem::take(&mut self.work.permuted);
        self.substitute(&mut permuted);
        let w = &mut self.work;
        for (p, &v) in self.layout.order.iter().enumerate() {
            w.dx[v] = permuted[p];
        }
        w.permuted = permuted;
        if plain && with_dy {
            w.dy.iter_mut().zip(&w.rhs_y).for_each(|(y, r)| *y = -r);
            for ((&r, &c), v) in w.jac_rows.iter().zip(&w.jac_cols).zip(jac) {
                w.dy[r as usize] += v * w.dx[c as usize];
            }
            w.dy.iter_mut()
                .for_each(|y| *y *= 1.0 / DUAL_REGULARIZATION);
        }
    }

    /// The finite sides of the step box and, on the first solve, the Jacobian's indices.
    fn prepare(&mut self, qp: &Subproblem<'_>) {
        self.work.index_jacobian(qp.jac_pattern);
        let w = &mut self.work;
        debug_assert!(
            qp.jac_pattern
                .iter()
                .zip(w.jac_rows.iter().zip(&w.jac_cols))
                .all(|(&(r, c), (&r32, &c32))| r == r32 as usize && c == c32 as usize),
            "one structured solver serves one Jacobian pattern"
        );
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

    /// The QP solved on the sides the last plain solve held, as an equality-constrained QP:
    /// those variables fixed at their (new) bounds, one factorisation, and Newton solves on
    /// the exact residuals until they meet the tolerance. It stands when the free variables
    /// lie inside their box and the fixed ones' multipliers push against their bounds; `None`
    /// sends the QP to the interior point. In the end game consecutive QPs hold the same
    /// bounds, and a cold interior point takes 5 to 10 factorisations to find them again.
    fn hot_start(
        &mut self,
        qp: &Subproblem<'_>,
        q: &[f64],
        q_scale: f64,
        c_scale: f64,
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
        if !self.factorise() {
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
            w.equality_residuals(qp.c, qp.jac);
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
            if norm_inf(&w.r_primal) <= tol * c_scale
                && norm_inf(&w.r_dual) <= tol * q_scale
                && fixed_residual <= tol * c_scale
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

impl QpSolver for StructuredQp {
    fn solve(&mut self, qp: &Subproblem<'_>, settings: &SqpSettings) -> Result<QpStep, SqpStatus> {
        let plain = self.mode == QpMode::Plain;
        let (lo, hi) = (qp.lower, qp.upper);
        let n = lo.len();
        self.hot = false;
        for i in 0..n {
            if lo[i] >= hi[i] || lo[i].is_nan() || hi[i].is_nan() {
                return Err(SqpStatus::QpFailure);
            }
        }
        self.prepare(qp);
        let jtj_weight = if plain {
            1.0 / DUAL_REGULARIZATION
        } else {
            qp.weight
        };
        self.load_base(qp.hessian, qp.jac, jtj_weight);
        // The linear term: q, plus wJᵀc in penalty mode.
        let mut q = std::mem::take(&mut self.work.q);
        q.copy_from_slice(qp.q);
        if !plain {
            for (&(r, c), v) in qp.jac_pattern.iter().zip(qp.jac) {
                q[c] += qp.weight * v * qp.c[r];
            }
        }
        let q_scale = norm_inf(&q).max(1.0);
        let c_scale = norm_inf(qp.c).max(1.0);
        if plain && self.active.len() == n {
            let hot = self.hot_start(qp, &q, q_scale, c_scale);
            if let Some(step) = hot {
                self.work.q = q;
                return Ok(step);
            }
        }
        let w = &mut self.work;
        for i in 0..n {
            // Start at the SQP's current point where it lies well inside the box.
            let margin = (0.25 * (hi[i] - lo[i])).min(1.0);
            w.x[i] = 0.0_f64.clamp(lo[i] + margin, hi[i] - margin);
        }
        let bounds = w.lower_side.len() + w.upper_side.len();
        // Bound multipliers that balance the gradient at the start, as far as a bounded side
        // can: a start with unit multipliers against gradients in the hundreds takes steps of
        // 1% for its first iterations.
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
        let bounds = bounds.max(1) as f64;
        let mut iterations = 0;
        let mut converged = false;
        let mut history = [f64::INFINITY; STALL_WINDOW];
        let mut stalled = false;
        while iterations < settings.qp_max_iterations as usize {
            // Residuals at the current point.
            self.multiply(qp);
            let w = &mut self.work;
            for (i, (r, q)) in w.r_dual.iter_mut().zip(&q).enumerate() {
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
            if plain {
                w.equality_residuals(qp.c, qp.jac);
            }
            let objective = 0.5 * dot(&w.x, &w.hx) + dot(&q, &w.x);
            let mu = gap / bounds;
            if norm_inf(&w.r_primal) <= qp.tol * c_scale
                && norm_inf(&w.r_dual) <= qp.tol * q_scale
                && gap <= qp.tol * objective.abs().max(1.0)
            {
                converged = true;
                break;
            }
            if !(gap.is_finite() && norm_inf(&w.y) < 1e14) {
                break;
            }
            // Each Newton step cuts the linear constraints' residual by its step length, so a
            // residual that has stopped falling is a box that the linearisation misses. Not a
            // proof: a feasible QP taken for infeasible costs the SQP a restoration step in
            // place of a plain one, no more (docs/TUNING.md).
            let primal = norm_inf(&w.r_primal);
            history[iterations % STALL_WINDOW] = primal;
            if plain
                && iterations >= STALL_START
                && primal > STALL_PROGRESS * history[(iterations + 1) % STALL_WINDOW]
            {
                stalled = true;
                break;
            }
            iterations += 1;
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
            if !self.factorise() {
                break;
            }
            // Predictor (centring target 0), then Mehrotra's corrector with the same factor:
            // its target σμ from the predictor's progress and its second-order term.
            let mut target = 0.0;
            let mut alpha = 0.0;
            for pass in 0..2 {
                let corrector = pass == 1;
                let w = &mut self.work;
                for i in 0..n {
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
                alpha = step_to_boundary(w, lo, hi);
                if !corrector {
                    let mut gap_affine = 0.0;
                    for &i in &w.lower_side {
                        let i = i as usize;
                        gap_affine += (w.x[i] + alpha * w.dx[i] - lo[i])
                            * (w.z_lower[i] + alpha * w.dz_lower[i]);
                    }
                    for &i in &w.upper_side {
                        let i = i as usize;
                        gap_affine += (hi[i] - w.x[i] - alpha * w.dx[i])
                            * (w.z_upper[i] + alpha * w.dz_upper[i]);
                    }
                    target = (gap_affine / gap).clamp(0.0, 1.0).powi(3) * mu;
                    w.affine_dx.copy_from_slice(&w.dx);
                    w.affine_dz_lower.copy_from_slice(&w.dz_lower);
                    w.affine_dz_upper.copy_from_slice(&w.dz_upper);
                }
            }
            let w = &mut self.work;
            let alpha = (STEP_FRACTION * alpha).min(1.0);
            for i in 0..n {
                w.x[i] += alpha * w.dx[i];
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
        self.work.q = q;
        self.iterations = iterations;
        tracing::trace!(?self.mode, iterations, converged, "structured qp solve");
        self.active.clear();
        if stalled {
            return Err(SqpStatus::Infeasible);
        }
        if !converged {
            return Err(SqpStatus::QpFailure);
        }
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
            iterations,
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

/// `(a·b0, a·b1)` over the length of `a`, two partial sums each.
#[inline(always)]
fn dot2(a: &[f64], b0: &[f64], b1: &[f64]) -> (f64, f64) {
    let n = a.len();
    let (b0, b1) = (&b0[..n], &b1[..n]);
    let (mut s0, mut s1, mut t0, mut t1) = (0.0, 0.0, 0.0, 0.0);
    let mut k = 0;
    while k + 2 <= n {
        s0 += a[k] * b0[k];
        s1 += a[k] * b1[k];
        t0 += a[k + 1] * b0[k + 1];
        t1 += a[k + 1] * b1[k + 1];
        k += 2;
    }
    if k < n {
        s0 += a[k] * b0[k];
        s1 += a[k] * b1[k];
    }
    (s0 + t0, s1 + t1)
}

/// Four partial sums: the dense kernels' dot products are 7 to 14 long, and one running sum
/// serialises them on the adder's latency.
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut s = [0.0; 4];
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}
