//! The REST API under `/api/v1`, one router per resource over the shared [`Coordinator`],
//! plus `/metrics`, and the dashboard at `/`.
//!
//! Every REST route is mounted through [`utoipa_axum`]'s `routes!`, which takes the path and
//! method from the handler's `#[utoipa::path]` annotation: mounting a route and documenting
//! it are one act, so `GET /api/v1/openapi.json` cannot drift from what is served (a test
//! checks that no module mounts a route any other way).
//!
//! Conventions shared by the routes (docs/CONTRACTS.md):
//! - errors are `{"error": "...", "field": "..." | null}`, axum's own rejections included
//!   ([`json_errors`]);
//! - list routes page with `?limit=&offset=` ([`Page`]) and answer with the page as a JSON
//!   array plus `X-Total-Count` and, when more follows, a `Link: <...>; rel="next"` header.

mod dashboard;
mod dataset_views;
mod datasets;
mod events;
mod problems;
mod sweeps;
mod tables;
mod workers;

use crate::idempotency::IDEMPOTENCY_KEY;
use crate::{Coordinator, Error, auth};
use axum::Router;
use axum::body::Body;
use axum::extract::{FromRequestParts, OriginalUri};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, Uri, header, request::Parts};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use std::sync::{Arc, LazyLock};
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub type AppState = Arc<Coordinator>;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "quadcopter-imitation coordinator",
        description = "Datasets of optimal trajectories solved by a worker fleet, and sweeps of MLP \
                       training over them. Mutating calls need `Authorization: Bearer <token>` when \
                       the coordinator has a token (reads too with --auth-reads). Errors are \
                       `{\"error\", \"field\"}`; list routes page with `limit` / `offset`."
    ),
    components(schemas(crate::error::ErrorBody)),
    modifiers(&BearerAuth)
)]
struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// Every documented route: the REST API under `/api/v1`, and `/metrics`.
fn documented() -> OpenApiRouter<AppState> {
    let api = OpenApiRouter::new()
        .nest(
            "/datasets",
            datasets::router().merge(dataset_views::router()),
        )
        .nest("/sweeps", sweeps::router().merge(tables::router()))
        .nest("/workers", workers::router())
        .nest("/trainers", workers::trainers_router())
        .nest("/events", events::router())
        .nest("/problems", problems::router())
        .routes(routes!(openapi_json));
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .nest("/api/v1", api)
        .routes(routes!(metrics))
}

/// The OpenAPI 3 document of every REST route, as served at `/api/v1/openapi.json`.
pub fn openapi() -> &'static utoipa::openapi::OpenApi {
    static DOC: LazyLock<utoipa::openapi::OpenApi> = LazyLock::new(|| {
        let mut doc = documented().into_openapi();
        document_refusals(&mut doc);
        doc
    });
    &DOC
}

/// The refusals of every mutating route that come before its handler: the token's (401) and
/// the browser guard's (403, 415). Added here rather than route by route, so none is missed.
fn document_refusals(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{Content, Ref, ResponseBuilder};
    let error = |what: &str| {
        ResponseBuilder::new()
            .description(what)
            .content(
                "application/json",
                Content::new(Some(Ref::from_schema_name("ErrorBody"))),
            )
            .build()
    };
    for item in doc.paths.paths.values_mut() {
        let operations = [
            &mut item.post,
            &mut item.put,
            &mut item.delete,
            &mut item.patch,
        ];
        for operation in operations.into_iter().flatten() {
            let responses = &mut operation.responses.responses;
            for (status, what) in [
                ("401", "A missing or wrong token (`field` is null)"),
                (
                    "403",
                    "Sent from a page of another site (`field` is `Origin` or `Host`)",
                ),
                (
                    "415",
                    "A body that is not `application/json` (`field` is `Content-Type`)",
                ),
            ] {
                responses
                    .entry(status.to_owned())
                    .or_insert_with(|| error(what).into());
            }
        }
    }
}

