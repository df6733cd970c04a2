//! The QP's Hessian: exact blocks, ρJᵀJ augmentation, inertia correction and convexification.

use super::{HessianLayout, settings::Convexification};
use clarabel::algebra::CscMatrix;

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
        let mut members = Vec::new();
        grow_component(seed, shared, &mut component, &mut members, |r, s| {
            mask[r * k + s]
        });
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

/// The private variables connected to `seed` through `linked`, breadth first, into `members`;
/// each is marked in `component` with the seed.
fn grow_component(
    seed: usize,
    shared: &[bool],
    component: &mut [usize],
    members: &mut Vec<usize>,
    linked: impl Fn(usize, usize) -> bool,
) {
    members.clear();
    members.push(seed);
    component[seed] = seed;
    let mut head = 0;
    while head < members.len() {
        let r = members[head];
        head += 1;
        for s in 0..shared.len() {
            if !shared[s] && component[s] == usize::MAX && linked(r, s) {
                component[s] = seed;
                members.push(s);
            }
        }
    }
}

/// For each block, which of its variables appear in other blocks too.
pub(super) fn shared_variables(layout: &HessianLayout, n: usize) -> Vec<Vec<bool>> {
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
        grow_component(seed, shared, &mut component, &mut members, |r, s| {
            block[r * k + s] != 0.0
        });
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

/// The QP's P: the Lagrangian Hessian blocks plus ρJᵀJ plus a small diagonal, in clarabel's
/// upper-triangular CSC, with a profile Cholesky factorisation to test definiteness.
pub(super) struct Hessian {
    pub(super) pattern: CscPattern,
    /// For block k, each structural upper-triangle entry: (r·size + s, its position in P).
    block_map: Vec<Vec<(usize, usize)>>,
    /// Pairs of Jacobian entries in one row, (entry a, entry b, position of their product).
    /// u32, as the list is long (every pair of entries of every row: 147,000 on the
    /// quadcopter's K = 30) and is streamed once per factorisation.
    jtj: Vec<[u32; 3]>,
    pub(super) diagonal: Vec<usize>,
    /// The diagonal's values in the last [`Hessian::assemble`] before its uniform and held
    /// terms, so that [`Hessian::reassemble_diagonal`] can replace the uniform one.
    diagonal_sums: Vec<f64>,
    /// The entries (row, column, position) that the blocks or the diagonal may fill, in
    /// storage order: the whole pattern less the JᵀJ-only entries, which stay zero while
    /// ρ = 0 (the interior point's Newton systems), so that [`Hessian::multiply`] skips them.
    lagrangian: Vec<(u32, u32, u32)>,
    pub(super) values: Vec<f64>,
    pub(super) rho: f64,
    /// Curvature added on each variable's diagonal besides the uniform one, set by the
    /// caller before [`Hessian::assemble`] (on variables held at a bound).
    pub(super) held: Vec<f64>,
    /// The layout's blocks without their shared variables, as variable lists in order of
    /// their first variable (variables in no block alone), and which variables are shared.
    atoms: Vec<Vec<usize>>,
    shared: Vec<bool>,
    /// Row i of the lower-triangular profile holds columns first[i]..=i at offset[i].
    first: Vec<usize>,
    offset: Vec<usize>,
    factor: Vec<f64>,
}

impl Hessian {
    pub(super) fn new(n: usize, layout: &HessianLayout, jac_pattern: &[(usize, usize)]) -> Self {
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
        let block_map: Vec<Vec<(usize, usize)>> = layout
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
                    let pos = pattern.position(a.min(b), a.max(b));
                    jtj.push([ka, kb, pos].map(|i| i as u32));
                }
            }
        }
        let diagonal: Vec<usize> = (0..n).map(|i| pattern.position(i, i)).collect();
        let mut filled = vec![false; pattern.nnz()];
        for &pos in block_map
            .iter()
            .flatten()
            .map(|(_, pos)| pos)
            .chain(&diagonal)
        {
            filled[pos] = true;
        }
        let lagrangian = (0..pattern.cols)
            .flat_map(|c| (pattern.colptr[c]..pattern.colptr[c + 1]).map(move |idx| (idx, c)))
            .filter(|&(idx, _)| filled[idx])
            .map(|(idx, c)| (pattern.rowval[idx] as u32, c as u32, idx as u32))
            .collect();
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
        let mut is_shared = vec![false; n];
        let mut in_block = vec![false; n];
        for (vars, flags) in layout.blocks.iter().zip(&shared) {
            for (&v, &f) in vars.iter().zip(flags) {
                is_shared[v] |= f;
                in_block[v] = true;
            }
        }
        let mut atoms: Vec<Vec<usize>> = layout
            .blocks
            .iter()
            .map(|vars| {
                let mut own: Vec<usize> = vars.iter().copied().filter(|&v| !is_shared[v]).collect();
                own.sort_unstable();
                own
            })
            .filter(|own| !own.is_empty())
            .chain((0..n).filter(|&v| !in_block[v]).map(|v| vec![v]))
            .collect();
        atoms.sort_unstable_by_key(|a| a[0]);
        Self {
            atoms,
            shared: is_shared,
            pattern,
            block_map,
            jtj,
            diagonal_sums: vec![0.0; n],
            diagonal,
            lagrangian,
            values,
            rho: 0.0,
            held: vec![0.0; n],
            first,
            offset,
            factor,
        }
    }

    /// The layout's private blocks as [`Hessian::new`] found them: for each variable its atom
    /// (unused for shared ones), the atoms, and which variables are shared.
    pub(super) fn stage_atoms(&self, n: usize) -> (Vec<usize>, &[Vec<usize>], &[bool]) {
        let mut atom_of = vec![usize::MAX; n];
        for (a, vars) in self.atoms.iter().enumerate() {
            for &v in vars {
                atom_of[v] = a;
            }
        }
        (atom_of, &self.atoms, &self.shared)
    }

    /// The structural entries `(row, column)`, row ≤ column, in storage order.
    pub(super) fn pattern_entries(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let p = &self.pattern;
        (0..p.cols).flat_map(move |c| {
            p.rowval[p.colptr[c]..p.colptr[c + 1]]
                .iter()
                .map(move |&r| (r, c))
        })
    }

    /// `y += P x`.
    pub(super) fn multiply(&self, x: &[f64], y: &mut [f64]) {
        if self.rho == 0.0 {
            for &(r, c, pos) in &self.lagrangian {
                let (r, c) = (r as usize, c as usize);
                let v = self.values[pos as usize];
                y[r] += v * x[c];
                if r != c {
                    y[c] += v * x[r];
                }
            }
            return;
        }
        let p = &self.pattern;
        for c in 0..p.cols {
            for idx in p.colptr[c]..p.colptr[c + 1] {
                let r = p.rowval[idx];
                let v = self.values[idx];
                y[r] += v * x[c];
                if r != c {
                    y[c] += v * x[r];
                }
            }
        }
    }

    /// P = Σ blocks + ρJᵀJ + diagonal·I + diag(held).
    pub(super) fn assemble(&mut self, blocks: &[Vec<f64>], jac: &[f64], rho: f64, diagonal: f64) {
        // While ρ stays 0 the JᵀJ-only entries stay zero, and only the entries the blocks and
        // the diagonal fill need clearing (a fifth of P's on the quadcopter).
        if self.rho == 0.0 && rho == 0.0 {
            for &(_, _, pos) in &self.lagrangian {
                self.values[pos as usize] = 0.0;
            }
        } else {
            self.values.fill(0.0);
        }
        self.rho = rho;
        for (block, map) in blocks.iter().zip(&self.block_map) {
            for &(e, pos) in map {
                self.values[pos] += block[e];
            }
        }
        // Without ρ the JᵀJ entries stay zero (the interior point's Newton systems).
        if rho != 0.0 {
            self.add_jtj_to_values(jac, rho);
        }
        for ((&pos, held), sum) in self
            .diagonal
            .iter()
            .zip(&self.held)
            .zip(&mut self.diagonal_sums)
        {
            *sum = self.values[pos];
            self.values[pos] += diagonal + held;
        }
    }

    /// P as [`Hessian::assemble`] would give it with the uniform term `diagonal` instead of
    /// the last one (the same sums, so the same bits), rewriting only the diagonal: an
    /// inertia correction changes nothing else.
    pub(super) fn reassemble_diagonal(&mut self, diagonal: f64) {
        for ((&pos, held), sum) in self
            .diagonal
            .iter()
            .zip(&self.held)
            .zip(&self.diagonal_sums)
        {
            self.values[pos] = sum + (diagonal + held);
        }
    }

    /// Profile Cholesky: succeeds exactly when P is positive definite (to rounding).
    pub(super) fn is_positive_definite(&mut self) -> bool {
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

    fn add_jtj_to_values(&mut self, jac: &[f64], w: f64) {
        let mut values = std::mem::take(&mut self.values);
        self.add_jtj(&mut values, jac, w);
        self.values = values;
    }

    /// `values += w JᵀJ` on P's pattern (off-diagonal pairs appear once in the upper triangle,
    /// as JᵀJ's symmetric entry).
    pub(super) fn add_jtj(&self, values: &mut [f64], jac: &[f64], w: f64) {
        for &[a, b, pos] in &self.jtj {
            values[pos as usize] += w * jac[a as usize] * jac[b as usize];
        }
    }

    /// The pairs of Jacobian entries in one row, (entry a, entry b, position in P of their
    /// product), as [`Hessian::add_jtj`] adds them.
    pub(super) fn jtj_pairs(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        self.jtj
            .iter()
            .map(|p| p.map(|i| i as usize))
            .map(|[a, b, pos]| (a, b, pos))
    }

    /// dᵀPd.
    pub(super) fn quadratic_form(&self, d: &[f64]) -> f64 {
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
pub(super) struct CscPattern {
    rows: usize,
    cols: usize,
    pub(super) colptr: Vec<usize>,
    pub(super) rowval: Vec<usize>,
}

pub(super) fn csc_from_entries(
    rows: usize,
    cols: usize,
    entries: &mut Vec<(usize, usize)>,
) -> CscPattern {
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
    pub(super) fn entries(&self) -> Vec<(usize, usize)> {
        (0..self.cols)
            .flat_map(|c| {
                self.rowval[self.colptr[c]..self.colptr[c + 1]]
                    .iter()
                    .map(move |&r| (r, c))
            })
            .collect()
    }

    pub(super) fn nnz(&self) -> usize {
        self.rowval.len()
    }

    pub(super) fn position(&self, row: usize, col: usize) -> usize {
        let range = self.colptr[col]..self.colptr[col + 1];
        let offset = self.rowval[range.clone()]
            .binary_search(&row)
            .expect("entry belongs to the pattern");
        range.start + offset
    }

    pub(super) fn to_clarabel(&self, values: Vec<f64>) -> CscMatrix<f64> {
        CscMatrix::new(
            self.rows,
            self.cols,
            self.colptr.clone(),
            self.rowval.clone(),
            values,
        )
    }
}
