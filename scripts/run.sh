#!/usr/bin/env bash
# The run command: provisions the machine, builds the release binary and starts the service on its
# embedded default (SQLite + blobs under ./work-local/data, http://127.0.0.1:8080). Extra arguments
# go to `dashpose serve`. On first start (no back-office key in the database yet) it creates one and
# prints its token once: every API call but the health/docs routes needs a key (README, "API keys").
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/provision.sh
cargo build --release --quiet
data_dir="${DASHPOSE_DATA_DIR:-work-local/data}"
token=$(target/release/dashpose keys create --back-office --if-none --label bootstrap --data-dir "$data_dir")
if [ -n "$token" ]; then
  echo "first start: back-office API key (shown once, store it): $token" >&2
fi
exec target/release/dashpose serve --data-dir "$data_dir" "$@"
