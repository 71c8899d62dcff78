//! Resumable uploads for links that drop: create a session, send the clip in chunks at offsets,
//! resume from the last acknowledged byte after any cut, commit. The protocol:
//!
//! ```text
//! POST /uploads {size, sha256, part, metadata, telemetry?}  → 201 {id, offset: 0, …}, Location /uploads/{id}
//! PUT  /uploads/{id}   Upload-Offset: N, body = bytes N..  [Upload-Chunk-SHA256: hex]
//!                                               → 200 {offset: M}, Upload-Offset: M
//! HEAD /uploads/{id} (or GET)                   → Upload-Offset: M  (where to resume)
//! POST /uploads/{id}/commit                     → 202 {clip_id, job_id}, as POST /clips
//! ```
//!
//! - A chunk must start at the acknowledged offset (`409 conflict` otherwise; HEAD says where).
//! - A chunk cut off mid-body keeps the bytes that arrived (fsynced, then acknowledged), unless it
//!   carried `Upload-Chunk-SHA256`: a checksummed chunk is acknowledged whole or not at all, and
//!   one whose bytes do not match is refused (`422 checksum_mismatch`).
//! - Commit checks the assembled size and SHA-256 against the declared ones; a mismatch fails the
//!   session and removes its bytes (`422 checksum_mismatch`). A committed session answers its
//!   clip and job again on a repeated commit (the clip is created with the idempotency key
//!   `upload:{id}`, so a commit that crashed after the clip transaction finds the same clip).
//! - A session with no acknowledged chunk for [`crate::ingest::UPLOAD_TTL`] expires; its bytes are
//!   removed and it answers `410 gone`.
//!
//! - `telemetry` (optional) is the text of a GPX or NMEA side file, as the `telemetry` part of
//!   `POST /clips`: kept beside the session's bytes (`crate::ingest::ChunkStore::side_path`) and
//!   handed to the clip at commit; it goes with the session's bytes when the session ends.
//!
//! One writer at a time per session, across API processes: a chunk or commit takes the session in
//! the store (`Store::lock_upload`) for the upload timeout; a second one meanwhile is `409`.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures::StreamExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;
use uuid::Uuid;

use super::auth::Caller;
use super::clips::{
    accept_clip, created_response, resolve_metadata, Parts, MAX_METADATA_BYTES, MAX_TELEMETRY_BYTES,
};
use super::error::{ApiError, ErrorBody, ErrorCode};
use super::metadata::ClipMetadata;
use super::time::rfc3339_from_millis;
use super::views::CreatedView;
use super::AppState;
use crate::domain::spec::ClipSource;
use crate::domain::tenancy::hex;
use crate::domain::{ClipId, JobId, Scope, UploadId};
use crate::ingest::{ChunkStore, IngestError, MAX_CHUNK_BYTES, UPLOAD_TTL};
use crate::store::{NewUpload, UploadEnd, UploadPart, UploadSession, UploadState};

/// Offset a chunk starts at (request) / the acknowledged offset (response).
pub const UPLOAD_OFFSET: &str = "upload-offset";
/// Declared total size (response).
pub const UPLOAD_LENGTH: &str = "upload-length";
/// Optional SHA-256 (hex) of one chunk's bytes (request).
pub const UPLOAD_CHUNK_SHA256: &str = "upload-chunk-sha256";
/// Extra time a writer holds a session beyond the upload timeout, so the lock outlives the
/// request it belongs to even on a slow host.
const WRITER_GRACE: std::time::Duration = std::time::Duration::from_secs(30);

/// Largest body of `POST /uploads`: the metadata and a side file, JSON-escaped (quotes and
/// backslashes at most double a text's length).
pub const MAX_CREATE_BODY_BYTES: usize = MAX_METADATA_BYTES + 2 * MAX_TELEMETRY_BYTES;

