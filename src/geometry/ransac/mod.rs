//! A LO-RANSAC driver split into three roles (after kornia-rs `ransac/` and PoseLib
//! `robust/ransac_impl.h`):
//!
//! ```text
//!  Sampler ──indices──► Estimator::fit ──models──► Estimator::residuals_sq ──► Consensus::score
//!     ▲                                                                            │
//!     └──────────── adaptive stopping ◄── best (LO-refined) ◄── top-K batch ◄──────┘
//!                                                              │
//!                                              Consensus::select (batch scorer) ─► final model
//! ```
//!
//! - [`Estimator`] owns the data and the model type: minimal solver, residuals, local refinement.
//! - [`Consensus`] turns squared residuals into a score (higher is better) and may pick the final
//!   model from the batch of the top-K hypotheses; a learned scorer is one more consensus that
//!   overrides [`Consensus::select`].
//! - [`Sampler`] draws minimal samples from a seeded RNG.
//!
//! The loop allocates nothing per iteration: sample, model and residual buffers and the top-K slots
//! are allocated once per call. Depends on nothing outside `geometry`.

pub mod consensus;
pub mod sampler;

pub use consensus::{Consensus, InlierCount, Msac, Score};
pub use sampler::{Sampler, UniformSampler};

/// Which minimal sample generates hypotheses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum MinimalSample {
    /// Five correspondences; every real solution that passes cheirality on the sample is a model.
    FivePoint,
    /// Six correspondences as in the paper: five-point on the first five, the sixth keeps the
    /// solution with the smallest Sampson distance (one model per sample).
    SixPoint,
}

impl MinimalSample {
    /// Correspondences per sample.
    pub fn size(self) -> usize {
        match self {
            MinimalSample::FivePoint => 5,
            MinimalSample::SixPoint => 6,
        }
    }
}

/// Which built-in consensus scores hypotheses inside the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum ConsensusKind {
    /// Number of correspondences with Sampson distance below the threshold.
    InlierCount,
    /// MSAC: truncated quadratic support, `sum(1 - min(d², τ²)/τ²)` (higher is better).
    Msac,
}

/// Options of [`crate::geometry::estimate_relative_pose`] and of the generic [`ransac`] driver.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RansacOptions {
    /// Inlier threshold on the Sampson distance (not squared), in pixels.
    pub threshold_px: f64,
    /// Hard cap on the number of minimal samples.
    pub max_iterations: usize,
    /// Minimal samples drawn before adaptive stopping may end the loop.
    pub min_iterations: usize,
    /// Probability of having drawn at least one all-inlier sample when stopping, in (0, 1).
    pub confidence: f64,
    /// Seed of the sampler's ChaCha RNG; equal seeds give equal results.
    pub seed: u64,
    pub sample: MinimalSample,
    pub consensus: ConsensusKind,
    /// Non-linear refinement (LM on the Sampson error over R and the unit t) of every new best
    /// model and of the final one.
    pub local_optimization: bool,
    /// How many of the best minimal-sample hypotheses to return with their inlier sets (0 = none).
    pub top_k: usize,
    /// The relative-pose scoring's cheirality gate judges only ray pairs whose parallax angle
    /// (sine) is at least this many inlier thresholds over the focal length; 0 (the default, as
    /// PoseLib) judges every ray. See [`LEARNED_GATE_MIN_PARALLAX_THRESHOLDS`].
    #[serde(default)]
    pub gate_min_parallax_thresholds: f64,
}

/// [`RansacOptions::gate_min_parallax_thresholds`] of the learned feature stage. A far point's two
/// rays are close to parallel, so whether it triangulates in front is decided by the keypoint
/// noise, and gating such true inliers drops about half of them at random; learned keypoints
/// (even NCC-refined) are noisier than SIFT's (held-out MMA@1 0.70 against 0.80). One value, 2
/// (≈ two noise levels), set by that reasoning, not a grid. On the eight held-out synthetic renders
/// (`bench/extractor_heldout.py`) it raised the learned pipeline's mean AUC@5 from 0.853 to 0.865
/// with the clean renders level. SIFT keeps 0: with 2 for every stage, the geometry core's PoseLib
/// comparison on synthetic street scenes lost 0.023 AUC@5 at 2000 points / 60 % outliers over 5
/// seeds (README "Learned extractor").
pub const LEARNED_GATE_MIN_PARALLAX_THRESHOLDS: f64 = 2.0;

