//! IPOPT's feasibility restoration: where the filter line search finds no acceptable step,
//! the interior point itself solves
//!
//! `min ρ Σ (p + n) + ½ ζ Σ d_j² (z_j − z̄_j)²  s.t.  c(z) − p + n = 0,  l ≤ z ≤ u,  p, n ≥ 0`
//!
//! from the stuck point z̄ (ζ = √μ, d_j = min(1, 1/|z̄_j|)), until a point is acceptable to the
//! original filter and has cut ‖c‖₁ by [`REQUIRED_REDUCTION`]. The elastic variables of a
//! constraint row sit next to the first variable the row touches, so that the restoration
//! problem keeps the stage structure the factorisation needs.

use super::{InteriorPointSettings, Outcome, Stop, solve_inner};
use crate::sqp::{HessianLayout, Nlp};

/// Price ρ of the elastic variables (IPOPT's resto_penalty_parameter).
const PENALTY: f64 = 1e3;
/// The restored point must have cut θ = ‖c‖₁ to this fraction of θ at z̄.
pub(super) const REQUIRED_REDUCTION: f64 = 0.9;
/// Newton steps the restoration may take.
const MAX_ITERATIONS: usize = 200;

/// The restoration problem of `nlp` about z̄.
struct Restoration<'a> {
    nlp: &'a dyn Nlp,
    reference: Vec<f64>,
    /// ζ d_j² of every original variable.
    proximity: Vec<f64>,
    /// Where original variable j, and row i's p_i and n_i, lie among the restoration's.
    x_at: Vec<usize>,
    p_at: Vec<usize>,
    n_at: Vec<usize>,
    pattern: Vec<(usize, usize)>,
    /// For each original variable, the block and local index of the diagonal entry that
    /// carries its proximity term.
    diagonal_in: Vec<(usize, usize)>,
    layout: HessianLayout,
    /// Blocks of the original problem's layout, the first of `layout`'s.
    original_blocks: usize,
}

impl<'a> Restoration<'a> {
    fn new(nlp: &'a dyn Nlp, reference: &[f64], zeta: f64) -> Self {
        let (n, m) = (nlp.num_variables(), nlp.num_constraints());
        let original = nlp.jacobian_pattern();
        let mut anchor = vec![usize::MAX; m];
        for &(row, col) in &original {
            anchor[row] = anchor[row].min(col);
        }
        let mut rows_at = vec![Vec::new(); n];
        for (row, &a) in anchor.iter().enumerate() {
            // A row without entries is constant; its elastic pair goes first.
            rows_at[if a == usize::MAX { 0 } else { a }].push(row);
        }
        let (mut x_at, mut p_at, mut n_at) = (vec![0; n], vec![0; m], vec![0; m]);
        let mut next = 0;
        for j in 0..n {
            x_at[j] = next;
            next += 1;
            for &row in &rows_at[j] {
                p_at[row] = next;
                n_at[row] = next + 1;
                next += 2;
            }
        }
        let mut pattern: Vec<(usize, usize)> =
            original.iter().map(|&(r, c)| (r, x_at[c])).collect();
        for row in 0..m {
            pattern.push((row, p_at[row]));
            pattern.push((row, n_at[row]));
        }
        let base = nlp.hessian_layout();
        let mut diagonal_in = vec![None; n];
        let mut nonzeros = base.nonzeros.clone();
        for (b, vars) in base.blocks.iter().enumerate() {
            for (local, &v) in vars.iter().enumerate() {
                if diagonal_in[v].is_none() {
                    diagonal_in[v] = Some((b, local));
                    if let Some(nz) = nonzeros.as_mut()
                        && !nz[b].contains(&(local, local))
                    {
                        nz[b].push((local, local));
                    }
                }
            }
        }
        let mut blocks: Vec<Vec<usize>> = base
            .blocks
            .iter()
            .map(|vars| vars.iter().map(|&v| x_at[v]).collect())
            .collect();
        // Variables in no block of the original get a block of their own.
        for v in 0..n {
            if diagonal_in[v].is_none() {
                diagonal_in[v] = Some((blocks.len(), 0));
                blocks.push(vec![x_at[v]]);
                if let Some(nz) = nonzeros.as_mut() {
                    nz.push(vec![(0, 0)]);
                }
            }
        }
        let diagonal_in = diagonal_in
            .into_iter()
            .map(|d| d.expect("every variable has a block"))
            .collect();
        let proximity = reference
            .iter()
            .map(|z| zeta * (1.0 / z.abs().max(1.0)).powi(2))
            .collect();
        Self {
            nlp,
            reference: reference.to_vec(),
            proximity,
            x_at,
            p_at,
            n_at,
            pattern,
            diagonal_in,
            layout: HessianLayout { blocks, nonzeros },
            original_blocks: base.blocks.len(),
        }
    }