/// Body of `POST /uploads`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateUpload {
    /// Total bytes of the clip file.
    pub size: u64,
    /// SHA-256 of the whole clip file, hex.
    pub sha256: String,
    /// `video` (default) or `frames` (a zip/tar of frames).
    #[schema(value_type = Option<String>)]
    pub part: Option<UploadPart>,
    /// As the `metadata` part of `POST /clips`; validated now and again at commit.
    #[schema(value_type = ClipMetadata)]
    pub metadata: serde_json::Value,
    /// The text of a GPX or NMEA side file (at most 16 MiB), as the `telemetry` part of
    /// `POST /clips`; videos only.
    pub telemetry: Option<String>,
}

/// A resumable upload session.
#[derive(Debug, Serialize, ToSchema)]
pub struct UploadView {
    pub id: Uuid,
    /// `video` or `frames`.
    pub part: String,
    pub size: u64,
    pub sha256: String,
    /// The last acknowledged byte: the next chunk starts here.
    pub offset: u64,
    /// `open`, `committed`, `failed` or `expired`.
    pub state: String,
    /// A chunk or commit is in flight.
    pub busy: bool,
    pub max_chunk_bytes: u64,
    pub expires_at: String,
    pub clip_id: Option<Uuid>,
    pub job_id: Option<Uuid>,
    /// Why the session failed.
    pub error: Option<String>,
}

fn upload_view(s: &UploadSession) -> UploadView {
    UploadView {
        id: s.id.as_uuid(),
        part: s.part.as_str().to_owned(),
        size: s.size,
        sha256: s.sha256.clone(),
        offset: s.received,
        state: s.state.as_str().to_owned(),
        busy: s.busy,
        max_chunk_bytes: MAX_CHUNK_BYTES,
        expires_at: rfc3339_from_millis(s.expires_at),
        clip_id: s.clip_id.map(|c| c.as_uuid()),
        job_id: s.job_id.map(|j| j.as_uuid()),
        error: s.error.clone(),
    }
}

/// The view as JSON with the offset and length headers (what HEAD reads).
fn session_response(status: StatusCode, s: &UploadSession) -> Response {
    let mut response = (status, Json(upload_view(s))).into_response();
    let headers = response.headers_mut();
    headers.insert(UPLOAD_OFFSET, HeaderValue::from(s.received));
    headers.insert(UPLOAD_LENGTH, HeaderValue::from(s.size));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    response
}

fn upload_id(id: &str) -> Result<UploadId, ApiError> {
    id.parse().map_err(|_| ApiError::not_found("upload", id))
}

fn sha256_hex(field: &str, value: &str) -> Result<String, ApiError> {
    let v = value.trim().to_ascii_lowercase();
    if v.len() == 64 && v.bytes().all(|b| b.is_ascii_hexdigit()) {
        Ok(v)
    } else {
        Err(ApiError::invalid(
            field,
            "must be 64 hex digits (a SHA-256)",
        ))
    }
}

fn ingest_error(err: IngestError) -> ApiError {
    match err {
        IngestError::Store(e) => e.into(),
        lost @ IngestError::Lost { .. } => ApiError::new(ErrorCode::Conflict, lost.to_string()),
        other => ApiError::internal(other),
    }
}

/// Why a session could not be taken: unknown, over, or busy.
async fn not_writable(state: &AppState, caller: &Caller, id: UploadId) -> ApiError {
    match state.store.get_upload(&caller.scope, id).await {
        Err(e) => e.into(),
        Ok(None) => ApiError::not_found("upload", id),
        Ok(Some(s)) => match s.state {
            UploadState::Expired => ApiError::new(
                ErrorCode::Gone,
                format!("upload {id} expired and its bytes were removed; start a new upload"),
            ),
            UploadState::Committed => ApiError::new(
                ErrorCode::Conflict,
                format!("upload {id} is already committed"),
            ),
            UploadState::Failed => ApiError::new(
                ErrorCode::Conflict,
                format!(
                    "upload {id} failed ({}); start a new upload",
                    s.error.unwrap_or_default()
                ),
            ),
            UploadState::Open => ApiError::new(
                ErrorCode::Conflict,
                format!(
                    "another chunk or commit of upload {id} is in flight; retry when it is done \
                     (acknowledged offset {})",
                    s.received
                ),
            ),
        },
    }
}

