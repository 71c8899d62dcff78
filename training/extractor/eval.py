"""Homography benchmark on held-out real frames: the exported ONNX model against OpenCV SIFT.

  python -m extractor.eval --onnx ../models/extractor.onnx --pairs 100      # from training/

Held-out frames: the validation split of data.py (last 20 % of each training video, last 6
ScanNet images), never KITTI. Each pair: the frame (resized to at most MAX_SIDE) and its warp by
a random homography of the training distribution (seeded), both clean or both degraded with
data.degrade at full strength. Per method, with the same keypoint budget:
  repeatability@3px: keypoints of A whose warp lands in B with a keypoint of B within 3 px;
  MMA@1/3/5px: mutual-nearest-neighbour descriptor matches whose warped error is below t;
  correct@3px: number of such matches per pair (mean).
`--scales` are the learned extractor's pyramid levels (default 1,0.7,0.5, as
src/pipeline/learned.rs PYRAMID_SCALES: each level area-downscaled, its share of the budget by
area, keypoints pooled in frame pixels); `--zoom LO HI` replaces the warps' scale range (1.7 3:
the zoom of a long forward step); `--ratio` adds Lowe's test after mutual NN.
`learned_ncc` is `learned_subpixel` with each match's B position re-localised by normalised
cross-correlation (`ncc_refine`, as src/pipeline/refine.rs does); `--ncc-half H --ncc-search S`
sets its template half-size and search range (the Rust defaults, 3 and 3, were chosen with this
script: mean MMA@1 over clean and degraded).
"""

import argparse
import json

import cv2
import numpy as np

from .data import SCALE_RANGE, degrade, load_frames, random_homography, warp_points
from .infer import MIN_SCORE, NMS_RADIUS, mutual_nn

MAX_SIDE = 640
THRESHOLDS = (1, 3, 5)
BORDER_PX = 4


class OnnxExtractor:
    def __init__(self, path, max_kp, threads, subpixel=False, scales=(1.0,)):
        self.subpixel = subpixel
        self.scales = scales
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        self.max_kp = max_kp

    def __call__(self, img):
        """Keypoints and descriptors of every pyramid level in `scales`, positions in `img`'s
        pixels; each level gets the share of the budget that its area has."""
        if self.scales == (1.0,):
            return self.single(img, self.max_kp)
        areas = np.array(self.scales) ** 2
        pts, desc = [], []
        h, w = img.shape
        for s, share in zip(self.scales, areas / areas.sum()):
            ws, hs = int(np.floor(w * s + 0.5)), int(np.floor(h * s + 0.5))  # Rust's f32::round
            level = img if s == 1.0 else cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA)
            p, d = self.single(level, int(round(self.max_kp * share)))
            pts.append((p + 0.5) * np.array([w / ws, h / hs]) - 0.5)
            desc.append(d)
        return np.concatenate(pts), np.concatenate(desc)

    def single(self, img, max_kp):
        h, w = img.shape
        x = np.pad(img, ((0, (-h) % 8), (0, (-w) % 8)), mode="edge").astype(np.float32)[None, None] / 255.0
        heat, desc = self.sess.run(None, {"image": x})
        heat = heat[0, 0, :h, :w]
        k = 2 * NMS_RADIUS + 1
        peak = cv2.dilate(heat, np.ones((k, k), np.uint8))
        keep = (heat >= peak) & (heat > MIN_SCORE)
        keep[:BORDER_PX], keep[-BORDER_PX:], keep[:, :BORDER_PX], keep[:, -BORDER_PX:] = False, False, False, False
        ys, xs = np.nonzero(keep)
        order = np.argsort(-heat[ys, xs])[:max_kp]
        pts = np.stack([xs[order], ys[order]], 1).astype(np.float64)
        if self.subpixel:
            pts = refine_subpixel(heat, pts)
        d = desc[0]
        u = np.clip((pts[:, 0] - 3.5) / 8, 0, d.shape[2] - 1)
        v = np.clip((pts[:, 1] - 3.5) / 8, 0, d.shape[1] - 1)
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        u1, v1 = np.minimum(u0 + 1, d.shape[2] - 1), np.minimum(v0 + 1, d.shape[1] - 1)
        fu, fv = u - u0, v - v0
        s = (d[:, v0, u0] * (1 - fu) * (1 - fv) + d[:, v0, u1] * fu * (1 - fv)
             + d[:, v1, u0] * (1 - fu) * fv + d[:, v1, u1] * fu * fv).T
        return pts, s / np.maximum(np.linalg.norm(s, axis=1, keepdims=True), 1e-9)


