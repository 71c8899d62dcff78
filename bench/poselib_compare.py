#!/usr/bin/env python3
"""dashpose relpose vs PoseLib on the same synthetic correspondence files.

Writes seeded forward-moving street problems with `examples/write_synthetic_matches.rs` (the same
generator the Rust tests and benchmarks use), runs `dashpose relpose --json` and
`poselib.estimate_relative_pose` on every file with the same threshold, intrinsics and RANSAC
options, and prints AUC@5/10/20 (SuperGlue-style: error = max(rotation angle, translation-direction
angle), failures = infinite error) and median milliseconds per setting.

Timing is fair on both sides: dashpose's `ms` is the estimation time measured inside the process
(parsing, process start and JSON printing excluded); PoseLib's is `time.perf_counter()` around the
in-process call (it includes the small pybind11 conversion of the two point arrays). The two
estimators run alternately on each problem so that machine load affects both alike.

usage (from the crate root):
  python3 -m venv bench/.venv && bench/.venv/bin/pip install poselib numpy
  bench/.venv/bin/python bench/poselib_compare.py [--problems 100] [--seeds 1] [--settings 500:0,...]
"""
import argparse, json, os, subprocess, sys, time

import numpy as np
import poselib

# Seed of run s of problem i: i + SEED_STRIDE * s (s = 0 keeps the single-seed runs' seeds).
SEED_STRIDE = 1_000_003
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
THRESHOLDS_DEG = (5, 10, 20)


def pose_auc(errors, thresholds=THRESHOLDS_DEG):
    """SuperGlue's AUC (same as ../shared/bench/peer_relpose.py and crate::geometry::pose_auc)."""
    errors = np.sort(np.asarray(errors, dtype=float))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def pose_error_deg(R, t, R_gt, t_gt):
    cos = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1.0, 1.0)
    e_r = np.degrees(np.arccos(cos))
    n = np.linalg.norm(t) * np.linalg.norm(t_gt)
    e_t = np.degrees(np.arccos(np.clip(np.dot(t, t_gt) / max(n, 1e-12), -1.0, 1.0)))
    return max(e_r, e_t)


def target_dir():
    return os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))


