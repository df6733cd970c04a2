//! `planar-quadrotor`: GCImOpt's "drone2d" (gcimopt `experiments/drone2d.py`) on
//! safe-control-gym's `QuadType.TWO_D` model (`gym_pybullet_drones/quadrotor.py` l.493-511) of
//! the Crazyflie ([`super::cf2x`]); docs/gcimopt-sources.md §3 cites every line.
//!
//! State `[x, x_dot, z, z_dot, theta, theta_dot]` (m, m/s, m, m/s, rad, rad/s; θ the pitch),
//! controls `[T1, T2]`, each the thrust of one side's two motors (N). As coded in scg
//! quadrotor.py l.506-509, with no drag, ground or motor dynamics:
//!
//! ```text
//! ẍ = sin θ (T1 + T2) / m
//! z̈ = cos θ (T1 + T2) / m − g
//! θ̈ = L (T2 − T1) / Iyy / √2
//! ```

use super::cf2x::{ARM, GRAVITY, IYY, MASS, thrust_bounds};
use super::dual::{self, Dynamics, Scalar};
use super::{
    Arrival, Goal, GoalRange, ObjectiveSpec, Problem, ProblemSpec, ShapedGuess, StateBox,
    ToleranceGroup, Variable, flat,
};
use crate::transcription::FinalTimeBounds;
use std::f64::consts::{PI, SQRT_2};

pub(super) const NX: usize = 6;
pub(super) const N: usize = NX + 2;

pub(super) struct PlanarQuadrotor {
    spec: ProblemSpec,
}

impl PlanarQuadrotor {
    pub(super) fn safe_control_gym() -> Self {
        // Each control is one side: n_mot = 4 / action_dim = 2 motors (scg quadrotor.py l.622).
        let [low, high] = thrust_bounds(2.0);
        // Every state in [−30, 30] except θ in [−π, π] (gc drone2d.py l.30-32).
        let bound = 30.0;
        let interval = |lower, upper| GoalRange::Interval { lower, upper };
        Self {
            spec: ProblemSpec {
                name: "planar-quadrotor",
                summary: "GCImOpt's planar quadrotor (drone2d) on safe-control-gym's Crazyflie \
                          model: pitch plane, two side thrusts; fly to hover at a goal position",
                states: vec![
                    Variable::new("x", "m", -bound, bound),
                    Variable::new("x_dot", "m/s", -bound, bound),
                    Variable::new("z", "m", -bound, bound),
                    Variable::new("z_dot", "m/s", -bound, bound),
                    Variable::new("theta", "rad", -PI, PI),
                    Variable::new("theta_dot", "rad/s", -bound, bound),
                ],
                controls: vec![
                    Variable::new("T1", "N", low, high),
                    Variable::new("T2", "N", low, high),
                ],
                // ALPHA = 1: L = T1² + T2², Φ = 0 (gc drone2d.py l.25-27); T ∈ [0.01, 10] s
                // (l.29); 40 intervals (experiment/drone2d.yaml l.4).
                objectives: vec![ObjectiveSpec {
                    name: "energy",
                    formula: "J = ∫ (T1² + T2²) dt",
                    control_weights: vec![1.0, 1.0],
                    control_reference: vec![0.0, 0.0],
                    time_weight: 0.0,
                    final_time: FinalTimeBounds {
                        min: 0.01,
                        max: 10.0,
                    },
                    nodes: 41,
                    continuation: None,
                    warm_start_from: None,
                }],
                // gen.uniform([-5,-5,-5,-5,-π,-1], [5,5,5,5,π,1]) (gc drone2d.py l.38-43).
                initial: StateBox {
                    lower: vec![-5.0, -5.0, -5.0, -5.0, -PI, -1.0],
                    upper: vec![5.0, 5.0, 5.0, 5.0, PI, 1.0],
                },
                // Hover at (x, z) ∈ [−5, 5]², no ground (same lines).
                goal: Goal::Sampled {
                    components: vec![
                        interval(-5.0, 5.0),
                        interval(0.0, 0.0),
                        interval(-5.0, 5.0),
                        interval(0.0, 0.0),
                        interval(0.0, 0.0),
                        interval(0.0, 0.0),
                    ],
                },
                // ‖Δ(x, z)‖ ≤ 0.05 m, ‖Δ(ẋ, ż)‖ ≤ 0.05 m/s, |Δθ| ≤ 0.1, |Δθ̇| ≤ 0.1, first
                // reached at or after t_min (gc drone2d.py l.112-130, policies.py l.265-293).
                arrival: Arrival {
                    groups: vec![
                        ToleranceGroup {
                            states: vec![0, 2],
                            tolerance: 0.05,
                        },
                        ToleranceGroup {
                            states: vec![1, 3],
                            tolerance: 0.05,
                        },
                        ToleranceGroup::one(4, 0.1),
                        ToleranceGroup::one(5, 0.1),
                    ],
                    not_before_s: 0.01,
                },
            },
        }
    }
}

