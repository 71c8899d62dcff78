"""The extractor network: SuperPoint-style heads on a lightweight CNN sized for 2 CPU cores.

Input: grayscale image in [0, 1], shape (B, 1, H, W), H and W multiples of 8.
Outputs:
  logits      (B, 65, H/8, W/8)  64 pixel positions of each 8x8 cell plus a "no keypoint" dustbin
  descriptors (B, D,  H/8, W/8)  dense descriptor map, L2-normalised along D

The 64 in-cell logits are a full-resolution score map, unfolded into cells: a fixed
Shi-Tomasi response layer (`corner_response`, times a learned gain) plus a learned correction
from a small convolution on the first (1/2-resolution) stage. The dustbin logit, which decides
whether a cell has a repeatable keypoint at all, comes from the learned 1/8 features.
Two earlier heads that predicted the 64 positions with 1x1 convolutions on unshuffled pixels
and features (XFeat-style) had to learn 64 separate detectors and stayed at chance on the
in-cell position within the CPU budget (2 % exact after 250 steps). For export, `ExportWrapper` turns logits into a full-resolution heatmap.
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
        # Position logits come from a translation-equivariant score map (a 3x3 conv on the 1/2-res
        # features, 4 sub-pixels each, shuffled to full resolution), so one corner detector is
        # shared by all 64 in-cell positions; the dustbin logit comes from the 1/8 context.
        self.fine = nn.Sequential(
            nn.Conv2d(c1, 8, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(8, 4, 1),
        )
        self.corner_gain = nn.Parameter(torch.ones(()))
        self.dustbin = nn.Sequential(
            nn.Conv2d(c4, 64, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 1, 1),
        )
        self.desc = nn.Sequential(
            nn.Conv2d(c4, c4, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c4, desc_dim, 1),
        )

    def forward(self, image: torch.Tensor):
        half = self.enc_half(F.pixel_unshuffle(image, 2))
        feat = self.enc(half)
        score = F.pixel_shuffle(self.fine(half), 2) + self.corner_gain * corner_response(image)
        logits = torch.cat([F.pixel_unshuffle(score, CELL), self.dustbin(feat)], dim=1)
        desc = F.normalize(self.desc(feat), dim=1)
        return logits, desc


SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
# Floor of the log response: flat or saturated areas (min eigenvalue 0) get log(CORNER_EPS).
CORNER_EPS = 1e-5


def corner_response(image: torch.Tensor) -> torch.Tensor:
    """log of the Shi-Tomasi minimum eigenvalue of the 3x3 structure tensor, (B, 1, H, W).

    A fixed (not learned) layer: from scratch, learning to place a keypoint at the right one of
    64 in-cell pixels did not converge within the 2-core budget, so the learned score map is a
    correction added to this classical response (gain learned too).
    """
    k = torch.stack([SOBEL_X, SOBEL_X.t()])[:, None].to(image)
    g = F.conv2d(F.pad(image, (1, 1, 1, 1), mode="replicate"), k)
    gx, gy = g[:, :1], g[:, 1:]
    t = F.avg_pool2d(torch.cat([gx * gx, gy * gy, gx * gy], 1), 3, stride=1, padding=1, count_include_pad=False)
    xx, yy, xy = t[:, :1], t[:, 1:2], t[:, 2:]
    half_trace = 0.5 * (xx + yy)
    min_eig = half_trace - torch.sqrt(0.25 * (xx - yy) ** 2 + xy * xy + 1e-12)
    return torch.log(torch.clamp(min_eig, min=0.0) + CORNER_EPS)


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
