"""Export trained weights to ONNX (dynamic height/width) and check ONNX Runtime against torch.

  python -m extractor.export --ckpt runs/main/best.pt --out ../models/extractor.onnx   # from training/

The file takes `image` (1, 1, H, W) float in [0, 1], H and W multiples of 8, and returns
`heatmap` (1, 1, H, W) keypoint probabilities and `descriptors` (1, D, H/8, W/8), unit length
along D. Also prints parameters and convolution MACs/FLOPs at 1241x376 and 640x480.
"""

import argparse
import json

import numpy as np
import torch

from .model import ExportWrapper, Extractor, conv_macs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = torch.load(args.ckpt, weights_only=False)
    net = Extractor()
    net.load_state_dict(ck["model"])
    net.eval()
    wrapper = ExportWrapper(net).eval()
    example = torch.rand(1, 1, 240, 320)
    h, w = torch.export.Dim("h8", min=4, max=512), torch.export.Dim("w8", min=4, max=512)
    prog = torch.onnx.export(
        wrapper,
        (example,),
        dynamo=True,
        opset_version=18,
        input_names=["image"],
        output_names=["heatmap", "descriptors"],
        dynamic_shapes={"image": {2: 8 * h, 3: 8 * w}},
    )
    prog.save(args.out)

    import onnxruntime as ort

    sess = ort.InferenceSession(args.out, providers=["CPUExecutionProvider"])
    worst = 0.0
    for hh, ww in [(376, 1248), (480, 640), (64, 96)]:
        x = torch.rand(1, 1, hh, ww)
        with torch.no_grad():
            ref = wrapper(x)
        got = sess.run(None, {"image": x.numpy()})
        for r, g in zip(ref, got):
            assert r.shape == g.shape, (r.shape, g.shape)
            worst = max(worst, float(np.abs(r.numpy() - g).max()))
    params = sum(p.numel() for p in net.parameters())
    info = {
        "ckpt_step": ck.get("step"),
        "params": params,
        "gflops_1241x376": round(2 * conv_macs(net, 376, 1248) / 1e9, 3),
        "gflops_640x480": round(2 * conv_macs(net, 480, 640) / 1e9, 3),
        "max_abs_diff_torch_vs_ort": worst,
    }
    print(json.dumps(info))
    assert worst < 1e-3, "ONNX Runtime output differs from torch"


if __name__ == "__main__":
    main()
