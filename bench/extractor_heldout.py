#!/usr/bin/env python3
"""Compares extractor models on held-out synthetic renders: `dashpose eval --features learned
--mode ransac --matcher mnn` per model and sequence, one table of AUC@5/10/20 and the mean.

  bench/.venv/bin/python bench/extractor_heldout.py --sequences /work/scratch/syn/s81* \\
      --models models/extractor.onnx training/runs/X/extractor.onnx [--limit 100] [--json OUT]

Held-out means: nothing about the models or their settings was chosen on these sequences' scores
before the comparison. The renders (extractor card, "Held-out synthetic renders"):
  dashpose synth --out s8101 --seed 8101 --frames 40   (and 8102; 8103 on KITTI 08's
  trajectory from frame 2000, 8104 on KITTI 09's from frame 1000), each plus a copy degraded by
  ../shared/bench/degrade.py.
`DASHPOSE_BIN` picks the binary (default target/release/dashpose); extra eval flags after `--`.
"""

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def evaluate(binary: str, model: str, sequence: str, limit: int, extra: list) -> dict:
    cmd = [binary, "eval", "--sequence", sequence, "--features", "learned", "--mode", "ransac",
           "--matcher", "mnn", "--limit", str(limit), "--json", *extra]
    env = dict(os.environ, DASHPOSE_EXTRACTOR_MODEL=os.path.abspath(model))
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    r = json.loads(out)
    return {k: r[k] for k in ("auc5", "auc10", "auc20", "failures", "match_precision", "matches_per_pair")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", nargs="+", required=True)
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--json", help="also write every number to this file")
    ap.add_argument("extra", nargs=argparse.REMAINDER, help="after --: more eval flags")
    args = ap.parse_args()
    extra = args.extra[1:] if args.extra[:1] == ["--"] else args.extra
    binary = os.environ.get("DASHPOSE_BIN", os.path.join(ROOT, "target", "release", "dashpose"))
    results = {}
    for model in args.models:
        rows = {os.path.basename(s.rstrip("/")): evaluate(binary, model, s, args.limit, extra) for s in args.sequences}
        mean = {k: sum(r[k] for r in rows.values()) / len(rows) for k in ("auc5", "auc10", "auc20")}
        results[model] = {"sequences": rows, "mean": mean}
        cells = "  ".join(f"{n} {r['auc5']:.3f}" for n, r in rows.items())
        print(f"{model}: mean AUC@5/10/20 {mean['auc5']:.3f} / {mean['auc10']:.3f} / {mean['auc20']:.3f}"
              f"  (AUC@5 {cells})", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"limit": args.limit, "extra": extra, "results": results}, f, indent=1)


if __name__ == "__main__":
    sys.exit(main())
