//! `quadcopter`: the paper's 2-D quadcopter, an adapter over [`crate::dynamics`] (eq. 2,
//! Table 2) and [`crate::state_space`] (Table 3), with the paper's objectives (QOC, TOC with
//! α = 0.1). Every number of the vehicle and the box is read from those modules, so the problem
//! cannot drift from the figures they give; the derivatives are their hand-written ones.

use super::{
    Arrival, Goal, ObjectiveSpec, Problem, ProblemSpec, ShapedGuess, StateBox, ToleranceGroup,
    Variable, flat,
};
use crate::dynamics::{Control, DEFECT_BLOCK_PATTERN, NX, NXU, QuadcopterParams, State, idx};
use crate::ocp::Objective;
use crate::sqp::interior_point::InteriorPointSettings;
use crate::state_space::{STATE_NAMES, StateSpace};
use crate::transcription::FinalTimeBounds;

/// What makes the quadcopter the paper's: the vehicle, the grid, the final-time bounds, TOC's
/// α and the thrust smoothing of TOC's continuation. The registered problem is the default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadcopterConfig {
    pub params: QuadcopterParams,
    /// Hermite–Simpson nodes K (2K−1 grid points). The paper: 30.
    pub nodes: usize,
    pub final_time: FinalTimeBounds,
    /// Weight α of `∫ω²` in the regularised time-optimal objective, s³/rad². The paper: 0.1.
    pub toc_alpha: f64,
    /// Weight ε of `∫F²` in TOC's first stage (the smoothed problem), s/N². Large enough that
    /// thrust switches are smooth over a few grid points, small enough that the first stage's
    /// switches lie where the final stage's do (docs/TUNING.md, issue 14, fifth pass).
    pub toc_thrust_smoothing: f64,
}

impl Default for QuadcopterConfig {
    fn default() -> Self {
        Self {
            params: QuadcopterParams::default(),
            nodes: 30,
            final_time: FinalTimeBounds::default(),
            toc_alpha: 0.1,
            toc_thrust_smoothing: 1e-3,
        }
    }
}

pub struct Quadcopter {
    params: QuadcopterParams,
    spec: ProblemSpec,
}

impl Quadcopter {
    /// Table 2's vehicle, Table 3's box, the origin as the target, and the paper's objectives:
    /// the registered `quadcopter`.
    pub fn paper() -> Self {
        Self::new(&QuadcopterConfig::default())
    }

    /// Its vehicle: Table 2's for the registered problem.
    pub fn params(&self) -> &QuadcopterParams {
        &self.params
    }

    /// A guess that flies: the position (x, z), a flat output of eq. 2, as the cubic from
    /// x₀'s position and velocity to the goal's over the last of `times`; the thrust and pitch
    /// its acceleration needs ([`QuadcopterParams::thrust_and_pitch_for`]); the pitch bent by
    /// (1 − s)² and s² terms to start at x₀'s and end at the goal's, and ω its slope
    /// between neighbouring times. Each is clipped to its bounds, so only where a bound cuts
    /// the path do the dynamics' defects differ from the collocation's own. The straight line
    /// moves the position and velocity independently, so a start flying away from the goal
    /// has a guess whose velocity contradicts its path, and the interior point takes up to
    /// 180 iterations to undo it.
    pub fn flat_guess(&self, x0: &[f64], goal: &[f64], times: &[f64]) -> Option<ShapedGuess> {
        let p = &self.params;
        let t_final = *times.last()?;
        if !(t_final > 0.0 && times.len() >= 2) {
            return None;
        }
        let path = |s: f64| {
            let [x, vx, ax] = flat::cubic(
                x0[idx::X],
                x0[idx::VX],
                goal[idx::X],
                goal[idx::VX],
                t_final,
                s,
            );
            let [z, vz, az] = flat::cubic(
                x0[idx::Z],
                x0[idx::VZ],
                goal[idx::Z],
                goal[idx::VZ],
                t_final,
                s,
            );
            let (thrust, pitch) = p.thrust_and_pitch_for((vx, vz), (ax, az));
            ([x, vx, z, vz], thrust, pitch)
        };
        let flown: Vec<_> = times.iter().map(|t| path(t / t_final)).collect();
        let pitch: Vec<f64> = flown.iter().map(|f| f.2).collect();
        let theta: Vec<f64> = flat::bent(&pitch, times, x0[idx::THETA], goal[idx::THETA])
            .into_iter()
            .map(|theta| theta.clamp(-p.theta_max, p.theta_max))
            .collect();
        let states = flown
            .iter()
            .zip(&theta)
            .map(|(([x, vx, z, vz], _, _), theta)| vec![*x, *vx, *z, *vz, *theta])
            .collect();
        let controls = flown
            .iter()
            .zip(flat::slopes(&theta, times))
            .map(|((_, thrust, _), omega)| {
                vec![
                    thrust.clamp(0.0, p.thrust_max),
                    omega.clamp(-p.omega_max, p.omega_max),
                ]
            })
            .collect();
        Some(ShapedGuess { states, controls })
    }

