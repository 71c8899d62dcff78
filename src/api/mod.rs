//! HTTP API: axum routes with utoipa annotations. Knows the store, the queue and the blob layout,
//! never the pipeline's internals (it uses `pipeline::decode` only to refuse a bad archive at the
//! door). The app is a function, [`router`]; [`serve`] runs it on a listener until a shutdown
//! future resolves, which is how `dashpose serve` and the tests both start it.
//!
//! Paths are the ones fleet clients already call, without a version prefix.

pub mod auth;
pub mod cache;
pub mod clips;
pub mod devices;
pub mod error;
pub mod geo;
pub mod jobs;
pub mod limits;
pub mod metadata;
pub mod ops;
pub mod time;
pub mod uploads;
pub mod views;
pub mod webhooks;

use std::future::Future;
use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post, put};
use axum::Router;
use utoipa::OpenApi;

use crate::blobs::Blobs;
use crate::pipeline::decode::DecodeLimits;
use crate::store::Store;

/// Shared state of every handler; cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub blobs: Blobs,
    /// Largest accepted upload, bytes, all parts together.
    pub max_upload_bytes: u64,
    /// Limits the ingest checks of frame archives apply (the worker applies the same).
    pub decode_limits: DecodeLimits,
    /// Request timeouts and the per-key upload cap.
    pub limits: limits::ApiLimits,
    /// Uploads in flight per API key (see [`limits::UploadSlots`]).
    pub uploads: Arc<limits::UploadSlots>,
    /// Encoded `/poses` bodies of succeeded jobs.
    pub poses_cache: Arc<cache::BodyCache>,
    pub http: Arc<ops::HttpMetrics>,
}

impl AppState {
    pub fn new(
        store: Store,
        blobs: Blobs,
        max_upload_bytes: u64,
        decode_limits: DecodeLimits,
    ) -> Self {
        Self {
            store,
            blobs,
            max_upload_bytes,
            decode_limits,
            limits: limits::ApiLimits::default(),
            uploads: Arc::new(limits::UploadSlots::new(
                crate::config::DEFAULT_MAX_UPLOADS_PER_KEY,
            )),
            poses_cache: Arc::default(),
            http: Arc::default(),
        }
    }

    /// The same state with other request limits.
    pub fn with_limits(mut self, limits: limits::ApiLimits) -> Self {
        self.uploads = Arc::new(limits::UploadSlots::new(limits.max_uploads_per_key));
        self.limits = limits;
        self
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "dashpose", description = "Dashcam clips in, relative camera poses and trajectories out."),
    paths(
        clips::create_clip, jobs::get_clip, jobs::list_jobs, jobs::get_job, jobs::get_job_poses,
        jobs::get_job_matches, jobs::get_job_metrics, jobs::get_job_events, jobs::cancel_job,
        jobs::retry_job, crate::dashboard::get_pair_matches_png, ops::healthz, ops::readyz, ops::metrics,
        uploads::create_upload, uploads::get_upload, uploads::put_chunk, uploads::commit_upload,
        devices::put_device_camera, devices::get_device_camera, geo::get_job_trajectory_geojson,
        geo::get_job_telemetry, webhooks::create_webhook, webhooks::list_webhooks, webhooks::list_deliveries,
    ),
    components(schemas(error::ErrorCode, metadata::ClipMetadata)),
    tags(
        (name = "clips", description = "uploads"),
        (name = "uploads", description = "resumable uploads: create, send chunks at offsets, resume, commit"),
        (name = "devices", description = "camera profiles of recording devices"),
        (name = "webhooks", description = "signed notifications of job events, retried, with a delivery log"),
        (name = "jobs", description = "processing runs: status, progress, control"),
        (name = "results", description = "poses, trajectories, matches, metrics"),
        (name = "ops", description = "health and monitoring"),
    )
)]
pub struct ApiDoc;

/// The OpenAPI document, pretty-printed JSON with a trailing newline (the committed
/// `openapi/openapi.json` is exactly this).
pub fn openapi_json() -> String {
    let mut doc = ApiDoc::openapi();
    // The crate version would make the committed file drift on every release bump.
    doc.info.version = "1".into();
    let mut out = doc
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    out.push('\n');
    out
}

/// All routes, with the upload body limit and the upload timeout on `POST /clips` and the request
/// timeout on every other route. Authentication is per handler: those that take an
/// [`auth::Caller`] need a key, the operational ones (health, readiness, metrics, docs) do not.
pub fn router(state: AppState) -> Router {
    let upload_limit = usize::try_from(state.max_upload_bytes).unwrap_or(usize::MAX);
    let upload_timeout =
        || axum::middleware::from_fn_with_state(state.limits.upload_timeout, limits::timeout_after);
    let upload = Router::new()
        .route(
            "/clips",
            post(clips::create_clip)
                .layer(DefaultBodyLimit::max(upload_limit))
                .layer(upload_timeout()),
        )
        // Chunks stream to disk and are bounded by the session's declared size; commit hashes
        // the whole clip, so both get the upload timeout.
        .route(
            "/uploads/{id}",
            put(uploads::put_chunk).layer(upload_timeout()),
        )
        .route(
            "/uploads/{id}/commit",
            post(uploads::commit_upload).layer(upload_timeout()),
        );
    Router::new()
        .route("/clips/{id}", get(jobs::get_clip))
        .route(
            "/uploads",
            post(uploads::create_upload)
                .layer(DefaultBodyLimit::max(uploads::MAX_CREATE_BODY_BYTES)),
        )
        .route(
            "/webhooks",
            get(webhooks::list_webhooks).post(webhooks::create_webhook),
        )
        .route("/webhooks/{id}/deliveries", get(webhooks::list_deliveries))
        .route("/uploads/{id}", get(uploads::get_upload))
        .route(
            "/devices/{id}/camera",
            get(devices::get_device_camera).put(devices::put_device_camera),
        )
        .route("/jobs", get(jobs::list_jobs))
        .route("/jobs/{id}", get(jobs::get_job))
        .route("/jobs/{id}/poses", get(jobs::get_job_poses))
        .route("/jobs/{id}/telemetry", get(geo::get_job_telemetry))
        .route(
            "/jobs/{id}/trajectory.geojson",
            get(geo::get_job_trajectory_geojson),
        )
        .route("/jobs/{id}/matches", get(jobs::get_job_matches))
        .route("/jobs/{id}/metrics", get(jobs::get_job_metrics))
        .route("/jobs/{id}/events", get(jobs::get_job_events))
        .route("/jobs/{id}/cancel", post(jobs::cancel_job))
        .route("/jobs/{id}/retry", post(jobs::retry_job))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi_json))
        .route("/docs", get(ops::docs))
        .merge(crate::dashboard::routes())
        .route_layer(axum::middleware::from_fn_with_state(
            state.limits.request_timeout,
            limits::timeout_after,
        ))
        .merge(upload)
        .fallback(ops::not_found)
        .method_not_allowed_fallback(ops::method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            ops::track_requests,
        ))
        .with_state(state)
}

/// Serves the router on `listener` until `shutdown` resolves; in-flight requests finish first.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown)
        .await
}
