//! Classical descriptor matching: mutual nearest neighbours with Lowe's ratio test, on L2-normalised
//! descriptors (SIFT/RootSIFT and the learned extractor both emit unit vectors, so the squared
//! distance is `2 - 2·dot` and the whole similarity search is one matrix product).
//!
//! ```text
//! A (n_a x d) ─┐  blocks of rows   ┌─► best, second best per row of A (ratio test)
//!              ├─► S = A·Bᵀ (sgemm)┤
//! B (n_b x d) ─┘                   └─► best row of A per column of B (mutual check)
//! ```

use super::features::Features;

/// Lowe's ratio on distances (not squared): accept when d1 < ratio · d2. 0.8 as in Lowe (2004)
/// and the shared peer script.
pub const DEFAULT_RATIO: f32 = 0.8;

/// Rows of A multiplied at once: bounds the similarity scratch to `BLOCK_ROWS x n_b` floats.
const BLOCK_ROWS: usize = 256;

/// A putative correspondence: keypoint `a` of frame A with keypoint `b` of frame B.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Match {
    pub a: u32,
    pub b: u32,
    /// Descriptor distance (L2, unit descriptors → in [0, 2]).
    pub distance: f32,
}

/// Options of [`match_mutual_nearest`].
#[derive(Debug, Clone, Copy)]
pub struct MatchOptions {
    /// Ratio test threshold; 1.0 disables it.
    pub ratio: f32,
    /// Keep only matches that are also B's nearest neighbour in A.
    pub mutual: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            ratio: DEFAULT_RATIO,
            mutual: true,
        }
    }
}

/// Mutual nearest neighbours + ratio test. Descriptor dimensions must agree (else no matches).
pub fn match_mutual_nearest(a: &Features, b: &Features, options: &MatchOptions) -> Vec<Match> {
    let (n_a, n_b, d) = (a.len(), b.len(), a.descriptor_dim);
    if n_a == 0 || n_b < 2 || d == 0 || d != b.descriptor_dim {
        return Vec::new();
    }
    let mut best_b = vec![(u32::MAX, f32::NEG_INFINITY, f32::NEG_INFINITY); n_a];
    let mut best_a_for_b = vec![(u32::MAX, f32::NEG_INFINITY); n_b];
    let mut sims = vec![0f32; BLOCK_ROWS.min(n_a) * n_b];
    for start in (0..n_a).step_by(BLOCK_ROWS) {
        let rows = BLOCK_ROWS.min(n_a - start);
        let block = &a.descriptors[start * d..(start + rows) * d];
        similarity_block(block, rows, &b.descriptors, n_b, d, &mut sims[..rows * n_b]);
        for r in 0..rows {
            let row = &sims[r * n_b..(r + 1) * n_b];
            let (mut i1, mut s1, mut s2) = (0usize, f32::NEG_INFINITY, f32::NEG_INFINITY);
            for (j, &s) in row.iter().enumerate() {
                if s > s1 {
                    s2 = s1;
                    s1 = s;
                    i1 = j;
                } else if s > s2 {
                    s2 = s;
                }
                let col = &mut best_a_for_b[j];
                if s > col.1 {
                    *col = ((start + r) as u32, s);
                }
            }
            best_b[start + r] = (i1 as u32, s1, s2);
        }
    }
    let distance = |s: f32| (2.0 - 2.0 * s).max(0.0).sqrt();
    best_b
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, s1, s2))| {
            let (d1, d2) = (distance(s1), distance(s2));
            let passes_ratio = d1 < options.ratio * d2 || options.ratio >= 1.0;
            let mutual = !options.mutual || best_a_for_b[j as usize].0 == i as u32;
            (passes_ratio && mutual).then_some(Match {
                a: i as u32,
                b: j,
                distance: d1,
            })
        })
        .collect()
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
        }
    }

    fn unit(deg: f32) -> [f32; 2] {
        [deg.to_radians().cos(), deg.to_radians().sin()]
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
            mutual: true,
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
            mutual: true,
        };
        let m = match_mutual_nearest(&a, &b, &opts);
        assert_eq!(
            m.iter().map(|m| (m.a, m.b)).collect::<Vec<_>>(),
            vec![(1, 0)]
        );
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
                mutual: true,
            },
        );
        assert_eq!(m.len(), n);
        assert!(m.iter().all(|m| m.a == m.b));
    }
}
