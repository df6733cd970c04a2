//! Read-only views of one dataset for the dashboard and for scripts, beside the routes of
//! `datasets.rs`:
//!
//! - `GET /api/v1/datasets/{id}/timeline?buckets=60`: cumulative converged / failed counts
//!   over time, from creation to completion (or now).
//! - `GET /api/v1/datasets/{id}/histogram?bins=30`: solve times of the recorded
//!   trajectories, converged and failed apart.
//! - `GET /api/v1/datasets/{id}/failures?limit=100&offset=0`: trajectories recorded with a
//!   non-converged status, counts per status, and jobs that failed an attempt and wait for
//!   another.
//! - `GET /api/v1/datasets/{id}/samples?n=8`: a few converged trajectories (t, x, u per
//!   grid point) read back from the sealed shards' Parquet files, spread evenly over them.

use super::AppState;
use super::Query;
use crate::error::ErrorBody;
use crate::results::{self, Failures, Histogram, Samples, Timeline};
use crate::{Coordinator, Error, Result};
use axum::Json;
use axum::extract::{Path, State};
use axum::response::IntoResponse;
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(timeline))
        .routes(routes!(histogram))
        .routes(routes!(failures))
        .routes(routes!(samples))
}

/// Path ids parse by hand so a malformed one is a 404 in the API's JSON shape.
async fn dataset_id(c: &Coordinator, raw: &str) -> Result<i64> {
    let id = raw
        .parse()
        .map_err(|_| Error::NotFound(format!("dataset {raw:?}")))?;
    c.spec(id).await?;
    Ok(id)
}

/// A query parameter within `min..=max`, or its default.
fn bounded(value: Option<u64>, name: &str, default: u64, min: u64, max: u64) -> Result<u64> {
    let n = value.unwrap_or(default);
    if n < min || n > max {
        return Err(Error::invalid(
            name,
            format!("{n} is outside {min}..={max}"),
        ));
    }
    Ok(n)
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct TimelineQuery {
    /// Time buckets, 1..=1000 (default 60).
    buckets: Option<u64>,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct HistogramQuery {
    /// Bins, 1..=500 (default 30).
    bins: Option<u64>,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct FailuresQuery {
    /// Failed trajectories to list, 1..=1000 (default 100).
    limit: Option<u64>,
    /// Failed trajectories to skip (default 0).
    offset: Option<u64>,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct SamplesQuery {
    /// Trajectories to return, 1..=32 (default 8).
    n: Option<u64>,
}

#[utoipa::path(
    get,
    path = "/{id}/timeline",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id"), TimelineQuery),
    responses(
        (status = 200, description = "Cumulative converged / failed counts over time", body = Timeline),
        (status = 400, description = "A bad query parameter, named in `field`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn timeline(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    Query(q): Query<TimelineQuery>,
) -> Result<impl IntoResponse> {
    let id = dataset_id(&c, &raw).await?;
    let buckets = bounded(q.buckets, "buckets", 60, 1, 1000)? as i64;
    Ok(Json(results::timeline(&c, id, buckets).await?))
}

#[utoipa::path(
    get,
    path = "/{id}/histogram",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id"), HistogramQuery),
    responses(
        (status = 200, description = "Solve times, converged and failed apart", body = Histogram),
        (status = 400, description = "A bad query parameter, named in `field`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn histogram(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    Query(q): Query<HistogramQuery>,
) -> Result<impl IntoResponse> {
    let id = dataset_id(&c, &raw).await?;
    let bins = bounded(q.bins, "bins", 30, 1, 500)? as usize;
    Ok(Json(results::histogram(&c, id, bins).await?))
}

#[utoipa::path(
    get,
    path = "/{id}/failures",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id"), FailuresQuery),
    responses(
        (status = 200, description = "Non-converged trajectories, counts per status, and jobs waiting for another attempt", body = Failures),
        (status = 400, description = "A bad query parameter, named in `field`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn failures(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    Query(q): Query<FailuresQuery>,
) -> Result<impl IntoResponse> {
    let id = dataset_id(&c, &raw).await?;
    let limit = bounded(q.limit, "limit", 100, 1, 1000)? as i64;
    let offset = bounded(q.offset, "offset", 0, 0, i64::MAX as u64)? as i64;
    Ok(Json(results::failures(&c, id, limit, offset).await?))
}

#[utoipa::path(
    get,
    path = "/{id}/samples",
    tag = "datasets",
    params(("id" = i64, Path, description = "Dataset id"), SamplesQuery),
    responses(
        (status = 200, description = "A few converged trajectories read back from the sealed shards", body = Samples),
        (status = 400, description = "A bad query parameter, named in `field`", body = ErrorBody),
        (status = 404, description = "No such dataset", body = ErrorBody),
    )
)]
async fn samples(
    State(c): State<AppState>,
    Path(raw): Path<String>,
    Query(q): Query<SamplesQuery>,
) -> Result<impl IntoResponse> {
    let id = dataset_id(&c, &raw).await?;
    let n = bounded(q.n, "n", 8, 1, 32)? as usize;
    Ok(Json(results::samples(&c, id, n).await?))
}
