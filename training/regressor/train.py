"""Trains the motion-prior regressor on the correlation maps of `data.py` (CPU).

  PYTHONPATH=. python -m regressor.train --data runs/regressor-data --run-dir runs/regressor \
      --width small --max-minutes 40            # add --resume to continue from last.pt

L1 loss on the unit quaternion and the unit translation (the paper's), Adam with the learning rate
decayed to 1e-5 (cosine over --steps) from --lr (the paper's 1e-4 by default; the committed model
started at 1e-3 because its CPU budget is ~1300 steps, see models/regressor.md). Pairs forward
in time only (FORWARD_ONLY). Augmentation: mirroring a pair left-right is
exact in normalised coordinates (u -> -u, columns reversed; R -> F R F, t -> F t with
F = diag(-1, 1, 1)), so every turn is seen both ways. Validation every --val-every steps on the
held-out trajectories (KITTI 07-10); `best.pt` keeps the lowest median pose error.
"""

import argparse
import json
import math
import os
import time

import numpy as np
import torch

from .geometry import pose_auc, pose_error_deg
from .model import Regressor, conv_macs

LR_START = 1e-4
LR_END = 1e-5
# Pairs forward in time only: every consumer asks for T_b_a with b later than a (the eval pair
# files, the service's pair plans), and the prior is a prior over how a dashcam moves. With both
# directions in the data the first run (400 steps) had not learned to tell expansion from
# contraction and flipped the translation of half the pairs (median translation error 169°).
FORWARD_ONLY = True


def load_split(data_dir: str, split: str) -> list:
    """The split's pairs grouped by map size: dicts of corr/quat/trans/degraded/segment. Reads the
    per-segment files of `data.py` (whichever exist, so a run can start on a partial set)."""
    from .data import SEGMENTS

    by_size = {}
    for idx, seg in enumerate(SEGMENTS):
        path = os.path.join(data_dir, f"segment_{idx:02d}.npz")
        if seg[0] != split or not os.path.exists(path):
            continue
        with np.load(path) as z:
            g = by_size.setdefault(z["corr"].shape[2:], {"corr": [], "quat": [], "trans": [],
                                                          "degraded": [], "segment": []})
            # data.py stores each pair forward in time (i -> i+g) and then reversed; only the
            # forward ones are used (see FORWARD_ONLY).
            keep = np.arange(len(z["quat"])) % 2 == 0 if FORWARD_ONLY else slice(None)
            for k in ("corr", "quat", "trans", "degraded"):
                g[k].append(z[k][keep])
            g["segment"].append(np.full(len(z["quat"][keep]), idx))
    groups = []
    for size, g in by_size.items():
        groups.append({
            "corr": torch.from_numpy(np.concatenate(g["corr"])),
            "quat": torch.from_numpy(np.concatenate(g["quat"])).float(),
            "trans": torch.from_numpy(np.concatenate(g["trans"])).float(),
            "degraded": np.concatenate(g["degraded"]),
            "segment": np.concatenate(g["segment"]),
            "size": size,
        })
    return groups


def mirror(corr, q, t):
    corr = corr.flip(-1).clone()
    corr[:, 0] = -corr[:, 0]
    corr[:, 2] = -corr[:, 2]
    q = q * torch.tensor([1.0, 1.0, -1.0, -1.0])
    t = t * torch.tensor([-1.0, 1.0, 1.0])
    return corr, q, t


def sample_batch(rng, groups, n):
    sizes = np.array([len(g["quat"]) for g in groups], dtype=np.float64)
    g = groups[rng.choice(len(groups), p=sizes / sizes.sum())]
    idx = torch.from_numpy(rng.integers(0, len(g["quat"]), n))
    corr, q, t = g["corr"][idx].float(), g["quat"][idx], g["trans"][idx]
    flip = torch.from_numpy(rng.uniform(size=n) < 0.5)
    if flip.any():
        c2, q2, t2 = mirror(corr[flip], q[flip], t[flip])
        corr[flip], q[flip], t[flip] = c2, q2, t2
    return corr, q, t


def train_mode(net):
    """Training mode, except BatchNorm layers when the net is marked `frozen_bn` (they keep the
    precise statistics and normalise exactly as at inference)."""
    net.train()
    if getattr(net, "frozen_bn", False):
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()


def predict(net, groups, batch=256):
    """(q, t, q_gt, t_gt, degraded) over every pair of the groups, in eval mode."""
    net.eval()
    out = []
    with torch.no_grad():
        for g in groups:
            for s in range(0, len(g["quat"]), batch):
                q, t = net(g["corr"][s:s + batch].float())
                out.append((q.numpy(), t.numpy(), g["quat"][s:s + batch].numpy(),
                            g["trans"][s:s + batch].numpy(), g["degraded"][s:s + batch]))
    train_mode(net)
    return [np.concatenate([o[i] for o in out]) for i in range(5)]


