"""Superpoint matching: Gaussian correlation of normalised features, dual normalisation, top-N_c."""
from __future__ import annotations

import torch


def superpoint_matching(ref_feats: torch.Tensor, src_feats: torch.Tensor, ref_masks: torch.Tensor,
                        src_masks: torch.Tensor, num_correspondences: int,
                        dual_normalization: bool = True
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top pairs of non-empty superpoints by s_ij = exp(-|f_i - f_j|^2) (dual-normalised).

    Features must be L2-normalised. Returns (ref indices, src indices, scores), best first.
    """
    ref_indices = torch.nonzero(ref_masks, as_tuple=True)[0]
    src_indices = torch.nonzero(src_masks, as_tuple=True)[0]
    xy = torch.matmul(ref_feats[ref_indices], src_feats[src_indices].T)
    scores = torch.exp(-(2.0 - 2.0 * xy).clamp(min=0.0))
    if dual_normalization:
        scores = (scores / scores.sum(dim=1, keepdim=True)) * (scores / scores.sum(dim=0, keepdim=True))
    k = min(num_correspondences, scores.numel())
    corr_scores, corr_indices = scores.reshape(-1).topk(k=k, largest=True)
    ref_sel = torch.div(corr_indices, scores.shape[1], rounding_mode="floor")
    src_sel = corr_indices % scores.shape[1]
    return ref_indices[ref_sel], src_indices[src_sel], corr_scores

