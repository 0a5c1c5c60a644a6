"""Ground truth for training: superpoint (patch) correspondences and the sampled targets.

Both follow the reference exactly (`get_node_correspondences`, `SuperPointTargetGenerator`),
so that losses computed on them equal the reference's (tests check the golden vectors).
"""
from __future__ import annotations

import numpy as np
import torch

from o3d_geotr.model import Patches
from o3d_geotr.nn.embedding import pairwise_sq_distances
from o3d_geotr.nn.kpconv import gather_rows
from o3d_geotr.registration.procrustes import apply_transform

#: Patch pairs with overlap above this are point-matching targets (reference: 0.1).
TARGET_OVERLAP = 0.1
#: At most this many target pairs per training pair (paper N_g).
NUM_TARGETS = 128
#: Candidate patch pairs whose point distances are computed together: ~1 MB of distances
#: (64-point patches), so the work stays in the CPU cache instead of ~40 MB tensors per step.
OVERLAP_CHUNK_PAIRS = 64


def _patch_radii(nodes: torch.Tensor, knn_points: torch.Tensor, knn_masks: torch.Tensor
                 ) -> torch.Tensor:
    """Radius of each patch's enclosing sphere around its superpoint (0 for empty patches)."""
    dists = torch.linalg.norm(knn_points - nodes.unsqueeze(1), dim=-1)
    return dists.masked_fill(~knn_masks, 0.0).max(dim=1)[0]


@torch.no_grad()
def node_correspondences(ref: Patches, src: Patches, transform: torch.Tensor, radius: float
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Superpoint pairs whose patches overlap under `transform` (src -> ref).

    Pairs whose enclosing spheres (grown by `radius`) meet are candidates; their overlap is
    the mean over both patches of the fraction of points with a partner closer than `radius`.
    Returns (C, 2) [ref, src] indices in row-major order and their (C,) overlaps (> 0).
    """
    src_nodes = apply_transform(src.points_c, transform)
    ref_knn_points = gather_rows(ref.points_f, ref.knn_indices)
    src_knn_points = apply_transform(gather_rows(src.points_f, src.knn_indices), transform)
    ref_radii = _patch_radii(ref.points_c, ref_knn_points, ref.knn_masks)
    src_radii = _patch_radii(src_nodes, src_knn_points, src.knn_masks)
    centre_dists = torch.sqrt(pairwise_sq_distances(ref.points_c, src_nodes))
    meet = (ref_radii.unsqueeze(1) + src_radii.unsqueeze(0) + radius - centre_dists) > 0
    meet &= ref.node_masks.unsqueeze(1) & src.node_masks.unsqueeze(0)
    ref_sel, src_sel = torch.nonzero(meet, as_tuple=True)
    overlaps = torch.cat([_patch_overlaps(ref_knn_points[ref_sel[part]], ref.knn_masks[ref_sel[part]],
                                          src_knn_points[src_sel[part]], src.knn_masks[src_sel[part]],
                                          radius)
                          for part in torch.arange(len(ref_sel)).split(OVERLAP_CHUNK_PAIRS)]
                         or [torch.zeros(0, device=ref_sel.device)])
    keep = overlaps > 0
    return torch.stack([ref_sel[keep], src_sel[keep]], dim=1), overlaps[keep]


def _patch_overlaps(ref_points: torch.Tensor, ref_masks: torch.Tensor, src_points: torch.Tensor,
                    src_masks: torch.Tensor, radius: float) -> torch.Tensor:
    """Overlap of each candidate patch pair (P, K, 3) x (P, K, 3): the mean over both patches
    of the fraction of points with a partner closer than `radius`."""
    point_masks = ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)
    dists = pairwise_sq_distances(ref_points, src_points)
    close = dists.masked_fill(~point_masks, 1e12) < radius ** 2
    ref_overlap = torch.count_nonzero(close.sum(-1), dim=-1).float() / ref_masks.sum(-1).float()
    src_overlap = torch.count_nonzero(close.sum(-2), dim=-1).float() / src_masks.sum(-1).float()
    return (ref_overlap + src_overlap) / 2


def sample_node_targets(corr_indices: torch.Tensor, corr_overlaps: torch.Tensor,
                        rng: np.random.Generator, num_targets: int = NUM_TARGETS,
                        overlap_threshold: float = TARGET_OVERLAP
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs with overlap > threshold; at most `num_targets` of them, drawn without
    replacement by `rng` (seeded per step, so runs and resumed runs draw the same).
    Returns (ref indices, src indices, overlaps)."""
    keep = corr_overlaps > overlap_threshold
    indices, overlaps = corr_indices[keep], corr_overlaps[keep]
    if len(indices) > num_targets:
        chosen = torch.from_numpy(rng.choice(len(indices), num_targets, replace=False))
        indices, overlaps = indices[chosen.to(indices.device)], overlaps[chosen.to(indices.device)]
    return indices[:, 0], indices[:, 1], overlaps
