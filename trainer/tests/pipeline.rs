//! Shards on disk → dataset → training → export, on the flex CPU backend.

mod support;

use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Int32Array, Int64Array, RecordBatch};
use burn::tensor::Device;
use fleet_types::lr_finder::LrFinderSettings;
use trainer::dataset::{Dataset, SplitSpec, Subset};
use trainer::export;
use trainer::metrics::mse;
use trainer::mlp::{Activation, MlpSpec};
use trainer::preprocessing::PreparedDataset;
use trainer::training::{
    LearningRate, Plateau, StopReason, TrainSettings, TrainedModel, train_cell,
};

fn split(seed: u64) -> SplitSpec {
    SplitSpec {
        seed,
        ..SplitSpec::default()
    }
}

fn prepared(dir: &Path, count: usize) -> PreparedDataset {
    support::write_dataset(dir, count, 3, 10, 42);
    PreparedDataset::new(Dataset::from_shards(dir, &split(1), &support::quadcopter()).unwrap())
        .unwrap()
}

fn spec(units: usize, layers: usize) -> MlpSpec {
    MlpSpec {
        units,
        layers,
        activation: Activation::Relu,
    }
}

fn fixed(lr: f64, epochs: usize, seed: u64) -> TrainSettings {
    TrainSettings {
        learning_rate: LearningRate::Fixed(lr),
        max_epochs: epochs,
        seed,
        ..TrainSettings::default()
    }
}

fn train(data: &PreparedDataset, spec: &MlpSpec, settings: &TrainSettings) -> TrainedModel {
    train_cell(data, spec, settings, &Device::flex(), |_| {}).unwrap()
}

#[test]
fn shards_become_pairs_with_failures_excluded_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let written = support::write_dataset(dir.path(), 100, 3, 10, 7);
    let data = Dataset::from_shards(dir.path(), &split(3), &support::quadcopter()).unwrap();
    let s = data.summary();
    assert_eq!((s.shards, s.trajectories, s.converged), (3, 100, 90));
    assert_eq!(s.excluded.get("iteration_limit"), Some(&10));
    assert_eq!(
        s.train.pairs + s.validation.pairs + s.test.pairs,
        90 * support::POINTS
    );
    assert_eq!(
        (
            s.test.trajectories,
            s.validation.trajectories,
            s.train.trajectories
        ),
        // 10 % of 90 for test, 1/9 of the other 81 for validation: the paper's 80/10/10.
        (9, 9, 72)
    );

    // Every pair is the written one, in f32.
    for t in data.trajectories() {
        let source = written.iter().find(|w| w.id == t.id).unwrap();
        assert_eq!(t.len, support::POINTS);
        for (k, p) in source.points.iter().enumerate() {
            let r = t.start + k;
            for c in 0..5 {
                assert_eq!(data.inputs()[r * 5 + c], p[c + 1] as f32);
            }
            assert_eq!(data.targets()[r * 2..r * 2 + 2], [p[6] as f32, p[7] as f32]);
        }
    }
}

#[test]
fn split_never_shares_a_trajectory_and_ignores_shard_layout() {
    let one = tempfile::tempdir().unwrap();
    let five = tempfile::tempdir().unwrap();
    support::write_dataset(one.path(), 120, 1, 0, 9);
    support::write_dataset(five.path(), 120, 5, 0, 9);
    let a = Dataset::from_shards(one.path(), &split(11), &support::quadcopter()).unwrap();
    let b = Dataset::from_shards(five.path(), &split(11), &support::quadcopter()).unwrap();
    let sets: Vec<HashSet<i64>> = [Subset::Train, Subset::Validation, Subset::Test]
        .iter()
        .map(|s| a.trajectory_ids(*s).into_iter().collect())
        .collect();
    assert!(
        sets[0].is_disjoint(&sets[1])
            && sets[0].is_disjoint(&sets[2])
            && sets[1].is_disjoint(&sets[2])
    );
    assert_eq!(sets.iter().map(HashSet::len).sum::<usize>(), 120);
    for subset in [Subset::Train, Subset::Validation, Subset::Test] {
        let mut x = a.trajectory_ids(subset);
        let mut y = b.trajectory_ids(subset);
        x.sort_unstable();
        y.sort_unstable();
        assert_eq!(x, y, "{subset:?} depends on how trajectories are sharded");
        // Rows of a subset are exactly the rows of its trajectories.
        let rows: HashSet<u32> = a.rows(subset).into_iter().collect();
        for t in a.trajectories() {
            let inside = (t.start..t.start + t.len).all(|r| rows.contains(&(r as u32)));
            assert_eq!(inside, t.subset == subset);
        }
    }
    let c = Dataset::from_shards(one.path(), &split(12), &support::quadcopter()).unwrap();
    assert_ne!(
        a.trajectory_ids(Subset::Test),
        c.trajectory_ids(Subset::Test)
    );
}

