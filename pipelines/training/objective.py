"""The training objective of one registration pair, and the same losses on an inference
output (the reference's eval-mode losses, used for validation and the golden check)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from o3d_geotr.model import GeoTransformer
from o3d_geotr.ops.pyramid import PointPyramid
from .losses import LossConfig, coarse_matching_loss, point_matching_labels, point_matching_loss
from .targets import NUM_TARGETS, node_correspondences, sample_node_targets


@dataclass
class PairLosses:
    total: torch.Tensor
    coarse: torch.Tensor
    fine: torch.Tensor
    num_targets: int     # patch pairs the fine loss ran on


def patch_matching_scores(model: GeoTransformer, enc: dict, ref_nodes: torch.Tensor,
                          src_nodes: torch.Tensor) -> tuple[torch.Tensor, tuple, tuple]:
    """Optimal-transport log-assignments of the patch pairs (the model's point matching,
    without LGR); also the (points, masks) of both sides' patches."""
    ref_pts, ref_masks, ref_feats, _ = enc["ref"].gather(ref_nodes)
    src_pts, src_masks, src_feats, _ = enc["src"].gather(src_nodes)
    scores = torch.einsum("bnd,bmd->bnm", ref_feats, src_feats) / ref_feats.shape[-1] ** 0.5
    return model.optimal_transport(scores, ref_masks, src_masks), (ref_pts, ref_masks), (src_pts, src_masks)


def sampled_targets(model: GeoTransformer, enc: dict, transform: torch.Tensor,
                    rng: np.random.Generator, cfg: LossConfig = LossConfig(),
                    num_targets: int = NUM_TARGETS) -> tuple[tuple, torch.Tensor, torch.Tensor]:
    """The gt superpoint correspondences of an encoded pair and the <= `num_targets` patch
    pairs the fine loss is drawn on: (correspondences, ref nodes, src nodes)."""
    corr = node_correspondences(enc["ref"], enc["src"], transform, model.cfg.matching_radius)
    ref_nodes, src_nodes, _ = sample_node_targets(*corr, rng, num_targets, cfg.positive_overlap)
    return corr, ref_nodes, src_nodes


def _losses(enc: dict, corr: tuple, scores: torch.Tensor, ref_patch: tuple, src_patch: tuple,
            transform: torch.Tensor, cfg: LossConfig) -> PairLosses:
    coarse = coarse_matching_loss(enc["ref_feats_c"], enc["src_feats_c"], *corr, cfg)
    labels = point_matching_labels(ref_patch[0], src_patch[0], ref_patch[1], src_patch[1],
                                   transform, cfg.positive_radius)
    fine = point_matching_loss(scores, labels)
    return PairLosses(coarse + fine, coarse, fine, len(scores))


def training_losses(model: GeoTransformer, pyramid: PointPyramid, transform: torch.Tensor,
                    rng: np.random.Generator, cfg: LossConfig = LossConfig(),
                    num_targets: int = NUM_TARGETS) -> PairLosses | None:
    """Losses of one pair with the fine loss on <= `num_targets` sampled gt patch pairs.

    `transform` maps src onto ref (model device, float32). None when the pair has no patch
    pair above the target overlap (nothing to learn from; the trainer skips it).
    """
    enc = model.encode(pyramid)
    corr, ref_nodes, src_nodes = sampled_targets(model, enc, transform, rng, cfg, num_targets)
    if len(ref_nodes) == 0:
        return None
    scores, ref_patch, src_patch = patch_matching_scores(model, enc, ref_nodes, src_nodes)
    return _losses(enc, corr, scores, ref_patch, src_patch, transform, cfg)


def inference_losses(out: dict, transform: torch.Tensor, corr: tuple,
                     cfg: LossConfig = LossConfig()) -> PairLosses:
    """The reference's eval-mode losses of a `GeoTransformer.forward` output: the fine loss
    runs over the predicted superpoint pairs. `corr` = `node_correspondences(...)`."""
    ref_pts, ref_masks, _, _ = out["ref"].gather(out["ref_node_corr_indices"])
    src_pts, src_masks, _, _ = out["src"].gather(out["src_node_corr_indices"])
    return _losses(out, corr, out["matching_scores"], (ref_pts, ref_masks), (src_pts, src_masks),
                   transform, cfg)
