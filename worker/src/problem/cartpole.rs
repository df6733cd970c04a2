//! `cartpole`: GCImOpt's cart-pole (gcimopt `experiments/cartpole.py`) on safe-control-gym's
//! model (`safe_control_gym/envs/gym_control/cartpole.py`, `assets/cartpole_template.urdf`);
//! docs/gcimopt-sources.md §2 cites every line.
//!
//! State `[x, x_dot, theta, theta_dot]` (m, m/s, rad, rad/s; θ = 0 upright), control the
//! horizontal force on the cart (N). The frictionless Sutton–Barto cart-pole, as coded in scg
//! cartpole.py l.399, 412-414:
//!
//! ```text
//! temp  = (U + m l θ̇² sin θ) / (M + m)
//! θ̈     = (g sin θ − cos θ · temp) / (l (4/3 − m cos²θ / (M + m)))
//! ẍ     = temp − m l θ̈ cos θ / (M + m)
//! ```

use super::dual::{self, Dynamics, Scalar};
use super::{
    Arrival, Goal, GoalRange, ObjectiveSpec, Problem, ProblemSpec, StateBox, TimeHold,
    ToleranceGroup, Variable,
};
use crate::transcription::FinalTimeBounds;
use std::f64::consts::{PI, TAU};

pub(super) const NX: usize = 4;
pub(super) const N: usize = NX + 1;

/// safe-control-gym's nominal parameters.
pub(super) struct Cartpole {
    /// g, m/s² (scg cartpole.py l.200).
    gravity: f64,
    /// l, the **half** pole length ("EFFECTIVE_POLE_LENGTH"), m: 0.5 × the URDF's 1.0 m pole
    /// (cartpole.py l.731, urdf l.52).
    half_length: f64,
    /// m, the pole's mass, kg (l.732, urdf l.61).
    pole_mass: f64,
    /// M, the cart's mass, kg (l.733, urdf l.37).
    cart_mass: f64,
    spec: ProblemSpec,
}

impl Cartpole {
    pub(super) fn safe_control_gym() -> Self {
        // Every state in [−10, 10], θ included (gc cartpole.py l.27).
        let bound = 10.0;
        // GCImOpt's cost: ALPHA = 0.05, L = α u², Φ = (1 − α) T (gc cartpole.py l.22-24).
        let alpha = 0.05;
        Self {
            gravity: 9.8,
            half_length: 0.5,
            pole_mass: 0.1,
            cart_mass: 1.0,
            spec: ProblemSpec {
                name: "cartpole",
                summary: "GCImOpt's cart-pole on safe-control-gym's model: frictionless cart \
                          (1 kg) and pole (0.1 kg, half length 0.5 m), force on the cart; swing \
                          up or down to a goal position",
                states: vec![
                    Variable::new("x", "m", -bound, bound),
                    Variable::new("x_dot", "m/s", -bound, bound),
                    Variable::new("theta", "rad", -bound, bound),
                    Variable::new("theta_dot", "rad/s", -bound, bound),
                ],
                // action_scale = 10 (scg cartpole.py l.441-442).
                controls: vec![Variable::new("force", "N", -10.0, 10.0)],
                objectives: vec![ObjectiveSpec {
                    name: "energy-time",
                    formula: "J = ∫ 0.05 u² dt + 0.95 T",
                    control_weights: vec![alpha],
                    control_reference: vec![0.0],
                    time_weight: 1.0 - alpha,
                    // T ∈ [0.5, 20] s (gc cartpole.py l.26).
                    final_time: FinalTimeBounds {
                        min: 0.5,
                        max: 20.0,
                    },
                    // GCImOpt's 35 intervals (experiment/cartpole.yaml l.4).
                    nodes: 36,
                    continuation: None,
                    warm_start_from: None,
                }],
                // gen.uniform([-3,-1,0,-1], [3,1,2π,1]) (gc cartpole.py l.33-43).
                initial: StateBox {
                    lower: vec![-3.0, -1.0, 0.0, -1.0],
                    upper: vec![3.0, 1.0, TAU, 1.0],
                },
                // [uniform(-3, 3), 0, π·integers(0, 2), 0]: upright or hanging, at rest; θ is
                // never wrapped, so a start near 2π must reach 0 or π itself.
                goal: Goal::Sampled {
                    components: vec![
                        GoalRange::Interval {
                            lower: -3.0,
                            upper: 3.0,
                        },
                        GoalRange::Interval {
                            lower: 0.0,
                            upper: 0.0,
                        },
                        GoalRange::OneOf {
                            values: vec![0.0, PI],
                        },
                        GoalRange::Interval {
                            lower: 0.0,
                            upper: 0.0,
                        },
                    ],
                },
                // |Δx| ≤ 0.05 m, |Δẋ|, |Δθ|, |Δθ̇| ≤ 0.1, first reached at or after t_min
                // (gc cartpole.py l.113-126, policies.py l.265-293).
                arrival: Arrival {
                    groups: vec![
                        ToleranceGroup::one(0, 0.05),
                        ToleranceGroup::one(1, 0.1),
                        ToleranceGroup::one(2, 0.1),
                        ToleranceGroup::one(3, 0.1),
                    ],
                    not_before_s: 0.5,
                },
            },
        }
    }
}

