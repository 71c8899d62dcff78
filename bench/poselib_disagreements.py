#!/usr/bin/env python3
"""Problems of one `bench/poselib_compare.py` setting where dashpose and PoseLib disagree: re-runs
both on the written files (same seeds, options as the comparison) and lists the problems where one
ends more than twice as far off as the other (+1°), with both inlier counts.
usage: CARGO_TARGET_DIR=... bench/.venv/bin/python bench/poselib_disagreements.py [FOLDER]
       (default bench/out/poselib/n2000_o30)"""
import json, subprocess, sys, os, numpy as np, poselib
sys.path.insert(0, 'bench')
from poselib_compare import pose_error_deg
folder = sys.argv[1] if len(sys.argv) > 1 else 'bench/out/poselib/n2000_o30'
problems = json.load(open(os.path.join(folder, 'problems.json')))
bad = []
for i, p in enumerate(problems):
    path = os.path.join(folder, p['file'])
    fx, fy, cx, cy = p['K']
    R_gt = np.array(p['R']).reshape(3, 3); t_gt = np.array(p['t'])
    out = json.loads(subprocess.run([os.path.join(os.environ.get('CARGO_TARGET_DIR', 'target'), 'release', 'dashpose'), 'relpose', '--matches', path, '--intrinsics', f'{fx},{fy},{cx},{cy}', '--threshold', '1', '--max-iters', '10000', '--min-iters', '100', '--confidence', '0.9999', '--seed', str(i), '--json'], capture_output=True, text=True).stdout)
    e = pose_error_deg(np.array(out['R']).reshape(3, 3), np.array(out['t']), R_gt, t_gt)
    m = np.loadtxt(path, ndmin=2)
    cam = {"model": "PINHOLE", "width": 1241, "height": 376, "params": [fx, fy, cx, cy]}
    pose, info = poselib.estimate_relative_pose(np.ascontiguousarray(m[:, :2]), np.ascontiguousarray(m[:, 2:]), cam, cam, {"max_epipolar_error": 1.0, "max_iterations": 10000, "min_iterations": 100, "success_prob": 0.9999, "dyn_num_trials_mult": 1.0, "seed": i}, {})
    ep = pose_error_deg(pose.R, np.asarray(pose.t), R_gt, t_gt)
    if e > 2 * ep + 1 or ep > 2 * e + 1:
        bad.append((i, round(e, 2), round(ep, 2), out['inliers'], info['num_inliers']))
print(len(bad)); [print(b) for b in bad]
