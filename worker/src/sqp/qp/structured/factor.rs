//! The stage factorisation: Φ = base + diag(σ + ε), block tridiagonal with an arrow,
//! factorised stage by stage (a block Cholesky recursion) and solved by substitution.
//!
//! Both interior points solve their Newton systems with it: the QP's ([`super::StructuredQp`])
//! and the NLP's ([`crate::sqp::interior_point`]). What goes into `base` is theirs: the
//! Hessian's values, plus a multiple of JᵀJ ([`StageFactor::load_base`]).

use super::kernels::{
    backward, cholesky, forward, multiply_subtract, solve_rows, subtract_products,
    transpose_multiply_subtract,
};
use super::layout::Layout;
use crate::sqp::hessian::Hessian;

/// Primal regularisation ε of the Newton systems, on Φ's diagonal.
const PRIMAL_REGULARIZATION: f64 = 1e-10;

/// Φ's layout, its values without Σ, and its factor.
pub(in crate::sqp) struct StageFactor {
    layout: Layout,
    /// For each entry of the Hessian's upper-triangle storage, its position in the factor.
    map: Vec<usize>,
    /// The Hessian's JᵀJ pairs with their stage slots: (entry a, entry b, slot), so that
    /// [`StageFactor::load_base`] streams one compact list.
    jtj: Vec<[u32; 3]>,
    /// The pairs of `jtj` whose slot is on the diagonal, in the same order, and for each
    /// variable the Hessian's diagonal entry with its slot: what
    /// [`StageFactor::reload_diagonal`] rewrites.
    jtj_diagonal: Vec<[u32; 3]>,
    hessian_diagonal: Vec<[u32; 2]>,
    /// One past the largest Jacobian entry `jtj` names: the Jacobian a load is given must
    /// reach it.
    jac_reach: usize,
    /// Factor positions of the diagonal, in `layout.order`.
    diagonal: Vec<usize>,
    /// The Hessian's values with the JᵀJ term of its user, and Φ without Σ.
    base: Vec<f64>,
    factor: Vec<f64>,
    /// A right-hand side in factorisation order.
    permuted: Vec<f64>,
}

