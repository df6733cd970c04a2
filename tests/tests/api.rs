//! Bad input and auth against a real coordinator: every rejection names its field and
//! reason, and nothing is written for it.

use fleet_proto::v1::{self, LeaseRequest, RegisterRequest};
use fleet_proto::{BearerToken, PROTOCOL_VERSION};
use serde_json::{Value, json};
use system_tests::{Coordinator, temp_dir};
use tonic::Code;

const TOKEN: &str = "api-secret";

fn good() -> Value {
    json!({"objective": "qoc", "trajectories": 10, "nodes": 30, "seed": 1})
}

fn with(key: &str, value: Value) -> Value {
    let mut spec = good();
    spec[key] = value;
    spec
}

fn without(key: &str) -> Value {
    let mut spec = good();
    spec.as_object_mut().unwrap().remove(key);
    spec
}

/// Everything a rejected request could have written: datasets and jobs.
fn footprint(c: &Coordinator) -> (Value, String) {
    let datasets = c.get("/api/v1/datasets");
    let metrics = c.request("GET", "/metrics", None, None).1;
    let jobs = metrics
        .as_str()
        .unwrap_or_default()
        .lines()
        .filter(|l| l.starts_with("fleet_jobs") || l.starts_with("fleet_workers"))
        .collect::<Vec<_>>()
        .join("\n");
    (datasets, jobs)
}

#[test]
fn bad_dataset_specs_are_400_with_the_field_and_write_nothing() {
    let dir = temp_dir();
    let c = Coordinator::start(
        &dir.path().join("data"),
        Some(TOKEN),
        &["--max-trajectories", "1000"],
    );
    let before = footprint(&c);
    let cases: Vec<(String, &str)> = vec![
        (without("objective").to_string(), "objective"),
        (without("trajectories").to_string(), "trajectories"),
        (without("nodes").to_string(), "nodes"),
        (with("objective", json!("lqr")).to_string(), "objective"),
        (with("objective", json!(1)).to_string(), "objective"),
        (with("trajectories", json!(0)).to_string(), "trajectories"),
        (with("trajectories", json!(-5)).to_string(), "trajectories"),
        (with("trajectories", json!(1001)).to_string(), "trajectories"),
        (with("trajectories", json!("10")).to_string(), "trajectories"),
        (with("trajectories", json!(2.5)).to_string(), "trajectories"),
        (with("nodes", json!(2)).to_string(), "nodes"),
        (with("bounds", json!({"x": [5, -5]})).to_string(), "bounds.x"),
        (with("bounds", json!({"theta": [0]})).to_string(), "bounds.theta"),
        (with("bounds", json!({"vz": ["a", 1]})).to_string(), "bounds.vz"),
        (with("bounds", json!([1, 2])).to_string(), "bounds"),
        (with("target", json!({"z": 11})).to_string(), "target.z"),
        (with("target", json!({"spin": 0})).to_string(), "target.spin"),
        (with("shard_size", json!(0)).to_string(), "shard_size"),
        (with("job_size", json!(null)).to_string(), "job_size"),
        (with("colour", json!("red")).to_string(), "colour"),
        // Non-finite bounds cannot be written in JSON; the nearest thing overflows f64.
        (r#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":1,"bounds":{"x":[-1e999,1]}}"#.to_owned(), "body"),
        ("not json".to_owned(), "body"),
        ("[]".to_owned(), "body"),
    ];
    for (body, field) in &cases {
        let (status, answer) = c.request("POST", "/api/v1/datasets", Some(body), Some(TOKEN));
        assert_eq!(status, 400, "{body} → {answer}");
        assert_eq!(answer["field"], *field, "{body} → {answer}");
        assert!(
            answer["error"]
                .as_str()
                .is_some_and(|e| e.len() > field.len()),
            "{answer}"
        );
    }
    assert_eq!(footprint(&c), before, "a rejected request wrote something");
}

#[test]
fn unknown_ids_are_404_in_json() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), None, &[]);
    for path in [
        "/api/v1/datasets/7",
        "/api/v1/datasets/abc",
        "/api/v1/datasets/7/shards",
        "/api/v1/datasets/7/shards/0/points",
        "/api/v1/datasets/7/shards/0/colours",
    ] {
        let (status, body) = c.request("GET", path, None, None);
        assert_eq!(status, 404, "{path}: {body}");
        assert!(body["error"].is_string(), "{path}: {body}");
    }
    let (status, _) = c.request("POST", "/api/v1/datasets/7/cancel", None, None);
    assert_eq!(status, 404);
    // A known dataset, but a shard that has not sealed yet.
    let id = c.create_dataset(&good());
    let (status, _) = c.request(
        "GET",
        &format!("/api/v1/datasets/{id}/shards/0/points"),
        None,
        None,
    );
    assert_eq!(status, 404);
    let (status, body) = c.request("POST", &format!("/api/v1/datasets/{id}/cancel"), None, None);
    assert_eq!((status, body["state"].as_str()), (200, Some("cancelled")));
    assert_eq!(body["progress"]["cancelled"], 10, "{body}");
}