impl Dynamics<NX, N> for Cartpole {
    fn rhs<D: Scalar>(&self, v: &[D; N]) -> [D; NX] {
        let [_, x_dot, theta, theta_dot, force] = *v;
        let total = self.pole_mass + self.cart_mass;
        let ml = self.pole_mass * self.half_length;
        let (s, c) = theta.sin_cos();
        let temp = (force + theta_dot * theta_dot * s * ml) / total;
        let theta_ddot = (s * self.gravity - c * temp)
            / ((-(c * c) * (self.pole_mass / total) + 4.0 / 3.0) * self.half_length);
        let x_ddot = temp - theta_ddot * c * (ml / total);
        [x_dot, x_ddot, theta_dot, theta_ddot]
    }
}

/// The accelerations `θ̈` (A) and `ẍ` (B) with their first and second derivatives in the
/// variables they depend on nonlinearly, `(θ, θ̇, U)`; x and ẋ enter linearly.
struct Accelerations {
    a1: [f64; 3],
    a2: [[f64; 3]; 3],
    b1: [f64; 3],
    b2: [[f64; 3]; 3],
}

/// Columns of `(θ, θ̇, U)` in `[x, u]`.
const NONLINEAR: [usize; 3] = [2, 3, 4];

impl Cartpole {
    /// By the chain and quotient rules through scg's own intermediates: temp, the numerator
    /// n = g sin θ − cos θ · temp and the denominator d = l (4/3 − m cos²θ/(M+m)) of θ̈ = n/d,
    /// then ẍ = temp − k cos θ · θ̈ with k = m l/(M+m).
    fn accelerations(&self, x: &[f64], u: &[f64]) -> Accelerations {
        let (w, force) = (x[3], u[0]);
        let total = self.pole_mass + self.cart_mass;
        let k = self.pole_mass * self.half_length / total;
        let share = self.pole_mass / total;
        let (s, c) = x[2].sin_cos();
        let temp = (force + k * total * w * w * s) / total;
        let t1 = [k * w * w * c, 2.0 * k * w * s, 1.0 / total];
        let t2 = [
            [-k * w * w * s, 2.0 * k * w * c, 0.0],
            [2.0 * k * w * c, 2.0 * k * s, 0.0],
            [0.0; 3],
        ];
        let d = self.half_length * (4.0 / 3.0 - share * c * c);
        let d1 = [2.0 * self.half_length * share * c * s, 0.0, 0.0];
        let d_tt = 2.0 * self.half_length * share * (c * c - s * s);
        // cos θ and its derivatives, for the products with temp and θ̈.
        let cos1 = [-s, 0.0, 0.0];
        let cos_tt = -c;
        let n = self.gravity * s - c * temp;
        let mut n1 = [0.0; 3];
        let mut n2 = [[0.0; 3]; 3];
        for i in 0..3 {
            n1[i] = -c * t1[i] - cos1[i] * temp;
            for j in 0..3 {
                n2[i][j] = -c * t2[i][j] - cos1[i] * t1[j] - cos1[j] * t1[i];
            }
        }
        n1[0] += self.gravity * c;
        n2[0][0] += -self.gravity * s - cos_tt * temp;
        let a = n / d;
        let a1 = std::array::from_fn(|i| (n1[i] - a * d1[i]) / d);
        let mut a2 = [[0.0; 3]; 3];
        let mut b1 = [0.0; 3];
        let mut b2 = [[0.0; 3]; 3];
        for i in 0..3 {
            b1[i] = t1[i] - k * (c * a1[i] + cos1[i] * a);
            for j in 0..3 {
                a2[i][j] = (n2[i][j] - a1[i] * d1[j] - a1[j] * d1[i]) / d;
            }
        }
        a2[0][0] -= a * d_tt / d;
        for i in 0..3 {
            for j in 0..3 {
                b2[i][j] = t2[i][j] - k * (c * a2[i][j] + cos1[i] * a1[j] + cos1[j] * a1[i]);
            }
        }
        b2[0][0] -= k * cos_tt * a;
        Accelerations { a1, a2, b1, b2 }
    }
}

