"""Registration metrics of the paper / the reference `Evaluator`.

PIR: share of predicted superpoint pairs whose patches overlap (gt overlap > 0).
IR:  share of output point correspondences closer than 0.1 m under the gt transform.
FMR: share of pairs with IR > 5 %.
RR:  share of pairs with RMSE < 0.2 m, RMSE being the mean distance by which the estimate
     moves the source points away from their gt positions (the reference's definition).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from o3d_geotr.registration.procrustes import apply_transform

INLIER_RADIUS = 0.1      # tau_1, metres
FMR_INLIER_RATIO = 0.05  # tau_2
RR_RMSE = 0.2            # metres


def rotation_error_degrees(gt: torch.Tensor, estimate: torch.Tensor) -> float:
    mat = estimate[:3, :3].T @ gt[:3, :3]
    cosine = (0.5 * (torch.trace(mat) - 1.0)).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.arccos(cosine)))


@torch.no_grad()
def pair_metrics(out: dict, transform: torch.Tensor, corr: tuple[torch.Tensor, torch.Tensor],
                 src_points: torch.Tensor) -> dict[str, float]:
    """PIR, IR, RRE, RTE, RMSE, RR of one `GeoTransformer.forward` output.

    `transform` is the gt (src -> ref), `corr` the gt superpoint correspondences
    (`node_correspondences`), `src_points` the network's input source points.
    """
    num_ref, num_src = len(out["ref"].points_c), len(out["src"].points_c)
    gt_map = torch.zeros(num_ref, num_src, device=transform.device)
    indices = corr[0][corr[1] > 0]
    gt_map[indices[:, 0], indices[:, 1]] = 1.0
    pir = gt_map[out["ref_node_corr_indices"], out["src_node_corr_indices"]].mean()
    residuals = torch.linalg.norm(out["ref_corr_points"]
                                  - apply_transform(out["src_corr_points"], transform), dim=1)
    ir = (residuals < INLIER_RADIUS).float().mean() if len(residuals) else torch.tensor(0.0)
    estimate = out["estimated_transform"]
    realign = torch.linalg.inv(transform) @ estimate
    rmse = torch.linalg.norm(apply_transform(src_points, realign) - src_points, dim=1).mean()
    return {"PIR": float(pir), "IR": float(ir),
            "RRE": rotation_error_degrees(transform, estimate),
            "RTE": float(torch.linalg.norm(transform[:3, 3] - estimate[:3, 3])),
            "RMSE": float(rmse), "RR": float(rmse < RR_RMSE)}


def summarize(per_pair: Sequence[dict[str, float]]) -> dict[str, float]:
    """Means over pairs of PIR, IR, RR, RMSE, and FMR from the per-pair IRs."""
    if not per_pair:
        return {}
    summary = {key: float(np.mean([m[key] for m in per_pair])) for key in ("PIR", "IR", "RR", "RMSE")}
    summary["FMR"] = float(np.mean([m["IR"] > FMR_INLIER_RATIO for m in per_pair]))
    return summary
