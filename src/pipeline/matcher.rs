//! The learned matcher (paper III-B) at inference: builds the network's inputs from two frames'
//! features and an optional motion prior, runs `models/matcher.onnx` (attention layers and the
//! score matrix), then Sinkhorn with the dustbin and mutual + threshold extraction here in Rust.
//!
//! Inputs per frame (as `training/matcher/train.py` builds them): keypoints normalised by K,
//! detector scores divided by the frame's maximum, the 128-D descriptors, and each keypoint's
//! epipolar line in the *other* frame under the prior — `E x̂_a` for A's keypoints and
//! `Eᵀ x̂_b` for B's, `E = [t]ₓ R`, in K-normalised coordinates scaled to unit length — or zero
//! lines without a prior (the network then adds exactly nothing: paper ablation 1).
//!
//! Pruning (LightGlue's idea, with a fixed key): the attention costs N x M per block, and at ~1024
//! SIFT keypoints per frame most have no partner, so the network attends over only the
//! [`ATTENDED_KEYPOINTS`] keypoints of each frame whose best descriptor dot product with the
//! other frame is highest; the rest stay unmatched. K was chosen on the held-out validation
//! pairs of the matcher's training (`training/matcher/prune_eval.py`, see models/matcher.md):
//! at 512 recall is 0.333 / 0.379 (no prior / prior) against 0.320 / 0.369 with all 1024 (the
//! network was trained on 320 per frame), epipolar precision 0.801 / 0.824 against 0.790 / 0.829.
//!
//! Why Sinkhorn runs here: ONNX Runtime's decomposed logsumexp cost ~48 ms per iteration at
//! 1024 x 1024 keypoints on the loaded 2-core machine; matrix scaling on `exp(scores)` is two
//! mat-vecs per iteration. Rows are shifted by their maximum before `exp` (Sinkhorn's plan is
//! invariant to diagonal scaling), and every row and column holds a dustbin entry of 1 after
//! the shift, so no sum underflows to zero.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2, Vector3};

use super::features::Features;
use super::matching::{best_similarities, Match};
use super::onnx::{model_path, OnnxModel, OutputTensor};
use super::PipelineError;
use crate::geometry::{Intrinsics, RelativePose};

/// Overrides the committed model (tests and experiments).
pub const MODEL_ENV: &str = "DASHPOSE_MATCHER_MODEL";
/// The committed model, relative to the repository root.
pub const MODEL_RELATIVE: &str = "models/matcher.onnx";
/// Sinkhorn iterations; must equal `SINKHORN_ITERS` of `training/matcher/model.py`.
pub const SINKHORN_ITERS: usize = 10;
/// A match needs this assignment probability (SuperGlue's default).
pub const MATCH_THRESHOLD: f32 = 0.2;
/// Keypoints per frame the matcher was trained and sized for (the pipeline extracts this many
/// when the learned matcher runs).
pub const MATCHER_KEYPOINTS: usize = 1024;
/// Keypoints per frame the attention runs over (see the module note on pruning).
pub const ATTENDED_KEYPOINTS: usize = 512;
/// Descriptor width the network takes (SIFT and the learned extractor both give 128).
pub const DESCRIPTOR_DIM: usize = 128;
/// Fewest keypoints per frame worth running the network on.
const MIN_KEYPOINTS: usize = 2;

/// The model this process uses: `$DASHPOSE_MATCHER_MODEL`, else the committed file.
pub fn default_model_path() -> PathBuf {
    model_path(MODEL_ENV, MODEL_RELATIVE)
}

/// One frame's network inputs for its attended keypoints, reused across pairs.
#[derive(Default)]
struct FrameInputs {
    /// Indices of the attended keypoints in the frame, ascending.
    keep: Vec<u32>,
    kpts: Vec<f32>,
    scores: Vec<f32>,
    desc: Vec<f32>,
    lines: Vec<f32>,
}

