//! What the solver recorded for one dataset, read back for people: its progress over time,
//! the distribution of solve times, the trajectories that failed, and a few converged
//! trajectories from the sealed shards. The routes are `api::dataset_views`.

use crate::store::now_ms;
use crate::{Coordinator, Error, Result, shard};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct TimelinePoint {
    /// End of the bucket, unix ms.
    pub t_ms: i64,
    /// Cumulative counts at `t_ms`.
    pub done: i64,
    pub failed: i64,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Timeline {
    pub start_ms: i64,
    pub bucket_ms: i64,
    pub points: Vec<TimelinePoint>,
}

#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Bin {
    pub lo_ms: f64,
    pub hi_ms: f64,
    pub converged: u64,
    pub failed: u64,
}

#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Histogram {
    /// Trajectories with a solve time (jobs that ran out of attempts have none).
    pub count: usize,
    pub converged: usize,
    pub failed: usize,
    pub mean_ms: Option<f64>,
    pub median_ms: Option<f64>,
    pub p90_ms: Option<f64>,
    pub max_ms: Option<f64>,
    /// Equal-width bins from the fastest solve to the 99th percentile; slower solves are
    /// counted in the last bin, and `overflow` says how many of them there are.
    pub bins: Vec<Bin>,
    pub overflow: u64,
}

fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    Some(sorted[i])
}

/// `times` are (solve_ms, converged).
fn build_histogram(mut times: Vec<(f64, bool)>, bins: usize) -> Histogram {
    times.retain(|(t, _)| t.is_finite());
    let mut sorted: Vec<f64> = times.iter().map(|(t, _)| *t).collect();
    sorted.sort_by(f64::total_cmp);
    let converged = times.iter().filter(|(_, ok)| *ok).count();
    let mut h = Histogram {
        count: times.len(),
        converged,
        failed: times.len() - converged,
        mean_ms: (!sorted.is_empty()).then(|| sorted.iter().sum::<f64>() / sorted.len() as f64),
        median_ms: quantile(&sorted, 0.5),
        p90_ms: quantile(&sorted, 0.9),
        max_ms: sorted.last().copied(),
        bins: Vec::new(),
        overflow: 0,
    };
    let (Some(lo), Some(hi)) = (sorted.first().copied(), quantile(&sorted, 0.99)) else {
        return h;
    };
    let width = if hi > lo {
        (hi - lo) / bins as f64
    } else {
        1.0
    };
    let n = if hi > lo { bins } else { 1 };
    h.bins = (0..n)
        .map(|i| Bin {
            lo_ms: lo + i as f64 * width,
            hi_ms: lo + (i + 1) as f64 * width,
            converged: 0,
            failed: 0,
        })
        .collect();
    for (t, ok) in times {
        if t > hi {
            h.overflow += 1;
        }
        let i = (((t - lo) / width) as usize).min(n - 1);
        if ok {
            h.bins[i].converged += 1;
        } else {
            h.bins[i].failed += 1;
        }
    }
    h
}

#[derive(Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Failure {
    pub trajectory_id: i64,
    pub status: String,
    pub iterations: i64,
    pub attempts: i64,
    pub solve_ms: Option<f64>,
    pub done_at_ms: i64,
    /// The trajectory's initial state, in the problem's state order.
    #[sqlx(skip)]
    pub x0: Vec<f64>,
    /// Its goal where the problem's goals are sampled (else the dataset's target holds).
    #[sqlx(skip)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal: Option<Vec<f64>>,
    #[serde(skip)]
    #[schema(ignore)]
    pub task_x0: Vec<u8>,
    #[serde(skip)]
    #[schema(ignore)]
    pub task_goal: Option<Vec<u8>>,
}

