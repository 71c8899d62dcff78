"""Exports a scorer checkpoint to ONNX and checks it against torch with ONNX Runtime.

  cd training && PYTHONPATH=. python -m scorer.export --ckpt runs/scorer/run/best.pt --out ../models/scorer.onnx

Interface: input `rows` (P, H, 72 + D) float32 with dynamic P and H (Rust passes P = 1 and the
batch's H ≤ 100); output `logits` (P, H). The max abs difference to torch on a random batch is
written to `export.json` beside the checkpoint.
"""

import argparse
import json
import os

import numpy as np
import torch

from .model import Scorer


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    ck = torch.load(a.ckpt)
    net = Scorer(ck["desc_dim"], ck["use_prior"], ck["use_desc"])
    net.load_state_dict(ck["net"])
    net.eval()
    width = 72 + ck["desc_dim"]
    example = torch.rand(1, 100, width)
    torch.onnx.export(
        net, (example,), a.out, input_names=["rows"], output_names=["logits"],
        dynamic_shapes={"rows": {0: torch.export.Dim("p"), 1: torch.export.Dim("h", min=2)}},
        dynamo=True, opset_version=18,
    )
    import onnx
    import onnxruntime as ort

    model = onnx.load(a.out)
    onnx.save(model, a.out)
    if os.path.exists(a.out + ".data"):
        os.remove(a.out + ".data")
    sess = ort.InferenceSession(a.out, providers=["CPUExecutionProvider"])
    diffs = {}
    for h in (100, 37):
        x = torch.rand(1, h, width) * torch.tensor([1.0] * 64 + [50.0] * 6 + [30.0] * 2 + [0.2] * (width - 72))
        ref = net(x).detach().numpy()
        got = sess.run(["logits"], {"rows": x.numpy()})[0]
        diffs[str(h)] = float(np.abs(ref - got).max())
    out = {"onnx": a.out, "max_abs_diff": diffs, "step": ck["step"]}
    json.dump(out, open(os.path.join(os.path.dirname(a.ckpt), "export.json"), "w"), indent=1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