/// Default sample count cap (PoseLib's is 100 000; 10 000 covers 60 % outliers at 0.9999).
pub const DEFAULT_MAX_ITERATIONS: usize = 10_000;
/// Default inlier threshold: PoseLib's `max_epipolar_error` (Sampson distance, px).
pub const DEFAULT_THRESHOLD_PX: f64 = 1.0;

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            threshold_px: DEFAULT_THRESHOLD_PX,
            max_iterations: DEFAULT_MAX_ITERATIONS,
            min_iterations: 100,
            confidence: 0.9999,
            seed: 0,
            sample: MinimalSample::FivePoint,
            consensus: ConsensusKind::Msac,
            local_optimization: true,
            top_k: 0,
            gate_min_parallax_thresholds: 0.0,
        }
    }
}

impl RansacOptions {
    /// Checks the values a caller could get wrong; the driver relies on them.
    pub fn validate(&self) -> Result<(), crate::geometry::GeometryError> {
        use crate::geometry::GeometryError::InvalidOptions;
        if !self.threshold_px.is_finite() || self.threshold_px <= 0.0 {
            return Err(InvalidOptions {
                reason: "threshold_px must be finite and positive",
            });
        }
        if !self.gate_min_parallax_thresholds.is_finite() || self.gate_min_parallax_thresholds < 0.0
        {
            return Err(InvalidOptions {
                reason: "gate_min_parallax_thresholds must be finite and not negative",
            });
        }
        if self.confidence.is_nan() || self.confidence <= 0.0 || self.confidence >= 1.0 {
            return Err(InvalidOptions {
                reason: "confidence must lie strictly between 0 and 1",
            });
        }
        if self.max_iterations == 0 {
            return Err(InvalidOptions {
                reason: "max_iterations must be at least 1",
            });
        }
        Ok(())
    }
}

/// One minimal-sample model with its support.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis<M> {
    pub model: M,
    /// Indices of the correspondences of the minimal sample (5 or 6).
    pub sample: Vec<usize>,
    pub num_inliers: usize,
    /// Consensus score (higher is better).
    pub score: f64,
    /// `inliers[i]`: correspondence `i` is within the threshold under this model.
    pub inliers: Vec<bool>,
}

/// The data-and-model side of RANSAC.
pub trait Estimator {
    type Model: Clone;
    /// Correspondences per minimal sample.
    fn sample_size(&self) -> usize;
    /// Number of data points.
    fn num_data(&self) -> usize;
    /// Appends every model fitted to the minimal sample `sample` to `models` (already cleared).
    fn fit(&mut self, sample: &[usize], models: &mut Vec<Self::Model>);
    /// Writes the squared residual of every data point under `model` (`len == num_data`).
    fn residuals_sq(&self, model: &Self::Model, residuals_sq: &mut [f64]);
    /// Local optimisation of `model`; `residuals_sq` holds its current residuals.
    fn refine(&mut self, model: &mut Self::Model, residuals_sq: &[f64], threshold_sq: f64);
}

/// What the driver returns: the final model, its support, and the top-K batch.
#[derive(Debug, Clone)]
pub struct RansacOutcome<M> {
    pub model: M,
    pub score: Score,
    pub iterations: usize,
    /// Best first; empty when `top_k == 0`.
    pub top: Vec<Hypothesis<M>>,
}

