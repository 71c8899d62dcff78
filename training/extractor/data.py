"""Training data: homographic pairs of real frames with teacher keypoints that survive the warp.

Sources (never the KITTI 06 frames, on which dashpose reports its numbers):
  - frames decoded with ffmpeg from ../shared/data/udacity_highway_clip/solidWhiteRight.mp4 and
    ../shared/data/gopro_gpmf_videos/*.mp4 (every 2nd frame, grayscale);
  - the ScanNet images of ../shared/data/scannet_sample_pairs_superglue/images.
Split: the last VAL_FRACTION of each video (a contiguous block, since neighbouring frames are
near-duplicates) and the last VAL_SCANNET ScanNet images are held out for eval.py / validation.

One sample = (A, B, H, labels): A is a random crop of a randomly rescaled frame, B the same frame
seen through a random homography H (B = A warped, x_B ~ H x_A), both degraded independently with
dashcam-like blur/noise/JPEG. Detector labels: Shi-Tomasi corners of the *clean* A that reappear
within REPEAT_PX in the clean B (repeatability under the known warp); the network sees only the
degraded images.
"""

import glob
import os
import subprocess

import cv2
import numpy as np

CELL = 8
VAL_FRACTION = 0.2
VAL_SCANNET = 6
REPEAT_PX = 2.0
BORDER_PX = 4
MAX_TEACHER = 600


def repo_root() -> str:
    return os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def data_root() -> str:
    return os.environ.get("DASHPOSE_DATA", os.path.join(repo_root(), "..", "shared", "data"))


def videos() -> list:
    d = data_root()
    return [os.path.join(d, "udacity_highway_clip", "solidWhiteRight.mp4")] + sorted(
        glob.glob(os.path.join(d, "gopro_gpmf_videos", "*.mp4"))
    )


def decode_videos(frames_dir: str) -> None:
    """ffmpeg: every 2nd frame of each training video as grayscale PNG (skipped when present)."""
    for v in videos():
        out = os.path.join(frames_dir, os.path.splitext(os.path.basename(v))[0])
        if os.path.isdir(out) and os.listdir(out):
            continue
        os.makedirs(out, exist_ok=True)
        subprocess.run(
            ["ffmpeg", "-loglevel", "error", "-i", v, "-vf",
             "select='not(mod(n\\,2))',format=gray", "-vsync", "vfr",
             os.path.join(out, "%05d.png")],
            check=True,
        )


def frame_paths(frames_dir: str, split: str) -> list:
    """Image files of `split` ('train' or 'val'): video frames (decoded on first use) and ScanNet."""
    assert split in ("train", "val")
    decode_videos(frames_dir)
    paths = []
    for v in videos():
        name = os.path.splitext(os.path.basename(v))[0]
        files = sorted(glob.glob(os.path.join(frames_dir, name, "*.png")))
        cut = int(round(len(files) * (1.0 - VAL_FRACTION)))
        paths += files[:cut] if split == "train" else files[cut:]
    scannet = sorted(glob.glob(os.path.join(data_root(), "scannet_sample_pairs_superglue", "images", "*.jpg")))
    paths += scannet[:-VAL_SCANNET] if split == "train" else scannet[-VAL_SCANNET:]
    if not scannet or len(videos()) != 3:
        raise FileNotFoundError(f"training data incomplete under {data_root()} (set DASHPOSE_DATA)")
    return paths


def load_frames(frames_dir: str, split: str) -> list:
    """Grayscale uint8 frames of `split` ('train' or 'val')."""
    frames = [cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in frame_paths(frames_dir, split)]
    return [f for f in frames if f is not None]


SCALE_RANGE = (0.6, 1.7)


def random_homography(rng, h: int, w: int, scale_range=SCALE_RANGE) -> np.ndarray:
    """Scale (forward-motion-like zoom, log-uniform in `scale_range`), rotation, perspective and
    shift about a random centre."""
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    s = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
    a = np.radians(rng.uniform(-15, 15))
    c, si = np.cos(a), np.sin(a)
    T = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]], np.float64)
    Ti = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]], np.float64)
    RS = np.array([[s * c, -s * si, 0], [s * si, s * c, 0], [0, 0, 1]], np.float64)
    P = np.eye(3)
    P[2, 0] = rng.uniform(-0.5, 0.5) / w
    P[2, 1] = rng.uniform(-0.5, 0.5) / h
    Sh = np.array([[1, 0, rng.uniform(-0.1, 0.1) * w], [0, 1, rng.uniform(-0.1, 0.1) * h], [0, 0, 1]])
    # Perspective applied about the centre too, so it tilts rather than shifts the view.
    return Sh @ T @ RS @ P @ Ti


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ H.T
    return p[:, :2] / p[:, 2:3]


