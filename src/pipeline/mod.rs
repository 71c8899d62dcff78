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
pub mod downscale;
pub mod estimate;
pub mod features;
pub mod image_io;
pub mod learned;
pub mod matcher;
pub mod matching;
pub mod onnx;
pub mod prior;
pub mod refine;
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

use crate::domain::spec::{Estimator, FeatureStage, PipelineChoice};
use crate::geometry::{Intrinsics, RansacOptions, RelativePose};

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
    /// 1: matcher without prior + RANSAC.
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

    /// Modes whose pose comes from the prior-aware hypothesis scorer (ablations 3 and 4).
    pub fn uses_scorer(&self) -> bool {
        matches!(self, Mode::PriorScorer | Mode::Full)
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

    /// Lowe's ratio of mutual-NN matching for this stage's descriptors. SIFT: 0.8, as Lowe and
    /// the peer. Learned: 0.9, chosen (with NCC refinement on) on four held-out KITTI-size
    /// synthetic renders by mean AUC@5 of `eval --mode ransac` (0.8 / 0.85 / 0.9 / 0.95 / 1:
    /// 0.650 / 0.726 / 0.768 / 0.764 / 0.761; `models/extractor.md`, session 8): its 1/8-resolution
    /// descriptors make near neighbours similar, so Lowe's 0.8 rejects most true matches.
    pub fn default_ratio(&self) -> f32 {
        match self {
            FeatureKind::Sift => matching::DEFAULT_RATIO,
            FeatureKind::Learned => LEARNED_RATIO,
        }
    }
}

/// [`FeatureKind::default_ratio`] of the learned extractor.
pub const LEARNED_RATIO: f32 = 0.9;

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

/// Which matcher pairs the keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatcherKind {
    /// Mutual nearest neighbours + ratio test (`matching.rs`), optionally re-matched in the
    /// prior's epipolar band (`MatchOptions::guided`).
    Mnn,
    /// The learned attention matcher (`matcher.rs`); the epipolar encoding is on in the modes
    /// that use the prior for matching (epi-ransac, full).
    Learned,
}

impl MatcherKind {
    pub const NAMES: &'static str = "mnn, learned";

    pub fn as_str(&self) -> &'static str {
        match self {
            MatcherKind::Mnn => "mnn",
            MatcherKind::Learned => "learned",
        }
    }

    /// The keypoint budget per frame this matcher is run at: the learned matcher's training size
    /// ([`matcher::MATCHER_KEYPOINTS`]), SIFT's default for mutual NN.
    pub fn default_keypoints(&self) -> usize {
        match self {
            MatcherKind::Mnn => DEFAULT_MAX_KEYPOINTS,
            MatcherKind::Learned => matcher::MATCHER_KEYPOINTS,
        }
    }
}

impl FromStr for MatcherKind {
    type Err = PipelineError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mnn" => Ok(MatcherKind::Mnn),
            "learned" => Ok(MatcherKind::Learned),
            _ => Err(PipelineError::UnknownChoice {
                what: "matcher",
                value: s.to_string(),
                expected: MatcherKind::NAMES,
            }),
        }
    }
}

impl fmt::Display for MatcherKind {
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
    /// Pyramid levels of the learned extractor, as scales of the frame
    /// ([`learned::PYRAMID_SCALES`]; `[1.0]` runs the frame alone). SIFT builds its own.
    pub pyramid: Vec<f32>,
    pub matcher: MatcherKind,
    pub matching: MatchOptions,
    pub ransac: RansacOptions,
    /// Compute the motion prior even when the mode does not need it (reported with the pair).
    pub prior: bool,
    /// How the prior-scorer mode picks from its top-100 batch (`scorer.rs`; learned by default).
    pub batch_pick: scorer::BatchPick,
    /// A pair the estimator fails on (too few matches or inliers) is answered by its motion prior,
    /// flagged (`PairEstimate::prior_fallback`, confidence 0). Off by default so `eval`'s modes
    /// stay the paper's ablations, where a failure counts as an infinite error.
    pub prior_fallback: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Ransac,
            features: FeatureKind::Sift,
            max_keypoints: DEFAULT_MAX_KEYPOINTS,
            pyramid: learned::PYRAMID_SCALES.to_vec(),
            matcher: MatcherKind::Mnn,
            matching: MatchOptions::default(),
            ransac: RansacOptions::default(),
            prior: true,
            batch_pick: scorer::BatchPick::default(),
            prior_fallback: false,
        }
    }
}

