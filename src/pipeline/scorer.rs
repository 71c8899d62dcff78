//! The prior-aware hypothesis scorer (paper III-C, DESIGN step 4): RANSAC draws
//! [`HYPOTHESES`] six-point samples, keeps the [`TOP_HYPOTHESES`] with the most inliers at the
//! paper's squared Sampson threshold, and `models/scorer.onnx` (trained by `training/scorer`, see
//! `models/scorer.md`) picks the final one from that batch; the pick is refined on its inliers.
//!
//! ```text
//! matches ─► Correspondences ─► 8 chunks × 125 six-point samples (rayon), inlier count
//!         ─► top 100 = batch
//! batch ─► per hypothesis: inlier CDF (64) │ prior Sampson of the 6 seeds (6) + pose-to-prior
//!          angles (2) │ seed descriptors (D)
//!       ─► scorer.onnx (normalised across the batch) ─► logits ─► argmax ─► LO + polish ─► pose
//! ```
//!
//! The features are built here and nowhere else: `dashpose harvest` writes the very rows this
//! module feeds the network, so training and inference cannot drift apart. [`BatchPick`] also
//! offers MSAC and inlier-count picks of the same batch (the comparison that shows the gain is
//! the network's, not the refinement's). Owns one ONNX session (through `onnx.rs`); depends on
//! `geometry` and the pipeline's features and matches, nothing above.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2};

use super::features::Features;
use super::matching::Match;
use super::onnx::{model_path, OnnxError, OnnxModel, OutputTensor};
use rayon::prelude::*;

use crate::geometry::ransac::{merge_chunks, Consensus, Estimator, InlierCount, Score};
use crate::geometry::relative::RelativePoseEstimator;
use crate::geometry::sampson::SAMPSON_THRESHOLD_PAPER_PX2;
use crate::geometry::{
    estimate_from_batch, fundamental_from_essential, hypothesis_chunks, relative_pose_hypotheses,
    Correspondences, EssentialModel, GeometryError, Hypothesis, Intrinsics, MinimalSample,
    RansacOptions, RansacReport, RelativePose,
};

/// Environment variable that overrides the scorer model path.
pub const MODEL_ENV: &str = "DASHPOSE_SCORER_MODEL";
/// The committed model, relative to the repository root.
pub const MODEL_RELATIVE: &str = "models/scorer.onnx";
/// Six-point samples drawn per pair (the paper's N; no adaptive stop, the batch needs them all).
pub const HYPOTHESES: usize = 1000;
/// Hypotheses the network scores, best by inlier count first (paper: 100).
pub const TOP_HYPOTHESES: usize = 100;
/// Bins of the inlier CDF, `δ_k = (k + 1) / CDF_BINS · d_eps` (paper: n_b = 64).
pub const CDF_BINS: usize = 64;
/// Correspondences of one six-point sample.
pub const SEEDS: usize = 6;
/// The hypothesis's own agreement with the prior: rotation and translation-direction angles
/// between the two poses, in degrees (an addition to the paper's seed distances, see
/// `models/scorer.md`: the seeds' distances alone left the net below "nearest to the prior").
pub const PRIOR_POSE_FEATURES: usize = 2;
/// Squared Sampson distances of the seeds under the prior are capped here (px²): a seed at an
/// epipole is infinitely far, and the network's `log1p` input must stay finite.
pub const PRIOR_DISTANCE_CAP_PX2: f32 = 1.0e6;
const OUTPUT_NAMES: [&str; 1] = ["logits"];

/// The scorer model this process uses: `$DASHPOSE_SCORER_MODEL`, else the committed file.
pub fn default_model_path() -> PathBuf {
    model_path(MODEL_ENV, MODEL_RELATIVE)
}

/// How the final hypothesis is chosen from the top-100 batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BatchPick {
    /// `models/scorer.onnx` (ablation 3).
    #[default]
    Learned,
    /// Highest MSAC support at the same threshold (baseline on the same batch).
    Msac,
    /// Most inliers (the batch's first hypothesis).
    InlierCount,
}

