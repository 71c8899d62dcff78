#!/usr/bin/env bash
# The learned matcher (paper III-B) in ONE run beside the shared peer (SIFT + PoseLib, SIFT +
# MAGSAC++): mutual-NN (`--matcher mnn`, 4000 SIFT keypoints), the matcher without prior
# (`--mode ransac`, ablation 1) and with the epipolar encoding (`--mode epi-ransac`, ablation 2;
# 1024 SIFT keypoints each), on the shared KITTI 06 pairs (clean and degraded) and on held-out
# synthetic sequences with moving vehicles (validation trajectories of training/matcher/data.py,
# degraded renders with 4 movers per 100 m; never trained on). Match precision = share of matches
# within 3 px (Sampson) of the GT epipolar geometry; moving = share on moving vehicles.
# usage: bench/matcher_vs_peer.sh [LIMIT] [SYNTH_SEQ_DIR...]
#        (default LIMIT 200 pairs per synthetic sequence; sequences training/runs/matcher-data/seq/1[135]d)
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/common.sh
limit=${1:-200}
shift || true
synth=("$@")
[ ${#synth[@]} -gt 0 ] || synth=(training/runs/matcher-data/seq/11d training/runs/matcher-data/seq/13d training/runs/matcher-data/seq/15d)
echo "| sequence | method | AUC@5 | AUC@10 | AUC@20 | match precision | on moving vehicles | matches/pair | matching ms | total ms/pair |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
for seq in "$shared/kitti_odom_06_f000-050" "$out/kitti06_degraded" "${synth[@]}"; do
  tag=$(echo "$seq" | tr '/' '_')
  lim=0
  case "$seq" in *training/*) lim=$limit ;; esac
  target/release/dashpose eval --sequence "$seq" --limit "$lim" --matcher mnn --json > "$out/mnn_$tag.json"
  target/release/dashpose eval --sequence "$seq" --limit "$lim" --mode ransac --json > "$out/matcher_$tag.json"
  target/release/dashpose eval --sequence "$seq" --limit "$lim" --mode epi-ransac --json > "$out/epi_$tag.json"
  $py ../shared/bench/peer_relpose.py "$seq" --limit "$lim" --methods sift+opencv_MAGSAC,sift+poselib > "$out/peer_$tag.json"
  $py - "$seq" "$out/mnn_$tag.json" "$out/matcher_$tag.json" "$out/epi_$tag.json" "$out/peer_$tag.json" <<'PY'
import json, sys
seq, mnn, mat, epi, peer = sys.argv[1:]
name = seq.rstrip("/").split("/")[-1]
def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"
rows = (("dashpose mutual-NN + RANSAC", mnn), ("dashpose matcher, no prior + RANSAC", mat),
        ("dashpose matcher, epipolar encoding + RANSAC", epi))
for label, path in rows:
    o = json.load(open(path))
    ms = o["ms_per_pair"]
    print(f"| {name} ({o['pairs']}) | {label} | {o['auc5']:.4f} | {o['auc10']:.4f} | {o['auc20']:.4f} "
          f"| {fmt(o['match_precision'])} | {fmt(o['moving_match_share'])} | {o['matches_per_pair']:.0f} "
          f"| {ms.get('matching', 0):.1f} | {ms.get('total', 0):.1f} |")
for label, r in json.load(open(peer)).items():
    print(f"| {name} | peer {label} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | - | - | - | - "
          f"| {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} |")
PY
done
