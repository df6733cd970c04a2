//! Bad input and auth against a real coordinator: every rejection names its field and
//! reason, and nothing is written for it.

use fleet_proto::PROTOCOL_VERSION;
use fleet_proto::v1::{self, LeaseRequest, RegisterRequest};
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
    // Not a number at all: a 400 naming the path parameter.
    for (path, parameter) in [
        ("/api/v1/datasets/abc", "id"),
        ("/api/v1/datasets/7/shards/x/points", "index"),
        ("/api/v1/sweeps/1/cells/y", "cell"),
    ] {
        let (status, body) = c.request("GET", path, None, None);
        assert_eq!(
            (status, body["field"].as_str()),
            (400, Some(parameter)),
            "{path}: {body}"
        );
    }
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
        instance: String::new(),
    }
}

#[tokio::test]
async fn grpc_needs_the_token_and_the_same_protocol_version() {
    let dir = temp_dir();
    let c = Coordinator::start_async(&dir.path().join("data"), Some(TOKEN), &[]).await;
    for token in [None, Some("wrong")] {
        let mut client = c.fleet_client(token).await;
        let status = client
            .register(register(PROTOCOL_VERSION, 4))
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
    let mut client = c.fleet_client(Some(TOKEN)).await;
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

#[tokio::test]
async fn a_leaving_worker_hands_back_all_its_leases_and_must_register_again() {
    let dir = temp_dir();
    let c = Coordinator::start_async(&dir.path().join("data"), Some(TOKEN), &[]).await;
    let mut client = c.fleet_client(Some(TOKEN)).await;
    let worker = |client: &mut fleet_proto::FleetClient| {
        let mut client = client.clone();
        async move {
            client
                .register(register(PROTOCOL_VERSION, 4))
                .await
                .unwrap()
                .into_inner()
                .worker_id
        }
    };
    let leaving = worker(&mut client).await;
    let spec = json!({"objective": "qoc", "trajectories": 4, "nodes": 3, "seed": 2, "job_size": 1});
    c.create_dataset(&spec);
    let jobs = system_tests::lease_jobs(&mut client, leaving, 3).await;
    assert_eq!(jobs.len(), 3);

    // One lease named, two more held: all three go back to the queue.
    let released = client
        .release(v1::ReleaseRequest {
            worker_id: leaving,
            leases: vec![v1::JobLease {
                job_id: jobs[0].job_id,
                lease_id: jobs[0].lease_id,
            }],
            leaving: true,
        })
        .await
        .unwrap()
        .into_inner()
        .released;
    assert_eq!(released, 3);
    let refused = client
        .lease(LeaseRequest {
            worker_id: leaving,
            max_jobs: 1,
        })
        .await
        .unwrap_err();
    assert!(refused.message().contains("register again"), "{refused:?}");

    let next = worker(&mut client).await;
    let jobs = system_tests::lease_jobs(&mut client, next, 4).await;
    assert_eq!(jobs.len(), 4, "every job is back in the queue");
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
    let args = [
        "--max-attempts",
        "2",
        "--lease-timeout-s",
        "1",
        "--worker-timeout-s",
        "600",
    ];
    let c = Coordinator::start_async(&dir.path().join("data"), Some(TOKEN), &args).await;
    let mut client = c.fleet_client(Some(TOKEN)).await;
    let worker_id = client
        .register(register(PROTOCOL_VERSION, 4))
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
    let submit = v1::SubmitRequest {
        worker_id,
        job_id: job.job_id,
        lease_id: job.lease_id,
        results: system_tests::solve_job(&job),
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

/// `(status, headers, JSON body)` of a request with extra headers (the token included).
fn call(
    c: &Coordinator,
    method: &str,
    path: &str,
    body: Option<&str>,
    headers: &[(&str, &str)],
) -> (u16, Vec<(String, String)>, Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let url = format!("{}{path}", c.http);
    let auth = c.token.as_ref().map(|t| format!("Bearer {t}"));
    let mut all: Vec<(&str, &str)> = headers.to_vec();
    if let Some(a) = &auth {
        all.push(("Authorization", a));
    }
    let response = match method {
        "GET" => {
            let mut r = agent.get(&url);
            for (k, v) in &all {
                r = r.header(*k, *v);
            }
            r.call()
        }
        "DELETE" => {
            let mut r = agent.delete(&url);
            for (k, v) in &all {
                r = r.header(*k, *v);
            }
            r.call()
        }
        _ => {
            let mut r = agent.post(&url).header("Content-Type", "application/json");
            for (k, v) in &all {
                r = r.header(*k, *v);
            }
            r.send(body.unwrap_or(""))
        }
    }
    .expect("the coordinator answers");
    let status = response.status().as_u16();
    let headers = response
        .headers()
        .iter()
        .map(|(k, v)| (k.as_str().to_owned(), v.to_str().unwrap_or("").to_owned()))
        .collect();
    let text = response.into_body().read_to_string().unwrap_or_default();
    (
        status,
        headers,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case(name))
        .map(|(_, v)| v.as_str())
}

fn sweep_of(dataset: i64) -> Value {
    json!({"name": "s", "datasets": [dataset], "grid": {"units": [4], "layers": [1], "activations": ["relu"]}})
}

#[test]
fn openapi_documents_every_route_and_each_answers() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let doc = c.get("/api/v1/openapi.json");
    assert!(
        doc["openapi"].as_str().is_some_and(|v| v.starts_with("3.")),
        "{}",
        doc["openapi"]
    );
    let paths = doc["paths"].as_object().expect("paths");
    let mut operations = 0;
    for (path, item) in paths {
        for method in ["get", "post", "put", "delete", "patch"] {
            if item.get(method).is_none() {
                continue;
            }
            operations += 1;
            if path == "/api/v1/events" {
                // A stream that stays open for a minute; the dashboard tests read it.
                continue;
            }
            // Unknown ids: every route must be mounted (no route-level 404 or 405), and no
            // call may create anything.
            let concrete = path
                .replace("{id}", "999")
                .replace("{cell}", "0")
                .replace("{index}", "0")
                .replace("{kind}", "points")
                .replace("{file}", "model.safetensors")
                .replace("{name}", "cartpole");
            let (status, _, body) = call(&c, &method.to_uppercase(), &concrete, Some(""), &[]);
            assert_ne!(status, 405, "{method} {concrete}: {body}");
            assert!(
                !body["error"]
                    .as_str()
                    .is_some_and(|e| e.starts_with("route ")),
                "{method} {concrete} is documented but not mounted: {body}"
            );
        }
    }
    assert!(operations >= 25, "only {operations} operations documented");
    for path in [
        "/api/v1/datasets",
        "/api/v1/datasets/{id}/rerun-failed",
        "/api/v1/datasets/{id}/priority",
        "/api/v1/sweeps/{id}/cells",
        "/api/v1/workers",
        "/api/v1/trainers",
        "/api/v1/openapi.json",
        "/metrics",
    ] {
        assert!(paths.contains_key(path), "{path} is not documented");
    }
    assert_eq!(c.get("/api/v1/datasets"), json!([]), "nothing was created");
}

#[test]
fn errors_share_one_json_shape_even_from_the_router() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let id = c.create_dataset(&good());
    let cases: Vec<(&str, String, u16, Option<&str>)> = vec![
        ("GET", "/api/v1/nowhere".into(), 404, None),
        ("GET", "/nowhere".into(), 404, None),
        ("DELETE", "/api/v1/datasets".into(), 405, None),
        ("GET", format!("/api/v1/datasets/{id}/cancel"), 405, None),
        (
            "GET",
            format!("/api/v1/datasets/{id}/timeline?buckets=many"),
            400,
            Some("buckets"),
        ),
        (
            "GET",
            format!("/api/v1/datasets/{id}/failures?limit=2&offset=-1"),
            400,
            Some("offset"),
        ),
        ("GET", "/api/v1/datasets?limit=0".into(), 400, Some("limit")),
        ("GET", "/api/v1/sweeps?offset=x".into(), 400, Some("offset")),
    ];
    for (method, path, status, field) in cases {
        let (got, headers, body) = call(&c, method, &path, None, &[]);
        assert_eq!(got, status, "{method} {path}: {body}");
        assert!(
            header(&headers, "content-type").is_some_and(|t| t.starts_with("application/json")),
            "{method} {path}: {headers:?}"
        );
        assert!(body["error"].is_string(), "{method} {path}: {body}");
        assert_eq!(body["field"].as_str(), field, "{method} {path}: {body}");
    }
}

/// The registry the workers solve from, over REST: each problem's variables with units and
/// bounds, objectives, boxes and goal, as `worker problems --json` prints them.
#[test]
fn problems_are_listed_with_their_variables_and_found_by_name() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let (status, headers, all) = call(&c, "GET", "/api/v1/problems", None, &[]);
    assert_eq!(status, 200, "{all}");
    assert_eq!(header(&headers, "x-total-count"), Some("4"));
    let names: Vec<&str> = all
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["quadcopter", "cartpole", "planar-quadrotor", "quadrotor3d"]
    );
    let cartpole = c.get("/api/v1/problems/cartpole");
    assert_eq!(cartpole, all[1]);
    assert_eq!(cartpole["controls"][0]["name"], "force");
    assert_eq!(cartpole["controls"][0]["unit"], "N");
    assert_eq!(cartpole["objectives"][0]["time_weight"], 0.95);
    assert_eq!(cartpole["goal"]["kind"], "sampled");
    let drone = c.get("/api/v1/problems/quadrotor3d");
    assert_eq!(drone["states"].as_array().unwrap().len(), 12);
    // The quadcopter's unbounded position: null, as JSON has no infinity.
    assert!(all[0]["states"][0]["lower"].is_null(), "{}", all[0]);
    let (status, body) = c.request("GET", "/api/v1/problems/pendulum", None, None);
    assert_eq!(status, 404, "{body}");
    let error = body["error"].as_str().unwrap();
    assert!(
        error.contains("pendulum") && error.contains("cartpole"),
        "{error}"
    );
    let (status, _, page) = call(&c, "GET", "/api/v1/problems?limit=1&offset=2", None, &[]);
    assert_eq!(
        (status, page[0]["name"].as_str()),
        (200, Some("planar-quadrotor"))
    );
}

