//! Essential-matrix decomposition into the four `(R, t)` candidates and the cheirality test that
//! picks one: the pose under which the most correspondences lie in front of both cameras.
//!
//! Decision: the decomposition uses the cofactor identity `cof([t]x R) = t tᵀ R` instead of an SVD:
//! with `E` scaled to `‖E‖_F = √2` and unit `t ⟂ columns(E)`, `R = cof(E) ∓ [t]x E` (the two signs
//! give R and its twist by 180° about t). It costs ~100 flops, which matters since RANSAC
//! decomposes every minimal solution.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::RelativePose;

/// Below this `‖E‖_F²` the matrix is treated as zero (no pose).
const MIN_ESSENTIAL_NORM_SQ: f64 = 1e-24;

/// The four poses (unit t) with `[t]x R ∝ E`, or `None` for a (numerically) zero or rank-<2 `E`.
pub fn poses_from_essential(essential: &Matrix3<f64>) -> Option<[RelativePose; 4]> {
    let norm_sq = essential.norm_squared();
    if !norm_sq.is_finite() || norm_sq <= MIN_ESSENTIAL_NORM_SQ {
        return None;
    }
    let e = essential * (2.0 / norm_sq).sqrt();
    let (c0, c1, c2) = (e.column(0), e.column(1), e.column(2));
    let candidates = [c0.cross(&c1), c0.cross(&c2), c1.cross(&c2)];
    let t = candidates
        .iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))?;
    let t_norm = t.norm();
    if t_norm.is_nan() || t_norm <= 1e-12 {
        return None;
    }
    let t: Vector3<f64> = t / t_norm;
    let (r0, r1, r2) = (e.row(0), e.row(1), e.row(2));
    let cof = Matrix3::from_rows(&[r1.cross(&r2), r2.cross(&r0), r0.cross(&r1)]);
    let tx_e = t.cross_matrix() * e;
    let ra = orthonormalized(&(cof - tx_e))?;
    let rb = orthonormalized(&(cof + tx_e))?;
    Some([
        RelativePose::new(ra, t),
        RelativePose::new(ra, -t),
        RelativePose::new(rb, t),
        RelativePose::new(rb, -t),
    ])
}

/// Nearest-enough rotation by Gram-Schmidt on the rows (the input is a rotation up to rounding).
fn orthonormalized(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let a = m.row(0).transpose();
    let b = m.row(1).transpose();
    let a_n = a.norm();
    if a_n.is_nan() || a_n <= 1e-12 {
        return None;
    }
    let x = a / a_n;
    let b = b - x * x.dot(&b);
    let b_n = b.norm();
    if b_n.is_nan() || b_n <= 1e-12 {
        return None;
    }
    let y = b / b_n;
    let z = x.cross(&y);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        x.transpose(),
        y.transpose(),
        z.transpose(),
    ])))
}

/// True when the correspondence (bearings, any positive scale) triangulates with positive depth in
/// both cameras under `pose`. Parallel rays (no parallax) are not in front.
#[inline]
pub fn in_front(pose: &RelativePose, bearing_a: &Vector3<f64>, bearing_b: &Vector3<f64>) -> bool {
    // Least squares for λa R a + t = λb b; the positive factor 1/det is dropped.
    let ra = pose.rotation * bearing_a;
    let t = &pose.translation;
    let aa = ra.dot(&ra);
    let bb = bearing_b.dot(bearing_b);
    let ab = ra.dot(bearing_b);
    let at = ra.dot(t);
    let bt = bearing_b.dot(t);
    let lambda_a = -bb * at + ab * bt;
    let lambda_b = -ab * at + aa * bt;
    lambda_a > 0.0 && lambda_b > 0.0
}

/// The decomposition of `essential` with the most correspondences in front of both cameras
/// (restricted to `mask` when given) and that count. `None` when `essential` has no decomposition.
pub fn pose_from_essential(
    essential: &Matrix3<f64>,
    bearings_a: &[Vector3<f64>],
    bearings_b: &[Vector3<f64>],
    mask: Option<&[bool]>,
) -> Option<(RelativePose, usize)> {
    let poses = poses_from_essential(essential)?;
    let mut best: Option<(RelativePose, usize)> = None;
    for pose in poses {
        let count = bearings_a
            .iter()
            .zip(bearings_b)
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|m| m.get(*i).copied().unwrap_or(false)))
            .filter(|(_, (a, b))| in_front(&pose, a, b))
            .count();
        if best.as_ref().is_none_or(|(_, c)| count > *c) {
            best = Some((pose, count));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_pose(rng: &mut ChaCha8Rng) -> RelativePose {
        let r = Rotation3::from_euler_angles(
            rng.gen_range(-0.5..0.5),
            rng.gen_range(-0.5..0.5),
            rng.gen_range(-0.5..0.5),
        );
        let t = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        RelativePose::new(r, t).with_unit_translation()
    }

    #[test]
    fn one_of_the_four_candidates_is_the_true_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..200 {
            let gt = random_pose(&mut rng);
            // Any non-zero scale of E decomposes the same.
            let e = gt.essential() * rng.gen_range(-5.0..5.0);
            let poses = poses_from_essential(&e).expect("valid E");
            // Rounding only (acos near 1 resolves ~1e-6°): 1e-5° is far below any error the evaluation can see.
            let best = poses
                .iter()
                .map(|p| p.error_against(&gt).max_deg())
                .fold(f64::MAX, f64::min);
            assert!(best < 1e-5, "best candidate error {best}°");
        }
    }

    #[test]
    fn cheirality_picks_the_true_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..100 {
            let gt = random_pose(&mut rng);
            let mut a = Vec::new();
            let mut b = Vec::new();
            while a.len() < 20 {
                let x = Vector3::new(
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(2.0..10.0),
                );
                let xb = gt.rotation * x + gt.translation;
                if xb.z > 0.1 {
                    a.push(x / x.z);
                    b.push(xb / xb.z);
                }
            }
            let (pose, count) =
                pose_from_essential(&gt.essential(), &a, &b, None).expect("valid E");
            assert_eq!(count, 20);
            assert!(pose.error_against(&gt).max_deg() < 1e-5);
        }
    }

    #[test]
    fn zero_and_non_finite_essentials_have_no_pose() {
        assert!(poses_from_essential(&Matrix3::zeros()).is_none());
        assert!(poses_from_essential(&Matrix3::from_element(f64::NAN)).is_none());
    }
}
