"""The extractor network: SuperPoint-style heads on a lightweight CNN sized for 2 CPU cores.

Input: grayscale image in [0, 1], shape (B, 1, H, W), H and W multiples of 8.
Outputs:
  logits      (B, 65, H/8, W/8)  64 pixel positions of each 8x8 cell plus a "no keypoint" dustbin
  descriptors (B, D,  H/8, W/8)  dense descriptor map, L2-normalised along D

The keypoint head sees the encoder's 1/8 features, the first (1/2-resolution) stage's features
of its cell and the raw 8x8 pixels of its cell (pixel unshuffle, as XFeat does), so localisation
inside a cell does not have to survive three strided convolutions. A first version without the
1/2-resolution features localised poorly after 500 steps (1 px matching accuracy 0.04). For export, `ExportWrapper` turns logits into a full-resolution heatmap.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

CELL = 8


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class Extractor(nn.Module):
    def __init__(self, widths=(16, 32, 64, 128), desc_dim: int = 128):
        super().__init__()
        c1, c2, c3, c4 = widths
        self.widths = tuple(widths)
        self.desc_dim = desc_dim
        # 1/2 resolution via pixel unshuffle (4 channels), then stride-2 stages to 1/8.
        self.enc_half = nn.Sequential(conv_bn(4, c1), conv_bn(c1, c1))
        self.enc = nn.Sequential(
            conv_bn(c1, c2, stride=2),  # 1/4
            conv_bn(c2, c2),
            conv_bn(c2, c3, stride=2),  # 1/8
            conv_bn(c3, c3),
            conv_bn(c3, c4),
        )
        self.det = nn.Sequential(
            nn.Conv2d(c4 + c1 * (CELL // 2) ** 2 + CELL * CELL, 96, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(96, 96, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(96, CELL * CELL + 1, 1),
        )
        self.desc = nn.Sequential(
            nn.Conv2d(c4, c4, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c4, desc_dim, 1),
        )

    def forward(self, image: torch.Tensor):
        half = self.enc_half(F.pixel_unshuffle(image, 2))
        feat = self.enc(half)
        # Fine detail for localisation: the 1/2-resolution features and raw pixels of each cell.
        fine = [F.pixel_unshuffle(half, CELL // 2), F.pixel_unshuffle(image, CELL)]
        logits = self.det(torch.cat([feat] + fine, dim=1))
        desc = F.normalize(self.desc(feat), dim=1)
        return logits, desc


def logits_to_heatmap(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the 65 bins, dustbin dropped, cells unfolded: (B, 1, H, W)."""
    prob = torch.softmax(logits, dim=1)[:, :-1]
    return F.pixel_shuffle(prob, CELL)


class ExportWrapper(nn.Module):
    """What the ONNX file computes: heatmap (1, 1, H, W) and descriptors (1, D, H/8, W/8)."""

    def __init__(self, net: Extractor):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor):
        logits, desc = self.net(image)
        return logits_to_heatmap(logits), desc


def conv_macs(net: nn.Module, height: int, width: int) -> int:
    """Multiply-accumulates of all convolutions for one (1, 1, H, W) frame (hooks on a dry run)."""
    total = 0

    def hook(module, _inputs, output):
        nonlocal total
        k = module.kernel_size[0] * module.kernel_size[1]
        total += output.numel() * (module.in_channels // module.groups) * k

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        was = net.training
        net.eval()
        net(torch.zeros(1, 1, height, width))
        net.train(was)
    for h in handles:
        h.remove()
    return total
