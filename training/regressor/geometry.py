"""Pose helpers shared by the regressor's data, training and evaluation (numpy).

Conventions as the Rust crate: poses.txt rows are camera-to-world T_w_c; the relative pose of a
pair is T_b_a (x_b = R x_a + t); quaternions are (w, x, y, z) with w >= 0.
"""

import numpy as np


def read_poses(path: str) -> np.ndarray:
    rows = np.loadtxt(path, ndmin=2)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :4] = rows.reshape(-1, 3, 4)
    return out


def relative_pose(T_w_a: np.ndarray, T_w_b: np.ndarray):
    T = np.linalg.inv(T_w_b) @ T_w_a
    return T[:3, :3], T[:3, 3]


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_error_deg(q_est, t_est, q_gt, t_gt):
    """The paper's metric per pair: max(rotation angle error, translation direction angle)."""
    R_err = rotation_from_quat(q_est).T @ rotation_from_quat(q_gt)
    rot = np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
    c = np.dot(t_est, t_gt) / max(np.linalg.norm(t_est) * np.linalg.norm(t_gt), 1e-12)
    trans = np.degrees(np.arccos(np.clip(c, -1, 1)))
    return max(rot, trans), rot, trans


def pose_auc(errors, thresholds=(5, 10, 20)):
    """SuperGlue's AUC of the error CDF (the same definition as `geometry::pose_auc`)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    recall = np.arange(1, len(e) + 1) / len(e)
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out = []
    for th in thresholds:
        i = np.searchsorted(e, th)
        x = np.r_[e[:i], th]
        y = np.r_[recall[:i], recall[i - 1]]
        out.append(float(np.trapezoid(y, x) / th))
    return out
