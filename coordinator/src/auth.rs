//! One shared token: workers send it as gRPC metadata, REST clients as `Authorization: Bearer`.

use crate::{Error, Result};
use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::path::Path;
use std::sync::Arc;

#[derive(Debug, Clone)]
pub struct Auth {
    token: Option<Arc<str>>,
    reads_open: bool,
    /// Only loopback names and IP literals in `Host` (see [`browser_guard`]).
    loopback_hosts: bool,
}

pub fn read_token_file(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    check_token("token-file", text.trim().to_owned())
}

/// A token is sent in an HTTP header, so it must be non-empty visible ASCII.
pub fn check_token(field: &str, token: String) -> Result<String> {
    if token.is_empty() {
        return Err(Error::invalid(field, "the token is empty"));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(Error::invalid(
            field,
            "the token must be visible ASCII without spaces",
        ));
    }
    Ok(token)
}

impl Auth {
    pub fn new(token: Option<String>, auth_reads: bool) -> Self {
        Self {
            token: token.map(Arc::from),
            reads_open: !auth_reads,
            loopback_hosts: false,
        }
    }

    /// For a coordinator without a token on a loopback address: a request must name the host
    /// as a loopback name or an IP literal. A web page cannot reach such a coordinator except
    /// by DNS rebinding (its own name resolving to 127.0.0.1, so the browser sees no
    /// cross-origin request), and that shows as a foreign name in `Host`.
    pub fn loopback_hosts_only(mut self, yes: bool) -> Self {
        self.loopback_hosts = yes;
        self
    }

    /// Checks an `Authorization` header value (`Bearer <token>`).
    fn check(&self, authorization: Option<&[u8]>) -> Result<()> {
        let Some(expected) = &self.token else {
            return Ok(());
        };
        let presented = authorization
            .and_then(|v| v.strip_prefix(b"Bearer "))
            .ok_or(Error::Unauthenticated)?;
        if constant_time_eq(presented, expected.as_bytes()) {
            Ok(())
        } else {
            Err(Error::Unauthenticated)
        }
    }

    fn check_headers(&self, headers: &HeaderMap) -> Result<()> {
        self.check(headers.get(header::AUTHORIZATION).map(|v| v.as_bytes()))
    }

    /// The tonic interceptor for the workers' service.
    pub fn check_grpc(
        &self,
        request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        let value = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        self.check(value)?;
        Ok(request)
    }
}

/// Comparing in constant time keeps the token from leaking through response timing.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// axum middleware: mutating calls always need the token, reads only when configured so.
pub async fn require_token(State(auth): State<Auth>, request: Request, next: Next) -> Response {
    let read = matches!(*request.method(), Method::GET | Method::HEAD);
    if (read && auth.reads_open) || auth.token.is_none() {
        return next.run(request).await;
    }
    match auth.check_headers(request.headers()) {
        Ok(()) => next.run(request).await,
        Err(e) => e.into_response(),
    }
}

/// The host part of a `Host` header or an origin's authority: `[::1]:8080` → `::1`.
fn host_of(authority: &str) -> &str {
    if let Some(rest) = authority.strip_prefix('[') {
        return rest.split(']').next().unwrap_or(rest);
    }
    authority.rsplit_once(':').map_or(authority, |(h, _)| h)
}

/// axum middleware against cross-site requests from browsers, which the token alone does not
/// stop where there is none:
/// * a mutating call with a body must say `Content-Type: application/json`: a foreign page can
///   post a form or `text/plain` without the browser asking the server first, but not JSON;
/// * an `Origin` header, which browsers send with every cross-origin mutating request, must
///   name this very host;
/// * with [`Auth::loopback_hosts_only`], `Host` must be a loopback name or an IP literal.
pub async fn browser_guard(State(auth): State<Auth>, request: Request, next: Next) -> Response {
    // HTTP/2 carries the host as the URI's authority rather than a `Host` header.
    let authority = request.uri().authority().map(|a| a.as_str().to_owned());
    match check_browser(
        &auth,
        request.method(),
        request.headers(),
        authority.as_deref(),
    ) {
        Ok(()) => next.run(request).await,
        Err(e) => e.into_response(),
    }
}

