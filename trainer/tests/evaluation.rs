//! The evaluation (issue 5) on synthetic laws with known answers, and end to end on shards.

#[allow(dead_code)]
mod support;

use std::time::Instant;

use fleet_types::evaluation::equilibrium::{EquilibriumMethod, EquilibriumSettings, equilibrium};
use fleet_types::evaluation::flight::{FlightSettings, Plant};
use fleet_types::evaluation::law::ControlLaw;
use fleet_types::evaluation::optimality::{TestTrajectory, optimality};
use fleet_types::evaluation::stability::{StabilitySettings, stability};
use fleet_types::evaluation::{EquilibriumOutcome, Evaluation, EvaluationSettings, evaluate};
use trainer::dataset::{Dataset, SplitSpec};
use worker::dynamics::{Control, QuadcopterParams, State};
use worker::ocp::{Objective, OcpSettings, Solution, solve};
use worker::problem::{Problem, Quadcopter};

const TARGET: State = [0.0; 5];

/// The paper's quadcopter, as the evaluation flies it.
fn quadcopter() -> Quadcopter {
    Quadcopter::paper()
}

/// Flights of `quadcopter` for `objective` towards the target.
fn plant<'a>(quadcopter: &'a Quadcopter, objective: Objective) -> Plant<'a> {
    let objective = quadcopter.spec().objective(&objective.to_string()).unwrap();
    Plant::new(quadcopter, objective, &TARGET)
}

/// The quadcopter's state from a law's input.
fn state(input: &[f64]) -> State {
    input
        .try_into()
        .expect("the quadcopter's law takes its 5 states")
}

/// Replays a solved trajectory's controls in time: on each Hermite–Simpson interval the
/// quadratic through the node, midpoint and node controls (the transcription's own control
/// model), ignoring the state.
struct Replay {
    t: Vec<f64>,
    u: Vec<Control>,
}

impl Replay {
    fn new(s: &Solution) -> Self {
        Self {
            t: s.t.clone(),
            u: s.u.clone(),
        }
    }
}

impl ControlLaw for Replay {
    fn control(&self, t: f64, _x: &[f64]) -> Vec<f64> {
        let intervals = (self.t.len() - 1) / 2;
        let h = self.t[self.t.len() - 1] / intervals as f64;
        let i = ((t / h).floor() as usize).min(intervals - 1);
        let s = (t - self.t[2 * i]) / h;
        let l = [
            2.0 * (s - 0.5) * (s - 1.0),
            -4.0 * s * (s - 1.0),
            2.0 * s * (s - 0.5),
        ];
        (0..2)
            .map(|c| (0..3).map(|k| l[k] * self.u[2 * i + k][c]).sum())
            .collect()
    }
}

fn solved(objective: Objective, x0: State) -> (Solution, TestTrajectory) {
    let s = solve(objective, &x0, &TARGET, &OcpSettings::default());
    assert!(s.converged(), "{objective} from {x0:?}: {:?}", s.status);
    let t = TestTrajectory {
        id: 0,
        x0: x0.to_vec(),
        goal: Vec::new(),
        final_time: s.final_time,
        cost: s.cost,
    };
    (s, t)
}

#[test]
fn replaying_the_optimal_controls_is_optimal_and_a_bias_is_not() {
    let x0 = [2.0, 0.5, -1.5, 0.0, 0.1];
    let quadcopter = quadcopter();
    for objective in [Objective::Qoc, Objective::Toc] {
        let (solution, trajectory) = solved(objective, x0);
        let exact = Replay::new(&solution);
        let start = Instant::now();
        let r = optimality(
            &exact,
            plant(&quadcopter, objective),
            std::slice::from_ref(&trajectory),
            &OcpSettings::default(),
            &FlightSettings::default(),
            1,
        );
        let e = &r.per_trajectory[0];
        eprintln!(
            "{objective} exact replay: relative error {:.3e}, j^pi {:.6} j* {:.6} (dataset {:.6}), miss {:.2e} m, {:.0} ms",
            e.relative_error,
            e.policy_cost,
            e.optimal_cost,
            e.dataset_cost,
            e.miss_distance,
            start.elapsed().as_secs_f64() * 1e3
        );
        assert!(r.failures.is_empty(), "{:?}", r.failures);
        // The flight integrates the transcription's control model exactly, so what is left is
        // the 30-node Hermite–Simpson discretisation error of the state and the Simpson
        // quadrature of the cost: measured 5e-6 (QOC, smooth controls) and 9e-4 (TOC, whose
        // bang-bang thrust the quadratic control model rounds off at each switch, missing
        // the target by 6 cm).
        let (tolerance, miss) = match objective {
            Objective::Qoc => (1e-4, 1e-3),
            Objective::Toc => (2e-3, 0.1),
        };
        assert!(
            e.relative_error.abs() < tolerance,
            "{objective}: {}",
            e.relative_error
        );
        assert!(e.miss_distance < miss, "{}", e.miss_distance);

        let biased = |t: f64, x: &[f64]| {
            let u = exact.control(t, x);
            vec![u[0] * 1.03, u[1] + 0.3]
        };
        let r = optimality(
            &biased,
            plant(&quadcopter, objective),
            &[trajectory],
            &OcpSettings::default(),
            &FlightSettings::default(),
            1,
        );
        let b = &r.per_trajectory[0];
        eprintln!(
            "{objective} biased replay: relative error {:.3e}, miss {:.2e} m",
            b.relative_error, b.miss_distance
        );
        // A 3% thrust excess and 0.3 rad/s of pitch rate fly 3 m off; even against the
        // optimum to where it went, the cost is clearly higher.
        assert!(
            b.relative_error > 1e-3 && b.relative_error > 10.0 * e.relative_error.abs(),
            "{objective}: {} vs exact {}",
            b.relative_error,
            e.relative_error
        );
        assert_eq!(r.relative_error.as_ref().unwrap().count, 1);
    }
}

