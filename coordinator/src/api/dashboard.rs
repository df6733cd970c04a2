//! The browser dashboard: static files from `coordinator/dashboard/`, embedded in the
//! binary at compile time so it works with no internet and no files beside it.
//!
//! `GET /` serves the page, `GET /dashboard/{path}` its scripts, styles and the vendored
//! chart library. The files hold no data (every number comes from the REST API, which
//! keeps its token rules), so they are served without a token: the page must load to ask
//! for one.

use crate::{Error, Result};
use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

macro_rules! assets {
    ($($path:literal),* $(,)?) => {
        &[$(($path, include_bytes!(concat!("../../dashboard/", $path)) as &[u8])),*]
    };
}

/// Every file of `coordinator/dashboard/` (a test checks that none is missing).
static ASSETS: &[(&str, &[u8])] = assets![
    "index.html",
    "style.css",
    "app.js",
    "api.js",
    "events.js",
    "ui.js",
    "charts.js",
    "problem.js",
    "pages/overview.js",
    "pages/fleet.js",
    "pages/dataset.js",
    "pages/sweep.js",
    "pages/tables.js",
    "pages/flight.js",
    "vendor/uPlot.iife.min.js",
    "vendor/uPlot.min.css",
    "vendor/uPlot.LICENSE",
];

pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/dashboard/{*path}", get(asset))
}

async fn index(headers: HeaderMap) -> Result<Response> {
    serve("index.html", &headers)
}

async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Result<Response> {
    serve(&path, &headers)
}

fn find(path: &str) -> Option<&'static [u8]> {
    ASSETS.iter().find(|(p, _)| *p == path).map(|(_, b)| *b)
}

fn content_type(path: &str) -> &'static str {
    match path.rsplit('.').next() {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        _ => "text/plain; charset=utf-8",
    }
}

/// FNV-1a of the content: a strong validator that changes with every rebuilt asset.
fn etag(bytes: &[u8]) -> String {
    let hash = bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    });
    format!("\"{hash:016x}\"")
}

fn serve(path: &str, headers: &HeaderMap) -> Result<Response> {
    let bytes = find(path).ok_or_else(|| Error::NotFound(format!("dashboard file {path:?}")))?;
    let tag = etag(bytes);
    let cache = [
        (header::ETAG, tag.clone()),
        // Revalidate every time: a new coordinator binary brings new files.
        (header::CACHE_CONTROL, "no-cache".to_owned()),
    ];
    if headers.get(header::IF_NONE_MATCH) == HeaderValue::from_str(&tag).ok().as_ref() {
        return Ok((StatusCode::NOT_MODIFIED, cache).into_response());
    }
    Ok((
        [
            (header::CONTENT_TYPE, content_type(path).to_owned()),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff".to_owned()),
        ],
        cache,
        bytes,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn files_under(dir: &std::path::Path, prefix: &str, out: &mut Vec<String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let entry = entry.unwrap();
            let name = format!("{prefix}{}", entry.file_name().to_string_lossy());
            if entry.file_type().unwrap().is_dir() {
                files_under(&entry.path(), &format!("{name}/"), out);
            } else {
                out.push(name);
            }
        }
    }

    #[test]
    fn every_dashboard_file_is_embedded() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("dashboard");
        let mut files = Vec::new();
        files_under(&dir, "", &mut files);
        for file in &files {
            assert!(find(file).is_some(), "{file} is not in ASSETS");
        }
        assert_eq!(files.len(), ASSETS.len());
    }

    /// Every `./name.js` import and `/dashboard/...` reference resolves to an embedded file.
    #[test]
    fn references_between_assets_resolve() {
        for (path, bytes) in ASSETS {
            if !(path.ends_with(".js") || path.ends_with(".html")) || path.starts_with("vendor/") {
                continue;
            }
            let text = std::str::from_utf8(bytes).unwrap();
            let base = path.rsplit_once('/').map_or("", |(dir, _)| dir);
            for quote in ['"', '\''] {
                for piece in text.split(quote).skip(1).step_by(2) {
                    let target = if let Some(rest) = piece.strip_prefix("/dashboard/") {
                        rest.to_owned()
                    } else if let Some(rest) = piece.strip_prefix("./") {
                        if base.is_empty() {
                            rest.to_owned()
                        } else {
                            format!("{base}/{rest}")
                        }
                    } else if let Some(rest) = piece.strip_prefix("../") {
                        rest.to_owned()
                    } else {
                        continue;
                    };
                    if target.ends_with(".js") || target.ends_with(".css") {
                        assert!(find(&target).is_some(), "{path} refers to {piece}");
                    }
                }
            }
        }
    }

    #[test]
    fn revalidation_answers_not_modified() {
        let first = serve("app.js", &HeaderMap::new()).unwrap();
        assert_eq!(first.status(), StatusCode::OK);
        let tag = first.headers().get(header::ETAG).unwrap().clone();
        let mut headers = HeaderMap::new();
        headers.insert(header::IF_NONE_MATCH, tag);
        assert_eq!(
            serve("app.js", &headers).unwrap().status(),
            StatusCode::NOT_MODIFIED
        );
        assert!(serve("../Cargo.toml", &HeaderMap::new()).is_err());
    }
}
