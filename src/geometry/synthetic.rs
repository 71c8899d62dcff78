//! Seeded synthetic two-view problems with exact ground truth: a forward-moving dashcam in a street
//! (points on the road plane and on facades 5–60 m ahead, ~1 m forward motion with a small yaw,
//! Gaussian pixel noise, uniformly random outlier matches). Tests, benchmarks and the PoseLib
//! comparison's file writer all draw from here, so they see the same problems.

use nalgebra::{Point2, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Intrinsics, RelativePose};

/// Camera height above the road (m, KITTI's is 1.65).
pub const CAMERA_HEIGHT_M: f64 = 1.65;
/// Depth range of scene points (m).
pub const DEPTH_RANGE_M: (f64, f64) = (5.0, 60.0);

#[derive(Debug, Clone, PartialEq)]
pub struct SceneOptions {
    pub num_points: usize,
    /// Fraction of correspondences replaced by a random pixel in view b.
    pub outlier_ratio: f64,
    /// Standard deviation of the Gaussian noise on every pixel coordinate of both views.
    pub noise_px: f64,
    pub intrinsics: Intrinsics,
    pub width: f64,
    pub height: f64,
    /// Forward motion range (m).
    pub forward_m: (f64, f64),
    /// Largest |yaw| between the views (degrees); pitch and roll stay under a quarter of it.
    pub max_yaw_deg: f64,
}

impl Default for SceneOptions {
    fn default() -> Self {
        // KITTI odometry camera 0 (sequence 00), 1241×376.
        Self {
            num_points: 500,
            outlier_ratio: 0.0,
            noise_px: 0.5,
            intrinsics: Intrinsics::new(718.856, 718.856, 607.1928, 185.2157),
            width: 1241.0,
            height: 376.0,
            forward_m: (0.8, 1.2),
            max_yaw_deg: 3.0,
        }
    }
}

