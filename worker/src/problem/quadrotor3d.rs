//! `quadrotor3d`: GCImOpt's "drone3d" (gcimopt `experiments/drone3d.py`) on safe-control-gym's
//! `QuadType.THREE_D` model (`gym_pybullet_drones/quadrotor.py` l.512-564,
//! `math_and_models/transformations.py`) of the Crazyflie ([`super::cf2x`]);
//! docs/gcimopt-sources.md §4 cites every line.
//!
//! State `[x, x_dot, y, y_dot, z, z_dot, phi, theta, psi, p, q, r]` (m, m/s ×3; roll, pitch,
//! yaw in rad; body rates in rad/s), controls the four motor thrusts `[f1, f2, f3, f4]` (N).
//! As coded in scg quadrotor.py l.552-562:
//!
//! ```text
//! p̈os = Rz(ψ) Ry(θ) Rx(φ) [0, 0, Σf]/m − [0, 0, g]
//! τ    = [L/√2 (f1 + f2 − f3 − f4), L/√2 (−f1 + f2 + f3 − f4), γ (−f1 + f2 − f3 + f4)]
//! ω̇    = J⁻¹ (τ − ω × J ω),  J = diag(Ixx, Iyy, Izz)
//! (φ̇, θ̇, ψ̇) = W(φ, θ) ω,  W = [[1, sφ tθ, cφ tθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]
//! ```
//!
//! W is singular at θ = ±π/2; GCImOpt's bounds (every state in [−15, 15]) do not exclude it.

use super::cf2x::{ARM, GAMMA, GRAVITY, IXX, IYY, IZZ, MASS, thrust_bounds};
use super::dual::{self, Dynamics, Scalar};
use super::{
    Arrival, Goal, GoalRange, ObjectiveSpec, Problem, ProblemSpec, StateBox, TimeHold,
    ToleranceGroup, Variable,
};
use crate::sqp::interior_point::InteriorPointSettings;
use crate::transcription::FinalTimeBounds;
use std::f64::consts::SQRT_2;

pub(super) const NX: usize = 12;
pub(super) const N: usize = NX + 4;

pub(super) struct Quadrotor3d {
    spec: ProblemSpec,
}

impl Quadrotor3d {
    pub(super) fn safe_control_gym() -> Self {
        // One motor per control (n_mot = 1, scg quadrotor.py l.622-626).
        let [low, high] = thrust_bounds(1.0);
        // Every state in [−15, 15], angles and rates included (gc drone3d.py l.31-40).
        let bound = 15.0;
        let names = [
            ("x", "m"),
            ("x_dot", "m/s"),
            ("y", "m"),
            ("y_dot", "m/s"),
            ("z", "m"),
            ("z_dot", "m/s"),
            ("phi", "rad"),
            ("theta", "rad"),
            ("psi", "rad"),
            ("p", "rad/s"),
            ("q", "rad/s"),
            ("r", "rad/s"),
        ];
        // Hover at rest at a uniform position in [−2, 2]³, for both start and goal (RADIUS = 2,
        // gc drone3d.py l.46-77).
        let radius = 2.0;
        let at_rest = |i: usize| {
            if i.is_multiple_of(2) && i < 6 {
                radius
            } else {
                0.0
            }
        };
        let arrival = |states: Vec<usize>, tolerance| ToleranceGroup { states, tolerance };
        Self {
            spec: ProblemSpec {
                name: "quadrotor3d",
                summary: "GCImOpt's 3-D quadrotor (drone3d) on safe-control-gym's Crazyflie \
                          model: Euler angles, body rates, four motor thrusts; hover to hover",
                states: names
                    .iter()
                    .map(|&(name, unit)| Variable::new(name, unit, -bound, bound))
                    .collect(),
                controls: ["f1", "f2", "f3", "f4"]
                    .iter()
                    .map(|&name| Variable::new(name, "N", low, high))
                    .collect(),
                // ALPHA = 1: L = Σ fᵢ², Φ = 0 (gc drone3d.py l.26-28); T ∈ [0.01, 6] s (l.30);
                // 40 intervals (experiment/drone3d.yaml l.4).
                objectives: vec![ObjectiveSpec {
                    name: "energy",
                    formula: "J = ∫ (f1² + f2² + f3² + f4²) dt",
                    control_weights: vec![1.0; 4],
                    control_reference: vec![0.0; 4],
                    time_weight: 0.0,
                    final_time: FinalTimeBounds {
                        min: 0.01,
                        max: 6.0,
                    },
                    nodes: 41,
                    continuation: None,
                    warm_start_from: None,
                }],
                initial: StateBox {
                    lower: (0..NX).map(|i| -at_rest(i)).collect(),
                    upper: (0..NX).map(at_rest).collect(),
                },
                goal: Goal::Sampled {
                    components: (0..NX)
                        .map(|i| GoalRange::Interval {
                            lower: -at_rest(i),
                            upper: at_rest(i),
                        })
                        .collect(),
                },
                // ‖Δpos‖ ≤ 0.05 m, ‖Δvel‖ ≤ 0.05 m/s, every |Δangle| and |Δrate| ≤ 0.1, first
                // reached at or after t_min (gc drone3d.py l.150-172, policies.py l.265-293).
                arrival: Arrival {
                    groups: [arrival(vec![0, 2, 4], 0.05), arrival(vec![1, 3, 5], 0.05)]
                        .into_iter()
                        .chain((6..NX).map(|i| ToleranceGroup::one(i, 0.1)))
                        .collect(),
                    not_before_s: 0.01,
                },
            },
        }
    }
}

