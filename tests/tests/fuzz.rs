//! Property tests: random and malformed dataset specs and gRPC messages never crash the
//! coordinator, and a rejected one writes nothing.

use fleet_proto::v1::{
    self, FailureReport, JobLease, LeaseRequest, RegisterRequest, ReleaseRequest, SubmitRequest,
    TrajectoryResult,
};
use fleet_proto::{FleetClient, PROTOCOL_VERSION};
use proptest::prelude::*;
use serde_json::{Value, json};
use system_tests::{Coordinator, temp_dir};

const TOKEN: &str = "fuzz";

fn json_leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        (0u64..2000).prop_map(Value::from),
        any::<f64>()
            .prop_filter("JSON has no NaN or infinity", |f| f.is_finite())
            .prop_map(Value::from),
        "[a-z]{0,6}".prop_map(Value::from),
        Just(json!("qoc")),
        Just(json!("toc")),
    ]
}

fn json_value() -> impl Strategy<Value = Value> {
    json_leaf().prop_recursive(2, 12, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(Value::from),
            prop::collection::btree_map(
                prop_oneof![
                    Just("x".to_owned()),
                    Just("z".to_owned()),
                    Just("theta".to_owned()),
                    "[a-z]{1,3}"
                ],
                inner,
                0..4
            )
            .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Objects over the spec's own keys (and a stray one), with values of any shape.
fn spec() -> impl Strategy<Value = Value> {
    let keys = prop_oneof![
        Just("problem"),
        Just("objective"),
        Just("trajectories"),
        Just("nodes"),
        Just("seed"),
        Just("bounds"),
        Just("target"),
        Just("shard_size"),
        Just("job_size"),
        Just("colour"),
    ];
    prop::collection::btree_map(keys, json_value(), 0..9)
        .prop_map(|m| Value::Object(m.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()))
}

#[test]
fn random_specs_are_created_or_rejected_cleanly() {
    let dir = temp_dir();
    let mut c = Coordinator::start(
        &dir.path().join("data"),
        Some(TOKEN),
        &["--max-trajectories", "50"],
    );
    let created = std::cell::Cell::new(0);
    proptest!(ProptestConfig::with_cases(200), |(body in spec())| {
        let (status, answer) = c.request("POST", "/api/v1/datasets", Some(&body.to_string()), Some(TOKEN));
        prop_assert!(status == 201 || status == 400, "{body} → {status} {answer}");
        if status == 201 {
            created.set(created.get() + 1);
        } else {
            prop_assert!(answer["field"].is_string(), "{body} → {answer}");
        }
        let listed = c.get("/api/v1/datasets");
        prop_assert_eq!(listed.as_array().map(Vec::len), Some(created.get()), "{} → {}", body, answer);
    });
    assert!(c.process_alive());
}

#[derive(Debug, Clone)]
enum Message {
    Submit {
        job: usize,
        job_offset: u64,
        lease_offset: u64,
        results: Vec<TrajectoryResult>,
    },
    Failure {
        job: usize,
        lease_offset: u64,
    },
    Release {
        job: usize,
        lease_offset: u64,
    },
    Lease {
        worker_offset: u64,
    },
    Register {
        version: u32,
        threads: u32,
        host_len: usize,
    },
}

fn number() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(-1.0),
        Just(0.0),
        Just(1.5),
        any::<f64>()
    ]
}

fn values(points: usize, width: usize) -> impl Strategy<Value = Vec<f64>> {
    let lengths = prop_oneof![
        Just(0),
        Just(points * width),
        Just(points * width + 1),
        Just(points * width - 1)
    ];
    lengths.prop_flat_map(|n| prop::collection::vec(number(), n))
}

/// The fuzzed dataset has K = 3: 5 points per grid.
const POINTS: usize = 5;

fn result() -> impl Strategy<Value = TrajectoryResult> {
    (
        prop_oneof![0u64..20, Just(u64::MAX)],
        -1i32..8,
        number(),
        number(),
        number(),
        values(POINTS, 1),
        values(POINTS, 5),
        values(POINTS, 2),
    )
        .prop_map(
            |(trajectory_id, status, cost, final_time, solve_ms, t, x, u)| TrajectoryResult {
                trajectory_id,
                status,
                cost,
                final_time,
                iterations: 3,
                attempts: 1,
                solve_ms,
                t,
                x,
                u,
            },
        )
}

