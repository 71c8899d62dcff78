"""The prior-aware hypothesis scorer (paper III-C; sizes from ../shared/DESIGN.md step 4).

Input `rows` (P, H, W): per pair P, H hypotheses (the top 100 by inlier count), each row
`[b_1..b_64 | 6 sorted squared Sampson distances (px²) of the seeds under the prior | rotation
and translation-direction angle (deg) between the hypothesis and the prior | D-dim mean of
|d_a - d_b| over the seeds]` (W = 72 + D). Output `logits` (P, H); the pick is the argmax,
the confidence sigmoid(logit) (trained against the label of data.py).

Branches (Linear → SetNorm → ReLU each):
  inlier CDF  64 → 64 → 64 → 128 → 128
  prior       [log1p(d²) (6), angles / 10° (2)] 8 → 16 → 32 → 64 (the paper: the 6 distances)
  descriptor  D → 512 → 256 → 128 → 64
  head        concat 320 → 256 → 256 → 128 → 64 → 32 → 16 → 1
SetNorm is the paper's "batch normalisation across the 100 hypotheses": each feature is
standardised over the hypotheses of its own pair (mean and variance over H), in training and at
inference alike, followed by a learned affine map. It makes every score relative to the pair's
other hypotheses, which is what the choice needs.
"""

import torch
from torch import nn

CDF_BINS = 64
SEEDS = 6
PRIOR_POSE = 2
ANGLE_SCALE_DEG = 10.0
INLIER_SIZES = (64, 64, 128, 128)
PRIOR_SIZES = (16, 32, 64)
DESC_SIZES = (512, 256, 128, 64)
HEAD_SIZES = (256, 256, 128, 64, 32, 16)
EPS = 1e-5


class SetNorm(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x):  # (P, H, C)
        mean = x.mean(dim=1, keepdim=True)
        var = ((x - mean) ** 2).mean(dim=1, keepdim=True)
        return (x - mean) / torch.sqrt(var + EPS) * self.weight + self.bias


def mlp(sizes):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), SetNorm(b), nn.ReLU()]
    return nn.Sequential(*layers)


class Scorer(nn.Module):
    def __init__(self, desc_dim, use_prior=True, use_desc=True):
        super().__init__()
        self.desc_dim = desc_dim
        self.use_prior, self.use_desc = use_prior, use_desc
        self.inlier = mlp((CDF_BINS,) + INLIER_SIZES)
        width = INLIER_SIZES[-1]
        if use_prior:
            self.prior = mlp((SEEDS + PRIOR_POSE,) + PRIOR_SIZES)
            width += PRIOR_SIZES[-1]
        if use_desc:
            self.desc = mlp((desc_dim,) + DESC_SIZES)
            width += DESC_SIZES[-1]
        self.head = nn.Sequential(mlp((width,) + HEAD_SIZES), nn.Linear(HEAD_SIZES[-1], 1))

    def forward(self, rows):
        cdf = rows[..., :CDF_BINS]
        parts = [self.inlier(cdf)]
        if self.use_prior:
            seeds = torch.log1p(rows[..., CDF_BINS: CDF_BINS + SEEDS].clamp(min=0.0))
            angles = rows[..., CDF_BINS + SEEDS: CDF_BINS + SEEDS + PRIOR_POSE] / ANGLE_SCALE_DEG
            parts.append(self.prior(torch.cat([seeds, angles], dim=-1)))
        if self.use_desc:
            parts.append(self.desc(rows[..., CDF_BINS + SEEDS + PRIOR_POSE:]))
        return self.head(torch.cat(parts, dim=-1)).squeeze(-1)


def count_parameters(net):
    return sum(p.numel() for p in net.parameters())


def macs_per_hypothesis(net):
    return sum(m.in_features * m.out_features for m in net.modules() if isinstance(m, nn.Linear))
