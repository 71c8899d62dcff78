//! Classical descriptor matching: mutual nearest neighbours with Lowe's ratio test, on L2-normalised
//! descriptors (SIFT/RootSIFT and the learned extractor both emit unit vectors, so the squared
//! distance is `2 - 2·dot` and the whole similarity search is one matrix product).
//!
//! ```text
//! A (n_a x d) ─┐  blocks of rows   ┌─► best, second best per row of A (ratio test)
//!              ├─► S = A·Bᵀ (sgemm)┤
//! B (n_b x d) ─┘                   └─► best row of A per column of B (mutual check)
//! ```
//!
//! Guided re-matching ([`match_guided`]) runs the same search with a gate: only keypoints of B
//! within a band around the epipolar line of the motion prior compete, so the ratio test is
//! taken among plausible partners and repeated structure elsewhere in the frame no longer makes
//! a good match ambiguous. The band adapts to the prior ([`adaptive_band_px`]): a few times the
//! median line distance of the unguided matches, so a wrong prior widens the band until the
//! search is nearly unguided instead of discarding the true matches.

use nalgebra::Matrix3;

use super::features::Features;

/// Lowe's ratio on distances (not squared): accept when d1 < ratio · d2. 0.8 as in Lowe (2004)
/// and the shared peer script.
pub const DEFAULT_RATIO: f32 = 0.8;

/// Rows of A multiplied at once: bounds the similarity scratch to `BLOCK_ROWS x n_b` floats.
const BLOCK_ROWS: usize = 256;
/// Band half-width per median epipolar distance of the unguided matches.
pub const BAND_PER_MEDIAN: f64 = 3.0;
/// Narrowest band, pixels: below this keypoint noise and the 1/8-resolution prior would cut true
/// matches.
pub const MIN_BAND_PX: f64 = 4.0;
/// Widest band, pixels: beyond it the gate no longer removes competitors.
pub const MAX_BAND_PX: f64 = 60.0;

/// A putative correspondence: keypoint `a` of frame A with keypoint `b` of frame B.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Match {
    pub a: u32,
    pub b: u32,
    /// Descriptor distance (L2, unit descriptors → in [0, 2]).
    pub distance: f32,
    /// The matcher's belief in the match, in [0, 1]: the learned matcher's assignment
    /// probability; for nearest-neighbour matching the descriptor cosine `1 - distance²/2`.
    #[serde(default)]
    pub confidence: f32,
}

/// Options of [`match_mutual_nearest`].
#[derive(Debug, Clone, Copy)]
pub struct MatchOptions {
    /// Ratio test threshold; 1.0 disables it.
    pub ratio: f32,
    /// Keep only matches that are also B's nearest neighbour in A.
    pub mutual: bool,
    /// Re-match inside the motion prior's epipolar band when a prior exists ([`match_guided`]).
    pub guided: bool,
    /// Re-localise each match in B by normalised cross-correlation when both frames carry
    /// keypoint patches (`refine.rs`; the learned extractor cuts them).
    pub refine: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            ratio: DEFAULT_RATIO,
            mutual: true,
            guided: false,
            refine: true,
        }
    }
}

/// Which (A, B) keypoint pairs may match; monomorphised, so the open gate costs nothing.
trait Gate {
    fn allows(&self, i: usize, j: usize) -> bool;
}

struct Open;

impl Gate for Open {
    #[inline(always)]
    fn allows(&self, _: usize, _: usize) -> bool {
        true
    }
}

/// Keypoint j of B lies within `band_px` of the epipolar line of keypoint i of A.
struct EpipolarBand {
    /// `F x_a` per keypoint of A, scaled so that `l0² + l1² = 1` (distance in pixels).
    lines: Vec<[f32; 3]>,
    points_b: Vec<[f32; 2]>,
    band_px: f32,
}

impl EpipolarBand {
    fn new(a: &Features, b: &Features, f: &Matrix3<f64>, band_px: f64) -> Self {
        let lines = a
            .keypoints
            .iter()
            .map(|k| epipolar_line(f, k.x as f64, k.y as f64))
            .collect();
        let points_b = b.keypoints.iter().map(|k| [k.x, k.y]).collect();
        Self {
            lines,
            points_b,
            band_px: band_px as f32,
        }
    }
}

impl Gate for EpipolarBand {
    #[inline(always)]
    fn allows(&self, i: usize, j: usize) -> bool {
        let (l, p) = (self.lines[i], self.points_b[j]);
        (l[0] * p[0] + l[1] * p[1] + l[2]).abs() <= self.band_px
    }
}