fn check_browser(
    auth: &Auth,
    method: &Method,
    headers: &HeaderMap,
    authority: Option<&str>,
) -> Result<()> {
    let text = |name: header::HeaderName| {
        headers
            .get(&name)
            .map(|v| {
                v.to_str()
                    .map_err(|_| Error::forbidden(name.as_str(), "not ASCII"))
            })
            .transpose()
    };
    let host = text(header::HOST)?.or(authority);
    if auth.loopback_hosts {
        let name = host.map(host_of).unwrap_or_default();
        let literal = name.parse::<std::net::IpAddr>().is_ok();
        if !(literal || name.eq_ignore_ascii_case("localhost")) {
            return Err(Error::forbidden(
                "Host",
                format!(
                    "{name:?} is not this coordinator's address; without a token it answers \
                     only to localhost or an IP address"
                ),
            ));
        }
    }
    if matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS) {
        return Ok(());
    }
    if let Some(origin) = text(header::ORIGIN)? {
        let authority = origin.split_once("://").map(|(_, a)| a);
        if authority.is_none() || authority != host {
            return Err(Error::forbidden(
                "Origin",
                format!("a page from {origin} may not change this coordinator"),
            ));
        }
    }
    let has_body = headers.contains_key(header::TRANSFER_ENCODING)
        || text(header::CONTENT_LENGTH)?.is_some_and(|n| n != "0");
    match text(header::CONTENT_TYPE)? {
        Some(t)
            if t.split(';')
                .next()
                .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json")) =>
        {
            Ok(())
        }
        None if !has_body => Ok(()),
        other => Err(Error::UnsupportedMediaType(format!(
            "the body must be application/json, not {}",
            other.unwrap_or("untyped")
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        pairs
            .iter()
            .map(|(k, v)| (header::HeaderName::from_static(k), v.parse().unwrap()))
            .collect()
    }

    #[test]
    fn browsers_cannot_post_forms_or_cross_origin() {
        let open = Auth::new(None, false);
        let post = Method::POST;
        let json = [
            ("host", "127.0.0.1:8080"),
            ("content-type", "application/json"),
            ("content-length", "2"),
        ];
        assert!(check_browser(&open, &post, &headers(&json), None).is_ok());
        let form = [
            ("host", "127.0.0.1:8080"),
            ("content-type", "application/x-www-form-urlencoded"),
            ("content-length", "5"),
        ];
        assert!(matches!(
            check_browser(&open, &post, &headers(&form), None),
            Err(Error::UnsupportedMediaType(_))
        ));
        let untyped = [("host", "127.0.0.1:8080"), ("content-length", "5")];
        assert!(check_browser(&open, &post, &headers(&untyped), None).is_err());
        // curl -X POST with no body.
        assert!(check_browser(&open, &post, &headers(&[("host", "h:1")]), None).is_ok());
        let evil = [
            ("host", "127.0.0.1:8080"),
            ("origin", "http://evil.example"),
            ("content-type", "application/json"),
        ];
        let refused = check_browser(&open, &post, &headers(&evil), None).unwrap_err();
        assert!(refused.to_string().contains("evil.example"), "{refused}");
        let same = [
            ("host", "127.0.0.1:8080"),
            ("origin", "http://127.0.0.1:8080"),
            ("content-type", "application/json"),
        ];
        assert!(check_browser(&open, &post, &headers(&same), None).is_ok());
        assert!(check_browser(&open, &Method::GET, &headers(&evil), None).is_ok());
    }

    #[test]
    fn a_loopback_coordinator_without_a_token_answers_only_to_loopback_names() {
        let local = Auth::new(None, false).loopback_hosts_only(true);
        for host in [
            "127.0.0.1:8080",
            "localhost:8080",
            "[::1]:8080",
            "LOCALHOST",
        ] {
            assert!(
                check_browser(&local, &Method::GET, &headers(&[("host", host)]), None).is_ok(),
                "{host}"
            );
        }
        let rebound = check_browser(
            &local,
            &Method::GET,
            &headers(&[("host", "evil.example:8080")]),
            None,
        );
        assert!(rebound.is_err());
        // HTTP/2: no Host header, the URI's authority instead.
        let h2 = check_browser(
            &local,
            &Method::GET,
            &HeaderMap::new(),
            Some("127.0.0.1:8080"),
        );
        assert!(h2.is_ok());
    }

    #[test]
    fn only_the_exact_bearer_token_passes() {
        let auth = Auth::new(Some("s3cret".into()), false);
        assert!(auth.check(Some(b"Bearer s3cret")).is_ok());
        for bad in [
            &b"Bearer s3cre"[..],
            b"Bearer s3cret2",
            b"s3cret",
            b"bearer s3cret",
            b"",
        ] {
            assert!(
                auth.check(Some(bad)).is_err(),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
        assert!(auth.check(None).is_err());
        assert!(Auth::new(None, false).check(None).is_ok());
    }

    #[test]
    fn tokens_must_be_header_safe() {
        assert!(check_token("token", "a b".into()).is_err());
        assert!(check_token("token", String::new()).is_err());
        assert!(check_token("token", "abc-123".into()).is_ok());
    }
}