#[track_caller]
fn error_of(dir: &Path) -> String {
    Dataset::from_shards(dir, &SplitSpec::default(), &support::quadcopter())
        .unwrap_err()
        .to_string()
}

#[test]
fn malformed_shards_are_refused_with_file_and_reason() {
    let trajectories = support::trajectories(0, 6, 0, 1);
    let points_path = |dir: &Path| dir.join("shard-00000.points.parquet");

    let empty = tempfile::tempdir().unwrap();
    assert!(error_of(empty.path()).contains("no sealed shards"));

    // A column missing, and a column of the wrong type.
    let dir = tempfile::tempdir().unwrap();
    support::write_shard(dir.path(), 0, &trajectories);
    let batch = support::points_batch(&trajectories);
    support::write_batch(
        &points_path(dir.path()),
        &batch.project(&[0, 1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
    );
    let e = error_of(dir.path());
    assert!(
        e.contains("shard-00000.points.parquet")
            && e.contains("`pitch_rate`")
            && e.contains("missing"),
        "{e}"
    );
    let mut columns: Vec<(String, ArrayRef)> = batch
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .zip(batch.columns().iter().cloned())
        .collect();
    columns[1].1 = Arc::new(Int64Array::from_iter_values(
        (0..batch.num_rows() as i64).map(|i| i % 59),
    ));
    support::write_batch(
        &points_path(dir.path()),
        &RecordBatch::try_from_iter(columns.clone()).unwrap(),
    );
    let e = error_of(dir.path());
    assert!(
        e.contains("`point`") && e.contains("Int64") && e.contains("Int32"),
        "{e}"
    );

    // Points of a trajectory recorded as failed.
    let mut failed = trajectories.clone();
    failed[2].status = "infeasible";
    support::write_batch(
        &points_path(dir.path()),
        &support::points_batch(&trajectories),
    );
    support::write_batch(
        &dir.path().join("shard-00000.trajectories.parquet"),
        &support::trajectories_batch(&failed),
    );
    let e = error_of(dir.path());
    assert!(e.contains("trajectory 2 whose status is infeasible"), "{e}");

    // Points out of order within a trajectory, and a trajectory in two runs.
    support::write_shard(dir.path(), 0, &trajectories);
    let mut points: Vec<i32> = (0..batch.num_rows() as i32).map(|i| i % 59).collect();
    points.swap(59 + 3, 59 + 4);
    columns[1].1 = Arc::new(Int32Array::from(points));
    support::write_batch(
        &points_path(dir.path()),
        &RecordBatch::try_from_iter(columns).unwrap(),
    );
    let e = error_of(dir.path());
    assert!(
        e.contains("trajectory 1: point 4 where 3 was expected"),
        "{e}"
    );
    let mut split_run = trajectories.clone();
    let tail = split_run[1].points.split_off(30);
    split_run.push(support::Trajectory {
        id: 1,
        status: "converged",
        points: tail,
    });
    support::write_batch(&points_path(dir.path()), &support::points_batch(&split_run));
    let e = error_of(dir.path());
    assert!(
        e.contains("points of trajectory 1 are not contiguous"),
        "{e}"
    );

    // A points file without its companion; an unsealed shard beside it is ignored.
    let lone = tempfile::tempdir().unwrap();
    support::write_shard(lone.path(), 0, &trajectories);
    std::fs::rename(
        lone.path().join("shard-00000.trajectories.parquet"),
        lone.path().join("shard-00000.trajectories.parquet.tmp"),
    )
    .unwrap();
    assert!(
        error_of(lone.path()).contains("companion shard-00000.trajectories.parquet is missing")
    );
    std::fs::rename(
        lone.path().join("shard-00000.points.parquet"),
        lone.path().join("shard-00000.points.parquet.tmp"),
    )
    .unwrap();
    support::write_shard(lone.path(), 1, &support::trajectories(100, 6, 0, 2));
    let ok =
        Dataset::from_shards(lone.path(), &SplitSpec::default(), &support::quadcopter()).unwrap();
    assert_eq!(ok.summary().shards, 1);
}

#[test]
fn two_layer_network_beats_the_best_constant_predictor() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 300);
    let settings = TrainSettings {
        learning_rate: LearningRate::Find(LrFinderSettings::default()),
        max_epochs: 25,
        ..TrainSettings::default()
    };
    let trained = train(&data, &spec(64, 2), &settings);

    let finding = trained.lr_finder.as_ref().unwrap();
    assert_eq!(trained.initial_learning_rate, finding.suggested_lr);
    assert!(finding.curve.len() >= 100 && finding.curve[0].lr == 1e-6);
    assert!(
        [1e-4, 1e-3, 1e-2].contains(&finding.suggested_lr),
        "range test suggested {:e}",
        finding.suggested_lr
    );

    let t = &trained.test;
    let ratio = t.mae_normalised / t.constant_mae_normalised;
    eprintln!(
        "64-2 on 300 trajectories: test MAE {:.4} vs constant {:.4} (ratio {ratio:.3}); thrust {:.3} N, pitch rate {:.3} rad/s",
        t.mae_normalised, t.constant_mae_normalised, t.mae_physical[0], t.mae_physical[1]
    );
    assert!(ratio < 0.25, "ratio {ratio}");
    assert!(t.mae_physical.iter().all(|m| m.is_finite() && *m > 0.0));
    // Physical errors are the scaled ones stretched by the scalers' span.
    let p = &trained.preprocessing;
    for c in 0..2 {
        let span = (p.target_max[c] - p.target_min[c]) / 2.0 * p.target_std[c];
        assert!((t.mae_physical[c] - t.mae_scaled[c] * span).abs() < 1e-3 * t.mae_physical[c]);
    }
}

