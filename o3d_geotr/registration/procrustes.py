"""Weighted Kabsch/Procrustes: the rigid transform minimising sum_i w_i |R s_i + t - r_i|^2."""
from __future__ import annotations

import torch


def weighted_procrustes(src_points: torch.Tensor, ref_points: torch.Tensor,
                        weights: torch.Tensor | None = None, eps: float = 1e-5) -> torch.Tensor:
    """(B, N, 3) or (N, 3) correspondences, (B, N) or (N,) weights -> (B, 4, 4) or (4, 4)
    transforms mapping src onto ref (reference `weighted_procrustes`, reflection-corrected)."""
    single = src_points.ndim == 2
    if single:
        src_points, ref_points = src_points.unsqueeze(0), ref_points.unsqueeze(0)
        weights = None if weights is None else weights.unsqueeze(0)
    if weights is None:
        weights = torch.ones_like(src_points[:, :, 0])
    weights = torch.clamp(weights, min=0.0)
    weights = (weights / (weights.sum(dim=1, keepdim=True) + eps)).unsqueeze(2)
    src_centroid = torch.sum(src_points * weights, dim=1, keepdim=True)
    ref_centroid = torch.sum(ref_points * weights, dim=1, keepdim=True)
    h = (src_points - src_centroid).transpose(1, 2) @ (weights * (ref_points - ref_centroid))
    u, _, v = torch.svd(h)
    ut = u.transpose(1, 2)
    eye = torch.eye(3, dtype=h.dtype, device=h.device).repeat(len(h), 1, 1)
    eye[:, -1, -1] = torch.sign(torch.det(v @ ut))
    rotation = v @ eye @ ut
    translation = ref_centroid.transpose(1, 2) - rotation @ src_centroid.transpose(1, 2)
    transform = torch.eye(4, dtype=h.dtype, device=h.device).repeat(len(h), 1, 1)
    transform[:, :3, :3] = rotation
    transform[:, :3, 3] = translation.squeeze(2)
    return transform[0] if single else transform


def apply_transform(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """Apply (4, 4) or (B, 4, 4) transforms to (N, 3) or (B, N, 3) points."""
    rotation, translation = transform[..., :3, :3], transform[..., :3, 3]
    if transform.ndim == 2:
        return points @ rotation.T + translation
    return points @ rotation.transpose(1, 2) + translation.unsqueeze(1)