impl BatchPick {
    pub const NAMES: &'static str = "learned, msac, inliers";

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "learned" => Some(Self::Learned),
            "msac" => Some(Self::Msac),
            "inliers" => Some(Self::InlierCount),
            _ => None,
        }
    }
}

/// The RANSAC options of hypothesis generation as in the paper: [`HYPOTHESES`] six-point samples,
/// inlier count at `d_eps` = 12.6 px², the top [`TOP_HYPOTHESES`] kept; LO refines the pick.
pub fn ransac_options(seed: u64) -> RansacOptions {
    RansacOptions {
        threshold_px: SAMPSON_THRESHOLD_PAPER_PX2.sqrt(),
        max_iterations: HYPOTHESES,
        min_iterations: HYPOTHESES,
        seed,
        sample: MinimalSample::SixPoint,
        consensus: crate::geometry::ConsensusKind::InlierCount,
        local_optimization: true,
        top_k: TOP_HYPOTHESES,
        ..RansacOptions::default()
    }
}

/// The paper's batch under `options` ([`ransac_options`]): the top [`TOP_HYPOTHESES`] of
/// [`HYPOTHESES`] six-point samples by inlier count. The samples run in fixed chunks on the rayon
/// pool (on 2 cores about half the time of one loop) and the batch is the same for any number of
/// threads, since each chunk has its own seed and the merge is ordered.
pub fn hypothesis_batch(
    data: &Correspondences,
    options: &RansacOptions,
) -> Vec<Hypothesis<EssentialModel>> {
    let chunks: Vec<_> = (0..hypothesis_chunks(options))
        .into_par_iter()
        .map(|chunk| relative_pose_hypotheses(data, options, chunk))
        .collect();
    merge_chunks(chunks, options.top_k)
}

/// [`hypothesis_batch`], with the errors of a pair that cannot give one: fewer correspondences
/// than a sample, or no sample with a model.
fn checked_batch(
    data: &Correspondences,
    options: &RansacOptions,
) -> Result<Vec<Hypothesis<EssentialModel>>, GeometryError> {
    let needed = options.sample.size();
    if data.len() < needed {
        return Err(GeometryError::TooFewCorrespondences {
            needed,
            got: data.len(),
        });
    }
    let batch = hypothesis_batch(data, options);
    if batch.is_empty() {
        return Err(GeometryError::NoModelFound);
    }
    Ok(batch)
}

/// `b_k = #(d² < δ_k) / n` for `δ_k = (k + 1) / CDF_BINS · d_eps` (paper III-C); `residuals_sq`
/// are squared Sampson distances in px² of all `n` correspondences.
pub fn inlier_cdf(residuals_sq: &[f64], out: &mut [f32]) {
    debug_assert_eq!(out.len(), CDF_BINS);
    out.fill(0.0);
    let bin_width = SAMPSON_THRESHOLD_PAPER_PX2 / CDF_BINS as f64;
    // Histogram of the bin each inlier first counts in, then a running sum: O(n + bins).
    for r in residuals_sq {
        if *r < SAMPSON_THRESHOLD_PAPER_PX2 {
            // d² < δ_k  ⇔  k ≥ floor(d² / w) (k is 0-based, δ_k = (k + 1) w).
            let k = ((*r / bin_width).floor() as usize).min(CDF_BINS - 1);
            out[k] += 1.0;
        }
    }
    let n = residuals_sq.len().max(1) as f32;
    let mut acc = 0.0;
    for b in out.iter_mut() {
        acc += *b;
        *b = acc / n;
    }
}

