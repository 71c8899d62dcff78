"""Training data of the motion-prior regressor: correlation maps of synthetic pairs with exact poses.

  python -m regressor.data --out runs/regressor-data      # from training/, ~15 min on 2 cores

Pipeline (every step seeded, so a rerun gives the same files):
  1. `dashpose synth` renders one sequence per SEGMENTS row, driven along a real shared trajectory
     (KITTI 00, 02-05 and poses 0-239 of the comma2k19 track for training; KITTI 07-10 and comma
     poses 700-859 for validation; never 06,
     whose real frames are the final check), with the row's camera preset, size and mount offsets.
  2. Every frame is resized to the regressor's input geometry (`input_size`: about 640x192 pixels,
     aspect kept, sides multiples of 8; intrinsics scaled per axis) and, a second time,
     degraded with the extractor's dashcam degradations (blur, noise, JPEG).
  3. The regressor's backbone (`models/regressor-backbone.onnx`, the extractor it was trained on;
     the keypoint extractor `models/extractor.onnx` may be newer) gives each frame its dense 1/8
     descriptor map.
  4. For pairs (i, i+g), GAPS_PER_FRAME gaps g drawn per frame from 5..13 as the paper, in both
     directions (stored forward in time first, then reversed; train.py uses the forward ones) and
     for both the clean and the degraded frames: the correlation map S_c = [u, v, u', v', r]
     (`correlation.py`) and the GT relative pose T_b_a (unit quaternion wxyz with w >= 0, unit
     translation).

Output: one `segment_NN.npz` per SEGMENTS row with `corr` (N, 5, H/8, W/8) float16 and
`quat`/`trans`/`gap`/`degraded` per pair (written atomically, reused on rerun), and `segments.json`.
"""

import argparse
import json
import os
import subprocess

import cv2
import numpy as np

from extractor.data import degrade, repo_root, data_root
from .correlation import correlation_maps, normalized_cell_centres
from .geometry import quat_from_rotation, read_poses, relative_pose

GAPS = np.arange(5, 14)
GAPS_PER_FRAME = 4  # of the 9, drawn per frame: correlation maps cost ~50 ms each on this machine
INPUT_PIXELS = 640 * 192

# (split, trajectory, start frame, frames, every_nth, preset, render size, mount pitch, mount yaw, seed)
# Sizes are the preset's aspect at width 640 so rendering costs what the regressor sees; presets and
# mount offsets vary so the prior is not KITTI-only. comma2k19 is 20 Hz: every 2nd pose = 10 Hz.
SEGMENTS = [
    ("train", "kitti/00", 0, 120, 1, "kitti", "640x194", 0.0, 0.0, 11),
    ("train", "kitti/00", 1500, 120, 1, "kitti", "640x194", 2.0, -3.0, 12),
    ("train", "kitti/00", 3000, 120, 1, "dashcam1080", "464x261", 4.0, 2.0, 13),
    ("train", "kitti/02", 500, 120, 1, "kitti", "640x194", 0.0, 0.0, 21),
    ("train", "kitti/02", 2000, 120, 1, "comma", "400x300", -2.0, 0.0, 22),
    ("train", "kitti/02", 3500, 120, 1, "kitti", "640x194", 0.0, 4.0, 23),
    ("train", "kitti/03", 200, 120, 1, "kitti", "640x194", 3.0, 0.0, 31),
    ("train", "kitti/04", 0, 120, 1, "kitti", "640x194", 0.0, 0.0, 41),
    ("train", "kitti/05", 300, 120, 1, "dashcam1080", "464x261", 0.0, -2.0, 51),
    ("train", "kitti/05", 1800, 120, 1, "kitti", "640x194", 0.0, 0.0, 52),
    ("train", "comma", 0, 120, 2, "comma", "400x300", 0.0, 0.0, 61),
    ("val", "kitti/07", 0, 80, 1, "kitti", "640x194", 0.0, 0.0, 71),
    ("val", "kitti/08", 1000, 80, 1, "kitti", "640x194", 0.0, 0.0, 81),
    ("val", "kitti/09", 500, 80, 1, "dashcam1080", "464x261", 2.0, 2.0, 91),
    ("val", "comma", 700, 80, 2, "comma", "400x300", 0.0, 0.0, 62),
    ("val", "kitti/10", 300, 80, 1, "kitti", "640x194", 0.0, 0.0, 101),
]


def trajectory_path(name: str) -> str:
    d = data_root()
    if name == "comma":
        return os.path.join(d, "comma2k19_example1_seg40_poses", "poses.txt")
    return os.path.join(d, "kitti_odom_gt_poses", "poses", name.split("/")[1] + ".txt")


def input_size(width: int, height: int) -> tuple:
    """The regressor's input geometry: about INPUT_PIXELS (1920 cells of 8x8), aspect kept, both
    sides multiples of 8 — every camera costs the same correlation and CNN time."""
    s = np.sqrt(INPUT_PIXELS / (width * height))
    return max(16, int(round(width * s / 8.0)) * 8), max(16, int(round(height * s / 8.0)) * 8)


def resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Antialiased bilinear (triangle filter with support scaled by the reduction), the same
    filter as `image::imageops::FilterType::Triangle` on the Rust side."""
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((width, height), Image.BILINEAR))


def read_calib(path: str) -> tuple:
    fx, fy, cx, cy, w, h = np.loadtxt(path)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), int(w), int(h)


def scaled_intrinsics(K: np.ndarray, width: int, height: int, new_w: int, new_h: int) -> np.ndarray:
    """Pixel centres map as x' = (x + 0.5) sx - 0.5, which is what a resize does."""
    sx, sy = new_w / width, new_h / height
    K2 = K.copy()
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def render(dashpose: str, seg, out_dir: str) -> None:
    split, traj, start, frames, nth, preset, size, pitch, yaw, seed = seg
    if os.path.exists(os.path.join(out_dir, "pairs_gap5-13.txt")):
        return
    subprocess.run(
        [dashpose, "synth", "--out", out_dir, "--trajectory", trajectory_path(traj),
         "--start-frame", str(start), "--frames", str(frames), "--every-nth", str(nth),
         "--preset", preset, "--size", size, "--mount-pitch", str(pitch), "--mount-yaw", str(yaw),
         "--seed", str(seed)],
        check=True,
    )


class DenseExtractor:
    """The dense 1/8 descriptor map of the backbone (the same model the Rust prior runs)."""

    def __init__(self, path: str, threads: int = 2):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])

    def __call__(self, img: np.ndarray) -> np.ndarray:
        x = img.astype(np.float32)[None, None] / 255.0
        _, desc = self.sess.run(None, {"image": x})
        return desc[0]


def sequence_maps(extractor, seq_dir: str, rng):
    """Dense maps of every frame (clean, degraded) at the regressor input size, and the scaled K."""
    K, w, h = read_calib(os.path.join(seq_dir, "calib.txt"))
    iw, ih = input_size(w, h)
    names = sorted(os.listdir(os.path.join(seq_dir, "images")))
    clean, degraded = [], []
    for n in names:
        img = cv2.imread(os.path.join(seq_dir, "images", n), cv2.IMREAD_GRAYSCALE)
        small = resize(img, iw, ih)
        clean.append(extractor(small))
        degraded.append(extractor(degrade(rng, small)))
    return np.stack(clean), np.stack(degraded), scaled_intrinsics(K, w, h, iw, ih)


def segment_pairs(extractor, seq_dir: str, idx: int) -> dict:
    """Correlation maps and GT poses of one rendered segment (all pairs share one map size)."""
    rng = np.random.default_rng(1000 + idx)
    clean, degraded, K = sequence_maps(extractor, seq_dir, rng)
    poses = read_poses(os.path.join(seq_dir, "poses.txt"))
    cells = normalized_cell_centres(clean.shape[2], clean.shape[3], K)
    out = {"corr": [], "quat": [], "trans": [], "gap": [], "degraded": []}
    for i in range(len(poses)):
        for g in rng.choice(GAPS, GAPS_PER_FRAME, replace=False):
            j = i + int(g)
            if j >= len(poses):
                continue
            for deg, maps in ((0, clean), (1, degraded)):
                both = correlation_maps(maps[i], maps[j], cells, cells)
                for corr, (a_idx, b_idx) in zip(both, ((i, j), (j, i))):
                    R, t = relative_pose(poses[a_idx], poses[b_idx])
                    out["corr"].append(corr.astype(np.float16))
                    out["quat"].append(quat_from_rotation(R))
                    out["trans"].append(t / max(np.linalg.norm(t), 1e-9))
                    out["gap"].append(int(g))
                    out["degraded"].append(deg)
    return {k: np.stack(v) if k == "corr" else np.asarray(v) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/regressor-data")
    ap.add_argument("--dashpose", default=os.path.join(repo_root(), "target", "release", "dashpose"))
    ap.add_argument("--extractor", default=os.path.join(repo_root(), "models", "regressor-backbone.onnx"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    extractor = DenseExtractor(a.extractor)
    meta = []
    for idx, seg in enumerate(SEGMENTS):
        seq_dir = os.path.join(a.out, "seq", f"{idx:02d}")
        render(a.dashpose, seg, seq_dir)
        cache = os.path.join(a.out, f"segment_{idx:02d}.npz")
        if not os.path.exists(cache):
            np.savez(cache + ".tmp.npz", **segment_pairs(extractor, seq_dir, idx))
            os.replace(cache + ".tmp.npz", cache)
        with np.load(cache) as z:
            shape = z["corr"].shape
        meta.append({"index": idx, "split": seg[0], "trajectory": seg[1], "start": seg[2],
                     "frames": seg[3], "every_nth": seg[4], "preset": seg[5], "size": seg[6],
                     "mount_pitch": seg[7], "mount_yaw": seg[8], "seed": seg[9],
                     "map": list(shape[2:]), "pairs": shape[0]})
        print(f"segment {idx}: {seg[1]} {seg[5]} {shape[0]} pairs, map {shape[2:]}", flush=True)
    json.dump(meta, open(os.path.join(a.out, "segments.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