/// A nonlinear feedback with its rest state at (x, z) = (x_e, z_e):
/// θ_ref = 0.3 tanh(x_e − x) − 0.2 vx, ω = 4 (θ_ref − θ),
/// F = m g (1 + 0.5 tanh(z_e − z) − 0.3 vz) / cos θ.
fn pd_law(params: QuadcopterParams, x_e: f64, z_e: f64) -> impl Fn(f64, &[f64]) -> Vec<f64> {
    move |_t, s: &[f64]| {
        let [x, vx, z, vz, theta] = state(s);
        let theta_ref = 0.3 * (x_e - x).tanh() - 0.2 * vx;
        let thrust =
            params.mass * params.gravity * (1.0 + 0.5 * (z_e - z).tanh() - 0.3 * vz) / theta.cos();
        vec![thrust, 4.0 * (theta_ref - theta)]
    }
}

#[test]
fn equilibrium_of_a_synthetic_law_is_found_by_newton() {
    let params = QuadcopterParams::default();
    let law = pd_law(params, 0.7, -1.3);
    let quadcopter = quadcopter();
    let e = equilibrium(
        &law,
        plant(&quadcopter, Objective::Qoc),
        &params,
        &EquilibriumSettings::default(),
        &FlightSettings::default(),
    )
    .unwrap();
    eprintln!("{e:?}");
    assert_eq!(e.method, EquilibriumMethod::Newton);
    assert!((e.state[0] - 0.7).abs() < 1e-9 && (e.state[2] + 1.3).abs() < 1e-9);
    assert_eq!([e.state[1], e.state[3], e.state[4]], [0.0; 3]);
    assert!((e.distance_from_target - (0.7f64.hypot(1.3))).abs() < 1e-9);
    assert!(e.residual < 1e-9);
    assert!((e.control[0] - params.hover_thrust()).abs() < 1e-8);
}

#[test]
fn equilibrium_behind_a_saturated_control_is_found_by_flying_first() {
    // Thrust F = m(g + 5 (z_e − z) − 3 vz)/cos θ clips to 0 at the target (z_e = −3 m), where
    // the finite-difference Jacobian has a zero row: Newton cannot start there.
    let params = QuadcopterParams::default();
    let law = move |_t: f64, s: &[f64]| -> Vec<f64> {
        let [x, vx, z, vz, theta] = state(s);
        let theta_ref = 0.3 * (0.4 - x).tanh() - 0.3 * vx;
        vec![
            params.mass * (params.gravity + 5.0 * (-3.0 - z) - 3.0 * vz) / theta.cos(),
            5.0 * (theta_ref - theta),
        ]
    };
    let quadcopter = quadcopter();
    let e = equilibrium(
        &law,
        plant(&quadcopter, Objective::Qoc),
        &params,
        &EquilibriumSettings::default(),
        &FlightSettings::default(),
    )
    .unwrap();
    eprintln!("{e:?}");
    assert_eq!(e.method, EquilibriumMethod::FlightThenNewton);
    assert!((e.state[0] - 0.4).abs() < 1e-9 && (e.state[2] + 3.0).abs() < 1e-9);
}