#[test]
fn fixed_seed_gives_an_identical_run_and_another_seed_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 60);
    let run = |seed| train(&data, &spec(16, 2), &fixed(1e-3, 3, seed));
    let (a, b, c) = (run(5), run(5), run(6));
    assert_eq!(
        a.history
            .iter()
            .map(|m| (m.train_loss, m.validation_loss))
            .collect::<Vec<_>>(),
        b.history
            .iter()
            .map(|m| (m.train_loss, m.validation_loss))
            .collect::<Vec<_>>()
    );
    assert_eq!(a.model.layers(), b.model.layers());
    assert_eq!(a.test, b.test);
    assert_ne!(a.model.layers(), c.model.layers());
}

#[test]
fn schedule_and_best_parameters_follow_the_validation_history() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 40);
    // A rate too high for steady progress makes the plateau logic act within a few epochs.
    let lr = 1e-1;
    let settings = fixed(lr, 40, 2);
    let trained = train(&data, &spec(16, 2), &settings);
    let h = &trained.history;

    let mut replay = Plateau::new(lr, &settings);
    for (i, m) in h.iter().enumerate() {
        let verdict = replay.observe(m.validation_loss);
        assert_eq!(verdict.improved, m.improved);
        if let Some(next) = h.get(i + 1) {
            assert_eq!(
                next.learning_rate, verdict.learning_rate,
                "epoch {}",
                next.epoch
            );
        } else {
            assert_eq!(
                verdict.stop,
                trained.stop_reason == StopReason::EarlyStopping
            );
        }
    }
    assert!(
        h.windows(2)
            .any(|w| w[1].learning_rate < w[0].learning_rate),
        "the rate was never halved"
    );
    assert_eq!(trained.stop_reason, StopReason::EarlyStopping);
    assert!(h[h.len() - 5..].iter().all(|m| !m.improved));

    let best = h
        .iter()
        .min_by(|a, b| a.validation_loss.total_cmp(&b.validation_loss))
        .unwrap();
    assert_eq!(trained.best_epoch, best.epoch);
    let again = mse(&trained.model, &data.pairs(Subset::Validation));
    assert!((again - best.validation_loss).abs() <= 1e-9 * best.validation_loss);
}

