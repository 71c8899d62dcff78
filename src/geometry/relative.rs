//! Robust relative pose from pixel correspondences: the [`Estimator`] for essential matrices (five-
//! or six-point samples, Sampson residuals in pixels, LM local optimisation) and the public entry
//! point [`estimate_relative_pose`], which also polishes the winner and decomposes it with
//! cheirality on its inliers.

use nalgebra::{Matrix3, Point2, Vector3};

use super::essential::{in_front, pose_from_essential, poses_from_essential};
use super::five_point::essential_five_point;
use super::ransac::{
    chunk_seed, finish_batch, hypothesis_chunk, ransac, Consensus, ConsensusKind, Estimator,
    Hypothesis, InlierCount, MinimalSample, Msac, RansacOptions, RansacOutcome, UniformSampler,
    BATCH_CHUNK_SAMPLES,
};
use super::refine::{refine_relative_pose, RefineOptions, RobustLoss};
use super::{GeometryError, Intrinsics, RelativePose};

/// LO selects candidates within this multiple of the squared threshold, then lets the truncated
/// loss decide (PoseLib's `5 * max_epipolar_error²`).
const LO_CANDIDATE_FACTOR_SQ: f64 = 5.0;
/// Candidate re-selection rounds of one local optimisation.
const LO_ROUNDS: usize = 2;
/// LM iterations of one local optimisation round inside the loop (PoseLib: 25).
const LO_MAX_ITERATIONS: usize = 25;
/// LM iterations of the final Cauchy polish on the inliers (PoseLib's bundle default: 100).
const FINAL_MAX_ITERATIONS: usize = 100;
/// Median rotation-compensated displacement of the inliers below which the translation direction
/// is unreliable (≈ 3× the 0.5 px noise of the synthetic scenes; real forward motion gives ~10 px).
pub const LOW_PARALLAX_PX: f64 = 1.5;

/// Pixel correspondences between views a and b with their intrinsics, validated once. Keeps
/// pixel coordinates as separate arrays (the Sampson loop vectorises) and unit bearings (solvers).
#[derive(Debug, Clone)]
pub struct Correspondences {
    ua: Vec<f64>,
    va: Vec<f64>,
    ub: Vec<f64>,
    vb: Vec<f64>,
    bearings_a: Vec<Vector3<f64>>,
    bearings_b: Vec<Vector3<f64>>,
    k_a: Intrinsics,
    k_b: Intrinsics,
    k_a_inv: Matrix3<f64>,
    k_b_inv_t: Matrix3<f64>,
}

impl Correspondences {
    /// Checks lengths, finiteness and intrinsics.
    pub fn new(
        points_a: &[Point2<f64>],
        points_b: &[Point2<f64>],
        k_a: &Intrinsics,
        k_b: &Intrinsics,
    ) -> Result<Self, GeometryError> {
        if points_a.len() != points_b.len() {
            return Err(GeometryError::LengthMismatch {
                points_a: points_a.len(),
                points_b: points_b.len(),
            });
        }
        if !k_a.is_valid() {
            return Err(GeometryError::InvalidIntrinsics { view: 'a' });
        }
        if !k_b.is_valid() {
            return Err(GeometryError::InvalidIntrinsics { view: 'b' });
        }
        if let Some(index) = points_a.iter().zip(points_b).position(|(a, b)| {
            !(a.x.is_finite() && a.y.is_finite() && b.x.is_finite() && b.y.is_finite())
        }) {
            return Err(GeometryError::NonFinite { index });
        }
        Ok(Self {
            ua: points_a.iter().map(|p| p.x).collect(),
            va: points_a.iter().map(|p| p.y).collect(),
            ub: points_b.iter().map(|p| p.x).collect(),
            vb: points_b.iter().map(|p| p.y).collect(),
            bearings_a: points_a
                .iter()
                .map(|p| k_a.normalized_from_pixel(p).normalize())
                .collect(),
            bearings_b: points_b
                .iter()
                .map(|p| k_b.normalized_from_pixel(p).normalize())
                .collect(),
            k_a: *k_a,
            k_b: *k_b,
            k_a_inv: k_a.inverse_matrix(),
            k_b_inv_t: k_b.inverse_matrix().transpose(),
        })
    }

