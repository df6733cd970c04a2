//! `/api/v1/workers` and `/api/v1/trainers`: who is (or was) in the fleet and how fast
//! they go.

use super::AppState;
use crate::Result;
use crate::db::now_ms;
use axum::Json;
use axum::Router;
use axum::extract::State;
use axum::response::IntoResponse;
use axum::routing::get;
use serde::Serialize;

pub fn router() -> Router<AppState> {
    Router::new().route("/", get(list))
}

pub fn trainers_router() -> Router<AppState> {
    Router::new().route("/", get(trainers))
}

async fn trainers(State(c): State<AppState>) -> Result<impl IntoResponse> {
    Ok(Json(crate::training_queue::trainers(&c).await?))
}

#[derive(Debug, Serialize)]
struct WorkerView {
    id: i64,
    host: String,
    threads: i64,
    state: String,
    seconds_since_last_poll: f64,
    trajectories_done: i64,
    /// Over the last minute.
    trajectories_per_second: f64,
}

const RATE_WINDOW_MS: i64 = 60_000;

async fn list(State(c): State<AppState>) -> Result<impl IntoResponse> {
    let now = now_ms();
    let rows: Vec<(i64, String, i64, String, i64, i64, i64)> = sqlx::query_as(
        "SELECT w.id, w.host, w.threads, w.state, w.last_poll_at, w.trajectories_done, \
         (SELECT COUNT(*) FROM results r WHERE r.worker_id = w.id AND r.done_at > ?) \
         FROM workers w ORDER BY w.id",
    )
    .bind(now - RATE_WINDOW_MS)
    .fetch_all(&c.db.read)
    .await?;
    let views: Vec<WorkerView> = rows
        .into_iter()
        .map(
            |(id, host, threads, state, last_poll, done, recent)| WorkerView {
                id,
                host,
                threads,
                state,
                seconds_since_last_poll: (now - last_poll).max(0) as f64 / 1000.0,
                trajectories_done: done,
                trajectories_per_second: recent as f64 * 1000.0 / RATE_WINDOW_MS as f64,
            },
        )
        .collect();
    Ok(Json(views))
}
