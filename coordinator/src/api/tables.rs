//! `/api/v1/sweeps/{id}/tables/{kind}` (the paper's tables as JSON, CSV or Markdown) and
//! `/api/v1/sweeps/{id}/cells/{cell}/flights?x0=..` (a policy flown against the optimum).

use super::AppState;
use super::datasets::id;
use crate::error::ErrorBody;
use crate::tables::{self, Format, Kind};
use crate::{Result, flights};
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::IntoResponse;
use std::collections::HashMap;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(table))
        .routes(routes!(flight))
}

/// One of the paper's tables for a sweep (columns and units in docs/CONTRACTS.md).
#[utoipa::path(
    get,
    path = "/{id}/tables/{kind}",
    tag = "sweeps",
    params(
        ("id" = i64, Path, description = "Sweep id"),
        ("kind" = String, Path, description = "mae, optimality, stability or profiles"),
        ("format" = Option<String>, Query, description = "json (default), csv or markdown"),
    ),
    responses(
        (status = 200, description = "The table: JSON {title, columns, rows, notes}, CSV or Markdown"),
        (status = 400, description = "Unknown format", body = ErrorBody),
        (status = 404, description = "No such sweep or table", body = ErrorBody),
    )
)]
async fn table(
    State(c): State<AppState>,
    Path((raw_id, kind)): Path<(String, String)>,
    Query(query): Query<HashMap<String, String>>,
) -> Result<impl IntoResponse> {
    if let Some(unknown) = query.keys().find(|k| k.as_str() != "format") {
        return Err(crate::Error::invalid(
            unknown.as_str(),
            "unknown query parameter",
        ));
    }
    let kind: Kind = kind.parse()?;
    let format: Format = query
        .get("format")
        .map_or(Ok(Format::Json), |f| f.parse())?;
    let table = tables::build(&c.db, id(&raw_id, "sweep")?, kind).await?;
    let (body, content_type) = tables::render(&table, format);
    Ok(([(header::CONTENT_TYPE, content_type)], body))
}

/// The cell's network flown from `x0` for the optimal trajectory's final time, next to the
/// optimal trajectory from `x0`.
#[utoipa::path(
    get,
    path = "/{id}/cells/{cell}/flights",
    tag = "sweeps",
    params(
        ("id" = i64, Path, description = "Sweep id"),
        ("cell" = i64, Path, description = "Cell index"),
        ("x0" = String, Query, description = "Initial state, one value per state of the dataset's problem in its order and units (the quadcopter's x,vx,z,vz,theta: m, m/s, m, m/s, rad)"),
        ("goal" = Option<String>, Query, description = "Goal state, the same shape, where the problem's goals are sampled (GET /api/v1/problems); refused for a fixed target"),
    ),
    responses(
        (status = 200, description = "{problem, x0, target, objective, policy {t, x, u}, policy_cost, optimal, optimal_cost, optimal_status}"),
        (status = 400, description = "Bad x0 or goal", body = ErrorBody),
        (status = 404, description = "No such sweep or cell, or the cell is not trained", body = ErrorBody),
    )
)]
async fn flight(
    State(c): State<AppState>,
    Path((raw_id, raw_cell)): Path<(String, String)>,
    Query(query): Query<HashMap<String, String>>,
) -> Result<impl IntoResponse> {
    let (sweep_id, cell) = (id(&raw_id, "sweep")?, id(&raw_cell, "cell")?);
    crate::sweep::view(&c.db, sweep_id).await?;
    let x0 = flights::parse_state(query.get("x0").map(String::as_str), "x0")?;
    let goal = match query.get("goal") {
        Some(raw) => Some(flights::parse_state(Some(raw), "goal")?),
        None => None,
    };
    Ok(Json(
        flights::fly_cell(&c.db, &c.config.data_dir, &c, sweep_id, cell, x0, goal).await?,
    ))
}
