//! The JSON shapes the API serves (and documents): separate from the store's rows and the domain
//! records, so either can change without breaking a client. Shapes here are a contract — fleet
//! tools and the back office parse them; add fields, never rename or remove them.

use std::collections::BTreeMap;

use serde::Serialize;
use utoipa::ToSchema;
use uuid::Uuid;

use super::time::rfc3339_from_millis;
use crate::domain::spec::{
    MatchRecord, MetricsRecord, PairMetric, PairRecord, PoseRecord, TrajectoryPoint,
};
use crate::domain::{Clip, Job, JobStatus, PairResult, Task, TaskKind};

/// Answer of `POST /clips`.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedView {
    pub clip_id: Uuid,
    pub job_id: Uuid,
}

/// Pairs finished out of pairs planned (0/0 until the prepare task has run).
#[derive(Debug, Serialize, ToSchema)]
pub struct ProgressView {
    pub done: u64,
    pub total: u64,
}

/// A job: one processing run of a clip.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobView {
    pub id: Uuid,
    pub clip_id: Uuid,
    /// One of `queued`, `running`, `succeeded`, `failed`, `canceled`.
    #[schema(example = "running")]
    pub status: String,
    /// The task kind that ran last: `prepare`, `pairs` or `finalize`; null before any ran.
    pub stage: Option<String>,
    pub progress: ProgressView,
    /// Milliseconds per pipeline stage, summed over the job's finished tasks.
    pub timings: BTreeMap<String, f64>,
    /// Why the job failed or was canceled.
    pub error: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

/// Sums the `timings` of finished tasks (each an object or a list of `[stage, ms]`).
pub fn timings_of_tasks(tasks: &[Task]) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    for timings in tasks.iter().filter_map(|t| t.timings.as_ref()) {
        add_timings(&mut out, timings);
    }
    out
}

fn add_timings(out: &mut BTreeMap<String, f64>, timings: &serde_json::Value) {
    let pairs: Vec<(String, f64)> = match timings {
        serde_json::Value::Object(map) => map
            .iter()
            .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
            .collect(),
        other => serde_json::from_value(other.clone()).unwrap_or_default(),
    };
    for (stage, ms) in pairs {
        *out.entry(stage).or_insert(0.0) += ms;
    }
}

impl JobView {
    /// `tasks` supply the timings of a job that has not been finalized yet.
    pub fn new(job: &Job, tasks: &[Task]) -> Self {
        let timings = match &job.timings {
            Some(t) => {
                let mut out = BTreeMap::new();
                add_timings(&mut out, t);
                out
            }
            None => timings_of_tasks(tasks),
        };
        Self {
            id: job.id.as_uuid(),
            clip_id: job.clip_id.as_uuid(),
            status: job.status.as_str().to_string(),
            stage: job.stage.map(|s: TaskKind| s.as_str().to_string()),
            progress: ProgressView {
                done: job.progress.done,
                total: job.progress.total,
            },
            timings,
            error: job.error.clone(),
            created_at: rfc3339_from_millis(job.created_at),
            started_at: job.started_at.map(rfc3339_from_millis),
            finished_at: job.finished_at.map(rfc3339_from_millis),
        }
    }
}

/// A page of `GET /jobs`, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobPage {
    pub jobs: Vec<JobView>,
    /// Pass as `cursor` for the next page; null on the last page.
    pub next_cursor: Option<String>,
}

/// An uploaded clip.
#[derive(Debug, Serialize, ToSchema)]
pub struct ClipView {
    pub id: Uuid,
    pub vehicle_id: Option<String>,
    pub captured_at: Option<String>,
    /// Sampled frames, known once the prepare task has decoded the clip.
    pub frame_count: Option<u32>,
    pub created_at: String,
    /// The validated upload spec (camera, sampling, pair plan, source kind, ground truth, and
    /// the pipeline its jobs run: `features` = `sift` | `learned`, `estimator` = `guided` |
    /// `full`).
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    /// Jobs of this clip, oldest first.
    pub job_ids: Vec<Uuid>,
}

