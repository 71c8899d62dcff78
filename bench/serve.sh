# Sourced by the service benchmarks (bench/service_load.sh, bench/service_estimators.sh): one
# `dashpose serve` (release binary) on a free loopback port with a fresh SQLite data directory and a
# back-office API key, stopped and removed on exit, and a poll of a job to its end.
#   serve_start PREFIX [SERVE_ARGS...]  sets bin, data, port, token, auth, server (WORKERS threads)
#   field NAME                          prints field NAME of the JSON object on stdin
#   wait_job JOB [POLL_SECONDS]         polls GET /jobs/JOB until it ends; prints its status
serve_start() {
  local prefix=$1
  shift
  bin=${CARGO_TARGET_DIR:-target}/release/dashpose
  data=$(mktemp -d "/tmp/$prefix.XXXXXX")
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
  token=$("$bin" keys create --back-office --data-dir "$data" 2>/dev/null)
  auth="Authorization: Bearer $token"
  "$bin" serve --listen "127.0.0.1:$port" --data-dir "$data" --workers "${WORKERS:-1}" "$@" \
    2>"$data/serve.log" &
  server=$!
  trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null; rm -rf "$data"' EXIT
  for _ in $(seq 100); do curl -fsS "127.0.0.1:$port/healthz" >/dev/null 2>&1 && break; sleep 0.1; done
}

field() { python3 -c "import json,sys; print(json.load(sys.stdin)[\"$1\"])"; }

wait_job() {
  local status
  while :; do
    status=$(curl -fsS -H "$auth" "127.0.0.1:$port/jobs/$1" | field status)
    case "$status" in succeeded|failed|canceled) echo "$status"; return ;; esac
    sleep "${2:-0.2}"
  done
}
