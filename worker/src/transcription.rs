//! Hermite–Simpson direct collocation (separated form) of a [`Problem`]'s optimal control
//! problem.
//!
//! K nodes give 2K−1 uniformly spaced grid points `j = 0..2K−2`: node k is point 2k and the
//! midpoint of interval k is point 2k+1; the interval length is h = T/(K−1). The decision
//! vector is `[x, u]` (the problem's nx states and nu controls) at every point, then the free
//! final time T.
//!
//! Every defect row block is linear in the point states plus h times the dynamics:
//! `Σ_p (a_p x_p + b_p h f(x_p, u_p)) = 0` over the three points of an interval, with
//!
//! | block | a (start, mid, end) | b (start, mid, end) |
//! |---|---|---|
//! | midpoint (Hermite interpolation) | (−½, 1, −½) | (−⅛, 0, ⅛) |
//! | Simpson (quadrature of the dynamics) | (−1, 0, 1) | (−⅙, −⅔, −⅙) |
//!
//! which makes the constraint Jacobian and the Lagrangian Hessian a few lines each.
//! Running costs use the same Simpson quadrature.

use crate::problem::{ObjectiveSpec, Problem};
use crate::sqp::{HessianLayout, Nlp};

/// `J = time·T + ∫ Σᵢ control_sq[i] (uᵢ − control_reference[i])² dt`.
#[derive(Debug, Clone, PartialEq)]
pub struct CostWeights {
    /// Weight of T, J's unit per s.
    pub time: f64,
    /// Weight of each control's square, J's unit per (control unit² · s).
    pub control_sq: Vec<f64>,
    /// The control values the squares are taken from, in the controls' units.
    pub control_reference: Vec<f64>,
}

impl CostWeights {
    /// The weights of one of a problem's objectives.
    pub fn of(objective: &ObjectiveSpec) -> Self {
        Self {
            time: objective.time_weight,
            control_sq: objective.control_weights.clone(),
            control_reference: objective.control_reference.clone(),
        }
    }
}

/// Coefficients `(a, b)` of the three points of an interval in each defect block.
const DEFECT_BLOCKS: [[(f64, f64); 3]; 2] = [
    [(-0.5, -0.125), (1.0, 0.0), (-0.5, 0.125)],
    [(-1.0, -1.0 / 6.0), (0.0, -4.0 / 6.0), (1.0, -1.0 / 6.0)],
];

/// Bounds on the free final time, s.
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FinalTimeBounds {
    pub min: f64,
    pub max: f64,
}

impl Default for FinalTimeBounds {
    fn default() -> Self {
        Self {
            min: 0.2,
            max: 10.0,
        }
    }
}

/// The NLP of one optimal control problem: from `x0` to `target` with `nodes` nodes.
#[derive(Clone)]
pub struct HermiteSimpson<'p> {
    problem: &'p dyn Problem,
    pub nodes: usize,
    pub x0: Vec<f64>,
    pub target: Vec<f64>,
    pub cost: CostWeights,
    pub final_time: FinalTimeBounds,
    /// Simpson weight of each grid point, ∫L dt ≈ h Σ_j w_j L_j.
    weights: Vec<f64>,
    nx: usize,
    nu: usize,
    /// Entries `(r, c)` of a defect block `a I + b h [∂f/∂x | ∂f/∂u]`, row-major: the
    /// problem's Jacobian pattern with the identity on the states.
    block_pattern: Vec<(usize, usize)>,
    /// The problem's contracted-Hessian entries `(r, c)`, `r ≤ c`.
    hessian_pattern: Vec<(usize, usize)>,
}

impl std::fmt::Debug for HermiteSimpson<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HermiteSimpson")
            .field("problem", &self.problem.name())
            .field("nodes", &self.nodes)
            .field("x0", &self.x0)
            .field("target", &self.target)
            .field("cost", &self.cost)
            .field("final_time", &self.final_time)
            .finish()
    }
}