#[test]
fn exports_reload_to_identical_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 40);
    for activation in [Activation::Relu, Activation::Softplus] {
        let spec = MlpSpec {
            units: 24,
            layers: 3,
            activation,
        };
        let trained = train(&data, &spec, &fixed(1e-3, 2, 1));
        let out = dir.path().join(format!("model-{spec}"));
        let files = export::save(&trained, &out).unwrap();

        let states: Vec<Vec<f64>> = (0..257)
            .map(|i| {
                let f = i as f64;
                vec![
                    (f * 0.7).sin() * 10.0,
                    (f * 0.3).cos() * 5.0,
                    (f * 1.1).sin() * 10.0,
                    (f * 0.2).sin() * 5.0,
                    (f * 0.9).cos() * 0.7,
                ]
            })
            .collect();
        let weights = trained.model.layers();
        let original = trainer::policy::Policy {
            model: trained.model,
            preprocessing: trained.preprocessing.clone(),
        }
        .controls(&states);
        let from_safetensors = export::load_safetensors(&out, &Device::flex()).unwrap();
        let from_record = export::load_record(&out, &Device::flex()).unwrap();
        assert_eq!(from_safetensors.model.layers(), weights);
        assert_eq!(from_record.model.layers(), weights);
        assert_eq!(from_safetensors.preprocessing, trained.preprocessing);
        assert_eq!(from_safetensors.controls(&states), original);
        assert_eq!(from_record.controls(&states), original);

        // What the Python snippet does, in f64 from the raw files: x Wᵀ + b per layer.
        let card = export::load_card(&out).unwrap();
        assert_eq!(card.policy.problem, "quadcopter");
        // A card written before problems were data has no `problem`: the quadcopter's.
        let mut stored: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&files.card).unwrap()).unwrap();
        stored.as_object_mut().unwrap().remove("problem").unwrap();
        let older = dir.path().join(format!("older-{spec}"));
        std::fs::create_dir_all(&older).unwrap();
        std::fs::write(older.join(export::CARD_FILE), stored.to_string()).unwrap();
        assert_eq!(export::load_card(&older).unwrap(), card);
        assert_eq!(card.policy.architecture.activation, activation);
        let bytes = std::fs::read(&files.safetensors).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let p = &card.policy.preprocessing;
        for (s, u) in states.iter().zip(&original).take(20) {
            let mut h: Vec<f64> = (0..5)
                .map(|c| (s[c] - p.input_mean[c]) / p.input_std[c])
                .collect();
            let names: Vec<String> = (0..3)
                .map(|i| format!("hidden.{i}"))
                .chain(["output".to_string()])
                .collect();
            for (li, name) in names.iter().enumerate() {
                let w = st.tensor(&format!("{name}.weight")).unwrap();
                let b = st.tensor(&format!("{name}.bias")).unwrap();
                let f = |d: &[u8]| {
                    d.chunks_exact(4)
                        .map(|c| f64::from(f32::from_le_bytes(c.try_into().unwrap())))
                        .collect::<Vec<_>>()
                };
                let (w, b, [out_n, in_n]) = (
                    f(w.data()),
                    f(b.data()),
                    <[usize; 2]>::try_from(w.shape()).unwrap(),
                );
                h = (0..out_n)
                    .map(|o| {
                        let z = b[o] + (0..in_n).map(|i| h[i] * w[o * in_n + i]).sum::<f64>();
                        match (li == 3, activation) {
                            (true, _) => z.tanh(),
                            (false, Activation::Relu) => z.max(0.0),
                            (false, Activation::Softplus) => z.exp().ln_1p(),
                        }
                    })
                    .collect();
            }
            for c in 0..2 {
                let z = (h[c] + 1.0) / 2.0 * (p.target_max[c] - p.target_min[c]) + p.target_min[c];
                let physical = z * p.target_std[c] + p.target_mean[c];
                assert!(
                    (physical - u[c]).abs() < 1e-4 * u[c].abs().max(1.0),
                    "{physical} vs {}",
                    u[c]
                );
            }
        }
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&files.report).unwrap()).unwrap();
        assert_eq!(report["history"].as_array().unwrap().len(), 2);
    }
}

