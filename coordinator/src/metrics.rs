//! `GET /metrics` in the Prometheus text exposition format, computed from the database at
//! scrape time so it survives restarts.

use crate::{Coordinator, Result};
use std::fmt::Write;

pub async fn render(c: &Coordinator) -> Result<String> {
    let db = &c.db.read;
    let jobs: Vec<(String, i64)> =
        sqlx::query_as("SELECT state, COUNT(*) FROM jobs GROUP BY state")
            .fetch_all(db)
            .await?;
    let (converged, failed): (i64, i64) = sqlx::query_as(
        "SELECT COALESCE(SUM(converged), 0), COALESCE(SUM(failed), 0) FROM datasets",
    )
    .fetch_one(db)
    .await?;
    let expiries: i64 =
        sqlx::query_scalar("SELECT value FROM counters WHERE name = 'lease_expiries'")
            .fetch_one(db)
            .await?;
    let alive: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM workers WHERE state = 'alive'")
        .fetch_one(db)
        .await?;
    let sealed: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shards WHERE sealed_at IS NOT NULL")
        .fetch_one(db)
        .await?;
    // Workers are never deleted, so the sums only grow. Only workers that sent any are
    // listed, which keeps the series few.
    let bad: Vec<(i64, i64)> =
        sqlx::query_as("SELECT id, bad_results FROM workers WHERE bad_results > 0 ORDER BY id")
            .fetch_all(db)
            .await?;

    let mut out = String::new();
    let mut family = |name: &str, kind: &str, help: &str, samples: &[(&str, i64)]| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for (labels, value) in samples {
            let _ = writeln!(out, "{name}{labels} {value}");
        }
    };
    let states = ["queued", "leased", "done", "failed", "cancelled"];
    let labels: Vec<String> = states
        .iter()
        .map(|s| format!("{{state=\"{s}\"}}"))
        .collect();
    let depth: Vec<(&str, i64)> = states
        .iter()
        .zip(&labels)
        .map(|(s, l)| {
            (
                l.as_str(),
                jobs.iter().find(|(k, _)| k == s).map_or(0, |(_, n)| *n),
            )
        })
        .collect();
    family("fleet_jobs", "gauge", "Jobs by queue state.", &depth);
    // Gauges, not counters: a rerun of failed jobs drops their records (and reopens their
    // shards), so these go down then.
    family(
        "fleet_trajectories",
        "gauge",
        "Trajectories recorded, by outcome (failed: not converged or job failed).",
        &[
            ("{outcome=\"done\"}", converged),
            ("{outcome=\"failed\"}", failed),
        ],
    );
    family(
        "fleet_lease_expiries_total",
        "counter",
        "Leases that expired under a live worker.",
        &[("", expiries)],
    );
    family(
        "fleet_workers_alive",
        "gauge",
        "Workers polling within the worker timeout.",
        &[("", alive)],
    );
    let bad_total: i64 = bad.iter().map(|(_, n)| n).sum();
    family(
        "fleet_bad_results_total",
        "counter",
        "Submissions refused because a result failed validation against its job.",
        &[("", bad_total)],
    );
    let bad_labels: Vec<(String, i64)> = bad
        .iter()
        .map(|(id, n)| (format!("{{worker=\"{id}\"}}"), *n))
        .collect();
    let bad_samples: Vec<(&str, i64)> = bad_labels.iter().map(|(l, n)| (l.as_str(), *n)).collect();
    family(
        "fleet_worker_bad_results_total",
        "counter",
        "Submissions refused because a result failed validation, by worker id.",
        &bad_samples,
    );
    let storage = c.storage.view();
    let bytes = |b: u64| i64::try_from(b).unwrap_or(i64::MAX);
    family(
        "fleet_storage_free_bytes",
        "gauge",
        "Free bytes in the data directory, at the last look.",
        &[("", bytes(storage.free_bytes))],
    );
    family(
        "fleet_storage_reserve_bytes",
        "gauge",
        "Free bytes below which results are refused (--reserve-mb).",
        &[("", bytes(storage.reserve_bytes))],
    );
    family(
        "fleet_storage_short",
        "gauge",
        "1 while results are refused for want of space in the data directory.",
        &[("", i64::from(storage.short))],
    );
    family(
        "fleet_results_refused_storage_total",
        "counter",
        "Submissions refused for want of space since the coordinator started (workers retry them).",
        &[("", bytes(storage.results_refused))],
    );
    family(
        "fleet_shards_sealed",
        "gauge",
        "Shards sealed into Parquet.",
        &[("", sealed)],
    );
    Ok(out)
}
