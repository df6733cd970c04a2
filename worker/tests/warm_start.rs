//! Warm starts from a policy (issue 28): a model written to disk reads back as the law it
//! was made from, its rollout maps onto the NLP's grid ending on the goal, and a solve from
//! it reaches the straight line's optimum, falling back to the straight line where the
//! rollout gives nothing to start from.

use worker::ocp::{self, OcpSettings};
use worker::policy::mlp::{Activation, DenseLayer};
use worker::policy::{self, NetworkLaw, Preprocessing, Rollout, WarmStart};
use worker::problem::{self, Problem};
use worker::sqp::Nlp;
use worker::transcription::{CostWeights, HermiteSimpson};

/// A 5 → 4 → 2 network for the quadcopter whose layers are `w`-weighted, with output biases
/// `bias`: with `w = 0` its controls are `tanh(bias) + [thrust, 0]`.
fn quadcopter_law(w: f32, bias: [f32; 2], thrust: f64) -> (Vec<DenseLayer>, Preprocessing) {
    let layers = vec![
        DenseLayer {
            inputs: 5,
            outputs: 4,
            weight: (0..20).map(|i| w * (i as f32 - 10.0) / 10.0).collect(),
            bias: vec![0.1; 4],
        },
        DenseLayer {
            inputs: 4,
            outputs: 2,
            weight: (0..8).map(|i| w * (i as f32 - 4.0) / 8.0).collect(),
            bias: bias.to_vec(),
        },
    ];
    let preprocessing = Preprocessing {
        input_mean: vec![0.0; 5],
        input_std: vec![1.0; 5],
        target_mean: vec![thrust, 0.0],
        target_std: vec![1.0, 1.0],
        target_min: vec![-1.0, -1.0],
        target_max: vec![1.0, 1.0],
        features: None,
    };
    (layers, preprocessing)
}

fn quadcopter() -> &'static dyn Problem {
    problem::by_name("quadcopter").unwrap()
}

fn policy(w: f32, bias: [f32; 2], thrust: f64) -> WarmStart {
    let (layers, preprocessing) = quadcopter_law(w, bias, thrust);
    let law = NetworkLaw::new(&layers, Activation::Relu, preprocessing).unwrap();
    WarmStart::new(law, quadcopter()).unwrap()
}