#[test]
fn a_tampered_export_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 40);
    let trained = train(&data, &spec(8, 1), &fixed(1e-3, 1, 1));
    let out = dir.path().join("model");
    export::save(&trained, &out).unwrap();
    let card = out.join(export::CARD_FILE);
    let text = std::fs::read_to_string(&card)
        .unwrap()
        .replace("\"units\": 8", "\"units\": 9");
    std::fs::write(&card, text).unwrap();
    let e = export::load_safetensors(&out, &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(e.contains("hidden.0.weight") && e.contains("[9, 5]"), "{e}");
    assert!(export::load_record(&out, &Device::flex()).is_err());
}

/// A rate far too large for Adam leaves the network worse than untrained: the try counts as
/// diverged and the cell trains again at a tenth of the rate until a try learns, each try
/// recorded with its rate and why it stopped, the learning one kept.
#[test]
fn a_diverged_cell_trains_again_at_a_tenth_of_the_rate() {
    let dir = tempfile::tempdir().unwrap();
    let data = prepared(dir.path(), 60);
    let untrained = mse(
        &trainer::mlp::Mlp::init(
            &spec(32, 2),
            data.dataset().columns().shape(),
            0,
            &Device::flex(),
        )
        .unwrap(),
        &data.pairs(Subset::Validation),
    );
    let trained = train(&data, &spec(32, 2), &fixed(1.0, 40, 3));
    let tries = &trained.tries;
    eprintln!("untrained validation loss {untrained:.3e}; tries {tries:#?}");
    assert!(tries.len() >= 2, "{tries:?}");
    assert_eq!(tries[0].stop_reason, StopReason::Diverged);
    assert!(!tries[0].why.is_empty());
    for pair in tries.windows(2) {
        assert!((pair[1].learning_rate - pair[0].learning_rate / 10.0).abs() < 1e-12);
    }
    let kept: Vec<_> = tries.iter().filter(|t| t.kept).collect();
    assert_eq!(kept.len(), 1, "{tries:?}");
    assert_ne!(kept[0].stop_reason, StopReason::Diverged, "{tries:?}");
    assert_eq!(kept[0].epochs, trained.history.len());
    assert_eq!(trained.stop_reason, kept[0].stop_reason);
    assert!(trained.test.mae_normalised < trained.test.constant_mae_normalised);

    // No retries asked for: the diverged try is the only one, and it is kept.
    let once = train(
        &data,
        &spec(32, 2),
        &TrainSettings {
            divergence_retries: 0,
            ..fixed(1.0, 40, 3)
        },
    );
    assert_eq!(once.tries.len(), 1);
    assert_eq!(once.stop_reason, StopReason::Diverged);
    assert!(once.tries[0].kept);
}

/// The cart-pole's datasets, whose shards name it in their metadata.
fn cartpole() -> trainer::dataset::Expected {
    trainer::dataset::Expected::new("cartpole", Some("energy-time"))
}

