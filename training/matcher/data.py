"""Training data of the matcher: the pipeline's own SIFT features on synthetic sequences with exact
depth and poses, ground-truth matches from depth reprojection, and perturbed motion priors.

  python -m matcher.data --out runs/matcher-data        # from training/, ~10 min on 2 cores

Pipeline (seeded; a rerun reuses what exists):
  1. Sequences: the regressor's SEGMENTS (regressor/data.py: KITTI 00, 02-05 and comma poses 0-239
     for training, KITTI 07-10 and comma poses 700-859 for validation; never KITTI 06), each once
     clean (the regressor's render is reused when present) and once degraded (`--degrade 0.8`,
     more moving vehicles: `--movers 4`), rendered by `dashpose synth`.
  2. `dashpose features --max-keypoints KEYPOINTS` writes each frame's SIFT keypoints and
     descriptors exactly as the Rust pipeline computes them (one `.feat` blob per frame).
  3. `load_sequence` reads blobs, depth, moving-vehicle masks, K and poses into memory;
     `ground_truth` labels a pair on the fly (SuperGlue's rule): (i, j) is a match when the
     depth-reprojection of A's keypoint i lands within MATCH_PX of B's keypoint j and vice versa,
     mutually nearest; a keypoint is unmatched when its reprojection is off-image, occluded, or
     farther than UNMATCHED_PX from every keypoint of the other frame, or when it lies on a moving
     vehicle (its depth-reprojection is not where the vehicle went, and for the ego-motion it is
     an outlier the matcher should drop); everything else (sky, depth edges) is ignored.
"""

import argparse
import json
import os
import struct
import subprocess

import cv2
import numpy as np

from extractor.data import repo_root
from regressor.data import SEGMENTS, read_calib, render
from regressor.geometry import read_poses, relative_pose

KEYPOINTS = 1024  # the matcher's budget per frame (its speed goal is stated at ~1024 keypoints)
MATCH_PX = 3.0
UNMATCHED_PX = 5.0
# Depth agreement for visibility: |z_map - z_projected| within this fraction of z is "seen";
# a map depth nearer by more than OCCLUDED_FRACTION means the point is hidden behind something.
DEPTH_AGREE_FRACTION = 0.05
OCCLUDED_FRACTION = 0.10
DEGRADE_LEVEL = 0.8
DEGRADED_MOVERS = 4.0
FEAT_MAGIC = (b"DPFEAT03", b"DPFEAT02", b"DPFEAT01")  # the sections after the descriptors are not read
GAPS = np.arange(3, 14)  # training and validation pairs are (i, i +/- g) frames apart


def dashpose_binary() -> str:
    return os.path.join(repo_root(), "target", "release", "dashpose")


def read_feat(path: str):
    """One `dashpose features` blob: (width, height, keypoints (n, 5) [x, y, score, scale, angle],
    descriptors (n, dim))."""
    with open(path, "rb") as f:
        raw = f.read()
    if raw[:8] not in FEAT_MAGIC:
        raise ValueError(f"{path}: not a dashpose feature blob")
    w, h, n, dim = struct.unpack_from("<4I", raw, 8)
    kp = np.frombuffer(raw, np.float32, n * 5, 24).reshape(n, 5)
    desc = np.frombuffer(raw, np.float32, n * dim, 24 + 20 * n).reshape(n, dim)
    return w, h, kp.copy(), desc.copy()


def load_feat(path: str):
    """Keypoints and float16 descriptors of one blob, as the matcher's training holds them.
    Blobs written before the RootSIFT NaN fix (sift/descriptor.rs) hold NaN in 3 of 2,960 frames'
    descriptors; zeroing them matches nothing, as the fix now does."""
    _, _, kp, desc = read_feat(path)
    return kp, np.nan_to_num(desc, nan=0.0).astype(np.float16)


