//! The one error type of the HTTP API: an RFC 9457 problem document
//! (`application/problem+json`) with a stable `code` and, where one field
//! is at fault, its name. Internal detail (store and i/o errors) is logged,
//! not sent.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// A problem document.
#[derive(Debug, Clone, Serialize)]
pub struct ApiError {
    /// A URI naming the problem type (stable: `/problems/<code>`).
    #[serde(rename = "type")]
    pub type_uri: String,
    /// A short summary of the problem type.
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// What went wrong this time, for a person.
    pub detail: String,
    /// Stable machine-readable code, e.g. `invalid_field`.
    pub code: &'static str,
    /// The offending field or parameter, where one is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// Seconds to wait before retrying (429 and 503); also sent as `Retry-After`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retry_after: Option<u64>,
}

impl ApiError {
    /// A problem with `status`, stable `code` and a `detail` message.
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> ApiError {
        ApiError {
            type_uri: format!("/problems/{code}"),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail: detail.into(),
            code,
            field: None,
            retry_after: None,
        }
    }

    /// Names the offending field.
    pub fn field(mut self, f: impl Into<String>) -> ApiError {
        self.field = Some(f.into());
        self
    }

    /// Adds a `Retry-After`.
    pub fn retry_after(mut self, s: u64) -> ApiError {
        self.retry_after = Some(s);
        self
    }

    /// 400 `bad_request`-family errors.
    pub fn bad_request(code: &'static str, detail: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, code, detail)
    }

    /// 422: the request is well-formed but a value breaks a rule.
    pub fn invalid(code: &'static str, detail: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, code, detail)
    }

    /// 404 for an unknown id of `what`.
    pub fn not_found(what: &str, id: &str) -> ApiError {
        let shown: String = id.chars().take(80).collect();
        ApiError::new(StatusCode::NOT_FOUND, "not_found", format!("no {what} {shown:?}"))
    }

    /// 500: logged with its cause; the client sees only that it happened.
    pub fn internal(cause: impl std::fmt::Display) -> ApiError {
        tracing::error!(error = %cause, "internal error");
        ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error; it has been logged")
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}: {}", self.status, self.code, self.detail)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = serde_json::to_vec(&self).unwrap_or_default();
        let mut r = (status, body).into_response();
        let h = r.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        if let Some(s) = self.retry_after {
            h.insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        r
    }
}

impl From<super::store::StoreError> for ApiError {
    fn from(e: super::store::StoreError) -> Self {
        match e {
            super::store::StoreError::Missing(id) => ApiError::not_found("asset", &id),
            // The request is sound; a stored asset it needs is not. 409:
            // it conflicts with the state of the store, and the detail says
            // how to repair it (the same bytes again, or the job again).
            super::store::StoreError::Corrupt(id) => ApiError::new(
                StatusCode::CONFLICT,
                "checksum_mismatch",
                format!(
                    "stored asset {id} is damaged (its bytes do not match its id): upload the original bytes \
                     again, or re-run the job that made it"
                ),
            ),
            e => ApiError::internal(e),
        }
    }
}