    pub fn len(&self) -> usize {
        self.ua.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ua.is_empty()
    }

    pub fn intrinsics(&self) -> (&Intrinsics, &Intrinsics) {
        (&self.k_a, &self.k_b)
    }

    /// Unit bearing vectors in camera a and camera b.
    pub fn bearings(&self) -> (&[Vector3<f64>], &[Vector3<f64>]) {
        (&self.bearings_a, &self.bearings_b)
    }

    /// `(u_a, v_a, u_b, v_b)` of correspondence `i` in pixels.
    #[inline]
    pub fn pixel(&self, i: usize) -> (f64, f64, f64, f64) {
        (self.ua[i], self.va[i], self.ub[i], self.vb[i])
    }

    /// `F = K_b^-T E K_a^-1`.
    #[inline]
    pub fn fundamental(&self, essential: &Matrix3<f64>) -> Matrix3<f64> {
        self.k_b_inv_t * essential * self.k_a_inv
    }

    /// Squared Sampson distances (px²) of every correspondence under `essential` into `out`.
    pub fn sampson_distances_sq(&self, essential: &Matrix3<f64>, out: &mut [f64]) {
        let f = self.fundamental(essential);
        super::sampson::sampson_distances_sq(&f, &self.ua, &self.va, &self.ub, &self.vb, out);
    }

    /// Squared Sampson distance (px²) of correspondence `i` under the fundamental matrix `f`
    /// (NaN or ∞ at an epipole, like [`Self::sampson_distances_sq`]).
    #[inline]
    pub fn sampson_distance_sq_at(&self, f: &Matrix3<f64>, i: usize) -> f64 {
        let (ua, va, ub, vb) = self.pixel(i);
        let (num, den) = super::sampson::sampson_terms(f, ua, va, ub, vb);
        num / den
    }
}

/// A relative-pose hypothesis: the essential matrix and the decomposition that put the minimal
/// sample in front of both cameras (`pose` has unit translation, `essential ∝ [t]x R`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EssentialModel {
    pub essential: Matrix3<f64>,
    pub pose: RelativePose,
}

/// What [`estimate_relative_pose`] found.
#[derive(Debug, Clone)]
pub struct RansacReport {
    /// `T_b_a` with unit translation.
    pub pose: RelativePose,
    /// `[t]x R` of `pose`.
    pub essential: Matrix3<f64>,
    /// Sampson distance below the threshold under the final model and in front of both cameras.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Correspondences within the Sampson threshold that are in front of both cameras under
    /// `pose` (the cheirality count that chose the decomposition; equals `num_inliers`).
    pub num_in_front: usize,
    /// Minimal samples drawn.
    pub iterations: usize,
    /// Consensus score of the final model (higher is better).
    pub score: f64,
    /// Flag, not error: the median rotation-compensated inlier displacement is below
    /// [`LOW_PARALLAX_PX`], so the translation direction is unreliable (near-zero translation).
    pub low_parallax: bool,
    /// The `top_k` best minimal-sample hypotheses, best first, with inlier sets.
    pub top_hypotheses: Vec<Hypothesis<EssentialModel>>,
}

/// The essential-matrix [`Estimator`] over validated correspondences.
pub struct RelativePoseEstimator<'a> {
    data: &'a Correspondences,
    sample: MinimalSample,
    /// Squared inlier threshold (px²) of the cheirality gate in `residuals_sq`.
    threshold_sq: f64,
    /// Sine of the smallest ray parallax the gate judges (0: every ray; see
    /// [`Self::with_gate_min_parallax`]).
    gate_min_parallax_sin: f64,
    lo_indices: Vec<usize>,
    lo_residuals: Vec<f64>,
}

impl<'a> RelativePoseEstimator<'a> {
    /// `threshold_px`: the inlier threshold (Sampson distance, px).
    pub fn new(data: &'a Correspondences, sample: MinimalSample, threshold_px: f64) -> Self {
        Self {
            data,
            sample,
            threshold_sq: threshold_px * threshold_px,
            gate_min_parallax_sin: 0.0,
            lo_indices: Vec::with_capacity(data.len()),
            lo_residuals: Vec::with_capacity(data.len()),
        }
    }

