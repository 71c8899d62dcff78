"""The motion-prior regressor (paper III-A): a ResNet-like CNN from the correlation map S_c
(B, 5, H/8, W/8) to a unit quaternion (w, x, y, z; w >= 0) and a unit translation of T_b_a.

The input is already at 1/8 resolution, so the stem does not downsample; each stage halves the map
(24x80 -> 2x5 for KITTI's aspect); global average pooling makes any map size (any camera aspect)
valid. Two widths:
  "paper": bottleneck stages of 64/256/512/1024/2048 output channels (the paper's ResNet stages);
  "small": the same bottleneck stages at half the width (32/128/256/512/1024), a quarter of the
  parameters, for 2 CPU cores and a small committed file. Which one is committed
  is decided by the ablation in `models/regressor.md` (same pairs, same steps).
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

WIDTHS = {
    "paper": (64, 256, 512, 1024, 2048),
    "small": (32, 128, 256, 512, 1024),
}


class Bottleneck(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        mid = cout // 4
        self.body = nn.Sequential(
            nn.Conv2d(cin, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, stride, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        return F.relu(self.body(x) + (x if self.skip is None else self.skip(x)))


class Regressor(nn.Module):
    def __init__(self, width: str = "small"):
        super().__init__()
        w = WIDTHS[width]
        block = Bottleneck
        self.width = width
        self.stem = nn.Sequential(nn.Conv2d(5, w[0], 3, 1, 1, bias=False), nn.BatchNorm2d(w[0]), nn.ReLU(inplace=True))
        stages = []
        for i in range(1, len(w)):
            stages.append(block(w[i - 1], w[i], 2))
        self.stages = nn.Sequential(*stages)
        self.head = nn.Sequential(nn.Linear(w[-1], 256), nn.ReLU(inplace=True), nn.Linear(256, 7))

    def forward(self, corr):
        x = self.stages(self.stem(corr))
        out = self.head(x.mean(dim=(2, 3)))
        q = F.normalize(out[:, :4], dim=1)
        q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
        t = F.normalize(out[:, 4:], dim=1)
        return q, t


def conv_macs(net: nn.Module, h: int, w: int) -> int:
    total = 0

    def hook(m, inp, out):
        nonlocal total
        if isinstance(m, nn.Conv2d):
            total += out.numel() * m.in_channels * m.kernel_size[0] * m.kernel_size[1] // m.groups
        elif isinstance(m, nn.Linear):
            total += m.in_features * m.out_features

    hs = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    net.eval()
    with torch.no_grad():
        net(torch.zeros(1, 5, h, w))
    for x in hs:
        x.remove()
    return total
