//! The learned extractor: runs `models/extractor.onnx` (trained by `training/extractor`, see
//! `models/extractor.md`) on a grayscale frame and turns its two outputs into [`Features`]:
//!
//! ```text
//! u8 frame ─► f32 /255, edge-padded to a multiple of 8 ─► ONNX ─┬─► heatmap (H, W) ─► NMS ─► spread top-k ─┐
//!                                                               └─► dense map (D, H/8, W/8) ─► bilinear ────┴─► Features
//! ```
//!
//! That runs once per pyramid level ([`PYRAMID_SCALES`]: the frame and two downscaled copies),
//! and the levels' keypoints, in frame pixels, are pooled. The network's descriptor has a fixed
//! receptive field of 1/8-resolution cells, so alone it cannot match a corner that the next frame
//! shows twice as large, which forward motion does to everything near the camera; the coarser
//! levels give that corner a copy at the right size (measured in `models/extractor.md`,
//! "Session 10").
//!
//! Keypoint descriptors are sampled bilinearly from the dense 1/8 map with the training
//! convention (cell `j` covers pixels `[8j, 8j+8)`, its centre `8j+3.5` is map coordinate `j`) and
//! L2-normalised, so `matching.rs`'s `2-2·dot` distance holds. The dense map of the last frame
//! stays readable ([`LearnedExtractor::dense_map`]) for the regressor's correlation.
//!
//! Each keypoint also gets its pixel patch (`refine.rs`) for match re-localisation.
//!
//! Uses `onnx` (the only module that imports `ort`), `downscale` (the levels) and `features`;
//! one instance per compute thread, as the pipeline owns one extractor per thread.

use std::path::{Path, PathBuf};

use image::GrayImage;

use super::downscale::AreaDownscaler;
use super::features::{FeatureExtractor, Features, Keypoint};
use super::image_io::check_frame_size;
use super::onnx::{model_path, OnnxModel, OutputTensor};
use super::refine::KeypointPatches;
use super::PipelineError;

/// Environment variable that overrides the model path.
pub const MODEL_ENV: &str = "DASHPOSE_EXTRACTOR_MODEL";
/// The committed model, relative to the repository root.
pub const MODEL_RELATIVE: &str = "models/extractor.onnx";
/// Output stride of the network: side of one heatmap cell / descriptor map pixel.
pub const CELL_PX: usize = 8;
/// Non-maximum suppression radius (a keypoint is the maximum of its (2r+1)² window), as the
/// network's training validation uses (`training/extractor/infer.py`).
pub const NMS_RADIUS_PX: usize = 4;
/// Heatmap probability below which a pixel is never a keypoint (training/extractor/infer.py).
pub const MIN_SCORE: f32 = 0.005;
/// Detections this close to the frame edge are dropped: the teacher labels excluded them, and
/// their descriptors see padding.
pub const BORDER_PX: usize = 4;
/// Side of the square blocks over which the keypoint budget is spread.
pub const SPREAD_BLOCK_PX: usize = 64;
/// Share of the budget reserved for the spread pass (equal quota per block); the rest goes to the
/// strongest remaining detections anywhere.
pub const SPREAD_SHARE: f32 = 0.5;

/// Pyramid levels, as scales of the frame: 1, 0.7 and 0.5 cover zooms up to 2x between frames
/// in steps of about 1.4, the range within which one level's descriptors still match (the
/// training warps zoom 0.6-1.7). Each level gets the share of the keypoint budget that its area
/// has (57 / 28 / 14 %). Chosen on the held-out homographies (`training/extractor/eval.py
/// --scales`), before any pose evaluation.
pub const PYRAMID_SCALES: [f32; 3] = [1.0, 0.7, 0.5];
/// A level whose shorter side would be below this many pixels is skipped (a 1/8 map of a few
/// cells describes nothing).
pub const MIN_LEVEL_SIDE_PX: u32 = 64;

