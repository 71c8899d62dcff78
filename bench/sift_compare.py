#!/usr/bin/env python3
"""dashpose SIFT (Rust) against OpenCV SIFT in ONE run, same frames, same keypoint budget.

Three sections, each printed as a markdown table (raw JSON to bench/out/sift_compare.json):
  1. homographies: repeatability and matching score under a fixed seeded set of random
     homographies of real frames (KITTI 06 by default; --tune-video uses frames of a video
     without poses instead, the set the defaults were chosen on);
  2. speed: ms per frame at 1241x376 (a KITTI frame resized), median of --runs runs after a
     warm-up, 2 threads on both sides (RAYON_NUM_THREADS=2, cv2.setNumThreads(2));
  3. pose (unless --skip-pose): relative-pose AUC@5/10/20 on the KITTI 06 pairs, clean and
     degraded (../shared/bench/degrade.py, seed 0), with the SAME matcher (mutual NN + ratio 0.8)
     and the SAME robust estimator (PoseLib, 1 px) for both feature sets.

Our side is examples/sift_dump.rs (release build), which writes Features::to_bytes blobs.

usage: bench/.venv/bin/python bench/sift_compare.py [--data DIR] [--variants default,no-upsample]
       [--budget 4000] [--runs 21] [--skip-pose] [--tune-video FILE]
"""
import argparse, glob, json, os, struct, subprocess, sys, time
import numpy as np
import cv2

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "bench", "out", "sift_compare")
TARGET = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
DUMP = os.path.join(TARGET, "release", "examples", "sift_dump")

# Our variants: name -> sift_dump flags. "default" is SiftOptions::default().
VARIANTS = {
    "default": [],
    "no-upsample": ["--no-upsample"],
    "no-spread": ["--spread-cell-px", "0"],
    "spread-32": ["--spread-cell-px", "32"],
    "plain-sift": ["--plain-sift"],
    "opencv-like": ["--plain-sift", "--spread-cell-px", "0"],
}
EPS_PX = 3.0          # correctness radius of repeatability and matching score (SuperPoint's ε)
RATIO = 0.8           # Lowe ratio, as the pipeline's matcher
MASK_MARGIN_PX = 8    # keypoints this close to the warped frame's border are not counted
SPEED_SIZE = (1241, 376)


def read_feat(path):
    b = open(path, "rb").read()
    assert b[:8] in (b"DPFEAT01", b"DPFEAT02", b"DPFEAT03"), path
    w, h, n, d = struct.unpack("<4I", b[8:24])
    f = np.frombuffer(b, dtype="<f4", count=n * (5 + d), offset=24)  # later sections not read
    kp = f[: n * 5].reshape(n, 5)
    desc = f[n * 5:].reshape(n, d)
    return kp[:, :2].astype(np.float64), desc.astype(np.float32)


def run_ours(flags, images, outdir, repeat=0, budget=4000):
    os.makedirs(outdir, exist_ok=True)
    env = dict(os.environ, RAYON_NUM_THREADS="2")
    cmd = [DUMP, "--out", outdir, "--max-keypoints", str(budget), "--repeat", str(repeat)] + flags + list(images)
    res = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    lines = [json.loads(l) for l in res.stdout.splitlines() if l.strip()]
    feats = {os.path.splitext(os.path.basename(l["image"]))[0]: read_feat(l["features"]) for l in lines}
    return feats, lines


def opencv_sift(img, budget, root=False):
    sift = cv2.SIFT_create(nfeatures=budget)
    kp, d = sift.detectAndCompute(img, None)
    xy = np.float64([k.pt for k in kp]).reshape(-1, 2)
    if d is None:
        return xy, np.zeros((0, 128), np.float32)
    d = d.astype(np.float32)
    if root:
        d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12))
    return xy, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def mutual_ratio_matches(da, db, ratio=RATIO):
    """The pipeline's matcher (src/pipeline/matching.rs) on unit descriptors."""
    if len(da) < 1 or len(db) < 2:
        return np.zeros((0, 2), int)
    s = da @ db.T
    j = np.argmax(s, 1)
    top2 = -np.partition(-s, 1, axis=1)[:, :2]
    d1 = np.sqrt(np.maximum(2 - 2 * top2[:, 0], 0))
    d2 = np.sqrt(np.maximum(2 - 2 * top2[:, 1], 0))
    i_for_j = np.argmax(s, 0)
    keep = (d1 < ratio * d2) & (i_for_j[j] == np.arange(len(da)))
    return np.stack([np.nonzero(keep)[0], j[keep]], 1)


