//! Relative poses `T_b_a` and the pose error of the evaluation protocol (SuperGlue's): the angle of
//! `R_est^T R_gt` and the angle between translation directions (scale is unobservable), their max.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Relative pose `T_b_a`: `x_b = rotation * x_a + translation`. From two views the translation is
/// known only up to scale; estimators return it with unit norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePose {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

/// Angular errors of an estimated pose against ground truth, in degrees.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseError {
    pub rotation_deg: f64,
    pub translation_deg: f64,
}

impl PoseError {
    /// The protocol's pair error: max of rotation and translation-direction errors.
    pub fn max_deg(&self) -> f64 {
        self.rotation_deg.max(self.translation_deg)
    }
}

impl RelativePose {
    pub fn new(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    pub fn identity() -> Self {
        Self::new(Rotation3::identity(), Vector3::zeros())
    }

    /// From a row-major 3x4 `[R|t]`; R is re-orthonormalised (files carry 7 significant digits).
    pub fn from_row_major_3x4(v: &[f64; 12]) -> Self {
        let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        let rotation = Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity());
        Self::new(rotation, Vector3::new(v[3], v[7], v[11]))
    }

    /// Row-major 3x4 `[R|t]`, the layout of KITTI `poses.txt` lines.
    pub fn to_row_major_3x4(&self) -> [f64; 12] {
        let r = self.rotation.matrix();
        let t = &self.translation;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
        ]
    }

    /// `T_c_a = T_c_b * T_b_a` where `self = T_c_b`.
    pub fn compose(&self, b_from_a: &RelativePose) -> RelativePose {
        RelativePose::new(
            self.rotation * b_from_a.rotation,
            self.rotation * b_from_a.translation + self.translation,
        )
    }

    /// `T_a_b` from `T_b_a`.
    pub fn inverse(&self) -> RelativePose {
        let r_inv = self.rotation.inverse();
        RelativePose::new(r_inv, -(r_inv * self.translation))
    }

    /// The same pose with unit translation (zero translation stays zero).
    pub fn with_unit_translation(&self) -> RelativePose {
        let n = self.translation.norm();
        let t = if n > 0.0 {
            self.translation / n
        } else {
            self.translation
        };
        RelativePose::new(self.rotation, t)
    }

    /// Unit quaternion (w, x, y, z) of the rotation.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        [q.w, q.i, q.j, q.k]
    }

    /// Essential matrix `[t]x R` (for the unit-translation pose it is the usual normalised E).
    pub fn essential(&self) -> Matrix3<f64> {
        self.translation.cross_matrix() * self.rotation.matrix()
    }

    /// Angular errors of `self` (estimate) against `gt`. A zero-length translation on either side
    /// has no direction: its translation error is 90° (no information), never NaN.
    pub fn error_against(&self, gt: &RelativePose) -> PoseError {
        let r_delta = self.rotation.inverse() * gt.rotation;
        let cos_r = ((r_delta.matrix().trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        let n = self.translation.norm() * gt.translation.norm();
        let translation_deg = if n > 1e-12 {
            (self.translation.dot(&gt.translation) / n)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        } else {
            90.0
        };
        PoseError {
            rotation_deg: cos_r.acos().to_degrees(),
            translation_deg,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_of_identical_poses_is_zero() {
        let p = RelativePose::new(
            Rotation3::from_euler_angles(0.01, -0.2, 0.05),
            Vector3::new(0.1, 0.0, -1.0),
        );
        let e = p.error_against(&p);
        // acos near 1 loses precision: 1e-6 deg is ~ sqrt(f64 eps) in radians.
        assert!(e.max_deg() < 1e-5, "{e:?}");
    }

    #[test]
    fn error_ignores_translation_scale_but_not_sign() {
        let r = Rotation3::identity();
        let a = RelativePose::new(r, Vector3::new(0.0, 0.0, 1.0));
        let b = RelativePose::new(r, Vector3::new(0.0, 0.0, 5.0));
        let c = RelativePose::new(r, Vector3::new(0.0, 0.0, -1.0));
        assert!(a.error_against(&b).translation_deg < 1e-6);
        assert!((a.error_against(&c).translation_deg - 180.0).abs() < 1e-6);
    }

    #[test]
    fn rotation_error_is_the_angle_between() {
        let a = RelativePose::new(Rotation3::from_euler_angles(0.0, 0.1, 0.0), Vector3::z());
        let b = RelativePose::new(Rotation3::identity(), Vector3::z());
        assert!((a.error_against(&b).rotation_deg - 0.1f64.to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn compose_with_inverse_is_identity() {
        let p = RelativePose::new(
            Rotation3::from_euler_angles(0.3, -0.2, 0.1),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let id = p.compose(&p.inverse());
        assert!(id.translation.norm() < 1e-12 && id.rotation.angle() < 1e-12);
    }

    #[test]
    fn row_major_round_trip() {
        let p = RelativePose::new(
            Rotation3::from_euler_angles(0.3, -0.2, 0.1),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let q = RelativePose::from_row_major_3x4(&p.to_row_major_3x4());
        assert!(p.error_against(&q).max_deg() < 1e-5);
        assert!((p.translation - q.translation).norm() < 1e-12);
    }
}