/// Refine each keypoint to the vertex of the parabola through its heatmap peak and the two
/// neighbours, per axis (offset clamped to half a pixel); `training/extractor/eval.py` measures
/// the effect on held-out frames (`learned_subpixel` vs `learned`).
pub const SUBPIXEL: bool = true;

const INPUT_NAME_OUTPUTS: [&str; 2] = ["heatmap", "descriptors"];

/// The model this process uses: `$DASHPOSE_EXTRACTOR_MODEL`, else the committed file.
pub fn default_model_path() -> PathBuf {
    model_path(MODEL_ENV, MODEL_RELATIVE)
}

/// A read-only view of the dense descriptor map of the last frame, channel-major
/// (`data[(c * rows + y) * cols + x]`); each of the `rows x cols` cell vectors has unit length.
#[derive(Debug, Clone, Copy)]
pub struct DenseMap<'a> {
    pub dim: usize,
    pub rows: usize,
    pub cols: usize,
    pub data: &'a [f32],
}

#[derive(Debug, Clone, Copy)]
struct Candidate {
    x: u32,
    y: u32,
    score: f32,
}

/// Keypoints and descriptors from the ONNX extractor; holds the session and all scratch buffers.
pub struct LearnedExtractor {
    model: OnnxModel,
    max_keypoints: usize,
    /// Pyramid levels, ascending, each in (0, 1]; 1 is always among them.
    scales: Vec<f32>,
    downscaler: AreaDownscaler,
    /// The current pyramid level's pixels (a buffer kept between frames).
    level: GrayImage,
    input: Vec<f32>,
    outputs: [OutputTensor; 2],
    row_max: Vec<f32>,
    window_max: Vec<f32>,
    candidates: Vec<Candidate>,
    chosen: Vec<bool>,
    block_fill: Vec<usize>,
}

impl LearnedExtractor {
    /// Opens the default model ([`default_model_path`]).
    pub fn new(max_keypoints: usize) -> Result<Self, PipelineError> {
        Self::from_model(&default_model_path(), max_keypoints)
    }

    pub fn from_model(path: &Path, max_keypoints: usize) -> Result<Self, PipelineError> {
        Ok(Self {
            model: OnnxModel::open(path)?,
            max_keypoints,
            scales: vec![1.0],
            downscaler: AreaDownscaler::default(),
            level: GrayImage::new(0, 0),
            input: Vec::new(),
            outputs: Default::default(),
            row_max: Vec::new(),
            window_max: Vec::new(),
            candidates: Vec::new(),
            chosen: Vec::new(),
            block_fill: Vec::new(),
        })
    }

    /// Runs on these pyramid levels (scales of the frame) instead of the frame alone. Values
    /// outside (0, 1] are an error naming them; 1 is added when missing, so the dense map always
    /// comes from the full frame.
    pub fn with_pyramid(mut self, scales: &[f32]) -> Result<Self, PipelineError> {
        if let Some(bad) = invalid_pyramid_scale(scales) {
            return Err(PipelineError::Extraction(format!(
                "pyramid scale {bad} is outside (0, 1] (scales given: {scales:?})"
            )));
        }
        self.scales = scales.to_vec();
        self.scales.push(1.0);
        self.scales.sort_by(f32::total_cmp);
        self.scales.dedup();
        Ok(self)
    }