impl Dynamics<NX, N> for Quadrotor3d {
    fn rhs<D: Scalar>(&self, v: &[D; N]) -> [D; NX] {
        let [
            _,
            x_dot,
            _,
            y_dot,
            _,
            z_dot,
            phi,
            theta,
            psi,
            p,
            q,
            r,
            f1,
            f2,
            f3,
            f4,
        ] = *v;
        let (s_phi, c_phi) = phi.sin_cos();
        let (s_theta, c_theta) = theta.sin_cos();
        let (s_psi, c_psi) = psi.sin_cos();
        // R [0, 0, Σf]/m: the third column of Rz Ry Rx (transformations.py l.137-185).
        let a = (f1 + f2 + f3 + f4) / MASS;
        let ax = (c_psi * s_theta * c_phi + s_psi * s_phi) * a;
        let ay = (s_psi * s_theta * c_phi - c_psi * s_phi) * a;
        let az = c_theta * c_phi * a - GRAVITY;
        // Body torques (l.555-557) less ω × Jω, over J (l.558).
        let arm = ARM / SQRT_2;
        let tau_x = (f1 + f2 - f3 - f4) * arm;
        let tau_y = (-f1 + f2 + f3 - f4) * arm;
        let tau_z = (-f1 + f2 - f3 + f4) * GAMMA;
        let p_dot = (tau_x - q * r * (IZZ - IYY)) / IXX;
        let q_dot = (tau_y - p * r * (IXX - IZZ)) / IYY;
        let r_dot = (tau_z - p * q * (IYY - IXX)) / IZZ;
        // Euler-angle rates W(φ, θ) ω (l.559-561).
        let sec_theta = c_theta.recip();
        let tan_theta = s_theta * sec_theta;
        let phi_dot = p + (q * s_phi + r * c_phi) * tan_theta;
        let theta_dot = q * c_phi - r * s_phi;
        let psi_dot = (q * s_phi + r * c_phi) * sec_theta;
        [
            x_dot, ax, y_dot, ay, z_dot, az, phi_dot, theta_dot, psi_dot, p_dot, q_dot, r_dot,
        ]
    }
}