#[derive(Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct RetryingJob {
    pub job_id: i64,
    pub state: String,
    pub first_trajectory: i64,
    pub trajectories: i64,
    pub attempts: i64,
    pub last_error: Option<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Failures {
    /// Non-converged trajectories in all.
    pub total: i64,
    pub by_status: BTreeMap<String, i64>,
    /// Ordered by trajectory id; `limit` / `offset` page through `total`.
    pub items: Vec<Failure>,
    /// Jobs still queued or leased after a failed attempt.
    pub retrying_jobs: Vec<RetryingJob>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Sample {
    pub trajectory_id: i64,
    pub cost: Option<f64>,
    pub final_time: Option<f64>,
    pub t: Vec<f64>,
    /// Per grid point, the states in the order of `Samples::states`.
    pub x: Vec<Vec<f64>>,
    /// Per grid point, the controls in the order of `Samples::controls`.
    pub u: Vec<Vec<f64>>,
    /// The trajectory's goal where the problem's goals are sampled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal: Option<Vec<f64>>,
}

/// A state or control of the dataset's problem, for labelling plots.
#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Axis {
    pub name: String,
    pub unit: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Samples {
    pub dataset_id: i64,
    pub problem: String,
    pub objective: String,
    pub states: Vec<Axis>,
    pub controls: Vec<Axis>,
    /// The fixed target; `null` where each trajectory has its own goal.
    pub target: Option<Vec<f64>>,
    /// Converged trajectories in sealed shards, from which the sample is drawn.
    pub available: usize,
    pub trajectories: Vec<Sample>,
}

/// `n` items spread evenly over `0..len` (all of them if there are fewer).
fn spread(len: usize, n: usize) -> Vec<usize> {
    if len <= n {
        return (0..len).collect();
    }
    (0..n).map(|i| i * len / n + len / (2 * n)).collect()
}

/// One trajectory's grid: t, x and u per point, and its goal where goals are sampled.
#[derive(Default)]
struct Grid {
    t: Vec<f64>,
    x: Vec<Vec<f64>>,
    u: Vec<Vec<f64>>,
    goal: Option<Vec<f64>>,
}

/// Reads the grids of `wanted` trajectory ids from one sealed points file of `layout`.
fn read_points(
    path: &std::path::Path,
    layout: &shard::Layout,
    wanted: &[i64],
) -> Result<HashMap<i64, Grid>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)?.build()?;
    let mut grids: HashMap<i64, Grid> = HashMap::new();
    for batch in reader {
        let batch = batch?;
        let column = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| Error::Internal(format!("{}: no column {name}", path.display())))
        };
        let ids = column("trajectory_id")?.as_primitive::<Int64Type>().clone();
        let f64s =
            |name: &str| -> Result<_> { Ok(column(name)?.as_primitive::<Float64Type>().clone()) };
        let t = f64s("t")?;
        let xs = layout
            .states
            .iter()
            .map(|n| f64s(n))
            .collect::<Result<Vec<_>>>()?;
        let us = layout
            .controls
            .iter()
            .map(|n| f64s(n))
            .collect::<Result<Vec<_>>>()?;
        let goals = layout
            .goal_columns()
            .iter()
            .map(|n| f64s(n))
            .collect::<Result<Vec<_>>>()?;
        for row in 0..batch.num_rows() {
            let id = ids.value(row);
            if !wanted.contains(&id) {
                continue;
            }
            let grid = grids.entry(id).or_default();
            grid.t.push(t.value(row));
            grid.x.push(xs.iter().map(|c| c.value(row)).collect());
            grid.u.push(us.iter().map(|c| c.value(row)).collect());
            if layout.sampled {
                grid.goal = Some(goals.iter().map(|c| c.value(row)).collect());
            }
        }
    }
    Ok(grids)
}

