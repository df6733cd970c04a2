//! A foreign worker written from `proto/fleet.proto` alone: it sends each kind of wrong
//! result and each stale or foreign submission, and the coordinator refuses every one, keeps
//! the job leased, counts the bad results, and seals only valid trajectories.

use fleet_proto::PROTOCOL_VERSION;
use fleet_proto::v1::{self, LeaseRequest, RegisterRequest, SubmitRequest, TrajectoryResult};
use serde_json::json;
use system_tests::{Coordinator, read_parquet, solve_job, temp_dir};
use tonic::Code;
use worker::dynamics::NX;

const TOKEN: &str = "trust";
const NODES: usize = 5;
const POINTS: usize = 2 * NODES - 1;

async fn register(client: &mut fleet_proto::FleetClient, host: &str, threads: u32) -> u64 {
    client
        .register(RegisterRequest {
            version: Some(v1::Version {
                protocol: PROTOCOL_VERSION,
            }),
            host: host.into(),
            threads,
            instance: String::new(),
        })
        .await
        .expect("registered")
        .into_inner()
        .worker_id
}

/// Releases one lease of the worker; returns how many leases that released.
async fn hand_back(client: &mut fleet_proto::FleetClient, worker_id: u64, job: &v1::Job) -> u32 {
    client
        .release(v1::ReleaseRequest {
            worker_id,
            leases: vec![v1::JobLease {
                job_id: job.job_id,
                lease_id: job.lease_id,
            }],
            leaving: false,
        })
        .await
        .expect("the release is answered")
        .into_inner()
        .released
}

fn submission(worker_id: u64, job: &v1::Job, results: Vec<TrajectoryResult>) -> SubmitRequest {
    SubmitRequest {
        worker_id,
        job_id: job.job_id,
        lease_id: job.lease_id,
        results,
    }
}

/// Each kind of wrong "converged" result, made from a genuine solution of the job (`good`)
/// and one of another initial state (`other`), with the check that must refuse it.
fn wrong_results(
    good: &TrajectoryResult,
    other: &TrajectoryResult,
) -> Vec<(&'static str, &'static str, TrajectoryResult)> {
    let with = |f: &dyn Fn(&mut TrajectoryResult)| {
        let mut r = good.clone();
        f(&mut r);
        r
    };
    let last = NX * (POINTS - 1);
    vec![
        (
            "another x0's solution",
            "initial_state",
            TrajectoryResult {
                trajectory_id: good.trajectory_id,
                ..other.clone()
            },
        ),
        ("x(0) off by 0.5", "initial_state", with(&|r| r.x[0] += 0.5)),
        ("x(T) 1 m off", "final_state", with(&|r| r.x[last] += 1.0)),
        ("thrust 20 N", "bounds", with(&|r| r.u[2] = 20.0)),
        ("thrust -3 N", "bounds", with(&|r| r.u[2] = -3.0)),
        ("ω = 100 rad/s", "bounds", with(&|r| r.u[3] = 100.0)),
        ("θ = 2 rad", "bounds", with(&|r| r.x[NX + 4] = 2.0)),
        ("T = 1e6", "time_grid", with(&|r| r.final_time = 1e6)),
        (
            "T = 1e6 on a grid to match",
            "final_time",
            with(&|r| {
                r.final_time = 1e6;
                r.t = (0..POINTS)
                    .map(|j| 1e6 * j as f64 / (POINTS - 1) as f64)
                    .collect();
            }),
        ),
        (
            "thrust shifted by 0.5 N",
            "defects",
            with(&|r| r.u.iter_mut().step_by(2).for_each(|f| *f += 0.5)),
        ),
        ("cost -1", "cost", with(&|r| r.cost = -1.0)),
        ("cost 1e9", "cost", with(&|r| r.cost = 1e9)),
    ]
}