impl FrameInputs {
    /// Keeps, of the frame's `n` keypoints, the `limit` with the highest `best` (all when there
    /// are no more; `best` is then not read), in their original order.
    fn choose(&mut self, n: usize, best: &[f32], limit: usize) {
        self.keep.clear();
        self.keep.extend(0..n as u32);
        if n > limit {
            assert_eq!(best.len(), n, "one best dot product per keypoint");
            let higher = |x: &u32, y: &u32| best[*y as usize].total_cmp(&best[*x as usize]);
            self.keep.select_nth_unstable_by(limit, higher);
            self.keep.truncate(limit);
            self.keep.sort_unstable();
        }
    }

    fn len(&self) -> usize {
        self.keep.len()
    }

    /// Inputs of the kept keypoints. Scores are divided by the whole frame's maximum, as in
    /// training. `lines_through`: the matrix taking this frame's normalised keypoints to lines
    /// in the other frame (`E` for A, `Eᵀ` for B); `None` = no prior.
    fn fill(&mut self, f: &Features, k: &Intrinsics, lines_through: Option<&Matrix3<f64>>) {
        let max_score = f
            .keypoints
            .iter()
            .map(|p| p.score)
            .fold(0.0f32, f32::max)
            .max(1e-12);
        self.kpts.clear();
        self.scores.clear();
        self.desc.clear();
        self.lines.clear();
        for &i in &self.keep {
            let p = &f.keypoints[i as usize];
            let x = k.normalized_from_pixel(&Point2::new(p.x as f64, p.y as f64));
            self.kpts.extend([x.x as f32, x.y as f32]);
            self.scores.push(p.score / max_score);
            self.desc.extend_from_slice(f.descriptor(i as usize));
            let line = lines_through.map_or(Vector3::zeros(), |m| unit_or_zero(m * x));
            self.lines
                .extend([line.x as f32, line.y as f32, line.z as f32]);
        }
    }
}

fn unit_or_zero(v: Vector3<f64>) -> Vector3<f64> {
    let n = v.norm();
    match n > 1e-12 {
        true => v / n,
        false => Vector3::zeros(),
    }
}

/// Sinkhorn buffers, reused across pairs (nothing is allocated once they have grown).
#[derive(Default)]
struct Sinkhorn {
    /// `exp(coupling - row max)`, (n+1) x (m+1) row-major, dustbin last.
    k: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    col_sums: Vec<f32>,
    best_in_row: Vec<(u32, f32)>,
    best_in_col: Vec<(u32, f32)>,
}

impl Sinkhorn {
    /// Runs `iters` iterations on the `n x m` score matrix plus dustbin; afterwards
    /// [`Sinkhorn::probability`] gives SuperGlue's `exp(log_assignment)`.
    fn solve(&mut self, scores: &[f32], n: usize, m: usize, dustbin: f32, iters: usize) {
        let (rows, cols) = (n + 1, m + 1);
        self.k.clear();
        self.k.resize(rows * cols, 0.0);
        for i in 0..rows {
            let row = &mut self.k[i * cols..(i + 1) * cols];
            match i < n {
                true => {
                    row[..m].copy_from_slice(&scores[i * m..(i + 1) * m]);
                    row[m] = dustbin;
                }
                false => row.fill(dustbin),
            }
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            row.iter_mut().for_each(|v| *v = (*v - max).exp());
        }
        // Marginals of SuperGlue's log_mu / log_nu, times (n + m) (the common factor cancels).
        let mu = |i: usize| if i < n { 1.0 } else { m as f32 };
        let nu = |j: usize| if j < m { 1.0 } else { n as f32 };
        self.a.clear();
        self.a.resize(rows, 1.0);
        self.b.clear();
        self.b.resize(cols, 1.0);
        self.col_sums.clear();
        self.col_sums.resize(cols, 0.0);
        for _ in 0..iters {
            for i in 0..rows {
                let row = &self.k[i * cols..(i + 1) * cols];
                self.a[i] = mu(i) / dot(row, &self.b);
            }
            self.col_sums.fill(0.0);
            for i in 0..rows {
                let (row, ai) = (&self.k[i * cols..(i + 1) * cols], self.a[i]);
                self.col_sums
                    .iter_mut()
                    .zip(row)
                    .for_each(|(c, k)| *c += k * ai);
            }
            for j in 0..cols {
                self.b[j] = nu(j) / self.col_sums[j];
            }
        }
    }

