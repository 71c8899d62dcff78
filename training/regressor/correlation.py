"""The paper's correlation map S_c (III-A), the regressor's only input. `src/pipeline/regressor.rs`
computes the same thing in Rust; `tests/it/regressor.rs` checks the two agree on a fixture.

For each cell (u, v) of frame A's dense 1/8 descriptor map, the cell (u', v') of B's map with the
largest dot product, and that dot product r: S_c = [u, v, u', v', r], shape (5, H/8, W/8).
Coordinates are normalised camera coordinates K^-1 [x, y, 1] of the cell centre (pixel
8 col + 3.5, 8 row + 3.5 of the regressor's input frame), not pixels: the pose follows from the
rays, so one network serves any focal length and the prior is not tied to KITTI's camera.
"""

import numpy as np
import torch

CELL = 8
CELL_CENTRE_PX = 3.5
_BUFFERS = {}


def normalized_cell_centres(h: int, w: int, K: np.ndarray) -> np.ndarray:
    """(2, h, w) normalised coordinates of the cell centres of an (h, w) map."""
    xs = (np.arange(w) * CELL + CELL_CENTRE_PX - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) * CELL + CELL_CENTRE_PX - K[1, 2]) / K[1, 1]
    return np.stack([np.broadcast_to(xs[None, :], (h, w)), np.broadcast_to(ys[:, None], (h, w))]).astype(np.float32)


def _best(rows: torch.Tensor, cols: torch.Tensor):
    """For each row of `rows` (n, C): the best-correlated row of `cols` (m, C) and its dot."""
    key = (rows.shape[0], cols.shape[0])
    buf = _BUFFERS.get(key)
    if buf is None:
        # One reused product buffer per size: a fresh 15 MB product per pair fragmented the heap
        # (glibc kept every one of them: +14 MB per pair).
        buf = _BUFFERS[key] = torch.empty(key)
    torch.matmul(rows, cols.T, out=buf)
    r, best = buf.max(dim=1)
    return r.numpy(), best.numpy()


def correlation_maps(desc_a: np.ndarray, desc_b: np.ndarray, cells_a: np.ndarray, cells_b: np.ndarray):
    """S_c of A against B and of B against A; maps (C, h, w) each, `cells_*` from
    `normalized_cell_centres` with each frame's K. (Two products: a column argmax over the one
    product is slower than a second product here.)"""
    c, h, w = desc_a.shape
    cb, hb, wb = desc_b.shape
    na, nb = h * w, hb * wb
    a = torch.from_numpy(np.ascontiguousarray(desc_a.reshape(c, na).T, dtype=np.float32))
    b = torch.from_numpy(np.ascontiguousarray(desc_b.reshape(cb, nb).T, dtype=np.float32))
    flat_a, flat_b = cells_a.reshape(2, na), cells_b.reshape(2, nb)
    r_ab, best_b = _best(a, b)
    r_ba, best_a = _best(b, a)
    ab = np.empty((5, na), np.float32)
    ab[0:2], ab[2:4], ab[4] = flat_a, flat_b[:, best_b], r_ab
    ba = np.empty((5, nb), np.float32)
    ba[0:2], ba[2:4], ba[4] = flat_b, flat_a[:, best_a], r_ba
    return ab.reshape(5, h, w), ba.reshape(5, hb, wb)


def correlation_map(desc_a: np.ndarray, desc_b: np.ndarray, cells_a: np.ndarray, cells_b: np.ndarray) -> np.ndarray:
    """S_c of A against B alone."""
    return correlation_maps(desc_a, desc_b, cells_a, cells_b)[0]