    /// Dense 1/8 descriptor map of the last extracted frame (covers the padded frame; the full
    /// frame's level runs last).
    pub fn dense_map(&self) -> Option<DenseMap<'_>> {
        match self.outputs[1].shape.as_slice() {
            &[1, dim, rows, cols] if dim * rows * cols == self.outputs[1].data.len() => {
                Some(DenseMap {
                    dim,
                    rows,
                    cols,
                    data: &self.outputs[1].data,
                })
            }
            _ => None,
        }
    }

    /// The dense 1/8 descriptor map of `image` alone (no keypoints): what the motion prior needs.
    pub fn dense(&mut self, image: &GrayImage) -> Result<DenseMap<'_>, PipelineError> {
        self.run_model(image)?;
        self.dense_map()
            .ok_or_else(|| self.output_error("descriptor map vanished".into()))
    }

    /// Runs the network on `image` (edge-padded to a multiple of 8); both outputs are checked and
    /// kept in `self.outputs`. Returns the padded width and the descriptor size.
    fn run_model(&mut self, image: &GrayImage) -> Result<(usize, usize), PipelineError> {
        check_frame_size(image, "frame given to the learned extractor")?;
        let (width, height) = (image.width() as usize, image.height() as usize);
        let (pw, ph) = (
            width.div_ceil(CELL_PX) * CELL_PX,
            height.div_ceil(CELL_PX) * CELL_PX,
        );
        // Edge padding, as in training (`infer.pad8`): no artificial edge at the frame border.
        self.input.clear();
        self.input.reserve(pw * ph);
        let pixels = image.as_raw();
        for y in 0..ph {
            let row = &pixels[y.min(height - 1) * width..][..width];
            self.input.extend(row.iter().map(|&p| p as f32 / 255.0));
            let last = row[width - 1] as f32 / 255.0;
            self.input.extend(std::iter::repeat_n(last, pw - width));
        }
        let mut outputs = std::mem::take(&mut self.outputs);
        let run = self.model.run(
            &[1, 1, ph, pw],
            &self.input,
            &INPUT_NAME_OUTPUTS,
            &mut outputs,
        );
        self.outputs = outputs;
        run?;
        if self.outputs[0].shape != [1, 1, ph, pw] {
            return Err(self.output_error(format!(
                "heatmap has shape {:?}, expected [1, 1, {ph}, {pw}]",
                self.outputs[0].shape
            )));
        }
        let dim = match self.dense_map() {
            Some(m) if m.rows == ph / CELL_PX && m.cols == pw / CELL_PX => m.dim,
            _ => {
                return Err(self.output_error(format!(
                    "descriptors have shape {:?}, expected [1, D, {}, {}]",
                    self.outputs[1].shape,
                    ph / CELL_PX,
                    pw / CELL_PX
                )))
            }
        };
        Ok((pw, dim))
    }

    fn output_error(&self, what: String) -> PipelineError {
        PipelineError::Extraction(format!("{}: {what}", self.model.path().display()))
    }

    /// Local maxima of the heatmap inside the frame, above [`MIN_SCORE`], into `self.candidates`.
    /// The (2r+1)² window maximum is separable: a row pass, then a column pass.
    fn non_maximum_suppression(
        &mut self,
        heat: &[f32],
        stride: usize,
        width: usize,
        height: usize,
    ) {
        let r = NMS_RADIUS_PX;
        let rows = heat.len() / stride;
        self.row_max.resize(heat.len(), 0.0);
        self.window_max.resize(heat.len(), 0.0);
        for y in 0..rows {
            let row = &heat[y * stride..(y + 1) * stride];
            let out = &mut self.row_max[y * stride..(y + 1) * stride];
            for (x, o) in out.iter_mut().enumerate() {
                let (lo, hi) = (x.saturating_sub(r), (x + r + 1).min(stride));
                *o = row[lo..hi].iter().copied().fold(f32::MIN, f32::max);
            }
        }
        for y in 0..rows {
            let (lo, hi) = (y.saturating_sub(r), (y + r + 1).min(rows));
            for x in 0..stride {
                let mut m = f32::MIN;
                for yy in lo..hi {
                    m = m.max(self.row_max[yy * stride + x]);
                }
                self.window_max[y * stride + x] = m;
            }
        }
        self.candidates.clear();
        for y in BORDER_PX..height.saturating_sub(BORDER_PX) {
            for x in BORDER_PX..width.saturating_sub(BORDER_PX) {
                let s = heat[y * stride + x];
                if s > MIN_SCORE && s >= self.window_max[y * stride + x] {
                    self.candidates.push(Candidate {
                        x: x as u32,
                        y: y as u32,
                        score: s,
                    });
                }
            }
        }
    }

    /// Keeps at most `budget` candidates: first an equal quota per [`SPREAD_BLOCK_PX`]
    /// block (strongest first), then the strongest of the rest; result sorted by score.
    fn select_spread(&mut self, width: usize, height: usize, budget: usize) {
        self.candidates
            .sort_unstable_by(|a, b| b.score.total_cmp(&a.score));
        if self.candidates.len() <= budget {
            return;
        }
        let bx = width.div_ceil(SPREAD_BLOCK_PX);
        let by = height.div_ceil(SPREAD_BLOCK_PX);
        let quota = ((budget as f32 * SPREAD_SHARE) as usize / (bx * by)).max(1);
        self.block_fill.clear();
        self.block_fill.resize(bx * by, 0);
        self.chosen.clear();
        self.chosen.resize(self.candidates.len(), false);
        let mut taken = 0;
        for (i, c) in self.candidates.iter().enumerate() {
            let block = (c.y as usize / SPREAD_BLOCK_PX) * bx + c.x as usize / SPREAD_BLOCK_PX;
            if self.block_fill[block] < quota && taken < budget {
                self.block_fill[block] += 1;
                self.chosen[i] = true;
                taken += 1;
            }
        }
        for chosen in self.chosen.iter_mut() {
            if taken == budget {
                break;
            }
            if !*chosen {
                *chosen = true;
                taken += 1;
            }
        }
        let mut i = 0;
        let chosen = &self.chosen;
        self.candidates.retain(|_| {
            i += 1;
            chosen[i - 1]
        });
    }
}