#[test]
fn a_model_on_disk_reads_back_as_the_law_it_was_made_from() {
    let dir = std::env::temp_dir().join(format!("worker-warm-start-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (layers, preprocessing) = quadcopter_law(0.3, [0.2, -0.1], 4.0);
    let weights = dir.join(policy::SAFETENSORS_FILE);
    std::fs::write(
        &weights,
        policy::safetensors_bytes(&layers, &weights).unwrap(),
    )
    .unwrap();
    let card = serde_json::json!({
        "format_version": 1,
        "architecture": {
            "inputs": ["x", "vx", "z", "vz", "theta"], "outputs": ["thrust", "pitch_rate"],
            "units": 4, "layers": 1, "activation": "relu", "output_activation": "tanh",
            "weight_layout": "[out, in]",
        },
        "preprocessing": preprocessing,
    });
    std::fs::write(dir.join(policy::CARD_FILE), card.to_string()).unwrap();
    // No `problem`: a card written before problems were data is the quadcopter's.
    let loaded = WarmStart::load(&dir, quadcopter()).unwrap();
    let made = policy(0.3, [0.2, -0.1], 4.0);
    let x = [1.0, -0.5, 2.0, 0.3, 0.1];
    assert_eq!(
        loaded.control(quadcopter(), &x, &[0.0; 5]),
        made.control(quadcopter(), &x, &[0.0; 5])
    );
    // Another problem's model is refused, naming the problem.
    let err = WarmStart::load(&dir, problem::by_name("cartpole").unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("model") && err.contains("cartpole"), "{err}");
    // A digest is of the bytes as stored.
    let digest = policy::file_sha256(&weights).unwrap();
    assert_eq!(digest.len(), 64);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_rollout_is_the_nlps_first_point_with_clipped_controls_ending_on_the_goal() {
    let problem = quadcopter();
    let objective = &problem.spec().objectives[0];
    let (x0, goal) = ([2.0, 0.5, -1.0, 0.0, 0.2], [0.0; 5]);
    let nlp = HermiteSimpson::new(
        problem,
        10,
        &x0,
        &goal,
        CostWeights::of(objective),
        objective.final_time,
    );
    // tanh(3) + 10 N of thrust: clipped to the 9.1 N bound; tanh(0.5) rad/s of pitch rate.
    let policy = policy(0.0, [3.0, 0.5], 10.0);
    let guess = policy.guess(&nlp).unwrap();
    assert_eq!(guess.len(), nlp.num_variables());
    let t_final = guess[nlp.time_index()];
    assert!((objective.final_time.min..=objective.final_time.max).contains(&t_final));
    let rollout = Rollout::fly(&policy, problem, &x0, &goal, objective.final_time.max);
    assert_eq!(
        t_final,
        rollout.final_time(problem, &goal, objective.final_time.min)
    );
    let last = nlp.points() - 1;
    assert_eq!(nlp.state(&guess, 0), x0);
    for (v, g) in nlp.state(&guess, last).iter().zip(goal) {
        assert!((v - g).abs() < 1e-12, "the guess ends on the goal");
    }
    let thrust_max = problem.spec().controls[0].upper;
    for j in 0..nlp.points() {
        let u = nlp.control(&guess, j);
        assert_eq!(u[0], thrust_max);
        assert!((u[1] - 0.5f64.tanh()).abs() < 1e-15, "{u:?}");
    }
    // Between its ends the guess is the flight, bent linearly onto the goal.
    let miss: Vec<f64> = rollout.state_at(t_final).iter().map(|v| -v).collect();
    let grid = nlp.grid(t_final);
    for j in [3, 9] {
        let flown = rollout.state_at(grid[j]);
        for i in 0..5 {
            let bent = flown[i] + grid[j] / t_final * miss[i];
            assert!((nlp.state(&guess, j)[i] - bent).abs() < 1e-12);
        }
    }
}

#[test]
fn a_warm_start_reaches_the_straight_lines_optimum_and_falls_back_where_it_must() {
    let problem = quadcopter();
    let objective = problem.spec().objective("qoc").unwrap();
    let settings = OcpSettings::default();
    let nodes = 12;
    let goal = [0.0; 5];
    let tasks = problem.spec().sample_tasks(3, 3);
    // A policy near hover thrust (m g = 3.8 N) that steers a little with the state, and one
    // whose outputs are not numbers, so that its rollout gives no guess at all.
    let steering = policy(0.05, [-0.2, 0.0], 4.0);
    let broken = policy(0.0, [f32::NAN, 0.0], 4.0);
    for task in &tasks {
        let cold = ocp::solve_task(problem, objective, &task.x0, &goal, nodes, &settings);
        assert!(cold.converged());
        let warm = ocp::solve_task_from(
            Some(&steering),
            problem,
            objective,
            &task.x0,
            &goal,
            nodes,
            &settings,
        );
        assert!(warm.converged(), "{:?}", task.x0);
        assert!(
            (warm.cost - cold.cost).abs() <= 1e-6 * cold.cost,
            "{} {}",
            warm.cost,
            cold.cost
        );
        let fallen = ocp::solve_task_from(
            Some(&broken),
            problem,
            objective,
            &task.x0,
            &goal,
            nodes,
            &settings,
        );
        assert_eq!(
            (
                fallen.status,
                fallen.cost,
                fallen.iterations,
                fallen.attempts
            ),
            (cold.status, cold.cost, cold.iterations, cold.attempts),
            "no guess: the straight line's solve, step for step"
        );
    }
}