def in_image(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Whether each point lies on the image (pixel centres 0 .. size - 1)."""
    return (xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1)


def segment_dirs(out: str, idx: int) -> list:
    """(name, split, folder) of the clean and degraded renders of SEGMENTS[idx]."""
    split = SEGMENTS[idx][0]
    regressor_seq = os.path.join(repo_root(), "training", "runs", "regressor-data", "seq", f"{idx:02d}")
    clean = regressor_seq if os.path.isdir(regressor_seq) else os.path.join(out, "seq", f"{idx:02d}")
    return [(f"{idx:02d}", split, clean), (f"{idx:02d}d", split, os.path.join(out, "seq", f"{idx:02d}d"))]


def render_degraded(seg, folder: str) -> None:
    split, traj, start, frames, nth, preset, size, pitch, yaw, seed = seg
    if os.path.exists(os.path.join(folder, "pairs_gap5-13.txt")):
        return
    from regressor.data import trajectory_path

    subprocess.run(
        [dashpose_binary(), "synth", "--out", folder, "--trajectory", trajectory_path(traj),
         "--start-frame", str(start), "--frames", str(frames), "--every-nth", str(nth),
         "--preset", preset, "--size", size, "--mount-pitch", str(pitch), "--mount-yaw", str(yaw),
         "--seed", str(seed + 500), "--degrade", str(DEGRADE_LEVEL), "--movers", str(DEGRADED_MOVERS)],
        check=True,
    )


def prepare(out: str) -> None:
    for idx, seg in enumerate(SEGMENTS):
        for name, _, folder in segment_dirs(out, idx):
            if name.endswith("d"):
                render_degraded(seg, folder)
            else:
                render(dashpose_binary(), seg, folder)
            feat = os.path.join(out, "feat", name)
            done = os.path.join(feat, "DONE")
            if os.path.exists(done):
                continue
            subprocess.run(
                [dashpose_binary(), "features", "--images", os.path.join(folder, "images"),
                 "--out", feat, "--max-keypoints", str(KEYPOINTS)],
                check=True,
            )
            open(done, "w").write(json.dumps({"sequence": folder, "keypoints": KEYPOINTS}))
            print(f"segment {name}: {folder} -> {feat}", flush=True)


class Sequence:
    """Everything needed to label pairs of one rendered sequence, in memory."""

    def __init__(self, name: str, split: str, folder: str, feat_dir: str):
        self.name, self.split = name, split
        self.K, self.width, self.height = read_calib(os.path.join(folder, "calib.txt"))
        self.poses = read_poses(os.path.join(folder, "poses.txt"))
        names = sorted(os.listdir(os.path.join(folder, "images")))
        self.kp, self.desc, self.depth, self.dynamic = [], [], [], []
        for n in names:
            stem = os.path.splitext(n)[0]
            kp, desc = load_feat(os.path.join(feat_dir, stem + ".feat"))
            self.kp.append(kp)
            self.desc.append(desc)
            d = cv2.imread(os.path.join(folder, "depth", stem + ".png"), cv2.IMREAD_UNCHANGED)
            self.depth.append(d.astype(np.float32) / 1000.0)
            m = cv2.imread(os.path.join(folder, "dynamic", stem + ".png"), cv2.IMREAD_UNCHANGED)
            self.dynamic.append(m > 0)

    def __len__(self):
        return len(self.kp)

    def random_pair(self, rng):
        """Frames (a, b) GAPS apart, either order."""
        g = int(rng.choice(GAPS))
        a = int(rng.integers(0, len(self) - g))
        return (a, a + g) if rng.random() < 0.5 else (a + g, a)

    def relative_pose(self, a: int, b: int):
        return relative_pose(self.poses[a], self.poses[b])

    def project(self, a: int, b: int, xy: np.ndarray):
        """Reprojects keypoints of frame a into frame b. Returns (xy_b, state) with state
        1 = visible in b, 0 = no partner can exist (off-image, occluded, moving vehicle), -1 = unknown
        (sky, depth edge)."""
        K, Ki = self.K, np.linalg.inv(self.K)
        z = sample_at(self.depth[a], xy)
        R, t = self.relative_pose(a, b)
        rays = (Ki @ np.c_[xy, np.ones(len(xy))].T).T
        X_b = (R @ (rays * z[:, None]).T).T + t
        zb = X_b[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            p = (K @ X_b.T).T
            xy_b = p[:, :2] / p[:, 2:3]
        state = np.full(len(xy), -1, np.int8)
        known = z > 0
        in_front = zb > 0.1
        inside = in_front & in_image(xy_b, self.width, self.height)
        z_map = sample_at(self.depth[b], np.where(inside[:, None], xy_b, -1.0))
        agree = inside & (z_map > 0) & (np.abs(z_map - zb) < DEPTH_AGREE_FRACTION * zb)
        occluded = inside & (z_map > 0) & (z_map < (1 - OCCLUDED_FRACTION) * zb)
        state[known & agree] = 1
        state[known & (~inside | occluded)] = 0
        on_mover = sample_at(self.dynamic[a].astype(np.uint8), xy) > 0
        state[on_mover] = 0
        return xy_b, state

    def geometric_error_px(self, a: int, b: int, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
        """Symmetric point-to-epipolar-line distance of matches in pixels under the GT pose."""
        R, t = self.relative_pose(a, b)
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Ki = np.linalg.inv(self.K)
        F = Ki.T @ tx @ R @ Ki
        pa, pb = np.c_[xa, np.ones(len(xa))], np.c_[xb, np.ones(len(xb))]
        lb, la = (F @ pa.T).T, (F.T @ pb.T).T
        num = np.abs(np.sum(pb * lb, 1))
        return 0.5 * (num / np.linalg.norm(lb[:, :2], axis=1) + num / np.linalg.norm(la[:, :2], axis=1))


def load_split(out: str, split: str) -> list:
    seqs = []
    for idx, seg in enumerate(SEGMENTS):
        if seg[0] != split:
            continue
        for name, s, folder in segment_dirs(out, idx):
            seqs.append(Sequence(name, s, folder, os.path.join(out, "feat", name)))
    return seqs


def sample_at(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup, off-image points read 0."""
    h, w = img.shape
    xi, yi = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(xy), img.dtype)
    out[inside] = img[yi[inside], xi[inside]]
    return out


