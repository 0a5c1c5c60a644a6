"""Geometric verification of LGR's choice on the clouds themselves (off in the paper's
configurations; `LGRConfig.verify_candidates`).

LGR keeps the hypothesis that most point correspondences agree with. Where few matches are
right and many lie on floors and walls, an alignment that slides one plane along another can
gather more of them than the right one, which instead puts more of the source onto the
target. So the local hypotheses that put most sampled source points into the target's
occupied cells (a coarse grid: cheap for every hypothesis) are refined as LGR refines its own,
and among them and LGR's answer the one whose sampled source points lie within
`verify_radius` of a target point most often wins, LGR's answer on ties. A candidate must
keep at least `verify_support` of the correspondences that LGR's answer keeps: at low
overlap a wrong alignment can cover more of the target than the right one, and the matches
say so. With `verify_icp_iterations`, every candidate is first refined by point-to-plane ICP
of the source sample onto the target: a hypothesis a few degrees off the right alignment puts
few points within `verify_radius` until it is refined, so unrefined it can lose to a wrong
one that happens to lie closer. The same shares say how unique the answer is (`ambiguity`):
a distinct candidate that puts nearly as much of the source onto the target makes the answer
a guess, which a multiway solve should not take as an edge.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from .procrustes import apply_transform

if TYPE_CHECKING:
    from .lgr import LGRConfig


def even_sample(points: torch.Tensor, count: int) -> torch.Tensor:
    """At most `count` rows of `points`, evenly spaced over its order (deterministic)."""
    if len(points) <= count:
        return points
    return points[torch.linspace(0, len(points) - 1, count, device=points.device).long()]


#: Cells of an occupancy grid at most (64 MB of float32): a wider target gets coarser cells.
MAX_GRID_CELLS = 2 ** 24


class OccupancyGrid:
    """The cells of side `cell` that hold a target point, grown by `dilation` cells in every
    direction: a point counts as on the target if it falls into one of them. The cell side
    doubles until the target's box fits in MAX_GRID_CELLS cells."""

    def __init__(self, points: torch.Tensor, cell: float, dilation: int):
        lowest = points.min(0).values
        extent = (points.max(0).values - lowest).double()
        while float(torch.prod(extent / cell + 2 * dilation + 3)) > MAX_GRID_CELLS:
            cell *= 2.0
        self.cell = cell
        self.origin = lowest - (dilation + 1) * cell
        index = torch.floor((points - self.origin) / cell).long()
        self.shape = index.max(0).values + dilation + 2
        grid = torch.zeros(tuple(self.shape.tolist()), device=points.device)
        grid[index[:, 0], index[:, 1], index[:, 2]] = 1.0
        if dilation:
            grid = F.max_pool3d(grid[None, None], 2 * dilation + 1, stride=1, padding=dilation)[0, 0]
        self.occupied = grid.reshape(-1) > 0

    def shares(self, points: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """(H,) share of `points` (N, 3) that each of `transforms` (H, 4, 4) moves into an
        occupied cell."""
        index = torch.floor((apply_transform(points, transforms) - self.origin) / self.cell).long()
        inside = ((index >= 0) & (index < self.shape)).all(dim=-1)
        index = torch.minimum(index.clamp(min=0), self.shape - 1)
        flat = (index[..., 0] * self.shape[1] + index[..., 1]) * self.shape[2] + index[..., 2]
        return (self.occupied[flat] & inside).float().mean(dim=1)


def near_shares(target: torch.Tensor, points: torch.Tensor, transforms: torch.Tensor,
                radius: float) -> np.ndarray:
    """(H,) share of `points` that each of `transforms` moves within `radius` of a target point."""
    moved = apply_transform(points, transforms).reshape(-1, 3).double().cpu().numpy()
    distances, _ = cKDTree(target.double().cpu().numpy()).query(moved, distance_upper_bound=radius)
    return (distances < radius).reshape(len(transforms), -1).mean(axis=1)


def overlap_candidates(hypotheses: torch.Tensor, ref_cloud: torch.Tensor, sample: torch.Tensor,
                       cfg: LGRConfig) -> torch.Tensor:
    """Indices of the `cfg.verify_candidates` hypotheses (H, 4, 4) that move most of the
    source `sample` into the target's occupied cells (earlier hypotheses first on ties)."""
    grid = OccupancyGrid(ref_cloud, cfg.verify_cell, cfg.verify_dilation)
    shares = grid.shares(sample, hypotheses).cpu().numpy()
    order = np.argsort(-shares, kind="stable")[:cfg.verify_candidates]
    return torch.from_numpy(order.copy()).to(hypotheses.device)


def icp_refined(candidates: torch.Tensor, target: torch.Tensor, sample: torch.Tensor,
                cfg: LGRConfig) -> torch.Tensor:
    """Each of `candidates` (H, 4, 4) refined by point-to-plane ICP of the source `sample`
    onto `target`: `cfg.verify_icp_iterations` iterations within `cfg.verify_icp_radius`,
    then as many within half of it (target normals from neighbours within the radius)."""
    import open3d as o3d  # here, not at the top: training imports LGR on machines without Open3D
    reg = o3d.pipelines.registration
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.double().cpu().numpy()))
    target_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.verify_icp_radius,
                                                                       max_nn=30))
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample.double().cpu().numpy()))
    criteria = reg.ICPConvergenceCriteria(max_iteration=cfg.verify_icp_iterations)
    refined = []
    for transform in candidates.double().cpu().numpy():
        for radius in (cfg.verify_icp_radius, cfg.verify_icp_radius / 2):
            transform = reg.registration_icp(source_cloud, target_cloud, radius, transform,
                                             reg.TransformationEstimationPointToPlane(),
                                             criteria).transformation
        refined.append(transform)
    return torch.tensor(np.array(refined), dtype=candidates.dtype, device=candidates.device)