/// Squared Sampson distances (px²) of a sample's seeds under the prior's `F`, ascending (the
/// seeds are an unordered set to the network), capped at [`PRIOR_DISTANCE_CAP_PX2`].
pub fn prior_seed_distances(
    data: &Correspondences,
    prior_f: &Matrix3<f64>,
    sample: &[usize],
    out: &mut [f32],
) {
    for (o, &i) in out.iter_mut().zip(sample) {
        let d = data.sampson_distance_sq_at(prior_f, i) as f32;
        *o = if d.is_finite() {
            d.min(PRIOR_DISTANCE_CAP_PX2)
        } else {
            PRIOR_DISTANCE_CAP_PX2
        };
    }
    out.sort_by(f32::total_cmp);
}

/// Per match, the descriptor feature the scorer sees: `|d_a - d_b|` of the matched keypoints
/// (`dim` floats each, row-major). Element-wise so that a matcher's descriptors of another width
/// only change the model's input width.
#[derive(Debug, Clone, Default)]
pub struct MatchDescriptors {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl MatchDescriptors {
    pub fn new(a: &Features, b: &Features, matches: &[Match]) -> Self {
        let dim = a.descriptor_dim.min(b.descriptor_dim);
        let mut data = Vec::with_capacity(matches.len() * dim);
        for m in matches {
            let (da, db) = (a.descriptor(m.a as usize), b.descriptor(m.b as usize));
            data.extend(da.iter().zip(db).take(dim).map(|(x, y)| (x - y).abs()));
        }
        Self { dim, data }
    }

    fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Width of one feature row: CDF, prior distances, pose-to-prior angles, mean seed descriptor.
pub fn feature_width(descriptor_dim: usize) -> usize {
    CDF_BINS + SEEDS + PRIOR_POSE_FEATURES + descriptor_dim
}

/// Builds the network's input rows (`batch.len()` rows of [`feature_width`] floats) into reused
/// buffers.
#[derive(Debug, Default)]
pub struct FeatureBuilder {
    residuals: Vec<f64>,
    pub rows: Vec<f32>,
}

impl FeatureBuilder {
    /// One row per hypothesis: `[b_1..b_64 | sorted prior d² of the 6 seeds | rotation and
    /// translation angle (deg) to the prior | mean over the seeds of |d_a - d_b|]`. Residuals use the estimator's own cheirality gate (as the inlier count
    /// that ranked the batch).
    pub fn fill(
        &mut self,
        data: &Correspondences,
        batch: &[Hypothesis<EssentialModel>],
        descriptors: &MatchDescriptors,
        prior: &RelativePose,
    ) {
        let prior_f = fundamental_from_essential(
            &prior.essential(),
            data.intrinsics().0,
            data.intrinsics().1,
        );
        let width = feature_width(descriptors.dim);
        self.rows.clear();
        self.rows.resize(batch.len() * width, 0.0);
        self.residuals.resize(data.len(), 0.0);
        let estimator = RelativePoseEstimator::new(
            data,
            MinimalSample::SixPoint,
            SAMPSON_THRESHOLD_PAPER_PX2.sqrt(),
        );
        for (h, row) in batch.iter().zip(self.rows.chunks_exact_mut(width)) {
            estimator.residuals_sq(&h.model, &mut self.residuals);
            let (cdf, rest) = row.split_at_mut(CDF_BINS);
            let (seeds, rest) = rest.split_at_mut(SEEDS);
            let (agreement, desc) = rest.split_at_mut(PRIOR_POSE_FEATURES);
            inlier_cdf(&self.residuals, cdf);
            prior_seed_distances(data, &prior_f, &h.sample, seeds);
            let e = h.model.pose.error_against(prior);
            agreement[0] = e.rotation_deg as f32;
            agreement[1] = e.translation_deg as f32;
            let scale = 1.0 / h.sample.len().max(1) as f32;
            for &i in &h.sample {
                for (o, v) in desc.iter_mut().zip(descriptors.row(i)) {
                    *o += v * scale;
                }
            }
        }
    }
}

/// Errors of the scored estimator.
#[derive(Debug, thiserror::Error)]
pub enum ScorerError {
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    #[error(transparent)]
    Onnx(#[from] OnnxError),
    #[error("scorer model {path}: output has {got} scores for {expected} hypotheses")]
    OutputShape {
        path: PathBuf,
        got: usize,
        expected: usize,
    },
}

/// `models/scorer.onnx` as a session, owned by the pipeline's compute thread.
pub struct HypothesisScorer {
    model: OnnxModel,
    features: FeatureBuilder,
    outputs: [OutputTensor; 1],
}

impl HypothesisScorer {
    /// Opens the default model ([`default_model_path`]).
    pub fn new() -> Result<Self, OnnxError> {
        Self::from_model(&default_model_path())
    }