def ground_truth(seq, a: int, b: int, idx_a: np.ndarray, idx_b: np.ndarray):
    """Labels of keypoint subsets idx_a of frame a and idx_b of frame b of `seq` (a `Sequence` or
    a `homography.HomographyPairs`): matches (k, 2) as positions into the subsets, and
    per-keypoint flags `unmatched_a`, `unmatched_b`."""
    xa, xb = seq.kp[a][idx_a, :2], seq.kp[b][idx_b, :2]
    pa, sa = seq.project(a, b, xa)
    pb, sb = seq.project(b, a, xb)
    d_ab = np.linalg.norm(pa[:, None] - xb[None], axis=2)  # (na, nb)
    d_ba = np.linalg.norm(pb[:, None] - xa[None], axis=2)  # (nb, na)
    d_ab[sa != 1] = np.inf
    d_ba[sb != 1] = np.inf
    nn_ab, nn_ba = d_ab.argmin(1), d_ba.argmin(1)
    ia = np.arange(len(xa))
    mutual = nn_ba[nn_ab] == ia
    close = (d_ab[ia, nn_ab] < MATCH_PX) & (d_ba[nn_ab, ia] < MATCH_PX)
    good = mutual & close & (sa == 1) & (sb[nn_ab] == 1)
    matches = np.stack([ia[good], nn_ab[good]], 1)
    unmatched_a = (sa == 0) | ((sa == 1) & (d_ab.min(1) > UNMATCHED_PX))
    unmatched_b = (sb == 0) | ((sb == 1) & (d_ba.min(1) > UNMATCHED_PX))
    unmatched_a[matches[:, 0]] = False
    unmatched_b[matches[:, 1]] = False
    return matches, unmatched_a, unmatched_b


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(repo_root(), "training", "runs", "matcher-data"))
    args = ap.parse_args()
    prepare(args.out)


if __name__ == "__main__":
    main()