#[test]
fn rest_needs_the_bearer_token_to_mutate_and_reads_can_be_closed() {
    let dir = temp_dir();
    let open_reads = Coordinator::start(&dir.path().join("a"), Some(TOKEN), &[]);
    let body = good().to_string();
    for token in [None, Some("wrong"), Some("api-secre")] {
        let (status, answer) = open_reads.request("POST", "/api/v1/datasets", Some(&body), token);
        assert_eq!(status, 401, "{token:?}: {answer}");
    }
    assert_eq!(
        open_reads.request("GET", "/api/v1/datasets", None, None).1,
        json!([])
    );
    let (status, _) = open_reads.request("POST", "/api/v1/datasets", Some(&body), Some(TOKEN));
    assert_eq!(status, 201);

    let closed = Coordinator::start(&dir.path().join("b"), Some(TOKEN), &["--auth-reads"]);
    for path in ["/api/v1/datasets", "/api/v1/workers", "/metrics"] {
        assert_eq!(closed.request("GET", path, None, None).0, 401, "{path}");
        assert_eq!(
            closed.request("GET", path, None, Some(TOKEN)).0,
            200,
            "{path}"
        );
    }
}

fn register(version: u32, threads: u32) -> RegisterRequest {
    RegisterRequest {
        version: Some(v1::Version { protocol: version }),
        host: "test".into(),
        threads,
    }
}

