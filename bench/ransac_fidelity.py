#!/usr/bin/env python3
"""dashpose's RANSAC against PoseLib on the SAME correspondences, per feature stage.

For each sequence: `dashpose features` writes every frame's keypoints and descriptors (SIFT or
learned, as the pipeline computes them); mutual nearest neighbours + Lowe ratio (the stage's
default: SIFT 0.8, learned 0.9) on the detected positions (no NCC refinement: PoseLib only sees
points); then every pair's correspondences go to PoseLib (`estimate_relative_pose`, 1 px, as
../shared/bench/peer_relpose.py) and to `dashpose relpose` (1 px), once per dashpose binary given.
AUC@5/10/20 over the first --limit pairs; the error is the paper's max(rotation, translation
direction) angle, a failure is an infinite error.

  bench/.venv/bin/python bench/ransac_fidelity.py --sequences /work/scratch/syn/s81* \\
      --features learned --binary ours=target/release/dashpose [--binary other=PATH[:ENV=VAL]]

A binary spec `name=PATH:ENV=VAL` runs PATH with ENV=VAL set (experiment builds).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "bench"))
from peer_relpose import angle_err, load, pose_auc  # noqa: E402  (the peer's metric, verbatim)
from sift_compare import read_feat  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
RATIO = {"sift": 0.8, "learned": 0.9}


def mutual_ratio_matches(da: np.ndarray, db: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs: mutual nearest neighbours with d1 < ratio * d2 (unit descriptors)."""
    s = da @ db.T
    j = s.argmax(1)
    i_back = s.argmax(0)
    top2 = np.sort(s, axis=1)[:, -2:] if s.shape[1] >= 2 else np.c_[s, s]
    d1 = np.sqrt(np.maximum(2 - 2 * top2[:, 1], 0))
    d2 = np.sqrt(np.maximum(2 - 2 * top2[:, 0], 0))
    a = np.arange(len(da))
    keep = (i_back[j] == a) & (d1 < ratio * d2)
    return np.c_[a[keep], j[keep]]


def parse_binary(spec: str):
    name, rest = spec.split("=", 1)
    path, *env = rest.split(":")
    return name, path, dict(e.split("=", 1) for e in env)


def ours(binary, env, p0, p1, K, tmp):
    path = os.path.join(tmp, "m.txt")
    np.savetxt(path, np.c_[p0, p1], fmt="%.6f")
    k = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    r = subprocess.run([binary, "relpose", "--matches", path, "--intrinsics", k, "--json"],
                       env=dict(os.environ, **env), capture_output=True, text=True)
    if r.returncode != 0:
        return None
    j = json.loads(r.stdout)
    return np.array(j["R"]).reshape(3, 3), np.array(j["t"])


def poselib_pose(p0, p1, K):
    import poselib

    cam = {"model": "PINHOLE", "width": 2000, "height": 2000, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    pose, _ = poselib.estimate_relative_pose(p0, p1, cam, cam, {"max_epipolar_error": 1.0}, {})
    return pose.R, np.asarray(pose.t)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", nargs="+", required=True)
    ap.add_argument("--features", choices=["sift", "learned"], default="learned")
    ap.add_argument("--binary", action="append", required=True, help="name=PATH[:ENV=VAL]")
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--json", help="also write every number to this file")
    args = ap.parse_args()
    binaries = [parse_binary(b) for b in args.binary]
    extract = binaries[0][1]
    methods = ["poselib"] + [b[0] for b in binaries]
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seq in args.sequences:
            feat_dir = os.path.join(tmp, os.path.basename(seq.rstrip("/")))
            subprocess.run([extract, "features", "--images", os.path.join(seq, "images"), "--out", feat_dir,
                            "--features", args.features], check=True, capture_output=True)
            K, pairs = load(seq, os.path.join(seq, "pairs_gap5-13.txt"))
            errs = {m: [] for m in methods}
            for n0, n1, R_gt, t_gt in pairs[: args.limit]:
                (k0, d0), (k1, d1) = (read_feat(os.path.join(feat_dir, os.path.splitext(n)[0] + ".feat"))
                                      for n in (n0, n1))
                m = mutual_ratio_matches(d0, d1, RATIO[args.features])
                p0, p1 = k0[m[:, 0]], k1[m[:, 1]]
                for name in methods:
                    if len(p0) < 5:
                        r = None
                    elif name == "poselib":
                        r = poselib_pose(p0, p1, K)
                    else:
                        _, path, env = next(b for b in binaries if b[0] == name)
                        r = ours(path, env, p0, p1, K, tmp)
                    errs[name].append(np.inf if r is None else angle_err(r[0], r[1], R_gt, t_gt))
            name = os.path.basename(seq.rstrip("/"))
            table[name] = {m: pose_auc(e) for m, e in errs.items()}
            print(name, "  ".join(f"{m} {table[name][m][0]:.3f}" for m in methods), flush=True)
    mean = {m: [float(np.mean([table[s][m][k] for s in table])) for k in range(3)] for m in methods}
    for m in methods:
        print(f"{m}: mean AUC@5/10/20 {mean[m][0]:.3f} / {mean[m][1]:.3f} / {mean[m][2]:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"features": args.features, "limit": args.limit, "sequences": table, "mean": mean}, f, indent=1)


if __name__ == "__main__":
    main()