impl PlanarQuadrotor {
    /// The quadcopter's flat guess ([`super::Quadcopter::flat_guess`]) on this vehicle: the
    /// position's cubic, the total thrust and the pitch its acceleration needs, the pitch
    /// bent onto the start's and the goal's, its rate and the rate's slope by neighbouring
    /// times, and the two sides' thrusts splitting the total so that their difference gives
    /// that angular acceleration; each clipped to its bounds.
    fn flat_guess(&self, x0: &[f64], goal: &[f64], times: &[f64]) -> Option<ShapedGuess> {
        let t_final = *times.last()?;
        if !(t_final > 0.0 && times.len() >= 2) {
            return None;
        }
        let path = |t: f64| {
            let s = t / t_final;
            let [x, vx, ax] = flat::cubic(x0[0], x0[1], goal[0], goal[1], t_final, s);
            let [z, vz, az] = flat::cubic(x0[2], x0[3], goal[2], goal[3], t_final, s);
            (
                [x, vx, z, vz],
                MASS * ax.hypot(az + GRAVITY),
                ax.atan2(az + GRAVITY),
            )
        };
        let flown: Vec<_> = times.iter().map(|&t| path(t)).collect();
        let bounded = |i: usize, v: f64| {
            let state = &self.spec.states[i];
            v.clamp(state.lower, state.upper)
        };
        let pitch: Vec<f64> = flown.iter().map(|f| f.2).collect();
        let theta: Vec<f64> = flat::bent(&pitch, times, x0[4], goal[4])
            .into_iter()
            .map(|v| bounded(4, v))
            .collect();
        let mut rate: Vec<f64> = flat::slopes(&theta, times)
            .into_iter()
            .map(|v| bounded(5, v))
            .collect();
        let last = rate.len() - 1;
        (rate[0], rate[last]) = (x0[5], goal[5]);
        let [low, high] = thrust_bounds(2.0);
        let controls = flown
            .iter()
            .zip(flat::slopes(&rate, times))
            .map(|((_, thrust, _), acceleration)| {
                let difference = acceleration * IYY * SQRT_2 / ARM;
                vec![
                    ((thrust - difference) / 2.0).clamp(low, high),
                    ((thrust + difference) / 2.0).clamp(low, high),
                ]
            })
            .collect();
        let states = flown
            .iter()
            .zip(theta.iter().zip(&rate))
            .map(|(([x, vx, z, vz], _, _), (theta, rate))| vec![*x, *vx, *z, *vz, *theta, *rate])
            .collect();
        Some(ShapedGuess { states, controls })
    }
}