impl StageFactor {
    /// `None` when the Hessian's pattern lacks the stage structure (see [`Layout::new`]).
    pub(in crate::sqp) fn new(n: usize, hessian: &Hessian) -> Option<Self> {
        let mut layout = Layout::new(n, hessian)?;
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
        debug_assert!(
            {
                let mut slots = map.clone();
                slots.sort_unstable();
                slots.windows(2).all(|w| w[0] != w[1])
            },
            "every entry of P has a slot of its own"
        );
        let jtj: Vec<[u32; 3]> = hessian
            .jtj_pairs()
            .map(|(a, b, pos)| [a, b, map[pos]].map(|i| i as u32))
            .collect();
        let hessian_diagonal: Vec<[u32; 2]> = hessian
            .diagonal
            .iter()
            .map(|&pos| [pos, map[pos]].map(|i| i as u32))
            .collect();
        let mut on_diagonal = vec![false; layout.len];
        for &[_, slot] in &hessian_diagonal {
            on_diagonal[slot as usize] = true;
        }
        let jac_reach = jtj
            .iter()
            .map(|&[a, b, _]| a.max(b) as usize + 1)
            .max()
            .unwrap_or(0);
        // What load_base's unchecked loop rests on, checked once per structure.
        assert!(
            jtj.iter().all(|&[_, _, slot]| (slot as usize) < layout.len),
            "every JᵀJ slot inside the factor's storage"
        );
        let jtj_diagonal = jtj
            .iter()
            .copied()
            .filter(|&[_, _, slot]| on_diagonal[slot as usize])
            .collect();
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
            stages = ?layout.stages.iter().map(|s| s.1).collect::<Vec<_>>(),
            border = layout.border,
            storage,
            "stage factorisation"
        );
        Some(Self {
            layout,
            map,
            jtj,
            jtj_diagonal,
            hessian_diagonal,
            jac_reach,
            diagonal,
            base: vec![0.0; storage],
            factor: vec![0.0; storage],
            permuted: vec![0.0; n],
        })
    }

    /// `base` = the Hessian's values in their stage slots, zero elsewhere.
    ///
    /// Only the slots of `map` are ever written (the JᵀJ pairs lie on P's pattern too), so
    /// the others keep the zeros they were made with and need no clearing: the factor's
    /// storage is three to four times P's entries, and its memset was 8 % of a solve.
    /// `0.0 + v`, as the sum onto a cleared slot was: a −0 entry reads +0.
    pub(in crate::sqp) fn scatter(&mut self, hessian: &Hessian) {
        for (&pos, v) in self.map.iter().zip(&hessian.values) {
            self.base[pos] = 0.0 + v;
        }
    }

    /// Φ without Σ: the Hessian plus `jtj_weight`·JᵀJ, scattered into the stage blocks.
    ///
    /// Every entry of P has a slot of its own (`map` is one-to-one), so the sums are P's entry
    /// then its JᵀJ terms in order, as if P and JᵀJ were added first.
    ///
    /// The pairs are the longest loop of an iteration (one to two per Jacobian entry), and
    /// its three bounds checks were a third of its instructions: they are made once, here,
    /// against what `new` found the list to reach.
    pub(in crate::sqp) fn load_base(&mut self, hessian: &Hessian, jac: &[f64], jtj_weight: f64) {
        self.scatter(hessian);
        assert!(
            jac.len() >= self.jac_reach,
            "a Jacobian of the pattern's length"
        );
        let base = self.base.as_mut_slice();
        for &[a, b, slot] in &self.jtj {
            // SAFETY: `a, b < jac_reach ≤ jac.len()` (asserted above), and every slot is below
            // `layout.len` (asserted in `new`), the length of `base`, which is never resized.
            unsafe {
                *base.get_unchecked_mut(slot as usize) +=
                    jtj_weight * jac.get_unchecked(a as usize) * jac.get_unchecked(b as usize);
            }
        }
    }

    /// [`StageFactor::load_base`] after a change of the Hessian's diagonal alone
    /// ([`Hessian::reassemble_diagonal`]): only the diagonal slots are rebuilt, by the same
    /// sums in the same order, so `base` is bitwise what a full load would give.
    pub(in crate::sqp) fn reload_diagonal(
        &mut self,
        hessian: &Hessian,
        jac: &[f64],
        jtj_weight: f64,
    ) {
        for &[pos, slot] in &self.hessian_diagonal {
            self.base[slot as usize] = 0.0 + hessian.values[pos as usize];
        }
        for &[a, b, slot] in &self.jtj_diagonal {
            self.base[slot as usize] += jtj_weight * jac[a as usize] * jac[b as usize];
        }
    }

    /// Φ = base + diag(σ + ε), factorised in place; false if not positive definite.
    ///
    /// Each stage's blocks are copied from `base` just before the previous stage updates them,
    /// so that they are factorised while still in cache: the whole factor does not fit in L1.
    pub(in crate::sqp) fn factorise(&mut self, sigma: &[f64]) -> bool {
        let l = &self.layout;
        let f = &mut self.factor;
        let nb = l.border;
        let border_at = l.order.len() - nb;
        let load =
            |f: &mut [f64], range: std::ops::Range<usize>, positions: std::ops::Range<usize>| {
                f[range.clone()].copy_from_slice(&self.base[range]);
                for p in positions {
                    f[self.diagonal[p]] += sigma[l.order[p]] + PRIMAL_REGULARIZATION;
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

    /// `x = Φ⁻¹ (rhs + push)` with the last factor, in the problem's variable order; `push`
    /// is the reduction's `Jᵀ rhs_y / δ` where the system has equality rows.
    pub(in crate::sqp) fn solve(&mut self, rhs: &[f64], push: Option<&[f64]>, x: &mut [f64]) {
        let mut permuted = std::mem::take(&mut self.permuted);
        let order = &self.layout.order;
        // `+ 0.0` without a push, as with one: a −0 entry reads +0 either way.
        match push {
            Some(push) => {
                for (slot, &v) in permuted.iter_mut().zip(order) {
                    *slot = rhs[v] + push[v];
                }
            }
            None => {
                for (slot, &v) in permuted.iter_mut().zip(order) {
                    *slot = rhs[v] + 0.0;
                }
            }
        }
        self.substitute(&mut permuted);
        for (&value, &v) in permuted.iter().zip(order) {
            x[v] = value;
        }
        self.permuted = permuted;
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
                multiply_subtract(&mut rest[..b], c, &done[prev..prev + pb], pb, l.lead[k - 1]);
            }
            forward(&f[l.diag[k]..], b, &mut v[first..first + b], 0);
            let e = &f[l.edge[k]..l.edge[k] + nb * b];
            let (head, border) = v.split_at_mut(border_at);
            multiply_subtract(border, e, &head[first..first + b], b, 0);
        }
        let corner = &f[l.corner..l.corner + nb * nb];
        forward(corner, nb, &mut v[border_at..], 0);
        backward(corner, nb, &mut v[border_at..]);
        for k in (0..stages).rev() {
            let (first, b) = l.stages[k];
            let (head, tail) = v.split_at_mut(first + b);
            let own = &mut head[first..];
            let e = &f[l.edge[k]..l.edge[k] + nb * b];
            transpose_multiply_subtract(own, e, &tail[tail.len() - nb..], b, 0);
            if let Some(&(_, b1)) = l.stages.get(k + 1) {
                let c = &f[l.next[k]..l.next[k] + b1 * b];
                transpose_multiply_subtract(own, c, &tail[..b1], b, l.lead[k]);
            }
            backward(&f[l.diag[k]..], b, own);
        }
    }
}