def random_homography(rng, w, h):
    """Dashcam-plausible warp: rotation ±20°, scale 0.75-1.33 (log-uniform), perspective tilt
    up to ±15 % across the frame, shift up to ±5 %, about the frame centre."""
    c = np.array([[1, 0, w / 2], [0, 1, h / 2], [0, 0, 1.0]])
    ci = np.linalg.inv(c)
    a = np.radians(rng.uniform(-20, 20))
    s = np.exp(rng.uniform(np.log(0.75), np.log(1.33)))
    rs = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    p = np.array([[1, 0, 0], [0, 1, 0], [rng.uniform(-0.3, 0.3) / w, rng.uniform(-0.3, 0.3) / h, 1]])
    t = np.array([[1, 0, rng.uniform(-0.05, 0.05) * w], [0, 1, rng.uniform(-0.05, 0.05) * h], [0, 0, 1]])
    return t @ c @ rs @ p @ ci


def project(H, xy):
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    return p[:, :2] / p[:, 2:3]


def inside(mask, xy):
    x, y = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
    ok = (x >= 0) & (y >= 0) & (x < mask.shape[1]) & (y < mask.shape[0])
    out = np.zeros(len(xy), bool)
    out[ok] = mask[y[ok], x[ok]] > 0
    return out


def nearest_dist(a, b):
    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), np.inf)
    out = np.empty(len(a))
    for s in range(0, len(a), 1024):
        d = ((a[s:s + 1024, None, :] - b[None, :, :]) ** 2).sum(-1)
        out[s:s + 1024] = np.sqrt(d.min(1))
    return out


def homography_metrics(fa, fb, H, mask_b):
    (xa, da), (xb, db) = fa, fb
    pa = project(H, xa)
    va, vb = inside(mask_b, pa), inside(mask_b, xb)
    na, nb = int(va.sum()), int(vb.sum())
    rep_a = nearest_dist(pa[va], xb[vb]) < EPS_PX
    rep_b = nearest_dist(xb[vb], pa[va]) < EPS_PX
    rep = (rep_a.sum() + rep_b.sum()) / max(na + nb, 1)
    m = mutual_ratio_matches(da, db)
    correct = int((np.linalg.norm(pa[m[:, 0]] - xb[m[:, 1]], axis=1) < EPS_PX).sum()) if len(m) else 0
    return {"kp_a": len(xa), "kp_b": len(xb), "valid_a": na, "valid_b": nb, "repeatability": float(rep),
            "matches": len(m), "correct": correct, "precision": correct / max(len(m), 1),
            "matching_score": correct / max((na + nb) / 2, 1)}


def homography_section(images, a, workdir):
    rng = np.random.default_rng(a.seed)
    pairs = []
    for path in images:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        h, w = img.shape
        for k in range(a.warps):
            H = random_homography(rng, w, h)
            warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
            mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, (w, h), flags=cv2.INTER_NEAREST)
            mask = cv2.erode(mask, np.ones((2 * MASK_MARGIN_PX + 1,) * 2, np.uint8))
            stem = os.path.splitext(os.path.basename(path))[0]
            src = os.path.join(workdir, f"{stem}.png")
            dst = os.path.join(workdir, f"{stem}_w{k}.png")
            cv2.imwrite(src, img)
            cv2.imwrite(dst, warped)
            pairs.append((src, dst, H, mask))
    files = sorted({p for s, d, _, _ in pairs for p in (s, d)})
    methods = {}
    for name in a.variants:
        feats, _ = run_ours(VARIANTS[name], files, os.path.join(workdir, "ours_" + name), budget=a.budget)
        methods["dashpose " + name] = lambda p, f=feats: f[os.path.splitext(os.path.basename(p))[0]]
    cache = {}
    for root in (False, True):
        label = "opencv SIFT" + (" +RootSIFT" if root else "")
        def cv_feat(p, root=root):
            if (p, root) not in cache:
                cache[(p, root)] = opencv_sift(cv2.imread(p, cv2.IMREAD_GRAYSCALE), a.budget, root)
            return cache[(p, root)]
        methods[label] = cv_feat
    rows = {}
    for label, feat in methods.items():
        per = [homography_metrics(feat(s), feat(d), H, mask) for s, d, H, mask in pairs]
        rows[label] = {k: float(np.mean([p[k] for p in per])) for k in per[0]}
        rows[label]["pairs"] = len(per)
    return rows


