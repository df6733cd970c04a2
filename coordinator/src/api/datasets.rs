//! `/api/v1/datasets`: create, list, inspect, cancel, and the sealed shards.

use super::AppState;
use crate::dataset::{self, DatasetSpec};
use crate::{Error, Result, shard};
use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::routing::{get, post};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", post(create).get(list))
        .route("/{id}", get(show))
        .route("/{id}/cancel", post(cancel))
        .route("/{id}/shards", get(shards))
        .route("/{id}/shards/{index}/{kind}", get(download))
}

/// Path ids are parsed by hand so a malformed one is a 404 in our JSON shape, not axum's
/// plain-text rejection.
pub(super) fn id(raw: &str, what: &str) -> Result<i64> {
    raw.parse()
        .map_err(|_| Error::NotFound(format!("{what} {raw:?}")))
}

async fn create(State(c): State<AppState>, body: Bytes) -> Result<impl IntoResponse> {
    let body = crate::preset::expand_dataset(&body)?;
    let spec = DatasetSpec::from_json(&body, c.config.max_trajectories)?;
    let id = dataset::create(&c.db, &spec).await?;
    tracing::info!(id, trajectories = spec.trajectories, objective = %spec.objective, "dataset created");
    Ok((StatusCode::CREATED, Json(dataset::view(&c.db, id).await?)))
}

async fn list(State(c): State<AppState>) -> Result<impl IntoResponse> {
    Ok(Json(dataset::list(&c.db).await?))
}

async fn show(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(dataset::view(&c.db, id(&raw, "dataset")?).await?))
}

async fn cancel(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    let id = id(&raw, "dataset")?;
    dataset::cancel(&c.db, id).await?;
    Ok(Json(dataset::view(&c.db, id).await?))
}

async fn shards(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(shard::list(&c, id(&raw, "dataset")?).await?))
}

async fn download(
    State(c): State<AppState>,
    Path((raw_id, raw_index, kind)): Path<(String, String, String)>,
) -> Result<impl IntoResponse> {
    let (dataset_id, index) = (id(&raw_id, "dataset")?, id(&raw_index, "shard")?);
    let path = shard::sealed_file(&c, dataset_id, index, &kind).await?;
    super::file_response(&path, "application/vnd.apache.parquet").await
}
