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
    family(
        "fleet_trajectories_total",
        "counter",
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
    family(
        "fleet_shards_sealed_total",
        "counter",
        "Shards sealed into Parquet.",
        &[("", sealed)],
    );
    Ok(out)
}