/// Whether the pole angle θ (rad) is upright: a multiple of 2π, as θ is never wrapped.
fn upright(theta: f64) -> bool {
    (theta / TAU).round() * TAU == theta
}

impl Problem for Cartpole {
    fn spec(&self) -> &ProblemSpec {
        &self.spec
    }

    /// About the optimal T's median for the goal's kind: 3 s towards an upright goal (2.8 s over
    /// 501 of 1,000 tasks), 2.2 s towards a hanging one (2.25 s over the other 499). From the
    /// middle of the bounds (10.25 s, GCImOpt's guess) the interior point's first step radius
    /// holds T back, and 30 of 100 tasks ended in a local optimum worse than IPOPT's; from 3 s
    /// none did (docs/TUNING.md, issue 25).
    fn time_guess(&self, _x0: &[f64], goal: &[f64], _: &FinalTimeBounds) -> f64 {
        if upright(goal[2]) { 3.0 } else { 2.2 }
    }

    /// T held in [T₀/2, 1.3 T₀] first. On 1,000 tasks of seed 0 the first try converged on
    /// 97.1 % without the hold (32.6 NLP iterations per task; the failures start near the
    /// hanging pole and drove T to 0.5 s), 100 % with [T₀/1.3, 1.3 T₀] (24.0) and 99.9 % with
    /// this window (27.5; seed 1: 99.8 %). The narrow window ends in a slower swing more often:
    /// J no worse than the lowest of IPOPT's four starts on 866 of 986 tasks, against 909 with
    /// this one and 904 unheld (docs/TUNING.md, issue 25).
    fn time_hold(&self) -> Option<TimeHold> {
        Some(TimeHold {
            shorter: 2.0,
            longer: 1.3,
        })
    }

    /// A path through the pole hanging at rest halfway between the start's and the goal's cart
    /// positions, then the straight line. From the hanging path the interior point converges
    /// on 960 of 1,000 tasks, from the straight line on 781 (IPOPT from the hanging path: 972);
    /// the straight line is the better start only where the hanging one fails (docs/TUNING.md,
    /// issue 25).
    fn guess_paths(&self, x0: &[f64], goal: &[f64]) -> Vec<Vec<Vec<f64>>> {
        vec![
            vec![vec![0.5 * (x0[0] + goal[0]), 0.0, PI, 0.0]],
            Vec::new(),
        ]
    }

