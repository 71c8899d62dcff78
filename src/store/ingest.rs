//! Store half of fleet ingestion: resumable upload sessions, device camera profiles, webhooks and
//! their delivery log (tables of `migrations/*/0003_ingest.sql`). Written once in
//! [`ingest_sql!`] and instantiated per backend like `shared.rs`. Every read a client can cause
//! takes its [`Scope`]; a fleet never sees another fleet's sessions, devices or webhooks.
//!
//! Upload invariants the SQL keeps (the protocol around them lives in `crate::api::uploads`):
//! - `received` only grows, and only through [`Store::ack_upload`] by the session's current
//!   writer, after the bytes before it were fsynced;
//! - one writer at a time: [`Store::lock_upload`] takes the session for `writer` until
//!   `writer_until` (an expired writer — a crashed process — loses it to the next caller);
//! - an `open` session whose `expires_at` passed is moved to `expired` by
//!   [`Store::expire_uploads`], which returns its id so the caller deletes its bytes.

use serde::{Deserialize, Serialize};

use super::{Backend, Result, Store};
use crate::domain::{ClipId, JobId, Scope, UnixMillis, UploadId, WebhookId};

/// Which clip part an upload session carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UploadPart {
    Video,
    Frames,
}

impl UploadPart {
    pub fn as_str(&self) -> &'static str {
        match self {
            UploadPart::Video => "video",
            UploadPart::Frames => "frames",
        }
    }

    fn parse(text: &str) -> Result<Self> {
        match text {
            "video" => Ok(UploadPart::Video),
            "frames" => Ok(UploadPart::Frames),
            other => Err(super::shared::corrupt_value("upload part", other)),
        }
    }
}

/// Lifecycle of a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UploadState {
    Open,
    Committed,
    /// The assembled bytes did not match the declared size or SHA-256, or the clip was refused.
    Failed,
    Expired,
}

impl UploadState {
    pub fn as_str(&self) -> &'static str {
        match self {
            UploadState::Open => "open",
            UploadState::Committed => "committed",
            UploadState::Failed => "failed",
            UploadState::Expired => "expired",
        }
    }

    fn parse(text: &str) -> Result<Self> {
        match text {
            "open" => Ok(UploadState::Open),
            "committed" => Ok(UploadState::Committed),
            "failed" => Ok(UploadState::Failed),
            "expired" => Ok(UploadState::Expired),
            other => Err(super::shared::corrupt_value("upload state", other)),
        }
    }
}

/// A session to create.
#[derive(Debug, Clone)]
pub struct NewUpload {
    pub id: UploadId,
    pub fleet: Option<String>,
    pub part: UploadPart,
    /// Declared total size, bytes.
    pub size: u64,
    /// Declared SHA-256 of the whole clip, lower-case hex.
    pub sha256: String,
    /// The clip's `metadata` part (JSON), validated again at commit.
    pub metadata: serde_json::Value,
    pub expires_at: UnixMillis,
}

/// A stored session.
#[derive(Debug, Clone, PartialEq)]
pub struct UploadSession {
    pub id: UploadId,
    pub fleet: Option<String>,
    pub part: UploadPart,
    pub size: u64,
    pub sha256: String,
    pub metadata: serde_json::Value,
    /// The last acknowledged byte: the next chunk starts here.
    pub received: u64,
    pub state: UploadState,
    /// Whether a writer holds the session now.
    pub busy: bool,
    pub clip_id: Option<ClipId>,
    pub job_id: Option<JobId>,
    pub error: Option<String>,
    pub created_at: UnixMillis,
    pub updated_at: UnixMillis,
    pub expires_at: UnixMillis,
}

/// How a session ended, written by its writer.
#[derive(Debug, Clone)]
pub enum UploadEnd {
    Committed { clip: ClipId, job: JobId },
    Failed { error: String },
}

/// A device's camera profile (JSON of `crate::domain::spec::CameraSpec`).
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceCamera {
    pub device_id: String,
    pub camera: serde_json::Value,
    pub updated_at: UnixMillis,
}

/// A registered webhook: per job when `job_id` is set, else for every job of its fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct Webhook {
    pub id: WebhookId,
    pub fleet: Option<String>,
    pub job_id: Option<JobId>,
    pub url: String,
    pub secret: String,
    pub created_at: UnixMillis,
}

/// State of one delivery.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeliveryState {
    Pending,
    Delivered,
    Failed,
}

