//! `/api/v1/sweeps`: create, list, inspect, cancel, rerun failed jobs, change priority; the
//! cells with their epoch histories, and the trained models.

use super::datasets::id;
use super::{AppState, Page};
use crate::aggregation::{self, RoundView};
use crate::error::ErrorBody;
use crate::idempotency::{self, Claim};
use crate::lifecycle::{self, Cancellable, Rerun};
use crate::spec::{Body, SweepRequest};
use crate::sweep::{self, CellDetail, CellView, SweepView};
use crate::{Error, Result};
use axum::Json;
use axum::body::Bytes;
use axum::extract::{OriginalUri, Path, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create, list))
        .routes(routes!(show))
        .routes(routes!(cancel))
        .routes(routes!(rerun_failed))
        .routes(routes!(set_priority))
        .routes(routes!(cells))
        .routes(routes!(rounds))
        .routes(routes!(cell))
        .routes(routes!(model))
}

/// Creates a sweep: one cell per dataset and grid point, each a queued training job.
///
/// With an `Idempotency-Key`, a retry of the same request returns the sweep the first one
/// created (200) and creates nothing; the key with a different request is a 409.
#[utoipa::path(
    post,
    path = "/",
    tag = "sweeps",
    params(("Idempotency-Key" = Option<String>, Header, description = "1..=255 visible ASCII characters; makes retrying the request safe")),
    request_body(content = SweepRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = SweepView),
        (status = 200, description = "A retry with the same Idempotency-Key: the sweep it created", body = SweepView),
        (status = 400, description = "Bad request; `field` names the first bad field", body = ErrorBody),
        (status = 409, description = "The Idempotency-Key was used for a different request", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn create(State(c): State<AppState>, headers: HeaderMap, body: Bytes) -> Result<Response> {
    let key = super::idempotency_key(&headers)?;
    let body = SweepRequest::parse(&body, &c.config.max_trajectories)?;
    let mut fresh = match idempotency::claim(&c.db.write, "sweeps", key, body.canonical()?).await? {
        Claim::Replayed(id) => return Ok(super::creation(true, sweep::view(&c.db, id).await?)),
        Claim::Fresh(fresh) => fresh,
    };
    let Body { spec, priority } = body;
    let id = sweep::create_in(&mut fresh.tx, &spec, priority).await?;
    fresh.commit(id).await?;
    tracing::info!(id, cells = spec.cells().len(), priority, "sweep created");
    Ok(super::creation(false, sweep::view(&c.db, id).await?))
}

/// Lists sweeps, oldest first, a page at a time.
#[utoipa::path(
    get,
    path = "/",
    tag = "sweeps",
    params(Page),
    responses(
        (status = 200, description = "One page of sweeps", body = [SweepView], headers(
            ("x-total-count" = i64, description = "Sweeps in all"),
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
    let (total, items) = sweep::list_page(&c.db, page.limit, page.offset).await?;
    Ok(page.respond(&uri, total, items))
}

/// One sweep with its cell counts and best cells.
#[utoipa::path(
    get,
    path = "/{id}",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "The sweep", body = SweepView),
        (status = 404, description = "No such sweep", body = ErrorBody),
    )
)]
async fn show(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(sweep::view(&c.db, id(&raw, "sweep")?).await?))
}

