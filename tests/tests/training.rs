//! The training fleet end to end: a dataset solved by a worker, a sweep trained by real
//! trainer processes, a trainer killed mid-cell and one stopped by SIGTERM.

use serde_json::{Value, json};
use std::time::Duration;
use system_tests::{Coordinator, FAST_TIMINGS, temp_dir, wait_until};

fn solved_dataset(c: &Coordinator, trajectories: usize) -> i64 {
    let id = c.create_dataset(&json!({
        "objective": "qoc", "trajectories": trajectories, "nodes": 8, "seed": 5,
        "shard_size": 25, "job_size": 4,
    }));
    let mut worker = c.spawn_worker(1);
    wait_until(Duration::from_secs(180), "the dataset to complete", || {
        c.progress(id)["state"] == "completed"
    });
    worker.terminate(Duration::from_secs(10));
    id
}

fn cells(c: &Coordinator, sweep: i64) -> Vec<Value> {
    c.get(&format!("/api/v1/sweeps/{sweep}/cells"))
        .as_array()
        .cloned()
        .expect("a list of cells")
}

#[test]
fn a_sweep_is_trained_by_a_trainer_and_its_models_download() {
    let dir = temp_dir();
    let c = Coordinator::start(
        &dir.path().join("data"),
        Some("train-secret"),
        &FAST_TIMINGS,
    );
    let dataset = solved_dataset(&c, 60);
    let sweep = c.create_sweep(&json!({
        "name": "tiny", "datasets": [dataset],
        "grid": {"units": [8, 16], "layers": [1], "activations": ["relu", "softplus"]},
        "training": {"max_epochs": 40, "batch_size": 64, "learning_rate": 0.01},
        "evaluation": {"trajectories": 4, "horizon_s": 10},
    }));
    let view = c.get(&format!("/api/v1/sweeps/{sweep}"));
    assert_eq!(view["cells"]["total"], 4, "{view}");
    assert_eq!(view["cells"]["queued"], 4, "{view}");
    let _trainer = c.spawn_trainer(&dir.path().join("cache"));
    wait_until(Duration::from_secs(300), "all cells to be trained", || {
        cells(&c, sweep).iter().all(|cell| cell["state"] == "done")
    });
    let view = c.get(&format!("/api/v1/sweeps/{sweep}"));
    assert_eq!(view["cells"]["done"], 4, "{view}");
    assert_eq!(
        view["best"].as_array().map(Vec::len),
        Some(2),
        "best per activation: {view}"
    );
    for cell in cells(&c, sweep) {
        let test = &cell["test"];
        let mae = test["mae_normalised"].as_f64().expect("a test MAE");
        let constant = test["constant_mae_normalised"]
            .as_f64()
            .expect("a baseline");
        assert!(
            mae < constant,
            "cell {} learned nothing: {test}",
            cell["cell"]
        );
        let detail = c.get(&format!("/api/v1/sweeps/{sweep}/cells/{}", cell["cell"]));
        let history = detail["history"].as_array().expect("an epoch history");
        assert_eq!(
            history.len() as u64,
            detail["epochs"].as_u64().unwrap(),
            "{detail}"
        );
        assert!(!history.is_empty() && history.len() <= 40, "{detail}");
        let card = c.download(
            detail["model_urls"]["card"].as_str().expect("a model URL"),
            dir.path(),
        );
        let card: Value = serde_json::from_slice(&std::fs::read(card).unwrap()).unwrap();
        assert_eq!(card["architecture"]["units"], cell["units"]);
        let weights = c.download(
            detail["model_urls"]["safetensors"].as_str().unwrap(),
            dir.path(),
        );
        assert!(std::fs::metadata(weights).unwrap().len() > 100);
    }
    wait_until(
        Duration::from_secs(300),
        "all cells to be evaluated",
        || {
            cells(&c, sweep)
                .iter()
                .all(|cell| cell["evaluation_state"] == "done")
        },
    );
    let view = c.get(&format!("/api/v1/sweeps/{sweep}"));
    assert_eq!(view["state"], "completed", "{view}");
    assert_eq!(view["cells"]["evaluated"], 4, "{view}");
    let detail = c.get(&format!("/api/v1/sweeps/{sweep}/cells/0"));
    let optimality = &detail["evaluation"]["optimality"];
    assert_eq!(optimality["trajectories"], 4, "{detail}");

    let mae = c.get(&format!("/api/v1/sweeps/{sweep}/tables/mae"));
    assert_eq!(mae["columns"][3], "qoc_normalised", "{mae}");
    assert_eq!(
        mae["rows"].as_array().map(Vec::len),
        Some(4),
        "one row per network: {mae}"
    );
    for kind in ["optimality", "stability", "profiles"] {
        let table = c.get(&format!("/api/v1/sweeps/{sweep}/tables/{kind}"));
        assert!(
            !table["rows"].as_array().unwrap().is_empty(),
            "{kind}: {table}"
        );
    }
    let (status, markdown) = c.request(
        "GET",
        &format!("/api/v1/sweeps/{sweep}/tables/optimality?format=markdown"),
        None,
        Some("train-secret"),
    );
    assert_eq!(status, 200);
    assert!(
        markdown
            .as_str()
            .unwrap()
            .contains("| activation | units | layers | qoc_mae |"),
        "{markdown}"
    );
    let (status, body) = c.request(
        "GET",
        &format!("/api/v1/sweeps/{sweep}/tables/optimality?format=xml"),
        None,
        Some("train-secret"),
    );
    assert_eq!(
        (status, body["field"].as_str()),
        (400, Some("format")),
        "{body}"
    );
    let flight = c.get(&format!(
        "/api/v1/sweeps/{sweep}/cells/0/flights?x0=-3,1,2,0,0.1"
    ));
    assert_eq!(flight["optimal_status"], "converged", "{flight}");
    let flown = flight["policy"]["t"].as_array().unwrap();
    let optimal_t = flight["optimal"]["t"].as_array().unwrap();
    let (flown_end, optimal_end) = (
        flown.last().and_then(Value::as_f64).unwrap(),
        optimal_t.last().and_then(Value::as_f64).unwrap(),
    );
    assert!(
        (flown_end - optimal_end).abs() < 1e-9,
        "the policy flies for the optimal final time: {flown_end} vs {optimal_end}"
    );
    assert_eq!(flight["policy"]["x"][0], json!([-3.0, 1.0, 2.0, 0.0, 0.1]));
    let (status, body) = c.request(
        "GET",
        &format!("/api/v1/sweeps/{sweep}/cells/0/flights?x0=1,2,3"),
        None,
        Some("train-secret"),
    );
    assert_eq!(
        (status, body["field"].as_str()),
        (400, Some("x0")),
        "{body}"
    );

    let trainers = c.get("/api/v1/trainers");
    assert_eq!(trainers[0]["backend"], "flex", "{trainers}");
    assert_eq!(
        trainers[0]["jobs_done"].as_i64().map(|n| n >= 4),
        Some(true),
        "{trainers}"
    );

    let (status, body) = c.request(
        "GET",
        &format!("/api/v1/sweeps/{sweep}/cells/99"),
        None,
        Some("train-secret"),
    );
    assert_eq!(status, 404, "{body}");
    let (status, body) = c.request(
        "POST",
        "/api/v1/sweeps",
        Some(r#"{"datasets":[999],"grid":{"units":[8],"layers":[1],"activations":["relu"]}}"#),
        Some("train-secret"),
    );
    assert_eq!(
        (status, body["field"].as_str()),
        (400, Some("datasets[0]")),
        "{body}"
    );
}

#[test]
fn a_trainer_killed_or_stopped_mid_cell_is_replaced_and_the_cell_completes_uncharged() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), None, &FAST_TIMINGS);
    let dataset = solved_dataset(&c, 60);
    // Wide enough, and enough epochs, that the kill lands while the cell trains.
    let sweep = c.create_sweep(&json!({
        "datasets": [dataset],
        "grid": {"units": [512], "layers": [3], "activations": ["relu"]},
        "training": {"max_epochs": 300, "early_stopping_patience": 300, "plateau_patience": 300,
                     "learning_rate": 0.001},
    }));
    let mut doomed = c.spawn_trainer(&dir.path().join("cache-1"));
    wait_until(
        Duration::from_secs(120),
        "the cell to report epochs",
        || cells(&c, sweep)[0]["epochs"].as_u64() >= Some(2),
    );
    doomed.kill9();
    wait_until(
        Duration::from_secs(20),
        "the killed trainer to be lost",
        || c.get("/api/v1/trainers")[0]["state"] == "lost",
    );
    assert_eq!(
        cells(&c, sweep)[0]["state"],
        "queued",
        "the cell went back to the queue"
    );
    // SIGTERM is the polite stop: the trainer hands the cell back and leaves, uncharged.
    let mut polite = c.spawn_trainer(&dir.path().join("cache-2"));
    wait_until(Duration::from_secs(60), "the cell to run again", || {
        cells(&c, sweep)[0]["state"] == "running"
    });
    assert!(
        polite.terminate(Duration::from_secs(20)),
        "a trainer exits cleanly on SIGTERM"
    );
    let trainers = c.get("/api/v1/trainers");
    assert_eq!(trainers[1]["state"], "left", "{trainers}");
    let cell = &cells(&c, sweep)[0];
    assert_eq!(
        (&cell["state"], &cell["attempts"]),
        (&json!("queued"), &json!(0)),
        "handed back uncharged: {cell}"
    );
    // Short settings for the replacement are not possible (the sweep fixes them), so it
    // trains the same 300 epochs: cancel-free, just slower; keep the net small enough.
    let _replacement = c.spawn_trainer(&dir.path().join("cache-3"));
    wait_until(Duration::from_secs(600), "the cell to complete", || {
        cells(&c, sweep)[0]["state"] == "done"
    });
    let cell = &cells(&c, sweep)[0];
    assert_eq!(
        cell["attempts"], 0,
        "a lost trainer charges no attempt: {cell}"
    );
    let detail = c.get(&format!("/api/v1/sweeps/{sweep}/cells/0"));
    assert_eq!(
        detail["history"][0]["epoch"], 1,
        "history restarted: {detail}"
    );
}