pub fn router(c: Arc<Coordinator>) -> Router {
    let (api, _) = documented().split_for_parts();
    api.layer(axum::middleware::from_fn_with_state(
        c.auth.clone(),
        auth::require_token,
    ))
    // After the token layer: the page's files hold no data and must load to ask for one.
    .merge(dashboard::router())
    // Outermost: a request a browser was tricked into sending is refused before anything.
    .layer(axum::middleware::from_fn_with_state(
        c.auth.clone(),
        auth::browser_guard,
    ))
    .fallback(no_route)
    .method_not_allowed_fallback(method_not_allowed)
    .layer(axum::middleware::map_response(json_errors))
    .with_state(c)
}

async fn no_route(method: Method, uri: OriginalUri) -> Error {
    Error::NotFound(format!("route {method} {}", uri.path()))
}

async fn method_not_allowed(method: Method, uri: OriginalUri) -> Response {
    let e = Error::MethodNotAllowed(format!("{method} {}", uri.path()));
    e.into_response()
}

/// Gives every error response the API's JSON shape: axum's own rejections (a path that does
/// not parse, a body over the limit, a method not allowed) come as plain text or empty, and
/// are wrapped as `{"error": <their text>, "field": null}` with their status kept.
async fn json_errors(response: Response) -> Response {
    let status = response.status();
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return response;
    }
    let (mut parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, 16 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_owned())
        .unwrap_or_default();
    let message = if text.is_empty() {
        status
            .canonical_reason()
            .unwrap_or("error")
            .to_ascii_lowercase()
    } else {
        text
    };
    // A body over the limit is the one refusal of the router's that has a field to name.
    let field = (status == StatusCode::PAYLOAD_TOO_LARGE).then(|| "body".to_owned());
    let body = serde_json::to_vec(&crate::error::ErrorBody {
        error: message,
        field,
    })
    .expect("an error body serialises");
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Response::from_parts(parts, Body::from(body))
}

/// The OpenAPI 3 document of this API.
#[utoipa::path(
    get,
    path = "/openapi.json",
    tag = "meta",
    responses((status = 200, description = "The OpenAPI 3 document of every REST route", content_type = "application/json"))
)]
async fn openapi_json() -> impl IntoResponse {
    axum::Json(openapi())
}

/// Prometheus text metrics of the queues and the fleet.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "meta",
    responses((status = 200, description = "Prometheus text exposition format", content_type = "text/plain", body = String))
)]
async fn metrics(
    axum::extract::State(c): axum::extract::State<AppState>,
) -> crate::Result<impl IntoResponse> {
    let text = crate::metrics::render(&c).await?;
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text))
}

/// `?limit=&offset=` of a list route. Without them a list answers its first
/// [`Page::DEFAULT_LIMIT`] items, which is every item for any fleet of today's size, so
/// clients written before paging keep working.
#[derive(Debug, Clone, Copy, PartialEq, Eq, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct Page {
    /// Most items to return, 1..=1000 (default 1000).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: i64,
    /// Items to skip (default 0).
    #[param(minimum = 0)]
    pub offset: i64,
}

impl Page {
    pub const DEFAULT_LIMIT: i64 = 1000;
    pub const MAX_LIMIT: i64 = 1000;

