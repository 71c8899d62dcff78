"""Loads the rows `dashpose harvest` writes (see src/commands/harvest.rs) and computes the labels.

Per pair: `feats` (H, W) float32, the scorer's input rows exactly as Rust builds them
(src/pipeline/scorer.rs::FeatureBuilder): [64 CDF | 6 seed d² under the prior | 2 angles (deg)
between the hypothesis and the prior | D descriptor]. Files harvested before the two angles
existed (no `prior_pose_features` in the JSON) get them computed here from the stored poses, with
the formulas of `RelativePose::error_against`; `err` (H,) the hypothesis's pose error against the
ground truth, mean of the rotation angle and the translation-direction angle (degrees, the
paper's label input); `max_err` (H,) the protocol's max of the two (what AUC uses); `inliers` (H,).

Label (paper III-C): mean(R_err, t_err) mapped linearly from [0°, 20°] to [1, 0]; beyond 20° the
label is 0 (negative).
"""

import json

import numpy as np

LABEL_ZERO_DEG = 20.0
TOP = 100


def label_from_errors(rot_deg, trans_deg):
    """The paper's label: 1 at a mean error of 0°, linear to 0 at 20°, 0 beyond."""
    mean = 0.5 * (np.asarray(rot_deg, dtype=np.float64) + np.asarray(trans_deg, dtype=np.float64))
    return np.clip(1.0 - mean / LABEL_ZERO_DEG, 0.0, 1.0)


def rotation_error_deg(r, r_gt):
    """Angle of R^T R_gt for stacks r (H, 3, 3) against one r_gt (3, 3)."""
    tr = np.einsum("hij,ij->h", r, r_gt)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def translation_error_deg(t, t_gt):
    """Angle between directions, t (H, 3) against t_gt (3,); a zero vector is 90° off."""
    tn = np.linalg.norm(t, axis=1) * np.linalg.norm(t_gt)
    cos = np.where(tn > 0, t @ t_gt / np.maximum(tn, 1e-12), 0.0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def load(prefix):
    """List of pair dicts from PREFIX.json / PREFIX.f32."""
    meta = json.load(open(prefix + ".json"))
    width, tail = meta["feature_width"], meta["pose_floats"]
    if width is None:
        return []
    rows = np.fromfile(prefix + ".f32", dtype="<f4").reshape(-1, width + tail)
    pairs = []
    for p in meta["pairs"]:
        block = rows[p["row"]: p["row"] + p["count"]]
        gt = np.array(p["gt"], dtype=np.float64).reshape(3, 4)
        prior = np.array(p["prior"], dtype=np.float64).reshape(3, 4)
        r = block[:, width: width + 9].reshape(-1, 3, 3).astype(np.float64)
        t = block[:, width + 9: width + 12].astype(np.float64)
        rot = rotation_error_deg(r, gt[:, :3])
        trans = translation_error_deg(t, gt[:, 3])
        feats = block[:, :width]
        if meta.get("prior_pose_features", 0) == 0:
            agree = np.stack([rotation_error_deg(r, prior[:, :3]),
                              translation_error_deg(t, prior[:, 3])], axis=1).astype(np.float32)
            feats = np.concatenate([feats[:, :70], agree, feats[:, 70:]], axis=1)
        prior_rot = rotation_error_deg(prior[None, :, :3], gt[:, :3])[0]
        prior_trans = translation_error_deg(prior[None, :, 3], gt[:, 3])[0]
        pairs.append({
            "name": f"{p['name_a']} {p['name_b']}",
            "feats": np.ascontiguousarray(feats),
            "err": 0.5 * (rot + trans),
            "max_err": np.maximum(rot, trans),
            "label": label_from_errors(rot, trans).astype(np.float32),
            "inliers": block[:, width + 12],
            "matches": p["matches"],
            "prior_err": max(prior_rot, prior_trans),
            # Distance of each hypothesis to the prior (max of rotation and direction angles): the
            # non-learned "nearest to the prior" pick of train.py's validation.
            "to_prior": np.maximum(rotation_error_deg(r, prior[:, :3]),
                                   translation_error_deg(t, prior[:, 3])),
        })
    return pairs


def pose_auc(errors, thresholds=(5.0, 10.0, 20.0)):
    """SuperGlue's AUC (trapezoid of recall over sorted errors up to each threshold)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    recall = np.arange(1, len(e) + 1) / max(len(e), 1)
    out = []
    for th in thresholds:
        i = np.searchsorted(e, th)
        x = np.r_[0.0, e[:i], th]
        y = np.r_[0.0, recall[:i], recall[i - 1] if i else 0.0]
        out.append(float(np.trapezoid(y, x) / th))
    return out
