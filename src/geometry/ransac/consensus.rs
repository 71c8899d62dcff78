//! Consensus: how a hypothesis is scored from the squared residuals of all correspondences, and
//! (optionally) how the final model is chosen from the batch of top-K hypotheses.

use super::Hypothesis;

/// A hypothesis's support. `value` is higher-is-better for every consensus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    pub value: f64,
    pub num_inliers: usize,
}

/// Scores hypotheses inside the RANSAC loop and may choose the final one from the top-K batch.
///
/// A learned scorer implements `score` cheaply (the paper ranks by inlier count to form its
/// top-100 batch) and overrides [`Consensus::select`], which sees the whole batch, best first,
/// each with its model, minimal sample and inlier set; it owns whatever extra inputs it needs
/// (descriptors, the motion prior).
pub trait Consensus<M> {
    /// Score of one hypothesis; a correspondence is an inlier when `residual_sq < threshold_sq`.
    fn score(&self, residuals_sq: &[f64], threshold_sq: f64) -> Score;

    /// Index into `batch` of the hypothesis to keep, or `None` to keep the best-scored model
    /// (which may be an LO-refined one, outside the batch). The default keeps the best.
    fn select(&mut self, _batch: &[Hypothesis<M>]) -> Option<usize> {
        None
    }
}

/// Plain RANSAC: the score is the number of inliers.
#[derive(Debug, Clone, Copy, Default)]
pub struct InlierCount;

/// MSAC (Torr & Zisserman 2000): truncated quadratic cost, reported as support
/// `sum_i (1 - min(d_i², τ²) / τ²)`, i.e. `N - cost/τ²` (higher is better).
#[derive(Debug, Clone, Copy, Default)]
pub struct Msac;

impl<M> Consensus<M> for InlierCount {
    fn score(&self, residuals_sq: &[f64], threshold_sq: f64) -> Score {
        // Branch-free so the loop vectorises.
        let num_inliers: usize = residuals_sq
            .iter()
            .map(|r| usize::from(*r < threshold_sq))
            .sum();
        Score {
            value: num_inliers as f64,
            num_inliers,
        }
    }
}

impl<M> Consensus<M> for Msac {
    fn score(&self, residuals_sq: &[f64], threshold_sq: f64) -> Score {
        let mut cost = 0.0;
        let mut num_inliers = 0usize;
        for r in residuals_sq {
            // NaN residuals (degenerate model) count as outliers: `min` returns the threshold.
            cost += r.min(threshold_sq);
            num_inliers += usize::from(*r < threshold_sq);
        }
        let value = residuals_sq.len() as f64 - cost / threshold_sq;
        Score { value, num_inliers }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inlier_count_counts_strictly_below_threshold() {
        let s = <InlierCount as Consensus<()>>::score(&InlierCount, &[0.0, 0.5, 1.0, 4.0], 1.0);
        assert_eq!(s.num_inliers, 2);
        assert_eq!(s.value, 2.0);
    }

    #[test]
    fn msac_prefers_tighter_fits_with_equal_counts() {
        let tight = <Msac as Consensus<()>>::score(&Msac, &[0.0, 0.1, 9.0], 1.0);
        let loose = <Msac as Consensus<()>>::score(&Msac, &[0.5, 0.9, 9.0], 1.0);
        assert_eq!(tight.num_inliers, loose.num_inliers);
        assert!(tight.value > loose.value);
        // Outliers contribute nothing; perfect inliers contribute one each.
        assert!((tight.value - 1.9).abs() < 1e-12);
    }

    #[test]
    fn nan_residuals_are_outliers() {
        let s = <Msac as Consensus<()>>::score(&Msac, &[f64::NAN, 0.0], 1.0);
        assert_eq!(s.num_inliers, 1);
        assert!((s.value - 1.0).abs() < 1e-12);
    }
}