/// Samples needed to draw one all-inlier sample of `sample_size` with probability `confidence`
/// when a fraction `inlier_ratio` of the data are inliers.
pub fn required_iterations(
    inlier_ratio: f64,
    sample_size: usize,
    confidence: f64,
    max_iterations: usize,
) -> usize {
    // Ratios this close to 1 or 0 make the logarithms degenerate (PoseLib uses the same guards).
    const RATIO_ALL_INLIERS: f64 = 0.9999;
    const RATIO_NO_INLIERS: f64 = 0.0001;
    if inlier_ratio >= RATIO_ALL_INLIERS {
        return 0;
    }
    if inlier_ratio <= RATIO_NO_INLIERS {
        return max_iterations;
    }
    let p_bad_sample = 1.0 - inlier_ratio.powi(sample_size as i32);
    let n = ((1.0 - confidence).ln() / p_bad_sample.ln()).ceil();
    if n.is_finite() && n < max_iterations as f64 {
        n as usize
    } else {
        max_iterations
    }
}

/// The K best minimal-sample hypotheses, in preallocated slots (no allocation after `new`).
struct TopK<M> {
    slots: Vec<Hypothesis<M>>,
    capacity: usize,
    /// Index of the worst filled slot, valid when full.
    worst: usize,
}

impl<M: Clone> TopK<M> {
    fn new(capacity: usize) -> Self {
        Self {
            slots: Vec::with_capacity(capacity),
            capacity,
            worst: 0,
        }
    }

    fn admits(&self, score: f64) -> bool {
        self.capacity > 0
            && (self.slots.len() < self.capacity || score > self.slots[self.worst].score)
    }

    fn offer(
        &mut self,
        model: &M,
        sample: &[usize],
        score: Score,
        residuals_sq: &[f64],
        threshold_sq: f64,
    ) {
        if !self.admits(score.value) {
            return;
        }
        if self.slots.len() < self.capacity {
            self.slots.push(Hypothesis {
                model: model.clone(),
                sample: sample.to_vec(),
                num_inliers: score.num_inliers,
                score: score.value,
                inliers: residuals_sq.iter().map(|r| *r < threshold_sq).collect(),
            });
        } else {
            let slot = &mut self.slots[self.worst];
            slot.model = model.clone();
            slot.sample.copy_from_slice(sample);
            slot.num_inliers = score.num_inliers;
            slot.score = score.value;
            for (flag, r) in slot.inliers.iter_mut().zip(residuals_sq) {
                *flag = *r < threshold_sq;
            }
        }
        if self.slots.len() == self.capacity {
            self.worst = self
                .slots
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.score.total_cmp(&b.1.score))
                .map_or(0, |(i, _)| i);
        }
    }

    fn into_sorted(mut self) -> Vec<Hypothesis<M>> {
        self.slots.sort_by(|a, b| b.score.total_cmp(&a.score));
        self.slots
    }
}

/// The buffers of one sampling loop, allocated once per call.
struct Scratch<M> {
    n: usize,
    sample_size: usize,
    sample: Vec<usize>,
    models: Vec<M>,
    residuals: Vec<f64>,
}

impl<M> Scratch<M> {
    /// `None` when the estimator has fewer data than one minimal sample.
    fn for_estimator<E: Estimator<Model = M>>(estimator: &E) -> Option<Self> {
        let n = estimator.num_data();
        let sample_size = estimator.sample_size();
        if n < sample_size || sample_size == 0 {
            return None;
        }
        Some(Self {
            n,
            sample_size,
            sample: vec![0; sample_size],
            // At most ten five-point solutions per sample, times the decompositions kept.
            models: Vec::with_capacity(16),
            residuals: vec![0.0; n],
        })
    }
}