fn message() -> impl Strategy<Value = Message> {
    // Offsets 0 hit the real ids; anything else is unknown or stale.
    let offset = prop_oneof![Just(0u64), 1u64..3, Just(1 << 40), Just(u64::MAX / 2)];
    prop_oneof![
        (
            0usize..4,
            offset.clone(),
            offset.clone(),
            prop::collection::vec(result(), 0..6)
        )
            .prop_map(|(job, job_offset, lease_offset, results)| Message::Submit {
                job,
                job_offset,
                lease_offset,
                results
            }),
        (0usize..4, 1u64..5).prop_map(|(job, lease_offset)| Message::Failure { job, lease_offset }),
        (0usize..4, 1u64..5).prop_map(|(job, lease_offset)| Message::Release { job, lease_offset }),
        (1u64..1000).prop_map(|worker_offset| Message::Lease { worker_offset }),
        (
            0u32..4,
            prop_oneof![Just(0u32), Just(1), Just(100_000)],
            prop_oneof![Just(0usize), Just(8), Just(300)]
        )
            .prop_map(|(version, threads, host_len)| Message::Register {
                version,
                threads,
                host_len
            }),
    ]
}

#[derive(Clone)]
struct Fixture {
    client: FleetClient,
    worker_id: u64,
    jobs: Vec<v1::Job>,
}

async fn fixture(c: &Coordinator) -> Fixture {
    let mut client = c.fleet_client(Some(TOKEN)).await;
    let worker_id = client
        .register(RegisterRequest {
            version: Some(v1::Version {
                protocol: PROTOCOL_VERSION,
            }),
            host: "fuzz".into(),
            threads: 4,
            instance: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let jobs = system_tests::lease_jobs(&mut client, worker_id, 4).await;
    assert_eq!(jobs.len(), 4);
    Fixture {
        client,
        worker_id,
        jobs,
    }
}

async fn send(f: &mut Fixture, m: Message) -> Result<(), tonic::Status> {
    match m {
        Message::Submit {
            job,
            job_offset,
            lease_offset,
            results,
        } => {
            let job = &f.jobs[job];
            let request = SubmitRequest {
                worker_id: f.worker_id,
                job_id: job.job_id.wrapping_add(job_offset),
                lease_id: job.lease_id.wrapping_add(lease_offset),
                results,
            };
            f.client.submit(request).await.map(drop)
        }
        Message::Failure { job, lease_offset } => {
            let job = &f.jobs[job];
            let report = FailureReport {
                worker_id: f.worker_id,
                job_id: job.job_id,
                lease_id: job.lease_id + lease_offset,
                reason: "fuzz".into(),
            };
            f.client.report_failure(report).await.map(drop)
        }
        Message::Release { job, lease_offset } => {
            let job = &f.jobs[job];
            let lease = JobLease {
                job_id: job.job_id,
                lease_id: job.lease_id + lease_offset,
            };
            let request = ReleaseRequest {
                worker_id: f.worker_id,
                leases: vec![lease],
                leaving: false,
            };
            // A stale hand-back is not an error, but must release nothing.
            let released = f.client.release(request).await?.into_inner().released;
            if released == 0 {
                Err(tonic::Status::failed_precondition("stale"))
            } else {
                Ok(())
            }
        }
        Message::Lease { worker_offset } => {
            let request = LeaseRequest {
                worker_id: f.worker_id + worker_offset,
                max_jobs: 4,
            };
            f.client.lease(request).await.map(drop)
        }
        Message::Register {
            version,
            threads,
            host_len,
        } => {
            let request = RegisterRequest {
                version: (version > 0).then_some(v1::Version { protocol: version }),
                host: "h".repeat(host_len),
                threads,
                instance: String::new(),
            };
            f.client.register(request).await.map(drop)
        }
    }
}

#[test]
fn malformed_and_stale_grpc_messages_are_refused_without_a_trace() {
    let dir = temp_dir();
    let mut c = Coordinator::start(
        &dir.path().join("data"),
        Some(TOKEN),
        &["--worker-timeout-s", "600"],
    );
    let id = c.create_dataset(
        &json!({"objective": "qoc", "trajectories": 16, "nodes": 3, "seed": 5, "job_size": 4}),
    );
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let f = runtime.block_on(fixture(&c));
    // Everything but the clock-driven fields (rates, seconds since the last poll).
    let state = |c: &Coordinator| {
        let mut workers = c.get("/api/v1/workers");
        for w in workers.as_array_mut().unwrap() {
            w.as_object_mut().unwrap().retain(|k, _| {
                ["id", "host", "threads", "state", "trajectories_done"].contains(&k.as_str())
            });
        }
        (c.progress(id)["progress"].clone(), workers)
    };
    proptest!(ProptestConfig::with_cases(300), |(m in message())| {
        let before = state(&c);
        let outcome = runtime.block_on(send(&mut f.clone(), m.clone()));
        if let Err(status) = outcome {
            prop_assert!(status.code() != tonic::Code::Internal && status.code() != tonic::Code::Unknown, "{m:?} → {status:?}");
            prop_assert_eq!(state(&c), before, "rejected {:?} ({:?}) changed state", m, status);
        }
    });
    assert!(c.process_alive());
}
