//! `/api/v1/sweeps`: create, list, inspect, cancel; the cells with their epoch histories,
//! and the trained models.

use super::AppState;
use super::datasets::id;
use crate::sweep::{self, SweepSpec};
use crate::{Error, Result};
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
        .route("/{id}/cells", get(cells))
        .route("/{id}/cells/{cell}", get(cell))
        .route("/{id}/cells/{cell}/model/{file}", get(model))
}

async fn create(State(c): State<AppState>, body: Bytes) -> Result<impl IntoResponse> {
    let body = crate::preset::expand_sweep(&body)?;
    let spec = SweepSpec::from_json(&body)?;
    let id = sweep::create(&c.db, &spec).await?;
    tracing::info!(id, cells = spec.cells().len(), "sweep created");
    Ok((StatusCode::CREATED, Json(sweep::view(&c.db, id).await?)))
}

async fn list(State(c): State<AppState>) -> Result<impl IntoResponse> {
    Ok(Json(sweep::list(&c.db).await?))
}

async fn show(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(sweep::view(&c.db, id(&raw, "sweep")?).await?))
}

async fn cancel(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    let id = id(&raw, "sweep")?;
    sweep::cancel(&c.db, id).await?;
    Ok(Json(sweep::view(&c.db, id).await?))
}

async fn cells(State(c): State<AppState>, Path(raw): Path<String>) -> Result<impl IntoResponse> {
    Ok(Json(sweep::cells(&c.db, id(&raw, "sweep")?).await?))
}

async fn cell(
    State(c): State<AppState>,
    Path((raw_id, raw_cell)): Path<(String, String)>,
) -> Result<impl IntoResponse> {
    let sweep_id = id(&raw_id, "sweep")?;
    sweep::view(&c.db, sweep_id).await?;
    Ok(Json(
        sweep::cell(&c.db, sweep_id, id(&raw_cell, "cell")?).await?,
    ))
}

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
