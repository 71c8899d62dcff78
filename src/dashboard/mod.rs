//! Back-office dashboard: server-rendered pages for map-update staff, served by the API's own
//! router, so the same middleware and the same auth apply: every page and picture takes the API's
//! [`Caller`] and reads through the API's scoped loaders, so a back-office key sees every fleet and
//! a fleet key only its own (another fleet's job is a 404, exactly as in the JSON API). Browsers
//! authenticate with the API's `dashpose_key` cookie, set by the login form (`/dashboard/login`);
//! the API accepts that cookie on `GET`s only, so the cookie alone can never change anything. Pages: the jobs list
//! (`/dashboard`), a job (`/dashboard/jobs/{id}`: trajectory, per-pair table, AUC curve and error
//! histogram when ground truth exists, stage timings) and a pair (`/dashboard/jobs/{id}/pairs/{k}`:
//! the match picture, also served as the API route `GET /jobs/{id}/pairs/{k}/matches.png`).
//!
//! Everything is in the binary: minijinja templates (`templates/`, `include_str!`), one small
//! script and one style sheet, SVG plots drawn by `plots.rs`, PNGs drawn by `picture.rs`. No CDN,
//! nothing fetched at build or run time. Data comes through the API's own loaders and view types
//! (`api::jobs`, `api::views`), never through queries of its own, so a page shows exactly what
//! the JSON API serves. Live progress uses the API's `/jobs/{id}/events` stream.
//!
//! Depends on `api` (state, loaders, views, the error type), `store`, `blobs`, `geometry`, and the
//! decoder plus `worker::tasks`' reading of a clip spec (frames are re-decoded for pictures exactly
//! as prepare decoded them). Drawing runs on a named thread, never on the async runtime.

mod picture;
mod plots;

use std::sync::LazyLock;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::Form;
use axum::Router;
use minijinja::{context, Environment};
use serde::{Deserialize, Serialize};
use utoipa::IntoParams;

use crate::api::auth::{Caller, API_KEY_COOKIE};
use crate::api::error::{ApiError, ErrorBody, ErrorCode};
use crate::api::jobs::{
    job_view, list_job_rows, load_job, metrics_view, pair_matches, poses_view, JobListQuery,
};
use crate::api::views::{JobView, MetricsView, PairPoseView};
use crate::api::AppState;
use crate::domain::{Clip, Job, UnixMillis};

pub use picture::{draw_matches, fundamental_j_i, MAX_EPIPOLAR_LINES};

/// Response header of the match picture naming the pose its epipolar lines come from.
pub const EPIPOLAR_SOURCE_HEADER: &str = "x-epipolar-source";

/// The dashboard's routes, merged into `api::router`.
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/dashboard", get(jobs_page))
        .route("/dashboard/jobs/{id}", get(job_page))
        .route("/dashboard/jobs/{id}/pairs/{k}", get(pair_page))
        .route("/dashboard/assets/{name}", get(asset))
        .route("/dashboard/login", get(login_page).post(log_in))
        .route("/dashboard/logout", post(log_out))
        .route(
            "/jobs/{id}/pairs/{k}/matches.png",
            get(get_pair_matches_png),
        )
}

static TEMPLATES: LazyLock<Environment<'static>> = LazyLock::new(|| {
    let mut env = Environment::new();
    // Auto-escaping is on for `.html` names: every value from the store is escaped; the SVG
    // strings of `plots.rs` are marked safe explicitly in the templates.
    for (name, source) in [
        ("base.html", include_str!("templates/base.html")),
        ("jobs.html", include_str!("templates/jobs.html")),
        ("job.html", include_str!("templates/job.html")),
        ("pair.html", include_str!("templates/pair.html")),
        ("error.html", include_str!("templates/error.html")),
        ("login.html", include_str!("templates/login.html")),
    ] {
        if let Err(e) = env.add_template(name, source) {
            // Templates are compiled into the binary and covered by the tests: a syntax error is
            // a build defect, reported on the first page rendered.
            tracing::error!(template = name, error = %e, "dashboard template does not parse");
        }
    }
    env
});

const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// An API error shown as a page: same status and message, HTML body.
pub struct PageError(ApiError);

