//! What a clip asks for and what its job produced, as the API stores it and the worker reads it:
//! the validated upload spec ([`ClipSpec`], kept in `clips.metadata`), the payload of pair-batch
//! tasks ([`PairBatch`]), and the JSON records of results ([`PairRecord`], [`MatchRecord`],
//! [`TrajectoryPoint`], [`MetricsRecord`]) kept in `pair_results` and on the job row. Plain serde
//! types; the API has its own view types, the store treats these as opaque JSON.

use serde::{Deserialize, Serialize};

use crate::geometry::{Intrinsics, RelativePose};

/// How the camera is described: full pinhole intrinsics, or a horizontal field of view (focal from
/// the frame width, principal point at the frame centre, known once frames are decoded).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSpec {
    Pinhole(Intrinsics),
    HfovDeg(f64),
}

impl CameraSpec {
    /// Intrinsics for frames of `width` x `height` pixels.
    pub fn intrinsics(&self, width: u32, height: u32) -> Intrinsics {
        match *self {
            CameraSpec::Pinhole(k) => k,
            CameraSpec::HfovDeg(hfov) => Intrinsics::from_hfov(hfov, width, height),
        }
    }
}

/// Which frames of the clip are used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SamplingSpec {
    All,
    EveryNth(u32),
    Fps(f64),
    /// A frame each time the GPS distance travelled since the last kept frame reaches this many
    /// metres (videos with GPS only); stationary stretches are skipped and listed. Which source
    /// frames were kept is known only once prepare has read the clip's GPS: it stores them in
    /// the job's telemetry record (`telemetry::DistanceSampling::kept_source_frames`).
    EveryM(f64),
}

impl SamplingSpec {
    /// Source frame (line of a ground-truth file) of sampled frame `k`; `None` under fps
    /// resampling, where a sampled frame has no single source. Distance sampling reads it from
    /// `kept`, the source frames prepare kept (ignored by the other policies).
    pub fn source_index(&self, k: usize, kept: &[u32]) -> Option<usize> {
        match *self {
            SamplingSpec::All => Some(k),
            SamplingSpec::EveryNth(n) => Some(k * n.max(1) as usize),
            SamplingSpec::Fps(_) => None,
            SamplingSpec::EveryM(_) => kept.get(k).map(|&s| s as usize),
        }
    }
}

/// Which frame pairs are estimated, in sampled-frame indices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairPlan {
    /// Every `i` in steps of `stride`, paired with `i + gap` for each gap in `min_gap..=max_gap`.
    Gaps {
        min_gap: u32,
        max_gap: u32,
        stride: u32,
    },
    Explicit(Vec<[u32; 2]>),
}

/// A pair list that does not fit the decoded clip.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    #[error(
        "pairs[{index}] = [{i}, {j}] is outside the clip's {frames} frames (indices 0..{frames})"
    )]
    OutOfRange {
        index: usize,
        i: u32,
        j: u32,
        frames: u32,
    },
    #[error("the pair policy yields no pairs for a clip of {frames} frames")]
    Empty { frames: u32 },
}

impl PairPlan {
    /// The consecutive-frame policy: what a trajectory needs and the default.
    pub const CONSECUTIVE: PairPlan = PairPlan::Gaps {
        min_gap: 1,
        max_gap: 1,
        stride: 1,
    };

    /// The planned pairs for a clip of `frames` sampled frames, in order.
    pub fn pairs(&self, frames: u32) -> Result<Vec<[u32; 2]>, PlanError> {
        let pairs = match self {
            PairPlan::Gaps {
                min_gap,
                max_gap,
                stride,
            } => {
                let mut out = Vec::new();
                let mut i = 0u32;
                while i < frames {
                    for gap in *min_gap..=*max_gap {
                        match i.checked_add(gap) {
                            Some(j) if j < frames => out.push([i, j]),
                            _ => break,
                        }
                    }
                    i = i.saturating_add((*stride).max(1));
                }
                out
            }
            PairPlan::Explicit(pairs) => {
                if let Some((index, &[i, j])) = pairs
                    .iter()
                    .enumerate()
                    .find(|(_, p)| p[0] >= frames || p[1] >= frames)
                {
                    return Err(PlanError::OutOfRange {
                        index,
                        i,
                        j,
                        frames,
                    });
                }
                pairs.clone()
            }
        };
        if pairs.is_empty() {
            return Err(PlanError::Empty { frames });
        }
        Ok(pairs)
    }
}

