//! The 2-D quadcopter of the paper (its eq. 2 and Table 2).
//!
//! State `[x, vx, z, vz, theta]` (m, m/s, m, m/s, rad), control `[F_T, omega]` (N, rad/s):
//!
//! ```text
//! x'  = vx
//! vx' = F/m sin(theta) - beta vx
//! z'  = vz
//! vz' = F/m cos(theta) - g - beta vz
//! theta' = omega
//! ```

use serde::{Deserialize, Serialize};

/// Number of state variables.
pub const NX: usize = 5;
/// Number of control variables.
pub const NU: usize = 2;
/// State and control stacked, the per-point block of the transcription.
pub const NXU: usize = NX + NU;

/// `[x, vx, z, vz, theta]` in m, m/s, m, m/s, rad.
pub type State = [f64; NX];
/// `[thrust, pitch_rate]` in N, rad/s.
pub type Control = [f64; NU];

/// Index of each state in [`State`].
pub mod idx {
    pub const X: usize = 0;
    pub const VX: usize = 1;
    pub const Z: usize = 2;
    pub const VZ: usize = 3;
    pub const THETA: usize = 4;
    /// Controls, counted in the stacked `[state, control]` block.
    pub const THRUST: usize = 5;
    pub const PITCH_RATE: usize = 6;
}

/// Physical parameters and actuator limits; [`Default`] is the paper's Table 2 (Parrot Bebop).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QuadcopterParams {
    /// Mass, kg.
    pub mass: f64,
    /// Gravitational acceleration, m/s².
    pub gravity: f64,
    /// Linear drag coefficient β, 1/s.
    pub drag: f64,
    /// Pitch limit |θ| ≤ θmax, rad.
    pub theta_max: f64,
    /// Thrust limit 0 ≤ F ≤ Fmax, N.
    pub thrust_max: f64,
    /// Pitch-rate limit |ω| ≤ ωmax, rad/s.
    pub omega_max: f64,
}

impl Default for QuadcopterParams {
    fn default() -> Self {
        Self {
            mass: 0.38905,
            gravity: 9.81,
            drag: 0.5,
            theta_max: std::f64::consts::FRAC_PI_4,
            thrust_max: 9.1,
            omega_max: 35.0,
        }
    }
}

/// `[∂f/∂x | ∂f/∂u]`, 5 rows × 7 columns.
pub type Jacobian = [[f64; NXU]; NX];

/// Sparsity of `[∂f/∂x | ∂f/∂u]` united with the identity on the state columns:
/// the pattern of every collocation-defect block, so the NLP Jacobian has a fixed structure.
pub const DEFECT_BLOCK_PATTERN: [(usize, usize); 12] = [
    (0, 0),
    (0, 1),
    (1, 1),
    (1, 4),
    (1, 5),
    (2, 2),
    (2, 3),
    (3, 3),
    (3, 4),
    (3, 5),
    (4, 4),
    (4, 6),
];

impl QuadcopterParams {
    /// Thrust that balances gravity at θ = 0, N.
    pub fn hover_thrust(&self) -> f64 {
        self.mass * self.gravity
    }

    /// The thrust F (N) and pitch θ (rad) that give acceleration `(ax, az)` (m/s²) at velocity
    /// `(vx, vz)` (m/s): eq. 2's translational rows solved for them, `F sin θ = m (ax + β vx)`
    /// and `F cos θ = m (az + g + β vz)`. The position (x, z) is a flat output of the vehicle,
    /// so a path of it fixes F and θ everywhere, unclipped.
    pub fn thrust_and_pitch_for(
        &self,
        velocity: (f64, f64),
        acceleration: (f64, f64),
    ) -> (f64, f64) {
        let fx = self.mass * (acceleration.0 + self.drag * velocity.0);
        let fz = self.mass * (acceleration.1 + self.gravity + self.drag * velocity.1);
        (fx.hypot(fz), fx.atan2(fz))
    }

    /// Clip a control to the actuator limits, as the physical vehicle would.
    pub fn clip_control(&self, u: &Control) -> Control {
        [
            u[0].clamp(0.0, self.thrust_max),
            u[1].clamp(-self.omega_max, self.omega_max),
        ]
    }

    /// ẋ = f(x, u).
    pub fn f(&self, x: &State, u: &Control) -> State {
        let (s, c) = x[idx::THETA].sin_cos();
        let a = u[0] / self.mass;
        [
            x[idx::VX],
            a * s - self.drag * x[idx::VX],
            x[idx::VZ],
            a * c - self.gravity - self.drag * x[idx::VZ],
            u[1],
        ]
    }

    /// `[∂f/∂x | ∂f/∂u]` at (x, u); its nonzeros lie in [`DEFECT_BLOCK_PATTERN`].
    pub fn jacobian(&self, x: &State, u: &Control) -> Jacobian {
        let (s, c) = x[idx::THETA].sin_cos();
        let inv_m = 1.0 / self.mass;
        let mut j = [[0.0; NXU]; NX];
        j[0][idx::VX] = 1.0;
        j[1][idx::VX] = -self.drag;
        j[1][idx::THETA] = u[0] * inv_m * c;
        j[1][idx::THRUST] = inv_m * s;
        j[2][idx::VZ] = 1.0;
        j[3][idx::VZ] = -self.drag;
        j[3][idx::THETA] = -u[0] * inv_m * s;
        j[3][idx::THRUST] = inv_m * c;
        j[4][idx::PITCH_RATE] = 1.0;
        j
    }