    pub fn from_model(path: &Path) -> Result<Self, OnnxError> {
        Ok(Self {
            model: OnnxModel::open(path)?,
            features: FeatureBuilder::default(),
            outputs: Default::default(),
        })
    }

    /// One logit per row of `rows` (`count` rows of `width`).
    fn logits(&mut self, count: usize, width: usize) -> Result<&[f32], ScorerError> {
        let Self {
            model,
            features,
            outputs,
        } = self;
        model.run(&[1, count, width], &features.rows, &OUTPUT_NAMES, outputs)?;
        let got = outputs[0].data.len();
        if got != count {
            return Err(ScorerError::OutputShape {
                path: model.path().to_path_buf(),
                got,
                expected: count,
            });
        }
        Ok(&outputs[0].data)
    }
}

/// The hook `estimate.rs` takes: the scored estimator is wanted; the session is needed for the
/// learned pick only (MSAC and inlier-count picks of the same batch run without one).
pub struct ScorerSlot<'a>(pub Option<&'a mut HypothesisScorer>);

/// The consensus that ranks by inlier count inside the loop and picks from the batch by
/// [`BatchPick`]. Records the pick's logit (learned) and the first error (a failed session run
/// falls back to the inlier-count pick and is reported, never swallowed).
pub struct BatchConsensus<'a> {
    pick: BatchPick,
    scorer: Option<&'a mut HypothesisScorer>,
    data: &'a Correspondences,
    descriptors: &'a MatchDescriptors,
    prior: RelativePose,
    pub picked: Option<usize>,
    pub logit: Option<f32>,
    pub error: Option<ScorerError>,
}

impl Consensus<EssentialModel> for BatchConsensus<'_> {
    fn score(&self, residuals_sq: &[f64], threshold_sq: f64) -> Score {
        <InlierCount as Consensus<EssentialModel>>::score(&InlierCount, residuals_sq, threshold_sq)
    }

    fn select(&mut self, batch: &[Hypothesis<EssentialModel>]) -> Option<usize> {
        if batch.is_empty() {
            return None;
        }
        let pick = match (self.pick, self.scorer.as_deref_mut()) {
            (BatchPick::InlierCount, _) => Some(0),
            (BatchPick::Msac, _) => Some(msac_pick(self.data, batch)),
            (BatchPick::Learned, None) => Some(0),
            (BatchPick::Learned, Some(scorer)) => {
                scorer
                    .features
                    .fill(self.data, batch, self.descriptors, &self.prior);
                let width = feature_width(self.descriptors.dim);
                match scorer.logits(batch.len(), width) {
                    Ok(logits) => {
                        let best = argmax(logits);
                        self.logit = Some(logits[best]);
                        Some(best)
                    }
                    Err(err) => {
                        self.error = Some(err);
                        Some(0)
                    }
                }
            }
        };
        self.picked = pick;
        pick
    }
}

