//! Shards in the contract's schema (docs/CONTRACTS.md), written with the parquet crate, holding
//! closed-loop quadcopter trajectories: a smooth saturated feedback law flown through the
//! paper's dynamics from initial states drawn over Table 3, so the pairs have the ranges, the
//! clustering near the target and the saturation of real optimal-control data, with a known
//! state→control map for the network to learn; and, for a problem whose goals are sampled,
//! cart-pole shards with goal columns and the `problem`/`objective`/`nodes` metadata.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use trainer::dataset::Expected;

/// The quadcopter's QOC datasets, which the shards of [`write_dataset`] (without metadata,
/// as stored before problems were data) are read as.
pub fn quadcopter() -> Expected {
    Expected::new("quadcopter", Some("qoc"))
}

pub const POINTS: usize = 59;
const MASS: f64 = 0.38905;
const G: f64 = 9.81;
const BETA: f64 = 0.5;
const THRUST_MAX: f64 = 9.1;
const OMEGA_MAX: f64 = 35.0;
const THETA_MAX: f64 = std::f64::consts::FRAC_PI_4;

#[derive(Clone, Debug)]
pub struct Trajectory {
    pub id: i64,
    pub status: &'static str,
    /// t, x, vx, z, vz, theta, thrust, pitch_rate
    pub points: Vec<[f64; 8]>,
}

pub fn control(s: &[f64; 5]) -> [f64; 2] {
    let [x, vx, z, vz, theta] = *s;
    let ax = -0.8 * x - 1.6 * vx + BETA * vx / MASS;
    let az = -0.8 * z - 1.6 * vz + BETA * vz / MASS + G;
    let thrust = (MASS * (ax * ax + az * az).sqrt()).clamp(0.0, THRUST_MAX);
    let theta_ref = ax.atan2(az.max(0.5)).clamp(-THETA_MAX, THETA_MAX);
    let omega = OMEGA_MAX * (0.25 * (theta_ref - theta)).tanh();
    [thrust, omega]
}

fn derivative(s: &[f64; 5], u: &[f64; 2]) -> [f64; 5] {
    let [_, vx, _, vz, theta] = *s;
    [
        vx,
        u[0] * theta.sin() / MASS - BETA * vx / MASS,
        vz,
        u[0] * theta.cos() / MASS - G - BETA * vz / MASS,
        u[1],
    ]
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
}

/// `count` trajectories with ids `first_id..`; every `failed_every`-th one is marked
/// `iteration_limit` and has no points, as the coordinator writes failures.
pub fn trajectories(
    first_id: i64,
    count: usize,
    failed_every: usize,
    seed: u64,
) -> Vec<Trajectory> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|i| {
            let mut s = [
                uniform(&mut rng, -10.0, 10.0),
                uniform(&mut rng, -5.0, 5.0),
                uniform(&mut rng, -10.0, 10.0),
                uniform(&mut rng, -5.0, 5.0),
                uniform(&mut rng, -THETA_MAX, THETA_MAX),
            ];
            let id = first_id + i as i64;
            if failed_every > 0 && i % failed_every == failed_every - 1 {
                return Trajectory {
                    id,
                    status: "iteration_limit",
                    points: Vec::new(),
                };
            }
            let dt = 0.1;
            let mut points = Vec::with_capacity(POINTS);
            for k in 0..POINTS {
                let u = control(&s);
                points.push([k as f64 * dt, s[0], s[1], s[2], s[3], s[4], u[0], u[1]]);
                // Euler substeps with the control held, as a sampled-data controller flies.
                for _ in 0..10 {
                    let d = derivative(&s, &u);
                    for (v, dv) in s.iter_mut().zip(d) {
                        *v += dv * dt / 10.0;
                    }
                }
            }
            Trajectory {
                id,
                status: "converged",
                points,
            }
        })
        .collect()
}

fn f64s(values: impl Iterator<Item = f64>) -> ArrayRef {
    Arc::new(Float64Array::from_iter_values(values))
}

