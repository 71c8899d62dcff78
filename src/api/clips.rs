//! `POST /clips`: the upload. The clip part is streamed into a temp blob (never held whole in
//! memory), everything is validated, then the files are persisted (fsync → rename) under the
//! clip's blob directory and the clip, its job and the prepare task are created in one
//! transaction. Until that transaction commits every file is guarded by a [`crate::blobs::StoredBlob`] or
//! [`TempBlob`] that deletes it when dropped, so a failure at any step leaves nothing behind; a
//! retried upload with the same `Idempotency-Key` answers the first clip and job and keeps none
//! of its own files; the same key with different parts (a fingerprint of every part, hashed while
//! streaming) is `422 idempotency_key_reused`.
//!
//! Needs an API key ([`Caller`]): the clip and its job belong to the key's fleet, and the
//! idempotency key is per fleet. One key may have only so many uploads in flight
//! ([`super::limits::UploadSlots`]).

use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::{Multipart, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use utoipa::ToSchema;

use sha2::{Digest, Sha256};

use super::auth::Caller;
use super::error::{ApiError, ErrorBody, ErrorCode};
use super::metadata::{
    device_of_metadata, validate_metadata_with, CameraFallback, ClipMetadata, ValidMetadata,
};
use super::views::CreatedView;
use super::AppState;
use crate::blobs::{BlobKey, Blobs, TempBlob};
use crate::domain::spec::{
    CameraSpec, ClipSource, SamplingSpec, CLIP_FILE, GROUND_TRUTH_FILE, TELEMETRY_SIDE_FILE,
};
use crate::domain::ClipId;
use crate::pipeline::decode::{inspect_archive, sniff_format, ClipFormat};
use crate::queue::DEFAULT_MAX_ATTEMPTS;
use crate::store::NewClip;

/// Largest `metadata` part: JSON with up to [`super::metadata::MAX_EXPLICIT_PAIRS`] pairs.
pub const MAX_METADATA_BYTES: usize = 4 << 20;
/// Largest `ground_truth` part: ~130 bytes a line, 100k frames.
pub const MAX_GROUND_TRUTH_BYTES: usize = 16 << 20;
/// Largest `telemetry` part (a GPX or NMEA side file).
pub use crate::telemetry::sidecar::MAX_SIDE_FILE_BYTES as MAX_TELEMETRY_BYTES;
/// Longest `Idempotency-Key`.
pub const MAX_IDEMPOTENCY_KEY_LEN: usize = 200;
/// The multipart form of `POST /clips` (for the documentation; parts are read as a stream).
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ClipUpload {
    /// MP4/MOV/MKV/AVI (H.264/H.265/MJPEG). Exactly one of `video` and `frames`.
    #[schema(value_type = Option<String>, format = Binary)]
    video: Option<Vec<u8>>,
    /// A zip or tar of PNG/JPEG frames, used in name order.
    #[schema(value_type = Option<String>, format = Binary)]
    frames: Option<Vec<u8>>,
    /// JSON, see `ClipMetadata`.
    metadata: ClipMetadata,
    /// KITTI `poses.txt` (12 numbers per line, camera-to-world, line k = source frame k).
    #[schema(value_type = Option<String>, format = Binary)]
    ground_truth: Option<Vec<u8>>,
    /// A GPX or NMEA side file with the video's GPS (at most 16 MiB; told apart by content).
    /// Parsed by the job: a broken or unknown one is reported in `/jobs/{id}/telemetry` and
    /// ignored. Time-aligned by `metadata.telemetry_offset_s`, else by the video's creation time
    /// when that overlaps the log, else first fix = clip start.
    #[schema(value_type = Option<String>, format = Binary)]
    telemetry: Option<Vec<u8>>,
}

fn multipart_error(err: MultipartError) -> ApiError {
    let code = match err.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ErrorCode::PayloadTooLarge,
        s if s.is_server_error() => return ApiError::internal(err.body_text()),
        _ => ErrorCode::BadRequest,
    };
    ApiError::new(code, format!("multipart body: {}", err.body_text()))
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let key = value
        .to_str()
        .ok()
        .filter(|k| !k.is_empty() && k.len() <= MAX_IDEMPOTENCY_KEY_LEN)
        .ok_or_else(|| {
            ApiError::invalid(
                "Idempotency-Key",
                format!("must be 1..={MAX_IDEMPOTENCY_KEY_LEN} visible ASCII characters"),
            )
        })?;
    Ok(Some(key.to_string()))
}

