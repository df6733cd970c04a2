//! Datasets of GCImOpt's problems through the real coordinator and worker (issue 25): the
//! shards follow the contract of docs/CONTRACTS.md (the problem's own columns, a goal beside
//! each state where goals are sampled, the key-value metadata), every task is the seed's, and
//! requests and results that do not fit the problem are refused naming the field.

use arrow_array::{Float64Array, Int64Array, RecordBatch, StringArray};
use fleet_proto::PROTOCOL_VERSION;
use fleet_proto::v1::{self, RegisterRequest, SubmitRequest};
use parquet::file::reader::{FileReader, SerializedFileReader};
use serde_json::json;
use std::collections::HashMap;
use std::path::Path;
use std::time::Duration;
use system_tests::{
    Coordinator, FAST_TIMINGS, column, read_parquet, solve_job, temp_dir, wait_until,
};
use tonic::Code;
use worker::problem::{self, Problem};

const SEED: u64 = 7;
/// Small grids keep the test to seconds; the solver converges on most of these tasks at it.
const NODES: usize = 12;
const POINTS: usize = 2 * NODES - 1;

fn f64s(batch: &RecordBatch, name: &str) -> Vec<f64> {
    column::<Float64Array>(batch, name).values().to_vec()
}

fn ids(batch: &RecordBatch) -> Vec<i64> {
    column::<Int64Array>(batch, "trajectory_id")
        .values()
        .to_vec()
}

/// The Parquet key-value metadata of a shard file.
fn metadata(path: &Path) -> HashMap<String, String> {
    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    reader
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .into_iter()
        .flatten()
        .filter_map(|kv| Some((kv.key.clone(), kv.value.clone()?)))
        .collect()
}

fn names(schema: &arrow_schema::Schema) -> Vec<String> {
    schema.fields().iter().map(|f| f.name().clone()).collect()
}