/// The epipolar line `F [x, y, 1]` in B, normalised to pixel distances (zero line if degenerate).
fn epipolar_line(f: &Matrix3<f64>, x: f64, y: f64) -> [f32; 3] {
    let l = f * nalgebra::Vector3::new(x, y, 1.0);
    let n = (l.x * l.x + l.y * l.y).sqrt();
    if n < 1e-12 {
        return [0.0, 0.0, f32::INFINITY];
    }
    [(l.x / n) as f32, (l.y / n) as f32, (l.z / n) as f32]
}

/// Mutual nearest neighbours + ratio test. Descriptor dimensions must agree (else no matches).
pub fn match_mutual_nearest(a: &Features, b: &Features, options: &MatchOptions) -> Vec<Match> {
    match_gated(a, b, options, &Open)
}

/// Mutual nearest neighbours + ratio test among the keypoints of B within `band_px` of each
/// A keypoint's epipolar line under the pixel fundamental matrix `f` (`x_b^T F x_a = 0`).
pub fn match_guided(
    a: &Features,
    b: &Features,
    f: &Matrix3<f64>,
    band_px: f64,
    options: &MatchOptions,
) -> Vec<Match> {
    match_gated(a, b, options, &EpipolarBand::new(a, b, f, band_px))
}

/// The band for [`match_guided`]: [`BAND_PER_MEDIAN`] times the median distance of `matches`'
/// B keypoints to their epipolar lines under `f`, clamped to [`MIN_BAND_PX`, `MAX_BAND_PX`].
pub fn adaptive_band_px(a: &Features, b: &Features, matches: &[Match], f: &Matrix3<f64>) -> f64 {
    let mut distances: Vec<f64> = matches
        .iter()
        .map(|m| {
            let (ka, kb) = (&a.keypoints[m.a as usize], &b.keypoints[m.b as usize]);
            let l = epipolar_line(f, ka.x as f64, ka.y as f64);
            (l[0] as f64 * kb.x as f64 + l[1] as f64 * kb.y as f64 + l[2] as f64).abs()
        })
        .filter(|d| d.is_finite())
        .collect();
    if distances.is_empty() {
        return MAX_BAND_PX;
    }
    let mid = distances.len() / 2;
    let (_, median, _) = distances.select_nth_unstable_by(mid, f64::total_cmp);
    (BAND_PER_MEDIAN * *median).clamp(MIN_BAND_PX, MAX_BAND_PX)
}

fn match_gated<G: Gate>(
    a: &Features,
    b: &Features,
    options: &MatchOptions,
    gate: &G,
) -> Vec<Match> {
    let (n_a, n_b, d) = (a.len(), b.len(), a.descriptor_dim);
    if n_a == 0 || n_b < 2 || d == 0 || d != b.descriptor_dim {
        return Vec::new();
    }
    let mut best_b = vec![(u32::MAX, f32::NEG_INFINITY, f32::NEG_INFINITY); n_a];
    let mut best_a_for_b = vec![(u32::MAX, f32::NEG_INFINITY); n_b];
    for_each_similarity_row(a, b, &mut Vec::new(), |i, row| {
        let (mut i1, mut s1, mut s2) = (0usize, f32::NEG_INFINITY, f32::NEG_INFINITY);
        for (j, &s) in row.iter().enumerate() {
            if !gate.allows(i, j) {
                continue;
            }
            if s > s1 {
                s2 = s1;
                s1 = s;
                i1 = j;
            } else if s > s2 {
                s2 = s;
            }
            let col = &mut best_a_for_b[j];
            if s > col.1 {
                *col = (i as u32, s);
            }
        }
        best_b[i] = (i1 as u32, s1, s2);
    });
    let distance = |s: f32| (2.0 - 2.0 * s).max(0.0).sqrt();
    best_b
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, s1, s2))| {
            if j == u32::MAX || s1 == f32::NEG_INFINITY {
                return None; // every B keypoint was gated out
            }
            let (d1, d2) = (distance(s1), distance(s2));
            let passes_ratio = d1 < options.ratio * d2 || options.ratio >= 1.0;
            let mutual = !options.mutual || best_a_for_b[j as usize].0 == i as u32;
            (passes_ratio && mutual).then_some(Match {
                a: i as u32,
                b: j,
                distance: d1,
                confidence: s1.clamp(0.0, 1.0),
            })
        })
        .collect()
}

/// Each keypoint's highest descriptor dot product with any keypoint of the other frame:
/// `best_a[i] = maxⱼ aᵢ·bⱼ`, `best_b[j] = maxᵢ aᵢ·bⱼ` (the learned matcher's pruning key). The
/// buffers are reused: `sims` is scratch of at most `BLOCK_ROWS x n_b` floats. Descriptor
/// dimensions must agree (else both outputs are left empty).
pub fn best_similarities(
    a: &Features,
    b: &Features,
    sims: &mut Vec<f32>,
    best_a: &mut Vec<f32>,
    best_b: &mut Vec<f32>,
) {
    let (n_a, n_b, d) = (a.len(), b.len(), a.descriptor_dim);
    best_a.clear();
    best_b.clear();
    if n_a == 0 || n_b == 0 || d == 0 || d != b.descriptor_dim {
        return;
    }
    best_a.resize(n_a, f32::NEG_INFINITY);
    best_b.resize(n_b, f32::NEG_INFINITY);
    for_each_similarity_row(a, b, sims, |i, row| {
        best_a[i] = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        best_b.iter_mut().zip(row).for_each(|(c, &s)| *c = c.max(s));
    });
}