/// Streams a part into a temp blob, hashing it on the way; the body limit layer bounds the total.
async fn stream_to_temp(
    mut field: Field<'_>,
    blobs: &Blobs,
) -> Result<(TempBlob, [u8; 32]), ApiError> {
    let mut temp = blobs.create_temp().await.map_err(ApiError::internal)?;
    let mut sha = Sha256::new();
    while let Some(chunk) = field.chunk().await.map_err(multipart_error)? {
        sha.update(&chunk);
        temp.write(&chunk).await.map_err(ApiError::internal)?;
    }
    temp.flush().await.map_err(ApiError::internal)?;
    Ok((temp, sha.finalize().into()))
}

/// The fingerprint an idempotent retry must match: every part, by name, in a fixed order.
fn request_fingerprint(parts: &Parts) -> String {
    let mut sha = Sha256::new();
    if let Some((name, _)) = &parts.clip {
        sha.update(name.as_bytes());
        sha.update(parts.clip_sha256);
    }
    for (name, bytes) in [
        ("metadata", &parts.metadata),
        ("ground_truth", &parts.ground_truth),
        ("telemetry", &parts.telemetry),
    ] {
        if let Some(bytes) = bytes {
            sha.update(name.as_bytes());
            sha.update(Sha256::digest(bytes));
        }
    }
    crate::domain::tenancy::hex(&sha.finalize())
}

/// Reads a small part whole, refusing more than `limit` bytes.
async fn read_small(mut field: Field<'_>, name: &str, limit: usize) -> Result<Vec<u8>, ApiError> {
    let mut out = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(multipart_error)? {
        if out.len() + chunk.len() > limit {
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!("{name}: larger than {limit} bytes"),
            ));
        }
        out.extend_from_slice(&chunk);
    }
    Ok(out)
}

/// What the form carried (or what a committed resumable upload assembled).
#[derive(Default)]
pub(super) struct Parts {
    /// `video` or `frames`, and the file.
    pub(super) clip: Option<(&'static str, TempBlob)>,
    pub(super) clip_sha256: [u8; 32],
    pub(super) metadata: Option<Vec<u8>>,
    pub(super) ground_truth: Option<Vec<u8>>,
    /// A GPX/NMEA side file, stored as the clip's [`TELEMETRY_SIDE_FILE`].
    pub(super) telemetry: Option<Vec<u8>>,
}

async fn read_parts(mut multipart: Multipart, blobs: &Blobs) -> Result<Parts, ApiError> {
    let mut parts = Parts::default();
    while let Some(field) = multipart.next_field().await.map_err(multipart_error)? {
        let name = field.name().unwrap_or_default().to_string();
        let part: &'static str = match name.as_str() {
            "video" => "video",
            "frames" => "frames",
            "metadata" => "metadata",
            "ground_truth" => "ground_truth",
            "telemetry" => "telemetry",
            other => {
                return Err(ApiError::invalid(
                    &format!("part `{other}`"),
                    "unknown; expected video or frames, metadata, ground_truth, telemetry",
                ))
            }
        };
        match part {
            "video" | "frames" => {
                if let Some((first, _)) = &parts.clip {
                    return Err(ApiError::invalid(
                        part,
                        format!("only one of video and frames may be sent (got {first} already)"),
                    ));
                }
                let (temp, sha) = stream_to_temp(field, blobs).await?;
                parts.clip = Some((part, temp));
                parts.clip_sha256 = sha;
            }
            "metadata" if parts.metadata.is_none() => {
                parts.metadata = Some(read_small(field, part, MAX_METADATA_BYTES).await?);
            }
            "ground_truth" if parts.ground_truth.is_none() => {
                parts.ground_truth = Some(read_small(field, part, MAX_GROUND_TRUTH_BYTES).await?);
            }
            "telemetry" if parts.telemetry.is_none() => {
                parts.telemetry = Some(read_small(field, part, MAX_TELEMETRY_BYTES).await?);
            }
            _ => return Err(ApiError::invalid(part, "sent twice")),
        }
    }
    Ok(parts)
}

