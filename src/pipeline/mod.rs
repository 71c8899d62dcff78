//! Synchronous compute, one pair of frames at a time. Knows nothing of tokio, sqlx or axum: the
//! worker calls it on its own compute threads, `dashpose eval` calls it directly.
//!
//! ```text
//! frame ─► FeatureExtractor (sift | learned) ─► Features ──┐
//! frame ─► FeatureExtractor ──────────────────► Features ──┴─► matcher ─► estimator ─► PairEstimate
//!                                       (prior from the regressor, when one exists, feeds both)
//! ```
//!
//! Which stages run is a [`Mode`], the paper's ablations (Table III). A mode whose model has not
//! landed is an error ([`PipelineError::ModeUnavailable`]), never a silent fallback. The motion
//! prior (`prior.rs`) is computed whenever the mode needs it or the config asks for it (the
//! service always does, so every stored pair carries its prior).

pub mod correlation;
pub mod decode;
pub mod estimate;
pub mod features;
pub mod image_io;
pub mod learned;
pub mod matching;
pub mod onnx;
pub mod prior;
pub mod scorer;
pub mod sift;
pub mod timings;

use std::fmt;
use std::str::FromStr;

use image::GrayImage;

pub use estimate::PairEstimate;
pub use features::{FeatureExtractor, Features, Keypoint, PriorMap};
pub use matching::{Match, MatchOptions};
pub use timings::StageTimings;

use crate::geometry::{Intrinsics, RansacOptions};

/// Errors of the compute pipeline. `is_retryable` tells the queue whether another attempt may help.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("pipeline mode `{mode}` is not available yet: {reason}")]
    ModeUnavailable { mode: String, reason: String },
    #[error("unknown {what} `{value}` (expected one of: {expected})")]
    UnknownChoice {
        what: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("cannot read image {path}: {source}")]
    ImageRead {
        path: String,
        source: image::ImageError,
    },
    #[error("image {path} is {width}x{height}; at least {min}x{min} pixels are needed")]
    ImageTooSmall {
        path: String,
        width: u32,
        height: u32,
        min: u32,
    },
    #[error("stored features are corrupt: {0}")]
    CorruptFeatures(String),
    #[error("feature extraction failed: {0}")]
    Extraction(String),
    #[error(transparent)]
    Onnx(#[from] onnx::OnnxError),
}

impl PipelineError {
    /// Only environmental failures are worth retrying; bad input fails the same way every time.
    pub fn is_retryable(&self) -> bool {
        false
    }
}

/// The pipeline's stages, as the paper's ablations (Table III).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// 0: the regressed motion prior is the answer.
    Regressor,
    /// 1: matcher without prior + RANSAC (until the learned matcher lands: mutual NN + ratio).
    Ransac,
    /// 2: matcher with epipolar-line encoding + RANSAC.
    EpiRansac,
    /// 3: matcher without prior + prior-aware hypothesis scorer.
    PriorScorer,
    /// 4: the full pipeline.
    Full,
}

impl Mode {
    pub const NAMES: &'static str = "regressor, ransac, epi-ransac, prior-scorer, full";

    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Regressor => "regressor",
            Mode::Ransac => "ransac",
            Mode::EpiRansac => "epi-ransac",
            Mode::PriorScorer => "prior-scorer",
            Mode::Full => "full",
        }
    }

    /// Modes whose answer or whose matcher/scorer use the motion prior.
    pub fn needs_prior(&self) -> bool {
        !matches!(self, Mode::Ransac)
    }

    /// Every mode but the regressor's matches keypoints.
    pub fn needs_keypoints(&self) -> bool {
        !matches!(self, Mode::Regressor)
    }
}

impl FromStr for Mode {
    type Err = PipelineError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "regressor" => Mode::Regressor,
            "ransac" => Mode::Ransac,
            "epi-ransac" => Mode::EpiRansac,
            "prior-scorer" => Mode::PriorScorer,
            "full" => Mode::Full,
            _ => {
                return Err(PipelineError::UnknownChoice {
                    what: "mode",
                    value: s.to_string(),
                    expected: Mode::NAMES,
                })
            }
        })
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which feature stage runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureKind {
    Sift,
    Learned,
}

impl FeatureKind {
    pub const NAMES: &'static str = "sift, learned";

    pub fn as_str(&self) -> &'static str {
        match self {
            FeatureKind::Sift => "sift",
            FeatureKind::Learned => "learned",
        }
    }
}

impl FromStr for FeatureKind {
    type Err = PipelineError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "sift" => Ok(FeatureKind::Sift),
            "learned" => Ok(FeatureKind::Learned),
            _ => Err(PipelineError::UnknownChoice {
                what: "feature stage",
                value: s.to_string(),
                expected: FeatureKind::NAMES,
            }),
        }
    }
}

impl fmt::Display for FeatureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Keypoint budget per frame: enough for ~1000 inliers on KITTI, as the peer's 4000 SIFT budget.
pub const DEFAULT_MAX_KEYPOINTS: usize = 4000;