#[test]
fn lists_page_with_limit_and_offset() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let ids: Vec<i64> = (0..3)
        .map(|i| c.create_dataset(&with("trajectories", json!(10 + i))))
        .collect();
    // Without parameters: every item, as before paging.
    let (status, headers, all) = call(&c, "GET", "/api/v1/datasets", None, &[]);
    assert_eq!(status, 200);
    assert_eq!(all.as_array().unwrap().len(), 3);
    // Each listed view is that dataset's own (lists are built by grouped queries).
    for (i, (listed, id)) in all.as_array().unwrap().iter().zip(&ids).enumerate() {
        assert_eq!(
            listed,
            &c.get(&format!("/api/v1/datasets/{id}")),
            "{listed}"
        );
        assert_eq!(listed["progress"]["queued"], 10 + i as i64, "{listed}");
    }
    assert_eq!(header(&headers, "x-total-count"), Some("3"));
    assert_eq!(header(&headers, "link"), None);
    let (_, headers, first) = call(&c, "GET", "/api/v1/datasets?limit=2", None, &[]);
    let got: Vec<i64> = first
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["id"].as_i64().unwrap())
        .collect();
    assert_eq!(got, ids[..2]);
    assert_eq!(header(&headers, "x-total-count"), Some("3"));
    assert_eq!(
        header(&headers, "link"),
        Some("</api/v1/datasets?limit=2&offset=2>; rel=\"next\"")
    );
    let (_, headers, rest) = call(&c, "GET", "/api/v1/datasets?limit=2&offset=2", None, &[]);
    assert_eq!(rest.as_array().unwrap().len(), 1);
    assert_eq!(rest[0]["id"], ids[2]);
    assert_eq!(header(&headers, "link"), None);
    let (_, _, past) = call(&c, "GET", "/api/v1/datasets?offset=10", None, &[]);
    assert_eq!(past, json!([]));

    let sweep = c.create_sweep(&json!({"datasets": [ids[0]], "grid": {"units": [4, 8, 16], "layers": [1], "activations": ["relu"]}}));
    let (_, headers, cells) = call(
        &c,
        "GET",
        &format!("/api/v1/sweeps/{sweep}/cells?offset=1&limit=1"),
        None,
        &[],
    );
    assert_eq!(cells.as_array().unwrap().len(), 1);
    assert_eq!(cells[0]["cell"], 1);
    assert_eq!(header(&headers, "x-total-count"), Some("3"));
    let other = c.create_sweep(&sweep_of(ids[1]));
    let (_, _, sweeps) = call(&c, "GET", "/api/v1/sweeps", None, &[]);
    for (listed, (id, cells)) in sweeps
        .as_array()
        .unwrap()
        .iter()
        .zip([(sweep, 3), (other, 1)])
    {
        assert_eq!(listed["id"], id);
        assert_eq!(listed["cells"]["total"], cells, "{listed}");
        assert_eq!(listed, &c.get(&format!("/api/v1/sweeps/{id}")));
    }
    for list in ["/api/v1/sweeps", "/api/v1/workers", "/api/v1/trainers"] {
        let (status, headers, body) = call(&c, "GET", &format!("{list}?limit=1"), None, &[]);
        assert_eq!(status, 200, "{list}: {body}");
        assert!(header(&headers, "x-total-count").is_some(), "{list}");
        for bad in ["limit=1001", "limit=-1", "limit=", "offset=1.5"] {
            let (status, _, body) = call(&c, "GET", &format!("{list}?{bad}"), None, &[]);
            assert_eq!(status, 400, "{list}?{bad}: {body}");
            assert_eq!(body["field"], bad.split('=').next().unwrap(), "{body}");
        }
    }
}