impl Dynamics<NX, N> for PlanarQuadrotor {
    fn rhs<D: Scalar>(&self, v: &[D; N]) -> [D; NX] {
        let [_, x_dot, _, z_dot, theta, theta_dot, t1, t2] = *v;
        let (s, c) = theta.sin_cos();
        let thrust = (t1 + t2) / MASS;
        [
            x_dot,
            s * thrust,
            z_dot,
            c * thrust - GRAVITY,
            theta_dot,
            (t2 - t1) * (ARM / IYY / SQRT_2),
        ]
    }
}

impl Problem for PlanarQuadrotor {
    fn spec(&self) -> &ProblemSpec {
        &self.spec
    }

    /// The flat outputs' guess ([`PlanarQuadrotor::flat_guess`]).
    fn shaped_guess(&self, x0: &[f64], goal: &[f64], times: &[f64]) -> Option<ShapedGuess> {
        self.flat_guess(x0, goal, times)
    }

    /// 1 to 4 s in steps of 0.25 s, around the time guess: the flat path's thrusts and pitch
    /// rate are clipped most where its T is far off, and the least clipped one starts closest
    /// to the optimum. On 1,000 tasks of seed 0, 28.7 NLP iterations per task from it against
    /// 33.0 from the flat path at 2 s, and 39.2 from the straight line with T held within 1.3 of
    /// 2 s, which the flat path does not need (100 % first try either way; docs/TUNING.md,
    /// issue 26).
    fn shaped_guess_times(&self, _x0: &[f64], _goal: &[f64], _: &FinalTimeBounds) -> Vec<f64> {
        (0..=12).map(|k| 1.0 + 0.25 * f64::from(k)).collect()
    }

    /// 2.0 s, about the optimal T's median (2.04 s over 300 tasks; 10 % below 1.29 s, 10 % above
    /// 2.72 s): from the middle of the bounds (GCImOpt's guess) the interior point's first step
    /// radius holds T back, and it converged less often and slower (docs/TUNING.md, issue 25).
    fn time_guess(&self, _x0: &[f64], _goal: &[f64], _: &FinalTimeBounds) -> f64 {
        2.0
    }

    /// Hover: the weight shared by the two thrusts (GCImOpt's u = 0 lies outside their box).
    fn nominal_control(&self) -> Vec<f64> {
        vec![MASS * GRAVITY / 2.0; self.nu()]
    }

    /// Positions and pitch integrate their rates; the accelerations turn with θ and scale
    /// with the thrusts.
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        vec![
            (0, 1),
            (1, THETA),
            (1, T1),
            (1, T2),
            (2, 3),
            (3, THETA),
            (3, T1),
            (3, T2),
            (4, 5),
            (5, T1),
            (5, T2),
        ]
    }

    /// θ with itself and with each thrust.
    fn hessian_pattern(&self) -> Vec<(usize, usize)> {
        vec![(THETA, THETA), (THETA, T1), (THETA, T2)]
    }

    fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        dual::value(self, x, u, out);
    }

    // Hand-written: only θ and the thrusts enter nonlinearly, and num-dual's Hessian costs
    // over 100 times these few lines (docs/TUNING.md, issue 25); the tests hold both to
    // num-dual's derivatives of `rhs`.
    fn jacobian(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let (s, c) = x[THETA].sin_cos();
        let a = (u[0] + u[1]) / MASS;
        let k = ARM / IYY / SQRT_2;
        out.fill(0.0);
        let mut set = |row: usize, col: usize, v: f64| out[row * N + col] = v;
        set(0, 1, 1.0);
        set(1, THETA, c * a);
        set(1, T1, s / MASS);
        set(1, T2, s / MASS);
        set(2, 3, 1.0);
        set(3, THETA, -s * a);
        set(3, T1, c / MASS);
        set(3, T2, c / MASS);
        set(4, 5, 1.0);
        set(5, T1, -k);
        set(5, T2, k);
    }

    fn contracted_hessian(&self, x: &[f64], u: &[f64], psi: &[f64], out: &mut [f64]) {
        let (s, c) = x[THETA].sin_cos();
        let a = (u[0] + u[1]) / MASS;
        out.fill(0.0);
        out[THETA * N + THETA] = -(psi[1] * s + psi[3] * c) * a;
        let cross = (psi[1] * c - psi[3] * s) / MASS;
        for t in [T1, T2] {
            out[THETA * N + t] = cross;
            out[t * N + THETA] = cross;
        }
    }

    fn input_features(&self) -> Option<super::InputFeatures> {
        Some(INPUT_FEATURES)
    }
}

