"""Trains the matcher on synthetic pairs with ground-truth matches (see data.py).

  PYTHONPATH=. .venv/bin/python -m matcher.train --run-dir runs/matcher --max-minutes 45

Per step: BATCH pairs (i, i +/- g), g in GAPS, from the training sequences (clean and degraded
renders); each frame keeps TRAIN_KEYPOINTS of its 1024 keypoints (A: a random subset; B: the GT
partners of A's chosen keypoints, then random others — so the share of keypoints that have a
partner is the full frame's, not the ~10 % two independent subsets would leave). The motion
prior is the GT pose perturbed like the regressor's real errors (PRIOR_* below; the model card
lists the regressor's medians), sometimes grossly wrong, and absent in NO_PRIOR_SHARE of pairs
(zero lines): one network serves ablations 1 and 2. HOMOGRAPHY_SHARE of the pairs come instead
from the second source, warped real frames (homography.py), always without prior. Loss: SuperGlue's negative log-likelihood
of the GT assignment (matches, unmatched keypoints to the dustbin). Adam, linear warm-up then
cosine decay. Validation (fixed val-trajectory pairs, all 1024 keypoints, with and without
prior) every --val-every steps; best.pt by validation loss.
"""

import argparse
import json
import math
import os
import time

import numpy as np
import torch

from .data import ground_truth, load_split
from .homography import HomographyPairs
from .model import DIM, HEADS, LAYERS, Matcher, extract_matches

BATCH = 8
TRAIN_KEYPOINTS = 320
NO_PRIOR_SHARE = 0.25
GROSS_PRIOR_SHARE = 0.1
# Log-normal prior errors around the regressor's measured medians (rotation 0.65-3.3 deg,
# translation direction 0.7-1.8 deg on held-out sequences).
PRIOR_ROT_MEDIAN_DEG = 1.2
PRIOR_TRANS_MEDIAN_DEG = 1.5
PRIOR_LOG_SIGMA = 0.8
GROSS_ROT_DEG = (4.0, 15.0)
GROSS_TRANS_DEG = (10.0, 45.0)
VAL_PAIRS = 64
# Share of training pairs drawn from the homography source (real frames, always without prior);
# `--homography-share` overrides it (0: synthetic pairs only, as the first model was trained).
HOMOGRAPHY_SHARE = 0.25
HOMOGRAPHY_VAL_PAIRS = 32


def rotation_about(axis, angle):
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def perturbed_prior(rng, R, t):
    """(R, t) as a regressor might have returned it."""
    if rng.random() < GROSS_PRIOR_SHARE:
        rot = np.radians(rng.uniform(*GROSS_ROT_DEG))
        trans = np.radians(rng.uniform(*GROSS_TRANS_DEG))
    else:
        rot = np.radians(PRIOR_ROT_MEDIAN_DEG * math.exp(PRIOR_LOG_SIGMA * rng.normal()))
        trans = np.radians(PRIOR_TRANS_MEDIAN_DEG * math.exp(PRIOR_LOG_SIGMA * rng.normal()))
    Rp = rotation_about(rng.normal(size=3), rot) @ R
    t = t / max(np.linalg.norm(t), 1e-12)
    perp = np.cross(t, rng.normal(size=3))
    tp = rotation_about(perp, trans) @ t
    return Rp, tp