/// LO-RANSAC. Returns `None` when no sample produced a model. `threshold_sq` is the inlier
/// threshold in the estimator's squared-residual unit.
pub fn ransac<E, C, S>(
    estimator: &mut E,
    consensus: &mut C,
    sampler: &mut S,
    options: &RansacOptions,
    threshold_sq: f64,
) -> Option<RansacOutcome<E::Model>>
where
    E: Estimator,
    C: Consensus<E::Model>,
    S: Sampler,
{
    let Scratch {
        n,
        sample_size,
        mut sample,
        mut models,
        mut residuals,
    } = Scratch::for_estimator(estimator)?;
    let mut top = TopK::new(options.top_k);

    let mut best: Option<(E::Model, Score)> = None;
    // LO runs on a minimal model that beats every earlier minimal model in score or in inlier
    // count (PoseLib's rule).
    let mut best_minimal = f64::NEG_INFINITY;
    let mut best_minimal_inliers = 0usize;
    let mut dynamic_max = options.max_iterations;
    let mut iterations = 0;

    while iterations < options.max_iterations {
        if iterations >= options.min_iterations && iterations >= dynamic_max {
            break;
        }
        iterations += 1;
        sampler.sample(n, &mut sample);
        models.clear();
        estimator.fit(&sample, &mut models);

        let mut refine_index = None;
        for (i, model) in models.iter().enumerate() {
            estimator.residuals_sq(model, &mut residuals);
            let score = consensus.score(&residuals, threshold_sq);
            top.offer(model, &sample, score, &residuals, threshold_sq);
            let more_inliers = score.num_inliers > best_minimal_inliers;
            if score.value > best_minimal || more_inliers {
                best_minimal = best_minimal.max(score.value);
                best_minimal_inliers = best_minimal_inliers.max(score.num_inliers);
                refine_index = Some(i);
            }
            if best.as_ref().is_none_or(|(_, s)| score.value > s.value) {
                best = Some((model.clone(), score));
            }
        }

        if let (Some(i), true) = (refine_index, options.local_optimization) {
            let mut refined = models[i].clone();
            estimator.residuals_sq(&refined, &mut residuals);
            estimator.refine(&mut refined, &residuals, threshold_sq);
            estimator.residuals_sq(&refined, &mut residuals);
            let score = consensus.score(&residuals, threshold_sq);
            if best.as_ref().is_none_or(|(_, s)| score.value > s.value) {
                best = Some((refined, score));
            }
        }

        if let Some((_, s)) = &best {
            dynamic_max = required_iterations(
                s.num_inliers as f64 / n as f64,
                sample_size,
                options.confidence,
                options.max_iterations,
            );
        }
    }

    let top = top.into_sorted();
    // A batch scorer may overrule the in-loop ranking; its pick is refined like any final model.
    let chosen = selected(consensus, &top).or(best)?;
    let finish = Finish {
        local_optimization: options.local_optimization,
        threshold_sq,
        iterations,
    };
    Some(finish.outcome(estimator, consensus, chosen, top, &mut residuals))
}

/// The hypothesis of `top` that `consensus.select` picks, when it picks a valid one (the caller
/// falls back to its own best otherwise).
fn selected<M: Clone, C: Consensus<M>>(
    consensus: &mut C,
    top: &[Hypothesis<M>],
) -> Option<(M, Score)> {
    let i = consensus.select(top)?;
    top.get(i).map(Hypothesis::model_and_score)
}

impl<M: Clone> Hypothesis<M> {
    fn model_and_score(&self) -> (M, Score) {
        (
            self.model.clone(),
            Score {
                value: self.score,
                num_inliers: self.num_inliers,
            },
        )
    }
}

/// How a chosen model becomes the outcome.
struct Finish {
    local_optimization: bool,
    threshold_sq: f64,
    iterations: usize,
}

impl Finish {
    /// The chosen model, refined by LO when `local_optimization` is on and the refinement does not
    /// lower its score, with the batch `top` (`residuals`: scratch of `num_data` length).
    fn outcome<E: Estimator, C: Consensus<E::Model>>(
        &self,
        estimator: &mut E,
        consensus: &C,
        (mut model, mut score): (E::Model, Score),
        top: Vec<Hypothesis<E::Model>>,
        residuals: &mut [f64],
    ) -> RansacOutcome<E::Model> {
        if self.local_optimization {
            let mut refined = model.clone();
            estimator.residuals_sq(&refined, residuals);
            estimator.refine(&mut refined, residuals, self.threshold_sq);
            estimator.residuals_sq(&refined, residuals);
            let refined_score = consensus.score(residuals, self.threshold_sq);
            if refined_score.value >= score.value {
                model = refined;
                score = refined_score;
            }
        }
        RansacOutcome {
            model,
            score,
            iterations: self.iterations,
            top,
        }
    }
}