/// Everything that decides what one pipeline instance computes.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    pub mode: Mode,
    pub features: FeatureKind,
    pub max_keypoints: usize,
    pub matching: MatchOptions,
    pub ransac: RansacOptions,
    /// Compute the motion prior even when the mode does not need it (reported with the pair).
    pub prior: bool,
    /// How the prior-scorer mode picks from its top-100 batch (`scorer.rs`; learned by default).
    pub batch_pick: scorer::BatchPick,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Ransac,
            features: FeatureKind::Sift,
            max_keypoints: DEFAULT_MAX_KEYPOINTS,
            matching: MatchOptions::default(),
            ransac: RansacOptions::default(),
            prior: true,
            batch_pick: scorer::BatchPick::default(),
        }
    }
}

impl PipelineConfig {
    /// What the service's workers run: the default stages plus guided re-matching in the motion
    /// prior's epipolar band (measured in README "Motion prior": KITTI 06 degraded AUC@5 0.640 →
    /// 0.747, clean 0.936 → 0.937). `eval` keeps it off by default so its modes stay the paper's
    /// ablations (`--guided` turns it on).
    pub fn service() -> Self {
        let mut config = Self::default();
        config.matching.guided = true;
        config
    }

    pub fn computes_prior(&self) -> bool {
        self.prior || self.mode.needs_prior()
    }
}

/// One pipeline instance, owned by one compute thread (extractors and the prior hold ONNX
/// sessions).
pub struct Pipeline {
    config: PipelineConfig,
    /// `None` in the regressor mode, which matches nothing.
    extractor: Option<Box<dyn FeatureExtractor>>,
    prior: Option<prior::MotionPrior>,
    /// The hypothesis scorer's session (prior-scorer mode).
    scorer: Option<scorer::HypothesisScorer>,
}

impl Pipeline {
    /// Builds the stages the config asks for; a stage that does not exist yet is an error.
    pub fn new(config: PipelineConfig) -> Result<Self, PipelineError> {
        match config.mode {
            Mode::Ransac | Mode::Regressor | Mode::PriorScorer => {}
            other => {
                return Err(PipelineError::ModeUnavailable {
                    mode: other.to_string(),
                    reason: "its learned models have not landed (see README, Status)".into(),
                })
            }
        }
        let extractor = match config.mode.needs_keypoints() {
            true => Some(new_extractor(config.features, config.max_keypoints)?),
            false => None,
        };
        let prior = match config.computes_prior() {
            true => Some(prior::MotionPrior::new()?),
            false => None,
        };
        let scorer = match (config.mode, config.batch_pick) {
            (Mode::PriorScorer, scorer::BatchPick::Learned) => {
                Some(scorer::HypothesisScorer::new()?)
            }
            // Non-learned picks still take the scorer's path (same top-100 batch) without a session.
            _ => None,
        };
        Ok(Self {
            config,
            extractor,
            prior,
            scorer,
        })
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Features of one frame (and its prior map when the prior runs), with the stages' ms.
    pub fn extract(
        &mut self,
        image: &GrayImage,
    ) -> Result<(Features, StageTimings), PipelineError> {
        let mut timings = StageTimings::default();
        let mut features = match &mut self.extractor {
            Some(extractor) => timings.time("features", || extractor.extract(image))?,
            None => {
                image_io::check_frame_size(image, "frame")?;
                Features {
                    width: image.width(),
                    height: image.height(),
                    ..Features::default()
                }
            }
        };
        if let Some(prior) = &mut self.prior {
            features.prior_map = Some(timings.time("prior_map", || prior.map(image))?);
        }
        Ok((features, timings))
    }

    /// Relative pose `T_b_a` of one pair from stored features. Never fails: a pair without a
    /// pose carries the reason in `failure`; a prior that cannot be computed leaves `prior`
    /// empty (and is the failure in the regressor mode).
    pub fn estimate_pair(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
    ) -> PairEstimate {
        let mut timings = StageTimings::default();
        let prior = self
            .prior
            .as_mut()
            .map(|p| timings.time("regressor", || p.regress(a, b, k_a, k_b)));
        let prior_pose = match &prior {
            Some(Ok(pose)) => Some(*pose),
            _ => None,
        };
        let mut out = match self.config.mode {
            Mode::Regressor => PairEstimate::default(),
            Mode::PriorScorer => estimate::estimate_pair_with(
                &self.config,
                a,
                b,
                k_a,
                k_b,
                prior_pose.as_ref(),
                Some(scorer::ScorerSlot(self.scorer.as_mut())),
            ),
            _ => estimate::estimate_pair(&self.config, a, b, k_a, k_b, prior_pose.as_ref()),
        };
        match prior {
            Some(Ok(pose)) => out.prior = Some(pose),
            Some(Err(err)) if self.config.mode == Mode::Regressor => {
                out.failure = Some(format!("motion prior: {err}"))
            }
            _ => {}
        }
        if self.config.mode == Mode::Regressor {
            out.pose = out.prior;
        }
        timings.merge(&out.timings);
        out.timings = timings;
        out
    }
}

fn new_extractor(
    kind: FeatureKind,
    max_keypoints: usize,
) -> Result<Box<dyn FeatureExtractor>, PipelineError> {
    match kind {
        FeatureKind::Sift => {
            let options = sift::SiftOptions {
                max_keypoints,
                ..Default::default()
            };
            Ok(Box::new(sift::SiftExtractor::new(options)?))
        }
        FeatureKind::Learned => Ok(Box::new(learned::LearnedExtractor::new(max_keypoints)?)),
    }
}
