//! Read and control endpoints of jobs and clips: status, poses, matches, metrics, progress events,
//! listing with cursor pagination, cancel and retry. Everything comes from the store; results are
//! decoded from their stored records into the view types of `views.rs`.

use std::convert::Infallible;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures::Stream;
use serde::Deserialize;
use utoipa::IntoParams;

use super::auth::Caller;
use super::error::{ApiError, ErrorBody, ErrorCode};
use super::views::*;
use super::AppState;
use crate::domain::spec::{MatchRecord, MetricsRecord, PairRecord, TrajectoryPoint};
use crate::domain::{ClipId, Job, JobId, JobStatus, PairResult};
use crate::store::JobFilter;

/// Default page size of `GET /jobs`.
pub const DEFAULT_PAGE: u32 = 50;
/// How often `/events` looks for a change of the job.
pub const EVENTS_POLL: Duration = Duration::from_millis(250);

fn job_id(id: &str) -> Result<JobId, ApiError> {
    id.parse().map_err(|e| ApiError::invalid("job id", e))
}

/// The job named by a path segment if the caller's scope covers it; unknown and another fleet's
/// jobs are both the API's 404. The dashboard loads jobs through this too.
pub(crate) async fn load_job(state: &AppState, caller: &Caller, id: &str) -> Result<Job, ApiError> {
    let id = job_id(id)?;
    state
        .store
        .get_job(&caller.scope, id)
        .await?
        .ok_or_else(|| ApiError::not_found("job", id))
}

pub(crate) async fn job_view(
    state: &AppState,
    caller: &Caller,
    job: &Job,
) -> Result<JobView, ApiError> {
    let tasks = if job.timings.is_some() {
        Vec::new()
    } else {
        state.store.list_tasks(&caller.scope, job.id).await?
    };
    Ok(JobView::new(job, &tasks))
}

pub(crate) fn decode<T: serde::de::DeserializeOwned>(
    what: &str,
    v: &serde_json::Value,
) -> Result<T, ApiError> {
    serde_json::from_value(v.clone()).map_err(|e| ApiError::internal(format!("stored {what}: {e}")))
}

/// Filters and cursor of `GET /jobs`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobListQuery {
    /// `queued`, `running`, `succeeded`, `failed` or `canceled`.
    pub status: Option<String>,
    pub vehicle_id: Option<String>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
    /// Page size, 1..=500 (default 50).
    pub limit: Option<u32>,
}

/// Lists jobs, newest first.
#[utoipa::path(get, path = "/jobs", tag = "jobs", params(JobListQuery),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = JobPage), (status = 400, body = ErrorBody)))]
pub async fn list_jobs(
    State(state): State<AppState>,
    caller: Caller,
    Query(q): Query<JobListQuery>,
) -> Result<Json<JobPage>, ApiError> {
    let (jobs, next_cursor) = list_job_rows(&state, &caller, q).await?;
    let mut views = Vec::with_capacity(jobs.len());
    for job in &jobs {
        views.push(job_view(&state, &caller, job).await?);
    }
    Ok(Json(JobPage {
        jobs: views,
        next_cursor,
    }))
}

/// Validates the filters of `q` and reads one page of jobs and the cursor of the next page
/// (shared by `GET /jobs` and the dashboard's jobs list).
pub(crate) async fn list_job_rows(
    state: &AppState,
    caller: &Caller,
    q: JobListQuery,
) -> Result<(Vec<Job>, Option<String>), ApiError> {
    let limit = q.limit.unwrap_or(DEFAULT_PAGE);
    if limit == 0 || limit > crate::store::MAX_PAGE {
        return Err(ApiError::invalid(
            "limit",
            format!("must be in 1..={}", crate::store::MAX_PAGE),
        ));
    }
    let filter = JobFilter {
        status: q.status.as_deref().map(parse_status).transpose()?,
        vehicle_id: q.vehicle_id,
        before: q
            .cursor
            .as_deref()
            .map(|c| c.parse().map_err(|e| ApiError::invalid("cursor", e)))
            .transpose()?,
        limit,
    };
    let jobs = state.store.list_jobs(&caller.scope, &filter).await?;
    let next_cursor = (jobs.len() as u32 == limit)
        .then(|| jobs.last().map(|j| j.id.to_string()))
        .flatten();
    Ok((jobs, next_cursor))
}