impl From<ApiError> for PageError {
    fn from(e: ApiError) -> Self {
        Self(e)
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        let status = self.0.code.status();
        if self.0.code == ErrorCode::Unauthorized {
            // The page asks for a key instead; after login the script sends the browser back.
            let body = TEMPLATES
                .get_template("login.html")
                .and_then(|t| t.render(context! { message => self.0.message }))
                .unwrap_or_else(|_| format!("{status}"));
            return (status, Html(body)).into_response();
        }
        let body = TEMPLATES
            .get_template("error.html")
            .and_then(|t| {
                t.render(context! { status => status.as_u16(), message => self.0.message })
            })
            .unwrap_or_else(|_| format!("{status}"));
        (status, Html(body)).into_response()
    }
}

fn render(name: &str, ctx: minijinja::Value) -> Result<Html<String>, PageError> {
    TEMPLATES
        .get_template(name)
        .and_then(|t| t.render(ctx))
        .map(Html)
        .map_err(|e| PageError(ApiError::internal(format!("template {name}: {e}"))))
}

/// `1.2 s`, `3 min 04 s`, `2 h 05 min`.
fn format_duration(ms: i64) -> String {
    let s = ms.max(0) as f64 / 1000.0;
    if s < 60.0 {
        format!("{s:.1} s")
    } else if s < 3600.0 {
        format!("{} min {:02} s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!(
            "{} h {:02} min",
            (s / 3600.0) as u64,
            ((s % 3600.0) / 60.0) as u64
        )
    }
}

/// From start to finish, or to now while the job runs; `None` before it started.
fn job_duration(job: &Job, now: UnixMillis) -> Option<String> {
    let start = job.started_at?;
    let end = job.finished_at.unwrap_or(now);
    Some(format_duration(end.0 - start.0))
}

/// One line of the jobs list.
#[derive(Serialize)]
struct JobRow {
    job: JobView,
    vehicle_id: Option<String>,
    duration: Option<String>,
    /// Progress in percent, 0 before the pairs are planned.
    percent: f64,
    is_final: bool,
}

async fn job_row(
    state: &AppState,
    caller: &Caller,
    job: &Job,
) -> Result<(JobRow, Option<Clip>), ApiError> {
    let clip = state.store.get_clip(&caller.scope, job.clip_id).await?;
    let view = job_view(state, caller, job).await?;
    let percent = if view.progress.total > 0 {
        100.0 * view.progress.done as f64 / view.progress.total as f64
    } else {
        0.0
    };
    Ok((
        JobRow {
            vehicle_id: clip.as_ref().and_then(|c| c.vehicle_id.clone()),
            duration: job_duration(job, state.store.now()),
            percent,
            is_final: job.status.is_final(),
            job: view,
        },
        clip,
    ))
}

/// Filters of the jobs list; empty form fields mean "any".
#[derive(Debug, Deserialize)]
pub struct ListFilter {
    pub status: Option<String>,
    pub vehicle_id: Option<String>,
    pub cursor: Option<String>,
}