/// The first pyramid scale outside (0, 1], if any (NaN included): the one check of
/// [`LearnedExtractor::with_pyramid`] and of `eval --pyramid`.
pub fn invalid_pyramid_scale(scales: &[f32]) -> Option<f32> {
    scales.iter().copied().find(|s| !(*s > 0.0 && *s <= 1.0))
}

/// Sub-pixel offset of a peak from its value `c` and its neighbours `lo`, `hi` along one axis.
pub(crate) fn parabola_offset(lo: f32, c: f32, hi: f32) -> f32 {
    let den = lo - 2.0 * c + hi;
    if den < 0.0 {
        (0.5 * (lo - hi) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// Bilinear sample of the channel-major map at pixel (x, y), then L2-normalised into `out`.
fn sample_descriptor(map: &DenseMap<'_>, x: f32, y: f32, out: &mut [f32]) {
    let half = (CELL_PX as f32 - 1.0) / 2.0;
    let u = ((x - half) / CELL_PX as f32).clamp(0.0, (map.cols - 1) as f32);
    let v = ((y - half) / CELL_PX as f32).clamp(0.0, (map.rows - 1) as f32);
    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
    let (u1, v1) = ((u0 + 1).min(map.cols - 1), (v0 + 1).min(map.rows - 1));
    let (fu, fv) = (u - u0 as f32, v - v0 as f32);
    let plane = map.rows * map.cols;
    let mut norm = 0.0f32;
    for (c, o) in out.iter_mut().enumerate() {
        let p = &map.data[c * plane..(c + 1) * plane];
        let top = p[v0 * map.cols + u0] * (1.0 - fu) + p[v0 * map.cols + u1] * fu;
        let bottom = p[v1 * map.cols + u0] * (1.0 - fu) + p[v1 * map.cols + u1] * fu;
        *o = top * (1.0 - fv) + bottom * fv;
        norm += *o * *o;
    }
    let inv = 1.0 / norm.sqrt().max(f32::EPSILON);
    out.iter_mut().for_each(|o| *o *= inv);
}

impl FeatureExtractor for LearnedExtractor {
    fn name(&self) -> &'static str {
        "learned"
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features, PipelineError> {
        check_frame_size(image, "frame given to the learned extractor")?;
        let (width, height) = (image.width(), image.height());
        let mut features = Features {
            width,
            height,
            keypoints: Vec::with_capacity(self.max_keypoints),
            descriptor_dim: 0,
            descriptors: Vec::new(),
            prior_map: None,
            patches: None,
        };
        let levels = self.scales.len();
        let area: f32 = self.scales.iter().map(|s| s * s).sum();
        // Ascending, so the full frame runs last and its dense map is the one left readable; its
        // budget is the rest of the total, so the shares never add up to more and a skipped
        // level's share is not lost.
        let mut assigned = 0;
        for i in 0..levels {
            let scale = self.scales[i];
            if scale == 1.0 {
                let budget = self.max_keypoints.saturating_sub(assigned);
                self.extract_level(image, (1.0, 1.0), budget, &mut features)?;
                continue;
            }
            let (lw, lh) = (
                (width as f32 * scale).round() as u32,
                (height as f32 * scale).round() as u32,
            );
            if lw.min(lh) < MIN_LEVEL_SIDE_PX {
                continue; // its share goes to the frame
            }
            let budget = (self.max_keypoints as f32 * scale * scale / area).round() as usize;
            assigned += budget;
            let buffer = std::mem::replace(&mut self.level, GrayImage::new(0, 0));
            let level = self.downscaler.downscale(image, lw, lh, buffer);
            let step = (width as f32 / lw as f32, height as f32 / lh as f32);
            self.extract_level(&level, step, budget, &mut features)?;
            self.level = level;
        }
        features.patches = Some(KeypointPatches::cut(image, &features.keypoints));
        Ok(features)
    }
}

impl LearnedExtractor {
    /// Keypoints of one pyramid level, at most `budget`, appended to `features` in frame pixels:
    /// a level pixel is `step` frame pixels, and pixel centres map onto pixel centres.
    fn extract_level(
        &mut self,
        level: &GrayImage,
        step: (f32, f32),
        budget: usize,
        features: &mut Features,
    ) -> Result<(), PipelineError> {
        let (pw, dim) = self.run_model(level)?;
        let (width, height) = (level.width() as usize, level.height() as usize);
        let heat = std::mem::take(&mut self.outputs[0].data);
        self.non_maximum_suppression(&heat, pw, width, height);
        self.select_spread(width, height, budget);
        features.descriptor_dim = dim;
        let start = features.descriptors.len();
        features
            .descriptors
            .resize(start + self.candidates.len() * dim, 0.0);
        let Some(map) = self.dense_map() else {
            return Err(self.output_error("descriptor map vanished".into()));
        };
        for (c, out) in self
            .candidates
            .iter()
            .zip(features.descriptors[start..].chunks_exact_mut(dim))
        {
            let (mut x, mut y) = (c.x as f32, c.y as f32);
            if SUBPIXEL {
                // In bounds: candidates keep BORDER_PX >= 1 from every edge.
                let at = |dx: isize, dy: isize| {
                    heat[(c.y as isize + dy) as usize * pw + (c.x as isize + dx) as usize]
                };
                x += parabola_offset(at(-1, 0), c.score, at(1, 0));
                y += parabola_offset(at(0, -1), c.score, at(0, 1));
            }
            sample_descriptor(&map, x, y, out);
            features.keypoints.push(Keypoint {
                x: (x + 0.5) * step.0 - 0.5,
                y: (y + 0.5) * step.1 - 0.5,
                score: c.score,
                // The level's pixel size in frame pixels: 1 on the frame itself.
                scale: step.0,
                angle: 0.0,
            });
        }
        self.outputs[0].data = heat;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    //! Real parts only: the committed model through the provisioned ONNX Runtime. Skips (with the
    //! reason) only when the runtime library is absent; `scripts/test.sh` provisions it first.
    use super::*;
    use crate::pipeline::onnx::{runtime_available, runtime_library_path};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn runtime_or_skip() -> bool {
        match runtime_available() {
            Ok(()) => true,
            Err(e) => {
                eprintln!(
                    "SKIPPED: ONNX Runtime not loadable from {} ({e}); run scripts/provision.sh",
                    runtime_library_path().display()
                );
                false
            }
        }
    }

    /// Seeded clutter of filled rectangles of random grey levels on a smooth gradient: plenty of
    /// corners, no two alike.
    fn scene(width: u32, height: u32, seed: u64) -> GrayImage {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut img = GrayImage::from_fn(width, height, |x, y| {
            image::Luma([(60 + (x * 60 / width) + (y * 40 / height)) as u8])
        });
        for _ in 0..(width * height / 900) {
            let (w, h) = (rng.gen_range(6..40), rng.gen_range(6..40));
            let (x0, y0) = (rng.gen_range(0..width), rng.gen_range(0..height));
            let v: u8 = rng.gen_range(0..=255);
            for y in y0..(y0 + h).min(height) {
                for x in x0..(x0 + w).min(width) {
                    img.put_pixel(x, y, image::Luma([v]));
                }
            }
        }
        img
    }

    #[test]
    fn committed_model_extracts_unit_descriptors_inside_an_odd_sized_frame() {
        if !runtime_or_skip() {
            return;
        }
        let mut ex = LearnedExtractor::new(500).expect("committed model opens");
        // 301x203 is not a multiple of 8: exercises the padding.
        let img = scene(301, 203, 1);
        let f = ex.extract(&img).expect("extraction runs");
        assert_eq!((f.width, f.height), (301, 203));
        assert!(f.len() >= 50 && f.len() <= 500, "{} keypoints", f.len());
        assert_eq!(f.descriptors.len(), f.len() * f.descriptor_dim);
        for (i, k) in f.keypoints.iter().enumerate() {
            // Detections start BORDER_PX from the edge; the sub-pixel step moves them ≤ 0.5 px.
            let b = BORDER_PX as f32 - 0.5;
            assert!(
                k.x >= b && k.x <= 300.0 - b && k.y >= b && k.y <= 202.0 - b,
                "{k:?}"
            );
            let n: f32 = f.descriptor(i).iter().map(|v| v * v).sum();
            // Unit length up to f32 rounding over 128 terms.
            assert!((n - 1.0).abs() < 1e-4, "norm² {n}");
        }
        let map = ex.dense_map().expect("dense map of the last frame");
        assert_eq!((map.rows, map.cols), (26, 38));
        assert_eq!(map.dim, f.descriptor_dim);
        // One refinement patch per keypoint, centred on it.
        let patches = f.patches.as_ref().expect("learned features carry patches");
        assert_eq!(patches.side, crate::pipeline::refine::PATCH_SIDE);
        assert_eq!(patches.data.len(), f.len() * patches.side * patches.side);
        let (k, c) = (&f.keypoints[0], patches.side / 2);
        let centre = patches.get(0).expect("first patch")[c * patches.side + c];
        let pixel = img.get_pixel(k.x.round() as u32, k.y.round() as u32)[0];
        assert_eq!(centre, pixel);
    }

    #[test]
    fn keypoints_and_descriptors_follow_a_two_cell_shift() {
        if !runtime_or_skip() {
            return;
        }
        // B is A moved right and down by 16 px (two cells: the same cell phase, so a convolutional
        // network sees identical content away from the borders).
        const SHIFT: u32 = 16;
        let a = scene(320, 240, 7);
        let b = GrayImage::from_fn(320, 240, |x, y| {
            *a.get_pixel(x.saturating_sub(SHIFT), y.saturating_sub(SHIFT))
        });
        let mut ex = LearnedExtractor::new(400).expect("committed model opens");
        let (fa, fb) = (ex.extract(&a).unwrap(), ex.extract(&b).unwrap());
        // Interior keypoints of A (their shifted window stays inside B, away from the border).
        let interior: Vec<usize> = (0..fa.len())
            .filter(|&i| {
                let k = fa.keypoints[i];
                k.x > 40.0 && k.x < 280.0 - SHIFT as f32 && k.y > 40.0 && k.y < 200.0 - SHIFT as f32
            })
            .collect();
        assert!(
            interior.len() >= 30,
            "{} interior keypoints",
            interior.len()
        );
        let (mut repeated, mut matched) = (0, 0);
        for &i in &interior {
            let k = fa.keypoints[i];
            let (x, y) = (k.x + SHIFT as f32, k.y + SHIFT as f32);
            if let Some(j) = (0..fb.len()).find(|&j| {
                let q = fb.keypoints[j];
                (q.x - x).abs() < 1.0 && (q.y - y).abs() < 1.0
            }) {
                repeated += 1;
                let dot = |m: usize| -> f32 {
                    fa.descriptor(i)
                        .iter()
                        .zip(fb.descriptor(m))
                        .map(|(p, q)| p * q)
                        .sum()
                };
                let best = (0..fb.len()).max_by(|&p, &q| dot(p).total_cmp(&dot(q)));
                matched += usize::from(best == Some(j));
            }
        }
        // Away from borders the network is exactly shift-equivariant by whole cells, so nearly
        // every keypoint must repeat and pick its twin; 80 % leaves room for ties in flat areas.
        let n = interior.len() as f32;
        assert!(repeated as f32 >= 0.8 * n, "repeated {repeated} of {n}");
        assert!(
            matched as f32 >= 0.8 * repeated as f32,
            "matched {matched} of {repeated}"
        );
    }

    /// Mutual-NN matches (no ratio test) whose B keypoint lies within 3 px of where `truth`
    /// maps the A keypoint.
    fn correct_matches(
        fa: &Features,
        fb: &Features,
        truth: impl Fn(f32, f32) -> (f32, f32),
    ) -> usize {
        let options = crate::pipeline::matching::MatchOptions {
            ratio: 1.0,
            ..Default::default()
        };
        crate::pipeline::matching::match_mutual_nearest(fa, fb, &options)
            .iter()
            .filter(|m| {
                let (ka, kb) = (fa.keypoints[m.a as usize], fb.keypoints[m.b as usize]);
                let (x, y) = truth(ka.x, ka.y);
                (kb.x - x).hypot(kb.y - y) < 3.0
            })
            .count()
    }

    #[test]
    fn the_pyramid_matches_what_the_next_frame_shows_twice_as_large() {
        if !runtime_or_skip() {
            return;
        }
        // B is A zoomed 2x about its centre, as forward motion enlarges what is near.
        let (w, h) = (480u32, 320u32);
        let a = scene(w, h, 11);
        let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
        let b = GrayImage::from_fn(w, h, |x, y| {
            let (sx, sy) = (cx + (x as f32 - cx) / 2.0, cy + (y as f32 - cy) / 2.0);
            *a.get_pixel(sx as u32, sy as u32)
        });
        let truth = |x: f32, y: f32| (cx + (x - cx) * 2.0, cy + (y - cy) * 2.0);
        let single = {
            let mut ex = LearnedExtractor::new(600).unwrap();
            let (fa, fb) = (ex.extract(&a).unwrap(), ex.extract(&b).unwrap());
            correct_matches(&fa, &fb, truth)
        };
        let mut ex = LearnedExtractor::new(600)
            .unwrap()
            .with_pyramid(&PYRAMID_SCALES)
            .unwrap();
        let (fa, fb) = (ex.extract(&a).unwrap(), ex.extract(&b).unwrap());
        let pyramid = correct_matches(&fa, &fb, truth);
        // The frame's level alone must compare 8x8-cell descriptors across a 2x size change; the
        // 0.5 level of B sees A's corners at A's size.
        assert!(
            pyramid >= 20 && pyramid >= 2 * single,
            "pyramid {pyramid}, single level {single}"
        );
        for f in [&fa, &fb] {
            assert!(f.len() <= 600, "{} keypoints", f.len());
            assert_eq!(f.descriptors.len(), f.len() * f.descriptor_dim);
            assert!(f.keypoints.iter().all(|k| k.x >= 0.0
                && k.x <= (w - 1) as f32
                && k.y >= 0.0
                && k.y <= (h - 1) as f32));
            // Every level contributes, and the dense map is the full frame's.
            for step in [1.0, 1.0 / 0.7, 2.0] {
                assert!(
                    f.keypoints.iter().any(|k| (k.scale - step).abs() < 0.02),
                    "no keypoint from the level of step {step}"
                );
            }
        }
        let map = ex.dense_map().unwrap();
        assert_eq!(
            (map.rows, map.cols),
            (h as usize / CELL_PX, w as usize / CELL_PX)
        );
    }

    #[test]
    fn a_small_frame_skips_the_levels_that_would_be_too_small() {
        if !runtime_or_skip() {
            return;
        }
        // 0.7 x 80 = 56 px < MIN_LEVEL_SIDE_PX: only the frame runs, with the whole budget.
        let img = scene(200, 80, 5);
        let mut ex = LearnedExtractor::new(300)
            .unwrap()
            .with_pyramid(&PYRAMID_SCALES)
            .unwrap();
        let pyramid = ex.extract(&img).unwrap();
        let alone = LearnedExtractor::new(300).unwrap().extract(&img).unwrap();
        assert!(pyramid.keypoints.iter().all(|k| k.scale == 1.0));
        assert_eq!(pyramid.len(), alone.len());
        assert_eq!(pyramid.descriptors, alone.descriptors);
    }

    #[test]
    fn pyramid_scales_outside_the_unit_interval_are_an_error_naming_them() {
        if !runtime_or_skip() {
            return;
        }
        for bad in [0.0, -0.5, 1.5, f32::NAN] {
            let err = LearnedExtractor::new(10)
                .unwrap()
                .with_pyramid(&[1.0, bad])
                .err()
                .expect("must fail");
            assert!(
                err.to_string().contains(&format!("pyramid scale {bad}")),
                "{err}"
            );
        }
    }

    #[test]
    fn missing_model_is_an_error_naming_the_file() {
        if !runtime_or_skip() {
            return;
        }
        let path = Path::new("/nonexistent/extractor.onnx");
        let err = LearnedExtractor::from_model(path, 10)
            .err()
            .expect("must fail");
        assert!(
            err.to_string().contains("/nonexistent/extractor.onnx"),
            "{err}"
        );
    }

    #[test]
    fn invalid_model_file_is_an_error_naming_the_file() {
        if !runtime_or_skip() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("garbage.onnx");
        std::fs::write(&path, b"not an onnx model").unwrap();
        let err = LearnedExtractor::from_model(&path, 10)
            .err()
            .expect("must fail");
        assert!(err.to_string().contains("garbage.onnx"), "{err}");
    }

    #[test]
    fn spread_keeps_every_block_represented() {
        if !runtime_or_skip() {
            return;
        }
        // Left half busy, right half one faint square: the budget must still reach the right.
        let mut img = scene(256, 128, 3);
        for y in 0..128 {
            for x in 128..256 {
                img.put_pixel(x, y, image::Luma([128]));
            }
        }
        for y in 60..70 {
            for x in 190..200 {
                img.put_pixel(x, y, image::Luma([150]));
            }
        }
        let mut ex = LearnedExtractor::new(40).unwrap();
        let f = ex.extract(&img).unwrap();
        assert!(f.len() <= 40);
        assert!(
            f.keypoints.iter().any(|k| k.x >= 128.0),
            "{:?}",
            f.keypoints
        );
    }
}
