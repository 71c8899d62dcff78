"""Exports a trained matcher checkpoint to ONNX, checks it against torch, and times it.

  PYTHONPATH=. python -m matcher.export --ckpt runs/matcher/best.pt --out ../models/matcher.onnx

Interface (batch 1, keypoint counts N and M dynamic): inputs `kpts0` (1, N, 2) K-normalised
keypoints, `scores0` (1, N) detector score / the frame's max, `desc0` (1, N, 128) unit
descriptors, `lines0` (1, N, 3) unit epipolar lines of A's keypoints in B (K-normalised, zeros =
no prior), and `kpts1`, `scores1`, `desc1`, `lines1` for B (lines in A); outputs `scores`
(1, N, M), the score matrix, and `dustbin` (1,), the dustbin score; Sinkhorn (SINKHORN_ITERS
iterations, as in training) runs in Rust. The max abs
difference against torch (two random sizes) and the median ONNX Runtime ms at 1024 x 1024
keypoints on 2 threads go to `export.json` beside the checkpoint.
"""

import argparse
import json
import os
import time

import numpy as np
import torch

from .model import SINKHORN_ITERS, Exported, Matcher

INPUTS = ["kpts0", "scores0", "desc0", "lines0", "kpts1", "scores1", "desc1", "lines1"]


def example(n, m):
    def side(k):
        d = torch.nn.functional.normalize(torch.randn(1, k, 128), dim=-1)
        lines = torch.nn.functional.normalize(torch.randn(1, k, 3), dim=-1)
        return [torch.randn(1, k, 2) * 0.5, torch.rand(1, k), d, lines]

    return side(n) + side(m)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    ck = torch.load(a.ckpt, weights_only=False)
    # Checkpoints before the size options hold the default network and no "config".
    net = Matcher(**ck.get("config", {}))
    net.load_state_dict(ck["model"])
    net.eval()
    exported = Exported(net).eval()
    n, m = torch.export.Dim("n", min=2, max=8192), torch.export.Dim("m", min=2, max=8192)
    shapes = [{1: n if k < 4 else m} for k in range(len(INPUTS))]
    torch.onnx.export(
        exported, tuple(example(300, 280)), a.out, input_names=INPUTS, output_names=["scores", "dustbin"],
        dynamic_shapes=shapes, dynamo=True, opset_version=18,
    )
    import onnx

    model = onnx.load(a.out)
    onnx.save(model, a.out)
    if os.path.exists(a.out + ".data"):
        os.remove(a.out + ".data")
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(a.out, so, providers=["CPUExecutionProvider"])
    diffs = []
    for sizes in ((100, 130), (700, 512)):
        x = example(*sizes)
        with torch.no_grad():
            ref = net.score_matrix(*x).numpy()
        got = sess.run(None, {k: v.numpy() for k, v in zip(INPUTS, x)})[0]
        diffs.append(float(np.abs(got - ref).max()))
    x = {k: v.numpy() for k, v in zip(INPUTS, example(1024, 1024))}
    times = []
    for _ in range(7):
        t = time.perf_counter()
        sess.run(None, x)
        times.append((time.perf_counter() - t) * 1000)
    rec = {"ckpt": a.ckpt, "step": ck["step"], "max_abs_diff": max(diffs), "sinkhorn_iters": SINKHORN_ITERS,
           "ms_1024x1024_2threads_median": float(np.median(times)), "bytes": os.path.getsize(a.out)}
    json.dump(rec, open(os.path.join(os.path.dirname(a.ckpt), "export.json"), "w"), indent=1)
    print(rec)


if __name__ == "__main__":
    main()