    /// The quadcopter as `config` makes it.
    pub fn new(config: &QuadcopterConfig) -> Self {
        let params = config.params;
        let units = ["m", "m/s", "m", "m/s", "rad"];
        let states = (0..NX)
            .map(|i| {
                if i == idx::THETA {
                    Variable::new(
                        STATE_NAMES[i],
                        units[i],
                        -params.theta_max,
                        params.theta_max,
                    )
                } else {
                    Variable::free(STATE_NAMES[i], units[i])
                }
            })
            .collect();
        let controls = vec![
            Variable::new("thrust", "N", 0.0, params.thrust_max),
            Variable::new("pitch_rate", "rad/s", -params.omega_max, params.omega_max),
        ];
        let objective = |objective: Objective, formula| {
            // QOC: ∫(F² + ω²) dt; TOC: T + α∫ω² dt.
            let (time_weight, control_weights) = match objective {
                Objective::Qoc => (0.0, vec![1.0, 1.0]),
                Objective::Toc => (1.0, vec![0.0, config.toc_alpha]),
            };
            let toc = objective == Objective::Toc;
            ObjectiveSpec {
                name: match objective {
                    Objective::Qoc => "qoc",
                    Objective::Toc => "toc",
                },
                formula,
                // TOC from the straight line: first `T + ε ∫F² + α ∫ω²` (module ocp's doc).
                continuation: toc.then(|| vec![config.toc_thrust_smoothing, control_weights[1]]),
                control_weights,
                control_reference: vec![0.0, 0.0],
                time_weight,
                final_time: config.final_time,
                nodes: config.nodes,
                warm_start_from: toc.then_some("qoc"),
            }
        };
        let space = StateSpace::paper();
        Self {
            params,
            spec: ProblemSpec {
                name: "quadcopter",
                summary: "the paper's 2-D quadcopter (Tailor & Izzo, eq. 2, Tables 2 and 3): \
                          Parrot Bebop with linear drag, pitch-rate control",
                states,
                controls,
                objectives: vec![
                    objective(Objective::Qoc, "J = ∫ (F² + ω²) dt"),
                    objective(Objective::Toc, "J = T + α ∫ ω² dt (α = 0.1)"),
                ],
                initial: StateBox {
                    lower: space.lower.to_vec(),
                    upper: space.upper.to_vec(),
                },
                goal: Goal::Fixed {
                    target: vec![0.0; NX],
                },
                // The paper has no success test; its stability time (Table 1) counts entry into
                // balls around the target, the loosest of radius 0.1 in the state's mixed units.
                arrival: Arrival {
                    groups: vec![ToleranceGroup {
                        states: (0..NX).collect(),
                        tolerance: 0.1,
                    }],
                    not_before_s: 0.0,
                },
            },
        }
    }
}

fn split(x: &[f64], u: &[f64]) -> (State, Control) {
    (
        x.try_into().expect("the quadcopter has 5 states"),
        u.try_into().expect("the quadcopter has 2 controls"),
    )
}

impl Problem for Quadcopter {
    fn spec(&self) -> &ProblemSpec {
        &self.spec
    }

    fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let (x, u) = split(x, u);
        out.copy_from_slice(&self.params.f(&x, &u));
    }

    fn jacobian(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let (x, u) = split(x, u);
        for (row, j) in out.chunks_exact_mut(NXU).zip(self.params.jacobian(&x, &u)) {
            row.copy_from_slice(&j);
        }
    }

    /// dynamics.rs's pattern (with the identity on the states, which the collocation adds).
    fn jacobian_pattern(&self) -> Vec<(usize, usize)> {
        DEFECT_BLOCK_PATTERN.to_vec()
    }

    /// θθ and θF: the thrust's direction turns with the pitch.
    fn hessian_pattern(&self) -> Vec<(usize, usize)> {
        vec![(idx::THETA, idx::THETA), (idx::THETA, idx::THRUST)]
    }

    /// Hover: F = m g, ω = 0.
    fn nominal_control(&self) -> Vec<f64> {
        vec![self.params.hover_thrust(), 0.0]
    }

    /// `1 + 0.15‖Δ(x, z)‖ + 0.1‖Δ(vx, vz)‖` seconds: longer the farther there is to go.
    fn time_guess(&self, x0: &[f64], goal: &[f64], _: &FinalTimeBounds) -> f64 {
        let distance = |a: usize, b: usize| (goal[a] - x0[a]).hypot(goal[b] - x0[b]);
        1.0 + 0.15 * distance(idx::X, idx::Z) + 0.1 * distance(idx::VX, idx::VZ)
    }

    /// The flat outputs' guess ([`Quadcopter::flat_guess`]). From it the interior point's
    /// first try converged on 1,000 of 1,000 QOC and TOC tasks of seed 0 (the straight line:
    /// 996 each), in 11.0 NLP iterations per QOC task (16.1; none above 30, against 41 tasks)
    /// and 37.7 per TOC task (42.3), to the same optima (docs/TUNING.md, issue 26).
    fn shaped_guess(&self, x0: &[f64], goal: &[f64], times: &[f64]) -> Option<ShapedGuess> {
        self.flat_guess(x0, goal, times)
    }

    /// Twice the caller's step radius (0.2 of each range by default): the flat guess already
    /// flies, and the default's 0.1 held back its first steps. On 1,000 tasks each of seeds
    /// 0–4, 10.2–10.5 NLP iterations per QOC task against 10.9–11.0 (median 10 against 11),
    /// TOC 34.8 against 37.2, to the same optima; one task in 5,000 fails the first try, and the
    /// caller's radius then takes it from the same guess (`ocp`; docs/TUNING.md, issue 26).
    fn interior_point(&self, settings: InteriorPointSettings) -> InteriorPointSettings {
        InteriorPointSettings {
            step_radius_initial: 2.0 * settings.step_radius_initial,
            ..settings
        }
    }

    fn contracted_hessian(&self, x: &[f64], u: &[f64], psi: &[f64], out: &mut [f64]) {
        let (x, u) = split(x, u);
        let psi: State = psi.try_into().expect("one multiplier per state");
        let h = self.params.contracted_hessian(&x, &u, &psi);
        out.fill(0.0);
        out[idx::THETA * NXU + idx::THETA] = h.theta_theta;
        out[idx::THETA * NXU + idx::THRUST] = h.theta_thrust;
        out[idx::THRUST * NXU + idx::THETA] = h.theta_thrust;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::by_name;
    use crate::transcription::FinalTimeBounds;

    fn problem() -> &'static dyn Problem {
        by_name("quadcopter").unwrap()
    }

    /// f, the Jacobian and the Hessian are dynamics.rs's, bit for bit.
    #[test]
    fn derivatives_are_exactly_the_dynamics_modules() {
        let (p, q) = (QuadcopterParams::default(), problem());
        let psi = [0.3, -1.7, 0.9, 2.2, -0.4];
        for x0 in StateSpace::paper().sample(5, 20) {
            let u = [4.1, -3.3];
            let mut f = [0.0; NX];
            q.dynamics(&x0, &u, &mut f);
            assert_eq!(f, p.f(&x0, &u));
            let mut j = [0.0; NX * NXU];
            q.jacobian(&x0, &u, &mut j);
            assert_eq!(j.to_vec(), p.jacobian(&x0, &u).concat());
            let mut h = [f64::NAN; NXU * NXU];
            q.contracted_hessian(&x0, &u, &psi, &mut h);
            let hd = p.contracted_hessian(&x0, &u, &psi);
            for r in 0..NXU {
                for c in 0..NXU {
                    let expected = match (r.min(c), r.max(c)) {
                        (idx::THETA, idx::THETA) => hd.theta_theta,
                        (idx::THETA, idx::THRUST) => hd.theta_thrust,
                        _ => 0.0,
                    };
                    assert_eq!(h[r * NXU + c], expected, "({r},{c})");
                }
            }
        }
    }

    /// Hover at θ = 0 with F = m g is an equilibrium (eq. 2).
    #[test]
    fn hover_is_an_equilibrium() {
        let p = QuadcopterParams::default();
        let mut f = [1.0; NX];
        problem().dynamics(
            &[3.0, 0.0, -4.0, 0.0, 0.0],
            &[p.hover_thrust(), 0.0],
            &mut f,
        );
        assert!(f.iter().all(|v| v.abs() < 1e-12), "{f:?}");
    }

    /// The objectives are the paper's: QOC ∫(F² + ω²) dt and TOC T + 0.1 ∫ω² dt on 30 nodes
    /// and the default final-time bounds, named as `Objective` parses them, TOC continued
    /// through the smoothed ε = 1e-3 problem from QOC's optimum.
    #[test]
    fn objectives_are_the_papers() {
        let spec = problem().spec();
        assert_eq!(spec.objectives.len(), 2);
        for (o, objective) in spec.objectives.iter().zip([Objective::Qoc, Objective::Toc]) {
            assert_eq!(o.name, objective.to_string());
            assert_eq!(o.name.parse::<Objective>().unwrap(), objective);
            assert_eq!(o.control_reference, [0.0, 0.0]);
            assert_eq!(o.final_time, FinalTimeBounds::default());
            assert_eq!(o.nodes, 30);
        }
        let [qoc, toc] = [&spec.objectives[0], &spec.objectives[1]];
        assert_eq!(
            (qoc.control_weights.as_slice(), qoc.time_weight),
            (&[1.0, 1.0][..], 0.0)
        );
        assert_eq!(
            (toc.control_weights.as_slice(), toc.time_weight),
            (&[0.0, 0.1][..], 1.0)
        );
        assert_eq!(qoc.continuation, None);
        assert_eq!(toc.continuation, Some(vec![1e-3, 0.1]));
        assert_eq!(toc.warm_start_from, Some("qoc"));
    }

    /// Table 2's bounds as the transcription applies them, Table 3's box, the origin.
    #[test]
    fn bounds_box_and_target_are_the_papers() {
        let p = QuadcopterParams::default();
        let spec = problem().spec();
        let theta = &spec.states[idx::THETA];
        assert_eq!((theta.lower, theta.upper), (-p.theta_max, p.theta_max));
        assert!(spec.states.iter().filter(|s| s.lower.is_finite()).count() == 1);
        let names: Vec<&str> = spec.states.iter().map(|s| s.name).collect();
        assert_eq!(names, STATE_NAMES);
        assert_eq!((spec.controls[0].lower, spec.controls[0].upper), (0.0, 9.1));
        assert_eq!(
            (spec.controls[1].lower, spec.controls[1].upper),
            (-35.0, 35.0)
        );
        let space = StateSpace::paper();
        assert_eq!(spec.initial.lower, space.lower);
        assert_eq!(spec.initial.upper, space.upper);
        assert_eq!(
            spec.goal,
            Goal::Fixed {
                target: vec![0.0; NX]
            }
        );
    }

    /// The tasks' starts are the datasets' states for the same seed.
    #[test]
    fn tasks_start_where_the_state_space_sampler_does() {
        let tasks = problem().spec().sample_tasks(42, 100);
        let states = StateSpace::paper().sample(42, 100);
        for (t, x) in tasks.iter().zip(&states) {
            assert_eq!(t.x0, x);
            assert_eq!(t.goal, [0.0; NX]);
        }
    }

    /// The flat guess is hover where there is nowhere to go, and none without a duration. Its
    /// position moves as its velocity says, which Hermite–Simpson integrates exactly, so the
    /// position rows' defects vanish, where the straight line's do not (`problem` tests the
    /// ends and bounds of every shaped guess).
    #[test]
    fn the_flat_guess_hovers_at_rest_and_its_position_follows_its_velocity() {
        use crate::sqp::Nlp;
        use crate::transcription::{CostWeights, HermiteSimpson};
        let q = Quadcopter::paper();
        let p = q.params();
        let rest = [1.0, 0.0, -2.0, 0.0, 0.0];
        let hover = q
            .flat_guess(&rest, &rest, &[0.0, 0.5, 1.0])
            .expect("a guess");
        for (x, u) in hover.states.iter().zip(&hover.controls) {
            assert!(close_to(x, &rest) && (u[0] - p.hover_thrust()).abs() < 1e-12 && u[1] == 0.0);
        }
        assert_eq!(q.flat_guess(&rest, &rest, &[0.0]), None);
        let objective = &q.spec().objectives[0];
        for task in q.spec().sample_tasks(7, 20) {
            let nlp = HermiteSimpson::new(
                &q,
                30,
                &task.x0,
                &task.goal,
                CostWeights::of(objective),
                objective.final_time,
            );
            let position_defects = |z: &[f64]| {
                let mut c = vec![0.0; nlp.num_constraints()];
                nlp.constraints(z, &mut c);
                c.chunks_exact(NX)
                    .map(|rows| rows[idx::X].abs().max(rows[idx::Z].abs()))
                    .fold(0.0, f64::max)
            };
            let t_final = q.time_guess(&task.x0, &task.goal, &objective.final_time);
            let guess = q
                .flat_guess(&task.x0, &task.goal, &nlp.grid(t_final))
                .expect("a guess");
            let flat = nlp.pack(&guess.states, &guess.controls, t_final);
            assert!(
                position_defects(&flat) < 1e-12,
                "{}",
                position_defects(&flat)
            );
            assert!(position_defects(&crate::ocp::initial_guess(&nlp, 1.0)) > 1e-3);
        }
    }

    fn close_to(a: &[f64], b: &[f64]) -> bool {
        a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-12)
    }
}
