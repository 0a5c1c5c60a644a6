"""RANSAC on given correspondences (the paper's Table 1 "w/ RANSAC" estimator).

Open3D's `registration_ransac_based_on_correspondence` scores a hypothesis by nearest-neighbour
overlap of the two point sets and stops early on it; on GeoTransformer's dense patch
correspondences that stops on wrong, overlapping hypotheses. This one scores hypotheses by
correspondence inliers, evaluates them in batches, and is seeded.
"""
from __future__ import annotations

import torch

from .procrustes import apply_transform, weighted_procrustes

HYPOTHESIS_BATCH = 2048


def ransac_correspondences(src: torch.Tensor, ref: torch.Tensor, inlier_threshold: float,
                           num_iterations: int = 50000, seed: int = 0) -> torch.Tensor:
    """Best-of-`num_iterations` 3-point hypotheses by inlier count, refit on its inliers.

    src, ref: (C, 3) corresponding points. Returns the 4x4 transform mapping src onto ref.
    """
    gen = torch.Generator().manual_seed(seed)
    samples = torch.randint(0, len(src), (num_iterations, 3), generator=gen).to(src.device)
    best_count, best = -1, None
    for start in range(0, num_iterations, HYPOTHESIS_BATCH):
        batch = samples[start:start + HYPOTHESIS_BATCH]
        hypotheses = weighted_procrustes(src[batch], ref[batch])
        residuals = torch.linalg.norm(apply_transform(src.unsqueeze(0), hypotheses) - ref.unsqueeze(0), dim=2)
        counts = (residuals < inlier_threshold).sum(dim=1)
        index = int(counts.argmax())
        if int(counts[index]) > best_count:
            best_count, best = int(counts[index]), hypotheses[index]
    inliers = torch.linalg.norm(apply_transform(src, best) - ref, dim=1) < inlier_threshold
    return weighted_procrustes(src[inliers], ref[inliers]) if int(inliers.sum()) >= 3 else best
