//! Two-view geometry, nalgebra only: camera intrinsics, relative poses (`T_b_a`), pose errors and
//! the AUC of the evaluation protocol, the minimal relative-pose solvers, Sampson distance and the
//! RANSAC driver. Nothing here knows about images, ONNX or IO.
//!
//! Conventions: a relative pose `T_b_a = (R, t)` maps a point of camera a into camera b,
//! `x_b = R x_a + t`; the essential matrix is `E = [t]x R`, so `x_b^T E x_a = 0` for bearings.

pub mod auc;
pub mod camera;
pub mod pose;

pub use auc::pose_auc;
pub use camera::Intrinsics;
pub use pose::{PoseError, RelativePose};
