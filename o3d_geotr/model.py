"""GeoTransformer (paper sec. 3): backbone -> geometric transformer -> superpoint matching ->
optimal-transport point matching -> local-to-global registration.

Inference reads no ground truth. Submodule names equal the reference's, so its state_dicts load.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .config import GeoTransformerConfig
from .matching.optimal_transport import LearnableLogOptimalTransport
from .matching.patches import point_to_node_partition
from .matching.superpoint import superpoint_matching
from .nn.backbone import KPConvFPN
from .nn.kpconv import gather_rows
from .nn.transformer import GeometricTransformer
from .ops.pyramid import PointPyramid, build_pyramid
from .registration.lgr import local_to_global_registration


@dataclass
class Patches:
    """Superpoints of one cloud and the fine points grouped around them."""
    points_c: torch.Tensor       # (M, 3) superpoints
    points_f: torch.Tensor       # (N, 3) fine points
    feats_f: torch.Tensor        # (N, C) fine features
    node_masks: torch.Tensor     # (M,) superpoint has >= 1 fine point
    knn_indices: torch.Tensor    # (M, K) patch members (pad N)
    knn_masks: torch.Tensor      # (M, K)

    def gather(self, nodes: torch.Tensor):
        """(points, masks, feats, indices) of the patches of `nodes`."""
        indices = self.knn_indices[nodes]
        return (gather_rows(self.points_f, indices), self.knn_masks[nodes],
                gather_rows(self.feats_f, indices), indices)


class GeoTransformer(nn.Module):
    """The full model. `forward` takes a point pyramid of the stacked pair [ref; src]."""

    def __init__(self, cfg: GeoTransformerConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = KPConvFPN(
            1, cfg.backbone_output_dim, cfg.init_dim, cfg.kernel_size, cfg.init_radius,
            cfg.init_sigma, cfg.group_norm, cfg.num_stages, last_decoder_stage=cfg.fine_stage + 1)
        self.transformer = GeometricTransformer(
            cfg.transformer_input_dim, cfg.output_dim, cfg.hidden_dim, cfg.num_heads,
            list(cfg.blocks), cfg.sigma_d, cfg.sigma_a, cfg.angle_k, cfg.reduction_a, lite=cfg.lite)
        self.optimal_transport = LearnableLogOptimalTransport(cfg.num_sinkhorn_iterations)
        self.tabulated_embedding = True

    @property
    def device(self) -> torch.device:
        return self.optimal_transport.alpha.device

    def pyramid(self, ref_points: np.ndarray, src_points: np.ndarray,
                neighbor_limits: list[int]) -> PointPyramid:
        """Pre-processing: the KPConv pyramid of the stacked pair."""
        points = np.concatenate([ref_points, src_points], axis=0)
        lengths = np.array([len(ref_points), len(src_points)])
        return build_pyramid(points, lengths, self.cfg.num_stages, self.cfg.voxel_size,
                             self.cfg.init_radius, neighbor_limits)

    def encode(self, pyramid: PointPyramid) -> dict:
        """Backbone + transformer: superpoint features (normalised) and patch tables."""
        dev = self.device

        def tensors(arrays):
            return [torch.from_numpy(np.ascontiguousarray(a)).to(dev) for a in arrays]

        points = tensors(pyramid.points)
        feats = torch.ones(len(points[0]), 1, device=dev)
        coarse, fine = self.backbone(feats, points, tensors(pyramid.neighbors),
                                     tensors(pyramid.subsampling), tensors(pyramid.upsampling))
        n_ref_c = int(pyramid.lengths[-1][0])
        n_ref_f = int(pyramid.lengths[self.cfg.fine_stage][0])
        n_ref = int(pyramid.lengths[0][0])
        points_c, points_f = points[-1], points[self.cfg.fine_stage]
        ref_c, src_c = self.transformer(points_c[:n_ref_c], points_c[n_ref_c:], coarse[:n_ref_c],
                                        coarse[n_ref_c:], tabulated=self.tabulated_embedding)
        out = {"ref_feats_c_backbone": coarse[:n_ref_c], "src_feats_c_backbone": coarse[n_ref_c:],
               "ref_feats_c": F.normalize(ref_c, p=2, dim=1),
               "src_feats_c": F.normalize(src_c, p=2, dim=1),
               "ref_points": points[0][:n_ref], "src_points": points[0][n_ref:]}
        for side, c_rows, f_rows in (("ref", slice(None, n_ref_c), slice(None, n_ref_f)),
                                     ("src", slice(n_ref_c, None), slice(n_ref_f, None))):
            _, masks, knn, knn_masks = point_to_node_partition(
                points_f[f_rows], points_c[c_rows], self.cfg.num_points_in_patch)
            out[side] = Patches(points_c[c_rows], points_f[f_rows], fine[f_rows], masks, knn, knn_masks)
        return out

    def match_superpoints(self, enc: dict):
        return superpoint_matching(enc["ref_feats_c"], enc["src_feats_c"], enc["ref"].node_masks,
                                   enc["src"].node_masks, self.cfg.num_correspondences,
                                   self.cfg.dual_normalization)

    def match_points(self, enc: dict, ref_nodes: torch.Tensor, src_nodes: torch.Tensor,
                     node_scores: torch.Tensor) -> dict:
        """Optimal transport inside each superpoint pair's patches, then LGR."""
        ref_pts, ref_masks, ref_feats, ref_idx = enc["ref"].gather(ref_nodes)
        src_pts, src_masks, src_feats, src_idx = enc["src"].gather(src_nodes)
        scores = torch.einsum("bnd,bmd->bnm", ref_feats, src_feats) / ref_feats.shape[-1] ** 0.5
        scores = self.optimal_transport(scores, ref_masks, src_masks)
        lgr_scores = scores if self.cfg.lgr.use_dustbin else scores[:, :-1, :-1]
        ref_corr, src_corr, corr_scores, transform, doubt = local_to_global_registration(
            ref_pts, src_pts, ref_masks, src_masks, lgr_scores, node_scores, self.cfg.lgr,
            enc["ref_points"], enc["src_points"])
        return {"matching_scores": scores, "ref_node_corr_knn_indices": ref_idx,
                "src_node_corr_knn_indices": src_idx, "ref_corr_points": ref_corr,
                "src_corr_points": src_corr, "corr_scores": corr_scores,
                "estimated_transform": transform, "ambiguity": doubt}

    def forward(self, pyramid: PointPyramid) -> dict:
        enc = self.encode(pyramid)
        ref_nodes, src_nodes, node_scores = self.match_superpoints(enc)
        out = self.match_points(enc, ref_nodes, src_nodes, node_scores)
        out.update(enc, ref_node_corr_indices=ref_nodes, src_node_corr_indices=src_nodes,
                   node_corr_scores=node_scores)
        return out