    /// x and θ integrate their rates; both accelerations depend on (θ, θ̇, U) only.
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        let mut pattern = vec![(0, 1), (2, 3)];
        for row in [1, 3] {
            pattern.extend(NONLINEAR.map(|c| (row, c)));
        }
        pattern
    }

    /// U and θ̇² enter the accelerations through θ's trigonometry: θθ, θθ̇, θU and θ̇θ̇ (U
    /// is linear and does not meet θ̇).
    fn hessian_pattern(&self) -> Vec<(usize, usize)> {
        vec![(2, 2), (2, 3), (2, 4), (3, 3)]
    }

    fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        dual::value(self, x, u, out);
    }

    // Hand-written: num-dual's Hessian costs 15-50 times these lines (docs/TUNING.md, issue 25);
    // the tests hold both to num-dual's derivatives of `rhs`.
    fn jacobian(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let acc = self.accelerations(x, u);
        out.fill(0.0);
        out[1] = 1.0;
        out[2 * N + 3] = 1.0;
        for (i, &col) in NONLINEAR.iter().enumerate() {
            out[N + col] = acc.b1[i];
            out[3 * N + col] = acc.a1[i];
        }
    }

    fn contracted_hessian(&self, x: &[f64], u: &[f64], psi: &[f64], out: &mut [f64]) {
        let acc = self.accelerations(x, u);
        out.fill(0.0);
        for (i, &r) in NONLINEAR.iter().enumerate() {
            for (j, &c) in NONLINEAR.iter().enumerate() {
                out[r * N + c] = psi[1] * acc.b2[i][j] + psi[3] * acc.a2[i][j];
            }
        }
    }

    fn input_features(&self) -> Option<super::InputFeatures> {
        Some(INPUT_FEATURES)
    }
}

/// GCImOpt's input features (`experiments/cartpole.py`): the cart's x relative to the goal; θ as sin, cos.
const INPUT_FEATURES: super::InputFeatures = super::InputFeatures {
    goal_relative: &[0],
    angles: &[2],
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::by_name;

    fn f(x: [f64; 4], u: f64) -> [f64; 4] {
        let mut out = [f64::NAN; 4];
        by_name("cartpole").unwrap().dynamics(&x, &[u], &mut out);
        out
    }

    fn close(a: [f64; 4], b: [f64; 4]) {
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-12),
            "{a:?} vs {b:?}"
        );
    }

    /// Tilted by π/6 at rest without force (scg cartpole.py l.412-414): temp = 0, so
    /// θ̈ = g sin θ / (l (4/3 − m cos²θ/(M+m))) = 4.9 / (0.5 (4/3 − 0.075/1.1)) = 7.746107784…
    /// rad/s², and ẍ = −m l θ̈ cos θ/(M+m) = −0.05 · 7.746107784 · (√3/2) / 1.1 = −0.304923914… m/s².
    #[test]
    fn a_tilted_pole_at_rest_falls_and_pushes_the_cart_back() {
        close(
            f([1.0, 0.0, PI / 6.0, 0.0], 0.0),
            [0.0, -0.30492391462589813, 0.0, 7.746107784431137],
        );
    }

    /// Upright at rest with the full 10 N (same lines): temp = 10/1.1, θ̈ = −temp / (0.5 (4/3 −
    /// 0.1/1.1)) = −600/41 rad/s², ẍ = temp − 0.05 θ̈ / 1.1 = 400/41 m/s².
    #[test]
    fn a_push_accelerates_the_cart_and_tips_the_pole_back() {
        close(
            f([0.0, 0.0, 0.0, 0.0], 10.0),
            [0.0, 400.0 / 41.0, 0.0, -600.0 / 41.0],
        );
    }

    /// Hanging down at rest is an equilibrium; the velocities integrate into the positions.
    #[test]
    fn hanging_at_rest_is_an_equilibrium() {
        close(f([2.0, 0.0, PI, 0.0], 0.0), [0.0, 0.0, 0.0, 0.0]);
        assert_eq!(f([0.0, 0.7, 0.3, -1.2], 1.0)[0], 0.7);
        assert_eq!(f([0.0, 0.7, 0.3, -1.2], 1.0)[2], -1.2);
    }

    #[test]
    fn hand_written_derivatives_are_num_duals() {
        let p = Cartpole::safe_control_gym();
        crate::problem::tests::assert_matches_dual::<_, NX, N>(&p, 40);
    }
}