def refine_subpixel(heat, pts):
    """Per axis, the vertex of the parabola through the peak and its two neighbours (|offset| <= 0.5),
    as src/pipeline/learned.rs does."""
    x, y = pts[:, 0].astype(int), pts[:, 1].astype(int)
    c = heat[y, x]
    out = pts.copy()
    for axis, (dx, dy) in enumerate([(1, 0), (0, 1)]):
        lo, hi = heat[y - dy, x - dx], heat[y + dy, x + dx]
        den = lo - 2 * c + hi
        off = np.where(den < 0, 0.5 * (lo - hi) / np.where(den < 0, den, -1), 0.0)
        out[:, axis] += np.clip(off, -0.5, 0.5)
    return out


class SiftExtractor:
    def __init__(self, max_kp):
        self.sift = cv2.SIFT_create(nfeatures=max_kp)

    def __call__(self, img):
        kps, d = self.sift.detectAndCompute(img, None)
        if d is None:
            return np.zeros((0, 2)), np.zeros((0, 128))
        pts = np.array([k.pt for k in kps], np.float64)
        d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-9))  # RootSIFT, unit length
        return pts, d


def ncc_refine(img_a, img_b, pa, pb, half, search):
    """B positions of the matches (pa[k], pb[k]) re-localised by NCC, as src/pipeline/refine.rs:
    A's (2 half + 1)² template at round(pa) over ±search px around round(pb), parabola at the
    peak, plus A's sub-pixel part; kept where the patch crosses the edge, the template is flat or
    the peak NCC is <= 0."""
    out = pb.copy()
    r = half + search
    ra, rb = np.round(pa).astype(int), np.round(pb).astype(int)
    fa, fb = img_a.astype(np.float32), img_b.astype(np.float32)
    for k in range(len(pa)):
        (xa, ya), (xb, yb) = ra[k], rb[k]
        h, w = img_a.shape
        if not (r <= xa < w - r and r <= ya < h - r and r <= xb < w - r and r <= yb < h - r):
            continue
        t = fa[ya - half:ya + half + 1, xa - half:xa + half + 1]
        if t.std() < 1e-3:
            continue
        c = cv2.matchTemplate(fb[yb - r:yb + r + 1, xb - r:xb + r + 1], t, cv2.TM_CCOEFF_NORMED)
        iy, ix = np.unravel_index(np.argmax(c), c.shape)
        if c[iy, ix] <= 0:
            continue
        off = []
        for lo, hi, at in [(c[iy, ix - 1] if ix > 0 else None, c[iy, ix + 1] if ix < c.shape[1] - 1 else None, ix),
                           (c[iy - 1, ix] if iy > 0 else None, c[iy + 1, ix] if iy < c.shape[0] - 1 else None, iy)]:
            d = 0.0
            if lo is not None and hi is not None and lo - 2 * c[iy, ix] + hi < 0:
                d = float(np.clip(0.5 * (lo - hi) / (lo - 2 * c[iy, ix] + hi), -0.5, 0.5))
            off.append(at - search + d)
        out[k] = (xb + off[0] + pa[k, 0] - xa, yb + off[1] + pa[k, 1] - ya)
    return out


