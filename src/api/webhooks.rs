//! Webhooks of a fleet (every job of it) or of one job: register, list, read the delivery log.
//! Deliveries themselves are `crate::webhooks` (signed, retried with back-off).

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::jobs::load_job;
use super::time::rfc3339_from_millis;
use super::AppState;
use crate::domain::WebhookId;
use crate::store::Webhook;

/// Shortest accepted secret, characters.
pub const MIN_SECRET_LEN: usize = 16;

/// Body of `POST /webhooks`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateWebhook {
    /// `http://host[:port]/path` that receives `POST`s.
    pub url: String,
    /// Only this job's events; omitted: every job of the caller's fleet.
    pub job_id: Option<Uuid>,
    /// HMAC key of the `Dashpose-Signature` header (at least 16 characters); generated when
    /// omitted.
    pub secret: Option<String>,
}

/// A registered webhook. `secret` is shown only in the answer to its creation.
#[derive(Debug, Serialize, ToSchema)]
pub struct WebhookView {
    pub id: Uuid,
    pub url: String,
    pub job_id: Option<Uuid>,
    pub secret: Option<String>,
    pub created_at: String,
}

fn webhook_view(w: &Webhook, with_secret: bool) -> WebhookView {
    WebhookView {
        id: w.id.as_uuid(),
        url: w.url.clone(),
        job_id: w.job_id.map(|j| j.as_uuid()),
        secret: with_secret.then(|| w.secret.clone()),
        created_at: rfc3339_from_millis(w.created_at),
    }
}

/// One attempt-carrying row of the delivery log.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeliveryView {
    pub id: Uuid,
    pub job_id: Uuid,
    /// `job.succeeded`, `job.failed` or `job.canceled`.
    pub event: String,
    /// `pending`, `delivered` or `failed` (out of attempts).
    pub state: String,
    pub attempts: u32,
    pub next_attempt_at: Option<String>,
    pub last_status: Option<u16>,
    pub last_error: Option<String>,
    pub delivered_at: Option<String>,
}

/// Register a webhook for the caller's fleet or one of its jobs.
#[utoipa::path(post, path = "/webhooks", tag = "webhooks", request_body = CreateWebhook,
    responses((status = 201, body = WebhookView),
        (status = 400, body = ErrorBody, description = "bad url or secret"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody, description = "unknown job")))]
pub async fn create_webhook(
    State(state): State<AppState>,
    caller: Caller,
    body: Bytes,
) -> Result<(StatusCode, Json<WebhookView>), ApiError> {
    let de = &mut serde_json::Deserializer::from_slice(&body);
    let request: CreateWebhook = serde_path_to_error::deserialize(de)
        .map_err(|e| ApiError::invalid(&format!("body.{}", e.path()), e.into_inner()))?;
    crate::webhooks::parse_http_url(&request.url).map_err(|e| ApiError::invalid("url", e))?;
    let job = match request.job_id {
        Some(id) => Some(load_job(&state, &caller, &id.to_string()).await?.id),
        None => None,
    };
    let secret = match request.secret {
        Some(s) if s.chars().count() < MIN_SECRET_LEN => {
            return Err(ApiError::invalid(
                "secret",
                format!("must be at least {MIN_SECRET_LEN} characters"),
            ))
        }
        Some(s) => s,
        None => crate::domain::tenancy::new_token(),
    };
    let hook = state
        .store
        .create_webhook(&caller.scope, job, &request.url, &secret)
        .await?;
    Ok((StatusCode::CREATED, Json(webhook_view(&hook, true))))
}

/// The caller's webhooks.
#[utoipa::path(get, path = "/webhooks", tag = "webhooks",
    responses((status = 200, body = Vec<WebhookView>), (status = 401, body = ErrorBody)))]
pub async fn list_webhooks(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<Vec<WebhookView>>, ApiError> {
    let hooks = state.store.list_webhooks(&caller.scope).await?;
    Ok(Json(hooks.iter().map(|w| webhook_view(w, false)).collect()))
}

/// The delivery log of a webhook, oldest first.
#[utoipa::path(get, path = "/webhooks/{id}/deliveries", tag = "webhooks",
    params(("id" = Uuid, Path, description = "webhook id")),
    responses((status = 200, body = Vec<DeliveryView>), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn list_deliveries(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<Vec<DeliveryView>>, ApiError> {
    let id: WebhookId = id
        .parse()
        .map_err(|_| ApiError::not_found("webhook", &id))?;
    let visible = state
        .store
        .list_webhooks(&caller.scope)
        .await?
        .iter()
        .any(|w| w.id == id);
    if !visible {
        return Err(ApiError::not_found("webhook", id));
    }
    let log = state.store.list_deliveries(&caller.scope, id).await?;
    Ok(Json(
        log.iter()
            .map(|d| DeliveryView {
                id: d.id,
                job_id: d.job_id.as_uuid(),
                event: d.event.clone(),
                state: d.state.as_str().to_owned(),
                attempts: d.attempts,
                next_attempt_at: (d.state == crate::store::DeliveryState::Pending)
                    .then(|| rfc3339_from_millis(d.next_at)),
                last_status: d.last_status,
                last_error: d.last_error.clone(),
                delivered_at: d.delivered_at.map(rfc3339_from_millis),
            })
            .collect(),
    ))
}
