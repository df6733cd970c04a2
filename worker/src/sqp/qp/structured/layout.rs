//! Where Φ's stages and border lie: the variables grouped into stages that couple only their
//! neighbours, the shared variables as a border, and the offsets of each block in the flat
//! factor storage.

use crate::sqp::hessian::Hessian;

/// Largest border (variables shared by several Hessian blocks): its rows are dense, so a
/// wide border is a dense matrix, which clarabel's sparse LDLᵀ handles better.
const MAX_BORDER: usize = 8;
/// Largest stage the dense kernels are meant for, for the same reason.
const MAX_STAGE: usize = 64;

/// Where Φ's stages and border lie in the flat factor storage.
#[derive(Debug, Clone)]
pub(super) struct Layout {
    /// Variables in factorisation order: stage by stage, then the border.
    pub(super) order: Vec<usize>,
    /// First position (in `order`) and size of every stage.
    pub(super) stages: Vec<(usize, usize)>,
    pub(super) border: usize,
    /// Offsets of each stage's diagonal block D_k (size b_k²), its coupling to the next stage
    /// C_k (b_{k+1} × b_k) and its border rows E_k (border × b_k); then the border block F.
    pub(super) diag: Vec<usize>,
    pub(super) next: Vec<usize>,
    pub(super) edge: Vec<usize>,
    pub(super) corner: usize,
    pub(super) len: usize,
    /// Leading columns of each C_k that are structurally zero: a stage's first variables
    /// (the midpoint) do not reach the next stage, and the factorisation keeps those zeros.
    pub(super) lead: Vec<usize>,
}

impl Layout {
    /// Group the variables into stages and a border, or `None` when Φ's pattern is not
    /// block tridiagonal with a narrow arrow.
    pub(super) fn new(n: usize, hessian: &Hessian) -> Option<Self> {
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
    pub(super) fn position(&self, i: usize, j: usize, stage_of: &[usize]) -> Option<usize> {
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