def speed_section(frame, a, workdir):
    img = cv2.resize(cv2.imread(frame, cv2.IMREAD_GRAYSCALE), SPEED_SIZE, interpolation=cv2.INTER_AREA)
    path = os.path.join(workdir, "speed_1241x376.png")
    cv2.imwrite(path, img)
    cv2.setNumThreads(2)
    out = {}
    # Two alternating rounds: the machine is shared, so a load spike shows up as a round mismatch.
    for rnd in range(2):
        for name in a.variants:
            _, lines = run_ours(VARIANTS[name], [path], os.path.join(workdir, "speed_" + name), a.runs, a.budget)
            out.setdefault("dashpose " + name, []).append({"median_ms": lines[0]["median_ms"], "keypoints": lines[0]["keypoints"]})
        sift = cv2.SIFT_create(nfeatures=a.budget)
        kp, _ = sift.detectAndCompute(img, None)
        times = []
        for _ in range(a.runs):
            t = time.perf_counter()
            sift.detectAndCompute(img, None)
            times.append(1e3 * (time.perf_counter() - t))
        out.setdefault("opencv SIFT", []).append({"median_ms": float(np.median(times)), "keypoints": len(kp)})
    return out


def pose_auc(errors, thresholds=(5, 10, 20)):
    errors = np.sort(np.asarray(errors, dtype=float))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors, recall = np.r_[0.0, errors], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r, e = np.r_[recall[:last], recall[last - 1]], np.r_[errors[:last], t]
        out.append(float(np.trapezoid(r, x=e) / t))
    return out


def pose_error(R, t, R_gt, t_gt):
    e_r = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
    c = np.dot(t, t_gt) / max(np.linalg.norm(t) * np.linalg.norm(t_gt), 1e-12)
    return max(e_r, np.degrees(np.arccos(np.clip(c, -1, 1))))


