//! `/api/v1/sweeps/{id}/tables/{kind}` (the paper's tables as JSON, CSV or Markdown) and
//! `/api/v1/sweeps/{id}/cells/{cell}/flights?x0=..` (a policy flown against the optimum).

use super::AppState;
use super::datasets::id;
use crate::tables::{self, Format, Kind};
use crate::{Result, flights};
use axum::Json;
use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use std::collections::HashMap;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/{id}/tables/{kind}", get(table))
        .route("/{id}/cells/{cell}/flights", get(flight))
}

async fn table(
    State(c): State<AppState>,
    Path((raw_id, kind)): Path<(String, String)>,
    Query(query): Query<HashMap<String, String>>,
) -> Result<impl IntoResponse> {
    let kind: Kind = kind.parse()?;
    let format: Format = query
        .get("format")
        .map_or(Ok(Format::Json), |f| f.parse())?;
    let table = tables::build(&c.db, id(&raw_id, "sweep")?, kind).await?;
    let (body, content_type) = tables::render(&table, format);
    Ok(([(header::CONTENT_TYPE, content_type)], body))
}

async fn flight(
    State(c): State<AppState>,
    Path((raw_id, raw_cell)): Path<(String, String)>,
    Query(query): Query<HashMap<String, String>>,
) -> Result<impl IntoResponse> {
    let (sweep_id, cell) = (id(&raw_id, "sweep")?, id(&raw_cell, "cell")?);
    crate::sweep::view(&c.db, sweep_id).await?;
    let x0 = flights::parse_x0(query.get("x0").map(String::as_str))?;
    Ok(Json(
        flights::fly_cell(&c.db, &c.config.data_dir, &c, sweep_id, cell, x0).await?,
    ))
}
