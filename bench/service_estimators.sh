#!/usr/bin/env bash
# The per-job pipeline choice measured THROUGH THE SERVICE (not eval), beside the shared peer, in
# ONE run: starts `dashpose serve` (release build, fresh SQLite data directory, WORKERS compute
# threads, default 1) on a loopback port, then for the shared KITTI 06 frames, clean and degraded
# (bench/common.sh makes the degraded copy with ../shared/bench/degrade.py), uploads the 51 frames
# as a zip with the sequence's poses.txt as ground_truth, its calib.txt intrinsics and the pair
# plan {min_gap: 5, max_gap: MAX_GAP, stride: 1} (MAX_GAP 13, the default: exactly the 378 pairs of
# pairs_gap5-13.txt; a smaller one for a quick check, the peer then gets the same subset), once per
# pipeline choice (COMBOS, default "sift+guided sift+full"; add learned+guided when time allows),
# one job at a time,
# and waits for each job. Per job it reports AUC@5/10/20 from GET /jobs/{id}/metrics, the median
# over pairs of the pair stages' ms (regressor, matching, guided re-matching, RANSAC or scorer;
# read from the stored pair records, which the API does not serve), the feature stage's ms per
# frame (features + prior map, from the job's stage timings) and upload → done seconds. Then
# ../shared/bench/peer_relpose.py (OpenCV SIFT + MAGSAC++, SIFT + PoseLib) on the same frames
# and pairs. Prints a markdown table and the machine's load; raw JSON goes to bench/out/.
#   bench/service_estimators.sh
#   COMBOS="sift+guided sift+full learned+guided" WORKERS=1 bench/service_estimators.sh
#   MAX_GAP=5 COMBOS=sift+full bench/service_estimators.sh      (quick check: 46 pairs)
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/common.sh
combos=${COMBOS:-sift+guided sift+full}
max_gap=${MAX_GAP:-13}
source bench/serve.sh
serve_start dashpose-estimators
echo "load before: $(cut -d' ' -f1-3 /proc/loadavg) ($(nproc) cores)"
rows=()
for variant in clean degraded; do
  seq=$shared/kitti_odom_06_f000-050
  [ "$variant" = degraded ] && seq=$out/kitti06_degraded
  zip=$data/frames_$variant.zip
  $py - "$seq/images" "$zip" <<'PY'
import os, sys, zipfile
images, out = sys.argv[1:]
with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
    for name in sorted(os.listdir(images)):
        z.write(os.path.join(images, name), name)
PY
  read -r fx fy cx cy _ < "$seq/calib.txt"
  for combo in $combos; do
    features=${combo%+*}
    estimator=${combo#*+}
    meta="{\"intrinsics\":{\"fx\":$fx,\"fy\":$fy,\"cx\":$cx,\"cy\":$cy},\"pairs\":{\"min_gap\":5,\"max_gap\":$max_gap,\"stride\":1},\"features\":\"$features\",\"estimator\":\"$estimator\"}"
    start=$(date +%s.%N)
    created=$(curl -fsS -H "$auth" -F "frames=@$zip" -F "metadata=$meta" -F "ground_truth=@$seq/poses.txt" \
      "127.0.0.1:$port/clips")
    job=$(echo "$created" | field job_id)
    status=$(wait_job "$job" 0.5)
    end=$(date +%s.%N)
    tag=${variant}_${features}_${estimator}
    curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$job" > "$out/service_job_$tag.json"
    curl -fsS -H "$auth" "127.0.0.1:$port/clips/$(echo "$created" | field clip_id)" > "$out/service_clip_$tag.json"
    curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$job/metrics" > "$out/service_metrics_$tag.json" || echo '{}' > "$out/service_metrics_$tag.json"
    rows+=("$variant|$combo|$job|$(python3 -c "print(f'{$end-$start:.1f}')")|$tag")
    echo "  $variant $combo: $status, $(cut -d' ' -f1-3 /proc/loadavg) load" >&2
  done
  awk -v g="$max_gap" '$3 <= g' "$seq/pairs_gap5-13.txt" > "$data/pairs_$variant.txt"
  $py ../shared/bench/peer_relpose.py "$seq" --pairs "$data/pairs_$variant.txt" \
    --methods sift+opencv_MAGSAC,sift+poselib > "$out/peer_service_$variant.json"
done
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)"
$py - "$data" "$out" "${rows[@]}" <<'PY'
import glob, json, sqlite3, statistics, sys, uuid
data, out, *rows = sys.argv[1:]
db = sqlite3.connect(glob.glob(f"{data}/*.db")[0])
PREPARE = ("features", "prior_map")
print("| frames | pipeline | AUC@5 | AUC@10 | AUC@20 | failures | median pair ms | feature ms/frame | upload → done s |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
peers_done = set()
for row in rows:
    variant, combo, job, seconds, tag = row.split("|")
    view = json.load(open(f"{out}/service_job_{tag}.json"))
    m = json.load(open(f"{out}/service_metrics_{tag}.json"))
    jid = uuid.UUID(job)
    records = [json.loads(r) for (r,) in db.execute(
        "SELECT result FROM pair_results WHERE job_id = ? OR job_id = ?", (jid.bytes, str(jid)))]
    pair_ms = [sum(ms for _, ms in r["timings"]) for r in records]
    med = statistics.median(pair_ms) if pair_ms else float("nan")
    frames = json.load(open(f"{out}/service_clip_{tag}.json"))["frame_count"] or 1
    feat = sum(view["timings"].get(s, 0.0) for s in PREPARE) / frames
    if view["status"] != "succeeded":
        print(f"| KITTI 06 {variant} | service {combo} | {view['status']}: {view['error']} | | | | | | {seconds} |")
        continue
    print(f"| KITTI 06 {variant} | service {combo} | {m['auc5']:.4f} | {m['auc10']:.4f} | {m['auc20']:.4f} "
          f"| {m['failures']}/{m['pairs']} | {med:.1f} | {feat:.1f} | {seconds} |")
    json.dump({"job": view, "pair_ms": pair_ms}, open(f"{out}/service_pairs_{tag}.json", "w"))
for variant in ("clean", "degraded"):
    for name, r in json.load(open(f"{out}/peer_service_{variant}.json")).items():
        print(f"| KITTI 06 {variant} | peer {name} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} | - "
              f"| {1000 * r['median_s_per_pair_incl_2_extractions']:.1f} (incl. 2 extractions) | - | - |")
PY