#[tokio::test]
async fn grpc_needs_the_token_and_the_same_protocol_version() {
    let dir = temp_dir();
    let c = tokio::task::spawn_blocking({
        let path = dir.path().join("data");
        move || Coordinator::start(&path, Some(TOKEN), &[])
    })
    .await
    .unwrap();
    let channel = tonic::transport::Endpoint::from_shared(c.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    for token in [None, Some("wrong")] {
        let mut client = fleet_proto::client(channel.clone(), BearerToken::new(token).unwrap());
        let status = client
            .register(register(PROTOCOL_VERSION, 1))
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::Unauthenticated, "{token:?}");
        let status = client
            .lease(LeaseRequest {
                worker_id: 1,
                max_jobs: 1,
            })
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::Unauthenticated);
    }
    let mut client = fleet_proto::client(channel, BearerToken::new(Some(TOKEN)).unwrap());
    let status = client
        .register(register(PROTOCOL_VERSION + 1, 1))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    assert!(
        status.message().contains("protocol"),
        "{}",
        status.message()
    );
    let status = client
        .register(register(PROTOCOL_VERSION, 0))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    let worker = client
        .register(register(PROTOCOL_VERSION, 2))
        .await
        .unwrap()
        .into_inner();
    assert!(worker.worker_id > 0 && worker.poll_interval_ms > 0);
    let leased = client
        .lease(LeaseRequest {
            worker_id: worker.worker_id,
            max_jobs: 4,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(leased.jobs.is_empty(), "no datasets, no jobs");
    let status = client
        .lease(LeaseRequest {
            worker_id: 999,
            max_jobs: 1,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
}

fn converged(trajectory_id: u64, points: usize) -> v1::TrajectoryResult {
    v1::TrajectoryResult {
        trajectory_id,
        status: v1::SolveStatus::Converged as i32,
        cost: 1.0,
        final_time: 2.0,
        iterations: 5,
        attempts: 1,
        solve_ms: 1.0,
        t: (0..points).map(|j| j as f64 * 0.5).collect(),
        x: vec![0.25; 5 * points],
        u: vec![1.0; 2 * points],
    }
}

#[tokio::test]
async fn attempts_are_capped_results_are_idempotent_and_expiries_are_counted() {
    let dir = temp_dir();
    let c = tokio::task::spawn_blocking({
        let path = dir.path().join("data");
        let args = [
            "--max-attempts",
            "2",
            "--lease-timeout-s",
            "1",
            "--worker-timeout-s",
            "600",
        ];
        move || Coordinator::start(&path, Some(TOKEN), &args)
    })
    .await
    .unwrap();
    let channel = tonic::transport::Endpoint::from_shared(c.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = fleet_proto::client(channel, BearerToken::new(Some(TOKEN)).unwrap());
    let worker_id = client
        .register(register(PROTOCOL_VERSION, 1))
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let lease = |client: &mut fleet_proto::FleetClient| {
        let mut client = client.clone();
        async move {
            client
                .lease(LeaseRequest {
                    worker_id,
                    max_jobs: 1,
                })
                .await
                .unwrap()
                .into_inner()
                .jobs
        }
    };
    let spec = json!({"objective": "qoc", "trajectories": 4, "nodes": 3, "seed": 2, "job_size": 4});
    let doomed = c.create_dataset(&spec);

    // Attempt 1: a failure report. Attempt 2: a lease left to expire under a live worker.
    let job = lease(&mut client).await.remove(0);
    let ack = client
        .report_failure(v1::FailureReport {
            worker_id,
            job_id: job.job_id,
            lease_id: job.lease_id,
            reason: "test".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((ack.job_failed, ack.attempts), (false, 1));
    let again = lease(&mut client).await.remove(0);
    assert_eq!(again.job_id, job.job_id);
    assert_ne!(again.lease_id, job.lease_id, "a new lease gets a new id");
    // The stale lease can no longer report.
    let stale = client
        .report_failure(v1::FailureReport {
            worker_id,
            job_id: job.job_id,
            lease_id: job.lease_id,
            reason: "late".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(stale.code(), Code::FailedPrecondition);
    let c = tokio::task::spawn_blocking(move || {
        system_tests::wait_until(
            std::time::Duration::from_secs(20),
            "the lease to expire",
            || c.progress(doomed)["state"] == "completed",
        );
        c
    })
    .await
    .unwrap();
    let view = c.progress(doomed);
    assert_eq!(view["progress"]["failed"], 4, "{view}");
    let metrics = c.request("GET", "/metrics", None, None).1;
    assert!(
        metrics
            .as_str()
            .unwrap()
            .contains("fleet_lease_expiries_total 1"),
        "{metrics}"
    );
    let shards = c.get(&format!("/api/v1/datasets/{doomed}/shards"));
    let path = c.download(shards[0]["trajectories_url"].as_str().unwrap(), dir.path());
    let (_, batches) = system_tests::read_parquet(&path);
    let status = batches[0].column_by_name("status").unwrap();
    let status = status
        .as_any()
        .downcast_ref::<arrow_array::StringArray>()
        .unwrap();
    assert!(status.iter().all(|s| s == Some("job_failed")));
    // A late result for the failed job changes nothing.
    let late = v1::SubmitRequest {
        worker_id,
        job_id: job.job_id,
        lease_id: again.lease_id,
        results: (0..4).map(|i| converged(i, 5)).collect(),
    };
    assert!(client.submit(late).await.unwrap().into_inner().duplicate);
    assert_eq!(c.progress(doomed)["progress"], view["progress"]);

    // A good submission is stored once; repeating it is a no-op.
    let fine = c.create_dataset(&spec);
    let job = lease(&mut client).await.remove(0);
    let ids: Vec<u64> = job.initial_states.iter().map(|s| s.trajectory_id).collect();
    let submit = v1::SubmitRequest {
        worker_id,
        job_id: job.job_id,
        lease_id: job.lease_id,
        results: ids.iter().map(|&i| converged(i, 5)).collect(),
    };
    assert!(
        !client
            .submit(submit.clone())
            .await
            .unwrap()
            .into_inner()
            .duplicate
    );
    let after = c.progress(fine)["progress"].clone();
    assert_eq!(after["done"], 4, "{after}");
    assert!(client.submit(submit).await.unwrap().into_inner().duplicate);
    assert_eq!(c.progress(fine)["progress"]["done"], 4);
}