fn non_empty(v: Option<String>) -> Option<String> {
    v.map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

/// `GET /dashboard`: jobs, newest first, filtered like `GET /jobs`.
async fn jobs_page(
    State(state): State<AppState>,
    caller: Result<Caller, ApiError>,
    Query(filter): Query<ListFilter>,
) -> Result<Html<String>, PageError> {
    let caller = caller?;
    let status = non_empty(filter.status);
    let vehicle_id = non_empty(filter.vehicle_id);
    let query = JobListQuery {
        status: status.clone(),
        vehicle_id: vehicle_id.clone(),
        cursor: non_empty(filter.cursor),
        limit: None,
    };
    let (jobs, next_cursor) = list_job_rows(&state, &caller, query).await?;
    let mut rows = Vec::with_capacity(jobs.len());
    for job in &jobs {
        rows.push(job_row(&state, &caller, job).await?.0);
    }
    render(
        "jobs.html",
        context! {
            rows,
            next_cursor,
            status,
            vehicle_id,
            statuses => crate::domain::JobStatus::ALL.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
            who => caller.scope.to_string(),
        },
    )
}

/// One line of the job page's pair table: the served pair and, with ground truth, its errors.
#[derive(Serialize)]
struct PairRow {
    pair: PairPoseView,
    /// Rotation angle of the estimate, degrees.
    rotation_deg: Option<f64>,
    colour: String,
    rotation_error_deg: Option<f64>,
    translation_error_deg: Option<f64>,
    error_deg: Option<f64>,
}

fn pair_row(pair: PairPoseView, metrics: Option<&MetricsView>) -> PairRow {
    let metric = metrics.and_then(|m| m.per_pair.iter().find(|p| p.index == pair.index));
    let rotation_deg = pair.pose.as_ref().map(|p| {
        let w = p.rotation_wxyz[0].abs().min(1.0);
        2.0 * w.acos().to_degrees()
    });
    PairRow {
        rotation_deg,
        colour: plots::confidence_colour(pair.confidence),
        rotation_error_deg: metric.and_then(|m| m.rotation_deg),
        translation_error_deg: metric.and_then(|m| m.translation_deg),
        error_deg: metric.and_then(|m| m.error_deg),
        pair,
    }
}

/// One stage of the timings chart.
#[derive(Serialize)]
struct TimingRow {
    stage: String,
    ms: f64,
    percent: f64,
}

/// `GET /dashboard/jobs/{id}`.
async fn job_page(
    State(state): State<AppState>,
    caller: Result<Caller, ApiError>,
    Path(id): Path<String>,
) -> Result<Html<String>, PageError> {
    let caller = caller?;
    let job = load_job(&state, &caller, &id).await?;
    let (row, clip) = job_row(&state, &caller, &job).await?;
    let poses = poses_view(&state, &caller, &job).await?;
    let metrics = metrics_view(&job)?;
    let trajectory_svg = plots::trajectory_svg(&poses.trajectory, &poses.pairs);
    let (recall_svg, histogram_svg) = match &metrics {
        Some(m) => {
            let errors: Vec<Option<f64>> = m.per_pair.iter().map(|p| p.error_deg).collect();
            (
                Some(plots::recall_svg(&errors, [m.auc5, m.auc10, m.auc20])),
                Some(plots::histogram_svg(&errors)),
            )
        }
        None => (None, None),
    };
    let max_ms = row.job.timings.values().copied().fold(0.0, f64::max);
    let timings: Vec<TimingRow> = row
        .job
        .timings
        .iter()
        .map(|(stage, &ms)| TimingRow {
            stage: stage.clone(),
            ms,
            percent: if max_ms > 0.0 {
                100.0 * ms / max_ms
            } else {
                0.0
            },
        })
        .collect();
    let trajectory_points = poses.trajectory.len();
    let pairs: Vec<PairRow> = poses
        .pairs
        .into_iter()
        .map(|p| pair_row(p, metrics.as_ref()))
        .collect();
    render(
        "job.html",
        context! {
            row,
            frame_count => clip.as_ref().and_then(|c| c.frame_count),
            trajectory_svg,
            trajectory_points,
            pairs,
            metrics,
            recall_svg,
            histogram_svg,
            timings,
            max_error_deg => plots::MAX_ERROR_DEG,
            who => caller.scope.to_string(),
        },
    )
}

/// Which pose the epipolar lines of a pair come from: the motion prior when the pair carries one
/// (the point of drawing them: does the prior agree with the matches?), else the estimate.
fn epipolar_source<P>(prior: Option<P>, pose: Option<P>) -> Option<(&'static str, P)> {
    match (prior, pose) {
        (Some(prior), _) => Some(("prior", prior)),
        (None, Some(pose)) => Some(("estimate", pose)),
        (None, None) => None,
    }
}

/// `GET /dashboard/jobs/{id}/pairs/{k}`.
async fn pair_page(
    State(state): State<AppState>,
    caller: Result<Caller, ApiError>,
    Path((id, k)): Path<(String, u32)>,
) -> Result<Html<String>, PageError> {
    let caller = caller?;
    let job = load_job(&state, &caller, &id).await?;
    let poses = poses_view(&state, &caller, &job).await?;
    let count = poses.pairs.len();
    let Some(pair) = poses.pairs.into_iter().find(|p| p.index == k) else {
        return Err(ApiError::not_found("pair", format!("{k} of job {}", job.id)).into());
    };
    let metrics = metrics_view(&job)?;
    let source = epipolar_source(pair.prior.as_ref(), pair.pose.as_ref()).map(|(s, _)| s);
    let row = pair_row(pair, metrics.as_ref());
    render(
        "pair.html",
        context! {
            job_id => job.id.to_string(),
            row,
            epipolar_source => source,
            previous => k.checked_sub(1),
            next => (((k as usize) + 1) < count).then_some(k + 1),
            who => caller.scope.to_string(),
        },
    )
}

/// `GET /dashboard/assets/{name}`: the script and the style sheet compiled into the binary.
async fn asset(Path(name): Path<String>) -> Response {
    let (body, kind) = match name.as_str() {
        "app.js" => (APP_JS, "text/javascript; charset=utf-8"),
        "style.css" => (STYLE_CSS, "text/css; charset=utf-8"),
        _ => {
            return PageError(ApiError::not_found("dashboard asset", name)).into_response();
        }
    };
    ([(header::CONTENT_TYPE, kind)], body).into_response()
}

/// Where a login may send the browser: a dashboard path of this site, nothing else (no open
/// redirect to another host through `//host` or a scheme).
fn safe_next(next: Option<&str>) -> &str {
    match next {
        Some(n) if n.starts_with("/dashboard") && !n.contains("//") && !n.contains('\\') => n,
        _ => "/dashboard",
    }
}

/// `GET /dashboard/login`.
async fn login_page() -> Result<Html<String>, PageError> {
    render("login.html", context! {})
}

/// The login form.
#[derive(Debug, Deserialize)]
pub struct LoginForm {
    pub key: String,
    pub next: Option<String>,
}

/// `POST /dashboard/login`: checks the key like the API does and, when it is active, stores it
/// in the API's cookie (HttpOnly: page scripts never see it; SameSite=Strict: other sites'
/// requests never carry it) and sends the browser on.
async fn log_in(State(state): State<AppState>, Form(form): Form<LoginForm>) -> Response {
    let token = form.key.trim();
    let known = match state.store.api_key_for_token(token).await {
        Ok(Some(key)) if key.is_active() => Ok(()),
        Ok(Some(key)) => Err(format!("API key {} has been revoked", key.id)),
        Ok(None) => Err("unknown API key".to_string()),
        Err(e) => return PageError(ApiError::from(e)).into_response(),
    };
    if let Err(message) = known {
        return PageError(ApiError::new(ErrorCode::Unauthorized, message)).into_response();
    }
    // Tokens are `dpk_` + hex: nothing in them needs quoting inside a cookie value.
    if !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return PageError(ApiError::invalid("key", "not an API key")).into_response();
    }
    let cookie = format!("{API_KEY_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict");
    see_other(safe_next(form.next.as_deref()), Some(cookie))
}

