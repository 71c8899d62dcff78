#!/usr/bin/env bash
# The run command: provisions the machine, builds the release binary and starts the service on its
# embedded default (SQLite + blobs under ./work-local/data, http://127.0.0.1:8080). Extra arguments
# go to `dashpose serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/provision.sh
cargo build --release --quiet
exec target/release/dashpose serve --data-dir "${DASHPOSE_DATA_DIR:-work-local/data}" "$@"
