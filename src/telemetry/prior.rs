//! The telemetry motion prior: a coarse `T_j_i` from the camera's own sensors, independent of
//! the images. Rotation: the gyro integrated between the two frames (per-frame increments of
//! [`super::FrameTelemetry`], composed). Translation direction: a dashcam looks along the
//! direction of travel, so the camera centre moves along an arc tangent to its optical axis;
//! the chord of that arc points along the optical axis turned by half the rotation. Metric
//! scale: the GPS distance travelled between the frames.
//!
//! Combination with the regressor's prior ([`combine`]): the gyro's rotation (a direct
//! measurement; its error grows only with bias × time) and the regressor's translation direction
//! (it sees the actual image motion, including a camera mounted off the travel axis); each alone
//! when only it exists. Every pair reports which it used ([`PriorSource`]).

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::FrameTelemetry;
use crate::geometry::RelativePose;

/// Which prior a pair's estimate used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorSource {
    /// No prior.
    None,
    /// The learned regressor alone.
    Regressor,
    /// Gyro rotation + travel-direction translation alone.
    Telemetry,
    /// Gyro rotation + the regressor's translation direction.
    Combined,
}

impl PriorSource {
    pub fn as_str(&self) -> &'static str {
        match self {
            PriorSource::None => "none",
            PriorSource::Regressor => "regressor",
            PriorSource::Telemetry => "telemetry",
            PriorSource::Combined => "combined",
        }
    }
}

/// The telemetry prior of one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetryPrior {
    /// `T_j_i` with unit translation.
    pub pose: RelativePose,
    /// GPS distance between the frames, metres (the pair's metric scale).
    pub distance_m: Option<f64>,
}

/// `R_j_i` from the per-frame gyro increments of frames `i+1..=j` (for `j < i`, the inverse of
/// the other way round); `None` when any increment is missing.
pub fn gyro_rotation(frames: &[FrameTelemetry], i: u32, j: u32) -> Option<Rotation3<f64>> {
    if j < i {
        return gyro_rotation(frames, j, i).map(|r| r.inverse());
    }
    let mut q = UnitQuaternion::identity();
    for k in (i + 1)..=j {
        let [w, x, y, z] = frames.get(k as usize)?.rotation_from_prev_wxyz?;
        let step = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        q = step * q; // R_k_i = R_k_{k-1} · R_{k-1}_i
    }
    Some(q.to_rotation_matrix())
}

/// GPS distance between frames `i` and `j` (sum of the per-frame steps), metres.
pub fn gps_distance(frames: &[FrameTelemetry], i: u32, j: u32) -> Option<f64> {
    let (lo, hi) = (i.min(j), i.max(j));
    ((lo + 1)..=hi)
        .map(|k| frames.get(k as usize).and_then(|f| f.distance_from_prev_m))
        .sum()
}

/// The unit translation of `T_j_i` for forward travel along an arc that turns by `r_j_i`:
/// `c_j` (camera j's centre in camera i) points along `z` turned by half of `R_i_j`, and
/// `t_j_i = -R_j_i c_j`.
pub fn forward_translation(r_j_i: &Rotation3<f64>) -> Vector3<f64> {
    let half = UnitQuaternion::identity()
        .slerp(&UnitQuaternion::from_rotation_matrix(&r_j_i.inverse()), 0.5);
    let centre = half * Vector3::z();
    -(r_j_i * centre)
}

/// The telemetry prior of pair `(i, j)`, when the gyro covers it.
pub fn pair_prior(frames: &[FrameTelemetry], i: u32, j: u32) -> Option<TelemetryPrior> {
    let r = gyro_rotation(frames, i, j)?;
    Some(TelemetryPrior {
        pose: RelativePose::new(r, forward_translation(&r)),
        distance_m: gps_distance(frames, i, j),
    })
}

/// The prior to use from what exists (see the module doc), and which one it is.
pub fn combine(
    telemetry: Option<&RelativePose>,
    regressor: Option<&RelativePose>,
) -> (Option<RelativePose>, PriorSource) {
    match (telemetry, regressor) {
        (Some(t), Some(r)) => (
            Some(RelativePose::new(t.rotation, r.translation)),
            PriorSource::Combined,
        ),
        (Some(t), None) => (Some(*t), PriorSource::Telemetry),
        (None, Some(r)) => (Some(*r), PriorSource::Regressor),
        (None, None) => (None, PriorSource::None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_translation_of_a_straight_drive_is_minus_z() {
        let t = forward_translation(&Rotation3::identity());
        assert!((t - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }
}