/// `POST /dashboard/logout`: forgets the cookie.
async fn log_out() -> Response {
    let cookie = format!("{API_KEY_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
    see_other("/dashboard/login", Some(cookie))
}

fn see_other(location: &str, cookie: Option<String>) -> Response {
    let mut response = StatusCode::SEE_OTHER.into_response();
    if let Ok(v) = HeaderValue::from_str(location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    if let Some(v) = cookie.and_then(|c| HeaderValue::from_str(&c).ok()) {
        response.headers_mut().insert(header::SET_COOKIE, v);
    }
    response
}

/// Options of the match picture.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MatchPictureQuery {
    /// `1` (or `true`) draws epipolar lines through a few inlier matches: of the pair's motion
    /// prior when it has one, else of its estimated pose (the `x-epipolar-source` header says which).
    pub epipolar: Option<String>,
}

fn parse_flag(field: &str, v: Option<&str>) -> Result<bool, ApiError> {
    match v.map(str::trim) {
        None | Some("") | Some("0") | Some("false") | Some("no") => Ok(false),
        Some("1") | Some("true") | Some("yes") => Ok(true),
        Some(other) => Err(ApiError::invalid(
            field,
            format!("`{other}` is not a flag (use 1 or 0)"),
        )),
    }
}

/// The two frames of a pair side by side with its matches, green inliers and red outliers.
#[utoipa::path(get, path = "/jobs/{id}/pairs/{k}/matches.png", tag = "results",
    params(("id" = Uuid, Path, description = "job id"),
        ("k" = u32, Path, description = "pair index (`index` in `/poses`)"), MatchPictureQuery),
    responses((status = 200, content_type = "image/png",
            description = "frame i left, frame j right; header `x-epipolar-source`: `prior`, `estimate` or `none`"),
        (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody, description = "no API key, or an unknown or revoked one"),
        (status = 404, body = ErrorBody, description = "unknown job or pair, or another fleet's")))]