    /// Assignment probability of (i, j); rows of keypoints sum to ~1 with their dustbin.
    fn probability(&self, i: usize, j: usize, cols: usize) -> f32 {
        self.k[i * cols + j] * self.a[i] * self.b[j]
    }

    /// Mutual best pairs (dustbin excluded) above `threshold`, with their probabilities; one
    /// pass keeps every row's and every column's best.
    fn extract(&mut self, n: usize, m: usize, threshold: f32, out: &mut Vec<(u32, u32, f32)>) {
        let cols = m + 1;
        out.clear();
        self.best_in_col.clear();
        self.best_in_col.resize(m, (0, f32::NEG_INFINITY));
        self.best_in_row.clear();
        for i in 0..n {
            let mut best = (0u32, f32::NEG_INFINITY);
            for j in 0..m {
                let p = self.probability(i, j, cols);
                if p > best.1 {
                    best = (j as u32, p);
                }
                if p > self.best_in_col[j].1 {
                    self.best_in_col[j] = (i as u32, p);
                }
            }
            self.best_in_row.push(best);
        }
        for (i, &(j, p)) in self.best_in_row.iter().enumerate() {
            if p > threshold && self.best_in_col[j as usize].0 == i as u32 {
                out.push((i as u32, j, p));
            }
        }
    }
}

/// The learned matcher; owns its ONNX session (one per compute thread).
pub struct LearnedMatcher {
    model: OnnxModel,
    attended: usize,
    a: FrameInputs,
    b: FrameInputs,
    /// Pruning scratch: similarity block and each keypoint's best dot product.
    sims: Vec<f32>,
    best_a: Vec<f32>,
    best_b: Vec<f32>,
    outputs: [OutputTensor; 2],
    sinkhorn: Sinkhorn,
    found: Vec<(u32, u32, f32)>,
}

impl LearnedMatcher {
    /// Opens the default model ([`default_model_path`]).
    pub fn new() -> Result<Self, PipelineError> {
        Self::from_model(&default_model_path())
    }

    pub fn from_model(path: &Path) -> Result<Self, PipelineError> {
        Ok(Self {
            model: OnnxModel::open(path)?,
            attended: ATTENDED_KEYPOINTS,
            a: FrameInputs::default(),
            b: FrameInputs::default(),
            sims: Vec::new(),
            best_a: Vec::new(),
            best_b: Vec::new(),
            outputs: Default::default(),
            sinkhorn: Sinkhorn::default(),
            found: Vec::new(),
        })
    }

    /// Attend over at most `k` keypoints per frame instead of [`ATTENDED_KEYPOINTS`]
    /// (`usize::MAX`: all of them, the network unpruned; the benches compare both).
    pub fn with_attended(mut self, k: usize) -> Self {
        self.attended = k.max(MIN_KEYPOINTS);
        self
    }