def build():
    subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "dashpose",
                    "--example", "write_synthetic_matches"], cwd=ROOT, check=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", type=int, default=100, help="problems per setting")
    ap.add_argument("--settings", default="500:0,500:0.3,500:0.6,2000:0,2000:0.3,2000:0.6",
                    help="comma-separated N:outlier_ratio")
    ap.add_argument("--threshold", type=float, default=1.0, help="Sampson threshold, px")
    ap.add_argument("--max-iters", type=int, default=10000)
    ap.add_argument("--min-iters", type=int, default=100)
    ap.add_argument("--confidence", type=float, default=0.9999)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "out", "poselib"))
    ap.add_argument("--seeds", type=int, default=1,
                    help="RANSAC seeds per problem for both estimators (problem i, seed s runs with "
                         "seed i + 1000003 s); AUCs pool every run, and the spread of the per-seed "
                         "ΔAUC@5 shows how much of a difference is sampling luck")
    ap.add_argument("--no-build", action="store_true")
    args = ap.parse_args()

    if not args.no_build:
        build()
    dashpose = os.path.join(target_dir(), "release", "dashpose")
    writer = os.path.join(target_dir(), "release", "examples", "write_synthetic_matches")
    # PoseLib multiplies its adaptive trial count by dyn_num_trials_mult (default 3); dashpose uses
    # the plain formula, so 1.0 gives both the same stopping rule.
    ransac_opt = {"max_epipolar_error": args.threshold, "max_iterations": args.max_iters,
                  "min_iterations": args.min_iters, "success_prob": args.confidence,
                  "dyn_num_trials_mult": 1.0}

    rows = []
    for si, setting in enumerate(args.settings.split(",")):
        n_str, ratio_str = setting.split(":")
        n, ratio = int(n_str), float(ratio_str)
        folder = os.path.join(args.out, f"n{n}_o{int(round(ratio * 100))}")
        seed_base = 1_000_000 * (si + 1)
        subprocess.run([writer, folder, str(args.problems), str(n), str(ratio), str(seed_base)], check=True)
        problems = json.load(open(os.path.join(folder, "problems.json")))
        ours_err, ours_ms, ours_inl, pl_err, pl_ms, pl_inl = [], [], [], [], [], []
        ours_it, pl_it = [], []
        ours_seed_err = [[] for _ in range(args.seeds)]
        pl_seed_err = [[] for _ in range(args.seeds)]
        runs = [(i, p, s) for i, p in enumerate(problems) for s in range(args.seeds)]
        for i, p, s in runs:
            seed = i + SEED_STRIDE * s
            path = os.path.join(folder, p["file"])
            m = np.loadtxt(path, ndmin=2)
            R_gt = np.array(p["R"]).reshape(3, 3)
            t_gt = np.array(p["t"])
            fx, fy, cx, cy = p["K"]
            cam = {"model": "PINHOLE", "width": 1241, "height": 376, "params": [fx, fy, cx, cy]}

            cmd = [dashpose, "relpose", "--matches", path, "--intrinsics", f"{fx},{fy},{cx},{cy}",
                   "--threshold", str(args.threshold), "--max-iters", str(args.max_iters),
                   "--min-iters", str(args.min_iters), "--confidence", str(args.confidence),
                   "--seed", str(seed), "--json"]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode == 0:
                out = json.loads(res.stdout)
                R = np.array(out["R"]).reshape(3, 3)
                ours_err.append(pose_error_deg(R, np.array(out["t"]), R_gt, t_gt))
                ours_seed_err[s].append(ours_err[-1])
                ours_ms.append(out["ms"])
                ours_inl.append(out["inliers"])
                ours_it.append(out["iterations"])
            else:
                ours_err.append(np.inf)
                ours_seed_err[s].append(np.inf)
                print(f"dashpose failed on {path}: {res.stderr.strip()}", file=sys.stderr)

            opt = dict(ransac_opt, seed=seed)
            x1 = np.ascontiguousarray(m[:, :2])
            x2 = np.ascontiguousarray(m[:, 2:])
            t0 = time.perf_counter()
            pose, info = poselib.estimate_relative_pose(x1, x2, cam, cam, opt, {})
            pl_ms.append((time.perf_counter() - t0) * 1e3)
            pl_err.append(pose_error_deg(pose.R, np.asarray(pose.t), R_gt, t_gt))
            pl_seed_err[s].append(pl_err[-1])
            pl_inl.append(info["num_inliers"])
            pl_it.append(info["iterations"])

        ours_auc, pl_auc = pose_auc(ours_err), pose_auc(pl_err)
        seed_delta5 = [pose_auc(a)[0] - pose_auc(b)[0] for a, b in zip(ours_seed_err, pl_seed_err)]
        row = {
            "n": n, "outliers": ratio, "problems": len(problems), "seeds": args.seeds,
            "delta_auc5_per_seed": seed_delta5,
            "dashpose": {"auc": ours_auc, "median_ms": float(np.median(ours_ms)) if ours_ms else None,
                         "median_err_deg": float(np.median(ours_err)), "failures": int(np.sum(np.isinf(ours_err))),
                         "mean_inliers": float(np.mean(ours_inl)) if ours_inl else 0.0,
                         "mean_iterations": float(np.mean(ours_it)) if ours_it else 0.0},
            "poselib": {"auc": pl_auc, "median_ms": float(np.median(pl_ms)),
                        "median_err_deg": float(np.median(pl_err)), "failures": 0,
                        "mean_inliers": float(np.mean(pl_inl)),
                        "mean_iterations": float(np.mean(pl_it))},
        }
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)

    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump({"options": ransac_opt, "rows": rows}, f, indent=2)

    print("| N | outliers | dashpose AUC@5/10/20 | PoseLib AUC@5/10/20 | ΔAUC@5/10/20 | per-seed ΔAUC@5 min…max | dashpose median ms | PoseLib median ms | time ratio |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        a, b = r["dashpose"], r["poselib"]
        fmt = lambda v: "/".join(f"{x:.3f}" for x in v)
        delta = [x - y for x, y in zip(a["auc"], b["auc"])]
        ratio = a["median_ms"] / b["median_ms"] if a["median_ms"] else float("nan")
        print(f"| {r['n']} | {int(r['outliers'] * 100)} % | {fmt(a['auc'])} | {fmt(b['auc'])} | "
              f"{'/'.join(f'{d:+.3f}' for d in delta)} | "
              f"{min(r['delta_auc5_per_seed']):+.3f}…{max(r['delta_auc5_per_seed']):+.3f} | {a['median_ms']:.2f} | {b['median_ms']:.2f} | {ratio:.2f}× |")


if __name__ == "__main__":
    main()