/// Status, stage, progress, timings and error of a job.
#[utoipa::path(get, path = "/jobs/{id}", tag = "jobs", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = JobView), (status = 404, body = ErrorBody)))]
pub async fn get_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    Ok(Json(job_view(&state, &caller, &job).await?))
}

/// Poses of every estimated pair, and the chained per-frame trajectory once finalized.
#[utoipa::path(get, path = "/jobs/{id}/poses", tag = "results", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = PosesView), (status = 404, body = ErrorBody)))]
pub async fn get_job_poses(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    // A succeeded job's body is encoded once and then served from the cache, always after the
    // scoped lookup above.
    let json = |body: Bytes| ([(header::CONTENT_TYPE, "application/json")], body).into_response();
    if let Some(body) = state.poses_cache.get(job.id) {
        return Ok(json(body));
    }
    let view = poses_view(&state, &caller, &job).await?;
    let body = Bytes::from(serde_json::to_vec(&view).map_err(ApiError::internal)?);
    if job.status == JobStatus::Succeeded {
        state.poses_cache.insert(job.id, body.clone());
    }
    Ok(json(body))
}

/// Pairs and trajectory of a job as `/poses` serves them (the dashboard's job page reads them too).
pub(crate) async fn poses_view(
    state: &AppState,
    caller: &Caller,
    job: &Job,
) -> Result<PosesView, ApiError> {
    let rows = state.store.pair_poses(&caller.scope, job.id).await?;
    let mut pairs = Vec::with_capacity(rows.len());
    for row in &rows {
        let record: PairRecord = decode("pair result", &row.result)?;
        pairs.push(PairPoseView::new(row, &record));
    }
    let trajectory = match &job.trajectory {
        Some(t) => decode::<Vec<TrajectoryPoint>>("trajectory", t)?
            .iter()
            .map(Into::into)
            .collect(),
        None => Vec::new(),
    };
    Ok(PosesView {
        job_id: job.id.as_uuid(),
        status: job.status.to_string(),
        pairs,
        trajectory,
    })
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MatchesQuery {
    /// Pair index (`index` in `/poses`).
    pub pair: u32,
}

/// Keypoints, matches and inlier flags of one pair.
#[utoipa::path(get, path = "/jobs/{id}/matches", tag = "results",
    params(("id" = Uuid, Path, description = "job id"), MatchesQuery),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = MatchesView), (status = 404, body = ErrorBody)))]
pub async fn get_job_matches(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<MatchesQuery>,
) -> Result<Json<MatchesView>, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    let (row, matches) = pair_matches(&state, &caller, &job, q.pair).await?;
    Ok(Json(MatchesView::new(&row, matches)))
}

/// The stored result row of pair `pair` of `job` and its decoded matches, or a 404 naming which
/// is missing (shared by `/matches` and the dashboard's match picture).
pub(crate) async fn pair_matches(
    state: &AppState,
    caller: &Caller,
    job: &Job,
    pair: u32,
) -> Result<(PairResult, MatchRecord), ApiError> {
    let row = state
        .store
        .pair_result(&caller.scope, job.id, pair)
        .await?
        .ok_or_else(|| ApiError::not_found("pair", format!("{pair} of job {}", job.id)))?;
    let matches = match &row.matches {
        Some(m) => decode::<MatchRecord>("matches", m)?,
        None => return Err(ApiError::not_found("matches of pair", pair)),
    };
    Ok((row, matches))
}

/// AUC@5/10/20 and per-pair errors against the uploaded ground truth.
#[utoipa::path(get, path = "/jobs/{id}/metrics", tag = "results", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = MetricsView), (status = 404, body = ErrorBody,
        description = "unknown job, or the clip came without ground truth"),
        (status = 409, body = ErrorBody, description = "the job has not finished")))]