#[test]
fn idempotency_keys_make_creation_retries_safe_across_restarts() {
    let dir = temp_dir();
    let mut c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let body = good().to_string();
    let key = [("Idempotency-Key", "retry-1")];
    let (status, headers, first) = call(&c, "POST", "/api/v1/datasets", Some(&body), &key);
    assert_eq!(status, 201, "{first}");
    assert_eq!(header(&headers, "idempotent-replayed"), None);
    // The same request, even spelt differently (defaults made explicit), is a replay.
    let mut explicit = good();
    explicit["job_size"] = json!(8);
    for again in [body.clone(), explicit.to_string()] {
        let (status, headers, replay) = call(&c, "POST", "/api/v1/datasets", Some(&again), &key);
        assert_eq!(status, 200, "{replay}");
        assert_eq!(replay["id"], first["id"]);
        assert_eq!(header(&headers, "idempotent-replayed"), Some("true"));
    }
    let (status, _, conflict) = call(
        &c,
        "POST",
        "/api/v1/datasets",
        Some(&with("seed", json!(2)).to_string()),
        &key,
    );
    assert_eq!(status, 409, "{conflict}");
    assert_eq!(conflict["field"], "Idempotency-Key");
    let long = "k".repeat(256);
    for bad in [long.as_str(), "two words"] {
        let (status, _, answer) = call(
            &c,
            "POST",
            "/api/v1/datasets",
            Some(&body),
            &[("Idempotency-Key", bad)],
        );
        assert_eq!(status, 400, "{answer}");
        assert_eq!(answer["field"], "Idempotency-Key");
    }
    assert_eq!(c.get("/api/v1/datasets").as_array().unwrap().len(), 1);

    // Sweeps too, and the records survive a restart.
    let sweep = sweep_of(first["id"].as_i64().unwrap()).to_string();
    let sweep_key = [("Idempotency-Key", "sweep-1")];
    let (status, _, s1) = call(&c, "POST", "/api/v1/sweeps", Some(&sweep), &sweep_key);
    assert_eq!(status, 201, "{s1}");
    c.restart();
    let (status, _, replay) = call(&c, "POST", "/api/v1/datasets", Some(&body), &key);
    assert_eq!((status, &replay["id"]), (200, &first["id"]), "{replay}");
    let (status, _, s2) = call(&c, "POST", "/api/v1/sweeps", Some(&sweep), &sweep_key);
    assert_eq!((status, &s2["id"]), (200, &s1["id"]), "{s2}");
    // The same key on the other route is a different key.
    let (status, _, other) = call(&c, "POST", "/api/v1/sweeps", Some(&sweep), &key);
    assert_eq!(status, 201, "{other}");
    assert_eq!(c.get("/api/v1/datasets").as_array().unwrap().len(), 1);
    assert_eq!(c.get("/api/v1/sweeps").as_array().unwrap().len(), 2);
}

