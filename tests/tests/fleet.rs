//! The fleet end to end: real coordinator and worker processes, crashes included.

use serde_json::json;
use std::time::Duration;
use system_tests::{Coordinator, FAST_TIMINGS, temp_dir, verify_dataset, wait_until};

const SEED: u64 = 11;

// Small grids keep the suite to seconds: a QOC solve costs about 20 ms at K = 10 and
// 12 ms at K = 6 on one core, against 80 ms at the paper's K = 30.

fn spec(trajectories: usize, nodes: usize) -> serde_json::Value {
    json!({
        "objective": "qoc", "trajectories": trajectories, "nodes": nodes, "seed": SEED,
        "shard_size": 100, "job_size": 4,
    })
}

fn done(c: &Coordinator, id: i64) -> u64 {
    let p = &c.progress(id)["progress"];
    p["done"].as_u64().unwrap_or(0) + p["failed"].as_u64().unwrap_or(0)
}

fn wait_completed(c: &Coordinator, id: i64) {
    wait_until(Duration::from_secs(180), "the dataset to complete", || {
        c.progress(id)["state"] == "completed"
    });
}

#[test]
fn five_hundred_qoc_trajectories_with_two_single_thread_workers() {
    let dir = temp_dir();
    let c = Coordinator::start(
        &dir.path().join("data"),
        Some("fleet-secret"),
        &FAST_TIMINGS,
    );
    let id = c.create_dataset(&spec(500, 10));
    let mut workers = [c.spawn_worker(1), c.spawn_worker(1)];
    wait_completed(&c, id);
    let converged = verify_dataset(&c, id, SEED, 500, 10);
    assert!(converged >= 475, "only {converged} of 500 converged");

    let listed = c.get("/api/v1/workers");
    let listed = listed.as_array().expect("a list of workers");
    assert_eq!(listed.len(), 2);
    let total: u64 = listed
        .iter()
        .map(|w| w["trajectories_done"].as_u64().unwrap_or(0))
        .sum();
    assert_eq!(total, 500);
    assert!(
        listed
            .iter()
            .all(|w| w["trajectories_done"].as_u64() > Some(0)),
        "both workers took part: {listed:?}"
    );

    for w in &mut workers {
        assert!(
            w.terminate(Duration::from_secs(10)),
            "a worker exits cleanly on SIGTERM"
        );
    }
    let listed = c.get("/api/v1/workers");
    assert!(
        listed
            .as_array()
            .unwrap()
            .iter()
            .all(|w| w["state"] == "left"),
        "{listed}"
    );
    let metrics = c.request("GET", "/metrics", None, None).1;
    let metrics = metrics.as_str().expect("metrics are text");
    assert!(
        metrics.contains("fleet_jobs{state=\"done\"} 125"),
        "{metrics}"
    );
    assert!(metrics.contains("fleet_workers_alive 0"), "{metrics}");
}

#[test]
fn a_worker_killed_mid_run_is_replaced_and_nothing_is_lost_or_duplicated() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), None, &FAST_TIMINGS);
    let id = c.create_dataset(&spec(240, 6));
    let mut doomed = c.spawn_worker(1);
    let _steady = c.spawn_worker(1);
    wait_until(Duration::from_secs(60), "some progress", || {
        done(&c, id) >= 30
    });
    doomed.kill9();
    let _replacement = c.spawn_worker(1);
    wait_completed(&c, id);
    verify_dataset(&c, id, SEED, 240, 6);
    wait_until(
        Duration::from_secs(10),
        "the killed worker to be declared lost",
        || {
            c.get("/api/v1/workers")
                .as_array()
                .unwrap()
                .iter()
                .any(|w| w["state"] == "lost")
        },
    );
}

#[test]
fn the_coordinator_killed_and_restarted_on_its_database_loses_and_duplicates_nothing() {
    let dir = temp_dir();
    let mut c = Coordinator::start(&dir.path().join("data"), None, &FAST_TIMINGS);
    let id = c.create_dataset(&spec(240, 6));
    let _workers = [c.spawn_worker(1), c.spawn_worker(1)];
    wait_until(Duration::from_secs(60), "some progress", || {
        done(&c, id) >= 30
    });
    c.process.kill9();
    std::thread::sleep(Duration::from_millis(500));
    c.restart();
    wait_completed(&c, id);
    verify_dataset(&c, id, SEED, 240, 6);
}