impl<'p> HermiteSimpson<'p> {
    /// `nodes ≥ 2`; `x0` and `target` hold the problem's nx states, `cost` its nu controls.
    pub fn new(
        problem: &'p dyn Problem,
        nodes: usize,
        x0: &[f64],
        target: &[f64],
        cost: CostWeights,
        final_time: FinalTimeBounds,
    ) -> Self {
        assert!(nodes >= 2, "Hermite-Simpson needs at least two nodes");
        let (nx, nu) = (problem.nx(), problem.nu());
        assert!(
            x0.len() == nx && target.len() == nx,
            "x0 and target need {nx} states"
        );
        assert!(
            cost.control_sq.len() == nu && cost.control_reference.len() == nu,
            "the cost needs {nu} control weights and references"
        );
        let points = 2 * nodes - 1;
        let weights = (0..points)
            .map(|j| match j {
                0 => 1.0 / 6.0,
                j if j == points - 1 => 1.0 / 6.0,
                j if j % 2 == 1 => 4.0 / 6.0,
                _ => 2.0 / 6.0,
            })
            .collect();
        let mut block_pattern = problem.jacobian_pattern();
        block_pattern.extend((0..nx).map(|r| (r, r)));
        block_pattern.sort_unstable();
        block_pattern.dedup();
        Self {
            problem,
            nodes,
            x0: x0.to_vec(),
            target: target.to_vec(),
            cost,
            final_time,
            weights,
            nx,
            nu,
            block_pattern,
            hessian_pattern: problem.hessian_pattern(),
        }
    }

    pub fn problem(&self) -> &'p dyn Problem {
        self.problem
    }

    /// States and controls per grid point.
    fn nxu(&self) -> usize {
        self.nx + self.nu
    }

    pub fn points(&self) -> usize {
        2 * self.nodes - 1
    }

    /// Index of T in the decision vector.
    pub fn time_index(&self) -> usize {
        self.nxu() * self.points()
    }

    pub fn intervals(&self) -> usize {
        self.nodes - 1
    }

    /// Rows of the initial and then the terminal boundary conditions.
    pub fn boundary_rows(&self) -> (usize, usize) {
        let first = 2 * self.nx * self.intervals();
        (first, first + self.nx)
    }

    /// Where a grid point's states start in the decision vector.
    pub fn point_offset(&self, point: usize) -> usize {
        self.nxu() * point
    }

    /// The nx states at a grid point.
    pub fn state<'z>(&self, z: &'z [f64], point: usize) -> &'z [f64] {
        let o = self.nxu() * point;
        &z[o..o + self.nx]
    }

    /// The nu controls at a grid point.
    pub fn control<'z>(&self, z: &'z [f64], point: usize) -> &'z [f64] {
        let o = self.nxu() * point + self.nx;
        &z[o..o + self.nu]
    }

    /// The decision vector of a trajectory on this grid: per point its states and controls.
    pub fn pack<X: AsRef<[f64]>, U: AsRef<[f64]>>(
        &self,
        x: &[X],
        u: &[U],
        t_final: f64,
    ) -> Vec<f64> {
        let (nx, nxu) = (self.nx, self.nxu());
        let mut z = vec![0.0; self.time_index() + 1];
        for (j, (x, u)) in x.iter().zip(u).enumerate() {
            z[nxu * j..nxu * j + nx].copy_from_slice(x.as_ref());
            z[nxu * j + nx..nxu * (j + 1)].copy_from_slice(u.as_ref());
        }
        z[self.time_index()] = t_final;
        z
    }

    /// Time of each grid point for final time `t_final`.
    pub fn grid(&self, t_final: f64) -> Vec<f64> {
        let last = (self.points() - 1) as f64;
        (0..self.points())
            .map(|j| t_final * j as f64 / last)
            .collect()
    }

    /// Running cost integrand at a point.
    fn running_cost(&self, u: &[f64]) -> f64 {
        let w = &self.cost;
        (0..self.nu)
            .map(|i| {
                let d = u[i] - w.control_reference[i];
                w.control_sq[i] * d * d
            })
            .fold(0.0, |l, term| l + term)
    }

    /// The running cost's gradient in u at a point into `grad` (nu values).
    fn running_cost_gradient(&self, u: &[f64], grad: &mut [f64]) {
        let w = &self.cost;
        for (i, g) in grad.iter_mut().enumerate() {
            *g = 2.0 * w.control_sq[i] * (u[i] - w.control_reference[i]);
        }
    }

    fn interval_points(k: usize) -> [usize; 3] {
        [2 * k, 2 * k + 1, 2 * k + 2]
    }

    /// f at every grid point, nx values per point.
    fn dynamics_at_points(&self, z: &[f64]) -> Vec<f64> {
        let nx = self.nx;
        let mut f = vec![0.0; nx * self.points()];
        for (j, out) in f.chunks_exact_mut(nx).enumerate() {
            self.problem
                .dynamics(self.state(z, j), self.control(z, j), out);
        }
        f
    }

    /// `[∂f/∂x | ∂f/∂u]` at a grid point into `out` (nx × nxu, row-major).
    fn jacobian_at(&self, z: &[f64], point: usize, out: &mut [f64]) {
        self.problem
            .jacobian(self.state(z, point), self.control(z, point), out);
    }
}