impl PipelineConfig {
    /// The default config with `features`, that stage's matching ratio
    /// ([`FeatureKind::default_ratio`]) and its RANSAC cheirality gate (learned:
    /// [`crate::geometry::ransac::LEARNED_GATE_MIN_PARALLAX_THRESHOLDS`]); every command and the
    /// service start from it.
    pub fn with_features(features: FeatureKind) -> Self {
        let mut config = Self {
            features,
            ..Self::default()
        };
        config.matching.ratio = features.default_ratio();
        if features == FeatureKind::Learned {
            config.ransac.gate_min_parallax_thresholds =
                crate::geometry::ransac::LEARNED_GATE_MIN_PARALLAX_THRESHOLDS;
        }
        config
    }

    /// What the service's workers run for a job that does not choose: [`PipelineConfig::for_job`]
    /// of [`PipelineChoice::SERVICE_DEFAULT`] (the choice, and why, in README "Per-job pipeline
    /// choice").
    pub fn service() -> Self {
        Self::for_job(PipelineChoice::SERVICE_DEFAULT)
    }

    /// What each per-job choice means, the one place that says it:
    /// - `guided`: mutual nearest neighbours + ratio test on [`DEFAULT_MAX_KEYPOINTS`]
    ///   keypoints, re-matched in the motion prior's epipolar band, LO-RANSAC (README "Motion
    ///   prior": KITTI 06 degraded AUC@5 0.640 → 0.747 from the re-matching, clean 0.936 → 0.937).
    ///   `eval` keeps the re-matching off by default so its modes stay the paper's ablations.
    /// - `full`: the paper's estimator, [`Mode::Full`] — the learned matcher with the prior's
    ///   epipolar encoding and the learned hypothesis scorer — on
    ///   [`matcher::MATCHER_KEYPOINTS`] keypoints, the budget it was trained and sized for (as
    ///   `eval --matcher learned`).
    ///
    /// The feature stage is the job's in both. Every service pipeline computes the prior, so
    /// every stored pair carries it.
    pub fn for_job(choice: PipelineChoice) -> Self {
        let features = match choice.features {
            FeatureStage::Sift => FeatureKind::Sift,
            FeatureStage::Learned => FeatureKind::Learned,
        };
        // The service answers a pair the estimator fails on with its flagged prior (README
        // "Learned matcher and the ablation table": degraded KITTI full 0.815 → 0.844 AUC@5);
        // `eval` keeps it off unless `--prior-fallback`.
        let mut config = Self {
            prior: true,
            prior_fallback: true,
            ..Self::with_features(features)
        };
        match choice.estimator {
            Estimator::Guided => config.matching.guided = true,
            Estimator::Full => {
                config.mode = Mode::Full;
                config.matcher = MatcherKind::Learned;
                config.max_keypoints = matcher::MATCHER_KEYPOINTS;
            }
        }
        config
    }

    pub fn computes_prior(&self) -> bool {
        self.prior || self.mode.needs_prior()
    }

    /// Whether the learned matcher sees the prior's epipolar lines (paper ablations 2 and 4).
    pub fn encodes_epipolar_lines(&self) -> bool {
        matches!(self.mode, Mode::EpiRansac | Mode::Full)
    }
}

/// One pipeline instance, owned by one compute thread (extractors and the prior hold ONNX
/// sessions).
pub struct Pipeline {
    config: PipelineConfig,
    /// `None` in the regressor mode, which matches nothing.
    extractor: Option<Box<dyn FeatureExtractor>>,
    /// `Some` when `config.matcher` is learned.
    matcher: Option<matcher::LearnedMatcher>,
    prior: Option<prior::MotionPrior>,
    /// The hypothesis scorer's session (prior-scorer mode).
    scorer: Option<scorer::HypothesisScorer>,
}

