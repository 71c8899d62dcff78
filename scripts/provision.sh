#!/usr/bin/env bash
# Installs what dashpose needs at run and test time on a fresh Debian machine of this kind:
# ffmpeg (video decoding), the PostgreSQL 15 server binaries (scale-out store, tests), and
# Debian's Chromium with its chromedriver (the dashboard's browser tests).
# Idempotent: installs only what is missing. Rust comes with the machine.
set -euo pipefail
need=()
command -v ffmpeg >/dev/null 2>&1 || need+=(ffmpeg)
[ -x /usr/lib/postgresql/15/bin/initdb ] || need+=(postgresql-15)
python3 -m pip --version >/dev/null 2>&1 || need+=(python3-pip)  # fetches the ONNX Runtime wheel
command -v chromium >/dev/null 2>&1 || need+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need+=(chromium-driver)
if [ ${#need[@]} -gt 0 ]; then
  echo "provision: installing ${need[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

# ONNX Runtime for the learned models: the libonnxruntime.so of the PyPI wheel, unpacked into
# git-ignored third_party/onnxruntime/ (src/pipeline/onnx.rs loads it from there at run time, or
# from $DASHPOSE_ORT_LIB). Nothing is installed or exported globally.
ORT_VERSION=1.31.1
ort_dir="$(cd "$(dirname "$0")/.." && pwd)/third_party/onnxruntime"
if [ ! -f "$ort_dir/libonnxruntime.so" ]; then
  echo "provision: fetching onnxruntime==$ORT_VERSION (PyPI wheel) into $ort_dir" >&2
  wheel_dir="$(mktemp -d)"
  python3 -m pip download --quiet --no-deps --only-binary=:all: "onnxruntime==$ORT_VERSION" -d "$wheel_dir"
  mkdir -p "$ort_dir"
  python3 - "$wheel_dir" "$ort_dir" <<'PY'
import glob, shutil, sys, zipfile
wheel_dir, ort_dir = sys.argv[1], sys.argv[2]
(wheel,) = glob.glob(f"{wheel_dir}/onnxruntime-*.whl")
with zipfile.ZipFile(wheel) as z:
    libs = [n for n in z.namelist() if n.startswith("onnxruntime/capi/libonnxruntime.so")]
    if not libs:
        sys.exit(f"provision: no onnxruntime/capi/libonnxruntime.so* in {wheel}")
    with z.open(libs[0]) as src, open(f"{ort_dir}/libonnxruntime.so.tmp", "wb") as dst:
        shutil.copyfileobj(src, dst)
PY
  mv "$ort_dir/libonnxruntime.so.tmp" "$ort_dir/libonnxruntime.so"
  rm -rf "$wheel_dir"
fi
