//! The paper's correlation map S_c (III-A), the motion-prior regressor's only input. Pure compute
//! on two dense 1/8 descriptor maps; `training/regressor/correlation.py` is the same function in
//! numpy/torch (the regressor was trained on its output), and the tests here pin the definition.
//!
//! For each cell (u, v) of frame A's map, the cell (u', v') of B's map with the largest dot
//! product r: S_c = [u, v, u', v', r], channel-major `(5, rows_a, cols_a)`. Coordinates are
//! normalised camera coordinates `K^-1 [x, y, 1]` of the cell centre (pixel `8 col + 3.5`,
//! `8 row + 3.5` of the regressor's input frame), so one network serves every focal length.
//!
//! The dot products are one matrix product (`A^T B`, `matrixmultiply::sgemm`), computed in blocks
//! of [`BLOCK_ROWS`] cells of A so the scratch stays small (a 1920 x 1920 product would be 15 MB).

use super::learned::DenseMap;
use crate::geometry::Intrinsics;

/// Cells of A per sgemm block.
pub const BLOCK_ROWS: usize = 128;
/// Side of one cell of the dense map, pixels of the regressor's input frame.
pub const CELL_PX: f64 = 8.0;
/// Pixel centre of cell 0 (the centre of an 8x8 block with pixel centres at integers).
pub const CELL_CENTRE_PX: f64 = 3.5;
/// Channels of S_c.
pub const CHANNELS: usize = 5;

fn is_consistent(map: &DenseMap<'_>) -> bool {
    map.dim > 0 && map.rows * map.cols > 0 && map.data.len() == map.dim * map.rows * map.cols
}

/// Reusable buffers of [`correlation_map`]: after the first pair of a given size nothing is
/// allocated.
#[derive(Debug, Default)]
pub struct CorrelationScratch {
    block: Vec<f32>,
}

/// Writes S_c of `a` against `b` into `out` (resized to `5 * rows_a * cols_a`). `k_a`/`k_b` are
/// the intrinsics of each regressor input frame. Returns false (and leaves `out` empty) when a
/// map is inconsistent or the descriptor sizes differ.
pub fn correlation_map(
    a: &DenseMap<'_>,
    b: &DenseMap<'_>,
    k_a: &Intrinsics,
    k_b: &Intrinsics,
    scratch: &mut CorrelationScratch,
    out: &mut Vec<f32>,
) -> bool {
    out.clear();
    if !is_consistent(a) || !is_consistent(b) || a.dim != b.dim {
        return false;
    }
    let (na, nb, dim) = (a.rows * a.cols, b.rows * b.cols, a.dim);
    out.resize(CHANNELS * na, 0.0);
    scratch.block.resize(BLOCK_ROWS * nb, 0.0);
    for start in (0..na).step_by(BLOCK_ROWS) {
        let rows = BLOCK_ROWS.min(na - start);
        // block (rows x nb) = A_block (rows x dim) * B (dim x nb); A is stored channel-major, so
        // A_block[i][c] = a.data[c * na + start + i]: row stride 1, column stride na.
        // SAFETY: every pointer/stride pair addresses inside its slice: A reads
        // c * na + start + i < dim * na, B reads c * nb + j < dim * nb, C writes i * nb + j <
        // BLOCK_ROWS * nb for i < rows <= BLOCK_ROWS, j < nb.
        unsafe {
            matrixmultiply::sgemm(
                rows,
                dim,
                nb,
                1.0,
                a.data.as_ptr().add(start),
                1,
                na as isize,
                b.data.as_ptr(),
                nb as isize,
                1,
                0.0,
                scratch.block.as_mut_ptr(),
                nb as isize,
                1,
            );
        }
        for i in 0..rows {
            let row = &scratch.block[i * nb..(i + 1) * nb];
            let (mut best, mut best_r) = (0usize, f32::NEG_INFINITY);
            for (j, &r) in row.iter().enumerate() {
                if r > best_r {
                    best = j;
                    best_r = r;
                }
            }
            let cell = start + i;
            let (ua, va) = cell_coordinates(cell % a.cols, cell / a.cols, k_a);
            let (ub, vb) = cell_coordinates(best % b.cols, best / b.cols, k_b);
            for (c, value) in [ua, va, ub, vb, best_r].into_iter().enumerate() {
                out[c * na + cell] = value;
            }
        }
    }
    true
}