fn blocking_failed(e: tokio::task::JoinError) -> ApiError {
    ApiError::internal(format!("validation task: {e}"))
}

/// Upload a clip (video or frame archive) with its metadata; starts a job.
#[utoipa::path(post, path = "/clips", tag = "clips",
    request_body(content = ClipUpload, content_type = "multipart/form-data"),
    params(("Idempotency-Key" = Option<String>, Header,
        description = "a retried upload with the same key answers the first clip and job")),
    responses(
        (status = 202, body = CreatedView, description = "stored; `Location` is the job",
            headers(("Location" = String, description = "/jobs/{job_id}"))),
        (status = 400, body = ErrorBody, description = "a missing or invalid part or field, named in `message`"),
        (status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"),
        (status = 408, body = ErrorBody, description = "the upload took longer than the upload timeout"),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
        (status = 422, body = ErrorBody, description = "the Idempotency-Key was used for different content"),
        (status = 429, body = ErrorBody, description = "this key has the most uploads in flight it may")))]
pub async fn create_clip(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    // Held until the response is ready; dropped (slot freed) on every early return.
    let _slot = state.uploads.try_acquire(caller.key_id)?;
    let idempotency_key = idempotency_key(&headers)?;
    let multipart = multipart.map_err(|e| {
        ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!("expected multipart/form-data: {}", e.body_text()),
        )
    })?;
    let parts = read_parts(multipart, &state.blobs).await?;
    let created = accept_clip(&state, &caller, parts, idempotency_key).await?;
    created_response(&created)
}

/// `202` with the created (or idempotently found) clip and job, `Location` = the job.
pub(super) fn created_response(created: &CreatedView) -> Result<Response, ApiError> {
    let location =
        HeaderValue::from_str(&format!("/jobs/{}", created.job_id)).map_err(ApiError::internal)?;
    let body = CreatedView {
        clip_id: created.clip_id,
        job_id: created.job_id,
    };
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(body),
    )
        .into_response())
}

/// The metadata part validated, with the named device's camera profile as the fallback for
/// missing intrinsics (looked up in the caller's fleet).
pub(super) async fn resolve_metadata(
    state: &AppState,
    caller: &Caller,
    metadata: &[u8],
    source: ClipSource,
) -> Result<ValidMetadata, ApiError> {
    let device = device_of_metadata(metadata)?;
    let profile = match &device {
        None => None,
        Some(d) => state
            .store
            .get_device_camera(&caller.scope, d)
            .await?
            .map(|p| serde_json::from_value::<CameraSpec>(p.camera))
            .transpose()
            .map_err(ApiError::internal)?,
    };
    let fallback = match &device {
        None => CameraFallback::None,
        Some(d) => CameraFallback::Device(d, profile),
    };
    validate_metadata_with(metadata, source, fallback)
}

