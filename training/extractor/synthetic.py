"""Second training source of the extractor: 3D-motion pairs of `dashpose synth` sequences, with
correspondences from the exact depth and poses (homographies cannot show forward motion's
parallax, ground foreshortening and occlusion).

  python -m extractor.synthetic --synthetic-dir runs/synth      # from training/, ~2 min; train.py
                                                                # renders on first use too

Sequences: SEGMENTS below, driven along the *training* trajectories of the regressor's split
(KITTI 00, 02-05 and comma poses before 700; never KITTI 06, whose real frames are the final check,
and never the regressor's validation trajectories 07-10). Facades, billboards and signs are
textured with photographs from the extractor's own *training* frames (`--texture-dir`), never its
validation frames. Rendered clean (no synth degradation): the training loop degrades both images
itself, as for the homographic pairs.

One sample = (A, B, labels, correspondences): frames i and i ± g of one sequence, both rescaled by
the same random factor (intrinsics scaled with them) and cropped at the same window, the way a
dashcam sees the scene move past. A pixel of A corresponds to its depth-reprojection in B when it
has depth (not sky), lies on no moving vehicle in either frame, lands inside B's crop in front of
the camera, and B's depth there agrees (not occluded). Detector labels: Shi-Tomasi corners of the
clean A whose reprojection lands within REPEAT_PX of a clean-B corner (the homographic rule).
"""

import argparse
import glob
import json
import os
import shutil
import subprocess

import cv2
import numpy as np

from regressor.data import trajectory_path  # one reader of the shared trajectories

from .data import BORDER_PX, REPEAT_PX, cell_labels, degrade, frame_paths, repo_root, teacher_corners

# (trajectory, start frame, frames, every_nth, preset, render size or None = the preset's, mount pitch,
# mount yaw, seed). Sizes keep at least 256 rows so a 240-row crop fits after rescaling.
# comma2k19 is 20 Hz: every 2nd pose = 10 Hz; poses 240-439 lie between the regressor's train
# (0-239) and validation (700-859) blocks.
SEGMENTS = [
    ("kitti/00", 600, 100, 1, "kitti", None, 0.0, 0.0, 1101),
    ("kitti/02", 1200, 100, 1, "kitti", None, 2.0, 0.0, 1102),
    ("kitti/04", 100, 100, 1, "kitti", None, 0.0, -2.0, 1103),
    ("kitti/05", 1000, 100, 1, "kitti", None, -2.0, 0.0, 1104),
    ("kitti/03", 400, 100, 1, "dashcam1080", "960x540", 3.0, 0.0, 1105),
    ("comma", 240, 100, 2, "comma", "582x437", 0.0, 0.0, 1106),
]
MAX_GAP = 10  # frames (1 s at 10 Hz); KITTI 06's pairs are 5-13 apart at full resolution
TEXTURE_EVERY = 4  # every 4th training frame becomes a texture photograph
# Visibility: B's depth at the reprojection within this fraction of the reprojected depth.
DEPTH_AGREE_FRACTION = 0.03


def dashpose_binary() -> str:
    return os.environ.get("DASHPOSE_BIN", os.path.join(repo_root(), "target", "release", "dashpose"))


def texture_dir(synthetic_dir: str, frames_dir: str) -> str:
    """A folder of training-split photographs for the renderer's textures (made once)."""
    out = os.path.join(synthetic_dir, "textures")
    if not (os.path.isdir(out) and os.listdir(out)):
        os.makedirs(out + ".tmp", exist_ok=True)
        for k, p in enumerate(frame_paths(frames_dir, "train")[::TEXTURE_EVERY]):
            shutil.copy(p, os.path.join(out + ".tmp", f"{k:04d}{os.path.splitext(p)[1]}"))
        os.replace(out + ".tmp", out)
    return out


def render_all(synthetic_dir: str, frames_dir: str) -> list:
    """Renders every SEGMENTS row once (a finished folder is reused); returns the folders."""
    textures = texture_dir(synthetic_dir, frames_dir)
    folders = []
    for k, (traj, start, frames, nth, preset, size, pitch, yaw, seed) in enumerate(SEGMENTS):
        out = os.path.join(synthetic_dir, "seq", f"{k:02d}")
        if not os.path.exists(os.path.join(out, "pairs_gap5-13.txt")):
            shutil.rmtree(out, ignore_errors=True)
            cmd = [dashpose_binary(), "synth", "--out", out, "--trajectory", trajectory_path(traj),
                   "--start-frame", str(start), "--frames", str(frames), "--every-nth", str(nth),
                   "--preset", preset, "--mount-pitch", str(pitch), "--mount-yaw", str(yaw),
                   "--seed", str(seed), "--texture-dir", textures]
            subprocess.run(cmd + (["--size", size] if size else []), check=True)
        folders.append(out)
    return folders