impl ClipView {
    pub fn new(clip: &Clip, jobs: &[Job]) -> Self {
        Self {
            id: clip.id.as_uuid(),
            vehicle_id: clip.vehicle_id.clone(),
            captured_at: clip.captured_at.map(rfc3339_from_millis),
            frame_count: clip.frame_count,
            created_at: rfc3339_from_millis(clip.created_at),
            spec: clip.metadata.clone(),
            job_ids: jobs.iter().map(|j| j.id.as_uuid()).collect(),
        }
    }
}

/// A relative pose `T_j_i`: maps points of frame i's camera into frame j's, `x_j = R x_i + t`.
#[derive(Debug, Serialize, ToSchema)]
pub struct PoseView {
    /// Unit quaternion of R, `[w, x, y, z]`.
    pub rotation_wxyz: [f64; 4],
    /// R row-major.
    pub rotation_matrix: [[f64; 3]; 3],
    /// Unit translation direction (monocular pairs have no scale).
    pub translation: [f64; 3],
}

impl PoseView {
    pub fn new(record: &PoseRecord) -> Self {
        let r = record.to_pose().rotation;
        let m = r.matrix();
        Self {
            rotation_wxyz: record.rotation_wxyz,
            rotation_matrix: [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]),
            translation: record.translation,
        }
    }
}

/// The result of one frame pair.
#[derive(Debug, Serialize, ToSchema)]
pub struct PairPoseView {
    /// Position in the job's pair list (the `pair` of `/matches`).
    pub index: u32,
    /// `[i, j]`, sampled-frame indices.
    pub frames: [u32; 2],
    /// `ok` (estimated), `prior` (the estimator failed and the pose is the motion prior, see
    /// `prior_fallback`) or `failed`.
    pub status: String,
    /// The pipeline that estimated the pair, `features+estimator` (e.g. `sift+full`); null
    /// for pairs estimated before jobs chose their pipeline.
    #[schema(example = "sift+guided")]
    pub pipeline: Option<String>,
    /// Null when the pair failed.
    pub pose: Option<PoseView>,
    /// The motion prior the estimate used (see `prior_source`); null without one.
    pub prior: Option<PoseView>,
    /// Which prior that was: `none`, `regressor`, `telemetry` (gyro + GPS) or `combined` (gyro
    /// rotation + regressor translation); null for pairs estimated before telemetry existed.
    pub prior_source: Option<String>,
    /// GPS distance travelled between the two frames, metres: the pair's metric scale (`pose`
    /// keeps a unit translation). Null without GPS on both frames.
    pub scale_m: Option<f64>,
    /// In [0, 1]: the hypothesis scorer's predicted quality of the pose when it ran, else the
    /// inlier ratio.
    pub confidence: f64,
    /// `confidence` below `domain::spec::LOW_CONFIDENCE_BELOW` (0.5): treat the pose with
    /// suspicion. Derived when the pair is read, never stored.
    pub low_confidence: bool,
    pub num_inliers: u32,
    pub num_matches: u32,
    /// Why no pose was found.
    pub failure: Option<String>,
    /// Why the estimator found no pose when `status` is `prior`: the pose is then the motion
    /// prior, with confidence 0 (`low_confidence`).
    pub prior_fallback: Option<String>,
}

impl PairPoseView {
    pub fn new(row: &PairResult, record: &PairRecord) -> Self {
        Self {
            index: row.pair_index,
            frames: [row.frame_i, row.frame_j],
            status: match (&record.pose, &record.prior_fallback) {
                (Some(_), None) => "ok",
                (Some(_), Some(_)) => "prior",
                (None, _) => "failed",
            }
            .to_string(),
            pipeline: record.pipeline.map(|p| p.to_string()),
            pose: record.pose.as_ref().map(PoseView::new),
            prior: record.prior.as_ref().map(PoseView::new),
            prior_source: record.prior_source.clone(),
            scale_m: record.scale_m.filter(|m| m.is_finite()),
            confidence: record.confidence,
            low_confidence: record.is_low_confidence(),
            num_inliers: record.num_inliers,
            num_matches: record.num_matches,
            failure: record.failure.clone(),
            prior_fallback: record.prior_fallback.clone(),
        }
    }
}

