"""Point-to-node partition: each fine point joins its nearest superpoint; each superpoint's
patch is its `point_limit` nearest members (reference `point_to_node_partition`)."""
from __future__ import annotations

import torch

from ..nn.embedding import pairwise_sq_distances

# Fine points processed at once by the nearest-superpoint search.
PARTITION_CHUNK_ROWS = 8192


def nearest_nodes(points: torch.Tensor, nodes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of, and squared distance to, each point's nearest node (the reference's expansion)."""
    indices, distances = [], []
    for start in range(0, len(points), PARTITION_CHUNK_ROWS):
        d = pairwise_sq_distances(points[start:start + PARTITION_CHUNK_ROWS], nodes)
        value, index = d.min(dim=1)
        indices.append(index)
        distances.append(value)
    return torch.cat(indices), torch.cat(distances)


def point_to_node_partition(points: torch.Tensor, nodes: torch.Tensor, point_limit: int
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns point_to_node (N,), node_masks (M,) (node has >= 1 point), node_knn_indices
    (M, K) sorted by distance and padded with N, node_knn_masks (M, K)."""
    num_points, num_nodes = len(points), len(nodes)
    point_to_node, sq_dist = nearest_nodes(points, nodes)
    node_masks = torch.zeros(num_nodes, dtype=torch.bool, device=points.device)
    node_masks[point_to_node] = True
    # Points grouped by node, each group sorted by distance.
    order = torch.argsort(sq_dist, stable=True)
    order = order[torch.argsort(point_to_node[order], stable=True)]
    counts = torch.bincount(point_to_node, minlength=num_nodes)
    starts = torch.cumsum(counts, 0) - counts
    grouped_nodes = point_to_node[order]
    rank = torch.arange(num_points, device=points.device) - starts[grouped_nodes]
    keep = rank < point_limit
    knn_indices = torch.full((num_nodes, point_limit), num_points, dtype=torch.long, device=points.device)
    knn_indices[grouped_nodes[keep], rank[keep]] = order[keep]
    return point_to_node, node_masks, knn_indices, knn_indices < num_points
