"""Batch-hard triplet loss (paper §"Loss Function", MinkLoc++ mining), positives/negatives by pose."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TripletStats:
    loss: torch.Tensor
    active_fraction: float  # share of valid anchors whose triplet still violates the margin
    valid_anchors: int
    mean_pos_dist: float
    mean_neg_dist: float


def pairwise_distances(x: torch.Tensor) -> torch.Tensor:
    """Euclidean distance matrix with a gradient that stays finite at zero distance."""
    sq = x.pow(2).sum(dim=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * x @ x.T
    return d2.clamp(min=1e-12).sqrt()


def hardest_distances(
    dist: torch.Tensor, positions: torch.Tensor, positive_m: float, negative_m: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per anchor of a distance matrix: the farthest positive (≤ positive_m, other frame), the nearest
    negative (> negative_m), and whether the anchor has both."""
    place = torch.cdist(positions.double(), positions.double())
    eye = torch.eye(len(dist), dtype=torch.bool, device=dist.device)
    pos_mask = (place <= positive_m) & ~eye
    neg_mask = place > negative_m
    hardest_pos = dist.masked_fill(~pos_mask, float("-inf")).amax(dim=1)
    hardest_neg = dist.masked_fill(~neg_mask, float("inf")).amin(dim=1)
    return hardest_pos, hardest_neg, pos_mask.any(dim=1) & neg_mask.any(dim=1)


def batch_hard_triplet_loss(
    descriptors: torch.Tensor,
    positions: torch.Tensor,
    margin: float = 0.2,
    positive_m: float = 10.0,
    negative_m: float = 50.0,
) -> TripletStats:
    """For each anchor with at least one positive (≤ positive_m, other frame) and one negative
    (> negative_m): max(d(a, hardest p) - d(a, hardest n) + margin, 0), averaged over those anchors."""
    hardest_pos, hardest_neg, valid = hardest_distances(
        pairwise_distances(descriptors), positions, positive_m, negative_m
    )
    if not bool(valid.any()):
        zero = descriptors.sum() * 0.0
        return TripletStats(zero, 0.0, 0, float("nan"), float("nan"))
    per_anchor = torch.relu(hardest_pos[valid] - hardest_neg[valid] + margin)
    return TripletStats(
        loss=per_anchor.mean(),
        active_fraction=float((per_anchor > 0).float().mean()),
        valid_anchors=int(valid.sum()),
        mean_pos_dist=float(hardest_pos[valid].detach().mean()),
        mean_neg_dist=float(hardest_neg[valid].detach().mean()),
    )