    /// Matches of A against B, best assignment probability in `confidence`; `prior` (`T_b_a`)
    /// switches the epipolar encoding on.
    pub fn match_pair(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
        prior: Option<&RelativePose>,
    ) -> Result<Vec<Match>, PipelineError> {
        for f in [a, b] {
            if !f.is_empty() && f.descriptor_dim != DESCRIPTOR_DIM {
                return Err(PipelineError::Extraction(format!(
                    "the matcher takes {DESCRIPTOR_DIM}-D descriptors, these are {}-D",
                    f.descriptor_dim
                )));
            }
        }
        let (n, m) = (a.len(), b.len());
        if n < MIN_KEYPOINTS || m < MIN_KEYPOINTS {
            return Ok(Vec::new());
        }
        // The dot products are only needed when a frame has more keypoints than are attended.
        if n > self.attended || m > self.attended {
            best_similarities(a, b, &mut self.sims, &mut self.best_a, &mut self.best_b);
        }
        self.a.choose(n, &self.best_a, self.attended);
        self.b.choose(m, &self.best_b, self.attended);
        let e = prior.map(|p| p.essential());
        self.a.fill(a, k_a, e.as_ref());
        self.b.fill(b, k_b, e.map(|e| e.transpose()).as_ref());
        let (n, m) = (self.a.len(), self.b.len());
        let (sa, sb) = ([1, n, 2], [1, m, 2]);
        let inputs: [(&[usize], &[f32]); 8] = [
            (&sa, &self.a.kpts),
            (&[1, n], &self.a.scores),
            (&[1, n, DESCRIPTOR_DIM], &self.a.desc),
            (&[1, n, 3], &self.a.lines),
            (&sb, &self.b.kpts),
            (&[1, m], &self.b.scores),
            (&[1, m, DESCRIPTOR_DIM], &self.b.desc),
            (&[1, m, 3], &self.b.lines),
        ];
        self.model
            .run_inputs(&inputs, &["scores", "dustbin"], &mut self.outputs)?;
        let [scores, dustbin] = &self.outputs;
        if scores.data.len() != n * m || dustbin.data.len() != 1 {
            return Err(PipelineError::Extraction(format!(
                "matcher model returned scores {:?} and dustbin {:?} for {n} x {m} keypoints",
                scores.shape, dustbin.shape
            )));
        }
        self.sinkhorn
            .solve(&scores.data, n, m, dustbin.data[0], SINKHORN_ITERS);
        self.sinkhorn
            .extract(n, m, MATCH_THRESHOLD, &mut self.found);
        Ok(self
            .found
            .iter()
            .map(|&(i, j, p)| {
                let (i, j) = (self.a.keep[i as usize], self.b.keep[j as usize]);
                Match {
                    a: i,
                    b: j,
                    distance: descriptor_distance(
                        a.descriptor(i as usize),
                        b.descriptor(j as usize),
                    ),
                    confidence: p.min(1.0),
                }
            })
            .collect())
    }
}

/// Lanes of [`dot`]'s independent partial sums.
const DOT_LANES: usize = 8;

/// `Σ xᵢ yᵢ` in [`DOT_LANES`] partial sums: a plain iterator sum is one serial chain of float
/// additions (the compiler may not reorder them), which made the Sinkhorn row pass its slowest
/// part; independent lanes let it vectorise.
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut lanes = [0.0f32; DOT_LANES];
    let (xc, yc) = (x.chunks_exact(DOT_LANES), y.chunks_exact(DOT_LANES));
    let tail: f32 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(p, q)| p * q)
        .sum();
    for (xs, ys) in xc.zip(yc) {
        for ((l, p), q) in lanes.iter_mut().zip(xs).zip(ys) {
            *l += p * q;
        }
    }
    lanes.iter().sum::<f32>() + tail
}