def val_subset(groups, stride):
    """A seeded random 1/stride of the pairs (a plain stride would keep only clean pairs: the
    pairs are stored clean, clean, degraded, degraded)."""
    keep = [np.sort(np.random.default_rng(7).permutation(len(g["quat"]))[: len(g["quat"]) // stride])
            for g in groups]
    return [{k: (v[torch.from_numpy(i)] if torch.is_tensor(v) else v[i]) if k != "size" else v
             for k, v in g.items()} for g, i in zip(groups, keep)]


def summarize(q, t, qg, tg, mask=None):
    idx = np.arange(len(q)) if mask is None else np.nonzero(mask)[0]
    if len(idx) == 0:
        return {"pairs": 0}
    errs = np.array([pose_error_deg(q[i], t[i], qg[i], tg[i]) for i in idx])
    a5, a10, a20 = pose_auc(errs[:, 0])
    return {"pairs": int(len(idx)), "auc5": a5, "auc10": a10, "auc20": a20,
            "median_err_deg": float(np.median(errs[:, 0])), "median_rot_deg": float(np.median(errs[:, 1])),
            "median_trans_deg": float(np.median(errs[:, 2]))}


def validate(net, groups):
    q, t, qg, tg, deg = predict(net, groups)
    return {"clean": summarize(q, t, qg, tg, deg == 0), "degraded": summarize(q, t, qg, tg, deg == 1)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="runs/regressor-data")
    ap.add_argument("--run-dir", default="runs/regressor")
    ap.add_argument("--width", default="small", choices=["small", "paper"])
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-stride", type=int, default=4, help="validate on every n-th pair (speed)")
    ap.add_argument("--max-minutes", type=float, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--lr", type=float, default=LR_START, help="start of the cosine decay to 1e-5")
    ap.add_argument("--init", help="start from this checkpoint's weights (step 0, fresh optimiser)")
    ap.add_argument("--freeze-bn", action="store_true",
                    help="recompute BatchNorm statistics over the training mix (precise_bn) and keep "
                         "them fixed: every batch holds one camera preset, so batch statistics in "
                         "training differ from the running ones used at inference")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    os.makedirs(a.run_dir, exist_ok=True)
    train = load_split(a.data, "train")
    val = load_split(a.data, "val")
    val = val_subset(val, a.val_stride)
    print("train", [(g["size"], len(g["quat"])) for g in train], "val",
          [(g["size"], len(g["quat"])) for g in val], flush=True)
    net = Regressor(a.width)
    params = sum(p.numel() for p in net.parameters())
    macs = conv_macs(net, 24, 80)
    print(f"width {a.width}: {params} parameters, {2 * macs / 1e9:.3f} GFLOPs at 24x80", flush=True)
    if a.init:
        net.load_state_dict(torch.load(a.init)["net"])
    last = os.path.join(a.run_dir, "last.pt")
    resuming = a.resume and os.path.exists(last)
    if a.freeze_bn:
        net.frozen_bn = True
        # A resumed run loads its fixed statistics with the weights below.
        if not resuming:
            from .precise_bn import recalibrate

            recalibrate(net, train)
            v = validate(net, val)
            print(json.dumps({"step": 0, "init": a.init, "precise_bn": True, "val": v}), flush=True)
    train_mode(net)
    opt = torch.optim.Adam(net.parameters(), lr=LR_START)
    step, best = 0, math.inf
    log = open(os.path.join(a.run_dir, "log.jsonl"), "a")
    if resuming:
        ck = torch.load(last)
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        step, best = ck["step"], ck["best"]
        rng = np.random.default_rng(a.seed + step)
    start = time.time()
    while step < a.steps and (time.time() - start) / 60 < a.max_minutes:
        lr = LR_END + 0.5 * (a.lr - LR_END) * (1 + math.cos(math.pi * step / a.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        corr, q, t = sample_batch(rng, train, a.batch)
        qp, tp = net(corr)
        loss = (qp - q).abs().sum(1).mean() + (tp - t).abs().sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 50 == 0:
            print(f"step {step} loss {loss.item():.4f} lr {lr:.2e} {time.time() - start:.0f}s", flush=True)
        if step % a.val_every == 0 or step == a.steps:
            v = validate(net, val)
            rec = {"step": step, "loss": loss.item(), "minutes": (time.time() - start) / 60, "val": v}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            print(json.dumps(rec), flush=True)
            ck = {"net": net.state_dict(), "opt": opt.state_dict(), "step": step, "best": best,
                  "width": a.width, "init": a.init, "freeze_bn": a.freeze_bn}
            score = sum(x.get("median_err_deg", 0.0) for x in v.values())
            if score < best:
                best = ck["best"] = score
                torch.save(ck, os.path.join(a.run_dir, "best.pt"))
            torch.save(ck, last)
    print(f"stopped at step {step} after {(time.time() - start) / 60:.1f} min; best val score {best:.3f}")


if __name__ == "__main__":
    main()