pub async fn get_pair_matches_png(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, k)): Path<(String, u32)>,
    Query(q): Query<MatchPictureQuery>,
) -> Result<Response, ApiError> {
    let epipolar = parse_flag("epipolar", q.epipolar.as_deref())?;
    let job = load_job(&state, &caller, &id).await?;
    let (row, matches) = pair_matches(&state, &caller, &job, k).await?;
    let record: crate::domain::spec::PairRecord =
        crate::api::jobs::decode("pair result", &row.result)?;
    let source = epipolar
        .then(|| epipolar_source(record.prior, record.pose))
        .flatten();
    let clip = state
        .store
        .get_clip(&caller.scope, job.clip_id)
        .await?
        .ok_or_else(|| ApiError::not_found("clip", job.clip_id))?;
    let (blobs, limits, job_id) = (state.blobs.clone(), state.decode_limits.clone(), job.id);
    let frames = [row.frame_i, row.frame_j];
    let pose = source.map(|(_, record)| record.to_pose());
    let png = on_drawing_thread(move || {
        let [a, b] = picture::frame_pair(&blobs, job_id, &clip, frames, &limits)?;
        let fundamental = match pose {
            Some(pose) => {
                let spec = crate::worker::tasks::clip_spec(&clip).map_err(|e| {
                    picture::PictureError::Spec {
                        clip: clip.id.to_string(),
                        detail: e.to_string(),
                    }
                })?;
                let k_i = spec.camera.intrinsics(a.width(), a.height());
                let k_j = spec.camera.intrinsics(b.width(), b.height());
                Some(fundamental_j_i(&pose, &k_i, &k_j))
            }
            None => None,
        };
        let canvas = draw_matches(&a, &b, &matches, fundamental.as_ref());
        Ok(picture::png_bytes(&canvas)?)
    })
    .await
    .map_err(|e| match e {
        picture::PictureError::FrameMissing { .. } => {
            ApiError::new(ErrorCode::NotFound, e.to_string())
        }
        e => ApiError::internal(e),
    })?;
    let source_name = source.map_or("none", |(s, _)| s);
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
            (
                header::HeaderName::from_static(EPIPOLAR_SOURCE_HEADER),
                HeaderValue::from_static(source_name),
            ),
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static("private, max-age=60"),
            ),
        ],
        png,
    )
        .into_response())
}

/// Pictures drawn at once by this process; further requests wait their turn, so a burst of views
/// (or a first view of a long video, which decodes it) cannot take every core from the workers.
const MAX_CONCURRENT_DRAWINGS: usize = 2;
static DRAWINGS: tokio::sync::Semaphore =
    tokio::sync::Semaphore::const_new(MAX_CONCURRENT_DRAWINGS);

/// Runs `f` on a named OS thread (decoding and drawing are compute, never run on the runtime)
/// and awaits its answer.
async fn on_drawing_thread<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, picture::PictureError> + Send + 'static,
) -> Result<T, picture::PictureError> {
    // The semaphore is never closed; holding the permit until the answer arrives bounds threads.
    let _permit = DRAWINGS.acquire().await.ok();
    let (tx, rx) = tokio::sync::oneshot::channel();
    let spawned = std::thread::Builder::new()
        .name("dashboard-draw".into())
        .spawn(move || {
            let _ = tx.send(f());
        });
    if let Err(e) = spawned {
        return Err(picture::PictureError::Thread(format!("cannot start: {e}")));
    }
    rx.await.unwrap_or_else(|_| {
        Err(picture::PictureError::Thread(
            "ended without an answer (it panicked)".into(),
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_parse_and_durations_read_well() {
        for name in [
            "base.html",
            "jobs.html",
            "job.html",
            "pair.html",
            "error.html",
        ] {
            assert!(TEMPLATES.get_template(name).is_ok(), "{name} parses");
        }
        assert_eq!(format_duration(1234), "1.2 s");
        assert_eq!(format_duration(184_000), "3 min 04 s");
        assert_eq!(format_duration(7_500_000), "2 h 05 min");
        assert!(parse_flag("epipolar", Some("1")).unwrap());
        assert!(!parse_flag("epipolar", None).unwrap());
        assert!(parse_flag("epipolar", Some("maybe")).is_err());
        assert_eq!(
            safe_next(Some("/dashboard/jobs/x?y=1")),
            "/dashboard/jobs/x?y=1"
        );
        for bad in [
            "//evil.example/dashboard",
            "https://evil.example",
            "/dashboard//x",
            "/jobs",
        ] {
            assert_eq!(safe_next(Some(bad)), "/dashboard", "{bad}");
        }
    }

    #[test]
    fn epipolar_lines_come_from_the_prior_when_the_pair_has_one() {
        assert_eq!(epipolar_source(Some(1), Some(2)), Some(("prior", 1)));
        assert_eq!(epipolar_source(None, Some(2)), Some(("estimate", 2)));
        assert_eq!(epipolar_source::<u8>(None, None), None);
    }
}
