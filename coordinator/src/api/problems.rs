//! `/api/v1/problems`: the optimal control problems the fleet's workers know (the
//! `worker::problem` registry), with their states, controls, units, bounds, objectives, boxes,
//! goals and arrival tests, as `worker problems --json` prints them.

use super::{AppState, Page};
use crate::error::ErrorBody;
use crate::{Error, Result};
use axum::Json;
use axum::extract::{OriginalUri, Path};
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use worker::problem::{self, ProblemSpec};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(show))
}

/// The registered problems, the default (the paper's quadcopter) first, a page at a time.
/// An unbounded bound is `null` (JSON has no infinity).
#[utoipa::path(
    get,
    path = "/",
    tag = "problems",
    params(Page),
    responses(
        (status = 200, description = "One page of problems", body = [ProblemSpec], headers(
            ("x-total-count" = i64, description = "Problems in all"),
            ("link" = String, description = "`<...>; rel=\"next\"`: the next page, when there is one"),
        )),
        (status = 400, description = "A bad `limit` or `offset`", body = ErrorBody),
    )
)]
async fn list(page: Page, OriginalUri(uri): OriginalUri) -> Response {
    let all: Vec<&ProblemSpec> = problem::registry().map(|p| p.spec()).collect();
    let total = all.len() as i64;
    page.respond(&uri, total, page.slice(all))
}

/// One problem by its registered name, e.g. `cartpole`.
#[utoipa::path(
    get,
    path = "/{name}",
    tag = "problems",
    params(("name" = String, Path, description = "The problem's registered name")),
    responses(
        (status = 200, description = "The problem", body = ProblemSpec),
        (status = 404, description = "No such problem; the error lists the known names", body = ErrorBody),
    )
)]
async fn show(Path(name): Path<String>) -> Result<impl IntoResponse> {
    let p = problem::by_name(&name).map_err(|_| {
        let known: Vec<&str> = problem::registry().map(|p| p.name()).collect();
        Error::NotFound(format!("problem {name:?} (known: {})", known.join(", ")))
    })?;
    Ok(Json(p.spec()))
}