/// A problem whose goals are sampled end to end: the network takes the state and the goal
/// (4 + 4 inputs) to the one force, trains, exports with its problem named, and is flown
/// (optimality by Algorithm 1's re-solves, GCImOpt's success rate).
#[test]
fn a_cartpole_network_learns_from_state_and_goal_and_is_evaluated() {
    use fleet_types::evaluation::law::NetworkLaw;
    use fleet_types::evaluation::{EquilibriumOutcome, Evaluation, EvaluationSettings, evaluate};

    let dir = tempfile::tempdir().unwrap();
    let written = support::cartpole_trajectories(80, 5);
    support::write_cartpole_shard(dir.path(), &written, &support::CARTPOLE_METADATA);
    let dataset = Dataset::from_shards(dir.path(), &split(2), &cartpole()).unwrap();
    let columns = dataset.columns().clone();
    assert_eq!(
        columns.inputs(),
        [
            "x",
            "x_dot",
            "theta",
            "theta_dot",
            "goal_x",
            "goal_x_dot",
            "goal_theta",
            "goal_theta_dot"
        ]
    );
    assert_eq!(columns.outputs(), ["force"]);
    assert_eq!((columns.shape().inputs, columns.shape().outputs), (8, 1));
    assert_eq!(
        (dataset.objective(), dataset.nodes()),
        (Some("energy-time"), Some(36))
    );
    assert_eq!(dataset.inputs().len(), 80 * 41 * 8);
    assert_eq!(dataset.targets().len(), 80 * 41);
    // Row 0 is trajectory 0's start beside its goal, and its force.
    let first = &written[0];
    let row: Vec<f64> = dataset.inputs()[..8]
        .iter()
        .map(|v| f64::from(*v))
        .collect();
    let expected: Vec<f64> = first.points[0][1..5]
        .iter()
        .chain(&first.goal)
        .map(|v| f64::from(*v as f32))
        .collect();
    assert_eq!(row, expected);
    assert_eq!(dataset.targets()[0], first.points[0][5] as f32);
    let info = dataset.trajectory_info(first.id).unwrap();
    assert_eq!(info.goal, first.goal);
    assert_eq!(info.x0, first.points[0][1..5]);
    assert_eq!(dataset.summary().target_ranges.len(), 1);
    assert_eq!(dataset.summary().target_ranges[0].min.state.len(), 8);

    let data = PreparedDataset::new(dataset).unwrap();
    let network = MlpSpec {
        units: 16,
        layers: 2,
        activation: Activation::Softplus,
    };
    let trained = train(&data, &network, &fixed(3e-3, 6, 1));
    eprintln!("cart-pole test metrics {:?}", trained.test);
    assert_eq!(trained.test.mae_physical.len(), 1);
    assert!(trained.test.mae_normalised < trained.test.constant_mae_normalised);

    let out = dir.path().join("model");
    export::save(&trained, &out).unwrap();
    let card = export::load_card(&out).unwrap();
    assert_eq!(card.policy.problem, "cartpole");
    assert_eq!(card.policy.architecture.inputs, columns.inputs());
    assert_eq!(card.policy.architecture.outputs, ["force"]);
    let e = NetworkLaw::load_for(&out, "quadcopter")
        .unwrap_err()
        .to_string();
    assert!(e.contains("problem") && e.contains("cartpole"), "{e}");
    let law = NetworkLaw::load_for(&out, "cartpole").unwrap();

    let input = data
        .dataset()
        .evaluation_input("energy-time", Vec::new(), 36)
        .unwrap();
    assert_eq!(input.problem, "cartpole");
    assert!(input.trajectories.iter().all(|t| t.goal.len() == 4));
    let settings = EvaluationSettings::default()
        .with_trajectories(3)
        .with_threads(2);
    let evaluation = evaluate(&law, &input, &settings).unwrap();
    eprintln!(
        "{}",
        trainer::cli::summary(&network.to_string(), &evaluation)
    );
    let o = &evaluation.optimality;
    assert_eq!(o.objective, "energy-time");
    assert_eq!(o.per_trajectory.len() + o.failures.len(), 3);
    let spread = o.relative_error.as_ref().expect("some re-solves converge");
    assert!(spread.mean.is_finite(), "{spread:?}");
    for t in &o.per_trajectory {
        assert_eq!((t.goal.len(), t.reached.len()), (4, 4));
        assert!(t.policy_cost.is_finite() && t.optimal_cost > 0.0, "{t:?}");
    }
    let success = evaluation.success.as_ref().unwrap();
    assert_eq!(success.flights, 3);
    assert!(success.rate.is_finite() && (0.0..=1.0).contains(&success.rate));
    assert_eq!(
        (success.horizon, success.not_before_s),
        (20.0, 0.5),
        "the objective's longest T, the problem's t_min"
    );
    assert!(matches!(
        evaluation.equilibrium,
        EquilibriumOutcome::NotFound(_)
    ));
    assert!(evaluation.stability.is_none() && evaluation.profiles.is_none());
    let smooth = evaluation.smoothness.as_ref().unwrap();
    assert_eq!(smooth.total_variation_per_second.len(), 1);
    let json = serde_json::to_string(&evaluation).unwrap();
    let back: Evaluation = serde_json::from_str(&json).unwrap();
    assert_eq!(back, evaluation);
}

