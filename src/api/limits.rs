//! Request limits of the API, besides the upload body limit (`DefaultBodyLimit` on `POST /clips`):
//! a wall-clock timeout per request (a longer one for uploads, which stream big bodies over slow
//! links) and a cap on the uploads one API key may have in flight at once. Each refusal is the
//! one JSON error shape of `error.rs` (`408 request_timeout`, `429 too_many_requests`).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::error::{ApiError, ErrorCode};
use crate::domain::KeyId;

use crate::config::{
    DEFAULT_MAX_UPLOADS_PER_KEY, DEFAULT_REQUEST_TIMEOUT_SECS, DEFAULT_UPLOAD_TIMEOUT_SECS,
};

/// The limits a router applies.
#[derive(Debug, Clone)]
pub struct ApiLimits {
    pub request_timeout: Duration,
    pub upload_timeout: Duration,
    pub max_uploads_per_key: usize,
}

impl Default for ApiLimits {
    fn default() -> Self {
        Self {
            request_timeout: Duration::from_secs(DEFAULT_REQUEST_TIMEOUT_SECS),
            upload_timeout: Duration::from_secs(DEFAULT_UPLOAD_TIMEOUT_SECS),
            max_uploads_per_key: DEFAULT_MAX_UPLOADS_PER_KEY,
        }
    }
}

/// Middleware: answers `408 request_timeout` when the inner service has not produced a response
/// within the duration given as its state. A streamed response body (`/events`) is not covered:
/// the limit ends when the headers are ready.
pub async fn timeout_after(State(limit): State<Duration>, req: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(response) => response,
        Err(_) => ApiError::new(
            ErrorCode::RequestTimeout,
            format!(
                "the request took longer than {} s and was stopped",
                limit.as_secs_f64()
            ),
        )
        .into_response(),
    }
}

/// In-flight uploads per API key: one semaphore per key that has uploaded, created on first use.
/// The map holds one small entry per key ever seen by this process (keys are few).
#[derive(Debug)]
pub struct UploadSlots {
    per_key: usize,
    by_key: Mutex<HashMap<KeyId, Arc<Semaphore>>>,
}

impl UploadSlots {
    pub fn new(per_key: usize) -> Self {
        Self {
            per_key: per_key.max(1),
            by_key: Mutex::default(),
        }
    }

    /// A slot for one upload by `key`, released when the permit drops; `429` when all are taken.
    pub fn try_acquire(&self, key: KeyId) -> Result<OwnedSemaphorePermit, ApiError> {
        let semaphore = {
            let mut map = self.by_key.lock().unwrap_or_else(|p| p.into_inner());
            Arc::clone(
                map.entry(key)
                    .or_insert_with(|| Arc::new(Semaphore::new(self.per_key))),
            )
        };
        semaphore.try_acquire_owned().map_err(|_| {
            ApiError::new(
                ErrorCode::TooManyRequests,
                format!(
                    "API key {key} already has {} uploads in flight, the most allowed; \
                     retry when one has finished",
                    self.per_key
                ),
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upload_slots_are_per_key_and_come_back_when_released() {
        let slots = UploadSlots::new(1);
        let (a, b) = (KeyId::new(), KeyId::new());
        let held = slots.try_acquire(a).expect("first");
        let refused = slots.try_acquire(a).expect_err("second of the same key");
        assert_eq!(refused.code, ErrorCode::TooManyRequests);
        assert!(slots.try_acquire(b).is_ok(), "other keys are not affected");
        drop(held);
        assert!(slots.try_acquire(a).is_ok(), "released slots are reusable");
    }
}