/// GCImOpt's input features (`experiments/drone2d.py`): x and z relative to the goal; θ as sin, cos.
const INPUT_FEATURES: super::InputFeatures = super::InputFeatures {
    goal_relative: &[0, 2],
    angles: &[4],
};

/// Columns of θ and the thrusts in `[x, u]`.
const THETA: usize = 4;
const T1: usize = 6;
const T2: usize = 7;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::by_name;

    /// The flat path's position rows meet the collocation exactly (the cubic and its
    /// derivative), at every time the first try tries.
    #[test]
    fn the_flat_guess_moves_the_position_as_its_velocity_says() {
        use crate::sqp::Nlp;
        use crate::transcription::{CostWeights, HermiteSimpson};
        let p = PlanarQuadrotor::safe_control_gym();
        let objective = &p.spec.objectives[0];
        for task in p.spec.sample_tasks(3, 20) {
            let bounds = objective.final_time;
            let nlp = HermiteSimpson::new(
                &p,
                41,
                &task.x0,
                &task.goal,
                CostWeights::of(objective),
                bounds,
            );
            for t_final in p.shaped_guess_times(&task.x0, &task.goal, &bounds) {
                let guess = p
                    .flat_guess(&task.x0, &task.goal, &nlp.grid(t_final))
                    .expect("a guess");
                let mut c = vec![0.0; nlp.num_constraints()];
                nlp.constraints(&nlp.pack(&guess.states, &guess.controls, t_final), &mut c);
                let worst = c
                    .chunks_exact(NX)
                    .map(|r| r[0].abs().max(r[2].abs()))
                    .fold(0.0, f64::max);
                assert!(worst < 1e-12, "{worst}");
            }
        }
    }

    fn f(x: [f64; 6], u: [f64; 2]) -> [f64; 6] {
        let mut out = [f64::NAN; 6];
        by_name("planar-quadrotor")
            .unwrap()
            .dynamics(&x, &u, &mut out);
        out
    }

    /// Level with T1 = T2 = m g / 2 = 0.1323 N hovers (scg quadrotor.py l.506-509).
    #[test]
    fn hover_thrust_is_an_equilibrium() {
        let hover = MASS * GRAVITY / 2.0;
        assert!((hover - 0.1323).abs() < 1e-15);
        let out = f([1.0, 0.0, -2.0, 0.0, 0.0, 0.0], [hover, hover]);
        assert!(out.iter().all(|v| v.abs() < 1e-12), "{out:?}");
    }

    /// Same lines: a thrust difference of 0.01 N pitches at L · 0.01 / Iyy / √2 =
    /// 0.0397 · 0.01 / 1.4e-5 / √2 = 20.0515… rad/s²; at θ = π/2 the thrust is all horizontal.
    #[test]
    fn thrust_difference_pitches_and_tilt_turns_thrust_sideways() {
        let out = f([0.0, 0.5, 0.0, -0.5, PI / 2.0, 0.3], [0.1, 0.11]);
        let expected = [0.5, 0.21 / MASS, -0.5, -GRAVITY, 0.3, 20.051528009361384];
        assert!(
            out.iter().zip(&expected).all(|(a, b)| (a - b).abs() < 1e-9),
            "{out:?} vs {expected:?}"
        );
    }

    #[test]
    fn hand_written_derivatives_are_num_duals() {
        let p = PlanarQuadrotor::safe_control_gym();
        crate::problem::tests::assert_matches_dual::<_, NX, N>(&p, 40);
    }
}
