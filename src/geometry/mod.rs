//! Two-view geometry, nalgebra only: camera intrinsics, relative poses (`T_b_a`), pose errors and
//! the AUC of the evaluation protocol, the minimal relative-pose solvers, Sampson distance, the
//! essential-matrix decomposition, LM refinement and the RANSAC driver. Nothing here knows about
//! images, ONNX or IO.
//!
//! Conventions: a relative pose `T_b_a = (R, t)` maps a point of camera a into camera b,
//! `x_b = R x_a + t`; the essential matrix is `E = [t]x R`, so `x_b^T E x_a = 0` for bearings and
//! `x_b^T F x_a = 0` for pixels with `F = K_b^-T E K_a^-1`.
//!
//! ```text
//! pixels ─► Correspondences ─► ransac(RelativePoseEstimator, Consensus, UniformSampler)
//!              five_point (+ sixth point) ─► essential::poses + cheirality ─► sampson ─► score
//!              refine (LO, truncated) ─► final polish (Cauchy) ─► decomposition on inliers
//! ```

pub mod auc;
pub mod camera;
pub mod error;
pub mod essential;
pub mod five_point;
pub mod pose;
pub mod ransac;
pub mod refine;
pub mod relative;
pub mod sampson;
pub mod sturm;
#[doc(hidden)]
pub mod synthetic;

pub use auc::pose_auc;
pub use camera::Intrinsics;
pub use error::GeometryError;
pub use pose::{PoseError, RelativePose};
pub use ransac::{
    ConsensusKind, Hypothesis, MinimalSample, RansacOptions, DEFAULT_MAX_ITERATIONS,
    DEFAULT_THRESHOLD_PX,
};
pub use relative::{
    estimate_from_batch, estimate_relative_pose, estimate_relative_pose_with, hypothesis_chunks,
    relative_pose_hypotheses, Correspondences, EssentialModel, RansacReport,
};
pub use sampson::{
    fundamental_from_essential, sampson_distance, sampson_distance_sq, SAMPSON_THRESHOLD_PAPER_PX2,
};