/// Normalised camera coordinates of the centre of cell (col, row).
fn cell_coordinates(col: usize, row: usize, k: &Intrinsics) -> (f32, f32) {
    let x = col as f64 * CELL_PX + CELL_CENTRE_PX;
    let y = row as f64 * CELL_PX + CELL_CENTRE_PX;
    (((x - k.cx) / k.fx) as f32, ((y - k.cy) / k.fy) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map whose cell vectors are one-hot on a per-cell channel: cell j of B equals cell
    /// `perm(j)` of A exactly, every other dot product is 0.
    fn one_hot(rows: usize, cols: usize, channel_of_cell: impl Fn(usize) -> usize) -> Vec<f32> {
        let n = rows * cols;
        let mut data = vec![0.0; n * n];
        for cell in 0..n {
            data[channel_of_cell(cell) * n + cell] = 1.0;
        }
        data
    }

    #[test]
    fn finds_the_shifted_partner_of_every_cell_across_blocks() {
        // 12 x 15 = 180 cells: more than one BLOCK_ROWS block, so block offsets are exercised.
        let (rows, cols) = (12, 15);
        let n = rows * cols;
        let a = one_hot(rows, cols, |c| c);
        let shift = 7;
        let b = one_hot(rows, cols, |c| (c + n - shift) % n);
        let k = Intrinsics::new(100.0, 90.0, 60.0, 48.0);
        let (ma, mb) = (
            DenseMap {
                dim: n,
                rows,
                cols,
                data: &a,
            },
            DenseMap {
                dim: n,
                rows,
                cols,
                data: &b,
            },
        );
        let mut out = Vec::new();
        assert!(correlation_map(
            &ma,
            &mb,
            &k,
            &k,
            &mut CorrelationScratch::default(),
            &mut out
        ));
        for cell in 0..n {
            let partner = (cell + shift) % n;
            let (u, v) = cell_coordinates(cell % cols, cell / cols, &k);
            let (u2, v2) = cell_coordinates(partner % cols, partner / cols, &k);
            let got: Vec<f32> = (0..CHANNELS).map(|c| out[c * n + cell]).collect();
            assert_eq!(got, vec![u, v, u2, v2, 1.0], "cell {cell}");
        }
    }

    #[test]
    fn coordinates_are_normalised_by_each_frames_intrinsics() {
        let k = Intrinsics::new(200.0, 100.0, 3.5, 11.5);
        assert_eq!(cell_coordinates(0, 1, &k), (0.0, 0.0));
        assert_eq!(cell_coordinates(25, 0, &k), (1.0, -0.08));
    }

    #[test]
    fn inconsistent_maps_are_refused() {
        let k = Intrinsics::new(1.0, 1.0, 0.0, 0.0);
        let data = vec![0.0; 10];
        let bad = DenseMap {
            dim: 2,
            rows: 2,
            cols: 3,
            data: &data,
        };
        let good = DenseMap {
            dim: 2,
            rows: 1,
            cols: 5,
            data: &data,
        };
        let mut out = vec![1.0];
        let mut scratch = CorrelationScratch::default();
        assert!(!correlation_map(
            &bad,
            &good,
            &k,
            &k,
            &mut scratch,
            &mut out
        ));
        assert!(out.is_empty());
        assert!(correlation_map(
            &good,
            &good,
            &k,
            &k,
            &mut scratch,
            &mut out
        ));
    }
}