#[tokio::test]
async fn priority_orders_the_queue_and_changes_with_validation() {
    let dir = temp_dir();
    let c = Coordinator::start_async(&dir.path().join("data"), Some(TOKEN), &[]).await;
    let spec = json!({"objective": "qoc", "trajectories": 2, "nodes": 3, "seed": 2, "job_size": 1});
    let older = c.create_dataset(&spec);
    let mut urgent = spec.clone();
    urgent["priority"] = json!(5);
    let (status, _, newer) = call(
        &c,
        "POST",
        "/api/v1/datasets",
        Some(&urgent.to_string()),
        &[],
    );
    assert_eq!(status, 201, "{newer}");
    assert_eq!(newer["priority"], 5);
    assert!(newer["spec"].get("priority").is_none(), "{newer}");
    let newer = newer["id"].as_i64().unwrap();
    // Bad priorities are 400 naming the field, and change nothing.
    for bad in [
        json!({"priority": "high"}),
        json!({"priority": 1.5}),
        json!({}),
        json!({"priority": 2, "x": 1}),
        json!({"priority": 10_000_000}),
    ] {
        let (status, _, body) = call(
            &c,
            "POST",
            &format!("/api/v1/datasets/{older}/priority"),
            Some(&bad.to_string()),
            &[],
        );
        assert_eq!(status, 400, "{bad}: {body}");
        assert!(
            body["field"] == "priority" || body["field"] == "x",
            "{bad}: {body}"
        );
    }
    let mut bad_create = spec.clone();
    bad_create["priority"] = json!("soon");
    let (status, _, body) = call(
        &c,
        "POST",
        "/api/v1/datasets",
        Some(&bad_create.to_string()),
        &[],
    );
    assert_eq!(
        (status, body["field"].as_str()),
        (400, Some("priority")),
        "{body}"
    );
    assert_eq!(c.progress(older)["priority"], 0);
    assert_eq!(c.get("/api/v1/datasets").as_array().unwrap().len(), 2);

    let mut client = c.fleet_client(Some(TOKEN)).await;
    let worker_id = client
        .register(register(PROTOCOL_VERSION, 4))
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let mut lease_one = async || {
        client
            .lease(LeaseRequest {
                worker_id,
                max_jobs: 1,
            })
            .await
            .unwrap()
            .into_inner()
            .jobs
            .remove(0)
            .dataset_id as i64
    };
    assert_eq!(
        lease_one().await,
        newer,
        "the later, higher-priority dataset first"
    );
    let (status, _, raised) = call(
        &c,
        "POST",
        &format!("/api/v1/datasets/{older}/priority"),
        Some(r#"{"priority": 9}"#),
        &[],
    );
    assert_eq!((status, &raised["priority"]), (200, &json!(9)), "{raised}");
    assert_eq!(lease_one().await, older, "raised above the other");
    assert_eq!(
        lease_one().await,
        older,
        "oldest job first within the dataset"
    );
    assert_eq!(lease_one().await, newer);
}

#[test]
fn a_worker_solves_the_later_higher_priority_dataset_first() {
    let dir = temp_dir();
    let c = Coordinator::start(
        &dir.path().join("data"),
        Some(TOKEN),
        &system_tests::FAST_TIMINGS,
    );
    let spec =
        json!({"objective": "qoc", "trajectories": 24, "nodes": 8, "seed": 3, "job_size": 4});
    let older = c.create_dataset(&spec);
    let mut urgent = spec.clone();
    urgent["seed"] = json!(4);
    urgent["priority"] = json!(1);
    let (status, _, newer) = call(
        &c,
        "POST",
        "/api/v1/datasets",
        Some(&urgent.to_string()),
        &[],
    );
    assert_eq!(status, 201, "{newer}");
    let newer = newer["id"].as_i64().unwrap();
    let _worker = c.spawn_worker(1);
    system_tests::wait_until(
        std::time::Duration::from_secs(120),
        "both datasets to complete",
        || {
            [older, newer]
                .iter()
                .all(|&id| c.progress(id)["state"] == "completed")
        },
    );
    let (a, b) = (c.progress(older), c.progress(newer));
    assert!(
        b["first_done_at_ms"].as_i64() <= a["first_done_at_ms"].as_i64(),
        "the higher-priority dataset started later: {a} {b}"
    );
    assert!(
        b["finished_at_ms"].as_i64() <= a["finished_at_ms"].as_i64(),
        "the higher-priority dataset finished later: {a} {b}"
    );
}

#[tokio::test]
async fn rerun_failed_reopens_a_sealed_shard_and_reseals_it_whole() {
    let dir = temp_dir();
    let c = Coordinator::start_async(
        &dir.path().join("data"),
        Some(TOKEN),
        &["--max-attempts", "1"],
    )
    .await;
    let mut client = c.fleet_client(Some(TOKEN)).await;
    let worker_id = client
        .register(register(PROTOCOL_VERSION, 4))
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let spec = json!({"objective": "qoc", "trajectories": 4, "nodes": 3, "seed": 2, "job_size": 2});
    let id = c.create_dataset(&spec);
    let (_, _, nothing) = call(
        &c,
        "POST",
        &format!("/api/v1/datasets/{id}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(nothing["requeued_jobs"], 0, "{nothing}");
    let jobs = system_tests::lease_jobs(&mut client, worker_id, 2).await;
    assert_eq!(jobs.len(), 2);
    let mut submitted = std::collections::BTreeMap::new();
    let mut submit = |job: &v1::Job| {
        let results = system_tests::solve_job(job);
        for r in &results {
            submitted.insert(r.trajectory_id as i64, r.x.clone());
        }
        v1::SubmitRequest {
            worker_id,
            job_id: job.job_id,
            lease_id: job.lease_id,
            results,
        }
    };
    client.submit(submit(&jobs[0])).await.unwrap();
    let ack = client
        .report_failure(v1::FailureReport {
            worker_id,
            job_id: jobs[1].job_id,
            lease_id: jobs[1].lease_id,
            reason: "test".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(ack.job_failed);
    let c = tokio::task::spawn_blocking(move || {
        system_tests::wait_until(
            std::time::Duration::from_secs(20),
            "the shard to seal",
            || c.progress(id)["state"] == "completed",
        );
        c
    })
    .await
    .unwrap();
    assert_eq!(c.progress(id)["progress"]["failed"], 2);

    let (status, _, rerun) = call(
        &c,
        "POST",
        &format!("/api/v1/datasets/{id}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(status, 200, "{rerun}");
    assert_eq!(
        rerun,
        json!({"requeued_jobs": 1, "requeued_trajectories": 2, "reopened_shards": 1})
    );
    let view = c.progress(id);
    assert_eq!(view["state"], "running", "{view}");
    assert_eq!(
        (
            view["progress"]["failed"].as_i64(),
            view["progress"]["queued"].as_i64(),
            view["progress"]["shards_sealed"].as_i64()
        ),
        (Some(0), Some(2), Some(0)),
        "{view}"
    );
    assert_eq!(
        c.get(&format!("/api/v1/datasets/{id}/shards")),
        json!([]),
        "a reopened shard is not served"
    );

    let again = system_tests::lease_jobs(&mut client, worker_id, 2).await;
    assert_eq!(again.len(), 1);
    assert_eq!(again[0].job_id, jobs[1].job_id);
    client.submit(submit(&again[0])).await.unwrap();
    let c = tokio::task::spawn_blocking(move || {
        system_tests::wait_until(
            std::time::Duration::from_secs(20),
            "the shard to seal again",
            || c.progress(id)["state"] == "completed",
        );
        c
    })
    .await
    .unwrap();
    let view = c.progress(id);
    assert_eq!(
        (
            view["progress"]["done"].as_i64(),
            view["progress"]["failed"].as_i64()
        ),
        (Some(4), Some(0)),
        "{view}"
    );
    let shards = c.get(&format!("/api/v1/datasets/{id}/shards"));
    let path = c.download(shards[0]["points_url"].as_str().unwrap(), dir.path());
    let (_, batches) = system_tests::read_parquet(&path);
    let column = |name: &str| -> Vec<f64> {
        batches
            .iter()
            .flat_map(|b| {
                b.column_by_name(name)
                    .unwrap()
                    .as_any()
                    .downcast_ref::<arrow_array::Float64Array>()
                    .unwrap()
                    .values()
                    .to_vec()
            })
            .collect()
    };
    let trajectory: Vec<i64> = batches
        .iter()
        .flat_map(|b| {
            b.column_by_name("trajectory_id")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::Int64Array>()
                .unwrap()
                .values()
                .to_vec()
        })
        .collect();
    assert_eq!(
        trajectory,
        [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3]
    );
    // Every grid, the rebuilt ones of the first job included, is the one submitted.
    let x = column("x");
    for (row, &t) in trajectory.iter().enumerate() {
        let point = row % 5;
        assert_eq!(x[row], submitted[&t][5 * point], "row {row}");
    }

    // A sweep that trains on the dataset freezes it; a cancelled dataset never reruns.
    let sweep = c.create_sweep(&sweep_of(id));
    let (_, _, sweep_rerun) = call(
        &c,
        "POST",
        &format!("/api/v1/sweeps/{sweep}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(sweep_rerun["requeued_jobs"], 0, "{sweep_rerun}");
    let other = c.create_dataset(&good());
    c.request(
        "POST",
        &format!("/api/v1/datasets/{other}/cancel"),
        None,
        Some(TOKEN),
    );
    let (status, _, body) = call(
        &c,
        "POST",
        &format!("/api/v1/datasets/{other}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(status, 409, "{body}");
    let (status, _, _) = call(&c, "POST", "/api/v1/datasets/999/rerun-failed", None, &[]);
    assert_eq!(status, 404);
    c.request(
        "POST",
        &format!("/api/v1/sweeps/{sweep}/cancel"),
        None,
        Some(TOKEN),
    );
    let (status, _, body) = call(
        &c,
        "POST",
        &format!("/api/v1/sweeps/{sweep}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(status, 409, "{body}");
}

#[test]
fn cancelling_a_dataset_cancels_the_cells_waiting_for_it_and_their_sweep_completes() {
    let dir = temp_dir();
    let c = Coordinator::start(&dir.path().join("data"), Some(TOKEN), &[]);
    let waiting = c.create_dataset(&good());
    let sweep = c.create_sweep(&sweep_of(waiting));
    assert_eq!(
        c.get(&format!("/api/v1/sweeps/{sweep}"))["cells"]["queued"],
        1
    );

    let (status, body) = c.request(
        "POST",
        &format!("/api/v1/datasets/{waiting}/cancel"),
        None,
        Some(TOKEN),
    );
    assert_eq!(status, 200, "{body}");
    let view = c.get(&format!("/api/v1/sweeps/{sweep}"));
    assert_eq!(view["state"], "completed", "{view}");
    assert_eq!(
        (
            view["cells"]["cancelled"].as_i64(),
            view["cells"]["queued"].as_i64()
        ),
        (Some(1), Some(0)),
        "{view}"
    );
    // Nothing of it can run again.
    let (status, _, rerun) = call(
        &c,
        "POST",
        &format!("/api/v1/sweeps/{sweep}/rerun-failed"),
        None,
        &[],
    );
    assert_eq!(
        (status, rerun["requeued_jobs"].as_i64()),
        (200, Some(0)),
        "{rerun}"
    );
}