impl Nlp for HermiteSimpson<'_> {
    fn num_variables(&self) -> usize {
        self.time_index() + 1
    }

    fn num_constraints(&self) -> usize {
        2 * self.nx * self.intervals() + 2 * self.nx
    }

    fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        let spec = self.problem.spec();
        let nxu = self.nxu();
        for j in 0..self.points() {
            for (i, v) in spec.states.iter().chain(&spec.controls).enumerate() {
                lower[nxu * j + i] = v.lower;
                upper[nxu * j + i] = v.upper;
            }
        }
        let t = self.time_index();
        lower[t] = self.final_time.min;
        upper[t] = self.final_time.max;
    }

    fn objective(&self, z: &[f64]) -> f64 {
        let t_final = z[self.time_index()];
        let h = t_final / self.intervals() as f64;
        let running: f64 = (0..self.points())
            .map(|j| self.weights[j] * self.running_cost(self.control(z, j)))
            .sum();
        self.cost.time * t_final + h * running
    }

    fn gradient(&self, z: &[f64], grad: &mut [f64]) {
        grad.fill(0.0);
        let (nx, nxu) = (self.nx, self.nxu());
        let ti = self.time_index();
        let intervals = self.intervals() as f64;
        let h = z[ti] / intervals;
        let mut dl = vec![0.0; self.nu];
        let mut running = 0.0;
        for j in 0..self.points() {
            let u = self.control(z, j);
            running += self.weights[j] * self.running_cost(u);
            self.running_cost_gradient(u, &mut dl);
            for (i, d) in dl.iter().enumerate() {
                grad[nxu * j + nx + i] = h * self.weights[j] * d;
            }
        }
        grad[ti] = self.cost.time + running / intervals;
    }

    fn constraints(&self, z: &[f64], c: &mut [f64]) {
        let (nx, nxu) = (self.nx, self.nxu());
        let h = z[self.time_index()] / self.intervals() as f64;
        let f = self.dynamics_at_points(z);
        for k in 0..self.intervals() {
            let pts = Self::interval_points(k);
            for (blk, coef) in DEFECT_BLOCKS.iter().enumerate() {
                let base = 2 * nx * k + nx * blk;
                for r in 0..nx {
                    c[base + r] = pts
                        .iter()
                        .zip(coef)
                        .map(|(&p, &(a, b))| a * z[nxu * p + r] + b * h * f[nx * p + r])
                        .sum();
                }
            }
        }
        let (first, last) = self.boundary_rows();
        let end = self.points() - 1;
        for r in 0..nx {
            c[first + r] = z[r] - self.x0[r];
            c[last + r] = z[nxu * end + r] - self.target[r];
        }
    }

    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        let (nx, nxu) = (self.nx, self.nxu());
        let ti = self.time_index();
        let mut pattern = Vec::new();
        for k in 0..self.intervals() {
            for blk in 0..2 {
                let base = 2 * nx * k + nx * blk;
                for p in Self::interval_points(k) {
                    pattern.extend(
                        self.block_pattern
                            .iter()
                            .map(|&(r, c)| (base + r, nxu * p + c)),
                    );
                }
                pattern.extend((0..nx).map(|r| (base + r, ti)));
            }
        }
        let (first, last) = self.boundary_rows();
        let end = self.points() - 1;
        pattern.extend((0..nx).map(|r| (first + r, r)));
        pattern.extend((0..nx).map(|r| (last + r, nxu * end + r)));
        pattern
    }

    fn jacobian_values(&self, z: &[f64], values: &mut [f64]) {
        let (nx, nxu) = (self.nx, self.nxu());
        let intervals = self.intervals() as f64;
        let h = z[self.time_index()] / intervals;
        let f = self.dynamics_at_points(z);
        let block = nx * nxu;
        let mut jac = vec![0.0; 3 * block];
        let mut v = 0;
        for k in 0..self.intervals() {
            let pts = Self::interval_points(k);
            // An interval's first point is the last one's end: its Jacobian is carried over.
            let first = if k == 0 {
                0
            } else {
                jac.copy_within(2 * block.., 0);
                1
            };
            for (i, &p) in pts.iter().enumerate().skip(first) {
                self.jacobian_at(z, p, &mut jac[i * block..(i + 1) * block]);
            }
            for coef in &DEFECT_BLOCKS {
                for (i, &(a, b)) in coef.iter().enumerate() {
                    let jac = &jac[i * block..(i + 1) * block];
                    for &(r, c) in &self.block_pattern {
                        let identity = if r == c { a } else { 0.0 };
                        values[v] = identity + b * h * jac[r * nxu + c];
                        v += 1;
                    }
                }
                for r in 0..nx {
                    values[v] = coef
                        .iter()
                        .zip(&pts)
                        .map(|(&(_, b), &p)| b * f[nx * p + r])
                        .sum::<f64>()
                        / intervals;
                    v += 1;
                }
            }
        }
        values[v..v + 2 * nx].fill(1.0);
    }

    fn hessian_layout(&self) -> HessianLayout {
        let (nx, nxu) = (self.nx, self.nxu());
        let ti = self.time_index();
        // Per point [x, u, T]: the dynamics fill the problem's Hessian pattern, the running
        // costs the controls' diagonal, and T couples with everything (hessian_values fills
        // no more).
        let t = nxu;
        let mut local = self.hessian_pattern.clone();
        local.extend((nx..nxu).map(|c| (c, c)));
        local.sort_unstable();
        local.dedup();
        local.extend((0..=t).map(|c| (c, t)));
        HessianLayout {
            blocks: (0..self.points())
                .map(|j| (nxu * j..nxu * (j + 1)).chain([ti]).collect())
                .collect(),
            nonzeros: Some(vec![local; self.points()]),
        }
    }

    fn hessian_values(&self, z: &[f64], sigma: f64, lambda: &[f64], blocks: &mut [Vec<f64>]) {
        let (nx, nu, nxu) = (self.nx, self.nu, self.nxu());
        let k_ = nxu + 1;
        let t = nxu;
        let intervals = self.intervals() as f64;
        let h = z[self.time_index()] / intervals;
        // ψ_p = Σ b_p λ_block over the defect blocks that contain point p.
        let mut psi = vec![0.0; nx * self.points()];
        for k in 0..self.intervals() {
            for (blk, coef) in DEFECT_BLOCKS.iter().enumerate() {
                let base = 2 * nx * k + nx * blk;
                for (&p, &(_, b)) in Self::interval_points(k).iter().zip(coef) {
                    for r in 0..nx {
                        psi[nx * p + r] += b * lambda[base + r];
                    }
                }
            }
        }
        let mut hf = vec![0.0; nxu * nxu];
        let mut jac = vec![0.0; nx * nxu];
        let mut cross = vec![0.0; nxu];
        let mut dl = vec![0.0; nu];
        for (j, block) in blocks.iter_mut().enumerate() {
            block.fill(0.0);
            let (x, u) = (self.state(z, j), self.control(z, j));
            let psi = &psi[nx * j..nx * (j + 1)];
            // Dynamics: h ∇²(ψᵀf) and the cross term with T, ψᵀ∇f / (K−1).
            self.problem.contracted_hessian(x, u, psi, &mut hf);
            for &(r, c) in &self.hessian_pattern {
                block[r * k_ + c] = h * hf[r * nxu + c];
                block[c * k_ + r] = h * hf[r * nxu + c];
            }
            // Over the Jacobian's pattern only, row by row within each column as a dense sum
            // would add them: its other entries are exact zeros.
            self.problem.jacobian(x, u, &mut jac);
            cross.fill(0.0);
            for &(r, c) in &self.block_pattern {
                cross[c] += psi[r] * jac[r * nxu + c];
            }
            for (col, sum) in cross.iter().enumerate() {
                block[col * k_ + t] = sum / intervals;
                block[t * k_ + col] = sum / intervals;
            }
            // Running cost σ h w_j L(u_j).
            let w = sigma * self.weights[j];
            self.running_cost_gradient(u, &mut dl);
            for (i, d) in dl.iter().enumerate() {
                let c = nx + i;
                block[c * k_ + c] += w * h * 2.0 * self.cost.control_sq[i];
                block[c * k_ + t] += w * d / intervals;
                block[t * k_ + c] += w * d / intervals;
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small transcription (K = 5) of the quadcopter with every cost term and a target off
    /// the origin.
    pub(crate) fn problem() -> HermiteSimpson<'static> {
        HermiteSimpson::new(
            crate::problem::by_name("quadcopter").unwrap(),
            5,
            &[-5.0, 2.0, 0.0, 2.0, 0.1],
            &[0.5, 0.0, -0.3, 0.0, 0.0],
            CostWeights {
                time: 0.7,
                control_sq: vec![1.0, 0.3],
                control_reference: vec![0.0, 0.0],
            },
            FinalTimeBounds::default(),
        )
    }

    /// A generic point with every quantity nonzero and no symmetry.
    fn point(nlp: &HermiteSimpson) -> Vec<f64> {
        (0..nlp.num_variables())
            .map(|i| {
                if i == nlp.time_index() {
                    1.7
                } else {
                    ((i as f64) * 0.7311).sin() * 2.0 + 0.5
                }
            })
            .collect()
    }

    #[test]
    fn derivatives_match_central_differences() {
        let nlp = problem();
        let lambda: Vec<f64> = (0..nlp.num_constraints())
            .map(|i| ((i as f64) * 1.37).cos())
            .collect();
        crate::sqp::assert_derivatives(&nlp, &point(&nlp), &lambda, 0.8);
    }

    /// Every registered problem's transcription, with a reference control and a time weight,
    /// so that each term of the objective and every block of the Jacobian and Hessian is
    /// checked against differences.
    #[test]
    fn every_problems_transcription_matches_central_differences() {
        for p in crate::problem::registry() {
            let spec = p.spec();
            let task = &spec.sample_tasks(3, 1)[0];
            let cost = CostWeights {
                time: 0.4,
                control_sq: (0..p.nu()).map(|i| 0.5 + 0.25 * i as f64).collect(),
                control_reference: p.nominal_control(),
            };
            let nlp =
                HermiteSimpson::new(p, 4, &task.x0, &task.goal, cost, FinalTimeBounds::default());
            let z: Vec<f64> = (0..nlp.num_variables())
                .map(|i| {
                    if i == nlp.time_index() {
                        1.3
                    } else {
                        ((i as f64) * 0.7311).sin() * 0.4 + 0.1
                    }
                })
                .collect();
            let lambda: Vec<f64> = (0..nlp.num_constraints())
                .map(|i| ((i as f64) * 1.37).cos())
                .collect();
            let check = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                crate::sqp::assert_derivatives(&nlp, &z, &lambda, 0.8)
            }));
            assert!(check.is_ok(), "{}", p.name());
        }
    }

    #[test]
    fn simpson_weights_integrate_a_constant_exactly() {
        let nlp = problem();
        let total: f64 = nlp.weights.iter().sum::<f64>() * 1.0 / nlp.intervals() as f64;
        assert!((total - 1.0).abs() < 1e-15);
    }
}