    /// The scoring cheirality gate judges only ray pairs whose parallax angle (sine) is at least
    /// `thresholds` inlier thresholds over the focal length
    /// ([`RansacOptions::gate_min_parallax_thresholds`]); 0 judges every ray.
    pub fn with_gate_min_parallax(mut self, thresholds: f64) -> Self {
        self.gate_min_parallax_sin =
            thresholds * self.threshold_sq.sqrt() / self.data.intrinsics().1.fx;
        self
    }
}

impl Estimator for RelativePoseEstimator<'_> {
    type Model = EssentialModel;

    fn sample_size(&self) -> usize {
        self.sample.size()
    }

    fn num_data(&self) -> usize {
        self.data.len()
    }

    fn fit(&mut self, sample: &[usize], models: &mut Vec<EssentialModel>) {
        let (ba, bb) = self.data.bearings();
        let a: [Vector3<f64>; 5] = std::array::from_fn(|k| ba[sample[k]]);
        let b: [Vector3<f64>; 5] = std::array::from_fn(|k| bb[sample[k]]);
        let solutions = essential_five_point(&a, &b);
        let mut best_sixth = f64::INFINITY;
        for e in solutions.as_slice() {
            let Some(poses) = poses_from_essential(e) else {
                continue;
            };
            for pose in poses {
                if !a.iter().zip(&b).all(|(x, y)| in_front(&pose, x, y)) {
                    continue;
                }
                let model = EssentialModel {
                    essential: *e,
                    pose,
                };
                match self.sample {
                    MinimalSample::FivePoint => models.push(model),
                    MinimalSample::SixPoint => {
                        let d2 = self
                            .data
                            .sampson_distance_sq_at(&self.data.fundamental(e), sample[5]);
                        if d2 < best_sixth || models.is_empty() {
                            best_sixth = d2;
                            models.clear();
                            models.push(model);
                        }
                    }
                }
            }
        }
    }

    fn residuals_sq(&self, model: &EssentialModel, residuals_sq: &mut [f64]) {
        self.data
            .sampson_distances_sq(&model.essential, residuals_sq);
        // Cheirality gate (as PoseLib's scoring): a correspondence within the threshold that
        // triangulates behind a camera is an outlier. In forward motion about half of the wrong
        // matches near an epipolar line fall behind; counting them skews scores and LO. Rays
        // too close to parallel to tell may be left unjudged (`with_gate_min_parallax`).
        let (ba, bb) = self.data.bearings();
        for (i, r) in residuals_sq.iter_mut().enumerate() {
            if *r < self.threshold_sq
                && !in_front(&model.pose, &ba[i], &bb[i])
                && (model.pose.rotation * ba[i]).cross(&bb[i]).norm() >= self.gate_min_parallax_sin
            {
                *r = f64::INFINITY;
            }
        }
    }

    fn refine(&mut self, model: &mut EssentialModel, residuals_sq: &[f64], threshold_sq: f64) {
        let candidate_sq = LO_CANDIDATE_FACTOR_SQ * threshold_sq;
        let options = RefineOptions {
            loss: RobustLoss::Truncated { threshold_sq },
            max_iterations: LO_MAX_ITERATIONS,
        };
        let (ba, bb) = self.data.bearings();
        self.lo_residuals.clear();
        self.lo_residuals.extend_from_slice(residuals_sq);
        let mut cost = truncated_cost(&self.lo_residuals, threshold_sq);
        // Iterated LO: re-select the candidates around the refined model while the MSAC cost
        // drops (PoseLib does one round). In forward motion yaw and sideways translation trade
        // off, and the first candidate set can miss true inliers.
        for _ in 0..LO_ROUNDS {
            // Candidates must also lie in front of both cameras (as PoseLib's `get_inliers`): in
            // forward motion about half of the outliers near an epipolar line triangulate behind.
            let pose = model.pose;
            self.lo_indices.clear();
            self.lo_indices.extend(
                self.lo_residuals
                    .iter()
                    .enumerate()
                    .filter(|(i, r)| **r < candidate_sq && in_front(&pose, &ba[*i], &bb[*i]))
                    .map(|(i, _)| i),
            );
            let mut candidate = *model;
            if refine_relative_pose(self.data, &self.lo_indices, &mut candidate.pose, &options) == 0
            {
                break;
            }
            candidate.essential = candidate.pose.essential();
            self.data
                .sampson_distances_sq(&candidate.essential, &mut self.lo_residuals);
            let new_cost = truncated_cost(&self.lo_residuals, threshold_sq);
            if new_cost.is_nan() || new_cost >= cost {
                break;
            }
            *model = candidate;
            cost = new_cost;
        }
    }
}

