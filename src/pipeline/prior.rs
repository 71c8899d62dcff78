//! The motion prior (paper III-A): a coarse `T_b_a` regressed from where the two frames' dense
//! descriptors correlate, by `models/regressor.onnx` (trained by `training/regressor`, see
//! `models/regressor.md`). The matcher and the scorer use it; `--mode regressor` reports it as the
//! answer (ablation 0); the service stores it with every pair.
//!
//! ```text
//! frame ─► resize to ~640x192 (aspect kept) ─► regressor-backbone.onnx ─► dense map (128, H/8, W/8) ─► PriorMap (per frame, stored)
//! PriorMap a, PriorMap b ─► correlation S_c (5, H/8, W/8) ─► regressor.onnx ─► unit quaternion + unit t ─► prior T_b_a
//! ```
//!
//! Every camera is resized to about [`INPUT_PIXELS`] (1920 cells) so the correlation and the CNN
//! cost the same for any resolution; the intrinsics follow the resize per axis, and the
//! correlation's coordinates are normalised by them, which is what makes one network valid for
//! any focal length. The resize filter is the triangle filter with support scaled by the
//! reduction, which is what the training data used (PIL's antialiased bilinear).

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use image::GrayImage;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::correlation::{correlation_map, CorrelationScratch, CELL_PX, CHANNELS};
use super::features::{Features, PriorMap};
use super::learned::LearnedExtractor;
use super::onnx::{model_path, OnnxModel, OutputTensor};
use super::PipelineError;
use crate::geometry::{Intrinsics, RelativePose};

/// Environment variable that overrides the regressor model path.
pub const MODEL_ENV: &str = "DASHPOSE_REGRESSOR_MODEL";
/// The committed model, relative to the repository root.
pub const MODEL_RELATIVE: &str = "models/regressor.onnx";
/// Environment variable that overrides the path of the extractor whose dense maps the regressor
/// reads.
pub const BACKBONE_ENV: &str = "DASHPOSE_REGRESSOR_BACKBONE_MODEL";
/// The extractor the regressor was trained on, relative to the repository root. It is its own
/// file, not `models/extractor.onnx`: the keypoint extractor can be retrained and shipped without
/// retraining the regressor, whose correlation input would change with the maps.
pub const BACKBONE_RELATIVE: &str = "models/regressor-backbone.onnx";
/// Pixels of the regressor's input frame (640 x 192, KITTI's aspect at width 640).
pub const INPUT_PIXELS: f64 = 640.0 * 192.0;
/// Smallest input side, pixels (two cells).
const MIN_INPUT_SIDE: u32 = 16;
const OUTPUT_NAMES: [&str; 2] = ["quat", "trans"];

/// The regressor model this process uses: `$DASHPOSE_REGRESSOR_MODEL`, else the committed file.
pub fn default_model_path() -> PathBuf {
    model_path(MODEL_ENV, MODEL_RELATIVE)
}

/// The regressor's dense-map extractor: `$DASHPOSE_REGRESSOR_BACKBONE_MODEL`, else the committed
/// file.
pub fn default_backbone_path() -> PathBuf {
    model_path(BACKBONE_ENV, BACKBONE_RELATIVE)
}

/// The regressor's input size for a `width x height` frame: about [`INPUT_PIXELS`], aspect
/// kept, both sides multiples of 8 (`training/regressor/data.py::input_size`).
pub fn input_size(width: u32, height: u32) -> (u32, u32) {
    let s = (INPUT_PIXELS / (width as f64 * height as f64)).sqrt();
    let side = |v: u32| (((v as f64 * s / CELL_PX).round() * CELL_PX) as u32).max(MIN_INPUT_SIDE);
    (side(width), side(height))
}

/// Intrinsics of a frame resized from `width x height` to `new_w x new_h`: pixel centres map
/// as `x' = (x + 0.5) s - 0.5`.
pub fn input_intrinsics(
    k: &Intrinsics,
    width: u32,
    height: u32,
    new_w: u32,
    new_h: u32,
) -> Intrinsics {
    let (sx, sy) = (new_w as f64 / width as f64, new_h as f64 / height as f64);
    Intrinsics::new(
        k.fx * sx,
        k.fy * sy,
        (k.cx + 0.5) * sx - 0.5,
        (k.cy + 0.5) * sy - 0.5,
    )
}

/// Dense maps and the regressor, owned by one compute thread (two ONNX sessions, scratch).
pub struct MotionPrior {
    extractor: LearnedExtractor,
    model: OnnxModel,
    scratch: CorrelationScratch,
    corr: Vec<f32>,
    outputs: [OutputTensor; 2],
}

