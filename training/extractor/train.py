"""Train the extractor on CPU with checkpoints and resume.

  python -m extractor.train --run-dir runs/main --max-minutes 70        # from training/
  python -m extractor.train --run-dir runs/main --max-minutes 70 --resume

Every step draws its batch from an RNG seeded by (seed, step), so a resumed run sees the same
data as an uninterrupted one. `ckpt.pt` is the latest state (model, optimiser, step, elapsed
seconds); `best.pt` the weights with the best validation matching accuracy @3 px.
"""

import argparse
import json
import math
import os
import time

import numpy as np
import torch

from .data import load_frames, make_pair, warp_points
from .infer import extract, mutual_nn
from .losses import descriptor_loss, detector_loss, homography_correspondences
from .model import Extractor
from .synthetic import load_sequences, make_synthetic_pair

VAL_PAIRS = 48
VAL_SEED = 12345
VAL_MAX_KP = 500
MATCH_PX = 3.0


ANCHOR_KEYPOINTS = 256  # teacher keypoints per pair in the descriptor loss (plus random points)


def batch(rng, gen, frames, seqs, synthetic_share, n, h, w, strength, n_random):
    """n training pairs: homographic pairs of real frames, and with probability synthetic_share
    each a 3D-motion pair of the synthetic sequences `seqs`. With synthetic_share 0 no extra random
    number is drawn, so the homographic-only recipe sees the data it always saw."""
    synthetic = [synthetic_share > 0 and rng.uniform() < synthetic_share for _ in range(n)]
    pairs = [make_synthetic_pair(rng, seqs, h, w, strength, n_random) if s else make_pair(rng, frames, h, w, strength)
             for s in synthetic]
    img = lambda k: torch.from_numpy(np.stack([p[k] for p in pairs])).float()[:, None] / 255.0
    pa, pb = [], []
    for p in pairs:
        if "H" in p:
            a, b = homography_correspondences(torch.from_numpy(p["H"]), torch.from_numpy(p["kp_a"][:ANCHOR_KEYPOINTS]),
                                              n_random, w, h, gen)
        else:
            a = torch.from_numpy(np.r_[p["kp_a"][:ANCHOR_KEYPOINTS], p["rnd_a"]])
            b = torch.from_numpy(np.r_[p["kp_b"][:ANCHOR_KEYPOINTS], p["rnd_b"]])
        pa.append(a), pb.append(b)
    return {
        "a": img("a"),
        "b": img("b"),
        "label_a": torch.from_numpy(np.stack([p["label_a"] for p in pairs])),
        "label_b": torch.from_numpy(np.stack([p["label_b"] for p in pairs])),
        "pa": pa,
        "pb": pb,
        "synthetic": sum(synthetic),
    }