/// MSAC cost `Σ min(d², τ²)` (NaN residuals count as τ²).
fn truncated_cost(residuals_sq: &[f64], threshold_sq: f64) -> f64 {
    residuals_sq.iter().map(|r| r.min(threshold_sq)).sum()
}

/// Robust relative pose `T_b_a` from pixel correspondences (`points_a[i] ↔ points_b[i]`).
pub fn estimate_relative_pose(
    points_a: &[Point2<f64>],
    points_b: &[Point2<f64>],
    k_a: &Intrinsics,
    k_b: &Intrinsics,
    options: &RansacOptions,
) -> Result<RansacReport, GeometryError> {
    let data = Correspondences::new(points_a, points_b, k_a, k_b)?;
    match options.consensus {
        ConsensusKind::InlierCount => estimate_relative_pose_with(&data, options, &mut InlierCount),
        ConsensusKind::Msac => estimate_relative_pose_with(&data, options, &mut Msac),
    }
}

/// [`estimate_relative_pose`] with a caller's consensus (e.g. a learned scorer that picks from
/// the top-K batch); `options.consensus` is ignored.
pub fn estimate_relative_pose_with<C: Consensus<EssentialModel>>(
    data: &Correspondences,
    options: &RansacOptions,
    consensus: &mut C,
) -> Result<RansacReport, GeometryError> {
    options.validate()?;
    let needed = options.sample.size();
    if data.len() < needed {
        return Err(GeometryError::TooFewCorrespondences {
            needed,
            got: data.len(),
        });
    }
    let threshold_sq = options.threshold_px * options.threshold_px;
    let mut estimator = RelativePoseEstimator::new(data, options.sample, options.threshold_px)
        .with_gate_min_parallax(options.gate_min_parallax_thresholds);
    let mut sampler = UniformSampler::new(options.seed);
    let outcome = ransac(
        &mut estimator,
        consensus,
        &mut sampler,
        options,
        threshold_sq,
    )
    .ok_or(GeometryError::NoModelFound)?;
    report_from_outcome(data, options, consensus, outcome)
}

/// Chunk `chunk` of the fixed hypothesis batch of `options` (`max_iterations` samples in total, in
/// chunks of [`BATCH_CHUNK_SAMPLES`], chunk `c` seeded [`chunk_seed`]`(seed, c)`; scored by
/// `options.consensus`; each chunk keeps its `top_k` best). Chunks are independent, so a caller
/// may run them on any threads and merge them ([`super::ransac::merge_chunks`]): the batch is
/// the same either way.
pub fn relative_pose_hypotheses(
    data: &Correspondences,
    options: &RansacOptions,
    chunk: usize,
) -> Vec<Hypothesis<EssentialModel>> {
    let first = chunk * BATCH_CHUNK_SAMPLES;
    let samples = BATCH_CHUNK_SAMPLES.min(options.max_iterations.saturating_sub(first));
    let threshold_sq = options.threshold_px * options.threshold_px;
    let mut estimator = RelativePoseEstimator::new(data, options.sample, options.threshold_px)
        .with_gate_min_parallax(options.gate_min_parallax_thresholds);
    let mut sampler = UniformSampler::new(chunk_seed(options.seed, chunk));
    let (k, t) = (options.top_k, threshold_sq);
    match options.consensus {
        ConsensusKind::InlierCount => {
            hypothesis_chunk(&mut estimator, &InlierCount, &mut sampler, samples, k, t)
        }
        ConsensusKind::Msac => hypothesis_chunk(&mut estimator, &Msac, &mut sampler, samples, k, t),
    }
}

/// Number of chunks [`relative_pose_hypotheses`] splits `options.max_iterations` samples into.
pub fn hypothesis_chunks(options: &RansacOptions) -> usize {
    options.max_iterations.div_ceil(BATCH_CHUNK_SAMPLES)
}

