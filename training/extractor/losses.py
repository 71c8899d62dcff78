"""Losses: 65-way cell cross-entropy for the detector, dense contrastive loss for descriptors.

Descriptor loss, per pair: anchors are A's repeatable teacher keypoints plus random points that
land in B (through the homography, or the depth and pose of a synthetic 3D pair). Each anchor's descriptor (bilinear from A's 1/8 map) must pick its exact warped
location in B (bilinear from B's map) out of all of B's cells, and vice versa; cells whose centre
lies within NEG_EXCLUSION_PX of the true location are not negatives. Cross-entropy over
similarities / TEMPERATURE, both directions.
"""

import torch
import torch.nn.functional as F

CELL = 8
TEMPERATURE = 0.07
NEG_EXCLUSION_PX = 8.0


def sample_desc(desc: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Bilinear descriptors at pixel positions (N, 2) from one (D, h, w) map, L2-normalised.

    Cell (i, j) covers pixels [8j, 8j+8) x [8i, 8i+8); its centre 8j+3.5 is map coordinate j.
    The Rust extractor samples with the same convention.
    """
    d, h, w = desc.shape
    u = (pts[:, 0] - (CELL - 1) / 2) / CELL
    v = (pts[:, 1] - (CELL - 1) / 2) / CELL
    grid = torch.stack([u / max(w - 1, 1) * 2 - 1, v / max(h - 1, 1) * 2 - 1], dim=1)
    s = F.grid_sample(desc[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=True)
    return F.normalize(s[0, :, 0].t(), dim=1)


def cell_centres(h: int, w: int, device=None) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=-1).reshape(-1, 2).float() * CELL + (CELL - 1) / 2


def warp(H: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    p = torch.cat([pts, torch.ones_like(pts[:, :1])], dim=1) @ H.t()
    return p[:, :2] / p[:, 2:3]


def one_way(anchor: torch.Tensor, positive: torch.Tensor, dense: torch.Tensor, pos_pts: torch.Tensor,
            centres: torch.Tensor) -> torch.Tensor:
    """CE of each anchor choosing its positive over the dense cells (D, h*w) of the other image."""
    pos = (anchor * positive).sum(1, keepdim=True)
    neg = anchor @ dense
    near = torch.cdist(pos_pts, centres) < NEG_EXCLUSION_PX
    neg = neg.masked_fill(near, -1e4 * TEMPERATURE)
    logits = torch.cat([pos, neg], dim=1) / TEMPERATURE
    return F.cross_entropy(logits, torch.zeros(len(anchor), dtype=torch.long, device=anchor.device))


def homography_correspondences(H: torch.Tensor, kp_a: torch.Tensor, n_random: int, img_w: int, img_h: int,
                               gen: torch.Generator):
    """Anchors of a homographic pair (x_B ~ H x_A): A's teacher keypoints plus up to n_random
    uniform points whose warp lands in B, and where each lands in B."""
    rnd = torch.rand(n_random * 3, 2, generator=gen) * torch.tensor([img_w - 1.0, img_h - 1.0])
    wr = warp(H, rnd)
    ok = (wr[:, 0] >= 0) & (wr[:, 0] <= img_w - 1) & (wr[:, 1] >= 0) & (wr[:, 1] <= img_h - 1)
    pa = torch.cat([kp_a, rnd[ok][:n_random]], dim=0)
    return pa, warp(H, pa)


def descriptor_loss(desc_a, desc_b, pa_list, pb_list):
    """Mean over the batch; pa_list[i] (N_i, 2) are pixels of A, pb_list[i] the same points in B."""
    bsz, d, h, w = desc_a.shape
    centres = cell_centres(h, w, desc_a.device)
    losses, accs = [], []
    for i in range(bsz):
        pa, pb = pa_list[i], pb_list[i]
        if len(pa) < 8:
            continue
        da, db = sample_desc(desc_a[i], pa), sample_desc(desc_b[i], pb)
        dense_a, dense_b = desc_a[i].reshape(d, -1), desc_b[i].reshape(d, -1)
        losses.append(0.5 * (one_way(da, db, dense_b, pb, centres) + one_way(db, da, dense_a, pa, centres)))
        with torch.no_grad():
            # Fraction of anchors whose nearest B descriptor (sampled set) is their own positive.
            accs.append(((da @ db.t()).argmax(1) == torch.arange(len(pa))).float().mean())
    if not losses:
        z = desc_a.sum() * 0
        return z, z
    return torch.stack(losses).mean(), torch.stack(accs).mean()


def detector_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The 65-way cell softmax, factored: balanced binary CE on "cell has a keypoint"
    (logsumexp of the 64 position logits against the dustbin) plus 64-way CE on the position
    within positive cells. Plain 65-way CE is dominated by the ~80 % empty cells."""
    pos = labels < CELL * CELL
    keypoint_logit = torch.logsumexp(logits[:, : CELL * CELL], 1) - logits[:, CELL * CELL]
    n_pos = pos.sum().clamp(min=1)
    n_neg = (~pos).sum().clamp(min=1)
    weight = torch.where(pos, 0.5 / n_pos, 0.5 / n_neg)
    l_bin = (F.binary_cross_entropy_with_logits(keypoint_logit, pos.float(), reduction="none") * weight).sum()
    if not pos.any():
        return l_bin
    l_pos = F.cross_entropy(logits[:, : CELL * CELL].permute(0, 2, 3, 1)[pos], labels[pos])
    return l_bin + l_pos