/// Checks one completed dataset of `p` against the shard contract and the seed's tasks;
/// returns how many of its trajectories converged.
fn verify(c: &Coordinator, id: i64, p: &dyn Problem, objective: &str, m: usize) -> usize {
    let view = c.progress(id);
    assert_eq!(view["problem"], p.name(), "{view}");
    assert_eq!(view["spec"]["problem"], p.name(), "{view}");
    let states: Vec<&str> = p.spec().states.iter().map(|v| v.name).collect();
    let controls: Vec<&str> = p.spec().controls.iter().map(|v| v.name).collect();
    let goals: Vec<String> = states.iter().map(|s| format!("goal_{s}")).collect();
    let mut points_columns: Vec<String> =
        ["trajectory_id", "point", "t"].map(String::from).to_vec();
    points_columns.extend(states.iter().chain(&controls).map(|s| s.to_string()));
    points_columns.extend(goals.clone());
    let mut trajectories_columns = vec!["trajectory_id".to_owned()];
    trajectories_columns.extend(states.iter().map(|s| format!("x0_{s}")));
    trajectories_columns.extend(goals.clone());
    trajectories_columns.extend(
        [
            "status",
            "cost",
            "final_time",
            "iterations",
            "attempts",
            "solve_ms",
        ]
        .map(String::from),
    );
    let expected_metadata: HashMap<String, String> = [
        ("problem", p.name().to_owned()),
        ("objective", objective.to_owned()),
        ("nodes", NODES.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    let tasks = p.spec().sample_tasks(SEED, m);
    let dir = temp_dir();
    let (mut seen, mut converged) = (vec![0; m], Vec::new());
    for shard in c
        .get(&format!("/api/v1/datasets/{id}/shards"))
        .as_array()
        .unwrap()
    {
        let path = c.download(shard["trajectories_url"].as_str().unwrap(), dir.path());
        let (schema, batches) = read_parquet(&path);
        assert_eq!(names(&schema), trajectories_columns, "{}", path.display());
        for (k, v) in &expected_metadata {
            assert_eq!(metadata(&path).get(k), Some(v), "{k} of {}", path.display());
        }
        for batch in &batches {
            let status = column::<StringArray>(batch, "status");
            for (row, tid) in ids(batch).into_iter().enumerate() {
                let task = &tasks[tid as usize];
                seen[tid as usize] += 1;
                for (k, s) in states.iter().enumerate() {
                    assert_eq!(
                        f64s(batch, &format!("x0_{s}"))[row],
                        task.x0[k],
                        "x0_{s} of {tid}"
                    );
                    assert_eq!(
                        f64s(batch, &goals[k])[row],
                        task.goal[k],
                        "goal_{s} of {tid}"
                    );
                }
                if status.value(row) == "converged" {
                    converged.push(tid);
                } else {
                    assert!(f64s(batch, "cost")[row].is_nan(), "{tid} did not converge");
                }
            }
        }
        let path = c.download(shard["points_url"].as_str().unwrap(), dir.path());
        let (schema, batches) = read_parquet(&path);
        assert_eq!(names(&schema), points_columns, "{}", path.display());
        for (k, v) in &expected_metadata {
            assert_eq!(metadata(&path).get(k), Some(v), "{k} of {}", path.display());
        }
        for batch in &batches {
            assert_eq!(batch.num_rows() % POINTS, 0, "whole grids only");
            let ids = ids(batch);
            let columns: Vec<Vec<f64>> = states.iter().map(|s| f64s(batch, s)).collect();
            let goal_columns: Vec<Vec<f64>> = goals.iter().map(|g| f64s(batch, g)).collect();
            for start in (0..batch.num_rows()).step_by(POINTS) {
                let tid = ids[start];
                assert!(converged.contains(&tid), "points of {tid}, not converged");
                let task = &tasks[tid as usize];
                let last = start + POINTS - 1;
                for k in 0..states.len() {
                    assert!(
                        (columns[k][start] - task.x0[k]).abs() < 1e-6,
                        "{tid} starts at x0"
                    );
                    assert!(
                        (columns[k][last] - task.goal[k]).abs() < 1e-6,
                        "{tid} ends at its goal"
                    );
                    // The goal on every row of the trajectory: state ⊕ goal from one file.
                    assert!(
                        goal_columns[k][start..=last]
                            .iter()
                            .all(|&g| g == task.goal[k]),
                        "goal_{} of {tid}",
                        states[k]
                    );
                }
            }
        }
    }
    assert!(
        seen.iter().all(|&n| n == 1),
        "every task exactly once: {seen:?}"
    );
    converged.len()
}

/// The samples view names the problem and its states and controls, so plots label their axes.
fn check_views(c: &Coordinator, id: i64, p: &dyn Problem) {
    let samples = c.get(&format!("/api/v1/datasets/{id}/samples?n=2"));
    assert_eq!(samples["problem"], p.name(), "{samples}");
    let states: Vec<&str> = samples["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    let own: Vec<&str> = p.spec().states.iter().map(|v| v.name).collect();
    assert_eq!(states, own, "{samples}");
    assert_eq!(samples["controls"].as_array().unwrap().len(), p.nu());
    assert!(samples["target"].is_null(), "goals are sampled: {samples}");
    let first = &samples["trajectories"][0];
    assert_eq!(first["x"][0].as_array().unwrap().len(), p.nx(), "{first}");
    assert_eq!(first["u"][0].as_array().unwrap().len(), p.nu(), "{first}");
    assert_eq!(first["goal"].as_array().unwrap().len(), p.nx(), "{first}");
}

#[test]
fn cartpole_and_planar_quadrotor_datasets_follow_the_shard_contract() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), None, &FAST_TIMINGS);
    let datasets = [
        ("cartpole", "energy-time", 12),
        ("planar-quadrotor", "energy", 8),
    ]
    .map(|(name, objective, m)| {
        let id = c.create_dataset(&json!({
            "problem": name, "objective": objective, "trajectories": m, "nodes": NODES,
            "seed": SEED, "shard_size": 5, "job_size": 2,
        }));
        (problem::by_name(name).unwrap(), objective, m, id)
    });
    let _worker = c.spawn_worker(2);
    for (p, objective, m, id) in datasets {
        wait_until(Duration::from_secs(300), "the dataset to complete", || {
            c.progress(id)["state"] == "completed"
        });
        let converged = verify(&c, id, p, objective, m);
        assert!(
            converged * 2 > m,
            "{}: only {converged} of {m} converged",
            p.name()
        );
        check_views(&c, id, p);
    }
}

