//! On-policy aggregation end to end: a sweep of two rounds on a tiny quadcopter dataset, its
//! round-1 dataset picked by the trainer from the round-0 network's flights, solved by a real
//! worker and trained on beside the first, with the lineage and round records checked over
//! REST.

use serde_json::{Value, json};
use std::time::Duration;
use system_tests::{Coordinator, FAST_TIMINGS, temp_dir, wait_until};

const TOKEN: &str = "dagger-secret";

fn refused_field(c: &Coordinator, path: &str, body: &Value) -> Value {
    let (status, answer) = c.request("POST", path, Some(&body.to_string()), Some(TOKEN));
    assert_eq!(status, 400, "POST {path} {body}: {answer}");
    answer["field"].clone()
}

#[test]
fn an_aggregation_sweep_grows_its_dataset_round_by_round() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &FAST_TIMINGS);
    let base = json!({
        "objective": "qoc", "trajectories": 40, "nodes": 8, "seed": 5,
        "shard_size": 20, "job_size": 4,
    });
    let dataset = c.create_dataset(&base);

    // Only the coordinator gives a dataset its lineage, and a round grows one dataset with
    // one network.
    let mut forged = base.clone();
    forged["lineage"] = json!({"sweep": 1, "round": 1, "parent": dataset});
    assert_eq!(refused_field(&c, "/api/v1/datasets", &forged), "lineage");
    let network = json!({"units": [8], "layers": [1], "activations": ["relu"]});
    let aggregation =
        json!({"rounds": 1, "solves_per_round": 10, "flights_per_round": 20, "pick": "failure"});
    let wide = json!({
        "datasets": [dataset],
        "grid": {"units": [8, 16], "layers": [1], "activations": ["relu"]},
        "aggregation": aggregation,
    });
    assert_eq!(refused_field(&c, "/api/v1/sweeps", &wide), "grid");
    let mut bad_pick = wide.clone();
    bad_pick["grid"] = network.clone();
    bad_pick["aggregation"]["pick"] = json!("worst");
    assert_eq!(
        refused_field(&c, "/api/v1/sweeps", &bad_pick),
        "aggregation.pick"
    );

    let sweep = c.create_sweep(&json!({
        "name": "dagger", "datasets": [dataset], "grid": network,
        "training": {"max_epochs": 15, "batch_size": 64, "learning_rate": 0.01},
        "evaluation": {"trajectories": 3, "horizon_s": 5},
        "aggregation": aggregation,
    }));
    let view = c.get(&format!("/api/v1/sweeps/{sweep}"));
    assert_eq!(view["aggregation"]["solves_per_round"], 10, "{view}");
    assert_eq!(view["aggregation"]["rounds"], 1, "{view}");

    let mut worker = c.spawn_worker(1);
    let _trainer = c.spawn_trainer(&dir.path().join("cache"));
    wait_until(
        Duration::from_secs(600),
        "both rounds to be evaluated",
        || c.get(&format!("/api/v1/sweeps/{sweep}"))["state"] == "completed",
    );
    worker.terminate(Duration::from_secs(10));

    let rounds = c.get(&format!("/api/v1/sweeps/{sweep}/rounds"));
    let rounds = rounds.as_array().expect("a list of rounds");
    assert_eq!(rounds.len(), 2, "{rounds:?}");
    let (first, second) = (&rounds[0], &rounds[1]);
    assert_eq!(first["dataset_id"], dataset);
    assert_eq!(first["parent_dataset_id"], Value::Null);
    assert_eq!(second["parent_dataset_id"], dataset, "{second}");
    let solves = second["solves"].as_i64().unwrap();
    assert!((1..=10).contains(&solves), "{second}");
    assert_eq!(second["total_solves"].as_i64(), Some(40 + solves));
    for round in rounds {
        assert_eq!(round["training_state"], "done", "{round}");
        assert!(
            round["evaluation"]["flights"].as_u64() == Some(3),
            "{round}"
        );
    }
    let trained = |r: &Value| r["trained_on"].as_i64().expect("a trained round");
    assert!(
        trained(second) > trained(first),
        "round 1 trains on round 0's trajectories and its own: {rounds:?}"
    );

    // The round's dataset records its lineage and holds the picked states, solved to the
    // quadcopter's target by the fleet.
    let child = second["dataset_id"].as_i64().unwrap();
    let view = c.progress(child);
    assert_eq!(view["state"], "completed", "{view}");
    assert_eq!(
        view["spec"]["lineage"],
        json!({"sweep": sweep, "round": 1, "parent": dataset}),
        "{view}"
    );
    assert_eq!(view["spec"]["trajectories"].as_i64(), Some(solves));
    let shards = c.get(&format!("/api/v1/datasets/{child}/shards"));
    assert!(!shards.as_array().unwrap().is_empty(), "{shards}");

    // Both rounds fly the same test trajectories: those of the sweep's own dataset.
    let ids = |cell: i64| {
        c.get(&format!("/api/v1/sweeps/{sweep}/cells/{cell}"))["evaluation"]["trajectory_ids"]
            .clone()
    };
    assert_eq!(ids(0), ids(1));
    assert!(
        ids(0)
            .as_array()
            .unwrap()
            .iter()
            .all(|id| id.as_i64().unwrap() < 40)
    );
}

/// Cancelling an aggregation sweep cancels the round dataset it created that is still
/// solving (no worker runs by then), and leaves the sweep's own, completed dataset as it was.
#[test]
fn cancelling_an_aggregation_sweep_cancels_its_solving_round() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &FAST_TIMINGS);
    let dataset = c.create_dataset(&json!({
        "objective": "qoc", "trajectories": 20, "nodes": 8, "seed": 6,
        "shard_size": 20, "job_size": 4,
    }));
    let mut worker = c.spawn_worker(1);
    wait_until(Duration::from_secs(300), "the base dataset", || {
        c.progress(dataset)["state"] == "completed"
    });
    worker.terminate(Duration::from_secs(10));

    let sweep = c.create_sweep(&json!({
        "name": "dagger-cancelled", "datasets": [dataset],
        "grid": {"units": [8], "layers": [1], "activations": ["relu"]},
        "training": {"max_epochs": 5, "batch_size": 64, "learning_rate": 0.01},
        "evaluation": {"trajectories": 3, "horizon_s": 5},
        "aggregation": {"rounds": 2, "solves_per_round": 10, "flights_per_round": 20, "pick": "cost"},
    }));
    let _trainer = c.spawn_trainer(&dir.path().join("cache"));
    let rounds = || c.get(&format!("/api/v1/sweeps/{sweep}/rounds"));
    wait_until(Duration::from_secs(300), "round 1's dataset", || {
        rounds().as_array().is_some_and(|r| r.len() == 2)
    });
    let child = rounds()[1]["dataset_id"]
        .as_i64()
        .expect("round 1's dataset");
    assert_eq!(c.progress(child)["state"], "running");

    let (status, view) = c.request(
        "POST",
        &format!("/api/v1/sweeps/{sweep}/cancel"),
        None,
        Some(TOKEN),
    );
    assert_eq!(status, 200, "{view}");
    assert_eq!(view["state"], "cancelled", "{view}");
    assert_eq!(c.progress(child)["state"], "cancelled");
    assert_eq!(c.progress(dataset)["state"], "completed");
    let open: i64 = c
        .sql(&format!(
            "SELECT COUNT(*) FROM jobs WHERE dataset_id = {child} AND state IN ('queued', 'leased')"
        ))
        .trim()
        .parse()
        .unwrap();
    assert_eq!(open, 0, "round 1's solves are cancelled");
}
