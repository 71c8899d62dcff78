"""Trains the hypothesis scorer on harvested batches (CPU, one thread).

  cd training && PYTHONPATH=. python -m scorer.train --train runs/scorer/seq00 ... \
      --val runs/scorer/seq09 runs/scorer/seq10 --run-dir runs/scorer/run --max-minutes 12

BCE with logits against the paper's soft label (data.py), Adam, learning rate cosine-annealed
from --lr to 1e-5 (the paper anneals 1e-4 → 1e-5; the CPU budget here is minutes, so the start
is higher, see models/scorer.md). Pairs whose batch has fewer than 100 hypotheses are dropped
from training (SetNorm statistics are per pair; all 100 rows must be real). Validation on
held-out trajectories every --val-every steps: AUC@5/10/20 of the picked hypothesis (before
refinement) against the inlier-count pick, the hypothesis nearest to the prior (a non-learned
use of the prior) and the best hypothesis in the batch (the oracle);
`best.pt` keeps the highest validation AUC@10 of the pick.
"""

import argparse
import json
import math
import os
import time

import numpy as np
import torch

from .data import TOP, load, pose_auc
from .model import Scorer, count_parameters, macs_per_hypothesis

LR_END = 1e-5


def stack(pairs):
    keep = [p for p in pairs if len(p["feats"]) == TOP]
    x = torch.from_numpy(np.stack([p["feats"] for p in keep]))
    y = torch.from_numpy(np.stack([p["label"] for p in keep]))
    return keep, x, y


def evaluate(net, pairs):
    """AUCs of the pick, the inlier-count pick and the oracle over the protocol's max error."""
    net.eval()
    picks, first, oracle, near = [], [], [], []
    with torch.no_grad():
        for p in pairs:
            logits = net(torch.from_numpy(p["feats"])[None])[0].numpy()
            picks.append(p["max_err"][int(np.argmax(logits))])
            first.append(p["max_err"][0])
            oracle.append(p["max_err"].min())
            near.append(p["max_err"][int(np.argmin(p["to_prior"]))])
    net.train()
    return {"scorer": pose_auc(picks), "inliers": pose_auc(first),
            "nearest_prior": pose_auc(near), "oracle": pose_auc(oracle)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", nargs="+", required=True)
    ap.add_argument("--val", nargs="+", required=True)
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=16, help="pairs per step (100 hypotheses each)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--max-minutes", type=float, default=12.0)
    ap.add_argument("--no-prior", action="store_true", help="ablation: drop the prior branch")
    ap.add_argument("--no-desc", action="store_true", help="ablation: drop the descriptor branch")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    os.makedirs(a.run_dir, exist_ok=True)

    train_pairs = [p for f in a.train for p in load(f)]
    val_pairs = [p for f in a.val for p in load(f)]
    keep, x, y = stack(train_pairs)
    desc_dim = x.shape[-1] - 72
    net = Scorer(desc_dim, use_prior=not a.no_prior, use_desc=not a.no_desc)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps, eta_min=LR_END)
    bce = torch.nn.BCEWithLogitsLoss()
    info = {
        "train_files": a.train, "val_files": a.val, "train_pairs": len(keep),
        "train_pairs_dropped": len(train_pairs) - len(keep), "val_pairs": len(val_pairs),
        "desc_dim": desc_dim, "parameters": count_parameters(net),
        "macs_per_hypothesis": macs_per_hypothesis(net), "args": vars(a), "history": [],
    }
    print(json.dumps({k: v for k, v in info.items() if k != "history"}))
    best, start, step, losses = -1.0, time.time(), 0, []
    for step in range(1, a.steps + 1):
        idx = torch.from_numpy(rng.integers(0, len(keep), a.batch))
        loss = bce(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        timed_out = (time.time() - start) / 60 > a.max_minutes
        if step % a.val_every == 0 or step == a.steps or timed_out:
            v = evaluate(net, val_pairs)
            entry = {"step": step, "loss": float(np.mean(losses[-a.val_every:])), **v,
                     "minutes": (time.time() - start) / 60}
            info["history"].append(entry)
            print(json.dumps(entry), flush=True)
            ck = {"net": net.state_dict(), "desc_dim": desc_dim, "use_prior": not a.no_prior,
                  "use_desc": not a.no_desc, "step": step}
            torch.save(ck, os.path.join(a.run_dir, "last.pt"))
            if v["scorer"][1] > best:
                best = v["scorer"][1]
                info["best_step"] = step
                torch.save(ck, os.path.join(a.run_dir, "best.pt"))
            json.dump(info, open(os.path.join(a.run_dir, "train.json"), "w"), indent=1)
        if timed_out:
            break
    print("best step", info.get("best_step"), "val AUC@10", best)


if __name__ == "__main__":
    main()