/// Takes the session for this request: `(writer token, session)`.
async fn take(
    state: &AppState,
    caller: &Caller,
    id: UploadId,
) -> Result<(String, UploadSession), ApiError> {
    let writer = Uuid::now_v7().to_string();
    let until = state
        .store
        .now()
        .plus(state.limits.upload_timeout + WRITER_GRACE);
    match state
        .store
        .lock_upload(&caller.scope, id, &writer, until)
        .await?
    {
        Some(session) => Ok((writer, session)),
        None => Err(not_writable(state, caller, id).await),
    }
}

/// Ends a session as failed and removes its bytes; the error to answer is `err`.
async fn fail_session(state: &AppState, id: UploadId, writer: &str, err: ApiError) -> ApiError {
    let end = UploadEnd::Failed {
        error: err.message.clone(),
    };
    if let Err(e) = state.store.end_upload(id, writer, &end).await {
        return e.into();
    }
    if let Err(e) = ChunkStore::of(&state.blobs).remove(id).await {
        tracing::warn!(error = %e, upload = %id, "failed upload: bytes not removed");
    }
    err
}

/// Start a resumable upload: declare the clip's size, SHA-256 and metadata.
///
/// The protocol, for links that drop: (1) `POST /uploads` → `201`, the session's `id`, offset 0;
/// (2) `PUT /uploads/{id}` with `Upload-Offset: N` (the acknowledged offset) and bytes N.. as the
/// body, in chunks of at most `max_chunk_bytes`; a cut body keeps what arrived unless the chunk
/// carried `Upload-Chunk-SHA256` (then it is acknowledged whole or not at all, and a mismatch is
/// `422 checksum_mismatch`); (3) after any cut, `HEAD /uploads/{id}` (header `Upload-Offset`) or
/// `GET` says where to resume; (4) `POST /uploads/{id}/commit` checks the size and SHA-256 of the
/// assembled bytes and accepts the clip exactly as `POST /clips` (`202`, same body); repeated,
/// it answers the same clip and job. Sessions without an acknowledged chunk for 24 h expire
/// (`410 gone`) and their bytes are removed.
#[utoipa::path(post, path = "/uploads", tag = "uploads", request_body = CreateUpload,
    responses(
        (status = 201, body = UploadView, description = "created; `Location` is the session",
            headers(("Location" = String, description = "/uploads/{id}"))),
        (status = 400, body = ErrorBody, description = "a missing or invalid field, named in `message` (the metadata is validated as for POST /clips)"),
        (status = 401, body = ErrorBody), (status = 413, body = ErrorBody, description = "size exceeds the upload limit")))]