/// Shards of another problem or objective than the job's are refused naming the file and the
/// metadata field; so are shards that disagree with each other, and a model card whose
/// columns are not its problem's.
#[test]
fn shards_and_models_of_another_problem_are_refused_naming_the_field() {
    use trainer::dataset::Expected;

    let error = |dir: &Path, expected: &Expected| {
        Dataset::from_shards(dir, &SplitSpec::default(), expected)
            .unwrap_err()
            .to_string()
    };
    let carts = tempfile::tempdir().unwrap();
    let written = support::cartpole_trajectories(10, 1);
    support::write_cartpole_shard(carts.path(), &written, &support::CARTPOLE_METADATA);
    let e = error(carts.path(), &support::quadcopter());
    assert!(
        e.contains("shard-00000.trajectories.parquet")
            && e.contains("metadata `problem` is \"cartpole\"")
            && e.contains("\"quadcopter\""),
        "{e}"
    );
    let e = error(carts.path(), &Expected::new("cartpole", Some("energy")));
    assert!(
        e.contains("metadata `objective`") && e.contains("\"energy\""),
        "{e}"
    );
    let e = error(carts.path(), &Expected::new("pendulum", None));
    assert!(e.contains("problem") && e.contains("pendulum"), "{e}");
    // No objective asked for: the shards' is taken.
    let read = Dataset::from_shards(
        carts.path(),
        &SplitSpec::default(),
        &Expected::new("cartpole", None),
    )
    .unwrap();
    assert_eq!(read.objective(), Some("energy-time"));

    // Stored quadcopter shards (no metadata) are not a cart-pole's.
    let quads = tempfile::tempdir().unwrap();
    support::write_dataset(quads.path(), 12, 1, 0, 3);
    let e = error(quads.path(), &cartpole());
    assert!(e.contains("metadata `problem` is \"quadcopter\""), "{e}");

    // A goal column missing from a cart-pole shard is named.
    let mut metadata = support::CARTPOLE_METADATA;
    let partial = tempfile::tempdir().unwrap();
    support::write_cartpole_shard(partial.path(), &written, &metadata);
    let trajectories = partial.path().join("shard-00000.trajectories.parquet");
    let file = std::fs::File::open(&trajectories).unwrap();
    let batch = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let keep: Vec<usize> = (0..batch.num_columns())
        .filter(|&i| batch.schema().field(i).name() != "goal_theta")
        .collect();
    support::write_batch_with(&trajectories, &batch.project(&keep).unwrap(), &metadata);
    let e = error(partial.path(), &cartpole());
    assert!(e.contains("`goal_theta`") && e.contains("missing"), "{e}");

    // Two shards that disagree on K.
    let mixed = tempfile::tempdir().unwrap();
    support::write_cartpole_shard(mixed.path(), &written, &metadata);
    for kind in ["points", "trajectories"] {
        std::fs::rename(
            mixed.path().join(format!("shard-00000.{kind}.parquet")),
            mixed.path().join(format!("shard-00001.{kind}.parquet")),
        )
        .unwrap();
    }
    metadata[2] = ("nodes", "51");
    let later = support::cartpole_trajectories(20, 2);
    let later: Vec<_> = later
        .into_iter()
        .skip(10)
        .map(|mut t| {
            t.id += 100;
            t
        })
        .collect();
    support::write_cartpole_shard(mixed.path(), &later, &metadata);
    let e = error(mixed.path(), &cartpole());
    assert!(
        e.contains("metadata `nodes` is 36") && e.contains("51"),
        "{e}"
    );

    // A card relabelled as another problem's no longer reads.
    let data = PreparedDataset::new(
        Dataset::from_shards(carts.path(), &SplitSpec::default(), &cartpole()).unwrap(),
    )
    .unwrap();
    let trained = train(&data, &spec(8, 1), &fixed(1e-3, 1, 1));
    let out = carts.path().join("model");
    export::save(&trained, &out).unwrap();
    let card = out.join(export::CARD_FILE);
    let text = std::fs::read_to_string(&card)
        .unwrap()
        .replace("\"problem\": \"cartpole\"", "\"problem\": \"quadcopter\"");
    std::fs::write(&card, text).unwrap();
    let e = export::load_card(&out).unwrap_err().to_string();
    assert!(
        e.contains("architecture.inputs") && e.contains("quadcopter"),
        "{e}"
    );
}

