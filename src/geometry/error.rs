//! The error type of the geometry layer. Every variant names what was wrong with the input so the
//! layers above can report it without re-deriving context.

/// Why a geometric estimate could not be made. None of these is retryable: the same input gives
/// the same error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("too few correspondences: {needed} needed, got {got}")]
    TooFewCorrespondences { needed: usize, got: usize },
    #[error("point lists differ in length: {points_a} points in view a, {points_b} in view b")]
    LengthMismatch { points_a: usize, points_b: usize },
    #[error("correspondence {index} has a non-finite coordinate")]
    NonFinite { index: usize },
    #[error(
        "invalid intrinsics for view {view}: focal lengths must be positive and all values finite"
    )]
    InvalidIntrinsics { view: char },
    #[error("invalid RANSAC options: {reason}")]
    InvalidOptions { reason: &'static str },
    #[error("no relative pose found: no minimal sample gave a model consistent with the data")]
    NoModelFound,
}