#[test]
fn requests_that_do_not_fit_the_problem_are_refused_naming_the_field() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), None, &FAST_TIMINGS);
    let base =
        json!({"problem": "cartpole", "objective": "energy-time", "trajectories": 4, "seed": 1});
    let with = |k: &str, v: serde_json::Value| {
        let mut b = base.clone();
        b[k] = v;
        b
    };
    for (body, field) in [
        (with("problem", json!("rocket")), "problem"),
        (with("objective", json!("qoc")), "objective"),
        (with("target", json!({"x": 1})), "target"),
        (with("bounds", json!({"spin": [0, 1]})), "bounds.spin"),
    ] {
        let (status, answer) = c.request("POST", "/api/v1/datasets", Some(&body.to_string()), None);
        assert_eq!(status, 400, "{body}: {answer}");
        assert_eq!(answer["field"], field, "{body}: {answer}");
    }
}

/// A grid of the wrong length for the problem is refused with INVALID_ARGUMENT naming the
/// trajectory and the field, and nothing of it is stored; the genuine one is then taken.
#[tokio::test]
async fn results_of_the_wrong_length_are_refused_and_nothing_is_stored() {
    let dir = temp_dir();
    let c = Coordinator::start_async(
        &dir.path().join("data"),
        None,
        &["--worker-timeout-s", "600"],
    )
    .await;
    let id = c.create_dataset(&json!({
        "problem": "cartpole", "objective": "energy-time", "trajectories": 1, "nodes": NODES,
        "seed": SEED, "job_size": 1,
    }));
    let mut client = c.fleet_client(None).await;
    let worker_id = client
        .register(RegisterRequest {
            version: Some(v1::Version {
                protocol: PROTOCOL_VERSION,
            }),
            host: "foreign".into(),
            threads: 1,
            instance: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let job = system_tests::lease_jobs(&mut client, worker_id, 1)
        .await
        .remove(0);
    assert_eq!(
        (job.problem.as_str(), job.objective.as_str()),
        ("cartpole", "energy-time")
    );
    assert!(job.target.is_empty(), "the cart-pole's goals are sampled");
    let task = &problem::by_name("cartpole")
        .unwrap()
        .spec()
        .sample_tasks(SEED, 1)[0];
    assert_eq!(job.initial_states[0].x0, task.x0);
    assert_eq!(job.initial_states[0].goal, task.goal);
    let good = solve_job(&job).remove(0);
    assert_eq!(
        good.status,
        v1::SolveStatus::Converged as i32,
        "the genuine one converges"
    );
    let submit = |result: v1::TrajectoryResult| SubmitRequest {
        worker_id,
        job_id: job.job_id,
        lease_id: job.lease_id,
        results: vec![result],
    };
    for (what, field, result) in [
        ("a state short", "results.x", {
            let mut r = good.clone();
            r.x.pop();
            r
        }),
        ("the quadcopter's two controls", "results.u", {
            let mut r = good.clone();
            r.u = r.u.iter().flat_map(|&u| [u, 0.0]).collect();
            r
        }),
        ("a point short", "results.t", {
            let mut r = good.clone();
            r.t.pop();
            r
        }),
    ] {
        let status = client.submit(submit(result)).await.expect_err(what);
        assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
        let message = status.message();
        assert!(
            message.contains(field)
                && message.contains(&format!("trajectory {}", good.trajectory_id)),
            "{what}: {message}"
        );
    }
    let progress = c.progress(id)["progress"].clone();
    assert_eq!(
        (progress["done"].as_i64(), progress["leased"].as_i64()),
        (Some(0), Some(1))
    );
    client
        .submit(submit(good))
        .await
        .expect("the genuine result is taken");
    wait_until(Duration::from_secs(30), "the dataset to complete", || {
        c.progress(id)["state"] == "completed"
    });
}
