//! Hermite–Simpson direct collocation (separated form) of the quadcopter's optimal control problem.
//!
//! K nodes give 2K−1 uniformly spaced grid points `j = 0..2K−2`: node k is point 2k and the
//! midpoint of interval k is point 2k+1; the interval length is h = T/(K−1). The decision
//! vector is `[x, vx, z, vz, θ, F, ω]` at every point, then the free final time T.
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

use crate::dynamics::{DEFECT_BLOCK_PATTERN, NX, NXU, QuadcopterParams, State};
use crate::sqp::{HessianLayout, Nlp};

/// `J = time·T + ∫ (thrust_sq·F² + pitch_rate_sq·ω²) dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostWeights {
    pub time: f64,
    pub thrust_sq: f64,
    pub pitch_rate_sq: f64,
}

/// Coefficients `(a, b)` of the three points of an interval in each defect block.
const DEFECT_BLOCKS: [[(f64, f64); 3]; 2] = [
    [(-0.5, -0.125), (1.0, 0.0), (-0.5, 0.125)],
    [(-1.0, -1.0 / 6.0), (0.0, -4.0 / 6.0), (1.0, -1.0 / 6.0)],
];

/// Bounds on the free final time, s.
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
#[derive(Debug, Clone)]
pub struct HermiteSimpson {
    pub params: QuadcopterParams,
    pub nodes: usize,
    pub x0: State,
    pub target: State,
    pub cost: CostWeights,
    pub final_time: FinalTimeBounds,
    /// Simpson weight of each grid point, ∫L dt ≈ h Σ_j w_j L_j.
    weights: Vec<f64>,
}

impl HermiteSimpson {
    /// `nodes ≥ 2`.
    pub fn new(
        params: QuadcopterParams,
        nodes: usize,
        x0: State,
        target: State,
        cost: CostWeights,
        final_time: FinalTimeBounds,
    ) -> Self {
        assert!(nodes >= 2, "Hermite-Simpson needs at least two nodes");
        let points = 2 * nodes - 1;
        let weights = (0..points)
            .map(|j| match j {
                0 => 1.0 / 6.0,
                j if j == points - 1 => 1.0 / 6.0,
                j if j % 2 == 1 => 4.0 / 6.0,
                _ => 2.0 / 6.0,
            })
            .collect();
        Self {
            params,
            nodes,
            x0,
            target,
            cost,
            final_time,
            weights,
        }
    }

    pub fn points(&self) -> usize {
        2 * self.nodes - 1
    }

    /// Index of T in the decision vector.
    pub fn time_index(&self) -> usize {
        NXU * self.points()
    }

    pub fn intervals(&self) -> usize {
        self.nodes - 1
    }

    /// Rows of the initial and then the terminal boundary conditions.
    pub fn boundary_rows(&self) -> (usize, usize) {
        let first = 2 * NX * self.intervals();
        (first, first + NX)
    }

    pub fn state(&self, z: &[f64], point: usize) -> State {
        let o = NXU * point;
        [z[o], z[o + 1], z[o + 2], z[o + 3], z[o + 4]]
    }

    pub fn control(&self, z: &[f64], point: usize) -> [f64; 2] {
        let o = NXU * point + NX;
        [z[o], z[o + 1]]
    }