    fn original(&self, w: &[f64]) -> Vec<f64> {
        self.x_at.iter().map(|&k| w[k]).collect()
    }
}

impl Nlp for Restoration<'_> {
    fn num_variables(&self) -> usize {
        self.x_at.len() + 2 * self.p_at.len()
    }
    fn num_constraints(&self) -> usize {
        self.p_at.len()
    }
    fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        let n = self.x_at.len();
        let (mut lo, mut hi) = (vec![0.0; n], vec![0.0; n]);
        self.nlp.bounds(&mut lo, &mut hi);
        lower.fill(0.0);
        upper.fill(f64::INFINITY);
        for (j, &k) in self.x_at.iter().enumerate() {
            lower[k] = lo[j];
            upper[k] = hi[j];
        }
    }
    fn objective(&self, w: &[f64]) -> f64 {
        let elastic: f64 = self
            .p_at
            .iter()
            .zip(&self.n_at)
            .map(|(&p, &n)| w[p] + w[n])
            .sum();
        let proximity: f64 = self
            .x_at
            .iter()
            .enumerate()
            .map(|(j, &k)| self.proximity[j] * (w[k] - self.reference[j]).powi(2))
            .sum();
        PENALTY * elastic + 0.5 * proximity
    }
    fn gradient(&self, w: &[f64], grad: &mut [f64]) {
        for (j, &k) in self.x_at.iter().enumerate() {
            grad[k] = self.proximity[j] * (w[k] - self.reference[j]);
        }
        for (&p, &n) in self.p_at.iter().zip(&self.n_at) {
            grad[p] = PENALTY;
            grad[n] = PENALTY;
        }
    }
    fn constraints(&self, w: &[f64], c: &mut [f64]) {
        self.nlp.constraints(&self.original(w), c);
        for (i, c) in c.iter_mut().enumerate() {
            *c += w[self.n_at[i]] - w[self.p_at[i]];
        }
    }
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        self.pattern.clone()
    }
    fn jacobian_values(&self, w: &[f64], values: &mut [f64]) {
        let nnz = values.len() - 2 * self.p_at.len();
        self.nlp
            .jacobian_values(&self.original(w), &mut values[..nnz]);
        for pair in values[nnz..].chunks_exact_mut(2) {
            pair[0] = -1.0;
            pair[1] = 1.0;
        }
    }
    fn hessian_layout(&self) -> HessianLayout {
        self.layout.clone()
    }
    fn hessian_values(&self, w: &[f64], sigma: f64, lambda: &[f64], blocks: &mut [Vec<f64>]) {
        let own = self.original_blocks;
        self.nlp
            .hessian_values(&self.original(w), 0.0, lambda, &mut blocks[..own]);
        for block in &mut blocks[own..] {
            block.fill(0.0);
        }
        for (j, &(b, local)) in self.diagonal_in.iter().enumerate() {
            let size = self.layout.blocks[b].len();
            blocks[b][local * size + local] += sigma * self.proximity[j];
        }
    }
}