def supported(support: torch.Tensor, cfg: LGRConfig) -> np.ndarray:
    """(H,) bool: the candidates whose correspondence `support` is at least
    `cfg.verify_support` times the first's (LGR's answer)."""
    return support.cpu().numpy() >= cfg.verify_support * float(support[0])


def verified_choice(shares: np.ndarray, allowed: np.ndarray) -> int:
    """Index of the `allowed` candidate (LGR's answer first) with the largest near `shares`;
    the first on ties."""
    return int(np.argmax(np.where(allowed, shares, -1.0)))


def motion_distance(a: torch.Tensor, b: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """How far motions `a` (..., 4, 4) and `b` ((..., 4, 4) or (4, 4)) move the point `centre`
    ((..., 3) or (3,)) apart, plus their rotation angle (radians) times one unit, in float64: a
    distance that does not depend on where the source frame's origin lies. The angle is the
    atan2 of the relative rotation's sine and cosine, exact near 0 where an arccos of the
    cosine alone is not. The multiway pipeline measures its edges with it too
    (`pipelines.reconstruction.motions.deviation`)."""
    a, b, centre = a.double(), b.double(), centre.double()
    moved = ((a[..., :3, :3] - b[..., :3, :3]) @ centre.unsqueeze(-1)).squeeze(-1) \
        + a[..., :3, 3] - b[..., :3, 3]
    relative = b[..., :3, :3].transpose(-1, -2) @ a[..., :3, :3]
    skew = relative - relative.transpose(-1, -2)
    sine = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1) / 2
    cosine = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.linalg.norm(moved, dim=-1) + torch.atan2(sine, cosine)


def ambiguity(candidates: torch.Tensor, shares: np.ndarray, allowed: np.ndarray, chosen: int,
              sample: torch.Tensor, cfg: LGRConfig) -> float:
    """The near share of the best rival alignment over the chosen one's: rivals are the
    `allowed` candidates (the support floor, `supported`) that lie more than
    `cfg.ambiguity_distance` from the choice (`motion_distance` at the sample's centroid). 0:
    no rival; near 1: another alignment explains the clouds as well (a corridor alike at both
    ends), so the answer is a guess between them."""
    distinct = (motion_distance(candidates, candidates[chosen], sample.mean(0)) >
                cfg.ambiguity_distance).cpu().numpy()
    rivals = shares[allowed & distinct]
    if len(rivals) == 0:
        return 0.0
    return float(min(1.0, rivals.max() / shares[chosen])) if shares[chosen] > 0 else 1.0
