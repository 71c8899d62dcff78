"""The matcher's second source of ground truth: real frames and their warps by a known homography.

  python -m matcher.homography --out runs/matcher-data     # from training/, ~3 min on 2 cores

Why: the synthetic renders give exact depth and motion but synthetic textures; these pairs show
the matcher the pipeline's SIFT on real camera images (the extractor's training frames: the
Udacity and GoPro videos decoded with ffmpeg, the ScanNet images; never KITTI 06), with exact
correspondences from the warp. A homography has no motion prior, so these pairs always train the
"no prior" input (zero epipolar lines).

Pipeline (seeded; a rerun reuses what exists):
  1. For each frame of `extractor.data.load_frames` (its train / val split), PAIRS_PER_FRAME pairs:
     A is a random WIDTH x HEIGHT crop of the frame rescaled to cover it, B the same frame seen
     through `extractor.data.random_homography` (zoom 0.6-1.7 as forward motion gives, rotation,
     perspective, shift); DEGRADED_SHARE of the pairs are degraded, each image independently
     (`extractor.data.degrade`: blur, noise, JPEG). Written as `images/NNNNN_a.png`, `_b.png`
     and `homographies.json` (H maps A's pixels to B's).
  2. `dashpose features --max-keypoints KEYPOINTS`, the Rust SIFT exactly as at inference.
  3. `HomographyPairs` serves the pairs with the interface of `data.Sequence` (frames 2k and
     2k + 1 are pair k): A keypoint has a partner when its warp lands inside the other image
     (for B: its pre-image lies inside A's crop), none otherwise.
"""

import argparse
import json
import os
import subprocess

import cv2
import numpy as np

from extractor.data import degrade, load_frames, random_homography, repo_root, warp_points

from .data import KEYPOINTS, dashpose_binary, in_image, load_feat

WIDTH, HEIGHT = 640, 384
PAIRS_PER_FRAME = {"train": 2, "val": 1}
DEGRADED_SHARE = 0.5
# Nominal intrinsics for the K-normalised keypoint input: the frames' own are unknown, and a
# homography needs none; 0.6 x width is about KITTI's (718 px at 1241).
FOCAL_FRACTION = 0.6
SEED = {"train": 11, "val": 12}


def folder(out: str, split: str) -> str:
    return os.path.join(out, "homography", split)


def warped_pair(rng, frame: np.ndarray):
    """(A, B, H) from one grayscale frame, H mapping A's pixels to B's."""
    fh, fw = frame.shape
    cover = max(WIDTH / fw, HEIGHT / fh)
    f = cover * float(np.exp(rng.uniform(0.0, np.log(1.4))))
    big = cv2.resize(frame, (max(WIDTH, round(fw * f)), max(HEIGHT, round(fh * f))), interpolation=cv2.INTER_AREA)
    bh, bw = big.shape
    ox, oy = int(rng.integers(0, bw - WIDTH + 1)), int(rng.integers(0, bh - HEIGHT + 1))
    a = np.ascontiguousarray(big[oy:oy + HEIGHT, ox:ox + WIDTH])
    H = random_homography(rng, HEIGHT, WIDTH)
    crop = np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1]], np.float64)
    b = cv2.warpPerspective(big, H @ crop, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
    return a, b, H


def prepare(out: str, frames_dir: str) -> None:
    for split in ("train", "val"):
        root = folder(out, split)
        images, meta = os.path.join(root, "images"), os.path.join(root, "homographies.json")
        if not os.path.exists(meta):
            os.makedirs(images, exist_ok=True)
            rng = np.random.default_rng(SEED[split])
            homographies = []
            for frame in load_frames(frames_dir, split):
                for _ in range(PAIRS_PER_FRAME[split]):
                    a, b, H = warped_pair(rng, frame)
                    if rng.random() < DEGRADED_SHARE:
                        a, b = degrade(rng, a), degrade(rng, b)
                    k = len(homographies)
                    cv2.imwrite(os.path.join(images, f"{k:05d}_a.png"), a)
                    cv2.imwrite(os.path.join(images, f"{k:05d}_b.png"), b)
                    homographies.append(H.tolist())
            with open(meta + ".tmp", "w") as f:
                json.dump({"width": WIDTH, "height": HEIGHT, "H": homographies}, f)
            os.replace(meta + ".tmp", meta)
        feat = os.path.join(root, "feat")
        if not os.path.exists(os.path.join(feat, "DONE")):
            subprocess.run(
                [dashpose_binary(), "features", "--images", images, "--out", feat,
                 "--max-keypoints", str(KEYPOINTS)],
                check=True,
            )
            open(os.path.join(feat, "DONE"), "w").write(json.dumps({"keypoints": KEYPOINTS}))
        print(f"homography {split}: {root}", flush=True)


class HomographyPairs:
    """The warped pairs of one split, in memory, labelled like `data.Sequence`."""

    def __init__(self, out: str, split: str):
        root = folder(out, split)
        meta = json.load(open(os.path.join(root, "homographies.json")))
        self.name, self.split = f"homography-{split}", split
        self.width, self.height = meta["width"], meta["height"]
        f = FOCAL_FRACTION * self.width
        self.K = np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1]])
        self.H = [np.array(h) for h in meta["H"]]
        self.kp, self.desc = [], []
        for k in range(len(self.H)):
            for side in "ab":
                kp, desc = load_feat(os.path.join(root, "feat", f"{k:05d}_{side}.feat"))
                self.kp.append(kp)
                self.desc.append(desc)

    def __len__(self):
        return len(self.kp)

    def random_pair(self, rng):
        k = int(rng.integers(len(self.H)))
        return (2 * k, 2 * k + 1) if rng.random() < 0.5 else (2 * k + 1, 2 * k)

    def relative_pose(self, a, b):
        return None  # no motion prior exists for a homography

    def homography(self, a, b):
        """H taking frame a's pixels to frame b's."""
        H = self.H[min(a, b) // 2]
        return H if a < b else np.linalg.inv(H)

    def project(self, a, b, xy):
        """As `Sequence.project`: every keypoint is either seen in b (1) or has no partner (0)."""
        xy_b = warp_points(self.homography(a, b), xy)
        return xy_b, in_image(xy_b, self.width, self.height).astype(np.int8)

    def geometric_error_px(self, a, b, xa, xb):
        """Symmetric transfer error of matches under the true homography."""
        H = self.homography(a, b)
        return 0.5 * (np.linalg.norm(warp_points(H, xa) - xb, axis=1)
                      + np.linalg.norm(warp_points(np.linalg.inv(H), xb) - xa, axis=1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(repo_root(), "training", "runs", "matcher-data"))
    ap.add_argument("--frames-dir", default=os.path.join(repo_root(), "training", "runs", "frames"))
    args = ap.parse_args()
    prepare(args.out, args.frames_dir)


if __name__ == "__main__":
    main()
