#!/usr/bin/env bash
# Service benchmark (not a test): starts `dashpose serve` (release build) on a loopback port with a
# fresh SQLite data directory and a back-office API key, uploads one frame archive and waits for its
# job (upload → done), queues BACKLOG (default 8) more uploads of it so the workers are busy, then
# from this second process loads, with wrk and the key:
#   1. `GET /jobs/{id}/poses` of the finished job while the workers run the backlog (its answer
#      is cached: a succeeded job never changes);
#   1b. with BACKLOG > 0, `GET /jobs/{id}/poses` of the first backlog job once it is running with
#      at least RUNNING_MIN_DONE (default 50) of its progress done (uncached: decoded per request);
#   2. `POST /clips` (the same archive, a new job each time) while the workers run.
# Bounded: WRK_SECONDS (default 10) per phase, WRK_CONNECTIONS (default 16) for reads and
# WRK_POST_CONNECTIONS (default 4) for uploads, on WRK_THREADS (default 2), loopback only.
# The server runs with --max-uploads-per-key 64 so the per-key cap (429) does not shape phase 2.
#   bench/service_load.sh path/to/frames.zip '{"intrinsics":{"hfov_deg":90}}'
# Prints upload → done seconds, the job's stage timings, and wrk's requests/s, latency percentiles
# (p50, p99) and non-2xx counts per phase. Needs wrk (apt-get install wrk), curl and python3.
set -euo pipefail
cd "$(dirname "$0")/.."
clip=${1:?usage: bench/service_load.sh FRAMES.zip|VIDEO METADATA_JSON}
meta=${2:-'{"intrinsics":{"hfov_deg":90}}'}
part=frames
case "$clip" in *.mp4|*.mov|*.mkv|*.avi) part=video ;; esac
command -v wrk >/dev/null || { echo "wrk is missing: apt-get install wrk" >&2; exit 2; }
cargo build --release --quiet --bin dashpose
source bench/serve.sh
serve_start dashpose-bench --max-uploads-per-key 64
upload() { curl -fsS -H "$auth" -F "$part=@$clip" -F "metadata=$meta" "127.0.0.1:$port/clips"; }
start=$(date +%s.%N)
job=$(upload | field job_id)
status=$(wait_job "$job")
end=$(date +%s.%N)
echo "job $job: $status, upload → done $(python3 -c "print(f'{$end-$start:.2f}')") s"
curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$job" | python3 -c 'import json,sys; j=json.load(sys.stdin); print("progress", j["progress"], "timings ms", j["timings"], "error", j["error"])'
running=
for _ in $(seq "${BACKLOG:-8}"); do
  id=$(upload | field job_id)
  running=${running:-$id}
done
echo "== phase 1: GET /jobs/{id}/poses while the workers run a backlog of ${BACKLOG:-8} jobs"
wrk -t"${WRK_THREADS:-2}" -c"${WRK_CONNECTIONS:-16}" -d"${WRK_SECONDS:-10}s" --latency \
  -H "$auth" "http://127.0.0.1:$port/jobs/$job/poses"
if [ -n "$running" ]; then
  for _ in $(seq 600); do
    state=$(curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$running" |
      python3 -c 'import json,sys; j=json.load(sys.stdin); print(j["status"], j["progress"]["done"], j["progress"]["total"])')
    read -r st done_n _ <<<"$state"
    [ "$st" = running ] && [ "$done_n" -ge "${RUNNING_MIN_DONE:-50}" ] && break
    case "$st" in succeeded|failed|canceled) break ;; esac
    sleep 0.2
  done
  echo "== phase 1b: GET /jobs/{id}/poses of a running backlog job (status, done, total at the start: $state)"
  wrk -t"${WRK_THREADS:-2}" -c"${WRK_CONNECTIONS:-16}" -d"${WRK_SECONDS:-10}s" --latency \
    -H "$auth" "http://127.0.0.1:$port/jobs/$running/poses"
  curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$running" |
    python3 -c 'import json,sys; j=json.load(sys.stdin); print("after phase 1b:", j["status"], j["progress"])'
fi
# The multipart body of phase 2, built once; wrk sends it as is.
boundary=dashpose-bench-boundary
python3 - "$clip" "$meta" "$part" "$boundary" >"$data/body.bin" <<'PY'
import sys
clip, meta, part, b = sys.argv[1:5]
out = sys.stdout.buffer
for name, data in ((part, open(clip, "rb").read()), ("metadata", meta.encode())):
    out.write(f'--{b}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}"\r\n'
              f'Content-Type: application/octet-stream\r\n\r\n'.encode())
    out.write(data + b"\r\n")
out.write(f"--{b}--\r\n".encode())
PY
cat >"$data/post.lua" <<LUA
local f = io.open("$data/body.bin", "rb")
wrk.method = "POST"
wrk.body = f:read("*a")
f:close()
wrk.headers["Content-Type"] = "multipart/form-data; boundary=$boundary"
wrk.headers["Authorization"] = "Bearer $token"
LUA
echo "== phase 2: POST /clips ($(stat -c %s "$data/body.bin") bytes each) while the workers run"
wrk -t"${WRK_THREADS:-2}" -c"${WRK_POST_CONNECTIONS:-4}" -d"${WRK_SECONDS:-10}s" --latency \
  -s "$data/post.lua" "http://127.0.0.1:$port/clips"
