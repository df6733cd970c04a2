//! `/api/v1/workers` and `/api/v1/trainers`: who is (or was) in the fleet and how fast
//! they go.

use super::{AppState, Page};
use crate::Result;
use crate::error::ErrorBody;
use crate::solver_queue::{self, WorkerView};
use crate::training_queue::TrainerView;
use axum::extract::{OriginalUri, State};
use axum::response::Response;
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
    let (total, views) = solver_queue::workers_page(&c, page.limit, page.offset).await?;
    Ok(page.respond(&uri, total, views))
}