def epipolar_lines(R, t, Ki_a, Ki_b, xy_a, xy_b):
    """Unit epipolar lines in K-normalised coordinates: E x_a for A's keypoints (lines in B) and
    E^T x_b for B's (lines in A), E = [t]x R. The Rust side computes the same."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    na = (Ki_a @ np.c_[xy_a, np.ones(len(xy_a))].T).T
    nb = (Ki_b @ np.c_[xy_b, np.ones(len(xy_b))].T).T
    la, lb = (E @ na.T).T, (E.T @ nb.T).T
    la /= np.maximum(np.linalg.norm(la, axis=1, keepdims=True), 1e-12)
    lb /= np.maximum(np.linalg.norm(lb, axis=1, keepdims=True), 1e-12)
    return la.astype(np.float32), lb.astype(np.float32)


def normalized(seq, xy):
    Ki = np.linalg.inv(seq.K)
    return ((Ki @ np.c_[xy, np.ones(len(xy))].T).T[:, :2]).astype(np.float32)


def relative_scores(kp):
    return (kp[:, 2] / max(kp[:, 2].max(), 1e-12)).astype(np.float32)


def choose_subsets(rng, n_a, n_b, matches, n):
    """A: random n; B: partners of the chosen A keypoints first, then random others."""
    idx_a = rng.permutation(n_a)[:n]
    partner = np.full(n_a, -1)
    partner[matches[:, 0]] = matches[:, 1]
    chosen = partner[idx_a]
    first = chosen[chosen >= 0]
    rest = np.setdiff1d(np.arange(n_b), first)
    idx_b = np.r_[first, rng.permutation(rest)[: max(0, n - len(first))]].astype(int)
    return idx_a, rng.permutation(idx_b)


def pair_sample(rng, seq, a, b, n, prior: bool):
    """Tensors of one pair with n keypoints per frame (n=None: all), and its labels."""
    na, nb = len(seq.kp[a]), len(seq.kp[b])
    full = ground_truth(seq, a, b, np.arange(na), np.arange(nb))
    if n is None:
        idx_a, idx_b = np.arange(na), np.arange(nb)
    else:
        idx_a, idx_b = choose_subsets(rng, na, nb, full[0], n)
    matches, un_a, un_b = ground_truth(seq, a, b, idx_a, idx_b)
    pose = seq.relative_pose(a, b)
    xa, xb = seq.kp[a][idx_a, :2], seq.kp[b][idx_b, :2]
    Ki = np.linalg.inv(seq.K)
    if prior and pose is not None:
        Rp, tp = perturbed_prior(rng, *pose)
        la, lb = epipolar_lines(Rp, tp, Ki, Ki, xa, xb)
    else:
        la, lb = np.zeros((len(xa), 3), np.float32), np.zeros((len(xb), 3), np.float32)
    ka, kb = seq.kp[a][idx_a], seq.kp[b][idx_b]
    inputs = [normalized(seq, xa), relative_scores(ka), seq.desc[a][idx_a].astype(np.float32), la,
              normalized(seq, xb), relative_scores(kb), seq.desc[b][idx_b].astype(np.float32), lb]
    labels = (matches, un_a, un_b)
    return inputs, labels, (xa, xb)


def pad(arrs, n):
    out = []
    for x in arrs:
        p = np.zeros((n,) + x.shape[1:], np.float32)
        p[: len(x)] = x
        out.append(p)
    return out


def random_pair(rng, seqs):
    seq = seqs[rng.integers(len(seqs))]
    return (seq,) + seq.random_pair(rng)


def validation_pairs(val_seqs, homography_val):
    """The fixed validation pairs: 64 of the synthetic val trajectories (the same 64 since the
    first model) and, apart, HOMOGRAPHY_VAL_PAIRS of the held-out real frames' warps."""
    vrng = np.random.default_rng(7)
    synthetic = [random_pair(vrng, val_seqs) + (int(vrng.integers(1 << 30)),) for _ in range(VAL_PAIRS)]
    hrng = np.random.default_rng(8)
    warped = [random_pair(hrng, [homography_val]) + (int(hrng.integers(1 << 30)),) for _ in range(HOMOGRAPHY_VAL_PAIRS)]
    return synthetic, warped


def nll(log_assign, labels):
    """Negative log-likelihood of the GT assignment per pair, matches and dustbin assignments
    weighted equally (LightGlue's balance): unmatched keypoints outnumber matches ~3:1 on these
    pairs, and a plain mean over all terms taught a first run to send nearly everything to the
    dustbin (2-4 matches per validation pair after 300 steps)."""
    losses = []
    for k, (matches, un_a, un_b) in enumerate(labels):
        la = log_assign[k]
        pos = la[matches[:, 0], matches[:, 1]]
        neg = torch.cat([la[np.nonzero(un_a)[0], -1], la[-1, np.nonzero(un_b)[0]]])
        parts = [-t.mean() for t in (pos, neg) if len(t)]
        losses.append(torch.stack(parts).mean() if parts else la.sum() * 0)
    return torch.stack(losses).mean()