/// GCImOpt's options end to end on a cart-pole shard: the training subset is relabelled
/// (N(N+1)/2 pairs of each trajectory of N intervals, counted exactly), validation and test
/// keep each trajectory's goal, the network sees the problem's features, and model.json
/// records them so that the exported law applies them: the law of the reloaded files gives
/// the trainer's own predictions.
#[test]
fn relabelled_pairs_and_features_train_and_travel_with_the_model() {
    use fleet_types::evaluation::law::{ControlLaw, NetworkLaw};
    use trainer::preprocessing::PairOptions;

    let dir = tempfile::tempdir().unwrap();
    let written = support::cartpole_trajectories(60, 3);
    support::write_cartpole_shard(dir.path(), &written, &support::CARTPOLE_METADATA);
    let read = || Dataset::from_shards(dir.path(), &split(4), &cartpole()).unwrap();
    let dataset = read();
    let train_trajectories = dataset.summary().train.trajectories;
    let validation_rows = dataset.rows(Subset::Validation);
    let options = PairOptions {
        relabel: true,
        features: true,
    };
    let data = PreparedDataset::with_options(dataset, options).unwrap();
    // 41 points: 40 intervals, 40·41/2 pairs a trajectory.
    let relabelled = data.pairs(Subset::Train);
    assert_eq!(relabelled.len(), train_trajectories * 820);
    let validation = data.pairs(Subset::Validation);
    assert_eq!(validation.len(), validation_rows.len());
    // x relative, ẋ, θ̇, sin θ, cos θ, then the goal's ẋ, θ̇, sin θ, cos θ.
    assert_eq!(relabelled.shape.inputs, 9);
    let features = data.preprocessing().features.clone().expect("features");
    assert_eq!(features.names[0], "goal_minus_x");
    // Relabelled goals move: the goal's ẋ is no longer the fixed 0 and is scaled as data.
    assert!(data.preprocessing().input_std[5] != 1.0);

    let settings = TrainSettings {
        goal_relabelling: true,
        input_features: true,
        batch_size: 256,
        ..fixed(3e-3, 3, 1)
    };
    let err = train_cell(
        &PreparedDataset::new(read()).unwrap(),
        &spec(8, 1),
        &settings,
        &Device::flex(),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("prepared with"), "{err}");
    let network = MlpSpec {
        units: 16,
        layers: 2,
        activation: Activation::Softplus,
    };
    let trained = train(&data, &network, &settings);
    assert!(trained.settings.goal_relabelling && trained.settings.input_features);
    assert!(trained.test.mae_normalised < trained.test.constant_mae_normalised);

    let out = dir.path().join("model");
    export::save(&trained, &out).unwrap();
    let card = export::load_card(&out).unwrap();
    assert_eq!(card.policy.preprocessing.features.as_ref(), Some(&features));
    assert_eq!(
        card.policy.architecture.inputs.len(),
        8,
        "the law takes state and goal"
    );
    let law = NetworkLaw::load_for(&out, "cartpole").unwrap();
    assert_eq!(law.inputs(), 8);
    let inputs: Vec<Vec<f64>> = written[..5]
        .iter()
        .map(|t| t.points[3][1..5].iter().chain(&t.goal).copied().collect())
        .collect();
    let policy = export::load_record(&out, &Device::flex()).unwrap();
    for (input, u) in inputs.iter().zip(policy.controls(&inputs)) {
        let flown = law.control(0.0, input);
        assert!(
            (flown[0] - u[0]).abs() < 1e-4 * u[0].abs().max(1.0),
            "{flown:?} {u:?}"
        );
    }
    // A card whose feature map was edited no longer loads.
    let path = out.join(export::CARD_FILE);
    let mut stored: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    stored["preprocessing"]["features"]["angles"] = serde_json::json!([2, 2]);
    std::fs::write(&path, stored.to_string()).unwrap();
    let err = export::load_card(&out).unwrap_err().to_string();
    assert!(err.contains("preprocessing"), "{err}");
}