def pose_section(seq, a, workdir, tag):
    import poselib
    fx, fy, cx, cy = [float(v) for v in open(os.path.join(seq, "calib.txt")).read().split()[:4]]
    cam = {"model": "PINHOLE", "width": 2000, "height": 2000, "params": [fx, fy, cx, cy]}
    pairs = []
    for line in open(os.path.join(seq, "pairs_gap5-13.txt")):
        p = line.split()
        if len(p) >= 15:
            T = np.array([float(v) for v in p[3:15]]).reshape(3, 4)
            pairs.append((p[0], p[1], T[:, :3], T[:, 3]))
    names = sorted({n for p in pairs for n in p[:2]})
    images = [os.path.join(seq, "images", n) for n in names]
    methods = {}
    for name in a.pose_variants:
        feats, _ = run_ours(VARIANTS[name], images, os.path.join(workdir, f"pose_{tag}_{name}"), budget=a.budget)
        methods["dashpose " + name] = {n: feats[os.path.splitext(n)[0]] for n in names}
    methods["opencv SIFT"] = {n: opencv_sift(cv2.imread(p, cv2.IMREAD_GRAYSCALE), a.budget) for n, p in zip(names, images)}
    rows = {}
    for label, feats in methods.items():
        errs, inl = [], []
        for n0, n1, R_gt, t_gt in pairs:
            (x0, d0), (x1, d1) = feats[n0], feats[n1]
            m = mutual_ratio_matches(d0, d1)
            if len(m) < 5:
                errs.append(np.inf)
                continue
            pose, info = poselib.estimate_relative_pose(x0[m[:, 0]], x1[m[:, 1]], cam, cam,
                                                        {"max_epipolar_error": 1.0, "seed": 0}, {})
            errs.append(pose_error(pose.R, np.asarray(pose.t), R_gt, t_gt))
            inl.append(info["num_inliers"])
        auc = pose_auc(errs)
        rows[label] = {"auc5": auc[0], "auc10": auc[1], "auc20": auc[2], "pairs": len(errs),
                       "median_err_deg": float(np.median(errs)), "median_inliers": float(np.median(inl))}
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=os.environ.get("DASHPOSE_DATA", os.path.join(ROOT, "..", "shared", "data")))
    ap.add_argument("--frames", default="000000,000010,000020,000030,000040,000050")
    ap.add_argument("--warps", type=int, default=4, help="homographies per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", type=int, default=4000)
    ap.add_argument("--runs", type=int, default=21)
    ap.add_argument("--variants", default="default,no-upsample")
    ap.add_argument("--pose-variants", default="default")
    ap.add_argument("--skip-pose", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--tune-video", default=None, help="homography section on frames of this video instead of KITTI")
    a = ap.parse_args()
    a.variants = a.variants.split(",")
    a.pose_variants = a.pose_variants.split(",")
    for name in a.variants + a.pose_variants:
        # "spread-N": the default with an N px spread grid.
        if name.startswith("spread-") and name not in VARIANTS:
            VARIANTS[name] = ["--spread-cell-px", name.split("-", 1)[1]]
        if name not in VARIANTS:
            sys.exit(f"unknown variant {name}: one of {', '.join(VARIANTS)} or spread-N")
    if not os.access(DUMP, os.X_OK):
        sys.exit(f"{DUMP} missing: cargo build --release --example sift_dump")
    kitti = os.path.join(a.data, "kitti_odom_06_f000-050")
    workdir = os.path.join(OUT, "work")
    os.makedirs(workdir, exist_ok=True)
    if a.tune_video:
        cap, images, i = cv2.VideoCapture(a.tune_video), [], 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if i % 30 == 15:
                p = os.path.join(workdir, f"tune_{i:04d}.png")
                cv2.imwrite(p, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
                images.append(p)
            i += 1
    else:
        images = [os.path.join(kitti, "images", f + ".png") for f in a.frames.split(",")]
    report = {"opencv": cv2.__version__, "budget": a.budget, "homography_images": images,
              "load_avg_start": os.getloadavg()}
    report["homography"] = homography_section(images, a, workdir)
    print(f"\n### Homographies ({len(images)} frames x {a.warps} warps, seed {a.seed}, budget {a.budget}, eps {EPS_PX} px)\n")
    print("| method | keypoints | repeatability | matches | correct | precision | matching score |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k, r in report["homography"].items():
        print(f"| {k} | {r['kp_a']:.0f} | {r['repeatability']:.3f} | {r['matches']:.0f} | {r['correct']:.0f} "
              f"| {r['precision']:.3f} | {r['matching_score']:.3f} |")
    if not a.skip_speed:
        report["speed"] = speed_section(os.path.join(kitti, "images", "000000.png"), a, workdir)
        print(f"\n### Speed (1241x376, 2 threads, median of {a.runs} runs; two alternating rounds)\n")
        print("| method | ms/frame round 1 | ms/frame round 2 | keypoints |")
        print("| --- | --- | --- | --- |")
        for k, r in report["speed"].items():
            print(f"| {k} | {r[0]['median_ms']:.1f} | {r[1]['median_ms']:.1f} | {r[0]['keypoints']} |")
    if not a.skip_pose:
        degraded = os.path.join(ROOT, "bench", "out", "kitti06_degraded")
        if not os.path.isdir(os.path.join(degraded, "images")):
            subprocess.run([sys.executable, os.path.join(a.data, "..", "bench", "degrade.py"), kitti, degraded], check=True)
        report["pose"] = {}
        print("\n### Relative pose, KITTI 06 pairs (same matcher: MNN + ratio 0.8; same RANSAC: PoseLib 1 px)\n")
        print("| sequence | features | AUC@5 | AUC@10 | AUC@20 | median err (deg) | median inliers |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for tag, seq in (("clean", kitti), ("degraded", degraded)):
            rows = pose_section(seq, a, workdir, tag)
            report["pose"][tag] = rows
            for k, r in rows.items():
                print(f"| {tag} | {k} | {r['auc5']:.4f} | {r['auc10']:.4f} | {r['auc20']:.4f} "
                      f"| {r['median_err_deg']:.3f} | {r['median_inliers']:.0f} |")
    report["load_avg_end"] = os.getloadavg()
    with open(os.path.join(OUT, "sift_compare.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"\nraw: {os.path.relpath(os.path.join(OUT, 'sift_compare.json'), ROOT)}; load avg "
          f"{report['load_avg_start'][0]:.1f} -> {report['load_avg_end'][0]:.1f}")


if __name__ == "__main__":
    main()
