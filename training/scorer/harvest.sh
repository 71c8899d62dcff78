#!/usr/bin/env bash
# The scorer's training data as committed in models/scorer.md (run from the repository root):
# degraded renders with many moving vehicles (d0-d3, training trajectories KITTI 00-05 only; 07-10
# are held out and 06 holds the test frames), then `dashpose harvest` on the regressor's rendered
# sequences 00-05 and 09 (every 3rd pair) and on d0-d2 (every 2nd pair).
# usage: training/scorer/harvest.sh [DASHPOSE_BINARY]   (REGRESSOR_SEQ overrides the sequence root;
# MATCHER=learned harvests the learned matcher's matches with the epipolar encoding, what
# `eval --mode full` estimates from, into training/runs/scorer-learned; SCORER_RUN=DIR writes
# there instead, so a new harvest does not mix with an old one)
set -euo pipefail
B=${1:-target/release/dashpose}
SEQ=${REGRESSOR_SEQ:-training/runs/regressor-data/seq}
P=${DASHPOSE_DATA:-../shared/data}/kitti_odom_gt_poses/poses
MATCHER=${MATCHER:-mnn}
R=${SCORER_RUN:-training/runs/scorer$([ "$MATCHER" = mnn ] || echo "-$MATCHER")}
mkdir -p $R/synth
synth() { $B synth --out $R/synth/$1 --trajectory $P/$2.txt --start-frame $3 --frames 60 --size 640x194 --seed $4 "${@:5}"; }
synth d0 05 1200 501 --degrade 0.6 --movers 5 --leading-vehicle 0.9
synth d1 00 2000 502 --degrade 0.8 --movers 5 --leading-vehicle 0.9
synth d2 03 300 503 --degrade 0.4 --movers 6 --leading-vehicle 0.9 --buildings 0.95
synth d3 04 100 504 --degrade 0.7 --movers 4 --leading-vehicle 0.7
for s in 00 01 02 03 04 05 09; do $B harvest --sequence $SEQ/$s --out $R/seq$s --every 3 --matcher $MATCHER; done
for s in d0 d1 d2; do $B harvest --sequence $R/synth/$s --out $R/$s --every 2 --matcher $MATCHER; done