/// The kind of file the clip was uploaded as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClipSource {
    Video,
    Zip,
    Tar,
}

/// File name of the uploaded video or archive inside a clip's blob directory (never the client's
/// name).
pub const CLIP_FILE: &str = "clip";
/// File name of the uploaded ground truth inside a clip's blob directory.
pub const GROUND_TRUTH_FILE: &str = "ground_truth.txt";
/// File name of a GPX or NMEA side file uploaded with the clip (the `telemetry` part).
pub const TELEMETRY_SIDE_FILE: &str = "telemetry_side";

/// Which feature stage a job's frames go through (`metadata.features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureStage {
    /// SIFT in Rust. The default of specs stored before the choice existed: what they ran.
    #[default]
    Sift,
    /// The project's learned extractor (`models/extractor.onnx`).
    Learned,
}

/// Which matcher and pose estimator a job's pairs go through (`metadata.estimator`). What each
/// one runs is said once, in `crate::pipeline::PipelineConfig::for_job`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// Mutual nearest neighbours + ratio test, re-matched in the motion prior's epipolar band,
    /// LO-RANSAC. The default of specs stored before the choice existed: what they ran.
    #[default]
    Guided,
    /// The paper's estimator: learned matcher with the prior's epipolar encoding + learned
    /// hypothesis scorer over the top-100 six-point hypotheses.
    Full,
}

/// A job's pipeline: its feature stage and its estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct PipelineChoice {
    pub features: FeatureStage,
    pub estimator: Estimator,
}

impl PipelineChoice {
    /// What an upload that names neither `features` nor `estimator` gets: SIFT + the paper's
    /// estimator, the better of the two on the shared KITTI 06 frames through the service (mean
    /// AUC@5 over clean and degraded 0.869 against guided's 0.842; README "Per-job pipeline
    /// choice"). Not [`PipelineChoice::default`], which is what specs stored before the choice ran.
    pub const SERVICE_DEFAULT: PipelineChoice = PipelineChoice {
        features: FeatureStage::Sift,
        estimator: Estimator::Full,
    };
}

/// A choice name that is not one of the allowed values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown `{value}`; expected {expected}")]
pub struct UnknownChoice {
    pub value: String,
    pub expected: &'static str,
}

impl FeatureStage {
    pub const EXPECTED: &'static str = "sift or learned";

    pub fn as_str(&self) -> &'static str {
        match self {
            FeatureStage::Sift => "sift",
            FeatureStage::Learned => "learned",
        }
    }
}

impl std::str::FromStr for FeatureStage {
    type Err = UnknownChoice;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "sift" => Ok(FeatureStage::Sift),
            "learned" => Ok(FeatureStage::Learned),
            _ => Err(UnknownChoice {
                value: s.to_owned(),
                expected: Self::EXPECTED,
            }),
        }
    }
}

impl Estimator {
    pub const EXPECTED: &'static str = "guided or full";

    pub fn as_str(&self) -> &'static str {
        match self {
            Estimator::Guided => "guided",
            Estimator::Full => "full",
        }
    }
}

impl std::str::FromStr for Estimator {
    type Err = UnknownChoice;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "guided" => Ok(Estimator::Guided),
            "full" => Ok(Estimator::Full),
            _ => Err(UnknownChoice {
                value: s.to_owned(),
                expected: Self::EXPECTED,
            }),
        }
    }
}

impl std::fmt::Display for PipelineChoice {
    /// `features+estimator`, e.g. `sift+full`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}+{}", self.features.as_str(), self.estimator.as_str())
    }
}

/// The validated upload: everything the worker needs besides the clip's files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipSpec {
    pub camera: CameraSpec,
    pub sampling: SamplingSpec,
    pub pairs: PairPlan,
    pub source: ClipSource,
    /// A KITTI `poses.txt` was uploaded with the clip (line k = source frame k).
    pub ground_truth: bool,
    /// The job's feature stage (absent from specs stored before the choice: `sift`).
    #[serde(default)]
    pub features: FeatureStage,
    /// The job's estimator (absent from specs stored before the choice: `guided`).
    #[serde(default)]
    pub estimator: Estimator,
    /// Clip time, seconds, of the first fix of a GPX/NMEA side file ([`TELEMETRY_SIDE_FILE`]);
    /// `None`: aligned from the container's creation time when that overlaps, else 0.
    #[serde(default)]
    pub telemetry_offset_s: Option<f64>,
}