fn argmax(values: &[f32]) -> usize {
    values
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

/// Index of the hypothesis with the highest MSAC support `Σ (1 - min(d², τ²)/τ²)` at the paper's
/// threshold, over the same gated residuals as the learned pick.
pub fn msac_pick(data: &Correspondences, batch: &[Hypothesis<EssentialModel>]) -> usize {
    let tau_sq = SAMPSON_THRESHOLD_PAPER_PX2;
    let estimator = RelativePoseEstimator::new(data, MinimalSample::SixPoint, tau_sq.sqrt());
    let mut residuals = vec![0.0; data.len()];
    let supports: Vec<f32> = batch
        .iter()
        .map(|h| {
            estimator.residuals_sq(&h.model, &mut residuals);
            residuals
                .iter()
                .map(|r| 1.0 - r.min(tau_sq) / tau_sq)
                .sum::<f64>() as f32
        })
        .collect();
    argmax(&supports)
}

/// What the scored estimator returns.
#[derive(Debug, Clone)]
pub struct ScoredReport {
    pub report: RansacReport,
    /// Index of the pick in `report.top_hypotheses`.
    pub picked: usize,
    /// The network's predicted label of the pick (sigmoid of its logit), learned pick only; served
    /// pairs below `domain::spec::LOW_CONFIDENCE_BELOW` are flagged.
    pub confidence: Option<f64>,
}

/// Everything one scored estimate needs besides the correspondences.
pub struct ScoredInputs<'a> {
    pub a: &'a Features,
    pub b: &'a Features,
    pub matches: &'a [Match],
    pub prior: &'a RelativePose,
    pub pick: BatchPick,
    pub seed: u64,
}

/// The paper's estimator on pixel correspondences of `inputs.matches`: hypotheses, batch pick,
/// refinement of the pick on its inliers, cheirality decomposition.
pub fn estimate_scored(
    scorer: Option<&mut HypothesisScorer>,
    points_a: &[Point2<f64>],
    points_b: &[Point2<f64>],
    k_a: &Intrinsics,
    k_b: &Intrinsics,
    inputs: &ScoredInputs<'_>,
) -> Result<ScoredReport, ScorerError> {
    let data = Correspondences::new(points_a, points_b, k_a, k_b)?;
    let descriptors = match inputs.pick {
        BatchPick::Learned => MatchDescriptors::new(inputs.a, inputs.b, inputs.matches),
        _ => MatchDescriptors::default(),
    };
    let mut consensus = BatchConsensus {
        pick: inputs.pick,
        scorer,
        data: &data,
        descriptors: &descriptors,
        prior: *inputs.prior,
        picked: None,
        logit: None,
        error: None,
    };
    let options = ransac_options(inputs.seed);
    let batch = checked_batch(&data, &options)?;
    let report = estimate_from_batch(&data, &options, &mut consensus, batch)?;
    if let Some(err) = consensus.error {
        return Err(err);
    }
    Ok(ScoredReport {
        report,
        picked: consensus.picked.unwrap_or(0),
        confidence: consensus.logit.map(|l| 1.0 / (1.0 + (-(l as f64)).exp())),
    })
}

/// The training rows of one pair (`dashpose harvest`): the top-100 batch by inlier count with its
/// feature rows (exactly what [`BatchConsensus`] feeds the network) and each hypothesis's pose.
#[derive(Debug, Clone)]
pub struct HarvestedBatch {
    pub width: usize,
    /// `hypotheses.len()` rows of `width` floats.
    pub rows: Vec<f32>,
    pub hypotheses: Vec<Hypothesis<EssentialModel>>,
}