    /// Parses the query string; a bad value, an unknown parameter or one given twice is a 400
    /// that names it.
    pub fn parse(query: Option<&str>) -> crate::Result<Self> {
        let mut page = Page {
            limit: Self::DEFAULT_LIMIT,
            offset: 0,
        };
        once_each(query.unwrap_or(""))?;
        for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
            let (name, value) = pair.split_once('=').unwrap_or((pair, ""));
            let (target, min, max) = match name {
                "limit" => (&mut page.limit, 1, Self::MAX_LIMIT),
                "offset" => (&mut page.offset, 0, i64::MAX),
                _ => return Err(Error::invalid(name, "unknown query parameter")),
            };
            let n: i64 = value
                .parse()
                .map_err(|_| Error::invalid(name, format!("expected an integer, got {value:?}")))?;
            if n < min || n > max {
                return Err(Error::invalid(
                    name,
                    format!("{n} is outside {min}..={max}"),
                ));
            }
            *target = n;
        }
        Ok(page)
    }

    /// The page of `items` (already cut to this page) as the response: the JSON array, with
    /// `X-Total-Count` and a `Link` to the next page when there is one.
    pub fn respond<T: serde::Serialize>(&self, uri: &Uri, total: i64, items: Vec<T>) -> Response {
        let mut headers = HeaderMap::new();
        headers.insert("x-total-count", HeaderValue::from(total));
        let shown = self.offset.saturating_add(items.len() as i64);
        if !items.is_empty() && shown < total {
            let others: Vec<&str> = uri
                .query()
                .unwrap_or("")
                .split('&')
                .filter(|p| !p.is_empty() && !p.starts_with("limit=") && !p.starts_with("offset="))
                .collect();
            let mut query = format!("limit={}&offset={shown}", self.limit);
            for p in others {
                query.push('&');
                query.push_str(p);
            }
            if let Ok(v) = HeaderValue::from_str(&format!("<{}?{query}>; rel=\"next\"", uri.path()))
            {
                headers.insert(header::LINK, v);
            }
        }
        (headers, axum::Json(items)).into_response()
    }

    /// Cuts an in-memory list to this page.
    pub fn slice<T>(&self, items: Vec<T>) -> Vec<T> {
        items
            .into_iter()
            .skip(usize::try_from(self.offset).unwrap_or(usize::MAX))
            .take(usize::try_from(self.limit).unwrap_or(usize::MAX))
            .collect()
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Page {
    type Rejection = Error;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Page::parse(parts.uri.query())
    }
}

/// Refuses a query parameter given more than once (`limit=1&limit=2`): which one was meant
/// is anyone's guess.
pub fn once_each(query: &str) -> crate::Result<()> {
    let mut seen = std::collections::HashSet::new();
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        let name = pair.split_once('=').map_or(pair, |(n, _)| n);
        if !seen.insert(name) {
            return Err(Error::invalid(name, "given more than once"));
        }
    }
    Ok(())
}

/// `axum::extract::Query` whose rejection is a 400 in the API's shape naming the parameter
/// that did not parse (each parameter is tried alone to find it; the fields of `T` must all
/// be optional for that).
pub struct Query<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Query<T> {
    type Rejection = Error;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        let query = parts.uri.query().unwrap_or("");
        once_each(query)?;
        let all = axum::extract::Query::<T>::try_from_uri(&parts.uri);
        match all {
            Ok(axum::extract::Query(value)) => Ok(Query(value)),
            Err(e) => {
                for pair in query.split('&').filter(|p| !p.is_empty()) {
                    let uri: Uri = format!("/?{pair}")
                        .parse()
                        .map_err(|_| Error::invalid("query", "the query string is not valid"))?;
                    if let Err(one) = axum::extract::Query::<T>::try_from_uri(&uri) {
                        let name = pair.split_once('=').map_or(pair, |(n, _)| n);
                        return Err(Error::invalid(name, one.body_text()));
                    }
                }
                Err(Error::invalid("query", e.body_text()))
            }
        }
    }
}

/// The `Idempotency-Key` request header, when sent: 1..=255 visible ASCII characters.
pub fn idempotency_key(headers: &HeaderMap) -> crate::Result<Option<String>> {
    let Some(value) = headers.get(IDEMPOTENCY_KEY) else {
        return Ok(None);
    };
    let bytes = value.as_bytes();
    if bytes.is_empty() || bytes.len() > 255 || !bytes.iter().all(u8::is_ascii_graphic) {
        return Err(Error::invalid(
            IDEMPOTENCY_KEY,
            "expected 1 to 255 visible ASCII characters",
        ));
    }
    Ok(Some(String::from_utf8_lossy(bytes).into_owned()))
}

/// The body of `POST .../priority`.
#[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PriorityRequest {
    /// Higher runs first; within a priority, oldest first. Range ±1000000.
    #[schema(minimum = -1000000, maximum = 1000000)]
    pub priority: i64,
}

pub fn parse_priority_request(body: &[u8]) -> crate::Result<i64> {
    let request: PriorityRequest = crate::spec::typed(crate::spec::object(body)?)?;
    crate::spec::check_priority(request.priority)
}

