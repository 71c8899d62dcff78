#!/usr/bin/env bash
# The paper's ablation table (Table III) in ONE run beside the shared peer (SIFT + MAGSAC++,
# SIFT + PoseLib), on the shared KITTI 06 pairs (clean and degraded) and on held-out synthetic
# sequences with moving vehicles (validation trajectories of training/matcher/data.py, degraded
# renders with 4 movers per 100 m; no learned stage trained on them):
#   0 regressor                 the motion prior alone
#   - mutual-NN + RANSAC        `--matcher mnn` (4000 SIFT keypoints), the classical floor
#   1 ransac                    learned matcher without prior (1024 SIFT keypoints) + LO-RANSAC
#   2 epi-ransac                learned matcher with the epipolar encoding + LO-RANSAC
#   3 prior-scorer              matcher without prior + the prior-aware scorer's pick of the top 100
#   4 full                      matcher with the epipolar encoding + the scorer
#   and prior-scorer / full with the same top-100 batch picked by MSAC (same refinement), so the
#   scorer's gain is the network's; and full with `--prior-fallback` (a pair the estimator fails
#   on is answered by its flagged prior, as the service does; the other rows count it infinite).
# ROWS="0 6 8" runs only those rows (indices into the list below; the peer always runs);
# DASHPOSE_BIN=path runs that binary instead of target/release/dashpose.
# Match precision = share of matches within 3 px (Sampson) of the GT epipolar geometry; moving =
# share of matches on moving vehicles (synthetic masks).
# usage: bench/ablation_vs_peer.sh [LIMIT] [SYNTH_SEQ_DIR...]
#        (default LIMIT 120 pairs per synthetic sequence, for dashpose and the peer alike;
#        sequences training/runs/matcher-data/seq/11d and 13d; KITTI always runs all 378 pairs)
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/common.sh
limit=${1:-120}
shift || true
synth=("$@")
[ ${#synth[@]} -gt 0 ] || synth=(training/runs/matcher-data/seq/11d training/runs/matcher-data/seq/13d)
runs=(
  "regressor|--mode regressor"
  "mutual-NN + RANSAC|--matcher mnn"
  "1 matcher, no prior + RANSAC|--mode ransac"
  "2 matcher, epipolar encoding + RANSAC|--mode epi-ransac"
  "3 matcher, no prior + scorer|--mode prior-scorer"
  "3 same batch, MSAC pick|--mode prior-scorer --batch-pick msac"
  "4 full (epipolar encoding + scorer)|--mode full"
  "4 same batch, MSAC pick|--mode full --batch-pick msac"
  "4 full + prior fallback|--mode full --prior-fallback"
)
rows=${ROWS:-${!runs[*]}}
# DASHPOSE_BIN: a copied release binary, so a rebuild during the run cannot swap it.
bin=${DASHPOSE_BIN:-target/release/dashpose}
echo "| sequence | method | AUC@5 | AUC@10 | AUC@20 | median err (deg) | failures (prior fallbacks) | match precision | on moving vehicles | matches/pair | matching ms | estimator ms | total ms/pair |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
for seq in "$shared/kitti_odom_06_f000-050" "$out/kitti06_degraded" "${synth[@]}"; do
  tag=$(echo "$seq" | tr '/' '_')
  lim=0
  case "$seq" in *training/*) lim=$limit ;; esac
  files=()
  for k in $rows; do
    label=${runs[$k]%%|*}
    flags=${runs[$k]#*|}
    # shellcheck disable=SC2086
    "$bin" eval --sequence "$seq" --limit "$lim" $flags --json > "$out/abl${k}_$tag.json"
    files+=("$label|$out/abl${k}_$tag.json")
  done
  $py ../shared/bench/peer_relpose.py "$seq" --limit "$lim" --methods sift+opencv_MAGSAC,sift+poselib > "$out/peer_$tag.json"
  $py - "$seq" "$out/peer_$tag.json" "${files[@]}" <<'PY'
import json, sys
seq, peer, *runs = sys.argv[1:]
name = seq.rstrip("/").split("/")[-1]
def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"
for run in runs:
    label, path = run.split("|")
    o = json.load(open(path))
    ms = o["ms_per_pair"]
    fails = f"{o['failures']} ({o.get('prior_fallbacks', 0)})"
    print(f"| {name} ({o['pairs']}) | {label} | {o['auc5']:.4f} | {o['auc10']:.4f} | {o['auc20']:.4f} "
          f"| {fmt(o['median_err_deg'])} | {fails} | {fmt(o['match_precision'])} | {fmt(o['moving_match_share'])} "
          f"| {o['matches_per_pair']:.0f} | {ms.get('matching', 0):.1f} | {ms.get('ransac', 0):.1f} | {ms.get('total', 0):.1f} |")
for label, r in json.load(open(peer)).items():
    print(f"| {name} | peer {label} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | {r['median_err_deg']:.3f} "
          f"| - | - | - | - | - | - | {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} |")
PY
done
