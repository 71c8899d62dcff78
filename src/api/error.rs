//! The one HTTP error type. Every failure a handler returns becomes `{code, message}` JSON with a
//! status from one table ([`ErrorCode::status`]); `code` is stable and machine-readable, `message`
//! names the offending field for validation errors. Internal errors are logged with their cause and
//! answered with a generic message: database or file-system details never reach a client.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::store::StoreError;

/// Stable error codes of the API.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The request is malformed (not multipart, a part twice, unreadable body).
    BadRequest,
    /// A required part or field is missing; the message names it.
    MissingField,
    /// A part or field has a bad value; the message names it and says what is allowed.
    InvalidField,
    /// No API key, an unknown one, or a revoked one.
    Unauthorized,
    /// Unknown id, or an id that belongs to another fleet (indistinguishable on purpose).
    NotFound,
    /// The resource is in a state that does not allow the operation (retry a running job).
    Conflict,
    /// The result does not exist yet (metrics of a running job).
    NotReady,
    PayloadTooLarge,
    UnsupportedMediaType,
    /// The `Idempotency-Key` was used before for an upload with different content.
    IdempotencyKeyReused,
    /// This API key has as many uploads in flight as it may; retry when one has finished.
    TooManyRequests,
    /// The request took longer than the server allows (slow upload, slow client).
    RequestTimeout,
    /// The database is busy or unreachable; retrying later may succeed.
    Unavailable,
    /// Uploaded bytes do not match the SHA-256 (or size) declared for them.
    ChecksumMismatch,
    /// The resumable upload session expired; its bytes were removed.
    Gone,
    Internal,
}

impl ErrorCode {
    /// The code → status table.
    pub fn status(self) -> StatusCode {
        match self {
            ErrorCode::BadRequest | ErrorCode::MissingField | ErrorCode::InvalidField => {
                StatusCode::BAD_REQUEST
            }
            ErrorCode::Unauthorized => StatusCode::UNAUTHORIZED,
            ErrorCode::NotFound => StatusCode::NOT_FOUND,
            ErrorCode::Conflict | ErrorCode::NotReady => StatusCode::CONFLICT,
            ErrorCode::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ErrorCode::IdempotencyKeyReused => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorCode::TooManyRequests => StatusCode::TOO_MANY_REQUESTS,
            ErrorCode::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            ErrorCode::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::ChecksumMismatch => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorCode::Gone => StatusCode::GONE,
            ErrorCode::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

/// The JSON body of every error response.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorBody {
    pub code: ErrorCode,
    pub message: String,
}

/// An error a handler returns.
#[derive(Debug)]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
}

impl ApiError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// A bad value of `field` (`metadata.intrinsics.fx`, `frames`, …).
    pub fn invalid(field: &str, why: impl std::fmt::Display) -> Self {
        Self::new(ErrorCode::InvalidField, format!("{field}: {why}"))
    }

    pub fn missing(field: &str, what: impl std::fmt::Display) -> Self {
        Self::new(
            ErrorCode::MissingField,
            format!("{field}: required; {what}"),
        )
    }

    pub fn not_found(what: &str, id: impl std::fmt::Display) -> Self {
        Self::new(ErrorCode::NotFound, format!("{what} {id} not found"))
    }

    /// Logs `cause` and hides it from the client.
    pub fn internal(cause: impl std::fmt::Display) -> Self {
        tracing::error!(error = %cause, "internal error");
        Self::new(ErrorCode::Internal, "internal error; see the server log")
    }
}

impl From<StoreError> for ApiError {
    fn from(err: StoreError) -> Self {
        match &err {
            StoreError::NotFound { what, id } => ApiError::not_found(what, id),
            StoreError::IdempotencyMismatch { .. } => {
                ApiError::new(ErrorCode::IdempotencyKeyReused, err.to_string())
            }
            StoreError::InvalidTransition { .. } => {
                ApiError::new(ErrorCode::Conflict, err.to_string())
            }
            _ if err.is_retryable() => {
                tracing::warn!(error = %err, "database unavailable");
                ApiError::new(
                    ErrorCode::Unavailable,
                    "the database is busy; retry shortly",
                )
            }
            _ => ApiError::internal(err),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            code: self.code,
            message: self.message,
        };
        (self.code.status(), Json(body)).into_response()
    }
}