def batch(rng, seqs, homography, homography_share):
    inputs, labels = [], []
    for _ in range(BATCH):
        seq, a, b = random_pair(rng, [homography] if rng.random() < homography_share else seqs)
        x, y, _ = pair_sample(rng, seq, a, b, TRAIN_KEYPOINTS, prior=rng.random() >= NO_PRIOR_SHARE)
        inputs.append(pad(x[:4], TRAIN_KEYPOINTS) + pad(x[4:], TRAIN_KEYPOINTS))
        labels.append(y)
    tensors = [torch.from_numpy(np.stack([i[k] for i in inputs])) for k in range(8)]
    return tensors, labels


def keep_most_similar(desc_a, desc_b, k):
    """Indices (sorted) of the k keypoints of each frame with the highest best dot product with
    the other frame: the Rust matcher's pruning (`ATTENDED_KEYPOINTS`)."""
    cos = desc_a @ desc_b.T
    best_a, best_b = cos.max(1), cos.max(0)
    ka, kb = min(k, len(best_a)), min(k, len(best_b))
    return np.sort(np.argsort(-best_a)[:ka]), np.sort(np.argsort(-best_b)[:kb])


@torch.no_grad()
def match_quality(net, val_pairs, prior: bool, keep=None):
    """Precision against the GT labels and the GT geometry (< 3 px from the epipolar line, or from
    the homography's transfer for warped pairs: `epipolar_precision`), recall over every GT
    match of the full pair, and matches per pair, on all keypoints of the validation pairs. With
    `keep`, only each frame's `keep` keypoints of `keep_most_similar` are matched, and the loss
    (whose labels are the full pair's) is left out."""
    losses, correct, gt_total, found, epi_ok = [], 0, 0, 0, 0
    for seq, a, b, seed in val_pairs:
        rng = np.random.default_rng(seed)
        x, y, (xa, xb) = pair_sample(rng, seq, a, b, None, prior)
        if keep is None:
            ia, ib = np.arange(len(xa)), np.arange(len(xb))
        else:
            ia, ib = keep_most_similar(x[2], x[6], keep)
        sub = [v[ia] for v in x[:4]] + [v[ib] for v in x[4:]]
        la = net(*[torch.from_numpy(np.ascontiguousarray(v))[None] for v in sub])
        if keep is None:
            losses.append(float(nll(la, [y])))
        m0 = extract_matches(la)[0][0].numpy()
        sel = np.nonzero(m0 >= 0)[0]
        pa, pb = ia[sel], ib[m0[sel]]
        gt = {(int(i), int(j)) for i, j in y[0]}
        correct += sum((int(i), int(j)) in gt for i, j in zip(pa, pb))
        found += len(pa)
        gt_total += len(gt)
        if len(pa):
            epi_ok += int((seq.geometric_error_px(a, b, xa[pa], xb[pb]) < 3.0).sum())
    rec = {
        "precision": correct / max(found, 1),
        "epipolar_precision": epi_ok / max(found, 1),
        "recall": correct / max(gt_total, 1),
        "matches_per_pair": found / len(val_pairs),
    }
    if keep is None:
        rec["loss"] = float(np.mean(losses))
    return rec


def validate(net, val_pairs, homography_pairs):
    """Selection stays on the synthetic pairs' loss (camera motion, as deployed), so runs with and
    without the homography source are chosen alike; the warped real pairs are reported beside."""
    net.eval()
    out = {("prior" if prior else "no_prior"): match_quality(net, val_pairs, prior) for prior in (False, True)}
    out["loss"] = 0.5 * (out["prior"]["loss"] + out["no_prior"]["loss"])
    out["homography"] = match_quality(net, homography_pairs, False)
    net.train()
    return out