/// Calls `visit(i, row)` for every keypoint i of A, in order, with `row` = its descriptor dot
/// products with every keypoint of B; the products are computed [`BLOCK_ROWS`] rows of A at a
/// time into `sims` (grown once, reused). The caller checks that both frames have keypoints
/// and the same descriptor dimension.
fn for_each_similarity_row(
    a: &Features,
    b: &Features,
    sims: &mut Vec<f32>,
    mut visit: impl FnMut(usize, &[f32]),
) {
    let (n_a, n_b, d) = (a.len(), b.len(), a.descriptor_dim);
    sims.resize(BLOCK_ROWS.min(n_a) * n_b, 0.0);
    for start in (0..n_a).step_by(BLOCK_ROWS) {
        let rows = BLOCK_ROWS.min(n_a - start);
        let block = &a.descriptors[start * d..(start + rows) * d];
        similarity_block(block, rows, &b.descriptors, n_b, d, &mut sims[..rows * n_b]);
        for (r, row) in sims[..rows * n_b].chunks_exact(n_b).enumerate() {
            visit(start + r, row);
        }
    }
}

/// `out (rows x n_b) = block (rows x d) · b (n_b x d)ᵀ`, all row-major.
fn similarity_block(block: &[f32], rows: usize, b: &[f32], n_b: usize, d: usize, out: &mut [f32]) {
    assert!(block.len() == rows * d && b.len() == n_b * d && out.len() == rows * n_b);
    // SAFETY: sgemm reads `rows*d` floats of `block` with strides (d, 1), `d*n_b` floats of `b`
    // viewed as its transpose with strides (1, d), and writes `rows*n_b` floats of `out` with
    // strides (n_b, 1); the assert above proves every buffer holds exactly that many elements.
    unsafe {
        matrixmultiply::sgemm(
            rows,
            d,
            n_b,
            1.0,
            block.as_ptr(),
            d as isize,
            1,
            b.as_ptr(),
            1,
            d as isize,
            0.0,
            out.as_mut_ptr(),
            n_b as isize,
            1,
        );
    }
}

