#!/usr/bin/env bash
# Installs what dashpose needs at run and test time on a fresh Debian machine of this kind:
# ffmpeg (video decoding) and the PostgreSQL 15 server binaries (scale-out store, tests).
# Idempotent: installs only what is missing. Rust comes with the machine.
set -euo pipefail
need=()
command -v ffmpeg >/dev/null 2>&1 || need+=(ffmpeg)
[ -x /usr/lib/postgresql/15/bin/initdb ] || need+=(postgresql-15)
if [ ${#need[@]} -gt 0 ]; then
  echo "provision: installing ${need[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
