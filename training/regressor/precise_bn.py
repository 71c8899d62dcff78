"""BatchNorm statistics recomputed over the whole training mix ("precise BN").

Why: `train.sample_batch` draws every batch from one map size, i.e. one camera preset (the maps
of different sizes cannot be stacked), so the running statistics that BatchNorm keeps with
momentum 0.1 describe the last ~10 batches, mostly one camera. The validation curve of the first
runs swung by ±0.1 AUC@5 between checkpoints even at the end of the cosine decay, where the
weights barely move. Recomputing the statistics as a plain average over many training batches
(all presets in proportion) removes that dependence on the last few batches.

  PYTHONPATH=. python -m regressor.precise_bn --data runs/regressor-data --ckpt runs/regressor/best.pt \
      --out runs/regressor/best-pbn.pt          # validates before and after
"""

import argparse
import json

import numpy as np
import torch
import torch.nn as nn


def recalibrate(net: nn.Module, groups: list, batches: int = 200, batch: int = 32, seed: int = 1) -> None:
    """Replaces every BatchNorm's running mean/var by the average over `batches` training
    batches (train.sample_batch: presets in proportion, mirroring as in training)."""
    from .train import sample_batch

    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: every batch weighs the same
    rng = np.random.default_rng(seed)
    net.train()
    with torch.no_grad():
        for _ in range(batches):
            corr, _, _ = sample_batch(rng, groups, batch)
            net(corr)
    for m, mom in zip(bns, saved):
        m.momentum = mom


def main():
    from .model import Regressor
    from .train import load_split, val_subset, validate

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="runs/regressor-data")
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out")
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    train, val = load_split(a.data, "train"), val_subset(load_split(a.data, "val"), 4)
    ck = torch.load(a.ckpt)
    net = Regressor(ck.get("width", "small"))
    net.load_state_dict(ck["net"])
    before = validate(net, val)
    recalibrate(net, train, a.batches)
    after = validate(net, val)
    print(json.dumps({"ckpt": a.ckpt, "step": ck["step"], "before": before, "after": after}))
    if a.out:
        torch.save({**ck, "net": net.state_dict(), "precise_bn": a.batches}, a.out)


if __name__ == "__main__":
    main()