def teacher_corners(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Shi-Tomasi corners (strongest first) away from the invalid region, as (N, 2) x, y."""
    pts = cv2.goodFeaturesToTrack(img, MAX_TEACHER, 0.005, 4, mask=mask, blockSize=3)
    return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)


def motion_blur_kernel(length: int, angle_deg: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    cv2.line(
        k,
        (int(round(length / 2 - np.cos(np.radians(angle_deg)) * length / 2)),
         int(round(length / 2 - np.sin(np.radians(angle_deg)) * length / 2))),
        (int(round(length / 2 + np.cos(np.radians(angle_deg)) * length / 2)),
         int(round(length / 2 + np.sin(np.radians(angle_deg)) * length / 2))),
        1.0,
    )
    return k / max(k.sum(), 1e-6)


def degrade(rng, img: np.ndarray, strength: float = 1.0) -> np.ndarray:
    """Photometric change plus dashcam degradations (motion/defocus blur, noise, JPEG)."""
    x = img.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.6, 1.4) + rng.uniform(-0.15, 0.15), 0, 1) ** rng.uniform(0.7, 1.4)
    x = x * 255.0
    u = rng.uniform()
    if u < 0.35 * strength:
        x = cv2.filter2D(x, -1, motion_blur_kernel(int(rng.integers(3, 15)), rng.uniform(-30, 30)))
    elif u < 0.55 * strength:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 2.0))
    if rng.uniform() < 0.6 * strength:
        x = x + rng.normal(0, rng.uniform(1, 10), x.shape)
    x = np.clip(x, 0, 255).astype(np.uint8)
    if rng.uniform() < 0.6 * strength:
        ok, buf = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 90))])
        x = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return x


def cell_labels(pts: np.ndarray, h: int, w: int) -> np.ndarray:
    """65-class label per 8x8 cell: in-cell index of the first (strongest) point, else 64."""
    lab = np.full((h // CELL, w // CELL), CELL * CELL, np.int64)
    for x, y in pts:
        xi, yi = int(round(x)), int(round(y))
        if 0 <= xi < w and 0 <= yi < h:
            cy, cx = yi // CELL, xi // CELL
            if lab[cy, cx] == CELL * CELL:
                lab[cy, cx] = (yi % CELL) * CELL + (xi % CELL)
    return lab


def make_pair(rng, frames: list, h: int = 240, w: int = 320, strength: float = 1.0):
    """One training pair; returns dict of numpy arrays (images uint8, labels, H, correspondences)."""
    while True:
        img = frames[int(rng.integers(len(frames)))]
        fh, fw = img.shape
        lo = max((h + 16) / fh, (w + 16) / fw)
        f = float(np.exp(rng.uniform(np.log(lo), np.log(max(lo, 1.0)))))
        big = cv2.resize(img, (int(fw * f), int(fh * f)), interpolation=cv2.INTER_AREA)
        bh, bw = big.shape
        ox, oy = int(rng.integers(0, bw - w + 1)), int(rng.integers(0, bh - h + 1))
        a = np.ascontiguousarray(big[oy:oy + h, ox:ox + w])
        H = random_homography(rng, h, w)
        M = H @ np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1]], np.float64)
        b = cv2.warpPerspective(big, M, (w, h), flags=cv2.INTER_LINEAR)
        valid_b = cv2.warpPerspective(np.full(big.shape, 255, np.uint8), M, (w, h), flags=cv2.INTER_NEAREST)
        valid_b = cv2.erode(valid_b, np.ones((2 * BORDER_PX + 1,) * 2, np.uint8))
        if valid_b.mean() < 0.3 * 255:
            continue
        valid_a = np.zeros((h, w), np.uint8)
        valid_a[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX] = 255
        ca, cb = teacher_corners(a, valid_a), teacher_corners(b, valid_b)
        if len(ca) < 20 or len(cb) < 20:
            continue
        wa = warp_points(H, ca)
        d = np.linalg.norm(wa[:, None, :] - cb[None, :, :], axis=2)
        j = d.argmin(axis=1)
        keep = d[np.arange(len(ca)), j] < REPEAT_PX
        pa, pb = ca[keep], cb[j[keep]]
        # Points of A that land inside B's valid area: the descriptor's correspondences.
        inside = lambda p: (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        wa_k = warp_points(H, pa)
        in_b = inside(wa_k)
        in_b[in_b] = valid_b[wa_k[in_b, 1].astype(int), wa_k[in_b, 0].astype(int)] > 0
        return {
            "a": degrade(rng, a, strength),
            "b": degrade(rng, b, strength),
            "H": H.astype(np.float32),
            "valid_b": (valid_b > 0),
            "label_a": cell_labels(pa, h, w),
            "label_b": cell_labels(pb, h, w),
            "kp_a": pa[in_b].astype(np.float32),
        }