impl ClipSpec {
    /// The pipeline the clip's jobs run.
    pub fn pipeline(&self) -> PipelineChoice {
        PipelineChoice {
            features: self.features,
            estimator: self.estimator,
        }
    }
}

/// One planned pair: its position in the job's pair list and its two sampled frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannedPair {
    pub index: u32,
    pub i: u32,
    pub j: u32,
}

/// Payload of a `pairs` task: a batch of pairs and the intrinsics resolved by prepare.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairBatch {
    pub intrinsics: Intrinsics,
    pub pairs: Vec<PlannedPair>,
    /// The pipeline whose feature stage prepare ran; the pairs must run the same one (absent
    /// from payloads queued before the choice: what those ran).
    #[serde(default)]
    pub pipeline: PipelineChoice,
}

/// A pose in stored form: `T_j_i` (maps points of frame i into frame j), unit translation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
}

impl PoseRecord {
    pub fn from_pose(pose: &RelativePose) -> Self {
        let t = pose.translation;
        Self {
            rotation_wxyz: pose.quaternion_wxyz(),
            translation: [t.x, t.y, t.z],
        }
    }

    pub fn to_pose(&self) -> RelativePose {
        let [w, x, y, z] = self.rotation_wxyz;
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let [tx, ty, tz] = self.translation;
        RelativePose::new(q.to_rotation_matrix(), nalgebra::Vector3::new(tx, ty, tz))
    }
}

/// Served pairs whose confidence is below this are flagged `low_confidence` (at read time, never
/// stored). With the hypothesis scorer the confidence is its predicted label (1 at 0°, 0 at 20°
/// mean R/t error), so 0.5 means an expected error of about 10°; in inlier-count modes it is the
/// inlier ratio, and half the matches disagreeing with the pose is as suspicious.
pub const LOW_CONFIDENCE_BELOW: f64 = 0.5;

/// The stored result of one pair (`pair_results.result`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairRecord {
    /// `None` when the pair failed; `failure` says why.
    pub pose: Option<PoseRecord>,
    /// The motion prior, once a regressor exists.
    pub prior: Option<PoseRecord>,
    /// In [0, 1].
    pub confidence: f64,
    pub num_inliers: u32,
    pub num_matches: u32,
    pub failure: Option<String>,
    /// Stage milliseconds of this pair.
    pub timings: Vec<(String, f64)>,
    /// Which motion prior the estimate used: `none`, `regressor`, `telemetry` (gyro + GPS) or
    /// `combined` (absent in records from before telemetry).
    #[serde(default)]
    pub prior_source: Option<String>,
    /// GPS distance between the two frames, metres: the pair's metric scale.
    #[serde(default)]
    pub scale_m: Option<f64>,
    /// The pipeline that estimated the pair (absent in records from before the choice).
    #[serde(default)]
    pub pipeline: Option<PipelineChoice>,
    /// The pose is the motion prior because the estimator failed for this reason (the service
    /// answers such pairs with their prior, confidence 0); absent for estimated poses.
    #[serde(default)]
    pub prior_fallback: Option<String>,
}

impl PairRecord {
    /// `confidence` below [`LOW_CONFIDENCE_BELOW`] (NaN included).
    pub fn is_low_confidence(&self) -> bool {
        self.confidence.is_nan() || self.confidence < LOW_CONFIDENCE_BELOW
    }
}

/// Keypoints, matches and inlier flags of one pair (`pair_results.matches`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatchRecord {
    /// Pixel positions `[x, y]` in frame i and in frame j.
    pub keypoints_i: Vec<[f32; 2]>,
    pub keypoints_j: Vec<[f32; 2]>,
    /// `[index into keypoints_i, index into keypoints_j]`.
    pub matches: Vec<[u32; 2]>,
    pub inliers: Vec<bool>,
}

/// One frame of the chained trajectory: camera-to-world pose (world = frame 0's camera, as
/// KITTI `poses.txt`). Monocular pairs have no scale: every chained step has unit length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPoint {
    pub frame: u32,
    pub rotation_wxyz: [f64; 4],
    pub position: [f64; 3],
}

/// Error of one pair against ground truth; failures have no angles and count as infinite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairMetric {
    pub index: u32,
    pub frames: [u32; 2],
    pub rotation_deg: Option<f64>,
    pub translation_deg: Option<f64>,
    /// max(rotation, translation) error, the protocol's pair error; `None` for a failed pair.
    pub error_deg: Option<f64>,
}