pub async fn get_job_metrics(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<MetricsView>, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    match metrics_view(&job)? {
        Some(m) => Ok(Json(m)),
        None if !job.status.is_final() => Err(ApiError::new(
            ErrorCode::NotReady,
            format!(
                "job {} is {}; metrics come when it has succeeded",
                job.id, job.status
            ),
        )),
        None => Err(ApiError::new(
            ErrorCode::NotFound,
            format!(
                "job {} has no metrics: its clip came without ground_truth, or it did not succeed",
                job.id
            ),
        )),
    }
}

/// The job's metrics against ground truth, `None` when it has none (yet).
pub(crate) fn metrics_view(job: &Job) -> Result<Option<MetricsView>, ApiError> {
    job.metrics
        .as_ref()
        .map(|m| decode::<MetricsRecord>("metrics", m).map(Into::into))
        .transpose()
}

/// Server-sent events: a `progress` event (a job object) whenever the job changes, then `end`.
#[utoipa::path(get, path = "/jobs/{id}/events", tag = "jobs", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, content_type = "text/event-stream", body = String,
        description = "`event: progress` with a job object per change; `event: end` when final"),
        (status = 404, body = ErrorBody)))]
pub async fn get_job_events(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let job = load_job(&state, &caller, &id).await?;
    // (state, last seen updated_at, finished)
    let init = (state, caller, job.id, None, false);
    let stream = futures::stream::unfold(init, |(state, caller, id, last, finished)| async move {
        if finished {
            return None;
        }
        loop {
            let job = match state.store.get_job(&caller.scope, id).await {
                Ok(Some(job)) => job,
                Ok(None) => return None,
                Err(err) => {
                    tracing::warn!(error = %err, "events: cannot read job");
                    tokio::time::sleep(EVENTS_POLL).await;
                    continue;
                }
            };
            if last == Some(job.updated_at) {
                tokio::time::sleep(EVENTS_POLL).await;
                continue;
            }
            let view = match job_view(&state, &caller, &job).await {
                Ok(v) => v,
                Err(_) => return None,
            };
            let finished = job.status.is_final();
            let event = Event::default().event("progress");
            let event = match event.json_data(&view) {
                Ok(event) => event,
                Err(_) => Event::default().event("progress"),
            };
            return Some((
                Ok(event),
                (state, caller, id, Some(job.updated_at), finished),
            ));
        }
    });
    let with_end = futures::StreamExt::chain(
        stream,
        futures::stream::once(async { Ok(Event::default().event("end").data("{}")) }),
    );
    Ok(Sse::new(with_end).keep_alive(KeepAlive::default()))
}

/// Cancels a queued or running job; its open tasks stop counting.
#[utoipa::path(post, path = "/jobs/{id}/cancel", tag = "jobs", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = JobView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn cancel_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let job = state.store.cancel_job(&caller.scope, job_id(&id)?).await?;
    Ok(Json(job_view(&state, &caller, &job).await?))
}

/// Requeues a failed or canceled job; finished pairs are kept.
#[utoipa::path(post, path = "/jobs/{id}/retry", tag = "jobs", params(("id" = Uuid, Path, description = "job id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 202, body = JobView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn retry_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<JobView>), ApiError> {
    let job = state.store.retry_job(&caller.scope, job_id(&id)?).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(job_view(&state, &caller, &job).await?),
    ))
}

/// An uploaded clip and its jobs.
#[utoipa::path(get, path = "/clips/{id}", tag = "clips", params(("id" = Uuid, Path, description = "clip id")),
    responses((status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"), (status = 200, body = ClipView), (status = 404, body = ErrorBody)))]
pub async fn get_clip(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<ClipView>, ApiError> {
    let id: ClipId = id.parse().map_err(|e| ApiError::invalid("clip id", e))?;
    let clip = state
        .store
        .get_clip(&caller.scope, id)
        .await?
        .ok_or_else(|| ApiError::not_found("clip", id))?;
    let jobs = state.store.jobs_of_clip(&caller.scope, id).await?;
    Ok(Json(ClipView::new(&clip, &jobs)))
}