#[test]
fn stability_time_of_a_linear_loop_matches_the_analytic_one() {
    // θ ≡ 0, x ≡ vx ≡ 0 and F = m(g − (2a − β) vz − a² (z − z_e)) make the vertical loop
    // z'' = −2a z' − a² (z − z_e), critically damped. From rest at z_e + e0:
    // z − z_e = e0 (1 + a t) e^{−at} and vz = −e0 a² t e^{−at}; with a = 1 the Chebyshev
    // distance is e0 (1 + t) e^{−t}, so it enters B_r at the root of (1 + t) e^{−t} = r / e0.
    let params = QuadcopterParams::default();
    let (a, z_e, e0) = (1.0, 0.25, 0.5);
    let law = move |_t: f64, s: &[f64]| -> Vec<f64> {
        vec![
            params.mass * (params.gravity - (2.0 * a - params.drag) * s[3] - a * a * (s[2] - z_e)),
            0.0,
        ]
    };
    let x_e = [0.0, 0.0, z_e, 0.0, 0.0];
    let initial = [
        (1, vec![0.0, 0.0, z_e + e0, 0.0, 0.0]),
        (2, vec![0.0, 0.0, z_e - e0, 0.0, 0.0]),
    ];
    let settings = StabilitySettings::default();
    let quadcopter = quadcopter();
    let s = stability(
        &law,
        plant(&quadcopter, Objective::Qoc),
        &x_e,
        &initial,
        &settings,
        &FlightSettings::default(),
        2,
    );
    assert!(s.failures.is_empty());
    for radius in &s.radii {
        let ratio = radius.radius / e0;
        // (1 + t) e^{−t} decreases for t > 0: bisection.
        let (mut lo, mut hi) = (0.0f64, 40.0f64);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if (1.0 + mid) * (-mid).exp() < ratio {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let time = radius.time.as_ref().unwrap();
        eprintln!(
            "r = {:e}: analytic {hi:.9} s, measured {:.9} s",
            radius.radius, time.mean
        );
        assert_eq!((radius.entered, radius.never_entered), (2, 0));
        // The flight's absolute error, about the integrator's atol (1e-10), shifts the entry
        // by error / |d'(t)| with |d'| = e0 t e^{−t} ≈ 0.9 r here: 4e-6 s at r = 1e-5.
        let tolerance = 1e-6 + 1e-10 / (0.9 * radius.radius);
        assert!(
            (time.mean - hi).abs() < tolerance,
            "r {}: {} vs {hi}",
            radius.radius,
            time.mean
        );
        // The loop is linear: from z_e ± e0 the distances are the same.
        assert!(time.max - time.min < tolerance);
    }

    // Too short a horizon: never entered, counted.
    let short = StabilitySettings {
        horizon: 1.0,
        ..StabilitySettings::default()
    };
    let s = stability(
        &law,
        plant(&quadcopter, Objective::Qoc),
        &x_e,
        &initial,
        &short,
        &FlightSettings::default(),
        1,
    );
    assert!(
        s.radii
            .iter()
            .all(|r| r.never_entered == 2 && r.time.is_none())
    );
}

#[test]
fn evaluation_of_shards_runs_end_to_end_and_round_trips_through_json() {
    let dir = tempfile::tempdir().unwrap();
    let written = support::write_dataset(dir.path(), 40, 2, 0, 7);
    let dataset =
        Dataset::from_shards(dir.path(), &SplitSpec::default(), &support::quadcopter()).unwrap();
    let input = dataset
        .evaluation_input("qoc", TARGET.to_vec(), 30)
        .unwrap();
    assert_eq!(input.trajectories.len(), 4);
    for t in &input.trajectories {
        let w = written.iter().find(|w| w.id == t.id).unwrap();
        assert_eq!(t.x0, w.points[0][1..6]);
        assert!(t.goal.is_empty(), "the quadcopter's target is fixed");
        assert_eq!((t.final_time, t.cost), (5.8, 30.0));
    }

    // The shards' own generating law: a smooth saturated stabilising feedback.
    let law = |_t: f64, s: &[f64]| support::control(&state(s)).to_vec();
    let settings = EvaluationSettings::default()
        .with_trajectories(3)
        .with_threads(2)
        .with_stability(StabilitySettings {
            horizon: 20.0,
            ..StabilitySettings::default()
        });
    let start = Instant::now();
    let evaluation = evaluate(&law, &input, &settings).unwrap();
    eprintln!(
        "3 trajectories evaluated in {:.2} s",
        start.elapsed().as_secs_f64()
    );
    let mut ids: Vec<i64> = input.trajectories.iter().map(|t| t.id).collect();
    ids.sort_unstable();
    assert_eq!(evaluation.trajectory_ids, ids[..3]);
    let o = &evaluation.optimality;
    assert_eq!(o.trajectories, 3);
    assert_eq!(o.per_trajectory.len() + o.failures.len(), 3);
    let spread = o.relative_error.as_ref().expect("some re-solves converge");
    eprintln!("relative error {spread:?}; failures {:?}", o.failures);
    assert!(spread.mean.is_finite());
    let EquilibriumOutcome::Found(e) = &evaluation.equilibrium else {
        panic!("{:?}", evaluation.equilibrium)
    };
    // The law's rest state is the target itself.
    assert!(e.distance_from_target < 1e-8, "{e:?}");
    let stability = evaluation.stability.as_ref().unwrap();
    assert_eq!(stability.radii.len(), 5);
    assert_eq!(
        stability.radii[0].entered + stability.radii[0].never_entered,
        3
    );
    let p = evaluation
        .profiles
        .as_ref()
        .expect("the quadcopter's Fig. 7");
    assert_eq!(p.offset.len(), 201);
    assert_eq!(p.thrust_vs_z.len(), 201);
    assert!((p.thrust_vs_z[100] - p.hover_thrust).abs() < 1e-3);
    assert!(p.pitch_rate_vs_x[100].abs() < 1e-9);
    let smooth = evaluation.smoothness.as_ref().unwrap();
    assert_eq!(smooth.flights, 3);
    assert!(smooth.total_variation_per_second.iter().all(|v| *v > 0.0));

    let json = serde_json::to_string(&evaluation).unwrap();
    let back: Evaluation = serde_json::from_str(&json).unwrap();
    assert_eq!(back, evaluation);

    // An evaluation stored before a settings field existed still reads, the field at its
    // default: sessions' stored evaluations vanished from the tables once the SQP gained one.
    let mut older: serde_json::Value = serde_json::from_str(&json).unwrap();
    let settings = &mut older["settings"];
    settings["ocp"]["sqp"]
        .as_object_mut()
        .unwrap()
        .remove("active_bound_curvature")
        .unwrap();
    settings["ocp"]
        .as_object_mut()
        .unwrap()
        .remove("toc_final")
        .unwrap();
    settings["stability"]
        .as_object_mut()
        .unwrap()
        .remove("radii")
        .unwrap();
    let back: Evaluation = serde_json::from_value(older.clone()).unwrap();
    assert_eq!(back, evaluation);

    // One stored before problems were data: no problem (the quadcopter's), no success rate.
    let object = older.as_object_mut().unwrap();
    object.remove("problem").unwrap();
    object.remove("success").unwrap();
    older["settings"]
        .as_object_mut()
        .unwrap()
        .remove("success")
        .unwrap();
    let mut back: Evaluation = serde_json::from_value(older).unwrap();
    assert_eq!(
        (back.problem.as_str(), &back.success),
        ("quadcopter", &None)
    );
    back.success = evaluation.success.clone();
    assert_eq!(back, evaluation);
}

/// N from `EVAL_TRAJECTORIES` (default 2): `EVAL_TRAJECTORIES=20 cargo test -p trainer --test
/// evaluation trained_network -- --nocapture` times a 20-trajectory evaluation.
#[test]
fn trained_network_is_evaluated_through_its_export() {
    use burn::tensor::Device;
    use trainer::mlp::{Activation, MlpSpec};
    use trainer::preprocessing::PreparedDataset;
    use trainer::training::{LearningRate, TrainSettings, train_cell};

    let n: usize = std::env::var("EVAL_TRAJECTORIES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let shards = tempfile::tempdir().unwrap();
    support::write_dataset(shards.path(), 200, 2, 0, 11);
    let data = PreparedDataset::new(
        Dataset::from_shards(shards.path(), &SplitSpec::default(), &support::quadcopter()).unwrap(),
    )
    .unwrap();
    let spec = MlpSpec {
        units: 32,
        layers: 2,
        activation: Activation::Softplus,
    };
    let settings = TrainSettings {
        learning_rate: LearningRate::Fixed(3e-3),
        max_epochs: 8,
        ..TrainSettings::default()
    };
    let trained = train_cell(&data, &spec, &settings, &Device::flex(), |_| {}).unwrap();
    let model = tempfile::tempdir().unwrap();
    trainer::export::save(&trained, model.path()).unwrap();
    let policy = trainer::export::load_safetensors(model.path(), &Device::flex()).unwrap();
    let law = policy.law().unwrap();
    let probe = [vec![1.0, -0.5, 2.0, 0.3, 0.1], vec![0.0; 5]];
    for (s, u) in probe.iter().zip(policy.controls(&probe)) {
        let v = law.forward(s);
        assert!((v[0] - u[0]).abs() < 1e-4 && (v[1] - u[1]).abs() < 1e-4);
    }

    let input = data
        .dataset()
        .evaluation_input("qoc", TARGET.to_vec(), 30)
        .unwrap();
    let settings = EvaluationSettings::default().with_trajectories(n);
    let start = Instant::now();
    let evaluation = evaluate(&law, &input, &settings).unwrap();
    let seconds = start.elapsed().as_secs_f64();
    eprintln!(
        "{spec} (MAE {:.4}) on {n} trajectories, {} threads: {seconds:.2} s\n{}",
        trained.test.mae_normalised,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        trainer::cli::summary(&spec.to_string(), &evaluation)
    );
    assert_eq!(
        evaluation.optimality.trajectories,
        n.min(input.trajectories.len())
    );
}