/// Samples per chunk of a fixed hypothesis batch ([`hypothesis_chunk`]): fixed, so the batch a
/// caller assembles from chunks run on any number of threads is the same.
pub const BATCH_CHUNK_SAMPLES: usize = 125;

/// Seed of chunk `chunk` of a batch seeded `seed` (chunk 0 keeps the seed itself).
pub fn chunk_seed(seed: u64, chunk: usize) -> u64 {
    // The 64-bit golden-ratio increment spreads neighbouring chunks over ChaCha's seed space.
    seed ^ (chunk as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// One chunk of a fixed-budget hypothesis batch (the paper's scorer input): exactly `samples`
/// minimal samples, every model scored by `consensus`, no adaptive stopping and no LO (only the
/// batch's pick is refined, by [`finish_batch`]). Returns the chunk's `top_k` best, best first.
pub fn hypothesis_chunk<E, C, S>(
    estimator: &mut E,
    consensus: &C,
    sampler: &mut S,
    samples: usize,
    top_k: usize,
    threshold_sq: f64,
) -> Vec<Hypothesis<E::Model>>
where
    E: Estimator,
    C: Consensus<E::Model>,
    S: Sampler,
{
    let Some(Scratch {
        n,
        mut sample,
        mut models,
        mut residuals,
        ..
    }) = Scratch::for_estimator(estimator)
    else {
        return Vec::new();
    };
    let mut top = TopK::new(top_k);
    for _ in 0..samples {
        sampler.sample(n, &mut sample);
        models.clear();
        estimator.fit(&sample, &mut models);
        for model in &models {
            estimator.residuals_sq(model, &mut residuals);
            let score = consensus.score(&residuals, threshold_sq);
            top.offer(model, &sample, score, &residuals, threshold_sq);
        }
    }
    top.into_sorted()
}

/// The `top_k` best of the chunks' hypotheses, best first; ties keep chunk order, so the merge is
/// deterministic.
pub fn merge_chunks<M>(chunks: Vec<Vec<Hypothesis<M>>>, top_k: usize) -> Vec<Hypothesis<M>> {
    let mut all: Vec<Hypothesis<M>> = chunks.into_iter().flatten().collect();
    // Stable sort: equal scores stay in chunk order.
    all.sort_by(|a, b| b.score.total_cmp(&a.score));
    all.truncate(top_k);
    all
}

/// The outcome of a fixed batch `top` (best first): `consensus.select`'s pick (the best when it
/// declines), refined as [`ransac`]'s final model. `None` for an empty batch.
pub fn finish_batch<E, C>(
    estimator: &mut E,
    consensus: &mut C,
    top: Vec<Hypothesis<E::Model>>,
    iterations: usize,
    local_optimization: bool,
    threshold_sq: f64,
) -> Option<RansacOutcome<E::Model>>
where
    E: Estimator,
    C: Consensus<E::Model>,
{
    if top.is_empty() {
        return None;
    }
    let chosen = selected(consensus, &top).unwrap_or_else(|| top[0].model_and_score());
    let mut residuals = vec![0.0f64; estimator.num_data()];
    let finish = Finish {
        local_optimization,
        threshold_sq,
        iterations,
    };
    Some(finish.outcome(estimator, consensus, chosen, top, &mut residuals))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn required_iterations_matches_closed_form() {
        // 50 % inliers, 5-point, 0.99: ln(0.01)/ln(1 - 1/32) = 145.06 → 146.
        assert_eq!(required_iterations(0.5, 5, 0.99, 10_000), 146);
        assert_eq!(required_iterations(1.0, 5, 0.99, 10_000), 0);
        assert_eq!(required_iterations(0.0, 5, 0.99, 10_000), 10_000);
        assert_eq!(required_iterations(0.05, 6, 0.9999, 10_000), 10_000);
    }
}