pub fn points_batch(trajectories: &[Trajectory]) -> RecordBatch {
    let rows: Vec<(i64, i32, &[f64; 8])> = trajectories
        .iter()
        .flat_map(|t| {
            t.points
                .iter()
                .enumerate()
                .map(move |(k, p)| (t.id, k as i32, p))
        })
        .collect();
    let mut columns: Vec<(&str, ArrayRef)> = vec![
        (
            "trajectory_id",
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.0))),
        ),
        (
            "point",
            Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.1))),
        ),
    ];
    for (c, name) in ["t", "x", "vx", "z", "vz", "theta", "thrust", "pitch_rate"]
        .into_iter()
        .enumerate()
    {
        columns.push((name, f64s(rows.iter().map(|r| r.2[c]))));
    }
    RecordBatch::try_from_iter(columns).unwrap()
}

pub fn trajectories_batch(trajectories: &[Trajectory]) -> RecordBatch {
    let converged = |t: &Trajectory| t.status == "converged";
    let first = |t: &Trajectory, c: usize| t.points.first().map_or(0.0, |p| p[c]);
    let mut columns: Vec<(&str, ArrayRef)> = vec![(
        "trajectory_id",
        Arc::new(Int64Array::from_iter_values(
            trajectories.iter().map(|t| t.id),
        )),
    )];
    for (c, name) in ["x0_x", "x0_vx", "x0_z", "x0_vz", "x0_theta"]
        .into_iter()
        .enumerate()
    {
        columns.push((name, f64s(trajectories.iter().map(|t| first(t, c + 1)))));
    }
    columns.push((
        "status",
        Arc::new(StringArray::from_iter_values(
            trajectories.iter().map(|t| t.status),
        )),
    ));
    columns.push((
        "cost",
        f64s(
            trajectories
                .iter()
                .map(|t| if converged(t) { 30.0 } else { f64::NAN }),
        ),
    ));
    columns.push(("final_time", f64s(trajectories.iter().map(|_| 5.8))));
    columns.push((
        "iterations",
        Arc::new(Int32Array::from_iter_values(
            trajectories.iter().map(|_| 12),
        )),
    ));
    columns.push((
        "attempts",
        Arc::new(Int32Array::from_iter_values(trajectories.iter().map(|_| 1))),
    ));
    columns.push(("solve_ms", f64s(trajectories.iter().map(|_| 40.0))));
    RecordBatch::try_from_iter(columns).unwrap()
}

pub fn write_batch(path: &Path, batch: &RecordBatch) {
    write_batch_with(path, batch, &[]);
}

/// [`write_batch`] with key-value metadata (`problem`, `objective`, `nodes`).
pub fn write_batch_with(path: &Path, batch: &RecordBatch, metadata: &[(&str, &str)]) {
    let file = File::create(path).unwrap();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), None).unwrap();
    for (key, value) in metadata {
        writer.append_key_value_metadata(KeyValue::new(key.to_string(), value.to_string()));
    }
    writer.write(batch).unwrap();
    writer.close().unwrap();
}

pub fn write_shard(dir: &Path, index: usize, trajectories: &[Trajectory]) {
    write_batch(
        &dir.join(format!("shard-{index:05}.points.parquet")),
        &points_batch(trajectories),
    );
    write_batch(
        &dir.join(format!("shard-{index:05}.trajectories.parquet")),
        &trajectories_batch(trajectories),
    );
}

/// `count` trajectories spread over `shards` shard pairs.
pub fn write_dataset(
    dir: &Path,
    count: usize,
    shards: usize,
    failed_every: usize,
    seed: u64,
) -> Vec<Trajectory> {
    let all = trajectories(0, count, failed_every, seed);
    for (index, chunk) in all.chunks(count.div_ceil(shards)).enumerate() {
        write_shard(dir, index, chunk);
    }
    all
}

/// The cart-pole's state and goal columns (the shard contract: a problem with sampled goals
/// carries `goal_<state>` in both tables).
pub const CARTPOLE_STATES: [&str; 4] = ["x", "x_dot", "theta", "theta_dot"];

/// One cart-pole trajectory: per point t, the 4 states, the force; and its goal.
#[derive(Clone, Debug)]
pub struct GoalTrajectory {
    pub id: i64,
    pub goal: [f64; 4],
    /// t, x, x_dot, theta, theta_dot, force
    pub points: Vec<[f64; 6]>,
}

