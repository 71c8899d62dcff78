//! Robust relative pose from pixel correspondences: the [`Estimator`] for essential matrices (five-
//! or six-point samples, Sampson residuals in pixels, LM local optimisation) and the public entry
//! point [`estimate_relative_pose`], which also polishes the winner and decomposes it with
//! cheirality on its inliers.

use nalgebra::{Matrix3, Point2, Vector3};

use super::essential::{in_front, pose_from_essential, poses_from_essential};
use super::five_point::essential_five_point;
use super::ransac::{
    ransac, Consensus, ConsensusKind, Estimator, Hypothesis, InlierCount, MinimalSample, Msac,
    RansacOptions, UniformSampler,
};
use super::refine::{refine_relative_pose, RefineOptions, RobustLoss};
use super::{GeometryError, Intrinsics, RelativePose};

/// LO selects candidates within this multiple of the squared threshold, then lets the truncated
/// loss decide (PoseLib's `5 * max_epipolar_error²`).
const LO_CANDIDATE_FACTOR_SQ: f64 = 5.0;
/// LM iterations of one local optimisation inside the loop (PoseLib: 25).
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

    /// Numerator root `x_bᵀ F x_a` and denominator of the squared Sampson distance of `i`.
    #[inline]
    pub(crate) fn sampson_terms(&self, f: &Matrix3<f64>, i: usize) -> (f64, f64) {
        let (ua, va, ub, vb) = self.pixel(i);
        let fa0 = f[(0, 0)] * ua + f[(0, 1)] * va + f[(0, 2)];
        let fa1 = f[(1, 0)] * ua + f[(1, 1)] * va + f[(1, 2)];
        let fa2 = f[(2, 0)] * ua + f[(2, 1)] * va + f[(2, 2)];
        let fb0 = f[(0, 0)] * ub + f[(1, 0)] * vb + f[(2, 0)];
        let fb1 = f[(0, 1)] * ub + f[(1, 1)] * vb + f[(2, 1)];
        (
            ub * fa0 + vb * fa1 + fa2,
            fa0 * fa0 + fa1 * fa1 + fb0 * fb0 + fb1 * fb1,
        )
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
    /// Sampson distance below the threshold under the final model.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Inliers in front of both cameras under `pose` (the cheirality count of the decomposition).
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
    lo_indices: Vec<usize>,
    lo_threshold_px: f64,
}

impl<'a> RelativePoseEstimator<'a> {
    pub fn new(data: &'a Correspondences, sample: MinimalSample, threshold_px: f64) -> Self {
        Self {
            data,
            sample,
            lo_indices: Vec::with_capacity(data.len()),
            lo_threshold_px: threshold_px,
        }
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
                        let (num, den) = self
                            .data
                            .sampson_terms(&self.data.fundamental(e), sample[5]);
                        let d2 = num * num / den;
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
    }

    fn refine(&mut self, model: &mut EssentialModel, residuals_sq: &[f64], threshold_sq: f64) {
        let candidate_sq = LO_CANDIDATE_FACTOR_SQ * threshold_sq;
        self.lo_indices.clear();
        self.lo_indices.extend(
            residuals_sq
                .iter()
                .enumerate()
                .filter(|(_, r)| **r < candidate_sq)
                .map(|(i, _)| i),
        );
        let options = RefineOptions {
            loss: RobustLoss::Truncated {
                threshold_sq: self.lo_threshold_px * self.lo_threshold_px,
            },
            max_iterations: LO_MAX_ITERATIONS,
        };
        if refine_relative_pose(self.data, &self.lo_indices, &mut model.pose, &options) > 0 {
            model.essential = model.pose.essential();
        }
    }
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
    let mut estimator = RelativePoseEstimator::new(data, options.sample, options.threshold_px);
    let mut sampler = UniformSampler::new(options.seed);
    let outcome = ransac(
        &mut estimator,
        consensus,
        &mut sampler,
        options,
        threshold_sq,
    )
    .ok_or(GeometryError::NoModelFound)?;

    let mut residuals = vec![0.0; data.len()];
    let mut model = outcome.model;
    data.sampson_distances_sq(&model.essential, &mut residuals);
    let mut inliers: Vec<bool> = residuals.iter().map(|r| *r < threshold_sq).collect();
    let mut indices: Vec<usize> = (0..data.len()).filter(|i| inliers[*i]).collect();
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
            for (flag, r) in inliers.iter_mut().zip(&residuals) {
                *flag = *r < threshold_sq;
            }
            indices.clear();
            indices.extend((0..data.len()).filter(|i| inliers[*i]));
        }
    }
    let score = consensus.score(&residuals, threshold_sq);
    // Cheirality on the inliers picks among the four decompositions of the final E.
    let (ba, bb) = data.bearings();
    let (pose, num_in_front) = pose_from_essential(&model.essential, ba, bb, Some(&inliers))
        .ok_or(GeometryError::NoModelFound)?;
    let low_parallax =
        median_parallax_px(data, &pose, &indices).is_none_or(|p| p < LOW_PARALLAX_PX);
    Ok(RansacReport {
        essential: pose.essential(),
        pose,
        num_inliers: score.num_inliers,
        inliers,
        num_in_front,
        iterations: outcome.iterations,
        score: score.value,
        low_parallax,
        top_hypotheses: outcome.top,
    })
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
