//! Shards in the contract's schema (docs/CONTRACTS.md), written with the parquet crate, holding
//! closed-loop quadcopter trajectories: a smooth saturated feedback law flown through the
//! paper's dynamics from initial states drawn over Table 3, so the pairs have the ranges, the
//! clustering near the target and the saturation of real optimal-control data, with a known
//! state→control map for the network to learn.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray};
use parquet::arrow::ArrowWriter;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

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
    let file = File::create(path).unwrap();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), None).unwrap();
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