class Sequence:
    """One rendered sequence in memory: gray frames, depth (mm, uint16), moving-vehicle masks, K,
    camera-to-world poses."""

    def __init__(self, folder: str):
        fx, fy, cx, cy, w, h = np.loadtxt(os.path.join(folder, "calib.txt"))
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        rows = np.loadtxt(os.path.join(folder, "poses.txt"), ndmin=2)
        self.poses = np.tile(np.eye(4), (len(rows), 1, 1))
        self.poses[:, :3, :4] = rows.reshape(-1, 3, 4)
        names = sorted(os.listdir(os.path.join(folder, "images")))
        read = lambda sub, n, flag: cv2.imread(os.path.join(folder, sub, n), flag)
        self.images = [read("images", n, cv2.IMREAD_GRAYSCALE) for n in names]
        self.depth_mm = [read("depth", n, cv2.IMREAD_UNCHANGED) for n in names]
        self.moving = [read("dynamic", n, cv2.IMREAD_UNCHANGED) > 0 for n in names]
        if len(self.images) != len(self.poses) or any(x is None for x in self.images):
            raise ValueError(f"{folder}: images and poses.txt disagree")

    def __len__(self):
        return len(self.images)


def load_sequences(synthetic_dir: str, frames_dir: str) -> list:
    return [Sequence(f) for f in render_all(synthetic_dir, frames_dir)]


def rescale(K: np.ndarray, f: float) -> np.ndarray:
    """Intrinsics after resizing by f (pixel centres map as x' = (x + 0.5) f - 0.5)."""
    S = np.array([[f, 0, 0.5 * f - 0.5], [0, f, 0.5 * f - 0.5], [0, 0, 1]])
    return S @ K


