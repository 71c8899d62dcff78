#!/usr/bin/env bash
# Relative-pose accuracy of `dashpose eval` against the shared peer (OpenCV SIFT + MAGSAC++ and
# SIFT + PoseLib) on the shared KITTI 06 pairs, clean and degraded, in ONE run so the numbers are
# comparable. Prints a markdown table; raw JSON goes to bench/out/.
# usage: bench/kitti_vs_peer.sh [MODE] [FEATURES]      (defaults: ransac sift)
# DASHPOSE_BIN=path runs that binary (a copy, so a rebuild during the run cannot swap it).
# MATCHER=learned|mnn (default mnn: mutual NN + the 0.8 ratio test, the classical
# baseline this bench measures extractors with; the learned matcher was trained on SIFT only).
# EVAL_ARGS="..." adds eval flags (e.g. --no-refine); they label the row and the JSON file.
set -euo pipefail
cd "$(dirname "$0")/.."
mode=${1:-ransac}
features=${2:-sift}
source bench/common.sh
bin=${DASHPOSE_BIN:-target/release/dashpose}
matcher=${MATCHER:-mnn}
extra=${EVAL_ARGS:-}
tag=$(printf '%s' "$extra" | tr -c 'a-zA-Z0-9.' '_')
seq_clean=$shared/kitti_odom_06_f000-050
echo "| sequence | method | AUC@5 | AUC@10 | AUC@20 | failures | median err (deg) | median ms/pair |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- |"
for variant in clean degraded; do
  seq=$seq_clean
  [ "$variant" = degraded ] && seq=$out/kitti06_degraded
  ours=$out/dashpose_${mode}_${features}${tag:+_$tag}_$variant.json
  # shellcheck disable=SC2086 # EVAL_ARGS is a list of flags
  "$bin" eval --sequence "$seq" --mode "$mode" --features "$features" --matcher "$matcher" $extra --json \
    > "$ours"
  $py ../shared/bench/peer_relpose.py "$seq" --methods sift+opencv_MAGSAC,sift+poselib \
    > "$out/peer_$variant.json"
  $py - "$variant" "$mode" "$features" "$ours" "$out/peer_$variant.json" "$extra" <<'PY'
import json, sys
variant, mode, features, ours, peer, extra = sys.argv[1:]
o = json.load(open(ours))
print(f"| KITTI 06 {variant} | dashpose {mode} ({features}, {o['matcher']}{', ' + extra if extra else ''}) | {o['auc5']:.4f} | {o['auc10']:.4f} | {o['auc20']:.4f} "
      f"| {o['failures']}/{o['pairs']} | {o['median_err_deg'] if o['median_err_deg'] is None else round(o['median_err_deg'], 3)} "
      f"| {o['ms_per_pair'].get('total', float('nan')):.1f} |")
for name, r in json.load(open(peer)).items():
    print(f"| KITTI 06 {variant} | peer {name} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | - "
          f"| {r['median_err_deg']:.3f} | {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} |")
PY
done