/// Columns in `[x, u]`: the angles, the body rates, the first thrust.
const PHI: usize = 6;
const THETA: usize = 7;
const PSI: usize = 8;
const P: usize = 9;
const Q: usize = 10;
const R: usize = 11;
const F1: usize = 12;

/// The thrust direction `c = R e3` (the third column of Rz(ψ) Ry(θ) Rx(φ)) with its first
/// and second derivatives in (φ, θ, ψ): `d[i][a] = ∂cᵢ/∂a`, `dd[i][a][b] = ∂²cᵢ/∂a∂b`.
struct ThrustDirection {
    c: [f64; 3],
    d: [[f64; 3]; 3],
    dd: [[[f64; 3]; 3]; 3],
}

impl ThrustDirection {
    fn at(phi: f64, theta: f64, psi: f64) -> Self {
        let (sf, cf) = phi.sin_cos();
        let (st, ct) = theta.sin_cos();
        let (sp, cp) = psi.sin_cos();
        let c1 = cp * st * cf + sp * sf;
        let c2 = sp * st * cf - cp * sf;
        let c3 = ct * cf;
        // Columns φ, θ, ψ.
        let d = [
            [
                -cp * st * sf + sp * cf,
                cp * ct * cf,
                -sp * st * cf + cp * sf,
            ],
            [-sp * st * sf - cp * cf, sp * ct * cf, c1],
            [-ct * sf, -st * cf, 0.0],
        ];
        let dd = [
            [
                [-c1, -cp * ct * sf, sp * st * sf + cp * cf],
                [-cp * ct * sf, -cp * st * cf, -sp * ct * cf],
                [sp * st * sf + cp * cf, -sp * ct * cf, -c1],
            ],
            [
                [-c2, -sp * ct * sf, -cp * st * sf + sp * cf],
                [-sp * ct * sf, -sp * st * cf, cp * ct * cf],
                [-cp * st * sf + sp * cf, cp * ct * cf, -c2],
            ],
            [[-c3, st * sf, 0.0], [st * sf, -c3, 0.0], [0.0, 0.0, 0.0]],
        ];
        Self {
            c: [c1, c2, c3],
            d,
            dd,
        }
    }
}

/// ∂τ/∂f over J: each row is one body axis's torque per newton of each motor, divided by the
/// axis's inertia (scg quadrotor.py l.555-558).
fn torque_rows() -> [[f64; 4]; 3] {
    let arm = ARM / SQRT_2;
    [
        [arm, arm, -arm, -arm].map(|v| v / IXX),
        [-arm, arm, arm, -arm].map(|v| v / IYY),
        [-GAMMA, GAMMA, -GAMMA, GAMMA].map(|v| v / IZZ),
    ]
}

impl Problem for Quadrotor3d {
    fn spec(&self) -> &ProblemSpec {
        &self.spec
    }

    /// T held within 1.3 of its guess first: on 1,000 tasks of seed 0, 100 % first try at
    /// 24.4 NLP iterations per task, against 100 % at 25.5 unheld (docs/TUNING.md, issue 25).
    fn time_hold(&self) -> Option<TimeHold> {
        Some(TimeHold {
            shorter: 1.3,
            longer: 1.3,
        })
    }

    /// 1.5 s, about the optimal T's median (1.34 s over 100 tasks; 10 % below 0.98 s, 10 % above
    /// 1.71 s): from the middle of the bounds (GCImOpt's guess) the interior point's first step
    /// radius holds T back, and it converged less often and slower (docs/TUNING.md, issue 25).
    fn time_guess(&self, _x0: &[f64], _goal: &[f64], _: &FinalTimeBounds) -> f64 {
        1.5
    }

    /// Without the step radius: from the hover guess the full Newton steps do not run into the
    /// bounds (±30 on every state, far from the starts), and the radius only slows them: on
    /// 1,000 tasks of seed 0, 100 % first try at 25.5 NLP iterations per task, against 99.4 %
    /// at 30.2 with it (docs/TUNING.md, issue 25).
    fn interior_point(&self, settings: InteriorPointSettings) -> InteriorPointSettings {
        InteriorPointSettings {
            step_radius_initial: 1.0,
            ..settings
        }
    }