fn descriptor_distance(x: &[f32], y: &[f32]) -> f32 {
    x.iter()
        .zip(y)
        .map(|(p, q)| (p - q) * (p - q))
        .sum::<f32>()
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// SuperGlue's log-space Sinkhorn, written out plainly (the training code's formula).
    fn log_sinkhorn(scores: &[f32], n: usize, m: usize, alpha: f32, iters: usize) -> Vec<f64> {
        let (rows, cols) = (n + 1, m + 1);
        let z = |i: usize, j: usize| -> f64 {
            match (i < n, j < m) {
                (true, true) => scores[i * m + j] as f64,
                _ => alpha as f64,
            }
        };
        let norm = -((n + m) as f64).ln();
        let log_mu = |i: usize| if i < n { norm } else { (m as f64).ln() + norm };
        let log_nu = |j: usize| if j < m { norm } else { (n as f64).ln() + norm };
        let lse = |v: &mut dyn Iterator<Item = f64>| {
            let xs: Vec<f64> = v.collect();
            let mx = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            mx + xs.iter().map(|x| (x - mx).exp()).sum::<f64>().ln()
        };
        let (mut u, mut v) = (vec![0.0; rows], vec![0.0; cols]);
        for _ in 0..iters {
            for (i, ui) in u.iter_mut().enumerate() {
                *ui = log_mu(i) - lse(&mut (0..cols).map(|j| z(i, j) + v[j]));
            }
            for (j, vj) in v.iter_mut().enumerate() {
                *vj = log_nu(j) - lse(&mut (0..rows).map(|i| z(i, j) + u[i]));
            }
        }
        (0..rows * cols)
            .map(|k| {
                let (i, j) = (k / cols, k % cols);
                (z(i, j) + u[i] + v[j] - norm).exp()
            })
            .collect()
    }

    #[test]
    fn lane_dot_equals_the_plain_sum_at_every_length() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for len in [0, 1, 7, 8, 9, 17, 1025] {
            let x: Vec<f32> = (0..len).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let y: Vec<f32> = (0..len).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let plain: f64 = x.iter().zip(&y).map(|(p, q)| (p * q) as f64).sum();
            // Only the order of f32 additions differs: a few ulps of the sum's magnitude.
            assert!((dot(&x, &y) as f64 - plain).abs() < 1e-4, "len {len}");
        }
    }

    #[test]
    fn matrix_scaling_equals_the_log_space_formula() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (n, m) = (17, 23);
        // Scores spanning ±40: the row shift must keep exp() from underflowing whole rows.
        let scores: Vec<f32> = (0..n * m).map(|_| rng.gen_range(-40.0..40.0)).collect();
        let want = log_sinkhorn(&scores, n, m, 1.5, SINKHORN_ITERS);
        let mut s = Sinkhorn::default();
        s.solve(&scores, n, m, 1.5, SINKHORN_ITERS);
        for (k, w) in want.iter().enumerate() {
            let got = s.probability(k / (m + 1), k % (m + 1), m + 1) as f64;
            // f32 against f64: probabilities agree to 1e-4 absolute.
            assert!((got - w).abs() < 1e-4, "entry {k}: {got} vs {w}");
        }
    }

    #[test]
    fn extraction_keeps_mutual_pairs_above_the_threshold() {
        // A clear diagonal for the first 3 rows, row 3 ambiguous between two columns.
        let (n, m) = (4, 4);
        let mut scores = vec![-5.0f32; n * m];
        for i in 0..3 {
            scores[i * m + i] = 8.0;
        }
        scores[3 * m + 3] = 0.0;
        scores[3 * m + 2] = 0.0;
        let mut s = Sinkhorn::default();
        s.solve(&scores, n, m, 1.0, SINKHORN_ITERS);
        let mut out = Vec::new();
        s.extract(n, m, MATCH_THRESHOLD, &mut out);
        let pairs: Vec<(u32, u32)> = out.iter().map(|&(i, j, _)| (i, j)).collect();
        assert_eq!(pairs, vec![(0, 0), (1, 1), (2, 2)]);
        assert!(out.iter().all(|&(_, _, p)| p > 0.5 && p <= 1.0 + 1e-4));
    }

    #[test]
    fn pruning_keeps_the_most_similar_in_their_order() {
        let mut f = FrameInputs::default();
        f.choose(5, &[0.1, 0.9, 0.5, 0.7, 0.2], 3);
        assert_eq!(f.keep, vec![1, 2, 3]);
        f.choose(2, &[], 3);
        assert_eq!(f.keep, vec![0, 1], "fewer than the limit: all kept");
    }

    #[test]
    fn unit_lines_and_zero_without_prior() {
        let l = unit_or_zero(Vector3::new(3.0, 4.0, 0.0));
        assert!((l.norm() - 1.0).abs() < 1e-12);
        assert_eq!(unit_or_zero(Vector3::zeros()), Vector3::zeros());
    }
}
