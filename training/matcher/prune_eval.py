"""Validation of descriptor pruning before the matcher: keep each frame's K keypoints whose best
descriptor cosine to the other frame is highest, match only those, and score against the
ground truth of all keypoints (recall is of every GT match of the full pair).

  PYTHONPATH=. python -m matcher.prune_eval --ckpt runs/matcher/best.pt --keep 256 384 512 768

Why: the attention costs N x M per block, so halving both keypoint sets quarters it, and at
~1024 SIFT keypoints per frame most have no partner (~90 GT matches per validation pair). The
held-out validation pairs of `train.py` (the val trajectories) decide K; KITTI 06 does not.
"""

import argparse
import json

import numpy as np
import torch

from .data import load_split
from .model import Matcher, extract_matches
from .train import VAL_PAIRS, epipolar_error_px, pair_sample, random_pair


def keep_most_similar(desc_a, desc_b, k):
    """Indices (sorted) of the k keypoints of each frame with the highest best cosine to the other."""
    cos = desc_a @ desc_b.T
    best_a, best_b = cos.max(1), cos.max(0)
    ka, kb = min(k, len(best_a)), min(k, len(best_b))
    return np.sort(np.argsort(-best_a)[:ka]), np.sort(np.argsort(-best_b)[:kb])


@torch.no_grad()
def evaluate(net, val_pairs, keep, prior):
    correct = found = gt_total = epi_ok = 0
    for seq, a, b, seed in val_pairs:
        rng = np.random.default_rng(seed)
        x, y, (R, t, xa, xb) = pair_sample(rng, seq, a, b, None, prior)
        ia, ib = (np.arange(len(xa)), np.arange(len(xb))) if keep is None else keep_most_similar(x[2], x[6], keep)
        sub = [v[ia] for v in x[:4]] + [v[ib] for v in x[4:]]
        m0, _ = extract_matches(net(*[torch.from_numpy(np.ascontiguousarray(v))[None] for v in sub]))
        m0 = m0[0].numpy()
        sel = np.nonzero(m0 >= 0)[0]
        pa, pb = ia[sel], ib[m0[sel]]
        gt = {(int(i), int(j)) for i, j in y[0]}
        correct += sum((int(i), int(j)) in gt for i, j in zip(pa, pb))
        found += len(pa)
        gt_total += len(gt)
        if len(pa):
            epi_ok += int((epipolar_error_px(R, t, seq.K, xa[pa], xb[pb]) < 3.0).sum())
    return {"precision": correct / max(found, 1), "epipolar_precision": epi_ok / max(found, 1),
            "recall": correct / max(gt_total, 1), "matches_per_pair": found / len(val_pairs)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="runs/matcher-data")
    ap.add_argument("--ckpt", default="runs/matcher/best.pt")
    ap.add_argument("--keep", type=int, nargs="+", default=[256, 384, 512, 768])
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ck = torch.load(a.ckpt, weights_only=False)
    net = Matcher(**ck.get("config", {}))
    net.load_state_dict(ck["model"])
    net.eval()
    val_seqs = load_split(a.data, "val")
    vrng = np.random.default_rng(7)  # the same 64 pairs as train.py's validation
    val_pairs = [random_pair(vrng, val_seqs) + (int(vrng.integers(1 << 30)),) for _ in range(VAL_PAIRS)]
    for keep in [None] + a.keep:
        rec = {"keep": keep or "all"}
        for prior in (False, True):
            rec["prior" if prior else "no_prior"] = evaluate(net, val_pairs, keep, prior)
        print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