/// The estimate from a fixed batch `top` (best first, from merged [`relative_pose_hypotheses`]):
/// `consensus` picks, LO refines the pick (`options.local_optimization`), then the same polish and
/// cheirality decomposition as [`estimate_relative_pose_with`].
pub fn estimate_from_batch<C: Consensus<EssentialModel>>(
    data: &Correspondences,
    options: &RansacOptions,
    consensus: &mut C,
    top: Vec<Hypothesis<EssentialModel>>,
) -> Result<RansacReport, GeometryError> {
    options.validate()?;
    let threshold_sq = options.threshold_px * options.threshold_px;
    let mut estimator = RelativePoseEstimator::new(data, options.sample, options.threshold_px)
        .with_gate_min_parallax(options.gate_min_parallax_thresholds);
    let outcome = finish_batch(
        &mut estimator,
        consensus,
        top,
        options.max_iterations,
        options.local_optimization,
        threshold_sq,
    )
    .ok_or(GeometryError::NoModelFound)?;
    report_from_outcome(data, options, consensus, outcome)
}

/// Polish of the RANSAC winner, cheirality decomposition, inliers and parallax flag.
fn report_from_outcome<C: Consensus<EssentialModel>>(
    data: &Correspondences,
    options: &RansacOptions,
    consensus: &C,
    outcome: RansacOutcome<EssentialModel>,
) -> Result<RansacReport, GeometryError> {
    let needed = options.sample.size();
    let threshold_sq = options.threshold_px * options.threshold_px;
    let mut residuals = vec![0.0; data.len()];
    let mut model = outcome.model;
    data.sampson_distances_sq(&model.essential, &mut residuals);
    let (ba, bb) = data.bearings();
    let mut inliers = vec![false; data.len()];
    let mut indices = Vec::with_capacity(data.len());
    select_inliers(
        data,
        &model.pose,
        &residuals,
        threshold_sq,
        &mut inliers,
        &mut indices,
    );
    // Final polish (PoseLib's bundle step): Cauchy LM on the inliers of the RANSAC winner.
    if options.local_optimization && indices.len() > needed {
        let polish = RefineOptions {
            loss: RobustLoss::Cauchy {
                scale_sq: threshold_sq,
            },
            max_iterations: FINAL_MAX_ITERATIONS,
        };
        if refine_relative_pose(data, &indices, &mut model.pose, &polish) > 0 {
            model.essential = model.pose.essential();
            data.sampson_distances_sq(&model.essential, &mut residuals);
        }
    }
    // Cheirality on the Sampson inliers picks among the four decompositions of the final E.
    let sampson_inliers: Vec<bool> = residuals.iter().map(|r| *r < threshold_sq).collect();
    let (pose, num_in_front) =
        pose_from_essential(&model.essential, ba, bb, Some(&sampson_inliers))
            .ok_or(GeometryError::NoModelFound)?;
    select_inliers(
        data,
        &pose,
        &residuals,
        threshold_sq,
        &mut inliers,
        &mut indices,
    );
    let score = consensus.score(&residuals, threshold_sq);
    let low_parallax =
        median_parallax_px(data, &pose, &indices).is_none_or(|p| p < LOW_PARALLAX_PX);
    Ok(RansacReport {
        essential: pose.essential(),
        pose,
        num_inliers: indices.len(),
        inliers,
        num_in_front,
        iterations: outcome.iterations,
        score: score.value,
        low_parallax,
        top_hypotheses: outcome.top,
    })
}

/// Inliers: Sampson distance below the threshold and in front of both cameras under `pose`.
fn select_inliers(
    data: &Correspondences,
    pose: &RelativePose,
    residuals_sq: &[f64],
    threshold_sq: f64,
    mask: &mut [bool],
    indices: &mut Vec<usize>,
) {
    let (ba, bb) = data.bearings();
    indices.clear();
    for (i, flag) in mask.iter_mut().enumerate() {
        *flag = residuals_sq[i] < threshold_sq && in_front(pose, &ba[i], &bb[i]);
        if *flag {
            indices.push(i);
        }
    }
}