    /// The decision vector of a trajectory on this grid.
    pub fn pack(&self, x: &[State], u: &[[f64; 2]], t_final: f64) -> Vec<f64> {
        let mut z = vec![0.0; self.time_index() + 1];
        for (j, (x, u)) in x.iter().zip(u).enumerate() {
            z[NXU * j..NXU * j + NX].copy_from_slice(x);
            z[NXU * j + NX..NXU * (j + 1)].copy_from_slice(u);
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

    /// Running cost integrand at a point and its gradient in (F, ω).
    fn running_cost(&self, u: &[f64; 2]) -> (f64, [f64; 2]) {
        let (a, b) = (self.cost.thrust_sq, self.cost.pitch_rate_sq);
        (
            a * u[0] * u[0] + b * u[1] * u[1],
            [2.0 * a * u[0], 2.0 * b * u[1]],
        )
    }

    fn interval_points(k: usize) -> [usize; 3] {
        [2 * k, 2 * k + 1, 2 * k + 2]
    }
}

impl Nlp for HermiteSimpson {
    fn num_variables(&self) -> usize {
        self.time_index() + 1
    }

    fn num_constraints(&self) -> usize {
        2 * NX * self.intervals() + 2 * NX
    }

    fn bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.fill(f64::NEG_INFINITY);
        upper.fill(f64::INFINITY);
        let p = &self.params;
        for j in 0..self.points() {
            let o = NXU * j;
            lower[o + 4] = -p.theta_max;
            upper[o + 4] = p.theta_max;
            lower[o + 5] = 0.0;
            upper[o + 5] = p.thrust_max;
            lower[o + 6] = -p.omega_max;
            upper[o + 6] = p.omega_max;
        }
        let t = self.time_index();
        lower[t] = self.final_time.min;
        upper[t] = self.final_time.max;
    }

    fn objective(&self, z: &[f64]) -> f64 {
        let t_final = z[self.time_index()];
        let h = t_final / self.intervals() as f64;
        let running: f64 = (0..self.points())
            .map(|j| self.weights[j] * self.running_cost(&self.control(z, j)).0)
            .sum();
        self.cost.time * t_final + h * running
    }

    fn gradient(&self, z: &[f64], grad: &mut [f64]) {
        grad.fill(0.0);
        let ti = self.time_index();
        let intervals = self.intervals() as f64;
        let h = z[ti] / intervals;
        let mut running = 0.0;
        for j in 0..self.points() {
            let (l, dl) = self.running_cost(&self.control(z, j));
            running += self.weights[j] * l;
            grad[NXU * j + 5] = h * self.weights[j] * dl[0];
            grad[NXU * j + 6] = h * self.weights[j] * dl[1];
        }
        grad[ti] = self.cost.time + running / intervals;
    }

    fn constraints(&self, z: &[f64], c: &mut [f64]) {
        let h = z[self.time_index()] / self.intervals() as f64;
        let f: Vec<State> = (0..self.points())
            .map(|j| self.params.f(&self.state(z, j), &self.control(z, j)))
            .collect();
        for k in 0..self.intervals() {
            let pts = Self::interval_points(k);
            for (blk, coef) in DEFECT_BLOCKS.iter().enumerate() {
                let base = 2 * NX * k + NX * blk;
                for r in 0..NX {
                    c[base + r] = pts
                        .iter()
                        .zip(coef)
                        .map(|(&p, &(a, b))| a * z[NXU * p + r] + b * h * f[p][r])
                        .sum();
                }
            }
        }
        let (first, last) = self.boundary_rows();
        let end = self.points() - 1;
        for r in 0..NX {
            c[first + r] = z[r] - self.x0[r];
            c[last + r] = z[NXU * end + r] - self.target[r];
        }
    }

    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        let ti = self.time_index();
        let mut pattern = Vec::new();
        for k in 0..self.intervals() {
            for blk in 0..2 {
                let base = 2 * NX * k + NX * blk;
                for p in Self::interval_points(k) {
                    pattern.extend(
                        DEFECT_BLOCK_PATTERN
                            .iter()
                            .map(|&(r, c)| (base + r, NXU * p + c)),
                    );
                }
                pattern.extend((0..NX).map(|r| (base + r, ti)));
            }
        }
        let (first, last) = self.boundary_rows();
        let end = self.points() - 1;
        pattern.extend((0..NX).map(|r| (first + r, r)));
        pattern.extend((0..NX).map(|r| (last + r, NXU * end + r)));
        pattern
    }

    fn jacobian_values(&self, z: &[f64], values: &mut [f64]) {
        let intervals = self.intervals() as f64;
        let h = z[self.time_index()] / intervals;
        let mut v = 0;
        let mut fs = [[0.0; NX]; 3];
        for k in 0..self.intervals() {
            let pts = Self::interval_points(k);
            let jac = pts.map(|p| self.params.jacobian(&self.state(z, p), &self.control(z, p)));
            for (i, &p) in pts.iter().enumerate() {
                fs[i] = self.params.f(&self.state(z, p), &self.control(z, p));
            }
            for coef in &DEFECT_BLOCKS {
                for (i, &(a, b)) in coef.iter().enumerate() {
                    for &(r, c) in &DEFECT_BLOCK_PATTERN {
                        let identity = if r == c { a } else { 0.0 };
                        values[v] = identity + b * h * jac[i][r][c];
                        v += 1;
                    }
                }
                for r in 0..NX {
                    values[v] = coef
                        .iter()
                        .zip(&fs)
                        .map(|(&(_, b), f)| b * f[r])
                        .sum::<f64>()
                        / intervals;
                    v += 1;
                }
            }
        }
        values[v..v + 2 * NX].fill(1.0);
    }

