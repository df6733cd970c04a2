//! The REST API under `/api/v1`, one router per resource over the shared [`Coordinator`],
//! plus `/metrics`, and the dashboard at `/`.

mod dashboard;
mod dataset_views;
mod datasets;
mod events;
mod sweeps;
mod tables;
mod workers;

use crate::{Coordinator, auth};
use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use std::sync::Arc;

pub type AppState = Arc<Coordinator>;

pub fn router(c: Arc<Coordinator>) -> Router {
    let api = Router::new()
        .nest(
            "/datasets",
            datasets::router().merge(dataset_views::router()),
        )
        .nest("/sweeps", sweeps::router().merge(tables::router()))
        .nest("/workers", workers::router())
        .nest("/trainers", workers::trainers_router())
        .nest("/events", events::router());
    Router::new()
        .nest("/api/v1", api)
        .route("/metrics", get(metrics))
        .layer(axum::middleware::from_fn_with_state(
            c.auth.clone(),
            auth::require_token,
        ))
        // After the token layer: the page's files hold no data and must load to ask for one.
        .merge(dashboard::router())
        .with_state(c)
}

async fn metrics(
    axum::extract::State(c): axum::extract::State<AppState>,
) -> crate::Result<impl IntoResponse> {
    let text = crate::metrics::render(&c).await?;
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text))
}

/// A file streamed from disk as a download, never read into memory whole.
async fn file_response(
    path: &std::path::Path,
    content_type: &'static str,
) -> crate::Result<axum::response::Response> {
    use crate::Error;
    let file = tokio::fs::File::open(path)
        .await
        .map_err(|e| Error::io(path, e))?;
    let len = file.metadata().await.map_err(|e| Error::io(path, e))?.len();
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_owned()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        axum::body::Body::from_stream(tokio_util::io::ReaderStream::new(file)),
    )
        .into_response())
}