/// Cumulative converged and failed counts in `buckets` equal spans from creation to
/// completion (or now).
pub async fn timeline(c: &Coordinator, id: i64, buckets: i64) -> Result<Timeline> {
    let (start, finished): (i64, Option<i64>) =
        sqlx::query_as("SELECT created_at, finished_at FROM datasets WHERE id = ?")
            .bind(id)
            .fetch_one(&c.db.read)
            .await?;
    let end = finished.unwrap_or_else(now_ms).max(start + 1);
    let bucket_ms = ((end - start + buckets - 1) / buckets).max(1);
    let rows: Vec<(i64, i64, i64)> = sqlx::query_as(
        "SELECT MIN(MAX((done_at - ?) / ?, 0), ? - 1) AS b, SUM(status = 'converged'), SUM(status <> 'converged') \
         FROM results WHERE dataset_id = ? GROUP BY b ORDER BY b",
    )
    .bind(start)
    .bind(bucket_ms)
    .bind(buckets)
    .bind(id)
    .fetch_all(&c.db.read)
    .await?;
    let per_bucket: HashMap<i64, (i64, i64)> =
        rows.into_iter().map(|(b, d, f)| (b, (d, f))).collect();
    let (mut done, mut failed) = (0, 0);
    let points = (0..buckets)
        .map(|b| {
            let (d, f) = per_bucket.get(&b).copied().unwrap_or_default();
            done += d;
            failed += f;
            TimelinePoint {
                t_ms: (start + (b + 1) * bucket_ms).min(end),
                done,
                failed,
            }
        })
        .collect();
    Ok(Timeline {
        start_ms: start,
        bucket_ms,
        points,
    })
}

/// Solve times of the recorded trajectories in `bins` bins.
pub async fn histogram(c: &Coordinator, id: i64, bins: usize) -> Result<Histogram> {
    let rows: Vec<(f64, bool)> = sqlx::query_as(
        "SELECT solve_ms, status = 'converged' FROM results WHERE dataset_id = ? AND solve_ms IS NOT NULL",
    )
    .bind(id)
    .fetch_all(&c.db.read)
    .await?;
    Ok(build_histogram(rows, bins))
}

/// Non-converged trajectories (a page of them), counts per status, and jobs waiting for
/// another attempt.
pub async fn failures(c: &Coordinator, id: i64, limit: i64, offset: i64) -> Result<Failures> {
    let counts: Vec<(String, i64)> = sqlx::query_as(
        "SELECT status, COUNT(*) FROM results WHERE dataset_id = ? AND status <> 'converged' \
         GROUP BY status ORDER BY status",
    )
    .bind(id)
    .fetch_all(&c.db.read)
    .await?;
    let mut items: Vec<Failure> = sqlx::query_as(
        "SELECT r.trajectory_id, r.status, r.iterations, r.attempts, r.solve_ms, r.done_at AS done_at_ms, \
         i.x0 AS task_x0, i.goal AS task_goal FROM results r JOIN tasks i \
         ON i.dataset_id = r.dataset_id AND i.id = r.trajectory_id \
         WHERE r.dataset_id = ? AND r.status <> 'converged' ORDER BY r.trajectory_id LIMIT ? OFFSET ?",
    )
    .bind(id)
    .bind(limit)
    .bind(offset)
    .fetch_all(&c.db.read)
    .await?;
    for f in &mut items {
        let task =
            crate::store::StoredTask::decode(f.trajectory_id, &f.task_x0, f.task_goal.as_deref())?;
        (f.x0, f.goal) = (task.x0, task.goal);
    }
    let retrying_jobs: Vec<RetryingJob> = sqlx::query_as(
        "SELECT id AS job_id, state, first_trajectory, trajectories, attempts, last_error FROM jobs \
         WHERE dataset_id = ? AND attempts > 0 AND state IN ('queued', 'leased') ORDER BY id LIMIT 100",
    )
    .bind(id)
    .fetch_all(&c.db.read)
    .await?;
    Ok(Failures {
        total: counts.iter().map(|(_, n)| n).sum(),
        by_status: counts.into_iter().collect(),
        items,
        retrying_jobs,
    })
}

