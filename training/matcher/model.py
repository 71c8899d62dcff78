"""The matcher (paper III-B): SuperGlue-style attention with the epipolar-line encoding.

Per keypoint: descriptor projection + keypoint encoder MLP on (x, y, score) in K-normalised
coordinates + epipolar encoder MLP on the unit epipolar line of the keypoint in the *other*
image (zero line = no prior, and the encoding is then exactly zero: paper ablation 1 vs 2);
LAYERS rounds of self- then cross-attention (LightGlue's residual message MLP); inner-product
score matrix; log-space Sinkhorn with a learned dustbin.

Decisions (sizes are for 2 CPU cores, the issue's ≤ 60 ms at ~1024 keypoints each):
- width DIM = 64 with 2 heads and LAYERS = 3 instead of the paper's 256-D x 9: the attention
  cost is N^2 x DIM per layer (plus N^2 x heads exponentials), and ONNX Runtime spends ~24 ms per
  128-D layer at 1024 keypoints (RUNTIME.md); a first 4-layer, 4-head export measured 570 ms
  for its layers at 1024 x 1024 on the loaded machine.
- The score matrix adds a learned multiple of the raw descriptor cosine to the attention
  features' inner product: with SIFT descriptors (128-D, compressed to 64 by the input
  projection) this skip keeps the full descriptor similarity, and at initialisation (the
  attention head's last projection starts near zero) the matcher already behaves like a soft
  mutual-nearest-neighbour matcher, so the short CPU training refines rather than discovers.
- Sinkhorn runs SINKHORN_ITERS iterations (SuperGlue: 100) and, at inference, in Rust
  (`src/pipeline/matcher.rs`, matrix scaling on exp(scores): two mat-vecs per iteration) on the
  exported score matrix and dustbin: ONNX Runtime's decomposed logsumexp measured ~48 ms per
  iteration at 1024 x 1024 on the loaded machine.
"""

import math

import torch
import torch.nn as nn

DIM = 64
HEADS = 2
LAYERS = 3
DESC_DIM = 128
SINKHORN_ITERS = 10


def mlp(channels):
    layers = []
    for i in range(1, len(channels)):
        layers.append(nn.Linear(channels[i - 1], channels[i]))
        if i < len(channels) - 1:
            layers.append(nn.LayerNorm(channels[i]))
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.ffn = mlp([2 * dim, 2 * dim, dim])

    def forward(self, x, source):
        b, n, d = x.shape
        m = source.shape[1]
        h = self.heads
        q = self.q(x).reshape(b, n, h, d // h).transpose(1, 2)
        k, v = self.kv(source).reshape(b, m, 2, h, d // h).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        msg = (att @ v).transpose(1, 2).reshape(b, n, d)
        return x + self.ffn(torch.cat([x, self.out(msg)], dim=-1))


def log_sinkhorn(scores, dustbin, iters: int):
    """SuperGlue's log-space optimal transport with one dustbin row and column. scores (B, N, M)
    -> log assignment (B, N+1, M+1)."""
    b, n, m = scores.shape
    one = scores.new_ones(())
    ms, ns = (m * one), (n * one)
    bins0 = dustbin.expand(b, n, 1)
    bins1 = dustbin.expand(b, 1, m)
    alpha = dustbin.expand(b, 1, 1)
    couplings = torch.cat([torch.cat([scores, bins0], -1), torch.cat([bins1, alpha], -1)], 1)
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(n), ns.log()[None] + norm]).expand(b, -1)
    log_nu = torch.cat([norm.expand(m), ms.log()[None] + norm]).expand(b, -1)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm


class Matcher(nn.Module):
    def __init__(self, dim=DIM, heads=HEADS, layers=LAYERS, desc_dim=DESC_DIM, sinkhorn_iters=SINKHORN_ITERS):
        super().__init__()
        self.dim = dim
        self.sinkhorn_iters = sinkhorn_iters
        self.desc_proj = nn.Linear(desc_dim, dim)
        self.kenc = mlp([3, 32, 64, dim])
        self.eenc = mlp([3, 32, 64, dim])
        self.self_att = nn.ModuleList([Attention(dim, heads) for _ in range(layers)])
        self.cross_att = nn.ModuleList([Attention(dim, heads) for _ in range(layers)])
        self.final = nn.Linear(dim, dim)
        nn.init.normal_(self.final.weight, std=1e-3)
        nn.init.zeros_(self.final.bias)
        # Raw descriptor cosine -> logits: SIFT matches sit ~0.1 above their competitors, so 20
        # makes that ~2 logits at the start.
        self.desc_scale = nn.Parameter(torch.tensor(20.0))
        self.dustbin = nn.Parameter(torch.tensor(1.0))

    def encode(self, kpts, scores, desc, lines):
        has_prior = (lines.abs().sum(-1, keepdim=True) > 0).to(desc.dtype)
        pos = torch.cat([kpts, scores[..., None]], -1)
        return self.desc_proj(desc) + self.kenc(pos) + self.eenc(lines) * has_prior

    def score_matrix(self, kpts_a, scores_a, desc_a, lines_a, kpts_b, scores_b, desc_b, lines_b):
        """kpts (B, N, 2) K-normalised, scores (B, N) in [0, 1], desc (B, N, 128) unit,
        lines (B, N, 3): unit epipolar line of each keypoint in the other image (K-normalised
        coordinates) or zeros. Returns the score matrix (B, N, M) before optimal transport."""
        xa = self.encode(kpts_a, scores_a, desc_a, lines_a)
        xb = self.encode(kpts_b, scores_b, desc_b, lines_b)
        for sa, ca in zip(self.self_att, self.cross_att):
            xa, xb = sa(xa, xa), sa(xb, xb)
            xa, xb = ca(xa, xb), ca(xb, xa)
        fa, fb = self.final(xa), self.final(xb)
        scores = fa @ fb.transpose(1, 2) / math.sqrt(self.dim)
        return scores + self.desc_scale * (desc_a @ desc_b.transpose(1, 2))

    def forward(self, *inputs):
        """The log assignment (B, N+1, M+1), dustbin last (training and validation)."""
        return log_sinkhorn(self.score_matrix(*inputs), self.dustbin, self.sinkhorn_iters)


class Exported(nn.Module):
    """What ONNX holds: the score matrix and the dustbin score; Sinkhorn runs in Rust."""

    def __init__(self, matcher: Matcher):
        super().__init__()
        self.matcher = matcher

    def forward(self, kpts_a, scores_a, desc_a, lines_a, kpts_b, scores_b, desc_b, lines_b):
        s = self.matcher.score_matrix(kpts_a, scores_a, desc_a, lines_a, kpts_b, scores_b, desc_b, lines_b)
        return s, self.matcher.dustbin.reshape(1)


def extract_matches(log_assign, threshold: float = 0.2):
    """Mutual argmax of the assignment (dustbin excluded) with probability above threshold:
    (matches0 (B, N) index into B or -1, confidence (B, N)). The Rust side does the same."""
    p = log_assign[:, :-1, :-1]
    max0, max1 = p.max(2), p.max(1)
    idx0, idx1 = max0.indices, max1.indices
    ar = torch.arange(p.shape[1])[None]
    mutual = torch.gather(idx1, 1, idx0) == ar
    conf = max0.values.exp()
    valid = mutual & (conf > threshold)
    return torch.where(valid, idx0, torch.full_like(idx0, -1)), torch.where(valid, conf, torch.zeros_like(conf))
