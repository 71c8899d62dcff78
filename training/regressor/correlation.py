"""The paper's correlation map S_c (III-A), the regressor's only input. `src/pipeline/regressor.rs`
computes the same thing in Rust; `tests/it/regressor.rs` checks the two agree on a fixture.

For each cell (u, v) of frame A's dense 1/8 descriptor map, the cell (u', v') of B's map with the
largest dot product, and that dot product r: S_c = [u, v, u', v', r], shape (5, H/8, W/8).
Coordinates are normalised camera coordinates K^-1 [x, y, 1] of the cell centre (pixel
8 col + 3.5, 8 row + 3.5 of the regressor's input frame), not pixels: the pose follows from the
rays, so one network serves any focal length and the prior is not tied to KITTI's camera.
"""

import numpy as np

CELL = 8
CELL_CENTRE_PX = 3.5
_BUFFERS = {}


def normalized_cell_centres(h: int, w: int, K: np.ndarray) -> np.ndarray:
    """(2, h, w) normalised coordinates of the cell centres of an (h, w) map."""
    xs = (np.arange(w) * CELL + CELL_CENTRE_PX - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) * CELL + CELL_CENTRE_PX - K[1, 2]) / K[1, 1]
    return np.stack([np.broadcast_to(xs[None, :], (h, w)), np.broadcast_to(ys[:, None], (h, w))]).astype(np.float32)


def correlation_map(desc_a: np.ndarray, desc_b: np.ndarray, cells_a: np.ndarray, cells_b: np.ndarray) -> np.ndarray:
    """S_c of two (C, h, w) maps; `cells_*` from `normalized_cell_centres` with each frame's K."""
    c, h, w = desc_a.shape
    cb, hb, wb = desc_b.shape
    a = np.ascontiguousarray(desc_a.reshape(c, h * w).T, dtype=np.float32)
    b = np.ascontiguousarray(desc_b.reshape(cb, hb * wb), dtype=np.float32)
    # One reused product buffer per size: a fresh 15 MB array per pair fragmented the heap
    # (glibc kept every one of them: +14 MB per pair).
    buf = _BUFFERS.get((h * w, hb * wb))
    if buf is None:
        buf = _BUFFERS[(h * w, hb * wb)] = np.empty((h * w, hb * wb), np.float32)
    np.matmul(a, b, out=buf)
    best = buf.argmax(axis=1)
    r = buf[np.arange(h * w), best]
    out = np.empty((5, h * w), np.float32)
    out[0:2] = cells_a.reshape(2, h * w)
    out[2:4] = cells_b.reshape(2, hb * wb)[:, best]
    out[4] = r
    return out.reshape(5, h, w)