/// A file streamed from disk as a download, never read into memory whole.
async fn file_response(
    path: &std::path::Path,
    content_type: &'static str,
) -> crate::Result<axum::response::Response> {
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

/// Status of a creation: 201 for a new resource, 200 for a retried `Idempotency-Key`.
pub fn created_status(replayed: bool) -> StatusCode {
    if replayed {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    }
}

/// A created (201) or replayed (200, `Idempotent-Replayed: true`) resource.
pub fn creation<T: serde::Serialize>(replayed: bool, view: T) -> Response {
    let mut headers = HeaderMap::new();
    if replayed {
        headers.insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    (created_status(replayed), headers, axum::Json(view)).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mounting and documenting are one act only if nothing mounts a route around
    /// `routes!`: `OpenApiRouter::route` (and axum's `Router::route`) would serve a route the
    /// document does not list. Only the dashboard's page and assets, which are no REST API,
    /// are mounted that way.
    #[test]
    fn every_route_is_mounted_through_the_document() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/api");
        let mut checked = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let text = std::fs::read_to_string(&path).unwrap();
            // mod.rs holds this test's list; its router is checked below.
            if name == "dashboard.rs" || name == "mod.rs" {
                continue;
            }
            for bypass in [
                ".route(",
                ".route_service(",
                ".nest_service(",
                "routing::get",
                "routing::post",
            ] {
                assert!(
                    !text.contains(bypass),
                    "{name} mounts a route with `{bypass}`, which the OpenAPI document does not \
                     see: annotate the handler with #[utoipa::path] and mount it with routes!"
                );
            }
            checked += 1;
        }
        assert!(checked >= 6, "only {checked} files checked");
        let router_text = include_str!("mod.rs");
        let router_fn = router_text
            .split("pub fn router(")
            .nth(1)
            .and_then(|s| s.split("\n}\n").next())
            .unwrap();
        assert!(!router_fn.contains(".route("), "{router_fn}");
    }

    #[test]
    fn the_document_lists_the_api() {
        let doc = serde_json::to_value(openapi()).unwrap();
        assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
        let mut operations: Vec<String> = Vec::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for method in item.as_object().unwrap().keys() {
                operations.push(format!("{} {path}", method.to_uppercase()));
            }
        }
        operations.sort();
        let expected = [
            "GET /api/v1/datasets",
            "GET /api/v1/datasets/{id}",
            "GET /api/v1/datasets/{id}/failures",
            "GET /api/v1/datasets/{id}/histogram",
            "GET /api/v1/datasets/{id}/samples",
            "GET /api/v1/datasets/{id}/shards",
            "GET /api/v1/datasets/{id}/shards/{index}/{kind}",
            "GET /api/v1/datasets/{id}/timeline",
            "GET /api/v1/events",
            "GET /api/v1/openapi.json",
            "GET /api/v1/problems",
            "GET /api/v1/problems/{name}",
            "GET /api/v1/sweeps",
            "GET /api/v1/sweeps/{id}",
            "GET /api/v1/sweeps/{id}/cells",
            "GET /api/v1/sweeps/{id}/cells/{cell}",
            "GET /api/v1/sweeps/{id}/cells/{cell}/flights",
            "GET /api/v1/sweeps/{id}/cells/{cell}/model/{file}",
            "GET /api/v1/sweeps/{id}/tables/{kind}",
            "GET /api/v1/trainers",
            "GET /api/v1/workers",
            "GET /metrics",
            "POST /api/v1/datasets",
            "POST /api/v1/datasets/{id}/cancel",
            "POST /api/v1/datasets/{id}/priority",
            "POST /api/v1/datasets/{id}/rerun-failed",
            "POST /api/v1/sweeps",
            "POST /api/v1/sweeps/{id}/cancel",
            "POST /api/v1/sweeps/{id}/priority",
            "POST /api/v1/sweeps/{id}/rerun-failed",
        ];
        for op in expected {
            assert!(
                operations.iter().any(|o| o == op),
                "{op} missing from {operations:#?}"
            );
        }
        // Every schema a route refers to is defined.
        let text = doc.to_string();
        let schemas = doc["components"]["schemas"].as_object().unwrap();
        for reference in text.split("\"#/components/schemas/").skip(1) {
            let name = reference.split('"').next().unwrap();
            assert!(
                schemas.contains_key(name),
                "{name} is referred to but not defined"
            );
        }
    }

    /// The creation bodies are documented from the types they are parsed into: every field
    /// of the spec and of the envelope, closed to others, with a type (no bare `Object`).
    #[test]
    fn the_documented_creation_bodies_are_the_parsed_types() {
        use utoipa::PartialSchema;
        let doc = serde_json::to_value(openapi()).unwrap();
        let schemas = &doc["components"]["schemas"];
        let keys = |schema: &serde_json::Value| -> Vec<String> {
            let mut keys: Vec<String> = schema["properties"]
                .as_object()
                .unwrap_or_else(|| panic!("{schema}"))
                .keys()
                .cloned()
                .collect();
            keys.sort();
            keys
        };
        let of = |schema| serde_json::to_value::<utoipa::openapi::RefOr<_>>(schema).unwrap();
        for (name, spec) in [
            ("DatasetRequest", of(crate::spec::DatasetSpec::schema())),
            ("SweepRequest", of(crate::spec::SweepSpec::schema())),
        ] {
            let body = &schemas[name];
            let mut parsed = keys(&spec);
            parsed.extend(keys(&of(crate::spec::Envelope::schema())));
            parsed.sort();
            assert_eq!(keys(body), parsed, "{name}");
            assert_eq!(
                body["additionalProperties"],
                serde_json::json!(false),
                "{name}: unknown fields are refused"
            );
        }
        // Every property of the bodies and of what they refer to has a shape: a type, a
        // reference or alternatives, and an object says what it holds (its properties, or the
        // schema of its values where its keys are a problem's state names).
        let mut pending = vec!["DatasetRequest".to_owned(), "SweepRequest".to_owned()];
        let mut seen = std::collections::HashSet::new();
        while let Some(name) = pending.pop() {
            if !seen.insert(name.clone()) {
                continue;
            }
            let schema = &schemas[&name];
            let text = schema.to_string();
            for reference in text.split("\"#/components/schemas/").skip(1) {
                pending.push(reference.split('"').next().unwrap().to_owned());
            }
            for (field, property) in schema["properties"].as_object().into_iter().flatten() {
                let shaped = ["$ref", "oneOf", "enum", "items", "properties"]
                    .iter()
                    .any(|k| property.get(k).is_some())
                    || property["additionalProperties"].is_object()
                    || property["type"].as_str().is_some_and(|t| t != "object");
                assert!(shaped, "{name}.{field} has no shape: {property}");
            }
        }
        assert!(seen.len() >= 6, "{seen:?}");
    }

    #[test]
    fn pages_parse_and_name_the_bad_parameter() {
        assert_eq!(
            Page::parse(None).unwrap(),
            Page {
                limit: 1000,
                offset: 0
            }
        );
        assert_eq!(
            Page::parse(Some("offset=5&limit=2")).unwrap(),
            Page {
                limit: 2,
                offset: 5
            }
        );
        for (query, field) in [
            ("offset=5&limit=2&other=x", "other"),
            ("limit=1&limit=2", "limit"),
            ("limit=0", "limit"),
            ("limit=1001", "limit"),
            ("limit=", "limit"),
            ("limit=ten", "limit"),
            ("offset=-1", "offset"),
            ("offset=1e3", "offset"),
        ] {
            match Page::parse(Some(query)) {
                Err(Error::Invalid { field: f, .. }) => assert_eq!(f, field, "{query}"),
                other => panic!("{query}: {other:?}"),
            }
        }
    }

    #[test]
    fn an_in_memory_list_is_cut_to_its_page() {
        let page = |query| Page::parse(Some(query)).unwrap();
        let items = || (0..5).collect::<Vec<i32>>();
        assert_eq!(Page::parse(None).unwrap().slice(items()), items());
        assert_eq!(page("offset=1&limit=2").slice(items()), [1, 2]);
        assert_eq!(page("offset=4").slice(items()), [4]);
        assert!(
            page(&format!("offset={}", i64::MAX))
                .slice(items())
                .is_empty()
        );
    }
}