pub async fn create_upload(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<axum::body::Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    // The body limit's rejection is plain text from axum; every error here is `{code, message}`.
    let body = body.map_err(|err| match err.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!("body: larger than {MAX_CREATE_BODY_BYTES} bytes"),
        ),
        s if s.is_server_error() => ApiError::internal(err.body_text()),
        _ => ApiError::new(ErrorCode::BadRequest, format!("body: {}", err.body_text())),
    })?;
    let de = &mut serde_json::Deserializer::from_slice(&body);
    let request: CreateUpload = serde_path_to_error::deserialize(de)
        .map_err(|e| ApiError::invalid(&format!("body.{}", e.path()), e.into_inner()))?;
    if request.size == 0 {
        return Err(ApiError::invalid("size", "must be at least 1 byte"));
    }
    if request.size > state.max_upload_bytes {
        return Err(ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!(
                "size: {} bytes exceeds the upload limit of {} bytes",
                request.size, state.max_upload_bytes
            ),
        ));
    }
    let sha256 = sha256_hex("sha256", &request.sha256)?;
    let part = request.part.unwrap_or(UploadPart::Video);
    let metadata = serde_json::to_vec(&request.metadata).map_err(ApiError::internal)?;
    // Zip or tar is known only from the bytes; both validate the metadata alike.
    let source = match part {
        UploadPart::Video => ClipSource::Video,
        UploadPart::Frames => ClipSource::Zip,
    };
    resolve_metadata(&state, &caller, &metadata, source).await?;
    let id = UploadId::new();
    let chunks = ChunkStore::of(&state.blobs);
    if let Some(text) = &request.telemetry {
        if text.len() > MAX_TELEMETRY_BYTES {
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!(
                    "telemetry: {} bytes, larger than {MAX_TELEMETRY_BYTES} bytes",
                    text.len()
                ),
            ));
        }
        if part != UploadPart::Video {
            return Err(ApiError::invalid(
                "telemetry",
                "only with a video part: frame archives have no clock to align GPS to",
            ));
        }
        chunks
            .put_side_file(id, text.as_bytes())
            .await
            .map_err(ingest_error)?;
    }
    let new = NewUpload {
        id,
        fleet: caller.fleet(),
        part,
        size: request.size,
        sha256,
        metadata: request.metadata,
        expires_at: state.store.now().plus(UPLOAD_TTL),
    };
    let session = match state.store.create_upload(&new).await {
        Ok(session) => session,
        Err(e) => {
            let _ = chunks.remove(id).await;
            return Err(e.into());
        }
    };
    let mut response = session_response(StatusCode::CREATED, &session);
    let location =
        HeaderValue::from_str(&format!("/uploads/{}", session.id)).map_err(ApiError::internal)?;
    response.headers_mut().insert(header::LOCATION, location);
    Ok(response)
}

/// Where an upload stands: the acknowledged offset to resume from (also as `Upload-Offset` on
/// `HEAD`), its state, and its clip and job once committed.
#[utoipa::path(get, path = "/uploads/{id}", tag = "uploads",
    params(("id" = Uuid, Path, description = "upload id")),
    responses(
        (status = 200, body = UploadView, headers(
            ("Upload-Offset" = u64, description = "the last acknowledged byte"),
            ("Upload-Length" = u64, description = "the declared size"))),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = upload_id(&id)?;
    let session = state
        .store
        .get_upload(&caller.scope, id)
        .await?
        .ok_or_else(|| ApiError::not_found("upload", id))?;
    Ok(session_response(StatusCode::OK, &session))
}

/// Send the bytes from `Upload-Offset` on (the acknowledged offset). A cut body keeps what
/// arrived unless `Upload-Chunk-SHA256` was given.
#[utoipa::path(put, path = "/uploads/{id}", tag = "uploads",
    params(("id" = Uuid, Path, description = "upload id"),
        ("Upload-Offset" = u64, Header, description = "where this chunk starts: the acknowledged offset"),
        ("Upload-Chunk-SHA256" = Option<String>, Header,
            description = "SHA-256 of this chunk; a mismatch refuses the whole chunk")),
    request_body(content = Vec<u8>, content_type = "application/offset+octet-stream"),
    responses(
        (status = 200, body = UploadView, description = "acknowledged up to `offset`"),
        (status = 400, body = ErrorBody, description = "no or bad Upload-Offset, or the body was cut (what arrived is acknowledged)"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "the offset is not the acknowledged one, or another chunk is in flight"),
        (status = 410, body = ErrorBody, description = "the session expired"),
        (status = 413, body = ErrorBody, description = "past the declared size or the chunk limit"),
        (status = 422, body = ErrorBody, description = "the chunk's bytes do not match Upload-Chunk-SHA256")))]