/// Test matches pairing keypoint i of A with keypoint i of B, i < n, at distance 0.
#[cfg(test)]
pub(crate) fn identity_matches(n: u32) -> Vec<Match> {
    (0..n)
        .map(|i| Match {
            a: i,
            b: i,
            distance: 0.0,
            confidence: 1.0,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::features::Keypoint;

    fn features(descs: &[[f32; 2]]) -> Features {
        Features {
            width: 10,
            height: 10,
            keypoints: descs
                .iter()
                .map(|_| Keypoint {
                    x: 0.0,
                    y: 0.0,
                    score: 1.0,
                    scale: 0.0,
                    angle: 0.0,
                })
                .collect(),
            descriptor_dim: 2,
            descriptors: descs.iter().flatten().copied().collect(),
            prior_map: None,
            patches: None,
        }
    }

    fn unit(deg: f32) -> [f32; 2] {
        [deg.to_radians().cos(), deg.to_radians().sin()]
    }

    #[test]
    fn best_similarities_are_the_row_and_column_maxima() {
        let a = features(&[unit(0.0), unit(90.0), unit(45.0)]);
        let b = features(&[unit(10.0), unit(180.0)]);
        let (mut sims, mut best_a, mut best_b) = (Vec::new(), Vec::new(), Vec::new());
        best_similarities(&a, &b, &mut sims, &mut best_a, &mut best_b);
        let cos = |deg: f32| deg.to_radians().cos();
        let want_a = [cos(10.0), cos(80.0), cos(35.0)];
        let want_b = [cos(10.0), cos(90.0)];
        for (got, want) in best_a.iter().zip(want_a).chain(best_b.iter().zip(want_b)) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!((best_a.len(), best_b.len()), (3, 2));
    }

    #[test]
    fn finds_the_mutual_nearest_with_distinct_descriptors() {
        let a = features(&[unit(0.0), unit(90.0), unit(180.0)]);
        let b = features(&[unit(182.0), unit(1.0), unit(88.0)]);
        let m = match_mutual_nearest(&a, &b, &MatchOptions::default());
        let pairs: Vec<(u32, u32)> = m.iter().map(|m| (m.a, m.b)).collect();
        assert_eq!(pairs, vec![(0, 1), (1, 2), (2, 0)]);
    }

    #[test]
    fn ratio_test_rejects_ambiguous_matches() {
        // Two B descriptors almost equally close to A's only descriptor.
        let a = features(&[unit(0.0)]);
        let b = features(&[unit(10.0), unit(-10.5)]);
        assert!(match_mutual_nearest(&a, &b, &MatchOptions::default()).is_empty());
        let no_ratio = MatchOptions {
            ratio: 1.0,
            ..Default::default()
        };
        assert_eq!(match_mutual_nearest(&a, &b, &no_ratio).len(), 1);
    }

    #[test]
    fn mutual_check_drops_one_sided_matches() {
        // A0 and A1 both prefer B0; only the closer one (A1) survives the mutual check.
        let a = features(&[unit(20.0), unit(2.0)]);
        let b = features(&[unit(0.0), unit(120.0)]);
        let opts = MatchOptions {
            ratio: 1.0,
            ..Default::default()
        };
        let m = match_mutual_nearest(&a, &b, &opts);
        assert_eq!(
            m.iter().map(|m| (m.a, m.b)).collect::<Vec<_>>(),
            vec![(1, 0)]
        );
    }

    /// Features with descriptors at the given keypoint positions.
    fn placed(points: &[(f32, f32)], descs: &[[f32; 2]]) -> Features {
        let mut f = features(descs);
        for (k, &(x, y)) in f.keypoints.iter_mut().zip(points) {
            (k.x, k.y) = (x, y);
        }
        f
    }

    /// Pure sideways translation: `F = [t]x` with t = (1, 0, 0) and K = I, so epipolar lines are
    /// the rows y = const (`x_b^T F x_a = y_a - y_b` up to sign).
    fn horizontal_f() -> Matrix3<f64> {
        Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0)
    }

    #[test]
    fn guided_matching_resolves_what_the_ratio_test_rejects() {
        // A's keypoint at row 10 has two near-identical partners in B: one on its epipolar line
        // (row 11), one far off it (row 80). Unguided the ratio test drops it; guided it matches
        // the one on the line.
        let a = placed(&[(50.0, 10.0)], &[unit(0.0)]);
        let b = placed(&[(20.0, 80.0), (60.0, 11.0)], &[unit(1.0), unit(-1.1)]);
        assert!(match_mutual_nearest(&a, &b, &MatchOptions::default()).is_empty());
        let m = match_guided(&a, &b, &horizontal_f(), 5.0, &MatchOptions::default());
        assert_eq!(
            m.iter().map(|m| (m.a, m.b)).collect::<Vec<_>>(),
            vec![(0, 1)]
        );
        // Nothing within the band: no match rather than the off-line one.
        let a_off = placed(&[(50.0, 40.0)], &[unit(0.0)]);
        assert!(
            match_guided(&a_off, &b, &horizontal_f(), 5.0, &MatchOptions::default()).is_empty()
        );
    }

    #[test]
    fn adaptive_band_scales_with_the_prior_error_and_is_clamped() {
        let a = placed(
            &[(0.0, 10.0), (5.0, 20.0), (9.0, 30.0)],
            &[unit(0.0), unit(90.0), unit(180.0)],
        );
        let b = placed(
            &[(0.0, 12.0), (5.0, 25.0), (9.0, 40.0)],
            &[unit(0.0), unit(90.0), unit(180.0)],
        );
        let matches = identity_matches(3);
        // Line distances 2, 5, 10 px: median 5 -> band 15 px.
        let band = adaptive_band_px(&a, &b, &matches, &horizontal_f());
        assert!((band - BAND_PER_MEDIAN * 5.0).abs() < 1e-4, "{band}");
        // Exact matches (distance 0) still get the narrowest band.
        assert_eq!(
            adaptive_band_px(&a, &a, &matches, &horizontal_f()),
            MIN_BAND_PX
        );
        assert_eq!(adaptive_band_px(&a, &b, &[], &horizontal_f()), MAX_BAND_PX);
    }

    #[test]
    fn blocks_agree_with_a_single_block() {
        // More rows than BLOCK_ROWS exercises the blocked path against brute force.
        let n = BLOCK_ROWS + 37;
        let a = features(
            &(0..n)
                .map(|i| unit(i as f32 * 360.0 / n as f32))
                .collect::<Vec<_>>(),
        );
        let b = features(
            &(0..n)
                .map(|i| unit(i as f32 * 360.0 / n as f32 + 0.1))
                .collect::<Vec<_>>(),
        );
        let m = match_mutual_nearest(
            &a,
            &b,
            &MatchOptions {
                ratio: 1.0,
                ..Default::default()
            },
        );
        assert_eq!(m.len(), n);
        assert!(m.iter().all(|m| m.a == m.b));
    }
}
