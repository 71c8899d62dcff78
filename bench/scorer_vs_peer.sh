#!/usr/bin/env bash
# The prior-aware hypothesis scorer (`dashpose eval --mode prior-scorer`, paper ablation 3) in the
# paper's ablation table, in ONE run, on the shared KITTI 06 pairs (clean and degraded) and on
# held-out synthetic sequences (KITTI 07-10 trajectories and a later comma2k19 stretch; the scorer
# trained on KITTI 00-05 trajectories only, see models/scorer.md), with the shared peer beside it:
#   0 regressor (the prior of the prior-scorer run: same pairs, same prior)
#   1 ransac (SIFT, mutual NN + ratio, LO-RANSAC MSAC at 1 px)
#   3 prior-scorer: 1000 six-point hypotheses, top 100 by inliers at 12.6 px², picked by
#     models/scorer.onnx, refined on its inliers
#   the same top-100 batch picked by MSAC and by inlier count, with the same refinement (so the
#   gain is the network's, not the refinement's)
#   peer: OpenCV SIFT + MAGSAC++, SIFT + PoseLib
# usage: [SYNTH_LIMIT=N] bench/scorer_vs_peer.sh [SYNTH_SEQ_DIR...]
#        (default: training/runs/regressor-data/seq/1[1-5]; SYNTH_LIMIT keeps the first N pairs of
#        each synthetic sequence, for dashpose and the peer alike; KITTI always runs all 378)
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/common.sh
bin=${CARGO_TARGET_DIR:-target}/release/dashpose
seqs=("$shared/kitti_odom_06_f000-050" "$out/kitti06_degraded")
if [ $# -gt 0 ]; then seqs+=("$@"); else seqs+=(training/runs/regressor-data/seq/1[1-5]); fi
echo "| sequence | method | AUC@5 | AUC@10 | AUC@20 | median err (deg) | low-confidence pairs (their median err) | median ms/pair: estimator / total |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- |"
for i in "${!seqs[@]}"; do
  seq=${seqs[$i]}
  limit=0
  [ "$i" -ge 2 ] && limit=${SYNTH_LIMIT:-0}
  tag=$(echo "$seq" | tr '/' '_')
  $bin eval --sequence "$seq" --mode ransac --matcher mnn --limit $limit --json > "$out/s_ransac_$tag.json"
  for pick in learned msac inliers; do
    $bin eval --sequence "$seq" --mode prior-scorer --matcher mnn --batch-pick $pick --limit $limit --json > "$out/s_${pick}_$tag.json"
  done
  peer_limit=()
  [ "$limit" -gt 0 ] && peer_limit=(--limit "$limit")
  $py ../shared/bench/peer_relpose.py "$seq" "${peer_limit[@]}" --methods sift+opencv_MAGSAC,sift+poselib > "$out/s_peer_$tag.json"
  $py - "$seq" "$out" "$tag" <<'PY'
import json, sys
import numpy as np
seq, out, tag = sys.argv[1:]
name = seq.rstrip("/").split("/")[-1] + f" ({len(json.load(open(f'{out}/s_ransac_{tag}.json'))['per_pair'])})"
def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"
def load(kind):
    return json.load(open(f"{out}/s_{kind}_{tag}.json"))
learned = load("learned")
p = learned["prior"]
print(f"| {name} | 0 regressor (prior alone) | {p['auc5']:.4f} | {p['auc10']:.4f} | {p['auc20']:.4f} | {fmt(p['median_err_deg'])} | - | {learned['ms_per_pair'].get('regressor', float('nan')):.1f} (regressor) |")
rows = (("1 ransac (sift, MSAC 1 px, LO)", "ransac"), ("3 prior-scorer (learned pick)", "learned"),
        ("same top-100, MSAC pick", "msac"), ("same top-100, inlier-count pick", "inliers"))
for label, kind in rows:
    o = load(kind)
    low = [q for q in o["per_pair"] if q["confidence"] < 0.5]
    low_err = [q["err_deg"] if q["err_deg"] is not None else float("inf") for q in low]
    low_s = f"{len(low)} ({np.median(low_err):.1f})" if (kind == "learned" and low) else ("0" if kind == "learned" else "-")
    print(f"| {name} | {label} | {o['auc5']:.4f} | {o['auc10']:.4f} | {o['auc20']:.4f} | {fmt(o['median_err_deg'])} "
          f"| {low_s} | {o['ms_per_pair'].get('ransac', float('nan')):.1f} / {o['ms_per_pair'].get('total', float('nan')):.1f} |")
for label, r in load("peer").items():
    print(f"| {name} | peer {label} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | {r['median_err_deg']:.3f} | - "
          f"| - / {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} |")
PY
done
