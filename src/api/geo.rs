//! `GET /jobs/{id}/telemetry`: the camera telemetry the prepare task aligned to the job's frames
//! (per-frame GPS and IMU, stationary stretches, what was reported and ignored).
//! `GET /jobs/{id}/trajectory.geojson`: a job's trajectory on the map. The visual trajectory
//! (unit steps) is scaled to metres with the clip's GPS distances and placed onto its GPS track
//! (`crate::telemetry::geojson`); both lines are served as one GeoJSON `FeatureCollection`.

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::auth::Caller;
use super::error::{ApiError, ErrorBody, ErrorCode};
use super::jobs::load_job;
use super::AppState;
use crate::blobs::BlobKey;
use crate::domain::spec::TrajectoryPoint;
use crate::telemetry::{geojson, ClipTelemetry, TELEMETRY_FILE};

/// The trajectory in metres on the GPS track, as GeoJSON (`application/geo+json`).
#[utoipa::path(get, path = "/jobs/{id}/trajectory.geojson", tag = "results",
    params(("id" = Uuid, Path, description = "job id")),
    responses(
        (status = 200, description = "a FeatureCollection: LineStrings `gps` and `trajectory` (metric, fitted onto the GPS track)",
            content_type = "application/geo+json", body = Object),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "no trajectory yet, or the clip has no GPS telemetry")))]
pub async fn get_job_trajectory_geojson(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    let not_ready =
        |why: &str| ApiError::new(ErrorCode::NotReady, format!("job {}: {why}", job.id));
    let points: Vec<TrajectoryPoint> = match &job.trajectory {
        Some(t) => serde_json::from_value(t.clone()).map_err(ApiError::internal)?,
        None => {
            return Err(not_ready(
                "no trajectory yet (it is written when the job succeeds)",
            ))
        }
    };
    let (blobs, job_id) = (state.blobs.clone(), job.id);
    let telemetry = tokio::task::spawn_blocking(move || {
        blobs
            .read_sync(&BlobKey::job_file(job_id, TELEMETRY_FILE))
            .ok()
            .and_then(|bytes| ClipTelemetry::from_json(&bytes))
    })
    .await
    .map_err(ApiError::internal)?;
    let trajectory: Vec<(u32, [f64; 3])> = points.iter().map(|p| (p.frame, p.position)).collect();
    let geo = telemetry
        .and_then(|t| geojson(&t.frames, &trajectory))
        .ok_or_else(|| {
            not_ready("the clip has no GPS telemetry, so the trajectory has no place on Earth")
        })?;
    let body = serde_json::to_vec(&geo).map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "application/geo+json")], body).into_response())
}

/// Per-frame GPS and IMU of a job's clip, as the prepare task aligned them (`ClipTelemetry`:
/// sample counts, warnings, `frames[k]` with `gps`, `gyro`, `accel`, `rotation_from_prev_wxyz`,
/// `distance_from_prev_m`, `stationary`).
#[utoipa::path(get, path = "/jobs/{id}/telemetry", tag = "results",
    params(("id" = Uuid, Path, description = "job id")),
    responses(
        (status = 200, description = "the stored telemetry record", body = Object),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "not prepared yet, or the clip is not a video")))]
pub async fn get_job_telemetry(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    let (blobs, job_id) = (state.blobs.clone(), job.id);
    let bytes = tokio::task::spawn_blocking(move || {
        blobs
            .read_sync(&BlobKey::job_file(job_id, TELEMETRY_FILE))
            .ok()
    })
    .await
    .map_err(ApiError::internal)?
    .ok_or_else(|| {
        ApiError::new(
            ErrorCode::NotReady,
            format!("job {job_id}: no telemetry record (written by prepare, for videos)"),
        )
    })?;
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}