/// `count` cart-pole trajectories from the problem's own tasks (its start and goal boxes):
/// a saturated feedback towards the goal flown through the problem's dynamics, so the pairs
/// hold a known (state, goal) → force map.
pub fn cartpole_trajectories(count: usize, seed: u64) -> Vec<GoalTrajectory> {
    let problem = worker::problem::by_name("cartpole").unwrap();
    let tasks = problem.spec().sample_tasks(seed, count);
    let points = 41;
    let dt = 0.05;
    tasks
        .iter()
        .enumerate()
        .map(|(i, task)| {
            let goal: [f64; 4] = task.goal.clone().try_into().unwrap();
            let mut s = task.x0.clone();
            let mut rows = Vec::with_capacity(points);
            for k in 0..points {
                let e: Vec<f64> = s.iter().zip(&goal).map(|(x, g)| x - g).collect();
                let force =
                    (-2.0 * e[0] - 3.0 * e[1] + 8.0 * e[2].sin() + 1.5 * e[3]).clamp(-10.0, 10.0);
                rows.push([k as f64 * dt, s[0], s[1], s[2], s[3], force]);
                for _ in 0..10 {
                    let mut d = [0.0; 4];
                    problem.dynamics(&s, &[force], &mut d);
                    for (v, dv) in s.iter_mut().zip(d) {
                        *v += dv * dt / 10.0;
                    }
                }
            }
            GoalTrajectory {
                id: i as i64,
                goal,
                points: rows,
            }
        })
        .collect()
}

/// Writes `trajectories` as one cart-pole shard pair with `metadata` on both files.
pub fn write_cartpole_shard(
    dir: &Path,
    trajectories: &[GoalTrajectory],
    metadata: &[(&str, &str)],
) {
    let rows: Vec<(i64, i32, &[f64; 6], &[f64; 4])> = trajectories
        .iter()
        .flat_map(|t| {
            t.points
                .iter()
                .enumerate()
                .map(move |(k, p)| (t.id, k as i32, p, &t.goal))
        })
        .collect();
    let mut columns: Vec<(String, ArrayRef)> = vec![
        (
            "trajectory_id".into(),
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.0))),
        ),
        (
            "point".into(),
            Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.1))),
        ),
    ];
    let names = ["t", "x", "x_dot", "theta", "theta_dot", "force"];
    for (c, name) in names.into_iter().enumerate() {
        columns.push((name.into(), f64s(rows.iter().map(|r| r.2[c]))));
    }
    for (c, name) in CARTPOLE_STATES.into_iter().enumerate() {
        columns.push((format!("goal_{name}"), f64s(rows.iter().map(|r| r.3[c]))));
    }
    write_batch_with(
        &dir.join("shard-00000.points.parquet"),
        &RecordBatch::try_from_iter(columns).unwrap(),
        metadata,
    );

    let mut columns: Vec<(String, ArrayRef)> = vec![(
        "trajectory_id".into(),
        Arc::new(Int64Array::from_iter_values(
            trajectories.iter().map(|t| t.id),
        )),
    )];
    for (c, name) in CARTPOLE_STATES.into_iter().enumerate() {
        let x0 = trajectories.iter().map(|t| t.points[0][c + 1]);
        columns.push((format!("x0_{name}"), f64s(x0)));
    }
    for (c, name) in CARTPOLE_STATES.into_iter().enumerate() {
        columns.push((
            format!("goal_{name}"),
            f64s(trajectories.iter().map(|t| t.goal[c])),
        ));
    }
    let n = trajectories.len();
    let final_time = trajectories.iter().map(|t| t.points[t.points.len() - 1][0]);
    columns.extend([
        (
            "status".to_string(),
            Arc::new(StringArray::from_iter_values((0..n).map(|_| "converged"))) as ArrayRef,
        ),
        ("cost".into(), f64s((0..n).map(|_| 3.0))),
        ("final_time".into(), f64s(final_time)),
        (
            "iterations".into(),
            Arc::new(Int32Array::from_iter_values((0..n).map(|_| 12))),
        ),
        (
            "attempts".into(),
            Arc::new(Int32Array::from_iter_values((0..n).map(|_| 1))),
        ),
        ("solve_ms".into(), f64s((0..n).map(|_| 40.0))),
    ]);
    write_batch_with(
        &dir.join("shard-00000.trajectories.parquet"),
        &RecordBatch::try_from_iter(columns).unwrap(),
        metadata,
    );
}

/// The metadata the generation side writes on a cart-pole shard.
pub const CARTPOLE_METADATA: [(&str, &str); 3] = [
    ("problem", "cartpole"),
    ("objective", "energy-time"),
    ("nodes", "36"),
];
