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
        }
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

#[cfg(test)]
mod tests {
    use super::*;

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