/// Restore from the stuck point `z` (constraints `c`) at barrier parameter μ: a point that
/// `acceptable` takes and the Newton steps and factorisations spent, or `None` when the restoration fails or
/// converges to a point of locally least infeasibility.
pub(super) fn restore(
    nlp: &dyn Nlp,
    z: &[f64],
    c: &[f64],
    mu: f64,
    settings: &InteriorPointSettings,
    acceptable: &dyn Fn(&[f64]) -> bool,
) -> Option<(Vec<f64>, usize, usize)> {
    let zeta = mu.sqrt();
    let problem = Restoration::new(nlp, z, zeta);
    let mu_r = c.iter().fold(mu, |m, v| m.max(v.abs()));
    let mut start = vec![0.0; problem.num_variables()];
    for (j, &k) in problem.x_at.iter().enumerate() {
        start[k] = z[j];
    }
    // p and n on the central path of their own problem: p − n = c, p n = μ/ρ-balanced.
    for (i, &ci) in c.iter().enumerate() {
        let a = (mu_r - PENALTY * ci) / (2.0 * PENALTY);
        let n = a + (a * a + mu_r * ci / (2.0 * PENALTY)).sqrt();
        start[problem.n_at[i]] = n;
        start[problem.p_at[i]] = ci + n;
    }
    let inner = InteriorPointSettings {
        max_iterations: MAX_ITERATIONS,
        mu_initial: mu_r,
        bound_push: 0.0,
        ..*settings
    };
    let stop = |w: &[f64]| acceptable(&problem.original(w));
    match solve_inner(&problem, &start, &inner, Stop::When(&stop)) {
        Outcome::Stopped(w, spent, factorised) => Some((problem.original(&w), spent, factorised)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sqp::hessian::Hessian;
    use crate::sqp::qp::QpMode;
    use crate::sqp::qp::structured::StructuredQp;
    use crate::transcription::HermiteSimpson;
    use crate::transcription::tests::problem;

    /// The restoration problem about a generic point, and a point of it with every elastic
    /// variable positive; small ones, so that ρ Σ (p + n) leaves the objective's central
    /// differences their accuracy.
    fn restoration<'a>(nlp: &'a HermiteSimpson) -> (Restoration<'a>, Vec<f64>) {
        let reference: Vec<f64> = (0..nlp.num_variables())
            .map(|i| ((i as f64) * 0.7311).sin() * 2.0 + 0.5)
            .collect();
        let problem = Restoration::new(nlp, &reference, 0.3);
        let mut w: Vec<f64> = (0..problem.num_variables())
            .map(|k| 1e-3 * (((k as f64) * 0.413).cos() + 1.5))
            .collect();
        for (j, &k) in problem.x_at.iter().enumerate() {
            w[k] = reference[j] + ((j as f64) * 0.291).sin();
        }
        (problem, w)
    }

    #[test]
    fn restoration_derivatives_match_central_differences() {
        let nlp = problem();
        let (problem, w) = restoration(&nlp);
        let lambda: Vec<f64> = (0..problem.num_constraints())
            .map(|i| ((i as f64) * 1.37).cos())
            .collect();
        crate::sqp::assert_derivatives(&problem, &w, &lambda, 0.8);
    }

    #[test]
    fn restoration_keeps_the_stage_structure_and_its_constraints_read_c_minus_p_plus_n() {
        let nlp = problem();
        let (problem, w) = restoration(&nlp);
        let (n, m) = (problem.num_variables(), problem.num_constraints());
        let hessian = Hessian::new(n, &problem.hessian_layout(), &problem.jacobian_pattern());
        assert!(
            StructuredQp::new(n, m, &hessian, QpMode::Plain).is_some(),
            "the stage factorisation declined the restoration problem"
        );
        let (mut c, mut c_original) = (vec![0.0; m], vec![0.0; m]);
        problem.constraints(&w, &mut c);
        nlp.constraints(&problem.original(&w), &mut c_original);
        for i in 0..m {
            let expected = c_original[i] - w[problem.p_at[i]] + w[problem.n_at[i]];
            assert!((c[i] - expected).abs() < 1e-12, "row {i}");
        }
    }
}