/// `n` converged trajectories spread over the sealed shards, read back from their Parquet
/// files.
pub async fn samples(c: &Coordinator, id: i64, n: usize) -> Result<Samples> {
    let spec = c.spec(id).await?;
    let sealed = shard::list(c, id).await?;
    let converged: Vec<(i64, Option<f64>, Option<f64>)> = sqlx::query_as(
        "SELECT trajectory_id, cost, final_time FROM results WHERE dataset_id = ? AND status = 'converged' \
         ORDER BY trajectory_id",
    )
    .bind(id)
    .fetch_all(&c.db.read)
    .await?;
    let shard_of = |t: i64| {
        sealed
            .iter()
            .find(|s| s.first_trajectory <= t && t < s.first_trajectory + s.trajectories)
    };
    let available: Vec<_> = converged
        .into_iter()
        .filter(|(t, ..)| shard_of(*t).is_some())
        .collect();
    let picked: Vec<_> = spread(available.len(), n)
        .into_iter()
        .map(|i| available[i])
        .collect();
    let mut by_shard: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
    for (t, ..) in &picked {
        let s = shard_of(*t).expect("filtered above");
        by_shard.entry(s.index).or_default().push(*t);
    }
    let mut files = Vec::new();
    for (index, ids) in by_shard {
        files.push((shard::sealed_file(c, id, index, "points").await?, ids));
    }
    let problem = spec.problem()?;
    let layout = shard::Layout::new(problem, &spec.objective, spec.nodes as usize);
    let mut grids = tokio::task::spawn_blocking(move || {
        let mut all = HashMap::new();
        for (path, ids) in files {
            all.extend(read_points(&path, &layout, &ids)?);
        }
        Ok::<_, Error>(all)
    })
    .await
    .map_err(|e| Error::Internal(format!("reading shards: {e}")))??;
    let trajectories = picked
        .into_iter()
        .filter_map(|(trajectory_id, cost, final_time)| {
            let Grid { t, x, u, goal } = grids.remove(&trajectory_id)?;
            Some(Sample {
                trajectory_id,
                cost,
                final_time,
                t,
                x,
                u,
                goal,
            })
        })
        .collect();
    let axes = |vars: &[worker::problem::Variable]| {
        vars.iter()
            .map(|v| Axis {
                name: v.name.to_owned(),
                unit: v.unit.to_owned(),
            })
            .collect()
    };
    Ok(Samples {
        dataset_id: id,
        problem: spec.problem.clone(),
        objective: spec.objective.clone(),
        states: axes(&problem.spec().states),
        controls: axes(&problem.spec().controls),
        target: spec.target()?,
        available: available.len(),
        trajectories,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_counts_every_solve_once() {
        let times: Vec<(f64, bool)> = (0..100)
            .map(|i| (i as f64, i % 10 != 0))
            .chain([(1e6, false), (f64::NAN, false)])
            .collect();
        let h = build_histogram(times, 10);
        assert_eq!((h.count, h.converged, h.failed), (101, 90, 11));
        let binned: u64 = h.bins.iter().map(|b| b.converged + b.failed).sum();
        assert_eq!(binned, 101);
        assert_eq!(h.overflow, 1);
        assert_eq!(h.bins.len(), 10);
        assert_eq!(h.bins[0].lo_ms, 0.0);
        assert_eq!(h.max_ms, Some(1e6));
    }

    #[test]
    fn histogram_of_nothing_or_one_value() {
        let empty = build_histogram(Vec::new(), 30);
        assert!(empty.bins.is_empty() && empty.median_ms.is_none());
        let one = build_histogram(vec![(5.0, true), (5.0, true)], 30);
        assert_eq!(one.bins.len(), 1);
        assert_eq!(one.bins[0].converged, 2);
    }

    #[test]
    fn spread_is_even_and_in_range() {
        assert_eq!(spread(3, 8), vec![0, 1, 2]);
        assert_eq!(spread(100, 4), vec![12, 37, 62, 87]);
        assert!(spread(9, 8).iter().all(|&i| i < 9));
    }
}