pub async fn put_chunk(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let id = upload_id(&id)?;
    let _slot = state.uploads.try_acquire(caller.key_id)?;
    let header = |name: &str| headers.get(name).and_then(|v| v.to_str().ok());
    let offset: u64 = header(UPLOAD_OFFSET)
        .ok_or_else(|| ApiError::missing("Upload-Offset", "the byte offset this chunk starts at"))?
        .trim()
        .parse()
        .map_err(|_| ApiError::invalid("Upload-Offset", "must be a non-negative integer"))?;
    let chunk_sha = header(UPLOAD_CHUNK_SHA256)
        .map(|v| sha256_hex("Upload-Chunk-SHA256", v))
        .transpose()?;
    let (writer, session) = take(&state, &caller, id).await?;
    let result = write_chunk(&state, &session, &writer, offset, chunk_sha, body).await;
    if result.is_err() {
        // Nothing (more) acknowledged; the unacknowledged tail is cut by the next writer.
        let _ = state.store.release_upload(id, &writer).await;
    }
    result
}

async fn write_chunk(
    state: &AppState,
    session: &UploadSession,
    writer: &str,
    offset: u64,
    chunk_sha: Option<String>,
    body: Body,
) -> Result<Response, ApiError> {
    let id = session.id;
    if offset != session.received {
        return Err(ApiError::new(
            ErrorCode::Conflict,
            format!(
                "Upload-Offset {offset} is not the acknowledged offset {}; resume from {}",
                session.received, session.received
            ),
        ));
    }
    let chunks = ChunkStore::of(&state.blobs);
    let mut out = match chunks.begin_chunk(id, offset).await {
        Ok(out) => out,
        Err(lost @ IngestError::Lost { .. }) => {
            let err = ApiError::new(ErrorCode::Conflict, lost.to_string());
            return Err(fail_session(state, id, writer, err).await);
        }
        Err(e) => return Err(ingest_error(e)),
    };
    let limit = session.size.min(offset.saturating_add(MAX_CHUNK_BYTES));
    let mut sha = Sha256::new();
    let mut stream = body.into_data_stream();
    let mut cut = None;
    while let Some(frame) = stream.next().await {
        let bytes = match frame {
            Ok(bytes) => bytes,
            Err(e) => {
                cut = Some(e);
                break;
            }
        };
        if out.end() + bytes.len() as u64 > limit {
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!(
                    "the chunk from offset {offset} runs past {limit} bytes (declared size {}, \
                     at most {MAX_CHUNK_BYTES} bytes a chunk); nothing of it was acknowledged",
                    session.size
                ),
            ));
        }
        sha.update(&bytes);
        out.write(&bytes).await.map_err(ingest_error)?;
    }
    if let Some(expected) = &chunk_sha {
        let got = hex(&sha.finalize());
        if cut.is_some() {
            return Err(ApiError::new(
                ErrorCode::BadRequest,
                format!("the checksummed chunk from offset {offset} was cut off; resend it"),
            ));
        }
        if &got != expected {
            return Err(ApiError::new(
                ErrorCode::ChecksumMismatch,
                format!(
                    "the chunk from offset {offset} has SHA-256 {got}, not {expected} \
                     (Upload-Chunk-SHA256); nothing of it was acknowledged, resend from {offset}"
                ),
            ));
        }
    }
    let end = out.finish().await.map_err(ingest_error)?;
    let expires_at = state.store.now().plus(UPLOAD_TTL);
    if !state.store.ack_upload(id, writer, end, expires_at).await? {
        return Err(ApiError::new(
            ErrorCode::Conflict,
            format!("upload {id} was taken over while this chunk was written; HEAD it and resume"),
        ));
    }
    if let Some(e) = cut {
        return Err(ApiError::new(
            ErrorCode::BadRequest,
            format!("the body was cut off ({e}); acknowledged up to offset {end}, resume there"),
        ));
    }
    let session = state
        .store
        .get_upload(&Scope::BackOffice, id)
        .await?
        .ok_or_else(|| ApiError::not_found("upload", id))?;
    Ok(session_response(StatusCode::OK, &session))
}

