//! The request guards around the router: an optional bearer token on every
//! mutating call, CORS for one configured origin, and a time limit on
//! ordinary requests.
//!
//! - **Token** ([`super::Config::token`]): `POST`, `PUT`, `PATCH` and
//!   `DELETE` need `Authorization: Bearer <token>` (compared in constant
//!   time), else 401 `unauthorized` with `WWW-Authenticate: Bearer`. Reads
//!   (including the frame stream, a `GET`) stay open.
//! - **CORS** ([`super::Config::cors_origin`]): an exact origin, or `*`. A
//!   preflight (`OPTIONS` with `Origin` and `Access-Control-Request-Method`)
//!   from it is answered 204 here; other responses to it carry
//!   `Access-Control-Allow-Origin`. Without the option no CORS header is sent
//!   (same-origin only, as the served client is).
//! - **Time limit** ([`super::Config::request_timeout`]): a request not
//!   answered in time gets 503 `timeout` with Retry-After. The long-lived
//!   streams (Server-Sent Events of a job, the WebSocket) are exempt.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::error::ApiError;

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn mutating(m: &Method) -> bool {
    matches!(*m, Method::POST | Method::PUT | Method::PATCH | Method::DELETE)
}

/// Whether `path` is a long-lived stream (no time limit).
fn streaming(path: &str) -> bool {
    path == "/v1/stream" || (path.starts_with("/v1/jobs/") && path.ends_with("/events"))
}

/// The guards, as one middleware.
pub async fn guard(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let origin = req.headers().get(header::ORIGIN).cloned();
    let allowed = match (&s.config.cors_origin, &origin) {
        (Some(c), Some(o)) => (c == "*" || o.as_bytes() == c.as_bytes()).then(|| o.clone()),
        _ => None,
    };
    if req.method() == Method::OPTIONS
        && allowed.is_some()
        && req.headers().contains_key(header::ACCESS_CONTROL_REQUEST_METHOD)
    {
        let mut r = StatusCode::NO_CONTENT.into_response();
        let h = r.headers_mut();
        h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, allowed.clone().unwrap());
        h.insert(header::ACCESS_CONTROL_ALLOW_METHODS, HeaderValue::from_static("GET, POST, OPTIONS"));
        h.insert(
            header::ACCESS_CONTROL_ALLOW_HEADERS,
            HeaderValue::from_static("authorization, content-type, accept, if-none-match, x-request-id"),
        );
        h.insert(header::ACCESS_CONTROL_MAX_AGE, HeaderValue::from_static("600"));
        h.insert(header::VARY, HeaderValue::from_static("origin"));
        return r;
    }
    let mut resp = if let Some(token) = s.config.token.as_deref().filter(|_| mutating(req.method())) {
        let given = req.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| {
            let (scheme, rest) = v.split_once(' ')?;
            scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
        });
        if given.is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes())) {
            run(&s, req, next).await
        } else {
            let mut r = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this call changes the service: send Authorization: Bearer <token>",
            )
            .into_response();
            r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            r
        }
    } else {
        run(&s, req, next).await
    };
    if let Some(o) = allowed {
        let h = resp.headers_mut();
        h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, o);
        h.insert(
            header::ACCESS_CONTROL_EXPOSE_HEADERS,
            HeaderValue::from_static("etag, location, retry-after, server-timing, x-request-id"),
        );
        h.append(header::VARY, HeaderValue::from_static("origin"));
    }
    resp
}

async fn run(s: &AppState, req: Request, next: Next) -> Response {
    if streaming(req.uri().path()) {
        return next.run(req).await;
    }
    let limit = s.config.request_timeout;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "timeout",
            format!("the request was not answered within {} ms", limit.as_millis()),
        )
        .retry_after(1)
        .into_response(),
    }
}