    /// Hover: the weight shared by the four thrusts (GCImOpt's u = 0 lies outside their box).
    fn nominal_control(&self) -> Vec<f64> {
        vec![MASS * GRAVITY / 4.0; self.nu()]
    }

    /// Positions integrate velocities; the accelerations turn with (φ, θ, ψ) and scale with
    /// the thrusts; the Euler rates are W(φ, θ) ω; ω̇ couples the rates and the torques.
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        let thrusts = F1..N;
        let mut pattern = Vec::new();
        for row in [1, 3, 5] {
            pattern.push((row - 1, row));
            pattern.extend([PHI, THETA, PSI].map(|c| (row, c)));
            pattern.extend(thrusts.clone().map(|c| (row, c)));
        }
        pattern.extend([PHI, THETA, P, Q, R].map(|c| (6, c)));
        pattern.extend([PHI, Q, R].map(|c| (7, c)));
        pattern.extend([PHI, THETA, Q, R].map(|c| (8, c)));
        for (row, rates) in [(9, [Q, R]), (10, [P, R]), (11, [P, Q])] {
            pattern.extend(rates.map(|c| (row, c)));
            pattern.extend(thrusts.clone().map(|c| (row, c)));
        }
        pattern
    }

    /// The attitude's trigonometry, among the angles and with the thrusts and the rates; the
    /// gyroscopic products of the rates.
    fn hessian_pattern(&self) -> Vec<(usize, usize)> {
        let angles = [PHI, THETA, PSI];
        let mut pattern = Vec::new();
        for (i, &a) in angles.iter().enumerate() {
            pattern.extend(angles[i..].iter().map(|&b| (a, b)));
            pattern.extend((F1..N).map(|c| (a, c)));
        }
        pattern.extend([(PHI, Q), (PHI, R), (THETA, Q), (THETA, R)]);
        pattern.extend([(P, Q), (P, R), (Q, R)]);
        pattern.sort_unstable();
        pattern
    }

    fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        dual::value(self, x, u, out);
    }

    // Hand-written: num-dual's second-order pass over all 16 variables costs 55-85 µs a point,
    // where a whole interior-point iteration on the quadcopter costs about 3 µs a grid point
    // (docs/TUNING.md, issue 25). The tests hold both to num-dual's derivatives of `rhs`.
    fn jacobian(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let dir = ThrustDirection::at(x[PHI], x[THETA], x[PSI]);
        let a = u.iter().sum::<f64>() / MASS;
        let (p, q, r) = (x[P], x[Q], x[R]);
        let (sf, cf) = x[PHI].sin_cos();
        let (st, ct) = x[THETA].sin_cos();
        let (sec, tan) = (ct.recip(), st / ct);
        // w = q sφ + r cφ and its φ-derivative, which is θ̇.
        let (w, w_phi) = (q * sf + r * cf, q * cf - r * sf);
        out.fill(0.0);
        let mut set = |row: usize, col: usize, v: f64| out[row * N + col] = v;
        for (axis, row) in [1, 3, 5].into_iter().enumerate() {
            set(row - 1, row, 1.0);
            for (k, col) in [PHI, THETA, PSI].into_iter().enumerate() {
                set(row, col, a * dir.d[axis][k]);
            }
            for i in 0..4 {
                set(row, F1 + i, dir.c[axis] / MASS);
            }
        }
        // φ̇ = p + tθ w, θ̇ = w_φ, ψ̇ = secθ w.
        set(6, PHI, tan * w_phi);
        set(6, THETA, sec * sec * w);
        set(6, P, 1.0);
        set(6, Q, tan * sf);
        set(6, R, tan * cf);
        set(7, PHI, -w);
        set(7, Q, cf);
        set(7, R, -sf);
        set(8, PHI, sec * w_phi);
        set(8, THETA, sec * tan * w);
        set(8, Q, sec * sf);
        set(8, R, sec * cf);
        // ω̇ = J⁻¹ (τ − ω × Jω).
        set(9, Q, -(IZZ - IYY) * r / IXX);
        set(9, R, -(IZZ - IYY) * q / IXX);
        set(10, P, -(IXX - IZZ) * r / IYY);
        set(10, R, -(IXX - IZZ) * p / IYY);
        set(11, P, -(IYY - IXX) * q / IZZ);
        set(11, Q, -(IYY - IXX) * p / IZZ);
        for (axis, torque) in torque_rows().iter().enumerate() {
            for (i, v) in torque.iter().enumerate() {
                set(9 + axis, F1 + i, *v);
            }
        }
    }

    fn contracted_hessian(&self, x: &[f64], u: &[f64], psi: &[f64], out: &mut [f64]) {
        let dir = ThrustDirection::at(x[PHI], x[THETA], x[PSI]);
        let a = u.iter().sum::<f64>() / MASS;
        let (q, r) = (x[Q], x[R]);
        let (sf, cf) = x[PHI].sin_cos();
        let (st, ct) = x[THETA].sin_cos();
        let (sec, tan) = (ct.recip(), st / ct);
        let (w, w_phi) = (q * sf + r * cf, q * cf - r * sf);
        out.fill(0.0);
        let mut add = |row: usize, col: usize, v: f64| {
            out[row * N + col] += v;
            if row != col {
                out[col * N + row] += v;
            }
        };
        // Translation: a (ψ₁ c₁ + ψ₃ c₂ + ψ₅ c₃), bilinear in the angles' terms and Σf.
        let weights = [psi[1], psi[3], psi[5]];
        let angles = [PHI, THETA, PSI];
        for (k, &ak) in angles.iter().enumerate() {
            for (l, &al) in angles.iter().enumerate().skip(k) {
                let second: f64 = (0..3).map(|i| weights[i] * dir.dd[i][k][l]).sum();
                add(ak, al, a * second);
            }
            let first: f64 = (0..3).map(|i| weights[i] * dir.d[i][k]).sum::<f64>() / MASS;
            for i in 0..4 {
                add(ak, F1 + i, first);
            }
        }
        // Euler rates: ψ₆ p + g(θ) w + ψ₇ w_φ with g = ψ₆ tθ + ψ₈ secθ; w is linear in (q, r)
        // and w_φφ = −w.
        let g = psi[6] * tan + psi[8] * sec;
        let g1 = psi[6] * sec * sec + psi[8] * sec * tan;
        let g2 = psi[6] * 2.0 * sec * sec * tan + psi[8] * sec * (tan * tan + sec * sec);
        add(PHI, PHI, -g * w - psi[7] * w_phi);
        add(PHI, THETA, g1 * w_phi);
        add(THETA, THETA, g2 * w);
        add(PHI, Q, g * cf - psi[7] * sf);
        add(PHI, R, -g * sf - psi[7] * cf);
        add(THETA, Q, g1 * sf);
        add(THETA, R, g1 * cf);
        // Rates: the gyroscopic products −(ω × Jω)/J, constant curvature.
        add(Q, R, -psi[9] * (IZZ - IYY) / IXX);
        add(P, R, -psi[10] * (IXX - IZZ) / IYY);
        add(P, Q, -psi[11] * (IYY - IXX) / IZZ);
    }

    fn input_features(&self) -> Option<super::InputFeatures> {
        Some(INPUT_FEATURES)
    }
}