def validate(net, val_pairs):
    """MNN matching accuracy @3 px and repeatability @3 px with the network's own keypoints."""
    net.eval()
    mma, rep = [], []
    for p in val_pairs:
        ka, _, da = extract(net, p["a"], VAL_MAX_KP)
        kb, _, db = extract(net, p["b"], VAL_MAX_KP)
        if len(ka) == 0 or len(kb) == 0:
            mma.append(0.0), rep.append(0.0)
            continue
        wa = warp_points(p["H"].astype(np.float64), ka.astype(np.float64))
        m = mutual_nn(da, db)
        err = np.linalg.norm(wa[m[:, 0]] - kb[m[:, 1]], axis=1) if len(m) else np.zeros(0)
        mma.append(float((err < MATCH_PX).mean()) if len(m) else 0.0)
        d = np.linalg.norm(wa[:, None] - kb[None], axis=2).min(1)
        rep.append(float((d < MATCH_PX).mean()))
    net.train()
    return float(np.mean(mma)), float(np.mean(rep))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--frames-dir", default="runs/frames")
    ap.add_argument("--steps", type=int, default=3000, help="schedule length (cosine decay)")
    ap.add_argument("--max-minutes", type=float, default=72.0, help="total wall budget incl. resumes")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--desc-weight", type=float, default=1.0)
    ap.add_argument("--random-points", type=int, default=128)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--synthetic-share", type=float, default=0.0,
                    help="probability that a pair is a 3D-motion pair of `dashpose synth` sequences")
    ap.add_argument("--synthetic-dir", default="runs/synth", help="rendered once, reused (extractor.synthetic)")
    # One thread: on the shared 2-core machine (load ~7, nice 19) a 2-thread step measured 3-4x
    # slower than a 1-thread step, because every parallel region waits for a descheduled thread.
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    os.makedirs(args.run_dir, exist_ok=True)
    train_frames = load_frames(args.frames_dir, "train")
    val_frames = load_frames(args.frames_dir, "val")
    seqs = load_sequences(args.synthetic_dir, args.frames_dir) if args.synthetic_share > 0 else []
    vrng = np.random.default_rng(VAL_SEED)
    val_pairs = [make_pair(vrng, val_frames, args.height, args.width) for _ in range(VAL_PAIRS)]
    print(f"train frames {len(train_frames)}, val frames {len(val_frames)}, synthetic sequences {len(seqs)}",
          flush=True)

    net = Extractor()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    step, elapsed, best = 0, 0.0, -1.0
    ckpt_path = os.path.join(args.run_dir, "ckpt.pt")
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, weights_only=False)
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step, elapsed, best = ck["step"], ck["elapsed"], ck["best"]
        print(f"resumed at step {step}, {elapsed / 60:.1f} min elapsed, best {best:.3f}", flush=True)

    def lr_at(s):
        # Cosine over whichever runs out first, steps or wall budget, so the run always anneals.
        warm = 150
        if s < warm:
            return args.lr * (s + 1) / warm
        progress = max((s - warm) / max(1, args.steps - warm), elapsed / (args.max_minutes * 60))
        return args.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    def save(path, extra=None):
        torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "elapsed": elapsed,
                    "best": best, "args": vars(args), **(extra or {})}, path + ".tmp")
        os.replace(path + ".tmp", path)

    log = open(os.path.join(args.run_dir, "log.jsonl"), "a")
    t_last = time.time()
    net.train()
    while step < args.steps and elapsed < args.max_minutes * 60:
        rng = np.random.default_rng([args.seed, step])
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + step)
        # Degradation strength ramps in over the first 500 steps: clean structure first.
        strength = min(1.0, 0.3 + step / 500)
        b = batch(rng, gen, train_frames, seqs, args.synthetic_share, args.batch, args.height, args.width, strength,
                  args.random_points)
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        logits, desc = net(torch.cat([b["a"], b["b"]]))
        n = args.batch
        l_det = detector_loss(logits, torch.cat([b["label_a"], b["label_b"]]))
        l_desc, acc = descriptor_loss(desc[:n], desc[n:], b["pa"], b["pb"])
        loss = l_det + args.desc_weight * l_desc
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        now = time.time()
        elapsed += now - t_last
        t_last = now
        if step % 25 == 0:
            rec = {"step": step, "min": round(elapsed / 60, 2), "loss": round(loss.item(), 4),
                   "det": round(l_det.item(), 4), "desc": round(l_desc.item(), 4), "acc": round(acc.item(), 3),
                   "lr": lr_at(step)}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
        if step % args.val_every == 0 or step >= args.steps or elapsed >= args.max_minutes * 60:
            mma, rep = validate(net, val_pairs)
            rec = {"step": step, "min": round(elapsed / 60, 2), "val_mma3": round(mma, 4), "val_rep3": round(rep, 4)}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if mma > best:
                best = mma
                torch.save({"model": net.state_dict(), "step": step, "val_mma3": mma, "val_rep3": rep,
                            "elapsed": elapsed, "args": vars(args)}, os.path.join(args.run_dir, "best.pt"))
            save(ckpt_path)
    save(ckpt_path)
    print(f"done at step {step}, {elapsed / 60:.1f} min, best val mma3 {best:.3f}", flush=True)


if __name__ == "__main__":
    main()
