//! AUC of the pose-error curve exactly as SuperGlue's evaluation computes it: sort the pair errors
//! (failures are `f64::INFINITY`), recall = rank / n, prepend (0, 0), integrate recall over error with
//! the trapezoid rule up to each threshold (the curve is held flat from the last error below it to
//! the threshold) and divide by the threshold.

/// AUC at each threshold (degrees). Empty input gives 0 for every threshold. NaN errors count as
/// failures (infinite error), never as successes.
pub fn pose_auc(errors_deg: &[f64], thresholds_deg: &[f64]) -> Vec<f64> {
    if errors_deg.is_empty() {
        return vec![0.0; thresholds_deg.len()];
    }
    let mut errors: Vec<f64> = errors_deg
        .iter()
        .map(|e| if e.is_nan() { f64::INFINITY } else { *e })
        .collect();
    errors.sort_by(f64::total_cmp);
    let n = errors.len() as f64;
    // Curve points (error, recall), starting at the origin.
    let mut xs = Vec::with_capacity(errors.len() + 1);
    let mut ys = Vec::with_capacity(errors.len() + 1);
    xs.push(0.0);
    ys.push(0.0);
    for (i, e) in errors.iter().enumerate() {
        xs.push(*e);
        ys.push((i + 1) as f64 / n);
    }
    thresholds_deg
        .iter()
        .map(|&t| {
            // numpy searchsorted(left): first index with xs[i] >= t.
            let last = xs.partition_point(|x| *x < t);
            let mut area = 0.0;
            for i in 1..last {
                area += 0.5 * (ys[i] + ys[i - 1]) * (xs[i] - xs[i - 1]);
            }
            // Held flat at recall ys[last-1] from xs[last-1] up to t.
            area += ys[last - 1] * (t - xs[last - 1]);
            area / t
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_estimates_give_auc_one() {
        let auc = pose_auc(&[0.0; 10], &[5.0, 10.0, 20.0]);
        assert!(auc.iter().all(|a| (a - 1.0).abs() < 1e-12), "{auc:?}");
    }

    #[test]
    fn failures_give_zero() {
        let auc = pose_auc(&[f64::INFINITY, f64::NAN], &[5.0]);
        assert_eq!(auc, vec![0.0]);
    }

    #[test]
    fn matches_hand_computed_superglue_value() {
        // errors [1, 3, inf], threshold 5: points (0,0) (1,1/3) (3,2/3) then flat to 5.
        // area = 0.5*1/3*1 + 0.5*(1/3+2/3)*2 + 2/3*2 = 1/6 + 1 + 4/3 = 2.5 → AUC 0.5.
        let auc = pose_auc(&[3.0, f64::INFINITY, 1.0], &[5.0]);
        assert!((auc[0] - 0.5).abs() < 1e-12, "{auc:?}");
    }

    #[test]
    fn errors_above_threshold_do_not_count() {
        let auc = pose_auc(&[6.0, 7.0], &[5.0]);
        assert_eq!(auc, vec![0.0]);
    }
}