/// Finish an upload: the assembled bytes are checked against the declared size and SHA-256, then
/// accepted exactly as `POST /clips` accepts a clip. Repeating a successful commit answers the
/// same clip and job.
#[utoipa::path(post, path = "/uploads/{id}/commit", tag = "uploads",
    params(("id" = Uuid, Path, description = "upload id")),
    responses(
        (status = 202, body = CreatedView, description = "stored; `Location` is the job",
            headers(("Location" = String, description = "/jobs/{job_id}"))),
        (status = 400, body = ErrorBody, description = "the clip or its metadata is invalid (the session fails)"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "not all bytes acknowledged yet, or a chunk is in flight"),
        (status = 410, body = ErrorBody, description = "the session expired"),
        (status = 422, body = ErrorBody, description = "the bytes do not match the declared size or SHA-256 (the session fails, its bytes are removed)")))]
pub async fn commit_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = upload_id(&id)?;
    let (writer, session) = match take(&state, &caller, id).await {
        Ok(taken) => taken,
        Err(err) => {
            // A repeated commit of a committed session answers its clip and job.
            if let Some(UploadSession {
                state: UploadState::Committed,
                clip_id: Some(clip),
                job_id: Some(job),
                ..
            }) = state.store.get_upload(&caller.scope, id).await?
            {
                return created_response(&CreatedView {
                    clip_id: clip.as_uuid(),
                    job_id: job.as_uuid(),
                });
            }
            return Err(err);
        }
    };
    let result = commit_taken(&state, &caller, &session, &writer).await;
    if result.is_err() {
        // No-op when the session already ended (failed); otherwise the bytes stay for a retry.
        let _ = state.store.release_upload(id, &writer).await;
    }
    result
}

async fn commit_taken(
    state: &AppState,
    caller: &Caller,
    session: &UploadSession,
    writer: &str,
) -> Result<Response, ApiError> {
    let id = session.id;
    if session.received != session.size {
        return Err(ApiError::new(
            ErrorCode::Conflict,
            format!(
                "upload {id} is incomplete: {} of {} bytes acknowledged; resume with PUT at \
                 Upload-Offset {}",
                session.received, session.size, session.received
            ),
        ));
    }
    let chunks = ChunkStore::of(&state.blobs);
    let (digest, len) = {
        let chunks = chunks.clone();
        tokio::task::spawn_blocking(move || chunks.digest_sync(id))
            .await
            .map_err(ApiError::internal)?
            .map_err(ingest_error)?
    };
    let got = hex(&digest);
    if len != session.size || got != session.sha256 {
        let err = ApiError::new(
            ErrorCode::ChecksumMismatch,
            format!(
                "the assembled {len} bytes have SHA-256 {got}; declared were {} bytes with \
                 SHA-256 {}. The upload is discarded: start a new one",
                session.size, session.sha256
            ),
        );
        return Err(fail_session(state, id, writer, err).await);
    }
    let temp = state
        .blobs
        .temp_from_file(&chunks.path(id))
        .await
        .map_err(ApiError::internal)?;
    let parts = Parts {
        clip: Some((session.part.as_str(), temp)),
        clip_sha256: digest,
        metadata: Some(serde_json::to_vec(&session.metadata).map_err(ApiError::internal)?),
        ground_truth: None,
        telemetry: chunks.read_side_file(id).await.map_err(ingest_error)?,
    };
    match accept_clip(state, caller, parts, Some(format!("upload:{id}"))).await {
        Ok(created) => {
            let end = UploadEnd::Committed {
                clip: ClipId::from_uuid(created.clip_id),
                job: JobId::from_uuid(created.job_id),
            };
            state.store.end_upload(id, writer, &end).await?;
            if let Err(e) = chunks.remove(id).await {
                tracing::warn!(error = %e, upload = %id, "committed upload: bytes not removed");
            }
            created_response(&created)
        }
        // Worth another commit: keep the bytes (the caller lets go of the session).
        Err(err) if matches!(err.code, ErrorCode::Unavailable | ErrorCode::Internal) => Err(err),
        Err(err) => Err(fail_session(state, id, writer, err).await),
    }
}