impl DeliveryState {
    pub fn as_str(&self) -> &'static str {
        match self {
            DeliveryState::Pending => "pending",
            DeliveryState::Delivered => "delivered",
            DeliveryState::Failed => "failed",
        }
    }

    fn parse(text: &str) -> Result<Self> {
        match text {
            "pending" => Ok(DeliveryState::Pending),
            "delivered" => Ok(DeliveryState::Delivered),
            "failed" => Ok(DeliveryState::Failed),
            other => Err(super::shared::corrupt_value("delivery state", other)),
        }
    }
}

/// One row of the delivery log.
#[derive(Debug, Clone, PartialEq)]
pub struct Delivery {
    pub id: uuid::Uuid,
    pub webhook_id: WebhookId,
    pub job_id: JobId,
    pub event: String,
    pub payload: serde_json::Value,
    pub state: DeliveryState,
    pub attempts: u32,
    pub next_at: UnixMillis,
    pub last_status: Option<u16>,
    pub last_error: Option<String>,
    pub created_at: UnixMillis,
    pub delivered_at: Option<UnixMillis>,
}

/// The outcome of one delivery attempt, recorded by [`Store::record_delivery_attempt`].
#[derive(Debug, Clone)]
pub struct AttemptOutcome {
    pub status: Option<u16>,
    pub error: Option<String>,
    /// `Some`: try again then; `None` with no error: delivered; `None` with an error: give up.
    pub retry_at: Option<UnixMillis>,
}

/// The fleet key of `device_cameras` (NOT NULL there: the back office's own devices are `''`).
fn device_fleet(scope: &Scope) -> String {
    scope.fleet().unwrap_or_default().to_owned()
}

macro_rules! upload_columns {
    () => {
        "id, fleet, part, size, sha256, metadata, received, state, writer_until, clip_id, job_id, \
         error, created_at, updated_at, expires_at"
    };
}
macro_rules! webhook_columns {
    () => {
        "id, fleet, job_id, url, secret, created_at"
    };
}
macro_rules! delivery_columns {
    () => {
        "id, webhook_id, job_id, event, payload, state, attempts, next_at, last_status, \
         last_error, created_at, delivered_at"
    };
}
pub(super) use {delivery_columns, upload_columns, webhook_columns};

type JsonValue = sqlx::types::Json<serde_json::Value>;

#[derive(Debug, sqlx::FromRow)]
pub(super) struct UploadRow {
    id: uuid::Uuid,
    fleet: Option<String>,
    part: String,
    size: i64,
    sha256: String,
    metadata: JsonValue,
    received: i64,
    state: String,
    writer_until: Option<i64>,
    clip_id: Option<uuid::Uuid>,
    job_id: Option<uuid::Uuid>,
    error: Option<String>,
    created_at: i64,
    updated_at: i64,
    expires_at: i64,
}

