//! `/api/v1/workers` and `/api/v1/trainers`: who is (or was) in the fleet and how fast
//! they go.

use super::{AppState, Page};
use crate::Result;
use crate::db::now_ms;
use crate::error::ErrorBody;
use crate::training_queue::TrainerView;
use axum::extract::{OriginalUri, State};
use axum::response::Response;
use serde::Serialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list))
}

pub fn trainers_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(trainers))
}

/// Trainers that registered, by id, a page at a time.
#[utoipa::path(
    get,
    path = "/",
    tag = "fleet",
    params(Page),
    responses(
        (status = 200, description = "One page of trainers", body = [TrainerView], headers(
            ("x-total-count" = i64, description = "Trainers in all"),
            ("link" = String, description = "`<...>; rel=\"next\"`: the next page, when there is one"),
        )),
        (status = 400, description = "A bad `limit` or `offset`", body = ErrorBody),
    )
)]
async fn trainers(
    State(c): State<AppState>,
    page: Page,
    OriginalUri(uri): OriginalUri,
) -> Result<Response> {
    // Trainers are few; the list is cut here rather than in SQL.
    let all = crate::training_queue::trainers(&c).await?;
    let total = all.len() as i64;
    Ok(page.respond(&uri, total, page.slice(all)))
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
struct WorkerView {
    id: i64,
    host: String,
    threads: i64,
    state: String,
    seconds_since_last_poll: f64,
    trajectories_done: i64,
    /// Over the last minute.
    trajectories_per_second: f64,
    /// Submissions refused because a result failed validation against its job.
    bad_results: i64,
}

const RATE_WINDOW_MS: i64 = 60_000;

/// Solver workers that registered, by id, a page at a time.
#[utoipa::path(
    get,
    path = "/",
    tag = "fleet",
    params(Page),
    responses(
        (status = 200, description = "One page of workers", body = [WorkerView], headers(
            ("x-total-count" = i64, description = "Workers in all"),
            ("link" = String, description = "`<...>; rel=\"next\"`: the next page, when there is one"),
        )),
        (status = 400, description = "A bad `limit` or `offset`", body = ErrorBody),
    )
)]
async fn list(
    State(c): State<AppState>,
    page: Page,
    OriginalUri(uri): OriginalUri,
) -> Result<Response> {
    let now = now_ms();
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM workers")
        .fetch_one(&c.db.read)
        .await?;
    type Row = (i64, String, i64, String, i64, i64, i64, i64);
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT w.id, w.host, w.threads, w.state, w.last_poll_at, w.trajectories_done, \
         (SELECT COUNT(*) FROM results r WHERE r.worker_id = w.id AND r.done_at > ?), w.bad_results \
         FROM workers w ORDER BY w.id LIMIT ? OFFSET ?",
    )
    .bind(now - RATE_WINDOW_MS)
    .bind(page.limit)
    .bind(page.offset)
    .fetch_all(&c.db.read)
    .await?;
    let views: Vec<WorkerView> = rows
        .into_iter()
        .map(
            |(id, host, threads, state, last_poll, done, recent, bad_results)| WorkerView {
                id,
                host,
                threads,
                state,
                seconds_since_last_poll: (now - last_poll).max(0) as f64 / 1000.0,
                trajectories_done: done,
                trajectories_per_second: recent as f64 * 1000.0 / RATE_WINDOW_MS as f64,
                bad_results,
            },
        )
        .collect();
    Ok(page.respond(&uri, total, views))
}