def score(pts_a, da, pts_b, db, H, shape_b, refine=None, ratio=1.0):
    """`refine(pa, pb)` (optional) re-localises the matched B positions before they are scored;
    `ratio` < 1 adds Lowe's ratio test on descriptor distances (as src/pipeline/matching.rs)."""
    h, w = shape_b
    res = {}
    if len(pts_a) == 0 or len(pts_b) == 0:
        return {"rep3": 0.0, **{f"mma{t}": 0.0 for t in THRESHOLDS}, "correct3": 0, "matches": 0}
    wa = warp_points(H, pts_a)
    inside = (wa[:, 0] >= 0) & (wa[:, 0] < w) & (wa[:, 1] >= 0) & (wa[:, 1] < h)
    dist = np.linalg.norm(wa[inside, None] - pts_b[None], axis=2)
    res["rep3"] = float((dist.min(1) < 3).mean()) if inside.any() else 0.0
    m = mutual_nn(da, db, ratio)
    matched_b = pts_b[m[:, 1]] if refine is None else refine(pts_a[m[:, 0]], pts_b[m[:, 1]])
    err = np.linalg.norm(wa[m[:, 0]] - matched_b, axis=1)
    for t in THRESHOLDS:
        res[f"mma{t}"] = float((err < t).mean()) if len(m) else 0.0
    res["correct3"] = int((err < 3).sum())
    res["matches"] = len(m)
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--onnx", required=True)
    ap.add_argument("--frames-dir", default="runs/frames")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--max-kp", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--variants", default="clean,degraded")
    ap.add_argument("--ncc-half", type=int, default=3)
    ap.add_argument("--ncc-search", type=int, default=3)
    ap.add_argument("--zoom", type=float, nargs=2, metavar=("LO", "HI"), default=SCALE_RANGE,
                    help="scale range of the warps (default: the training range); e.g. 1.7 3 for "
                         "the zoom of a long forward step")
    ap.add_argument("--scales", default="1,0.7,0.5",
                    help="pyramid levels of the learned extractor (default: Rust's PYRAMID_SCALES; 1 = the frame alone)")
    ap.add_argument("--ratio", type=float, default=1.0, help="ratio test after mutual NN (1 = none)")
    args = ap.parse_args()
    scales = tuple(float(v) for v in args.scales.split(","))
    frames = load_frames(args.frames_dir, "val")
    methods = {
        "learned": OnnxExtractor(args.onnx, args.max_kp, args.threads, scales=scales),
        "learned_subpixel": OnnxExtractor(args.onnx, args.max_kp, args.threads, subpixel=True, scales=scales),
        "opencv_sift": SiftExtractor(args.max_kp),
    }
    refined = {"learned_ncc": "learned_subpixel"}  # same keypoints, matches re-localised
    out = {}
    for variant in args.variants.split(","):
        rng = np.random.default_rng(args.seed)
        acc = {m: [] for m in [*methods, *refined]}
        for _ in range(args.pairs):
            img = frames[int(rng.integers(len(frames)))]
            f = MAX_SIDE / max(img.shape)
            a = cv2.resize(img, (int(img.shape[1] * f) // 8 * 8, int(img.shape[0] * f) // 8 * 8), interpolation=cv2.INTER_AREA)
            H = random_homography(rng, *a.shape, scale_range=tuple(args.zoom))
            b = cv2.warpPerspective(a, H, (a.shape[1], a.shape[0]))
            if variant == "degraded":
                a_in, b_in = degrade(rng, a), degrade(rng, b)
            else:
                a_in, b_in = a, b
            for name, ex in methods.items():
                pa, da = ex(a_in)
                pb, db = ex(b_in)
                acc[name].append(score(pa, da, pb, db, H, b.shape, ratio=args.ratio))
                for ref_name in [r for r, src in refined.items() if src == name]:
                    refine = lambda p, q: ncc_refine(a_in, b_in, p, q, args.ncc_half, args.ncc_search)
                    acc[ref_name].append(score(pa, da, pb, db, H, b.shape, refine, args.ratio))
        out[variant] = {m: {k: round(float(np.mean([r[k] for r in v])), 4) for k in v[0]} for m, v in acc.items()}
    print(json.dumps({"pairs": args.pairs, "max_kp": args.max_kp, "seed": args.seed,
                      "ncc": [args.ncc_half, args.ncc_search],
                      "zoom": list(args.zoom), "scales": list(scales), "ratio": args.ratio, **out}, indent=1))


if __name__ == "__main__":
    main()
