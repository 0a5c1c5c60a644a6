"""The paper's losses (sec. 3.5): overlap-aware circle loss on superpoint features and the
point matching negative log-likelihood on the optimal-transport assignment; total = sum.

Arithmetic follows the reference (`WeightedCircleLoss`, `CoarseMatchingLoss`,
`FineMatchingLoss`), so the golden loss values reproduce. One deviation from the paper's
wording: a pair is positive if its overlap is *above* 10 % (the reference's `gt`), not
"at least" 10 %.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from o3d_geotr.nn.embedding import pairwise_sq_distances
from o3d_geotr.registration.procrustes import apply_transform


@dataclass(frozen=True)
class LossConfig:
    positive_margin: float = 0.1     # Delta_p
    negative_margin: float = 1.4     # Delta_n
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0          # gamma
    positive_overlap: float = 0.1    # patch pairs above this overlap are positives
    positive_radius: float = 0.05    # point pairs closer than this are matches (tau)


def weighted_circle_loss(pos_masks: torch.Tensor, neg_masks: torch.Tensor, feat_dists: torch.Tensor,
                         pos_scales: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Circle loss over rows (ref anchors) and columns (src anchors), positives weighted by
    `pos_scales` (lambda); anchors need at least one positive and one negative."""
    row_masks = ((pos_masks.sum(-1) > 0) & (neg_masks.sum(-1) > 0)).detach()
    col_masks = ((pos_masks.sum(-2) > 0) & (neg_masks.sum(-2) > 0)).detach()
    pos_weights = feat_dists - 1e5 * (~pos_masks).float() - cfg.positive_optimal
    pos_weights = (torch.clamp(pos_weights, min=0.0) * pos_scales).detach()
    neg_weights = cfg.negative_optimal - (feat_dists + 1e5 * (~neg_masks).float())
    neg_weights = torch.clamp(neg_weights, min=0.0).detach()
    pos_logits = cfg.log_scale * (feat_dists - cfg.positive_margin) * pos_weights
    neg_logits = cfg.log_scale * (cfg.negative_margin - feat_dists) * neg_weights
    loss_row = F.softplus(torch.logsumexp(pos_logits, dim=-1)
                          + torch.logsumexp(neg_logits, dim=-1)) / cfg.log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, dim=-2)
                          + torch.logsumexp(neg_logits, dim=-2)) / cfg.log_scale
    return (loss_row[row_masks].mean() + loss_col[col_masks].mean()) / 2


def coarse_matching_loss(ref_feats: torch.Tensor, src_feats: torch.Tensor,
                         corr_indices: torch.Tensor, corr_overlaps: torch.Tensor,
                         cfg: LossConfig = LossConfig()) -> torch.Tensor:
    """Overlap-aware circle loss on L2-normalised superpoint features.

    Positive: overlap > cfg.positive_overlap (lambda = sqrt(overlap)); negative: no overlap.
    """
    feat_dists = torch.sqrt(torch.clamp(2.0 - 2.0 * ref_feats @ src_feats.T, min=0.0))
    overlaps = torch.zeros_like(feat_dists)
    overlaps[corr_indices[:, 0], corr_indices[:, 1]] = corr_overlaps
    pos_masks = overlaps > cfg.positive_overlap
    neg_masks = overlaps == 0
    pos_scales = torch.sqrt(overlaps * pos_masks.float())
    return weighted_circle_loss(pos_masks, neg_masks, feat_dists, pos_scales, cfg)


def point_matching_labels(ref_knn_points: torch.Tensor, src_knn_points: torch.Tensor,
                          ref_knn_masks: torch.Tensor, src_knn_masks: torch.Tensor,
                          transform: torch.Tensor, radius: float) -> torch.Tensor:
    """(B, K+1, K+1) bool: point matches within `radius` under `transform` (src -> ref), and
    unmatched valid points labelled with the dustbin column / row."""
    dists = pairwise_sq_distances(ref_knn_points, apply_transform(src_knn_points, transform))
    valid = ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1)
    matches = (dists < radius ** 2) & valid
    batch, rows, cols = matches.shape
    labels = torch.zeros(batch, rows + 1, cols + 1, dtype=torch.bool, device=matches.device)
    labels[:, :-1, :-1] = matches
    labels[:, :-1, -1] = (matches.sum(2) == 0) & ref_knn_masks
    labels[:, -1, :-1] = (matches.sum(1) == 0) & src_knn_masks
    return labels


def point_matching_loss(matching_scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the labelled entries of the log-assignment matrices."""
    return -matching_scores[labels].mean()