    /// Second derivative of the contraction `ψᵀ f(x, u)` with respect to `[x, u]`.
    ///
    /// Only θ and F enter f nonlinearly, so the result is the symmetric 2×2 block
    /// `[[∂²/∂θ², ∂²/∂θ∂F], [·, ∂²/∂F²]]`; every other entry of the 7×7 Hessian is zero.
    pub fn contracted_hessian(&self, x: &State, u: &Control, psi: &State) -> ThetaThrustHessian {
        let (s, c) = x[idx::THETA].sin_cos();
        let inv_m = 1.0 / self.mass;
        ThetaThrustHessian {
            theta_theta: -u[0] * inv_m * (psi[1] * s + psi[3] * c),
            theta_thrust: inv_m * (psi[1] * c - psi[3] * s),
        }
    }
}

/// Nonzero part of `∇²(ψᵀ f)`: the (θ, θ) and (θ, F) entries; (F, F) is identically zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThetaThrustHessian {
    pub theta_theta: f64,
    pub theta_thrust: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    const X: State = [1.3, -0.7, -2.1, 0.4, 0.3];
    const U: Control = [5.2, -1.1];

    fn stack(x: &State, u: &Control) -> [f64; NXU] {
        [x[0], x[1], x[2], x[3], x[4], u[0], u[1]]
    }

    fn split(v: &[f64; NXU]) -> (State, Control) {
        ([v[0], v[1], v[2], v[3], v[4]], [v[5], v[6]])
    }

    /// The thrust and pitch found for an acceleration give that acceleration back through f.
    #[test]
    fn thrust_and_pitch_for_inverts_the_translational_dynamics() {
        let p = QuadcopterParams::default();
        for (v, a) in [
            ((1.3, -0.7), (2.0, -4.5)),
            ((-3.0, 2.5), (-6.0, 8.0)),
            ((0.0, 0.0), (0.0, 0.0)),
        ] {
            let (thrust, pitch) = p.thrust_and_pitch_for(v, a);
            let dx = p.f(&[0.4, v.0, -1.0, v.1, pitch], &[thrust, 0.0]);
            assert!(
                (dx[idx::VX] - a.0).abs() < 1e-12 && (dx[idx::VZ] - a.1).abs() < 1e-12,
                "{dx:?}"
            );
        }
        let (hover, level) = p.thrust_and_pitch_for((0.0, 0.0), (0.0, 0.0));
        assert!((hover - p.hover_thrust()).abs() < 1e-12 && level == 0.0);
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let p = QuadcopterParams::default();
        let j = p.jacobian(&X, &U);
        let h = 1e-6;
        for col in 0..NXU {
            let mut plus = stack(&X, &U);
            let mut minus = plus;
            plus[col] += h;
            minus[col] -= h;
            let (xp, up) = split(&plus);
            let (xm, um) = split(&minus);
            let (fp, fm) = (p.f(&xp, &up), p.f(&xm, &um));
            for row in 0..NX {
                let fd = (fp[row] - fm[row]) / (2.0 * h);
                assert!(
                    (fd - j[row][col]).abs() < 1e-7,
                    "d f{row} / d v{col}: analytic {} vs fd {fd}",
                    j[row][col]
                );
            }
        }
    }

    #[test]
    fn jacobian_nonzeros_lie_in_the_defect_pattern() {
        let p = QuadcopterParams::default();
        let j = p.jacobian(&X, &U);
        for (row, cols) in j.iter().enumerate() {
            for (col, v) in cols.iter().enumerate() {
                if *v != 0.0 {
                    assert!(DEFECT_BLOCK_PATTERN.contains(&(row, col)), "({row},{col})");
                }
            }
        }
    }

    #[test]
    fn contracted_hessian_matches_differences_of_the_jacobian() {
        let p = QuadcopterParams::default();
        let psi = [0.3, -1.7, 0.9, 2.2, -0.4];
        let hess = p.contracted_hessian(&X, &U, &psi);
        let h = 1e-6;
        // Row of ∇(ψᵀf) = ψᵀ J, differentiated by each variable.
        let grad = |v: &[f64; NXU]| -> [f64; NXU] {
            let (x, u) = split(v);
            let j = p.jacobian(&x, &u);
            let mut g = [0.0; NXU];
            for (r, row) in j.iter().enumerate() {
                for c in 0..NXU {
                    g[c] += psi[r] * row[c];
                }
            }
            g
        };
        let mut full = [[0.0; NXU]; NXU];
        for col in 0..NXU {
            let mut plus = stack(&X, &U);
            let mut minus = plus;
            plus[col] += h;
            minus[col] -= h;
            let (gp, gm) = (grad(&plus), grad(&minus));
            for row in 0..NXU {
                full[row][col] = (gp[row] - gm[row]) / (2.0 * h);
            }
        }
        for (r, row) in full.iter().enumerate() {
            for (c, fd) in row.iter().enumerate() {
                let analytic = match (r.min(c), r.max(c)) {
                    (idx::THETA, idx::THETA) => hess.theta_theta,
                    (idx::THETA, idx::THRUST) => hess.theta_thrust,
                    _ => 0.0,
                };
                assert!(
                    (fd - analytic).abs() < 1e-6,
                    "({r},{c}) analytic {analytic} vs fd {fd}"
                );
            }
        }
    }

    #[test]
    fn hover_is_an_equilibrium() {
        let p = QuadcopterParams::default();
        let f = p.f(&[3.0, 0.0, -4.0, 0.0, 0.0], &[p.hover_thrust(), 0.0]);
        assert!(f.iter().all(|v| v.abs() < 1e-12), "{f:?}");
    }
}