/// Stops handing out the sweep's jobs; trained cells and their models stay.
#[utoipa::path(
    post,
    path = "/{id}/cancel",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "The cancelled sweep (cancelling twice is fine)", body = SweepView),
        (status = 404, description = "No such sweep", body = ErrorBody),
        (status = 409, description = "The sweep is already completed", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn cancel(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    let id = id(&raw, "sweep")?;
    lifecycle::cancel(&c.db, Cancellable::Sweep, id).await?;
    Ok(Json(sweep::view(&c.db, id).await?))
}

/// Re-queues the training and evaluation jobs that ran out of attempts, with a fresh
/// attempt budget; a completed sweep runs again until they finish.
#[utoipa::path(
    post,
    path = "/{id}/rerun-failed",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "What was re-queued (`requeued_jobs`; zero when nothing had failed)", body = Rerun),
        (status = 404, description = "No such sweep", body = ErrorBody),
        (status = 409, description = "The sweep was cancelled", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn rerun_failed(
    State(c): State<AppState>,
    Path(raw): Path<String>,
) -> Result<impl IntoResponse> {
    let id = id(&raw, "sweep")?;
    Ok(Json(lifecycle::rerun_sweep(&c.db, id).await?))
}

/// Changes the sweep's training-queue priority.
#[utoipa::path(
    post,
    path = "/{id}/priority",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    request_body(content = super::PriorityRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "The sweep at its new priority", body = SweepView),
        (status = 400, description = "A bad body; `field` is `priority` or `body`", body = ErrorBody),
        (status = 404, description = "No such sweep", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn set_priority(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    body: Bytes,
) -> Result<impl IntoResponse> {
    let id = id(&raw, "sweep")?;
    let priority = super::parse_priority_request(&body)?;
    lifecycle::set_priority(&c.db, Cancellable::Sweep, id, priority).await?;
    Ok(Json(sweep::view(&c.db, id).await?))
}

/// The rounds of an on-policy aggregation sweep so far: each round's dataset (its parent,
/// solves, converged), the training of its cell and the evaluation after it. Empty for a
/// plain sweep.
#[utoipa::path(
    get,
    path = "/{id}/rounds",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "The rounds, in order", body = [RoundView]),
        (status = 404, description = "No such sweep", body = ErrorBody),
    ),
)]
async fn rounds(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    let id = id(&raw, "sweep")?;
    Ok(Json(aggregation::rounds(&c.db, id).await?))
}

/// The sweep's cells by index, a page at a time.
#[utoipa::path(
    get,
    path = "/{id}/cells",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id"), Page),
    responses(
        (status = 200, description = "One page of cells", body = [CellView], headers(
            ("x-total-count" = i64, description = "Cells in all"),
            ("link" = String, description = "`<...>; rel=\"next\"`: the next page, when there is one"),
        )),
        (status = 400, description = "A bad `limit` or `offset`", body = ErrorBody),
        (status = 404, description = "No such sweep", body = ErrorBody),
    )
)]
async fn cells(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    page: Page,
    OriginalUri(uri): OriginalUri,
) -> Result<Response> {
    let sweep_id = id(&raw, "sweep")?;
    let (total, items) = sweep::cells_page(&c.db, sweep_id, page.limit, page.offset).await?;
    Ok(page.respond(&uri, total, items))
}

/// One cell with its epoch history, learning-rate finder curve and evaluation.
#[utoipa::path(
    get,
    path = "/{id}/cells/{cell}",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id"), ("cell" = i64, Path, description = "Cell index")),
    responses(
        (status = 200, description = "The cell", body = CellDetail),
        (status = 404, description = "No such sweep or cell", body = ErrorBody),
    )
)]
async fn cell(
    State(c): State<AppState>,
    Path((raw_id, raw_cell)): Path<(String, String)>,
) -> Result<impl IntoResponse> {
    let (sweep_id, cell) = (id(&raw_id, "sweep")?, id(&raw_cell, "cell")?);
    sweep::view(&c.db, sweep_id).await?;
    Ok(Json(sweep::cell(&c.db, sweep_id, cell).await?))
}

/// Downloads a file of a trained cell's model export.
#[utoipa::path(
    get,
    path = "/{id}/cells/{cell}/model/{file}",
    tag = "sweeps",
    params(
        ("id" = i64, Path, description = "Sweep id"),
        ("cell" = i64, Path, description = "Cell index"),
        ("file" = String, Path, description = "A file of the export, as listed in the cell's `model_urls`"),
    ),
    responses(
        (status = 200, description = "The file (JSON or safetensors)", content_type = "application/octet-stream"),
        (status = 404, description = "No such sweep, cell or file", body = ErrorBody),
    )
)]
async fn model(
    State(c): State<AppState>,
    Path((raw_id, raw_cell, file)): Path<(String, String, String)>,
) -> Result<impl IntoResponse> {
    let (sweep_id, cell) = (id(&raw_id, "sweep")?, id(&raw_cell, "cell")?);
    sweep::view(&c.db, sweep_id).await?;
    let path = sweep::model_file(&c.db, &c.config.data_dir, sweep_id, cell, &file).await?;
    let content_type = if file.ends_with(".json") {
        "application/json"
    } else {
        "application/octet-stream"
    };
    super::file_response(&path, content_type)
        .await
        .map_err(|e| match e {
            Error::Io { .. } => {
                Error::NotFound(format!("{file} of cell {cell} of sweep {sweep_id}"))
            }
            other => other,
        })
}
