#!/usr/bin/env bash
# Service benchmark (not a test): starts `dashpose serve` (release build) on a loopback port with a
# fresh SQLite data directory, uploads one frame archive, waits for its job, then loads
# `GET /jobs/{id}/poses` with wrk from this second process. Bounded: WRK_SECONDS (default 10) at
# WRK_CONNECTIONS (default 16) on WRK_THREADS (default 2), loopback only.
#   bench/service_load.sh path/to/frames.zip '{"intrinsics":{"hfov_deg":90}}'
# Prints upload → done seconds, the job's stage timings, and wrk's requests/s and latency
# percentiles (p99 included). Needs wrk (apt-get install wrk) and curl.
set -euo pipefail
cd "$(dirname "$0")/.."
clip=${1:?usage: bench/service_load.sh FRAMES.zip|VIDEO METADATA_JSON}
meta=${2:-'{"intrinsics":{"hfov_deg":90}}'}
part=frames
case "$clip" in *.mp4|*.mov|*.mkv|*.avi) part=video ;; esac
command -v wrk >/dev/null || { echo "wrk is missing: apt-get install wrk" >&2; exit 2; }
cargo build --release --quiet --bin dashpose
data=$(mktemp -d /tmp/dashpose-bench.XXXXXX)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
target/release/dashpose serve --listen "127.0.0.1:$port" --data-dir "$data" --workers "${WORKERS:-1}" 2>"$data/serve.log" &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null; rm -rf "$data"' EXIT
for _ in $(seq 100); do curl -fsS "127.0.0.1:$port/healthz" >/dev/null 2>&1 && break; sleep 0.1; done
start=$(date +%s.%N)
job=$(curl -fsS -F "$part=@$clip" -F "metadata=$meta" "127.0.0.1:$port/clips" | python3 -c 'import json,sys; print(json.load(sys.stdin)["job_id"])')
while :; do
  status=$(curl -fsS "127.0.0.1:$port/jobs/$job" | python3 -c 'import json,sys; print(json.load(sys.stdin)["status"])')
  case "$status" in succeeded|failed|canceled) break ;; esac
  sleep 0.2
done
end=$(date +%s.%N)
echo "job $job: $status, upload → done $(python3 -c "print(f'{$end-$start:.2f}')") s"
curl -fsS "127.0.0.1:$port/jobs/$job" | python3 -c 'import json,sys; j=json.load(sys.stdin); print("progress", j["progress"], "timings ms", j["timings"], "error", j["error"])'
wrk -t"${WRK_THREADS:-2}" -c"${WRK_CONNECTIONS:-16}" -d"${WRK_SECONDS:-10}s" --latency "http://127.0.0.1:$port/jobs/$job/poses"