class Reprojection:
    """Maps crop pixels of A to crop pixels of B through A's depth and the relative pose."""

    def __init__(self, seq: Sequence, i: int, j: int, f: float, ox: int, oy: int, h: int, w: int):
        self.K = rescale(seq.K, f)
        self.Ki = np.linalg.inv(self.K)
        T = np.linalg.inv(seq.poses[j]) @ seq.poses[i]  # x_b = R x_a + t
        self.R, self.t = T[:3, :3], T[:3, 3]
        self.f, self.ox, self.oy, self.h, self.w = f, ox, oy, h, w
        self.depth_a, self.depth_b = seq.depth_mm[i], seq.depth_mm[j]
        self.moving_a, self.moving_b = seq.moving[i], seq.moving[j]

    def _full(self, pts_crop: np.ndarray) -> np.ndarray:
        """Crop pixels of the rescaled frame -> pixel indices (rounded) of the rendered frame."""
        p = (pts_crop + [self.ox, self.oy] + 0.5) / self.f - 0.5
        hh, ww = self.depth_a.shape
        return np.clip(np.rint(p), 0, [ww - 1, hh - 1]).astype(int)

    def __call__(self, pts: np.ndarray):
        """(points of B, valid mask) for (N, 2) crop points of A."""
        ia = self._full(pts)
        z = self.depth_a[ia[:, 1], ia[:, 0]].astype(np.float64) / 1000.0
        x = np.c_[pts + [self.ox, self.oy], np.ones(len(pts))] @ self.Ki.T * z[:, None]
        xb = x @ self.R.T + self.t
        zb = xb[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pb = (xb @ self.K.T)[:, :2] / zb[:, None] - [self.ox, self.oy]
        ok = (z > 0) & ~self.moving_a[ia[:, 1], ia[:, 0]] & (zb > 0.1) & np.isfinite(pb).all(1)
        ok &= (pb[:, 0] >= 0) & (pb[:, 0] <= self.w - 1) & (pb[:, 1] >= 0) & (pb[:, 1] <= self.h - 1)
        ib = self._full(np.where(ok[:, None], pb, 0.0))
        seen = self.depth_b[ib[:, 1], ib[:, 0]].astype(np.float64) / 1000.0
        ok &= (np.abs(seen - zb) < DEPTH_AGREE_FRACTION * zb) & ~self.moving_b[ib[:, 1], ib[:, 0]]
        return pb, ok


def make_synthetic_pair(rng, seqs: list, h: int = 240, w: int = 320, strength: float = 1.0,
                        n_random: int = 128):
    """One 3D-motion training pair: images (uint8, degraded), cell labels, and correspondences
    `kp_a` -> `kp_b` (repeatable teacher corners of A, then random valid pixels of A)."""
    while True:
        seq = seqs[int(rng.integers(len(seqs)))]
        i = int(rng.integers(len(seq)))
        j = i + int(rng.integers(1, MAX_GAP + 1)) * int(rng.choice([-1, 1]))
        if not 0 <= j < len(seq):
            continue
        fh, fw = seq.images[i].shape
        lo = max((h + 16) / fh, (w + 16) / fw)
        f = float(np.exp(rng.uniform(np.log(lo), np.log(max(lo, 1.0)))))
        size = (int(fw * f), int(fh * f))
        ox, oy = int(rng.integers(0, size[0] - w + 1)), int(rng.integers(0, size[1] - h + 1))
        crop = lambda img: np.ascontiguousarray(
            cv2.resize(img, size, interpolation=cv2.INTER_AREA)[oy:oy + h, ox:ox + w])
        a, b = crop(seq.images[i]), crop(seq.images[j])
        border = np.zeros((h, w), np.uint8)
        border[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX] = 255
        ca, cb = teacher_corners(a, border), teacher_corners(b, border)
        if len(ca) < 20 or len(cb) < 20:
            continue
        project = Reprojection(seq, i, j, f, ox, oy, h, w)
        pa_all, ok = project(ca)
        d = np.linalg.norm(pa_all[:, None, :] - cb[None, :, :], axis=2)
        jb = d.argmin(axis=1)
        keep = ok & (d[np.arange(len(ca)), jb] < REPEAT_PX)
        if keep.sum() < 8:
            continue
        rnd = rng.uniform(0, 1, (n_random * 3, 2)) * [w - 1.0, h - 1.0]
        rnd_b, rnd_ok = project(rnd)
        return {
            "a": degrade(rng, a, strength),
            "b": degrade(rng, b, strength),
            "label_a": cell_labels(ca[keep], h, w),
            "label_b": cell_labels(cb[jb[keep]], h, w),
            # Corners move to their exact reprojection, not to B's (pixel-rounded) corner.
            "kp_a": ca[keep].astype(np.float32),
            "kp_b": pa_all[keep].astype(np.float32),
            "rnd_a": rnd[rnd_ok][:n_random].astype(np.float32),
            "rnd_b": rnd_b[rnd_ok][:n_random].astype(np.float32),
        }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic-dir", default="runs/synth")
    ap.add_argument("--frames-dir", default="runs/frames")
    ap.add_argument("--check-pairs", type=int, default=20,
                    help="photometric check of the correspondences on this many clean pairs")
    args = ap.parse_args()
    seqs = load_sequences(args.synthetic_dir, args.frames_dir)
    # Check: intensities at corresponding pixels correlate far better than at shuffled ones
    # (correlation, since each image gets its own gain and gamma).
    rng = np.random.default_rng(7)
    same, shuffled, counts = [], [], []
    for _ in range(args.check_pairs):
        p = make_synthetic_pair(rng, seqs, strength=0.0)
        pa, pb = np.r_[p["kp_a"], p["rnd_a"]], np.r_[p["kp_b"], p["rnd_b"]]
        va = p["a"][np.rint(pa[:, 1]).astype(int), np.rint(pa[:, 0]).astype(int)].astype(np.float64)
        vb = p["b"][np.rint(pb[:, 1]).astype(int), np.rint(pb[:, 0]).astype(int)].astype(np.float64)
        same.append(np.corrcoef(va, vb)[0, 1])
        shuffled.append(np.corrcoef(va, rng.permutation(vb))[0, 1])
        counts.append(len(p["kp_a"]))
    print(json.dumps({"sequences": len(seqs), "frames": sum(len(s) for s in seqs),
                      "intensity_correlation_corresponding": round(float(np.mean(same)), 3),
                      "intensity_correlation_shuffled": round(float(np.mean(shuffled)), 3),
                      "repeatable_corners_per_pair": round(float(np.mean(counts)), 1)}))


if __name__ == "__main__":
    main()