/// One problem: `points_a[i] ↔ points_b[i]`, `is_inlier[i]` false for the injected outliers.
#[derive(Debug, Clone)]
pub struct SyntheticProblem {
    pub k: Intrinsics,
    /// Ground truth `T_b_a` with metric translation.
    pub pose_b_a: RelativePose,
    pub points_a: Vec<Point2<f64>>,
    pub points_b: Vec<Point2<f64>>,
    pub is_inlier: Vec<bool>,
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; 1 - u keeps the logarithm finite.
    let u: f64 = 1.0 - rng.gen::<f64>();
    let v: f64 = rng.gen();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// A random relative pose of a car driving forward: yaw up to `max_yaw_deg`, small pitch/roll,
/// forward motion in `forward_m` plus a few centimetres of sideways and vertical drift.
pub fn forward_motion(rng: &mut ChaCha8Rng, options: &SceneOptions) -> RelativePose {
    let yaw = rng.gen_range(-1.0..=1.0) * options.max_yaw_deg.to_radians();
    let pitch = rng.gen_range(-0.25..=0.25) * options.max_yaw_deg.to_radians();
    let roll = rng.gen_range(-0.1..=0.1) * options.max_yaw_deg.to_radians();
    // Orientation of camera b in camera a's frame (y down, z forward): yaw is about y.
    let r_a_b = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    let (lo, hi) = options.forward_m;
    let centre_b = Vector3::new(
        rng.gen_range(-0.05..=0.05),
        rng.gen_range(-0.02..=0.02),
        if hi > lo { rng.gen_range(lo..=hi) } else { lo },
    );
    let r_b_a = r_a_b.inverse();
    RelativePose::new(r_b_a, -(r_b_a * centre_b))
}

/// A scene point in camera a's frame: 40 % road surface, 60 % facades on either side.
fn street_point(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    let z = rng.gen_range(DEPTH_RANGE_M.0..=DEPTH_RANGE_M.1);
    if rng.gen_bool(0.4) {
        Vector3::new(rng.gen_range(-8.0..=8.0), CAMERA_HEIGHT_M, z)
    } else {
        let side = if rng.gen_bool(0.5) { -1.0 } else { 1.0 };
        Vector3::new(
            side * rng.gen_range(5.0..=9.0),
            rng.gen_range(-8.0..=CAMERA_HEIGHT_M),
            z,
        )
    }
}

fn inside(p: &Point2<f64>, options: &SceneOptions) -> bool {
    p.x >= 0.0 && p.y >= 0.0 && p.x < options.width && p.y < options.height
}

/// A seeded street problem; equal seeds and options give identical problems.
pub fn street_scene(seed: u64, options: &SceneOptions) -> SyntheticProblem {
    scene_with(seed, options, street_point)
}

/// Like [`street_scene`] with every point on the road plane (a degenerate, planar scene).
pub fn planar_scene(seed: u64, options: &SceneOptions) -> SyntheticProblem {
    scene_with(seed, options, |rng| {
        Vector3::new(
            rng.gen_range(-8.0..=8.0),
            CAMERA_HEIGHT_M,
            rng.gen_range(DEPTH_RANGE_M.0..=DEPTH_RANGE_M.1),
        )
    })
}

fn scene_with(
    seed: u64,
    options: &SceneOptions,
    mut point: impl FnMut(&mut ChaCha8Rng) -> Vector3<f64>,
) -> SyntheticProblem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pose = forward_motion(&mut rng, options);
    let k = options.intrinsics;
    let mut points_a = Vec::with_capacity(options.num_points);
    let mut points_b = Vec::with_capacity(options.num_points);
    // Bounded so that a scene that cannot fill the image (odd options) still terminates.
    let mut attempts = 0usize;
    while points_a.len() < options.num_points && attempts < 1000 * options.num_points.max(1) {
        attempts += 1;
        let x_a = point(&mut rng);
        let x_b = pose.rotation * x_a + pose.translation;
        if x_a.z <= 0.1 || x_b.z <= 0.1 {
            continue;
        }
        let mut pa = k.pixel_from_camera(&x_a);
        let mut pb = k.pixel_from_camera(&x_b);
        if !inside(&pa, options) || !inside(&pb, options) {
            continue;
        }
        pa += nalgebra::Vector2::new(gaussian(&mut rng), gaussian(&mut rng)) * options.noise_px;
        pb += nalgebra::Vector2::new(gaussian(&mut rng), gaussian(&mut rng)) * options.noise_px;
        points_a.push(pa);
        points_b.push(pb);
    }
    let n = points_a.len();
    let num_outliers = ((options.outlier_ratio.clamp(0.0, 1.0) * n as f64).round() as usize).min(n);
    let mut is_inlier = vec![true; n];
    // Partial Fisher-Yates picks which correspondences become outliers.
    let mut order: Vec<usize> = (0..n).collect();
    for i in 0..num_outliers {
        let j = rng.gen_range(i..n);
        order.swap(i, j);
        let o = order[i];
        is_inlier[o] = false;
        points_b[o] = Point2::new(
            rng.gen_range(0.0..options.width),
            rng.gen_range(0.0..options.height),
        );
    }
    SyntheticProblem {
        k,
        pose_b_a: pose,
        points_a,
        points_b,
        is_inlier,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_reproducible_and_sized() {
        let o = SceneOptions {
            num_points: 200,
            outlier_ratio: 0.3,
            ..Default::default()
        };
        let a = street_scene(9, &o);
        let b = street_scene(9, &o);
        assert_eq!(a.points_a, b.points_a);
        assert_eq!(a.points_b, b.points_b);
        assert_eq!(a.points_a.len(), 200);
        assert_eq!(a.is_inlier.iter().filter(|x| !**x).count(), 60);
    }

    #[test]
    fn inliers_satisfy_the_epipolar_constraint_up_to_noise() {
        let o = SceneOptions {
            num_points: 300,
            noise_px: 0.0,
            ..Default::default()
        };
        let p = street_scene(1, &o);
        let f = crate::geometry::sampson::fundamental_from_essential(
            &p.pose_b_a.essential(),
            &p.k,
            &p.k,
        );
        for (a, b) in p.points_a.iter().zip(&p.points_b) {
            // Noise-free projections: only rounding remains.
            assert!(crate::geometry::sampson::sampson_distance(&f, a, b) < 1e-6);
        }
    }
}