/// Median over `indices` of the pixel distance between `x_b` and `x_a` moved by the rotation only
/// (`K_b R K_a⁻¹ x_a`): the displacement that translation has to explain.
fn median_parallax_px(
    data: &Correspondences,
    pose: &RelativePose,
    indices: &[usize],
) -> Option<f64> {
    if indices.is_empty() {
        return None;
    }
    let (ba, _) = data.bearings();
    let (_, k_b) = data.intrinsics();
    let mut d: Vec<f64> = indices
        .iter()
        .filter_map(|&i| {
            let x = pose.rotation * ba[i];
            (x.z > 0.0).then(|| {
                let p = k_b.pixel_from_camera(&x);
                let (_, _, ub, vb) = data.pixel(i);
                ((p.x - ub).powi(2) + (p.y - vb).powi(2)).sqrt()
            })
        })
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    d.select_nth_unstable_by(mid, f64::total_cmp);
    Some(d[mid])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::ransac::LEARNED_GATE_MIN_PARALLAX_THRESHOLDS;
    use crate::geometry::synthetic::{planar_scene, street_scene, SceneOptions};
    use nalgebra::Rotation3;

    fn solve(
        p: &crate::geometry::synthetic::SyntheticProblem,
        options: &RansacOptions,
    ) -> Result<RansacReport, GeometryError> {
        estimate_relative_pose(&p.points_a, &p.points_b, &p.k, &p.k, options)
    }

    #[test]
    fn recovers_the_pose_with_sixty_percent_outliers() {
        let scene = SceneOptions {
            num_points: 500,
            outlier_ratio: 0.6,
            ..Default::default()
        };
        for sample in [MinimalSample::FivePoint, MinimalSample::SixPoint] {
            for seed in 0..5 {
                let p = street_scene(seed, &scene);
                let options = RansacOptions {
                    sample,
                    seed,
                    ..Default::default()
                };
                let report = solve(&p, &options).expect("a pose");
                let err = report.pose.error_against(&p.pose_b_a);
                // 200 inliers with 0.5 px noise and ~1 m of forward motion: rotation is pinned to
                // hundredths of a degree, but the translation direction is the weak axis (the
                // oracle fit on the true inliers is off by up to 0.7°, and a few captured outliers
                // cost a few degrees more). A wrong solution is off by tens of degrees.
                assert!(err.rotation_deg < 0.3, "{sample:?} seed {seed}: {err:?}");
                assert!(err.translation_deg < 8.0, "{sample:?} seed {seed}: {err:?}");
                let true_inliers = p.is_inlier.iter().filter(|x| **x).count();
                // |d| < 1 px keeps ~95 % of inliers with 0.5 px noise; a slightly-off model loses more.
                assert!(report.num_inliers as f64 > 0.8 * true_inliers as f64);
                assert!(
                    report.num_inliers < true_inliers + 20,
                    "outliers accepted: {}",
                    report.num_inliers
                );
                assert!(!report.low_parallax);
            }
        }
    }

    #[test]
    fn the_scoring_gate_can_skip_rays_without_parallax() {
        // Forward motion (x_b = x_a - (0, 0, 1)): the epipole is the image centre and every
        // correspondence on the horizontal line through it has Sampson distance 0.
        let k = Intrinsics::new(700.0, 700.0, 320.0, 240.0);
        let pose = RelativePose::new(Rotation3::identity(), Vector3::new(0.0, 0.0, -1.0));
        let model = EssentialModel {
            essential: pose.essential(),
            pose,
        };
        let pa = [(420.0, 240.0), (420.0, 240.0), (520.0, 240.0)];
        let pb = [
            (440.0, 240.0), // moves away from the epipole: in front
            (400.0, 240.0), // moves 20 px towards it: behind, with clear parallax
            (519.9, 240.0), // 0.1 px towards it: behind only within the noise (far point)
        ];
        let points = |p: &[(f64, f64)]| {
            p.iter()
                .map(|&(x, y)| Point2::new(x, y))
                .collect::<Vec<_>>()
        };
        let data = Correspondences::new(&points(&pa), &points(&pb), &k, &k).unwrap();
        let mut r = [0.0; 3];
        let gate_all = RelativePoseEstimator::new(&data, MinimalSample::FivePoint, 1.0);
        gate_all.residuals_sq(&model, &mut r);
        assert!(
            r[0] < 1e-9 && r[1].is_infinite() && r[2].is_infinite(),
            "{r:?}"
        );
        let gate_parallax = gate_all.with_gate_min_parallax(LEARNED_GATE_MIN_PARALLAX_THRESHOLDS);
        gate_parallax.residuals_sq(&model, &mut r);
        assert!(r[0] < 1e-9, "in front: {r:?}");
        assert!(
            r[1].is_infinite(),
            "behind with parallax is an outlier: {r:?}"
        );
        assert!(r[2] < 1e-9, "a far point is not judged: {r:?}");
    }

    #[test]
    fn all_consensus_kinds_and_no_lo_work_on_clean_data() {
        let p = street_scene(
            21,
            &SceneOptions {
                num_points: 300,
                ..Default::default()
            },
        );
        for consensus in [ConsensusKind::InlierCount, ConsensusKind::Msac] {
            for local_optimization in [false, true] {
                let options = RansacOptions {
                    consensus,
                    local_optimization,
                    ..Default::default()
                };
                let report = solve(&p, &options).expect("a pose");
                // Without LO the minimal model carries the noise of five points along the weak forward
                // axis: allow 4° (LO brings it under 1°, see the outlier test).
                let err = report.pose.error_against(&p.pose_b_a).max_deg();
                assert!(err < 4.0, "{consensus:?} lo={local_optimization}: {err}°");
            }
        }
    }

    #[test]
    fn returns_the_top_k_hypotheses_best_first() {
        let p = street_scene(
            8,
            &SceneOptions {
                num_points: 400,
                outlier_ratio: 0.3,
                ..Default::default()
            },
        );
        let options = RansacOptions {
            top_k: 100,
            min_iterations: 300,
            ..Default::default()
        };
        let report = solve(&p, &options).expect("a pose");
        assert_eq!(report.top_hypotheses.len(), 100);
        for w in report.top_hypotheses.windows(2) {
            assert!(w[0].score >= w[1].score);
        }
        for h in &report.top_hypotheses {
            assert_eq!(h.sample.len(), 5);
            assert_eq!(h.inliers.len(), 400);
            assert_eq!(h.inliers.iter().filter(|x| **x).count(), h.num_inliers);
        }
    }

    #[test]
    fn same_seed_gives_the_same_answer() {
        let p = street_scene(
            2,
            &SceneOptions {
                num_points: 300,
                outlier_ratio: 0.4,
                ..Default::default()
            },
        );
        let a = solve(
            &p,
            &RansacOptions {
                seed: 5,
                ..Default::default()
            },
        )
        .expect("a pose");
        let b = solve(
            &p,
            &RansacOptions {
                seed: 5,
                ..Default::default()
            },
        )
        .expect("a pose");
        assert_eq!(a.pose, b.pose);
        assert_eq!(a.iterations, b.iterations);
    }

    /// A batch scorer that always picks the last of the batch: the driver must honour it.
    struct PickLast;
    impl Consensus<EssentialModel> for PickLast {
        fn score(&self, residuals_sq: &[f64], threshold_sq: f64) -> crate::geometry::ransac::Score {
            <InlierCount as Consensus<EssentialModel>>::score(
                &InlierCount,
                residuals_sq,
                threshold_sq,
            )
        }
        fn select(&mut self, batch: &[Hypothesis<EssentialModel>]) -> Option<usize> {
            batch.len().checked_sub(1)
        }
    }

    #[test]
    fn a_batch_scorer_chooses_the_final_hypothesis() {
        let p = street_scene(
            4,
            &SceneOptions {
                num_points: 300,
                outlier_ratio: 0.5,
                ..Default::default()
            },
        );
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        let options = RansacOptions {
            top_k: 10,
            local_optimization: false,
            ..Default::default()
        };
        let report = estimate_relative_pose_with(&data, &options, &mut PickLast).expect("a pose");
        let last = report.top_hypotheses.last().expect("10 hypotheses");
        assert_eq!(report.num_inliers, last.num_inliers);
    }

    #[test]
    fn too_few_matches_is_an_error() {
        let p = street_scene(
            1,
            &SceneOptions {
                num_points: 4,
                ..Default::default()
            },
        );
        assert_eq!(
            solve(&p, &RansacOptions::default()).unwrap_err(),
            GeometryError::TooFewCorrespondences { needed: 5, got: 4 }
        );
        let p = street_scene(
            1,
            &SceneOptions {
                num_points: 5,
                ..Default::default()
            },
        );
        let six = RansacOptions {
            sample: MinimalSample::SixPoint,
            ..Default::default()
        };
        assert_eq!(
            solve(&p, &six).unwrap_err(),
            GeometryError::TooFewCorrespondences { needed: 6, got: 5 }
        );
    }

    #[test]
    fn nan_coordinates_and_bad_inputs_are_errors() {
        let mut p = street_scene(
            1,
            &SceneOptions {
                num_points: 50,
                ..Default::default()
            },
        );
        p.points_b[17].y = f64::NAN;
        assert_eq!(
            solve(&p, &RansacOptions::default()).unwrap_err(),
            GeometryError::NonFinite { index: 17 }
        );
        let p = street_scene(
            1,
            &SceneOptions {
                num_points: 50,
                ..Default::default()
            },
        );
        let bad_k = Intrinsics::new(0.0, 700.0, 600.0, 180.0);
        assert_eq!(
            estimate_relative_pose(
                &p.points_a,
                &p.points_b,
                &bad_k,
                &p.k,
                &RansacOptions::default()
            )
            .unwrap_err(),
            GeometryError::InvalidIntrinsics { view: 'a' }
        );
        assert!(matches!(
            estimate_relative_pose(
                &p.points_a,
                &p.points_b[..49],
                &p.k,
                &p.k,
                &RansacOptions::default()
            ),
            Err(GeometryError::LengthMismatch {
                points_a: 50,
                points_b: 49
            })
        ));
        let bad = RansacOptions {
            threshold_px: -1.0,
            ..Default::default()
        };
        assert!(matches!(
            solve(&p, &bad),
            Err(GeometryError::InvalidOptions { .. })
        ));
    }

    #[test]
    fn identical_points_give_an_error_not_a_panic() {
        let pts = vec![Point2::new(100.0, 100.0); 20];
        let k = Intrinsics::new(700.0, 700.0, 600.0, 180.0);
        assert_eq!(
            estimate_relative_pose(&pts, &pts, &k, &k, &RansacOptions::default()).unwrap_err(),
            GeometryError::NoModelFound
        );
    }

    #[test]
    fn zero_translation_is_flagged_low_parallax() {
        let scene = SceneOptions {
            num_points: 300,
            forward_m: (0.0, 0.0),
            ..Default::default()
        };
        let mut p = street_scene(3, &scene);
        // forward_motion still adds centimetres of drift; remove all translation.
        p.pose_b_a.translation = nalgebra::Vector3::zeros();
        let k = p.k;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        for (a, b) in p.points_a.iter().zip(p.points_b.iter_mut()) {
            let x = p.pose_b_a.rotation * k.normalized_from_pixel(a);
            *b = k.pixel_from_camera(&x)
                + nalgebra::Vector2::new(
                    rand::Rng::gen_range(&mut rng, -0.5..0.5),
                    rand::Rng::gen_range(&mut rng, -0.5..0.5),
                );
        }
        match solve(&p, &RansacOptions::default()) {
            // Any rotation estimate must be close; the translation is meaningless and flagged.
            Ok(report) => {
                assert!(report.low_parallax, "pure rotation must be flagged");
                let rot_err = report.pose.error_against(&p.pose_b_a).rotation_deg;
                assert!(rot_err < 0.5, "rotation error {rot_err}°");
            }
            Err(e) => assert_eq!(e, GeometryError::NoModelFound),
        }
    }

    #[test]
    fn planar_scene_gives_a_result_or_an_error_never_a_panic() {
        let p = planar_scene(
            5,
            &SceneOptions {
                num_points: 300,
                outlier_ratio: 0.2,
                ..Default::default()
            },
        );
        match solve(&p, &RansacOptions::default()) {
            // A plane admits two essential matrices with full support; both explain the inliers.
            Ok(report) => assert!(
                report.num_inliers as f64 > 0.7 * 240.0,
                "{}",
                report.num_inliers
            ),
            Err(e) => assert_eq!(e, GeometryError::NoModelFound),
        }
    }
}