/// Accuracy of a job against ground truth (`jobs.metrics`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    pub auc5: f64,
    pub auc10: f64,
    pub auc20: f64,
    pub pairs: u32,
    pub failures: u32,
    pub per_pair: Vec<PairMetric>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn low_confidence_flags_nan_and_values_below_the_threshold() {
        let mut r = PairRecord {
            pose: None,
            prior: None,
            confidence: LOW_CONFIDENCE_BELOW,
            num_inliers: 0,
            num_matches: 0,
            failure: None,
            timings: Vec::new(),
            prior_source: None,
            scale_m: None,
            pipeline: None,
            prior_fallback: None,
        };
        assert!(!r.is_low_confidence());
        r.confidence = LOW_CONFIDENCE_BELOW - 1e-9;
        assert!(r.is_low_confidence());
        r.confidence = f64::NAN;
        assert!(r.is_low_confidence());
    }

    #[test]
    fn gap_policy_pairs_every_stride_with_each_gap_inside_the_clip() {
        let plan = PairPlan::Gaps {
            min_gap: 1,
            max_gap: 2,
            stride: 2,
        };
        assert_eq!(plan.pairs(5).unwrap(), vec![[0, 1], [0, 2], [2, 3], [2, 4]]);
        assert_eq!(
            PairPlan::CONSECUTIVE.pairs(3).unwrap(),
            vec![[0, 1], [1, 2]]
        );
        assert_eq!(
            PairPlan::CONSECUTIVE.pairs(1),
            Err(PlanError::Empty { frames: 1 })
        );
    }

    #[test]
    fn explicit_pairs_outside_the_clip_name_the_pair() {
        let plan = PairPlan::Explicit(vec![[0, 1], [2, 9]]);
        let err = plan.pairs(5).unwrap_err();
        assert_eq!(
            err,
            PlanError::OutOfRange {
                index: 1,
                i: 2,
                j: 9,
                frames: 5
            }
        );
        assert!(err.to_string().contains("pairs[1]"));
    }

    #[test]
    fn source_index_maps_sampled_frames_to_video_frames_under_every_policy() {
        let kept = [0, 26, 50];
        assert_eq!(SamplingSpec::All.source_index(4, &kept), Some(4));
        assert_eq!(SamplingSpec::EveryNth(3).source_index(4, &kept), Some(12));
        assert_eq!(SamplingSpec::Fps(5.0).source_index(1, &kept), None);
        assert_eq!(SamplingSpec::EveryM(5.0).source_index(1, &kept), Some(26));
        assert_eq!(SamplingSpec::EveryM(5.0).source_index(3, &kept), None);
    }

    #[test]
    fn specs_and_batches_stored_before_the_pipeline_choice_read_as_what_they_ran() {
        let spec = ClipSpec {
            camera: CameraSpec::HfovDeg(90.0),
            sampling: SamplingSpec::All,
            pairs: PairPlan::CONSECUTIVE,
            source: ClipSource::Zip,
            ground_truth: false,
            features: FeatureStage::Learned,
            estimator: Estimator::Full,
            telemetry_offset_s: None,
        };
        let mut json = serde_json::to_value(&spec).unwrap();
        assert_eq!(json["features"], "learned");
        assert_eq!(json["estimator"], "full");
        let back: ClipSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, spec);
        let map = json.as_object_mut().unwrap();
        map.remove("features");
        map.remove("estimator");
        let old: ClipSpec = serde_json::from_value(json).unwrap();
        let ran = PipelineChoice {
            features: FeatureStage::Sift,
            estimator: Estimator::Guided,
        };
        assert_eq!(old.pipeline(), ran);
        let batch: PairBatch = serde_json::from_value(serde_json::json!({
            "intrinsics": Intrinsics::new(700.0, 700.0, 600.0, 180.0),
            "pairs": [{"index": 0, "i": 0, "j": 1}],
        }))
        .unwrap();
        assert_eq!(batch.pipeline, ran);
        assert_eq!(ran.to_string(), "sift+guided");
    }

    #[test]
    fn pose_record_round_trips() {
        let pose = RelativePose::new(
            nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.05),
            nalgebra::Vector3::new(0.0, 0.6, 0.8),
        );
        let back = PoseRecord::from_pose(&pose).to_pose();
        // Quaternion round trip in f64: errors at the 1e-12 level.
        assert!(back.error_against(&pose).max_deg() < 1e-6);
    }
}
