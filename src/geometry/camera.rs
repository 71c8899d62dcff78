//! Pinhole intrinsics and the pixel ↔ normalised-coordinate conversions every solver needs.

use nalgebra::{Matrix3, Point2, Vector3};

/// Pinhole intrinsics in pixels (images are assumed undistorted / rectified).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// True when every value is finite and both focal lengths are positive.
    pub fn is_valid(&self) -> bool {
        [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0
    }

    /// The calibration matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// K^-1, written out (no general inverse needed for a pinhole K).
    pub fn inverse_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            1.0 / self.fx,
            0.0,
            -self.cx / self.fx,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Normalised image coordinates (z = 1) of a pixel.
    pub fn normalized_from_pixel(&self, p: &Point2<f64>) -> Vector3<f64> {
        Vector3::new((p.x - self.cx) / self.fx, (p.y - self.cy) / self.fy, 1.0)
    }

    /// Pixel of a point in camera coordinates (z must be non-zero).
    pub fn pixel_from_camera(&self, x: &Vector3<f64>) -> Point2<f64> {
        Point2::new(self.fx * x.x / x.z + self.cx, self.fy * x.y / x.z + self.cy)
    }

    /// Intrinsics from a horizontal field of view, principal point at the image centre.
    pub fn from_hfov(hfov_deg: f64, width: u32, height: u32) -> Self {
        let f = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Self::new(f, f, 0.5 * width as f64, 0.5 * height as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_matrix_inverts_k() {
        let k = Intrinsics::new(707.1, 705.0, 601.9, 183.1);
        let id = k.matrix() * k.inverse_matrix();
        assert!((id - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn pixel_round_trip() {
        let k = Intrinsics::new(700.0, 700.0, 600.0, 180.0);
        let p = Point2::new(123.5, 321.25);
        let q = k.pixel_from_camera(&(k.normalized_from_pixel(&p) * 7.0));
        assert!((p - q).norm() < 1e-9);
    }

    #[test]
    fn hfov_gives_expected_focal_length() {
        // 90° over 1000 px → f = 500 px.
        let k = Intrinsics::from_hfov(90.0, 1000, 500);
        assert!((k.fx - 500.0).abs() < 1e-9 && k.cx == 500.0 && k.cy == 250.0);
    }
}