/// Generates the batch as [`estimate_scored`] does (same options and seed, so the same batch) and
/// builds its feature rows.
pub fn harvest_batch(
    points_a: &[Point2<f64>],
    points_b: &[Point2<f64>],
    k_a: &Intrinsics,
    k_b: &Intrinsics,
    inputs: &ScoredInputs<'_>,
) -> Result<HarvestedBatch, ScorerError> {
    let data = Correspondences::new(points_a, points_b, k_a, k_b)?;
    let descriptors = MatchDescriptors::new(inputs.a, inputs.b, inputs.matches);
    let hypotheses = checked_batch(&data, &ransac_options(inputs.seed))?;
    let mut builder = FeatureBuilder::default();
    builder.fill(&data, &hypotheses, &descriptors, inputs.prior);
    Ok(HarvestedBatch {
        width: feature_width(descriptors.dim),
        rows: builder.rows,
        hypotheses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdf_counts_strictly_below_each_bin_edge() {
        let w = SAMPSON_THRESHOLD_PAPER_PX2 / CDF_BINS as f64;
        // 0 → bin 0; just below the first edge → bin 0; exactly on it → bin 1 (strict `<`);
        // d_eps itself and beyond are outliers.
        let r = [
            0.0,
            w * 0.999,
            w,
            5.0 * w + 1e-9,
            SAMPSON_THRESHOLD_PAPER_PX2,
            1e9,
            f64::NAN,
        ];
        let mut cdf = [0.0f32; CDF_BINS];
        inlier_cdf(&r, &mut cdf);
        let n = r.len() as f32;
        assert_eq!(cdf[0], 2.0 / n);
        assert_eq!(cdf[1], 3.0 / n);
        assert_eq!(cdf[4], 3.0 / n);
        assert_eq!(cdf[5], 4.0 / n);
        assert_eq!(cdf[CDF_BINS - 1], 4.0 / n);
        assert!(
            cdf.windows(2).all(|p| p[0] <= p[1]),
            "a CDF never decreases"
        );
    }

    #[test]
    fn cdf_last_bin_is_the_inlier_ratio_at_d_eps() {
        let r: Vec<f64> = (0..200).map(|i| i as f64 * 0.1).collect();
        let mut cdf = [0.0f32; CDF_BINS];
        inlier_cdf(&r, &mut cdf);
        let inliers = r
            .iter()
            .filter(|d| **d < SAMPSON_THRESHOLD_PAPER_PX2)
            .count();
        assert_eq!(cdf[CDF_BINS - 1], inliers as f32 / 200.0);
    }

    #[test]
    fn prior_distances_are_sorted_and_finite() {
        use crate::geometry::synthetic::{street_scene, SceneOptions};
        let p = street_scene(3, &SceneOptions::default());
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        // Under the true F the seeds are inliers (0.5 px noise → d² ≪ d_eps); under a prior
        // rotated by 90° they are far.
        let f_true = fundamental_from_essential(&p.pose_b_a.essential(), &p.k, &p.k);
        let seeds: Vec<usize> = (0..p.is_inlier.len())
            .filter(|&i| p.is_inlier[i])
            .take(SEEDS)
            .collect();
        let mut out = [0.0f32; SEEDS];
        prior_seed_distances(&data, &f_true, &seeds, &mut out);
        assert!(out.windows(2).all(|w| w[0] <= w[1]));
        assert!(out[SEEDS - 1] < SAMPSON_THRESHOLD_PAPER_PX2 as f32);
        let zero = Matrix3::zeros();
        prior_seed_distances(&data, &zero, &seeds, &mut out);
        assert!(out
            .iter()
            .all(|d| d.is_finite() && *d <= PRIOR_DISTANCE_CAP_PX2));
    }

    #[test]
    fn the_batch_is_the_same_on_one_thread_and_on_several() {
        use crate::geometry::synthetic::{street_scene, SceneOptions};
        let p = street_scene(
            5,
            &SceneOptions {
                num_points: 300,
                outlier_ratio: 0.3,
                ..Default::default()
            },
        );
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        let options = ransac_options(11);
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a pool")
                .install(|| hypothesis_batch(&data, &options))
        };
        let (one, three) = (on(1), on(3));
        assert_eq!(one.len(), TOP_HYPOTHESES);
        let key = |b: &[Hypothesis<EssentialModel>]| -> Vec<(Vec<usize>, usize)> {
            b.iter()
                .map(|h| (h.sample.clone(), h.num_inliers))
                .collect()
        };
        assert_eq!(key(&one), key(&three));
        assert!(
            one.windows(2).all(|w| w[0].num_inliers >= w[1].num_inliers),
            "best first"
        );
        // 70 % inliers: the best of 1000 samples has (nearly) all of them.
        let inliers = p.is_inlier.iter().filter(|f| **f).count();
        assert!(one[0].num_inliers as f64 >= 0.95 * inliers as f64);
    }
}
