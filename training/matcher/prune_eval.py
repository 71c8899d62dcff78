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

import torch

from .data import load_split
from .homography import HomographyPairs
from .model import Matcher
from .train import match_quality, validation_pairs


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
    val_pairs, homography_pairs = validation_pairs(load_split(a.data, "val"), HomographyPairs(a.data, "val"))
    for keep in [None] + a.keep:
        rec = {"keep": keep or "all"}
        for prior in (False, True):
            rec["prior" if prior else "no_prior"] = match_quality(net, val_pairs, prior, keep)
        rec["homography"] = match_quality(net, homography_pairs, False, keep)
        print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