    fn hessian_layout(&self) -> HessianLayout {
        let ti = self.time_index();
        // Per point [x, vx, z, vz, θ, F, ω, T]: the dynamics fill θθ and θF, the running
        // costs FF and ωω, and T couples with everything (hessian_values fills no more).
        const T: usize = NXU;
        let mut local = vec![(4, 4), (4, 5), (5, 5), (6, 6)];
        local.extend((0..=T).map(|c| (c, T)));
        HessianLayout {
            blocks: (0..self.points())
                .map(|j| (NXU * j..NXU * (j + 1)).chain([ti]).collect())
                .collect(),
            nonzeros: Some(vec![local; self.points()]),
        }
    }

    fn hessian_values(&self, z: &[f64], sigma: f64, lambda: &[f64], blocks: &mut [Vec<f64>]) {
        const K: usize = NXU + 1;
        const T: usize = NXU;
        let intervals = self.intervals() as f64;
        let h = z[self.time_index()] / intervals;
        // ψ_p = Σ b_p λ_block over the defect blocks that contain point p.
        let mut psi = vec![[0.0; NX]; self.points()];
        for k in 0..self.intervals() {
            for (blk, coef) in DEFECT_BLOCKS.iter().enumerate() {
                let base = 2 * NX * k + NX * blk;
                for (&p, &(_, b)) in Self::interval_points(k).iter().zip(coef) {
                    for r in 0..NX {
                        psi[p][r] += b * lambda[base + r];
                    }
                }
            }
        }
        for (j, block) in blocks.iter_mut().enumerate() {
            block.fill(0.0);
            let (x, u) = (self.state(z, j), self.control(z, j));
            // Dynamics: h ∇²(ψᵀf) and the cross term with T, ψᵀ∇f / (K−1).
            let hf = self.params.contracted_hessian(&x, &u, &psi[j]);
            block[4 * K + 4] = h * hf.theta_theta;
            block[4 * K + 5] = h * hf.theta_thrust;
            block[5 * K + 4] = h * hf.theta_thrust;
            let jac = self.params.jacobian(&x, &u);
            for col in 0..NXU {
                let cross: f64 = (0..NX).map(|r| psi[j][r] * jac[r][col]).sum::<f64>() / intervals;
                block[col * K + T] = cross;
                block[T * K + col] = cross;
            }
            // Running cost σ h w_j L(u_j).
            let w = sigma * self.weights[j];
            let (_, dl) = self.running_cost(&u);
            block[5 * K + 5] += w * h * 2.0 * self.cost.thrust_sq;
            block[6 * K + 6] += w * h * 2.0 * self.cost.pitch_rate_sq;
            for (i, d) in dl.iter().enumerate() {
                block[(5 + i) * K + T] += w * d / intervals;
                block[T * K + 5 + i] += w * d / intervals;
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small transcription (K = 5) with every cost term and a target off the origin.
    pub(crate) fn problem() -> HermiteSimpson {
        HermiteSimpson::new(
            QuadcopterParams::default(),
            5,
            [-5.0, 2.0, 0.0, 2.0, 0.1],
            [0.5, 0.0, -0.3, 0.0, 0.0],
            CostWeights {
                time: 0.7,
                thrust_sq: 1.0,
                pitch_rate_sq: 0.3,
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

    #[test]
    fn simpson_weights_integrate_a_constant_exactly() {
        let nlp = problem();
        let total: f64 = nlp.weights.iter().sum::<f64>() * 1.0 / nlp.intervals() as f64;
        assert!((total - 1.0).abs() < 1e-15);
    }
}