/// GCImOpt's input features (`experiments/drone3d.py`): x, y, z relative to the goal; φ, θ, ψ as sin, cos.
const INPUT_FEATURES: super::InputFeatures = super::InputFeatures {
    goal_relative: &[0, 2, 4],
    angles: &[6, 7, 8],
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::by_name;

    fn f(x: [f64; NX], u: [f64; 4]) -> [f64; NX] {
        let mut out = [f64::NAN; NX];
        by_name("quadrotor3d").unwrap().dynamics(&x, &u, &mut out);
        out
    }

    fn close(a: [f64; NX], b: [f64; NX]) {
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-9),
            "{a:?} vs {b:?}"
        );
    }

    const HOVER: f64 = MASS * GRAVITY / 4.0;

    /// Level at rest with every motor at m g / 4 = 0.06615 N hovers, whatever the yaw
    /// (scg quadrotor.py l.552-562: R e3 = e3 when φ = θ = 0).
    #[test]
    fn hover_thrust_is_an_equilibrium_at_any_yaw() {
        assert!((HOVER - 0.06615).abs() < 1e-15);
        let mut x = [0.0; NX];
        x[0] = 1.5;
        x[8] = 0.7;
        close(f(x, [HOVER; 4]), [0.0; NX]);
    }

    /// Same lines: motors 1, 2 up by 0.01 N and 3, 4 down by 0.01 N roll at
    /// L/√2 · 0.04 / Ixx = 80.206… rad/s² with no pitch or yaw torque; 2, 4 up and 1, 3 down yaw
    /// at γ · 0.04 / Izz = 46.316… rad/s². The total thrust is unchanged, so still no acceleration.
    #[test]
    fn differential_thrust_rolls_and_yaws() {
        let d = 0.01;
        let mut roll = [0.0; NX];
        roll[9] = 80.20611203744552;
        close(
            f([0.0; NX], [HOVER + d, HOVER + d, HOVER - d, HOVER - d]),
            roll,
        );
        let mut yaw = [0.0; NX];
        yaw[11] = 46.31628069766086;
        close(
            f([0.0; NX], [HOVER - d, HOVER + d, HOVER - d, HOVER + d]),
            yaw,
        );
    }

    /// Rolled by π/2 (φ, Rx turns body z to −y): all thrust along −y, none up. With body rates
    /// p = 0.5, r = −0.8 and level, the Euler rates are the body rates and the gyroscopic term
    /// gives q̇ = −(Ixx − Izz) p r / Iyy = −0.22 rad/s².
    #[test]
    fn a_roll_turns_the_thrust_and_rates_couple_through_the_inertia() {
        let mut x = [0.0; NX];
        x[6] = std::f64::consts::FRAC_PI_2;
        let out = f(x, [HOVER; 4]);
        assert!((out[3] + GRAVITY).abs() < 1e-12 && (out[5] + GRAVITY).abs() < 1e-12);
        let mut x = [0.0; NX];
        x[9] = 0.5;
        x[11] = -0.8;
        let mut expected = [0.0; NX];
        expected[6] = 0.5;
        expected[8] = -0.8;
        expected[10] = -0.21999999999999997;
        close(f(x, [HOVER; 4]), expected);
    }

    /// The shared check draws angles within 1 rad of hover; this one is far from it, near
    /// (but not at) the pitch singularity, rolled over and yawed more than a turn.
    #[test]
    fn derivatives_hold_at_large_angles() {
        let mut z = [0.0; N];
        z[..NX].copy_from_slice(&[
            0.3, -2.0, 1.1, 0.7, -0.4, 3.0, -2.8, 1.4, 7.0, 6.0, -9.0, 4.0,
        ]);
        z[NX..].copy_from_slice(&[0.03, 0.14, 0.09, 0.05]);
        let psi: Vec<f64> = (0..NX).map(|i| (i as f64 * 0.9).sin()).collect();
        crate::problem::tests::assert_point_derivatives(by_name("quadrotor3d").unwrap(), &z, &psi);
    }

    #[test]
    fn hand_written_derivatives_are_num_duals() {
        let p = Quadrotor3d::safe_control_gym();
        crate::problem::tests::assert_matches_dual::<_, NX, N>(&p, 40);
    }
}
