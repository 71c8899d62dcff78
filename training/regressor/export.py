"""Exports a trained regressor checkpoint to ONNX and checks it against torch.

  PYTHONPATH=. python -m regressor.export --ckpt runs/regressor/best.pt --out ../models/regressor.onnx

Interface: input `corr` (N, 5, H/8, W/8) float32, dynamic N/H/W; outputs `quat` (N, 4) unit
(w, x, y, z) with w >= 0 and `trans` (N, 3) unit, of T_b_a. The max abs difference against torch
on a random 24x80 and 60x80 map is written to `export.json` beside the checkpoint.
"""

import argparse
import json
import os

import numpy as np
import torch

from .model import Regressor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    ck = torch.load(a.ckpt)
    net = Regressor(ck["width"])
    net.load_state_dict(ck["net"])
    net.eval()
    example = torch.randn(1, 5, 24, 80)
    torch.onnx.export(
        net, (example,), a.out, input_names=["corr"], output_names=["quat", "trans"],
        dynamic_shapes={"corr": {0: torch.export.Dim("n"), 2: torch.export.Dim("h", min=2),
                                 3: torch.export.Dim("w", min=2)}},
        dynamo=True, opset_version=18,
    )
    import onnx

    model = onnx.load(a.out)
    onnx.save(model, a.out)  # one self-contained file (no external data)
    if os.path.exists(a.out + ".data"):
        os.remove(a.out + ".data")
    import onnxruntime as ort

    sess = ort.InferenceSession(a.out, providers=["CPUExecutionProvider"])
    diffs = []
    for h, w in ((24, 80), (60, 80)):
        x = torch.randn(2, 5, h, w)
        with torch.no_grad():
            q, t = net(x)
        qo, to = sess.run(None, {"corr": x.numpy()})
        diffs.append(float(max(np.abs(qo - q.numpy()).max(), np.abs(to - t.numpy()).max())))
    rec = {"ckpt": a.ckpt, "step": ck["step"], "width": ck["width"], "max_abs_diff": max(diffs),
           "bytes": os.path.getsize(a.out)}
    json.dump(rec, open(os.path.join(os.path.dirname(a.ckpt), "export.json"), "w"), indent=1)
    print(rec)


if __name__ == "__main__":
    main()
