# Sourced by the bench scripts: the peer's Python environment (OpenCV, PoseLib; git-ignored
# bench/.venv), the degraded copy of the shared KITTI 06 frames, and a release build.
# Sets: shared (the shared data folder), out (bench/out), py (the venv's python).
shared=${DASHPOSE_DATA:-../shared/data}
out=bench/out
mkdir -p "$out"
if [ ! -x bench/.venv/bin/python ]; then
  python3 -m venv bench/.venv
  bench/.venv/bin/pip install -q opencv-python-headless poselib numpy
fi
py=bench/.venv/bin/python
[ -d "$out/kitti06_degraded/images" ] || $py ../shared/bench/degrade.py "$shared/kitti_odom_06_f000-050" "$out/kitti06_degraded"
cargo build --release --quiet
