"""Keypoints from the network outputs, as the Rust extractor computes them (for eval/validation)."""

import numpy as np
import torch
import torch.nn.functional as F

from .losses import sample_desc
from .model import logits_to_heatmap

NMS_RADIUS = 4
MIN_SCORE = 0.005


def pad8(img: np.ndarray) -> np.ndarray:
    h, w = img.shape
    return np.pad(img, ((0, (-h) % 8), (0, (-w) % 8)), mode="edge")


@torch.no_grad()
def extract(net, img: np.ndarray, max_kp: int = 1000):
    """(N, 2) keypoints x, y, (N,) scores, (N, D) unit descriptors of one uint8 grayscale frame."""
    h, w = img.shape
    x = torch.from_numpy(pad8(img)).float()[None, None] / 255.0
    logits, desc = net(x)
    heat = logits_to_heatmap(logits)[0, 0, :h, :w]
    peak = F.max_pool2d(heat[None, None], 2 * NMS_RADIUS + 1, stride=1, padding=NMS_RADIUS)[0, 0]
    keep = (heat == peak) & (heat > MIN_SCORE)
    ys, xs = torch.nonzero(keep, as_tuple=True)
    scores = heat[ys, xs]
    order = torch.argsort(scores, descending=True)[:max_kp]
    pts = torch.stack([xs[order], ys[order]], dim=1).float()
    d = sample_desc(desc[0], pts) if len(pts) else torch.zeros(0, desc.shape[1])
    return pts.numpy(), scores[order].numpy(), d.numpy()


def mutual_nn(da: np.ndarray, db: np.ndarray, ratio: float = 1.0):
    """Mutual nearest neighbours of unit descriptors; with `ratio` < 1 also Lowe's test on
    distances, d1 < ratio * d2 (as src/pipeline/matching.rs)."""
    if len(da) == 0 or len(db) == 0:
        return np.zeros((0, 2), int)
    s = da @ db.T
    ab, ba = s.argmax(1), s.argmax(0)
    keep = ba[ab] == np.arange(len(da))
    if ratio < 1.0 and len(db) > 1:
        top2 = -np.sort(-s, axis=1)[:, :2]
        d = np.sqrt(np.maximum(2.0 - 2.0 * top2, 0.0))
        keep &= d[:, 0] < ratio * d[:, 1]
    i = np.nonzero(keep)[0]
    return np.stack([i, ab[i]], axis=1)
