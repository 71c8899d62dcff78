//! Classical SIFT (Lowe 2004) in Rust, the feature stage the learned extractor has to beat. Owns
//! the scale space, detection, orientation, the keypoint budget and the descriptor; depends on
//! `image` and rayon only, and on the feature interface of its parent module.
//!
//! ```text
//! frame u8 ─► base (×2 when upsampled, blur to σ₀) ─► per octave: Gaussian stack ─► DoG, gradients
//!          ─► extrema (26-neighbour) ─► Newton refinement, contrast + edge tests ─► orientations
//!          ─► dedup ─► budget with spatial spread ─► 4×4×8 descriptors (unit L2 / RootSIFT)
//! ```
//!
//! Constants are OpenCV's (`modules/features2d/src/sift.dispatch.cpp`) so that thresholds and
//! numbers compare one to one. Parallel (rayon) over rows inside each blur, over (layer, row
//! band) in detection and over keypoints in the descriptor; every buffer lives in the extractor
//! and is reused between frames. Results do not depend on the thread count (candidates are
//! sorted before selection).

mod descriptor;
mod detect;
mod orientation;
mod pyramid;
mod select;

use image::GrayImage;
use rayon::prelude::*;

use super::features::{FeatureExtractor, Features, Keypoint};
use super::image_io::check_frame_size;
use super::PipelineError;
use detect::{DetectParams, Extremum};
use pyramid::Pyramid;
use select::{Scored, SelectScratch};

pub use descriptor::DIM as DESCRIPTOR_DIM;

/// Blur of layer 0 of every octave (Lowe, OpenCV).
pub const DEFAULT_SIGMA: f32 = 1.6;
/// Layers per octave that are searched for extrema (Lowe, OpenCV `nOctaveLayers`).
pub const DEFAULT_LAYERS: usize = 3;
/// OpenCV's contrast threshold (divided by the layer count internally, as OpenCV does).
pub const DEFAULT_CONTRAST_THRESHOLD: f32 = 0.04;
/// Largest principal-curvature ratio kept (Lowe's r = 10).
pub const DEFAULT_EDGE_THRESHOLD: f32 = 10.0;
/// Grid cell of the spatial spread, frame pixels; 0 = strongest-first like OpenCV. Off by
/// default: on homographies of the tuning video with a binding budget (300 keypoints) every grid
/// tried lowered repeatability (32 px: 0.656, 96: 0.688, 160: 0.694 against 0.728 without); at
/// the default budget KITTI frames (~3200 keypoints) never reach it.
pub const DEFAULT_SPREAD_CELL_PX: u32 = 0;
/// Rows of one detection work item.
const DETECT_ROWS_PER_TASK: usize = 32;

/// Everything that decides what [`SiftExtractor`] computes.
#[derive(Debug, Clone, PartialEq)]
pub struct SiftOptions {
    /// Keypoint budget per frame (orientations count separately, as in OpenCV).
    pub max_keypoints: usize,
    /// RootSIFT descriptors instead of plain SIFT (both unit L2).
    pub root_sift: bool,
    /// Double the frame before the first octave (Lowe, OpenCV's default).
    pub upsample: bool,
    pub contrast_threshold: f32,
    pub edge_threshold: f32,
    pub sigma: f32,
    pub layers: usize,
    /// Cell size of the spatial spread of the budget in frame pixels; 0 disables the spread.
    pub spread_cell_px: u32,
}

impl Default for SiftOptions {
    fn default() -> Self {
        Self {
            max_keypoints: super::DEFAULT_MAX_KEYPOINTS,
            root_sift: true,
            upsample: true,
            contrast_threshold: DEFAULT_CONTRAST_THRESHOLD,
            edge_threshold: DEFAULT_EDGE_THRESHOLD,
            sigma: DEFAULT_SIGMA,
            layers: DEFAULT_LAYERS,
            spread_cell_px: DEFAULT_SPREAD_CELL_PX,
        }
    }
}

/// A detected, oriented keypoint before its descriptor: octave coordinates plus frame position.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    octave: usize,
    extremum: Extremum,
    /// Turns, y up (OpenCV's internal convention).
    angle: f32,
    frame_x: f32,
    frame_y: f32,
}

impl Scored for Candidate {
    fn response(&self) -> f32 {
        self.extremum.response
    }
    fn frame_xy(&self) -> (f32, f32) {
        (self.frame_x, self.frame_y)
    }
}

/// SIFT feature extractor; owns its scale space and scratch, so one per compute thread.
#[derive(Debug)]
pub struct SiftExtractor {
    options: SiftOptions,
    params: DetectParams,
    pyramid: Pyramid,
    candidates: Vec<Candidate>,
    jobs: Vec<(usize, usize, usize)>,
    select: SelectScratch,
    order: Vec<usize>,
    scan_descriptors: Vec<f32>,
}

impl SiftExtractor {
    pub fn new(options: SiftOptions) -> Result<Self, PipelineError> {
        let bad = |what: &str| PipelineError::Extraction(format!("invalid SIFT options: {what}"));
        if options.layers == 0 {
            return Err(bad("layers must be at least 1"));
        }
        let sigma_ok = options.sigma > 0.5 && options.sigma.is_finite();
        if !sigma_ok {
            return Err(bad("sigma must exceed the assumed input blur of 0.5"));
        }
        let thresholds_ok = options.contrast_threshold >= 0.0 && options.edge_threshold >= 1.0;
        if !thresholds_ok {
            return Err(bad("contrast threshold must be ≥ 0 and edge threshold ≥ 1"));
        }
        let params = DetectParams {
            layers: options.layers,
            contrast_threshold: options.contrast_threshold,
            edge_threshold: options.edge_threshold,
            sigma: options.sigma,
        };
        Ok(Self {
            pyramid: Pyramid::new(options.sigma, options.layers, options.upsample),
            options,
            params,
            candidates: Vec::new(),
            jobs: Vec::new(),
            select: SelectScratch::default(),
            order: Vec::new(),
            scan_descriptors: Vec::new(),
        })
    }

