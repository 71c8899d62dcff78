#!/usr/bin/env bash
# The motion-prior regressor (`dashpose eval --mode regressor`, paper ablation 0) against the
# dashpose ransac mode, the shared peer (SIFT + PoseLib, SIFT + MAGSAC++) and a constant
# "drive straight ahead" prior (R = I, t = (0, 0, -1)), in ONE run, on the shared KITTI 06 pairs
# (clean and degraded) and on held-out synthetic sequences (KITTI 07-10 trajectories and a later
# stretch of the comma2k19 drive, rendered by training/regressor/data.py; never trained on).
# usage: bench/regressor_vs_peer.sh [SYNTH_SEQ_DIR...]
#        (default: training/runs/regressor-data/seq/1[1-5], the validation segments)
# RANSAC=0 leaves out the dashpose ransac rows (the regressor against the peer only, ~3x faster);
# DASHPOSE_REGRESSOR_MODEL=path runs another regressor export.
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/common.sh
seqs=("$shared/kitti_odom_06_f000-050" "$out/kitti06_degraded")
if [ $# -gt 0 ]; then seqs+=("$@"); else seqs+=(training/runs/regressor-data/seq/1[1-5]); fi
echo "| sequence | method | AUC@5 | AUC@10 | AUC@20 | median err (deg) | median rot / trans err (deg) | median ms/pair |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- |"
for seq in "${seqs[@]}"; do
  tag=$(echo "$seq" | tr '/' '_')
  target/release/dashpose eval --sequence "$seq" --mode regressor --json > "$out/regressor_$tag.json"
  rows=("dashpose regressor (prior alone)|$out/regressor_$tag.json")
  if [ "${RANSAC:-1}" != 0 ]; then
    target/release/dashpose eval --sequence "$seq" --mode ransac --json > "$out/ransac_$tag.json"
    rows+=("dashpose ransac (sift)|$out/ransac_$tag.json")
  fi
  $py ../shared/bench/peer_relpose.py "$seq" --methods sift+opencv_MAGSAC,sift+poselib > "$out/peer_$tag.json"
  $py - "$seq" "$out/peer_$tag.json" "${rows[@]}" <<'PY'
import json, sys
import numpy as np
seq, peer, *rows = sys.argv[1:]
name = seq.rstrip("/").split("/")[-1]
def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"
for row in rows:
    label, path = row.split("|")
    o = json.load(open(path))
    print(f"| {name} | {label} | {o['auc5']:.4f} | {o['auc10']:.4f} | {o['auc20']:.4f} | {fmt(o['median_err_deg'])} "
          f"| {fmt(o['median_rot_err_deg'])} / {fmt(o['median_trans_err_deg'])} | {o['ms_per_pair'].get('total', float('nan')):.1f} |")
for label, r in json.load(open(peer)).items():
    print(f"| {name} | peer {label} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | {r['median_err_deg']:.3f} | - "
          f"| {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} |")
# The constant prior: what "the car drives straight ahead" scores on the same pairs.
errs = []
for line in open(seq + "/pairs_gap5-13.txt"):
    v = line.split()
    T = np.array(list(map(float, v[3:15]))).reshape(3, 4)
    rot = np.degrees(np.arccos(np.clip((np.trace(T[:, :3]) - 1) / 2, -1, 1)))
    t = T[:, 3] / np.linalg.norm(T[:, 3])
    errs.append(max(rot, np.degrees(np.arccos(np.clip(-t[2], -1, 1)))))
e = np.sort(errs); rec = np.arange(1, len(e) + 1) / len(e)
def auc(th):
    i = np.searchsorted(e, th)
    x = np.r_[0, e[:i], th]; y = np.r_[0, rec[:i], rec[i - 1] if i else 0]
    return np.trapezoid(y, x) / th
print(f"| {name} | constant prior R=I, t=forward | {auc(5):.4f} | {auc(10):.4f} | {auc(20):.4f} | {np.median(e):.3f} | - | 0 |")
PY
done