/// One frame of the chained trajectory: camera-to-world, world = frame 0's camera (KITTI
/// `poses.txt` convention). Each chained step has unit length: positions have no metric scale.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrajectoryPointView {
    pub frame: u32,
    pub rotation_wxyz: [f64; 4],
    pub position: [f64; 3],
}

impl From<&TrajectoryPoint> for TrajectoryPointView {
    fn from(p: &TrajectoryPoint) -> Self {
        Self {
            frame: p.frame,
            rotation_wxyz: p.rotation_wxyz,
            position: p.position,
        }
    }
}

/// `GET /jobs/{id}/poses`.
#[derive(Debug, Serialize, ToSchema)]
pub struct PosesView {
    pub job_id: Uuid,
    pub status: String,
    /// Pairs estimated so far, by index.
    pub pairs: Vec<PairPoseView>,
    /// Empty until the job is finalized; frames the chain could not reach are absent.
    pub trajectory: Vec<TrajectoryPointView>,
}

/// `GET /jobs/{id}/matches?pair=K`.
#[derive(Debug, Serialize, ToSchema)]
pub struct MatchesView {
    pub pair: u32,
    pub frames: [u32; 2],
    /// `[x, y]` pixels in frame i.
    pub keypoints_i: Vec<[f32; 2]>,
    /// `[x, y]` pixels in frame j, where the pose was fitted to them: for learned features each
    /// match's position re-localised by normalised cross-correlation, else the keypoint.
    pub keypoints_j: Vec<[f32; 2]>,
    /// `[index into keypoints_i, index into keypoints_j]`.
    pub matches: Vec<[u32; 2]>,
    /// One flag per match: inlier of the returned pose.
    pub inliers: Vec<bool>,
}

impl MatchesView {
    pub fn new(row: &PairResult, m: MatchRecord) -> Self {
        Self {
            pair: row.pair_index,
            frames: [row.frame_i, row.frame_j],
            keypoints_i: m.keypoints_i,
            keypoints_j: m.keypoints_j,
            matches: m.matches,
            inliers: m.inliers,
        }
    }
}

/// Error of one pair against ground truth.
#[derive(Debug, Serialize, ToSchema)]
pub struct PairMetricView {
    pub index: u32,
    pub frames: [u32; 2],
    pub rotation_deg: Option<f64>,
    pub translation_deg: Option<f64>,
    /// max(rotation, translation); null for a failed pair (counted as infinite).
    pub error_deg: Option<f64>,
}

/// `GET /jobs/{id}/metrics`: AUC of the pair errors at 5/10/20 degrees (SuperGlue's protocol).
#[derive(Debug, Serialize, ToSchema)]
pub struct MetricsView {
    pub auc5: f64,
    pub auc10: f64,
    pub auc20: f64,
    pub pairs: u32,
    pub failures: u32,
    pub per_pair: Vec<PairMetricView>,
}

impl From<MetricsRecord> for MetricsView {
    fn from(m: MetricsRecord) -> Self {
        let per_pair = m
            .per_pair
            .into_iter()
            .map(|p: PairMetric| PairMetricView {
                index: p.index,
                frames: p.frames,
                rotation_deg: p.rotation_deg,
                translation_deg: p.translation_deg,
                error_deg: p.error_deg,
            })
            .collect();
        Self {
            auc5: m.auc5,
            auc10: m.auc10,
            auc20: m.auc20,
            pairs: m.pairs,
            failures: m.failures,
            per_pair,
        }
    }
}

/// Health answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct HealthView {
    pub status: String,
}

/// Parses a job status filter value.
pub fn parse_status(s: &str) -> Result<JobStatus, super::error::ApiError> {
    s.parse()
        .map_err(|e| super::error::ApiError::invalid("status", e))
}