    pub fn options(&self) -> &SiftOptions {
        &self.options
    }

    /// Extrema of every octave and layer, refined and oriented, into `self.candidates`.
    fn detect(&mut self) {
        let pyramid = &self.pyramid;
        self.jobs.clear();
        for o in 0..pyramid.num_octaves {
            let h = pyramid.octaves[o].height();
            for layer in 1..=pyramid.layers {
                for y in (0..h).step_by(DETECT_ROWS_PER_TASK) {
                    self.jobs.push((o, layer, y));
                }
            }
        }
        let params = &self.params;
        let found = self
            .jobs
            .par_iter()
            .fold(Vec::new, |mut acc: Vec<Candidate>, &(o, layer, y)| {
                let octave = &pyramid.octaves[o];
                let (scale, offset) = (pyramid.frame_scale(o), pyramid.frame_offset());
                let mut angles = [0f32; orientation::MAX_PEAKS];
                let rows = y..y + DETECT_ROWS_PER_TASK;
                detect::scan_rows(octave, params, layer, rows, |e| {
                    let n = orientation::orientations(
                        &octave.magnitude[e.layer - 1],
                        &octave.orientation[e.layer - 1],
                        e.col,
                        e.row,
                        e.sigma,
                        &mut angles,
                    );
                    acc.extend(angles[..n].iter().map(|&angle| Candidate {
                        octave: o,
                        extremum: e,
                        angle,
                        frame_x: e.x * scale + offset,
                        frame_y: e.y * scale + offset,
                    }));
                });
                acc
            })
            .reduce(Vec::new, |mut a, mut b| {
                a.append(&mut b);
                a
            });
        self.candidates.clear();
        self.candidates.extend(found);
        // Plateaus pass the non-strict extremum test at several pixels that refine to the same
        // point; keep one (OpenCV `removeDuplicatedSorted`). Sorting also fixes the order.
        self.candidates.sort_unstable_by(|a, b| {
            (a.octave, a.extremum.layer, a.extremum.row, a.extremum.col)
                .cmp(&(b.octave, b.extremum.layer, b.extremum.row, b.extremum.col))
                .then(a.extremum.x.total_cmp(&b.extremum.x))
                .then(a.extremum.y.total_cmp(&b.extremum.y))
                .then(a.angle.total_cmp(&b.angle))
        });
        self.candidates.dedup();
    }
}

impl FeatureExtractor for SiftExtractor {
    fn name(&self) -> &'static str {
        "sift"
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features, PipelineError> {
        check_frame_size(image, "frame")?;
        self.pyramid.build(image);
        self.detect();
        let frame = image.dimensions();
        select::select(
            &mut self.candidates,
            self.options.max_keypoints,
            frame,
            self.options.spread_cell_px,
            &mut self.select,
        );
        // Descriptors are computed in scan order (octave, layer, row) so that neighbouring
        // windows share cached rows of the gradient maps, then scattered to the output order.
        let n = self.candidates.len();
        let candidates = &self.candidates;
        self.order.clear();
        self.order.extend(0..n);
        self.order.sort_unstable_by_key(|&i| {
            let e = &candidates[i].extremum;
            (candidates[i].octave, e.layer, e.row, e.col)
        });
        self.scan_descriptors.clear();
        self.scan_descriptors.resize(n * DESCRIPTOR_DIM, 0.0);
        let (pyramid, root_sift) = (&self.pyramid, self.options.root_sift);
        self.scan_descriptors
            .par_chunks_mut(DESCRIPTOR_DIM)
            .zip(self.order.par_iter())
            .with_min_len(16)
            .for_each(|(out, &i)| {
                let c = &candidates[i];
                let octave = &pyramid.octaves[c.octave];
                let e = &c.extremum;
                descriptor::describe(
                    &octave.magnitude[e.layer - 1],
                    &octave.orientation[e.layer - 1],
                    descriptor::Patch {
                        x: e.x,
                        y: e.y,
                        sigma: e.sigma,
                        angle: c.angle,
                    },
                    root_sift,
                    out,
                );
            });
        let mut descriptors = vec![0f32; n * DESCRIPTOR_DIM];
        for (scanned, &i) in self
            .scan_descriptors
            .chunks_exact(DESCRIPTOR_DIM)
            .zip(&self.order)
        {
            descriptors[i * DESCRIPTOR_DIM..(i + 1) * DESCRIPTOR_DIM].copy_from_slice(scanned);
        }
        let keypoints = self
            .candidates
            .iter()
            .map(|c| Keypoint {
                x: c.frame_x,
                y: c.frame_y,
                score: c.extremum.response,
                scale: c.extremum.sigma * self.pyramid.frame_scale(c.octave),
                // Image convention (y down), radians: OpenCV's `KeyPoint::angle` in radians.
                angle: ((1.0 - c.angle) % 1.0) * std::f32::consts::TAU,
            })
            .collect();
        Ok(Features {
            width: frame.0,
            height: frame.1,
            keypoints,
            descriptor_dim: DESCRIPTOR_DIM,
            descriptors,
            prior_map: None,
            patches: None,
        })
    }
}

#[cfg(test)]
mod tests;