#[tokio::test]
async fn a_foreign_worker_cannot_store_wrong_results_or_submit_for_leases_it_does_not_hold() {
    let dir = temp_dir();
    let c = Coordinator::start_async(
        &dir.path().join("data"),
        Some(TOKEN),
        &["--worker-timeout-s", "600"],
    )
    .await;
    let mut client = c.fleet_client(Some(TOKEN)).await;
    let id = c.create_dataset(&json!({
        "objective": "qoc", "trajectories": 4, "nodes": NODES, "seed": 11, "job_size": 1
    }));
    let a = register(&mut client, "foreign-a", 4).await;
    let b = register(&mut client, "foreign-b", 4).await;
    let jobs = system_tests::lease_jobs(&mut client, a, 4).await;
    assert_eq!(jobs.len(), 4);
    let solved: Vec<TrajectoryResult> = jobs.iter().map(|j| solve_job(j).remove(0)).collect();
    assert!(
        solved
            .iter()
            .all(|r| r.status == v1::SolveStatus::Converged as i32),
        "the genuine solutions converge"
    );

    // Every wrong result is refused, names the trajectory and the check, and the job stays
    // leased to the worker that sent it.
    let wrong = wrong_results(&solved[0], &solved[1]);
    for (what, check, result) in &wrong {
        let status = client
            .submit(submission(a, &jobs[0], vec![result.clone()]))
            .await
            .expect_err(what);
        assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
        let message = status.message();
        let trajectory = format!("trajectory {}", solved[0].trajectory_id);
        assert!(
            message.contains(&trajectory) && message.contains(&format!("{check} check")),
            "{what}: {message}"
        );
    }
    let progress = c.progress(id)["progress"].clone();
    assert_eq!(
        (progress["leased"].as_i64(), progress["done"].as_i64()),
        (Some(4), Some(0)),
        "{progress}"
    );
    let workers = c.get("/api/v1/workers");
    let bad = |w: &serde_json::Value, id: u64| {
        w.as_array()
            .unwrap()
            .iter()
            .find(|w| w["id"] == id)
            .map(|w| w["bad_results"].clone())
    };
    assert_eq!(bad(&workers, a), Some(json!(wrong.len())), "{workers}");
    assert_eq!(bad(&workers, b), Some(json!(0)), "{workers}");
    let metrics = c.request("GET", "/metrics", None, None).1;
    let metrics = metrics.as_str().unwrap();
    assert!(
        metrics.contains(&format!("fleet_bad_results_total {}", wrong.len()))
            && metrics.contains(&format!(
                "fleet_worker_bad_results_total{{worker=\"{a}\"}} {}",
                wrong.len()
            )),
        "{metrics}"
    );

    // Stale and foreign submissions of a genuine result: a made-up lease, another worker's
    // job, an unknown worker, a job nobody leased (ids are sequential, so easy to guess).
    let genuine = |job: usize| vec![solved[job].clone()];
    let made_up = SubmitRequest {
        lease_id: jobs[0].lease_id + 7,
        ..submission(a, &jobs[0], genuine(0))
    };
    let others = submission(b, &jobs[0], genuine(0));
    let stranger = submission(999, &jobs[0], genuine(0));
    let other_dataset = c.create_dataset(&json!({
        "objective": "qoc", "trajectories": 12, "nodes": NODES, "seed": 12, "job_size": 1
    }));
    let never_leased = SubmitRequest {
        worker_id: a,
        job_id: jobs[3].job_id + 1,
        lease_id: 1,
        results: genuine(0),
    };
    for (what, request) in [
        ("a made-up lease", made_up),
        ("another worker's job", others),
        ("an unknown worker", stranger),
        ("a job nobody leased", never_leased),
    ] {
        let status = client.submit(request).await.expect_err(what);
        assert_eq!(
            status.code(),
            Code::FailedPrecondition,
            "{what}: {status:?}"
        );
    }

    // A late result of a lease handed back is taken while nobody leased the job since, once.
    assert_eq!(hand_back(&mut client, a, &jobs[2]).await, 1);
    let late = submission(a, &jobs[2], genuine(2));
    assert!(
        !client
            .submit(late.clone())
            .await
            .unwrap()
            .into_inner()
            .duplicate
    );
    assert!(client.submit(late).await.unwrap().into_inner().duplicate);
    // Once someone else leased it, the old lease is refused and the new holder's is taken.
    assert_eq!(hand_back(&mut client, a, &jobs[3]).await, 1);
    let taken = system_tests::lease_jobs(&mut client, b, 1).await;
    assert_eq!(
        taken[0].job_id, jobs[3].job_id,
        "the released job is first in line"
    );
    let status = client
        .submit(submission(a, &jobs[3], genuine(3)))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    client
        .submit(submission(b, &taken[0], genuine(3)))
        .await
        .unwrap();

    // A non-converged result is stored with a NaN cost, whatever it says.
    let not_converged = TrajectoryResult {
        status: v1::SolveStatus::IterationLimit as i32,
        cost: 123.0,
        t: Vec::new(),
        x: Vec::new(),
        u: Vec::new(),
        ..solved[1].clone()
    };
    client
        .submit(submission(a, &jobs[1], vec![not_converged]))
        .await
        .unwrap();
    client
        .submit(submission(a, &jobs[0], genuine(0)))
        .await
        .unwrap();

    // A worker gets at most one lease per registered thread and one more, however it asks.
    let greedy = register(&mut client, "greedy", 1).await;
    let mut greedy_jobs = 0;
    for _ in 0..3 {
        greedy_jobs += client
            .lease(LeaseRequest {
                worker_id: greedy,
                max_jobs: 1_000_000,
            })
            .await
            .unwrap()
            .into_inner()
            .jobs
            .len();
    }
    assert_eq!(greedy_jobs, 2);
    assert_eq!(c.progress(other_dataset)["progress"]["leased"], 2);

    // A failure reason longer than the cap is refused, naming the field.
    let status = client
        .report_failure(v1::FailureReport {
            worker_id: b,
            job_id: taken[0].job_id,
            lease_id: taken[0].lease_id,
            reason: "x".repeat(fleet_proto::MAX_REASON_BYTES + 1),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("reason"), "{status:?}");

    let c = tokio::task::spawn_blocking(move || {
        system_tests::wait_until(
            std::time::Duration::from_secs(30),
            "the dataset to seal",
            || c.progress(id)["state"] == "completed",
        );
        c
    })
    .await
    .unwrap();
    assert_eq!(system_tests::verify_dataset(&c, id, 11, 4, NODES), 3);
    assert_sealed_grids_are_solutions(&c, id, dir.path());
}

/// Every grid in the dataset's sealed points files passes the validation against its x0, and
/// the non-converged trajectory's cost is NaN.
fn assert_sealed_grids_are_solutions(c: &Coordinator, id: i64, dir: &std::path::Path) {
    use arrow_array::{Float64Array, Int64Array, StringArray};
    let space = worker::state_space::StateSpace::paper();
    let x0 = space.sample(11, 4);
    let shards = c.get(&format!("/api/v1/datasets/{id}/shards"));
    let f64s = |batch: &arrow_array::RecordBatch, name: &str| -> Vec<f64> {
        batch
            .column_by_name(name)
            .unwrap()
            .as_any()
            .downcast_ref::<Float64Array>()
            .unwrap()
            .values()
            .to_vec()
    };
    let (mut grids, mut not_converged) = (0, 0);
    for shard in shards.as_array().unwrap() {
        let path = c.download(shard["points_url"].as_str().unwrap(), dir);
        let (_, batches) = read_parquet(&path);
        for batch in &batches {
            let ids = batch
                .column_by_name("trajectory_id")
                .unwrap()
                .as_any()
                .downcast_ref::<Int64Array>()
                .unwrap()
                .values()
                .to_vec();
            let t = f64s(batch, "t");
            let columns: Vec<Vec<f64>> = ["x", "vx", "z", "vz", "theta", "thrust", "pitch_rate"]
                .iter()
                .map(|n| f64s(batch, n))
                .collect();
            for start in (0..batch.num_rows()).step_by(POINTS) {
                let rows = start..start + POINTS;
                let x: Vec<f64> = rows
                    .clone()
                    .flat_map(|j| (0..5).map(move |k| (j, k)))
                    .map(|(j, k)| columns[k][j])
                    .collect();
                let u: Vec<f64> = rows
                    .clone()
                    .flat_map(|j| [columns[5][j], columns[6][j]])
                    .collect();
                let t = &t[rows];
                let quadcopter = worker::problem::by_name("quadcopter").unwrap();
                let job = worker::validation::Job {
                    problem: quadcopter,
                    objective: quadcopter.spec().objective("qoc").unwrap(),
                    nodes: NODES,
                    x0: &x0[ids[start] as usize],
                    goal: &[0.0; NX],
                };
                let claim = worker::validation::Claim {
                    t,
                    x: &x,
                    u: &u,
                    final_time: t[POINTS - 1],
                    cost: None,
                };
                worker::validation::check(&job, &claim, &Default::default())
                    .unwrap_or_else(|e| panic!("sealed trajectory {}: {e}", ids[start]));
                grids += 1;
            }
        }
        let path = c.download(shard["trajectories_url"].as_str().unwrap(), dir);
        let (_, batches) = read_parquet(&path);
        for batch in &batches {
            let status = batch
                .column_by_name("status")
                .unwrap()
                .as_any()
                .downcast_ref::<StringArray>()
                .unwrap();
            for (status, cost) in status.iter().zip(f64s(batch, "cost")) {
                if status != Some("converged") {
                    assert!(cost.is_nan(), "{status:?}: cost {cost}");
                    not_converged += 1;
                }
            }
        }
    }
    assert_eq!((grids, not_converged), (3, 1));
}