impl UploadRow {
    pub(super) fn into_session(self, now: UnixMillis) -> Result<UploadSession> {
        let bytes = |what, v: i64| {
            u64::try_from(v).map_err(|_| super::shared::corrupt_value(what, &v.to_string()))
        };
        Ok(UploadSession {
            id: UploadId::from_uuid(self.id),
            fleet: self.fleet,
            part: UploadPart::parse(&self.part)?,
            size: bytes("upload size", self.size)?,
            sha256: self.sha256,
            metadata: self.metadata.0,
            received: bytes("upload offset", self.received)?,
            state: UploadState::parse(&self.state)?,
            busy: self.writer_until.is_some_and(|t| t >= now.0),
            clip_id: self.clip_id.map(ClipId::from_uuid),
            job_id: self.job_id.map(JobId::from_uuid),
            error: self.error,
            created_at: UnixMillis(self.created_at),
            updated_at: UnixMillis(self.updated_at),
            expires_at: UnixMillis(self.expires_at),
        })
    }
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct WebhookRow {
    id: uuid::Uuid,
    fleet: Option<String>,
    job_id: Option<uuid::Uuid>,
    url: String,
    secret: String,
    created_at: i64,
}

impl WebhookRow {
    pub(super) fn into_webhook(self) -> Webhook {
        Webhook {
            id: WebhookId::from_uuid(self.id),
            fleet: self.fleet,
            job_id: self.job_id.map(JobId::from_uuid),
            url: self.url,
            secret: self.secret,
            created_at: UnixMillis(self.created_at),
        }
    }
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct DeliveryRow {
    id: uuid::Uuid,
    webhook_id: uuid::Uuid,
    job_id: uuid::Uuid,
    event: String,
    payload: JsonValue,
    state: String,
    attempts: i64,
    next_at: i64,
    last_status: Option<i64>,
    last_error: Option<String>,
    created_at: i64,
    delivered_at: Option<i64>,
}

impl DeliveryRow {
    pub(super) fn into_delivery(self) -> Result<Delivery> {
        Ok(Delivery {
            id: self.id,
            webhook_id: WebhookId::from_uuid(self.webhook_id),
            job_id: JobId::from_uuid(self.job_id),
            event: self.event,
            payload: self.payload.0,
            state: DeliveryState::parse(&self.state)?,
            attempts: u32::try_from(self.attempts).unwrap_or(u32::MAX),
            next_at: UnixMillis(self.next_at),
            last_status: self.last_status.and_then(|s| u16::try_from(s).ok()),
            last_error: self.last_error,
            created_at: UnixMillis(self.created_at),
            delivered_at: self.delivered_at.map(UnixMillis),
        })
    }
}

/// Implements the ingest operations on `$backend` (see `shared_sql!` for what a backend supplies;
/// only `pool` and `retryable_code` are used here).
macro_rules! ingest_sql {
    ($backend:ident) => {
        mod ingest_impl {
            use super::$backend;
            use sqlx::types::Json;
            use $crate::domain::{JobId, Scope, UnixMillis, UploadId, WebhookId};
            use $crate::store::ingest::{
                delivery_columns, upload_columns, webhook_columns, AttemptOutcome, DeliveryRow,
                NewUpload, UploadEnd, UploadRow, WebhookRow,
            };
            use $crate::store::{Result, StoreError};

            fn db(op: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError {
                move |source| StoreError::Database {
                    op,
                    retryable: $crate::store::shared::is_retryable(&source, $backend::retryable_code),
                    source,
                }
            }

            impl $backend {
                pub(in $crate::store) async fn insert_upload(&self, u: &NewUpload, now: UnixMillis) -> Result<UploadRow> {
                    sqlx::query_as(concat!(
                        "INSERT INTO upload_sessions (id, fleet, part, size, sha256, metadata, received, \
                         state, created_at, updated_at, expires_at) VALUES ($1, $2, $3, $4, $5, $6, 0, \
                         'open', $7, $7, $8) RETURNING ", upload_columns!()))
                        .bind(u.id.as_uuid())
                        .bind(&u.fleet)
                        .bind(u.part.as_str())
                        .bind($crate::store::shared::i64_from(u.size))
                        .bind(&u.sha256)
                        .bind(Json(&u.metadata))
                        .bind(now.0)
                        .bind(u.expires_at.0)
                        .fetch_one(&self.pool)
                        .await
                        .map_err(db("create_upload"))
                }

                pub(in $crate::store) async fn select_upload(&self, scope: &Scope, id: UploadId) -> Result<Option<UploadRow>> {
                    sqlx::query_as(concat!("SELECT ", upload_columns!(),
                        " FROM upload_sessions WHERE id = $1 AND ($2 IS NULL OR fleet = $2)"))
                        .bind(id.as_uuid())
                        .bind(scope.fleet())
                        .fetch_optional(&self.pool)
                        .await
                        .map_err(db("get_upload"))
                }

                pub(in $crate::store) async fn lock_upload(
                    &self, scope: &Scope, id: UploadId, writer: &str, until: UnixMillis, now: UnixMillis,
                ) -> Result<Option<UploadRow>> {
                    sqlx::query_as(concat!(
                        "UPDATE upload_sessions SET writer = $3, writer_until = $4, updated_at = $5 \
                         WHERE id = $1 AND ($2 IS NULL OR fleet = $2) AND state = 'open' \
                         AND (writer IS NULL OR writer_until < $5) RETURNING ", upload_columns!()))
                        .bind(id.as_uuid())
                        .bind(scope.fleet())
                        .bind(writer)
                        .bind(until.0)
                        .bind(now.0)
                        .fetch_optional(&self.pool)
                        .await
                        .map_err(db("lock_upload"))
                }

                pub(in $crate::store) async fn ack_upload(
                    &self, id: UploadId, writer: &str, received: u64, expires_at: UnixMillis, now: UnixMillis,
                ) -> Result<bool> {
                    let rows = sqlx::query(
                        "UPDATE upload_sessions SET received = $3, writer = NULL, writer_until = NULL, \
                         updated_at = $4, expires_at = $5 WHERE id = $1 AND writer = $2 AND state = 'open' \
                         AND received <= $3")
                        .bind(id.as_uuid())
                        .bind(writer)
                        .bind($crate::store::shared::i64_from(received))
                        .bind(now.0)
                        .bind(expires_at.0)
                        .execute(&self.pool)
                        .await
                        .map_err(db("ack_upload"))?
                        .rows_affected();
                    Ok(rows == 1)
                }

                pub(in $crate::store) async fn end_upload(
                    &self, id: UploadId, writer: &str, end: &UploadEnd, now: UnixMillis,
                ) -> Result<bool> {
                    let (state, clip, job, error) = match end {
                        UploadEnd::Committed { clip, job } => ("committed", Some(clip.as_uuid()), Some(job.as_uuid()), None),
                        UploadEnd::Failed { error } => ("failed", None, None, Some(error.as_str())),
                    };
                    let rows = sqlx::query(
                        "UPDATE upload_sessions SET state = $3, clip_id = $4, job_id = $5, error = $6, \
                         writer = NULL, writer_until = NULL, updated_at = $7 \
                         WHERE id = $1 AND writer = $2 AND state = 'open'")
                        .bind(id.as_uuid())
                        .bind(writer)
                        .bind(state)
                        .bind(clip)
                        .bind(job)
                        .bind(error)
                        .bind(now.0)
                        .execute(&self.pool)
                        .await
                        .map_err(db("end_upload"))?
                        .rows_affected();
                    Ok(rows == 1)
                }

                pub(in $crate::store) async fn release_upload(&self, id: UploadId, writer: &str) -> Result<()> {
                    sqlx::query("UPDATE upload_sessions SET writer = NULL, writer_until = NULL \
                                 WHERE id = $1 AND writer = $2")
                        .bind(id.as_uuid())
                        .bind(writer)
                        .execute(&self.pool)
                        .await
                        .map_err(db("release_upload"))?;
                    Ok(())
                }

                pub(in $crate::store) async fn expire_uploads(&self, now: UnixMillis) -> Result<Vec<uuid::Uuid>> {
                    sqlx::query_scalar(
                        "UPDATE upload_sessions SET state = 'expired', updated_at = $1 \
                         WHERE state = 'open' AND expires_at < $1 \
                         AND (writer IS NULL OR writer_until < $1) RETURNING id")
                        .bind(now.0)
                        .fetch_all(&self.pool)
                        .await
                        .map_err(db("expire_uploads"))
                }

                pub(in $crate::store) async fn upsert_device_camera(
                    &self, fleet: &str, device: &str, camera: &serde_json::Value, now: UnixMillis,
                ) -> Result<()> {
                    sqlx::query(
                        "INSERT INTO device_cameras (fleet, device_id, camera, updated_at) \
                         VALUES ($1, $2, $3, $4) ON CONFLICT (fleet, device_id) \
                         DO UPDATE SET camera = excluded.camera, updated_at = excluded.updated_at")
                        .bind(fleet)
                        .bind(device)
                        .bind(Json(camera))
                        .bind(now.0)
                        .execute(&self.pool)
                        .await
                        .map_err(db("put_device_camera"))?;
                    Ok(())
                }

                pub(in $crate::store) async fn select_device_camera(
                    &self, fleet: &str, device: &str,
                ) -> Result<Option<(Json<serde_json::Value>, i64)>> {
                    sqlx::query_as(
                        "SELECT camera, updated_at FROM device_cameras WHERE fleet = $1 AND device_id = $2")
                        .bind(fleet)
                        .bind(device)
                        .fetch_optional(&self.pool)
                        .await
                        .map_err(db("get_device_camera"))
                }

                pub(in $crate::store) async fn insert_webhook(
                    &self, id: WebhookId, fleet: Option<&str>, job: Option<JobId>, url: &str, secret: &str,
                    now: UnixMillis,
                ) -> Result<WebhookRow> {
                    sqlx::query_as(concat!(
                        "INSERT INTO webhooks (id, fleet, job_id, url, secret, created_at) \
                         VALUES ($1, $2, $3, $4, $5, $6) RETURNING ", webhook_columns!()))
                        .bind(id.as_uuid())
                        .bind(fleet)
                        .bind(job.map(|j| j.as_uuid()))
                        .bind(url)
                        .bind(secret)
                        .bind(now.0)
                        .fetch_one(&self.pool)
                        .await
                        .map_err(db("create_webhook"))
                }

                pub(in $crate::store) async fn select_webhooks(&self, scope: &Scope) -> Result<Vec<WebhookRow>> {
                    sqlx::query_as(concat!("SELECT ", webhook_columns!(),
                        " FROM webhooks WHERE ($1 IS NULL OR fleet = $1) ORDER BY id"))
                        .bind(scope.fleet())
                        .fetch_all(&self.pool)
                        .await
                        .map_err(db("list_webhooks"))
                }

                /// Webhooks that hear about `job` of `fleet`: its own and its fleet's.
                pub(in $crate::store) async fn select_webhooks_for_job(
                    &self, fleet: Option<&str>, job: JobId,
                ) -> Result<Vec<WebhookRow>> {
                    sqlx::query_as(concat!("SELECT ", webhook_columns!(),
                        " FROM webhooks WHERE COALESCE(fleet, '') = COALESCE($1, '') \
                          AND (job_id IS NULL OR job_id = $2) ORDER BY id"))
                        .bind(fleet)
                        .bind(job.as_uuid())
                        .fetch_all(&self.pool)
                        .await
                        .map_err(db("webhooks_for_job"))
                }

                pub(in $crate::store) async fn insert_delivery(
                    &self, webhook: WebhookId, fleet: Option<&str>, job: JobId, event: &str,
                    payload: &serde_json::Value, now: UnixMillis,
                ) -> Result<bool> {
                    let rows = sqlx::query(
                        "INSERT INTO webhook_deliveries (id, webhook_id, fleet, job_id, event, payload, \
                         state, attempts, next_at, created_at) VALUES ($1, $2, $3, $4, $5, $6, 'pending', \
                         0, $7, $7) ON CONFLICT DO NOTHING")
                        .bind(uuid::Uuid::now_v7())
                        .bind(webhook.as_uuid())
                        .bind(fleet)
                        .bind(job.as_uuid())
                        .bind(event)
                        .bind(Json(payload))
                        .bind(now.0)
                        .execute(&self.pool)
                        .await
                        .map_err(db("enqueue_delivery"))?
                        .rows_affected();
                    Ok(rows == 1)
                }

                /// Pending deliveries due now; each is pushed `lease_ms` into the future so a
                /// second sender does not take it while this one tries.
                pub(in $crate::store) async fn take_due_deliveries(
                    &self, now: UnixMillis, lease_until: UnixMillis, limit: i64,
                ) -> Result<Vec<DeliveryRow>> {
                    sqlx::query_as(concat!(
                        "UPDATE webhook_deliveries SET next_at = $2 WHERE id IN (SELECT id FROM \
                         webhook_deliveries WHERE state = 'pending' AND next_at <= $1 ORDER BY next_at \
                         LIMIT $3) RETURNING ", delivery_columns!()))
                        .bind(now.0)
                        .bind(lease_until.0)
                        .bind(limit)
                        .fetch_all(&self.pool)
                        .await
                        .map_err(db("take_due_deliveries"))
                }

                pub(in $crate::store) async fn update_delivery(
                    &self, id: uuid::Uuid, outcome: &AttemptOutcome, now: UnixMillis,
                ) -> Result<()> {
                    let (state, next_at, delivered_at) = match (&outcome.retry_at, &outcome.error) {
                        (Some(at), _) => ("pending", at.0, None),
                        (None, None) => ("delivered", now.0, Some(now.0)),
                        (None, Some(_)) => ("failed", now.0, None),
                    };
                    sqlx::query(
                        "UPDATE webhook_deliveries SET state = $2, attempts = attempts + 1, next_at = $3, \
                         last_status = $4, last_error = $5, delivered_at = $6 WHERE id = $1")
                        .bind(id)
                        .bind(state)
                        .bind(next_at)
                        .bind(outcome.status.map(i64::from))
                        .bind(&outcome.error)
                        .bind(delivered_at)
                        .execute(&self.pool)
                        .await
                        .map_err(db("record_delivery"))?;
                    Ok(())
                }

                /// Queues `job.{status}` for every finished job a webhook hears about that finished
                /// after the webhook was created; the unique index keeps each event once.
                pub(in $crate::store) async fn insert_finished_job_events(&self, now: UnixMillis) -> Result<u64> {
                    Ok(sqlx::query(
                        "INSERT INTO webhook_deliveries (id, webhook_id, fleet, job_id, event, payload, \
                         state, attempts, next_at, created_at) \
                         SELECT $2, w.id, j.fleet, j.id, 'job.' || j.status, $3, 'pending', 0, $1, $1 \
                         FROM jobs j JOIN webhooks w ON COALESCE(w.fleet, '') = COALESCE(j.fleet, '') \
                         AND (w.job_id IS NULL OR w.job_id = j.id) \
                         WHERE j.status IN ('succeeded', 'failed', 'canceled') \
                         AND j.finished_at >= w.created_at \
                         AND NOT EXISTS (SELECT 1 FROM webhook_deliveries d WHERE d.webhook_id = w.id \
                         AND d.job_id = j.id) LIMIT 1 ON CONFLICT DO NOTHING")
                        .bind(now.0)
                        .bind(uuid::Uuid::now_v7())
                        .bind(Json(serde_json::json!({})))
                        .execute(&self.pool)
                        .await
                        .map_err(db("queue_finished_job_events"))?
                        .rows_affected())
                }

                pub(in $crate::store) async fn select_deliveries(
                    &self, scope: &Scope, webhook: WebhookId,
                ) -> Result<Vec<DeliveryRow>> {
                    sqlx::query_as(concat!("SELECT ", delivery_columns!(),
                        " FROM webhook_deliveries WHERE webhook_id = $1 AND ($2 IS NULL OR fleet = $2) \
                          ORDER BY id"))
                        .bind(webhook.as_uuid())
                        .bind(scope.fleet())
                        .fetch_all(&self.pool)
                        .await
                        .map_err(db("list_deliveries"))
                }
            }
        }
    };
}
pub(super) use ingest_sql;

/// Runs the same method on whichever backend this store has (the store's own `dispatch!` is
/// defined after the module declarations, out of this file's textual scope).
macro_rules! on_backend {
    ($self:ident . $method:ident ( $($arg:expr),* $(,)? )) => {
        match &*$self.backend {
            Backend::Sqlite(b) => b.$method($($arg),*).await,
            Backend::Postgres(b) => b.$method($($arg),*).await,
        }
    };
}

impl Store {
    pub async fn create_upload(&self, upload: &NewUpload) -> Result<UploadSession> {
        let now = self.now();
        on_backend!(self.insert_upload(upload, now))?.into_session(now)
    }

    pub async fn get_upload(&self, scope: &Scope, id: UploadId) -> Result<Option<UploadSession>> {
        let now = self.now();
        on_backend!(self.select_upload(scope, id))?
            .map(|row| row.into_session(now))
            .transpose()
    }

    /// Takes the session for `writer` until `until`; `None` when it is unknown to `scope`, not
    /// open, or held by a live writer (read it with [`Store::get_upload`] to tell which).
    pub async fn lock_upload(
        &self,
        scope: &Scope,
        id: UploadId,
        writer: &str,
        until: UnixMillis,
    ) -> Result<Option<UploadSession>> {
        let now = self.now();
        on_backend!(self.lock_upload(scope, id, writer, until, now))?
            .map(|row| row.into_session(now))
            .transpose()
    }

    /// Acknowledges bytes up to `received` and releases the writer; `false` when `writer` no
    /// longer holds the session (its lock expired and someone else took it).
    pub async fn ack_upload(
        &self,
        id: UploadId,
        writer: &str,
        received: u64,
        expires_at: UnixMillis,
    ) -> Result<bool> {
        let now = self.now();
        on_backend!(self.ack_upload(id, writer, received, expires_at, now))
    }

    /// Ends the session (committed or failed) if `writer` still holds it.
    pub async fn end_upload(&self, id: UploadId, writer: &str, end: &UploadEnd) -> Result<bool> {
        let now = self.now();
        on_backend!(self.end_upload(id, writer, end, now))
    }

    /// Lets go of the session without acknowledging anything.
    pub async fn release_upload(&self, id: UploadId, writer: &str) -> Result<()> {
        on_backend!(self.release_upload(id, writer))
    }

    /// Moves open sessions past their expiry (and not held by a live writer) to `expired`;
    /// returns their ids so the caller deletes their bytes.
    pub async fn expire_uploads(&self) -> Result<Vec<UploadId>> {
        let now = self.now();
        Ok(on_backend!(self.expire_uploads(now))?
            .into_iter()
            .map(UploadId::from_uuid)
            .collect())
    }

    /// Sets (or replaces) the camera profile of `device` in `scope`'s fleet.
    pub async fn put_device_camera(
        &self,
        scope: &Scope,
        device: &str,
        camera: &serde_json::Value,
    ) -> Result<DeviceCamera> {
        let now = self.now();
        on_backend!(self.upsert_device_camera(&device_fleet(scope), device, camera, now))?;
        Ok(DeviceCamera {
            device_id: device.to_owned(),
            camera: camera.clone(),
            updated_at: now,
        })
    }

    /// The camera profile of `device` in `scope`'s fleet (the back office's own devices for the
    /// back-office scope).
    pub async fn get_device_camera(
        &self,
        scope: &Scope,
        device: &str,
    ) -> Result<Option<DeviceCamera>> {
        Ok(
            on_backend!(self.select_device_camera(&device_fleet(scope), device))?.map(
                |(camera, updated_at)| DeviceCamera {
                    device_id: device.to_owned(),
                    camera: camera.0,
                    updated_at: UnixMillis(updated_at),
                },
            ),
        )
    }

    pub async fn create_webhook(
        &self,
        scope: &Scope,
        job: Option<JobId>,
        url: &str,
        secret: &str,
    ) -> Result<Webhook> {
        let now = self.now();
        Ok(on_backend!(self.insert_webhook(
            WebhookId::new(),
            scope.fleet(),
            job,
            url,
            secret,
            now
        ))?
        .into_webhook())
    }

    pub async fn list_webhooks(&self, scope: &Scope) -> Result<Vec<Webhook>> {
        Ok(on_backend!(self.select_webhooks(scope))?
            .into_iter()
            .map(WebhookRow::into_webhook)
            .collect())
    }

    /// Queues `event` of `job` for every webhook that hears about it (the job's own and its
    /// fleet's); an event already queued for a webhook is not queued twice. Returns how many
    /// deliveries were queued.
    pub async fn enqueue_job_event(
        &self,
        fleet: Option<&str>,
        job: JobId,
        event: &str,
        payload: &serde_json::Value,
    ) -> Result<u64> {
        let now = self.now();
        let hooks = on_backend!(self.select_webhooks_for_job(fleet, job))?;
        let mut queued = 0;
        for hook in hooks {
            let id = WebhookId::from_uuid(hook.id);
            if on_backend!(self.insert_delivery(id, fleet, job, event, payload, now))? {
                queued += 1;
            }
        }
        Ok(queued)
    }

    /// Queues the final-state event of every finished job for the webhooks that hear about it
    /// (one event per webhook and job, only for jobs that finished after the webhook was
    /// registered). Returns how many were queued. One row per statement, because each needs a
    /// fresh id; the caller loops until it returns 0.
    pub async fn queue_finished_job_events(&self) -> Result<u64> {
        let now = self.now();
        on_backend!(self.insert_finished_job_events(now))
    }

    /// Up to `limit` pending deliveries that are due, each held for `hold` (a sender that dies
    /// mid-attempt gives it back by timing out).
    pub async fn take_due_deliveries(
        &self,
        hold: std::time::Duration,
        limit: u32,
    ) -> Result<Vec<Delivery>> {
        let now = self.now();
        on_backend!(self.take_due_deliveries(now, now.plus(hold), i64::from(limit)))?
            .into_iter()
            .map(DeliveryRow::into_delivery)
            .collect()
    }

    pub async fn webhook(&self, id: WebhookId) -> Result<Option<Webhook>> {
        Ok(on_backend!(self.select_webhooks(&Scope::BackOffice))?
            .into_iter()
            .map(WebhookRow::into_webhook)
            .find(|w| w.id == id))
    }

    pub async fn record_delivery_attempt(
        &self,
        id: uuid::Uuid,
        outcome: &AttemptOutcome,
    ) -> Result<()> {
        let now = self.now();
        on_backend!(self.update_delivery(id, outcome, now))
    }

    /// The delivery log of a webhook, oldest first.
    pub async fn list_deliveries(
        &self,
        scope: &Scope,
        webhook: WebhookId,
    ) -> Result<Vec<Delivery>> {
        on_backend!(self.select_deliveries(scope, webhook))?
            .into_iter()
            .map(DeliveryRow::into_delivery)
            .collect()
    }
}