def load_weights(net, path, config):
    """Loads a checkpoint's weights into `net` (built from `config`) and returns the checkpoint;
    a checkpoint of another network size is an error naming both."""
    ck = torch.load(path, weights_only=False)
    if ck.get("config", config) != config:
        raise SystemExit(f"{path} holds a {ck['config']} network, not {config}")
    net.load_state_dict(ck["model"])
    return ck


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="runs/matcher-data")
    ap.add_argument("--run-dir", default="runs/matcher")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--max-minutes", type=float, default=45)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--homography-share", type=float, default=HOMOGRAPHY_SHARE,
                    help="share of training pairs from the warped real frames")
    ap.add_argument("--init", help="start from this checkpoint's weights (a fine-tune: fresh optimiser, step 0)")
    ap.add_argument("--dim", type=int, default=DIM, help="attention width")
    ap.add_argument("--layers", type=int, default=LAYERS, help="rounds of self + cross attention")
    ap.add_argument("--heads", type=int, default=HEADS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    os.makedirs(args.run_dir, exist_ok=True)
    train_seqs = load_split(args.data, "train")
    val_seqs = load_split(args.data, "val")
    homography_train = HomographyPairs(args.data, "train")
    print(f"train: {len(train_seqs)} sequences, {sum(map(len, train_seqs))} frames, "
          f"{len(homography_train.H)} warped real pairs; val: {len(val_seqs)} sequences", flush=True)
    val_pairs, homography_val_pairs = validation_pairs(val_seqs, HomographyPairs(args.data, "val"))
    # The size travels with every checkpoint, so export and resume rebuild the same network.
    config = {"dim": args.dim, "layers": args.layers, "heads": args.heads}
    net = Matcher(**config)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    step, best = 0, float("inf")
    last = os.path.join(args.run_dir, "last.pt")
    if args.init and not (args.resume and os.path.exists(last)):
        load_weights(net, args.init, config)
    if args.resume and os.path.exists(last):
        ck = load_weights(net, last, config)
        opt.load_state_dict(ck["opt"])
        step, best = ck["step"], ck["best"]
    rng = np.random.default_rng(step + 1)
    log = open(os.path.join(args.run_dir, "log.jsonl"), "a")
    start = time.time()
    if step == 0:
        v = validate(net, val_pairs, homography_val_pairs)
        print(json.dumps({"step": 0, "val": v}), flush=True)
        log.write(json.dumps({"step": 0, "val": v}) + "\n")
    while step < args.steps and (time.time() - start) < args.max_minutes * 60:
        lr = args.lr * min(1.0, (step + 1) / args.warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * step / args.steps)))
        for g in opt.param_groups:
            g["lr"] = lr
        tensors, labels = batch(rng, train_seqs, homography_train, args.homography_share)
        loss = nll(net(*tensors), labels)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        step += 1
        if step % 25 == 0:
            rec = {"step": step, "loss": float(loss), "lr": lr, "minutes": (time.time() - start) / 60}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
        if step % args.val_every == 0 or step == args.steps:
            v = validate(net, val_pairs, homography_val_pairs)
            rec = {"step": step, "val": v}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
            ck = {"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "best": best, "config": config}
            if v["loss"] < best:
                best = v["loss"]
                ck["best"] = best
                torch.save(ck, os.path.join(args.run_dir, "best.pt"))
            torch.save(ck, last + ".tmp")
            os.replace(last + ".tmp", last)
        log.flush()
    v = validate(net, val_pairs, homography_val_pairs)
    ck = {"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "best": min(best, v["loss"]), "config": config}
    if v["loss"] < best:
        torch.save(ck, os.path.join(args.run_dir, "best.pt"))
    torch.save(ck, last)
    print(json.dumps({"step": step, "final_val": v}), flush=True)


if __name__ == "__main__":
    main()
