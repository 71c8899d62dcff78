//! Device camera profiles: `PUT /devices/{id}/camera` stores a dashcam unit's intrinsics (pinhole
//! or horizontal FOV) in the caller's fleet; an upload whose metadata names `device_id` and gives
//! no intrinsics uses them (see `metadata::CameraFallback`). Profiles are per fleet: two fleets
//! may use the same device id for different units.

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::metadata::{camera_from_input, valid_device_id, IntrinsicsInput};
use super::time::rfc3339_from_millis;
use super::AppState;
use crate::domain::spec::CameraSpec;
use crate::store::DeviceCamera;

/// A device's camera profile: pinhole `fx, fy, cx, cy` or `hfov_deg`.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeviceCameraView {
    pub device_id: String,
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    pub hfov_deg: Option<f64>,
    pub updated_at: String,
}

fn camera_view(stored: &DeviceCamera) -> Result<DeviceCameraView, ApiError> {
    let camera: CameraSpec =
        serde_json::from_value(stored.camera.clone()).map_err(ApiError::internal)?;
    let (k, hfov) = match camera {
        CameraSpec::Pinhole(k) => (Some(k), None),
        CameraSpec::HfovDeg(h) => (None, Some(h)),
    };
    Ok(DeviceCameraView {
        device_id: stored.device_id.clone(),
        fx: k.map(|k| k.fx),
        fy: k.map(|k| k.fy),
        cx: k.map(|k| k.cx),
        cy: k.map(|k| k.cy),
        hfov_deg: hfov,
        updated_at: rfc3339_from_millis(stored.updated_at),
    })
}

/// Set (or replace) the camera profile of a device.
#[utoipa::path(put, path = "/devices/{id}/camera", tag = "devices", request_body = IntrinsicsInput,
    params(("id" = String, Path, description = "device id: 1..=128 of A-Z a-z 0-9 . _ : -")),
    responses((status = 200, body = DeviceCameraView),
        (status = 400, body = ErrorBody, description = "a bad id or intrinsics, named in `message`"),
        (status = 401, body = ErrorBody)))]
pub async fn put_device_camera(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Json<DeviceCameraView>, ApiError> {
    let id = valid_device_id("device id", &id)?;
    let de = &mut serde_json::Deserializer::from_slice(&body);
    let input: IntrinsicsInput = serde_path_to_error::deserialize(de)
        .map_err(|e| ApiError::invalid(&format!("camera.{}", e.path()), e.into_inner()))?;
    let camera = camera_from_input(input, "camera")?;
    let json = serde_json::to_value(camera).map_err(ApiError::internal)?;
    let stored = state
        .store
        .put_device_camera(&caller.scope, &id, &json)
        .await?;
    Ok(Json(camera_view(&stored)?))
}

/// The camera profile of a device.
#[utoipa::path(get, path = "/devices/{id}/camera", tag = "devices",
    params(("id" = String, Path, description = "device id")),
    responses((status = 200, body = DeviceCameraView), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody, description = "no profile for this device in the caller's fleet")))]
pub async fn get_device_camera(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<DeviceCameraView>, ApiError> {
    let id = valid_device_id("device id", &id)?;
    let stored = state
        .store
        .get_device_camera(&caller.scope, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("camera profile of device", &id))?;
    Ok(Json(camera_view(&stored)?))
}
