"""Stage 3b: refinement of every kept edge by multi-scale ICP from the optimised poses.

Scales voxel_size, /2, /4 with 50, 30, 14 iterations (Open3D's reconstruction system);
coloured ICP where both fragments have colour. The refined graph keeps the optimised node
poses as its starting point and is optimised a second time.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import open3d as o3d

from .icp import multiscale_icp
from .pair_cache import PairCache

reg = o3d.pipelines.registration
REFINE_ITERATIONS = [50, 30, 14]


def refine_pose_graph(paths: Sequence[Path], clouds: Sequence[o3d.geometry.PointCloud],
                      optimized: reg.PoseGraph, config: Mapping[str, Any], cache: PairCache,
                      on_edge: Callable[[], None] = lambda: None) -> tuple[reg.PoseGraph, int]:
    """Re-register each edge of `optimized` by multi-scale ICP.

    Returns the refined graph and the number of edges where ICP diverged and the optimised
    relative pose was kept (see `multiscale_icp`).
    """
    voxel = config["voxel_size"]
    scales = [voxel, voxel / 2, voxel / 4]
    settings = {"voxel_sizes": scales, "iterations": REFINE_ITERATIONS,
                "icp_method": config["icp_method"]}
    refined, diverged = reg.PoseGraph(), 0
    for node in optimized.nodes:
        refined.nodes.append(reg.PoseGraphNode(np.asarray(node.pose)))
    for edge in optimized.edges:
        s, t = edge.source_node_id, edge.target_node_id
        init = np.linalg.inv(optimized.nodes[t].pose) @ optimized.nodes[s].pose
        key = cache.key("refine-icp", paths[s], paths[t], settings, init)
        record = cache.get(key)
        if record is None:
            transformation, information, kept_initial = multiscale_icp(
                clouds[s], clouds[t], scales, REFINE_ITERATIONS, init, config["icp_method"])
            record = cache.put(key, transformation, information,
                               icp_kept_initial=kept_initial)
        diverged += bool(record["icp_kept_initial"])
        refined.edges.append(reg.PoseGraphEdge(s, t, record["transformation"],
                                               record["information"], uncertain=edge.uncertain))
        on_edge()
    return refined, diverged