impl MotionPrior {
    /// Opens the default backbone and regressor models.
    pub fn new() -> Result<Self, PipelineError> {
        Self::from_models(&default_backbone_path(), &default_model_path())
    }

    pub fn from_models(extractor: &Path, regressor: &Path) -> Result<Self, PipelineError> {
        Ok(Self {
            // The keypoint budget is unused: only the dense map is read.
            extractor: LearnedExtractor::from_model(extractor, 0)?,
            model: OnnxModel::open(regressor)?,
            scratch: CorrelationScratch::default(),
            corr: Vec::new(),
            outputs: Default::default(),
        })
    }

    /// The frame's dense map at the regressor's input size (stored with its features).
    pub fn map(&mut self, image: &GrayImage) -> Result<PriorMap, PipelineError> {
        let (w, h) = input_size(image.width(), image.height());
        let small = image::imageops::resize(image, w, h, FilterType::Triangle);
        let dense = self.extractor.dense(&small)?;
        Ok(PriorMap {
            dim: dense.dim,
            rows: dense.rows,
            cols: dense.cols,
            data: dense.data.to_vec(),
        })
    }

    /// The prior `T_b_a` (unit translation) from the two frames' stored maps; `k_a`/`k_b` are the
    /// intrinsics of the original frames.
    pub fn regress(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
    ) -> Result<RelativePose, PipelineError> {
        let (Some(map_a), Some(map_b)) = (&a.prior_map, &b.prior_map) else {
            return Err(PipelineError::CorruptFeatures(
                "the motion prior needs both frames' dense maps; these features were extracted \
                 without them"
                    .into(),
            ));
        };
        let k_in_a = scaled_for(k_a, a, map_a);
        let k_in_b = scaled_for(k_b, b, map_b);
        if !correlation_map(
            &map_a.view(),
            &map_b.view(),
            &k_in_a,
            &k_in_b,
            &mut self.scratch,
            &mut self.corr,
        ) {
            return Err(PipelineError::CorruptFeatures(format!(
                "dense maps do not fit together: {}x{}x{} and {}x{}x{}",
                map_a.dim, map_a.rows, map_a.cols, map_b.dim, map_b.rows, map_b.cols
            )));
        }
        self.model.run(
            &[1, CHANNELS, map_a.rows, map_a.cols],
            &self.corr,
            &OUTPUT_NAMES,
            &mut self.outputs,
        )?;
        let [quat, trans] = &self.outputs;
        if quat.data.len() != 4 || trans.data.len() != 3 {
            return Err(PipelineError::Extraction(format!(
                "{}: outputs have shapes {:?} and {:?}, expected [1, 4] and [1, 3]",
                self.model.path().display(),
                quat.shape,
                trans.shape
            )));
        }
        let q = &quat.data;
        let rotation = UnitQuaternion::from_quaternion(Quaternion::new(
            q[0] as f64,
            q[1] as f64,
            q[2] as f64,
            q[3] as f64,
        ));
        let t = Vector3::new(
            trans.data[0] as f64,
            trans.data[1] as f64,
            trans.data[2] as f64,
        );
        Ok(RelativePose::new(rotation.to_rotation_matrix(), t).with_unit_translation())
    }
}

/// Intrinsics of the regressor input frame that `map` was computed on.
fn scaled_for(k: &Intrinsics, features: &Features, map: &PriorMap) -> Intrinsics {
    let cell = CELL_PX as usize;
    input_intrinsics(
        k,
        features.width,
        features.height,
        (map.cols * cell) as u32,
        (map.rows * cell) as u32,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_size_keeps_about_1920_cells_for_every_camera() {
        assert_eq!(input_size(1241, 376), (640, 192));
        assert_eq!(input_size(1226, 370), (640, 192));
        assert_eq!(input_size(1920, 1080), (464, 264));
        assert_eq!(input_size(1164, 874), (408, 304));
        // The same numbers as training/regressor/data.py::input_size (checked by hand there).
        assert_eq!(input_size(400, 300), (408, 304));
    }

    #[test]
    fn input_intrinsics_follow_pixel_centres() {
        let k = Intrinsics::new(100.0, 100.0, 49.5, 24.5);
        let s = input_intrinsics(&k, 100, 50, 50, 25);
        // The centre of a 100x50 frame stays the centre of the 50x25 frame.
        assert_eq!((s.fx, s.fy, s.cx, s.cy), (50.0, 50.0, 24.5, 12.0));
    }
}
