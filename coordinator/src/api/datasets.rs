//! `/api/v1/datasets`: create, list, inspect, cancel, rerun failed jobs, change priority,
//! and the sealed shards.

use super::{AppState, Page};
use crate::dataset::{self, DatasetView};
use crate::error::ErrorBody;
use crate::idempotency::{self, Claim};
use crate::lifecycle::{self, Cancellable, Rerun};
use crate::shard::ShardView;
use crate::spec::{Body, DatasetRequest};
use crate::{Error, Result, shard, sweep};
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
        .routes(routes!(shards))
        .routes(routes!(download))
}

/// Path ids are parsed by hand so a malformed one is a 400 in our JSON shape naming the path
/// parameter, not axum's plain-text rejection.
pub(super) fn id(raw: &str, what: &str) -> Result<i64> {
    raw.parse().map_err(|_| {
        let parameter = match what {
            "shard" => "index",
            "cell" => "cell",
            _ => "id",
        };
        Error::invalid(parameter, format!("{raw:?} is not a {what} number"))
    })
}

/// Creates a dataset: its initial states are drawn and its jobs queued.
///
/// With an `Idempotency-Key`, a retry of the same request returns the dataset the first
/// one created (200) and creates nothing; the key with a different request is a 409.
#[utoipa::path(
    post,
    path = "/",
    tag = "datasets",
    params(("Idempotency-Key" = Option<String>, Header, description = "1..=255 visible ASCII characters; makes retrying the request safe")),
    request_body(content = DatasetRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = DatasetView),
        (status = 200, description = "A retry with the same Idempotency-Key: the dataset it created", body = DatasetView),
        (status = 400, description = "Bad request; `field` names the first bad field", body = ErrorBody),
        (status = 409, description = "The Idempotency-Key was used for a different request", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn create(State(c): State<AppState>, headers: HeaderMap, body: Bytes) -> Result<Response> {
    let key = super::idempotency_key(&headers)?;
    let body = DatasetRequest::parse(&body, &c.config.max_trajectories)?;
    body.spec.check_request()?;
    let warm_start = sweep::warm_start_digests(&c.db, &c.config.data_dir, &body.spec).await?;
    let mut fresh =
        match idempotency::claim(&c.db.write, "datasets", key, body.canonical()?).await? {
            Claim::Replayed(id) => {
                return Ok(super::creation(
                    true,
                    dataset::view(&c.db, id).await?.with_storage(&c.storage),
                ));
            }
            Claim::Fresh(fresh) => fresh,
        };
    let Body { spec, priority } = body;
    let id = dataset::create_in(&mut fresh.tx, &spec, priority).await?;
    if let Some(digests) = &warm_start {
        dataset::set_warm_start(&mut fresh.tx, id, digests).await?;
    }
    fresh.commit(id).await?;
    tracing::info!(id, trajectories = spec.trajectories, objective = %spec.objective, priority, "dataset created");
    Ok(super::creation(
        false,
        dataset::view(&c.db, id).await?.with_storage(&c.storage),
    ))
}

/// Lists datasets, oldest first, a page at a time.
#[utoipa::path(
    get,
    path = "/",
    tag = "datasets",
    params(Page),
    responses(
        (status = 200, description = "One page of datasets", body = [DatasetView], headers(
            ("x-total-count" = i64, description = "Datasets in all"),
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
    let (total, items) = dataset::list_page(&c.db, page.limit, page.offset).await?;
    let items: Vec<_> = items
        .into_iter()
        .map(|v| v.with_storage(&c.storage))
        .collect();
    Ok(page.respond(&uri, total, items))
}

/// One dataset with its progress.
#[utoipa::path(
    get,
    path = "/{id}",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id")),
    responses(
        (status = 200, description = "The dataset", body = DatasetView),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn show(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(
        dataset::view(&c.db, id(&raw, "dataset")?)
            .await?
            .with_storage(&c.storage),
    ))
}

/// Stops handing out the dataset's jobs; sealed shards stay available.
#[utoipa::path(
    post,
    path = "/{id}/cancel",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id")),
    responses(
        (status = 200, description = "The cancelled dataset (cancelling twice is fine)", body = DatasetView),
        (status = 404, description = "No such dataset", body = ErrorBody),
        (status = 409, description = "The dataset is already completed", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn cancel(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    let id = id(&raw, "dataset")?;
    lifecycle::cancel(&c.db, Cancellable::Dataset, id).await?;
    Ok(Json(
        dataset::view(&c.db, id).await?.with_storage(&c.storage),
    ))
}

/// Re-queues the jobs that ran out of attempts (their trajectories recorded `job_failed`).
///
/// Solver outcomes other than convergence (`iteration_limit`, `infeasible`, ...) are not
/// rerun: the solver is deterministic, so they would come out the same. Shards sealed with
/// failed jobs are reopened (their files are withdrawn until they seal again). Refused for
/// a cancelled dataset and for one that a sweep has started training on.
#[utoipa::path(
    post,
    path = "/{id}/rerun-failed",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id")),
    responses(
        (status = 200, description = "What was re-queued (all zero when nothing had failed)", body = Rerun),
        (status = 404, description = "No such dataset", body = ErrorBody),
        (status = 409, description = "Cancelled, or a sweep trains on it", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn rerun_failed(
    State(c): State<AppState>,
    Path(raw): Path<String>,
) -> Result<impl IntoResponse> {
    let id = id(&raw, "dataset")?;
    Ok(Json(lifecycle::rerun_dataset(&c, id).await?))
}

/// Changes the dataset's queue priority.
#[utoipa::path(
    post,
    path = "/{id}/priority",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id")),
    request_body(content = super::PriorityRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "The dataset at its new priority", body = DatasetView),
        (status = 400, description = "A bad body; `field` is `priority` or `body`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
async fn set_priority(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    body: Bytes,
) -> Result<impl IntoResponse> {
    let id = id(&raw, "dataset")?;
    let priority = super::parse_priority_request(&body)?;
    lifecycle::set_priority(&c.db, Cancellable::Dataset, id, priority).await?;
    Ok(Json(
        dataset::view(&c.db, id).await?.with_storage(&c.storage),
    ))
}

/// The dataset's sealed shards with their download links.
#[utoipa::path(
    get,
    path = "/{id}/shards",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id")),
    responses(
        (status = 200, description = "Sealed shards, by index", body = [ShardView]),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn shards(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(shard::list(&c, id(&raw, "dataset")?).await?))
}

/// Downloads a sealed shard's Parquet file (docs/CONTRACTS.md has the schemas).
#[utoipa::path(
    get,
    path = "/{id}/shards/{index}/{kind}",
    tag = "datasets",
    params(
        ("id" = i64, Path, description = "Dataset id"),
        ("index" = i64, Path, description = "Shard index"),
        ("kind" = String, Path, description = "`points` or `trajectories`"),
    ),
    responses(
        (status = 200, description = "The Parquet file", content_type = "application/vnd.apache.parquet"),
        (status = 404, description = "No such sealed shard or kind", body = ErrorBody),
    )
)]
async fn download(
    State(c): State<AppState>,
    Path((raw_id, raw_index, kind)): Path<(String, String, String)>,
) -> Result<impl IntoResponse> {
    let (dataset_id, index) = (id(&raw_id, "dataset")?, id(&raw_index, "shard")?);
    let path = shard::sealed_file(&c, dataset_id, index, &kind).await?;
    super::file_response(&path, "application/vnd.apache.parquet").await
}