impl Pipeline {
    /// Builds the stages the config asks for; a stage that does not exist yet is an error.
    pub fn new(config: PipelineConfig) -> Result<Self, PipelineError> {
        if let (Mode::EpiRansac | Mode::Full, MatcherKind::Mnn) = (config.mode, config.matcher) {
            return Err(PipelineError::ModeUnavailable {
                mode: config.mode.to_string(),
                reason:
                    "the epipolar encoding is part of the learned matcher (use --matcher learned)"
                        .into(),
            });
        }
        let extractor = match config.mode.needs_keypoints() {
            true => Some(new_extractor(&config)?),
            false => None,
        };
        let matcher = match (config.mode.needs_keypoints(), config.matcher) {
            (true, MatcherKind::Learned) => Some(matcher::LearnedMatcher::new()?),
            _ => None,
        };
        let prior = match config.computes_prior() {
            true => Some(prior::MotionPrior::new()?),
            false => None,
        };
        let scorer = match (config.mode.uses_scorer(), config.batch_pick) {
            (true, scorer::BatchPick::Learned) => Some(scorer::HypothesisScorer::new()?),
            // Non-learned picks still take the scorer's path (same top-100 batch) without a session.
            _ => None,
        };
        Ok(Self {
            config,
            extractor,
            matcher,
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
        self.estimate_pair_with(a, b, k_a, k_b, |regressed| regressed)
    }

    /// [`Pipeline::estimate_pair`] with a prior from outside the images (camera telemetry):
    /// `combine` gets the regressor's prior (when it ran) and returns the prior the matcher and
    /// the regressor mode use; `out.prior` is what it returned.
    pub fn estimate_pair_with(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
        combine: impl FnOnce(Option<RelativePose>) -> Option<RelativePose>,
    ) -> PairEstimate {
        let mut timings = StageTimings::default();
        let regressed = self
            .prior
            .as_mut()
            .map(|p| timings.time("regressor", || p.regress(a, b, k_a, k_b)));
        let (regressed, regress_error) = match regressed {
            Some(Ok(pose)) => (Some(pose), None),
            Some(Err(err)) => (None, Some(err)),
            None => (None, None),
        };
        let prior_pose = combine(regressed);
        let mut out = match self.config.mode {
            Mode::Regressor => PairEstimate::default(),
            _ => {
                let stages = estimate::LearnedStages {
                    matcher: self.matcher.as_mut(),
                    scorer: self
                        .config
                        .mode
                        .uses_scorer()
                        .then_some(scorer::ScorerSlot(self.scorer.as_mut())),
                };
                estimate::estimate_pair(&self.config, stages, a, b, k_a, k_b, prior_pose.as_ref())
            }
        };
        out.prior = prior_pose;
        if self.config.mode == Mode::Regressor {
            if let (None, Some(err)) = (prior_pose, regress_error) {
                out.failure = Some(format!("motion prior: {err}"));
            }
            out.pose = out.prior;
        }
        if self.config.prior_fallback {
            out.fall_back_to_prior();
        }
        timings.merge(&out.timings);
        out.timings = timings;
        out
    }
}

fn new_extractor(config: &PipelineConfig) -> Result<Box<dyn FeatureExtractor>, PipelineError> {
    match config.features {
        FeatureKind::Sift => {
            let options = sift::SiftOptions {
                max_keypoints: config.max_keypoints,
                ..Default::default()
            };
            Ok(Box::new(sift::SiftExtractor::new(options)?))
        }
        FeatureKind::Learned => Ok(Box::new(
            learned::LearnedExtractor::new(config.max_keypoints)?.with_pyramid(&config.pyramid)?,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_job_choice_builds_the_config_it_names() {
        let choice = |features, estimator| PipelineChoice {
            features,
            estimator,
        };
        let guided = PipelineConfig::for_job(choice(FeatureStage::Sift, Estimator::Guided));
        assert_eq!(
            (guided.mode, guided.matcher, guided.features),
            (Mode::Ransac, MatcherKind::Mnn, FeatureKind::Sift)
        );
        assert!(guided.matching.guided && guided.computes_prior());
        assert_eq!(guided.max_keypoints, DEFAULT_MAX_KEYPOINTS);
        let full = PipelineConfig::for_job(choice(FeatureStage::Sift, Estimator::Full));
        assert_eq!(
            (full.mode, full.matcher),
            (Mode::Full, MatcherKind::Learned)
        );
        assert!(full.encodes_epipolar_lines() && full.computes_prior());
        assert_eq!(full.max_keypoints, matcher::MATCHER_KEYPOINTS);
        let learned = PipelineConfig::for_job(choice(FeatureStage::Learned, Estimator::Guided));
        assert_eq!(learned.features, FeatureKind::Learned);
        assert_eq!(learned.matching.ratio, LEARNED_RATIO);
        assert_eq!(guided.matching.ratio, matching::DEFAULT_RATIO);
        // The parallax-aware cheirality gate is the learned stage's; SIFT keeps PoseLib's.
        assert_eq!(
            learned.ransac.gate_min_parallax_thresholds,
            crate::geometry::ransac::LEARNED_GATE_MIN_PARALLAX_THRESHOLDS
        );
        assert_eq!(guided.ransac.gate_min_parallax_thresholds, 0.0);
        // Service jobs on learned features run the extractor's pyramid.
        assert_eq!(learned.pyramid, learned::PYRAMID_SCALES);
    }
}
