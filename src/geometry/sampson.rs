//! Sampson distance of a correspondence to the epipolar geometry, in pixels, with
//! `F = K_b^-T E K_a^-1` so that `x_b^T F x_a = 0` for pixel coordinates.
//!
//! The Sampson distance is the first-order geometric distance of the 4-D point `(x_a, x_b)` to
//! the variety `x_b^T F x_a = 0`: `d² = (x_b^T F x_a)² / (|(F x_a)_{1,2}|² + |(F^T x_b)_{1,2}|²)`.

use nalgebra::{Matrix3, Point2};

use super::Intrinsics;

/// The paper's inlier threshold `d_eps` on the **squared** Sampson distance, in px²
/// (its formula has no square root), i.e. a distance of √12.6 ≈ 3.55 px.
pub const SAMPSON_THRESHOLD_PAPER_PX2: f64 = 12.6;

/// `F = K_b^-T E K_a^-1`.
pub fn fundamental_from_essential(
    essential: &Matrix3<f64>,
    k_a: &Intrinsics,
    k_b: &Intrinsics,
) -> Matrix3<f64> {
    k_b.inverse_matrix().transpose() * essential * k_a.inverse_matrix()
}

/// Squared Sampson distance in px² of one pixel correspondence under `f`. A correspondence at an
/// epipole (zero gradient) is at distance 0 when it satisfies the constraint, else infinitely far.
pub fn sampson_distance_sq(f: &Matrix3<f64>, pa: &Point2<f64>, pb: &Point2<f64>) -> f64 {
    let (num, den) = sampson_terms(f, pa.x, pa.y, pb.x, pb.y);
    if den > 0.0 {
        num / den
    } else if num == 0.0 {
        0.0
    } else {
        f64::INFINITY
    }
}

/// Sampson distance in px (the square root of [`sampson_distance_sq`]).
pub fn sampson_distance(f: &Matrix3<f64>, pa: &Point2<f64>, pb: &Point2<f64>) -> f64 {
    sampson_distance_sq(f, pa, pb).sqrt()
}

/// Numerator `(x_b^T F x_a)²` and denominator of the squared Sampson distance.
#[inline(always)]
pub(crate) fn sampson_terms(f: &Matrix3<f64>, ua: f64, va: f64, ub: f64, vb: f64) -> (f64, f64) {
    // F x_a
    let fa0 = f[(0, 0)] * ua + f[(0, 1)] * va + f[(0, 2)];
    let fa1 = f[(1, 0)] * ua + f[(1, 1)] * va + f[(1, 2)];
    let fa2 = f[(2, 0)] * ua + f[(2, 1)] * va + f[(2, 2)];
    // first two entries of F^T x_b
    let fb0 = f[(0, 0)] * ub + f[(1, 0)] * vb + f[(2, 0)];
    let fb1 = f[(0, 1)] * ub + f[(1, 1)] * vb + f[(2, 1)];
    let c = ub * fa0 + vb * fa1 + fa2;
    (c * c, fa0 * fa0 + fa1 * fa1 + fb0 * fb0 + fb1 * fb1)
}

/// Squared Sampson distances (px²) of pixel correspondences stored as separate coordinate arrays,
/// into `out`. Branch-free so it vectorises; a zero denominator gives NaN or ∞, which every
/// consensus treats as an outlier.
pub fn sampson_distances_sq(
    f: &Matrix3<f64>,
    ua: &[f64],
    va: &[f64],
    ub: &[f64],
    vb: &[f64],
    out: &mut [f64],
) {
    let n = out
        .len()
        .min(ua.len())
        .min(va.len())
        .min(ub.len())
        .min(vb.len());
    for i in 0..n {
        let (num, den) = sampson_terms(f, ua[i], va[i], ub[i], vb[i]);
        out[i] = num / den;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::RelativePose;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn sampson_matches_distance_to_epipolar_line_when_one_side_is_exact() {
        // Pure sideways translation: epipolar lines are horizontal rows v_b = v_a. Moving x_b by
        // 2 px vertically gives squared Sampson 2²/2 (the error is shared between both images).
        let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0);
        let pose = RelativePose::new(Rotation3::identity(), Vector3::new(1.0, 0.0, 0.0));
        let f = fundamental_from_essential(&pose.essential(), &k, &k);
        let pa = Point2::new(100.0, 50.0);
        let pb = Point2::new(180.0, 52.0);
        let d2 = sampson_distance_sq(&f, &pa, &pb);
        assert!((d2 - 2.0).abs() < 1e-9, "{d2}");
        assert!((sampson_distance(&f, &pa, &pb) - 2f64.sqrt()).abs() < 1e-9);
    }

    #[test]
    fn batch_equals_single() {
        let k = Intrinsics::new(700.0, 710.0, 600.0, 180.0);
        let pose = RelativePose::new(
            Rotation3::from_euler_angles(0.01, 0.05, -0.02),
            Vector3::new(0.1, -0.05, 1.0),
        );
        let f = fundamental_from_essential(&pose.essential(), &k, &k);
        let ua = [10.0, 300.0, 900.0];
        let va = [20.0, 200.0, 300.0];
        let ub = [15.0, 310.0, 880.0];
        let vb = [25.0, 190.0, 320.0];
        let mut out = [0.0; 3];
        sampson_distances_sq(&f, &ua, &va, &ub, &vb, &mut out);
        for i in 0..3 {
            let single =
                sampson_distance_sq(&f, &Point2::new(ua[i], va[i]), &Point2::new(ub[i], vb[i]));
            assert!((out[i] - single).abs() <= 1e-12 * single.max(1.0));
        }
    }

    #[test]
    fn paper_threshold_is_squared_pixels() {
        assert!((SAMPSON_THRESHOLD_PAPER_PX2.sqrt() - 3.5496).abs() < 1e-3);
    }
}
