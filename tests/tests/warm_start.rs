//! Warm-started datasets end to end (issue 28): a cell trained on a solved dataset, a second
//! dataset that names it and is solved from its policy's rollouts by a worker that fetches the
//! model once and checks its digests, and a model file changed after its digest was taken,
//! which a fresh worker refuses by name.

use serde_json::json;
use std::time::Duration;
use system_tests::{Coordinator, FAST_TIMINGS, temp_dir, verify_dataset, wait_until};

fn qoc(trajectories: usize, seed: u64) -> serde_json::Value {
    json!({
        "objective": "qoc", "trajectories": trajectories, "nodes": 8, "seed": seed,
        "shard_size": 20, "job_size": 4,
    })
}

fn wait_state(c: &Coordinator, id: i64, state: &str) {
    wait_until(
        Duration::from_secs(180),
        &format!("dataset {id} {state}"),
        || c.progress(id)["state"] == state,
    );
}

#[test]
fn a_dataset_warm_started_from_a_trained_cell_solves_and_a_changed_model_is_refused() {
    let dir = temp_dir();
    let data = dir.path().join("data");
    let c = Coordinator::start(&data, Some("warm-secret"), &FAST_TIMINGS);
    let first = c.create_dataset(&qoc(60, 5));
    let mut worker = c.spawn_worker_caching(1, &dir.path().join("cache-a"));
    wait_state(&c, first, "completed");
    let sweep = c.create_sweep(&json!({
        "name": "policy", "datasets": [first],
        "grid": {"units": [16], "layers": [1], "activations": ["relu"]},
        "training": {"max_epochs": 40, "batch_size": 64, "learning_rate": 0.01},
        "evaluation": {"trajectories": 2, "horizon_s": 10},
    }));
    let mut trainer = c.spawn_trainer(&dir.path().join("trainer-cache"));
    wait_until(Duration::from_secs(300), "the cell to be trained", || {
        c.get(&format!("/api/v1/sweeps/{sweep}/cells"))[0]["state"] == "done"
    });
    trainer.terminate(Duration::from_secs(10));

    // Another problem's dataset, or a cell that does not exist, names the field.
    let model = json!({"sweep": sweep, "cell": 0});
    for (spec, why) in [
        (
            json!({"problem": "cartpole", "objective": "energy-time", "trajectories": 4,
                   "seed": 1, "warm_start_model": model}),
            "quadcopter",
        ),
        (
            json!({"objective": "qoc", "trajectories": 4, "seed": 1,
                   "warm_start_model": {"sweep": sweep, "cell": 7}}),
            "cell 7",
        ),
    ] {
        let (status, body) = c.request(
            "POST",
            "/api/v1/datasets",
            Some(&spec.to_string()),
            Some("warm-secret"),
        );
        assert_eq!(status, 400, "{body}");
        assert_eq!(body["field"], "warm_start_model", "{body}");
        assert!(body["error"].as_str().unwrap().contains(why), "{body}");
    }

    // Solved from the policy: the same validated trajectories as any dataset's.
    let mut spec = qoc(40, 6);
    spec["warm_start_model"] = model.clone();
    let warm = c.create_dataset(&spec);
    wait_state(&c, warm, "completed");
    assert!(verify_dataset(&c, warm, 6, 40, 8) >= 38);
    let cached = dir.path().join("cache-a/sweep-00001-cell-00000");
    assert!(cached.join("model.safetensors").is_file() && cached.join("model.json").is_file());
    worker.terminate(Duration::from_secs(10));

    // The digests are taken when the dataset is created: a model file that changes after
    // that is refused by a worker that fetches it afresh, and the jobs fail saying why.
    let mut spec = qoc(4, 7);
    spec["warm_start_model"] = model;
    let refused = c.create_dataset(&spec);
    let weights = data.join("sweeps/sweep-00001/cell-00000/model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&weights, bytes).unwrap();
    let _fresh = c.spawn_worker_caching(1, &dir.path().join("cache-b"));
    wait_until(Duration::from_secs(120), "the job to fail", || {
        !c.sql(&format!(
            "SELECT last_error FROM jobs WHERE dataset_id = {refused} AND last_error IS NOT NULL"
        ))
        .trim()
        .is_empty()
    });
    let error = c.sql(&format!(
        "SELECT last_error FROM jobs WHERE dataset_id = {refused} AND last_error IS NOT NULL LIMIT 1"
    ));
    assert!(
        error.contains("warm_start.weights_sha256") && error.contains("not the job's"),
        "{error}"
    );
    assert!(
        !dir.path()
            .join("cache-b/sweep-00001-cell-00000/model.safetensors")
            .exists()
    );
}