/// The half of an upload after its bytes are on disk, shared by `POST /clips` and the commit of a
/// resumable upload (`super::uploads`): validate every part, persist the files, create the clip,
/// its job and the prepare task in one transaction, answer `202` with the job's `Location`.
pub(super) async fn accept_clip(
    state: &AppState,
    caller: &Caller,
    parts: Parts,
    idempotency_key: Option<String>,
) -> Result<CreatedView, ApiError> {
    let request_sha256 = request_fingerprint(&parts);
    let metadata = parts
        .metadata
        .ok_or_else(|| ApiError::missing("metadata", "a JSON part with intrinsics"))?;
    let (part, clip_temp) = parts.clip.ok_or_else(|| {
        ApiError::missing("video or frames", "a video file or a zip/tar of frames")
    })?;
    if clip_temp.is_empty() {
        return Err(ApiError::invalid(part, "is empty"));
    }
    let clip_path = clip_temp.path().to_path_buf();
    let format = {
        let p = clip_path.clone();
        tokio::task::spawn_blocking(move || sniff_format(&p))
            .await
            .map_err(blocking_failed)?
    }
    .map_err(ApiError::internal)?;
    let source = match (part, format) {
        ("video", ClipFormat::Video) => ClipSource::Video,
        ("video", _) => {
            return Err(ApiError::invalid(
                "video",
                "is a zip/tar archive; send frame archives as the `frames` part",
            ))
        }
        (_, ClipFormat::Zip) => ClipSource::Zip,
        (_, ClipFormat::Tar) => ClipSource::Tar,
        (_, ClipFormat::Video) => {
            return Err(ApiError::invalid(
                "frames",
                "is neither a zip nor a tar archive",
            ))
        }
    };
    let mut valid = resolve_metadata(state, caller, &metadata, source).await?;
    if parts.telemetry.is_some() && source != ClipSource::Video {
        return Err(ApiError::invalid(
            "telemetry",
            "only with a video part: frame archives have no clock to align GPS to",
        ));
    }
    let ground_truth_poses = match &parts.ground_truth {
        None => None,
        Some(bytes) => {
            if matches!(valid.spec.sampling, SamplingSpec::Fps(_)) {
                return Err(ApiError::invalid("ground_truth", "needs every_nth sampling or none: fps resampling has no source frame per sample"));
            }
            let text = std::str::from_utf8(bytes)
                .map_err(|_| ApiError::invalid("ground_truth", "is not UTF-8 text"))?;
            let poses = crate::dataset::parse_poses(text, "ground_truth")
                .map_err(|e| ApiError::new(ErrorCode::InvalidField, e.to_string()))?;
            valid.spec.ground_truth = true;
            Some(poses.len())
        }
    };
    // Archives are checked now (cheap) so a bad one is a 400, not a failed job; videos are
    // checked by the prepare task, which has to decode them anyway.
    let mut frame_count = None;
    if source != ClipSource::Video {
        let (p, limits) = (clip_path.clone(), state.decode_limits.clone());
        let entries = tokio::task::spawn_blocking(move || inspect_archive(&p, format, &limits))
            .await
            .map_err(blocking_failed)?
            .map_err(|e| ApiError::invalid("frames", e))?;
        let step = match valid.spec.sampling {
            SamplingSpec::EveryNth(n) => n as usize,
            _ => 1,
        };
        let sampled = entries.div_ceil(step);
        if sampled > state.decode_limits.max_frames {
            return Err(ApiError::invalid(
                "frames",
                format!(
                    "{sampled} frames after sampling; the limit is {}",
                    state.decode_limits.max_frames
                ),
            ));
        }
        valid
            .spec
            .pairs
            .pairs(sampled as u32)
            .map_err(|e| ApiError::invalid("metadata.pairs", e))?;
        if let Some(lines) = ground_truth_poses {
            if lines < entries {
                return Err(ApiError::invalid(
                    "ground_truth",
                    format!("has {lines} poses; the archive has {entries} frames"),
                ));
            }
        }
        frame_count = Some(sampled as u32);
    }
    // Commit: persist the files under the clip's directory, then one transaction. The guards
    // delete the files again unless the transaction committed a new clip that names them.
    let clip_id = ClipId::new();
    let mut stored = vec![clip_temp
        .persist(&BlobKey::clip_file(clip_id, CLIP_FILE))
        .await
        .map_err(ApiError::internal)?];
    for (bytes, name) in [
        (&parts.ground_truth, GROUND_TRUTH_FILE),
        (&parts.telemetry, TELEMETRY_SIDE_FILE),
    ] {
        if let Some(bytes) = bytes {
            let mut temp = state
                .blobs
                .create_temp()
                .await
                .map_err(ApiError::internal)?;
            temp.write(bytes).await.map_err(ApiError::internal)?;
            stored.push(
                temp.persist(&BlobKey::clip_file(clip_id, name))
                    .await
                    .map_err(ApiError::internal)?,
            );
        }
    }
    let new_clip = NewClip {
        id: clip_id,
        fleet: caller.fleet(),
        vehicle_id: valid.vehicle_id,
        captured_at: valid.captured_at,
        metadata: serde_json::to_value(&valid.spec).map_err(ApiError::internal)?,
        blob_path: BlobKey::clip_dir(clip_id).to_string(),
        frame_count,
        idempotency_key,
        request_sha256: Some(request_sha256),
    };
    crate::failpoint::point("upload:persisted");
    let created = state
        .store
        .create_clip_job(&new_clip, serde_json::json!({}), DEFAULT_MAX_ATTEMPTS)
        .await?;
    if created.created {
        stored.into_iter().for_each(|blob| {
            blob.keep();
        });
    }
    Ok(CreatedView {
        clip_id: created.clip.id.as_uuid(),
        job_id: created.job.id.as_uuid(),
    })
}
