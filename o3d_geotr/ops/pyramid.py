"""The KPConv point pyramid on stacked batches (points of several clouds + their lengths).

Each operation reproduces the reference C++ extension's arithmetic (float32 voxel indices,
float32 squared distances, strict `d^2 < r^2`) so that the pyramid, and every index built on
it, equals the reference's as a set. Row order inside a grid-subsampled cloud is sorted by
voxel key (the reference uses hash-map order, which is not reproducible across builds).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

try:
    import open3d as o3d
except ImportError:        # an accelerator image without Open3D: scipy's KD-tree searches
    o3d = None


def _split(points: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    return np.split(points, np.cumsum(lengths)[:-1])


def _grid_subsample_single(points: np.ndarray, voxel_size: np.float32) -> np.ndarray:
    """Barycentre of the points in each occupied voxel, float32 like the reference."""
    inv = np.float32(1.0 / float(voxel_size))  # float(1.0 / double), as the C++ does
    origin = np.floor(points.min(axis=0) * inv) * voxel_size
    extent = points.max(axis=0)
    num_x = int(np.floor((extent[0] - origin[0]) / voxel_size)) + 1
    num_y = int(np.floor((extent[1] - origin[1]) / voxel_size)) + 1
    cells = np.floor((points - origin) / voxel_size).astype(np.int64)
    keys = cells[:, 0] + num_x * cells[:, 1] + num_x * num_y * cells[:, 2]
    unique_keys, inverse = np.unique(keys, return_inverse=True)
    sums = np.zeros((len(unique_keys), 3), dtype=np.float32)
    np.add.at(sums, inverse, points)  # sequential float32 accumulation, in point order
    counts = np.bincount(inverse, minlength=len(unique_keys))
    scale = (1.0 / counts).astype(np.float32)
    return sums * scale[:, None]


def grid_subsample(points: np.ndarray, lengths: np.ndarray, voxel_size: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-mean subsampling of each cloud of a stacked batch."""
    voxel = np.float32(voxel_size)
    parts = [_grid_subsample_single(p, voxel) for p in _split(points, lengths)]
    return np.concatenate(parts, axis=0), np.array([len(p) for p in parts], dtype=np.int64)


# Relative width (of radius + largest coordinate) of the shell around the search radius in
# which the float32 distance test is re-done: float32 rounding of |s - q|^2 is far smaller.
BOUNDARY_BAND = 1e-5


class SupportIndex:
    """Open3D's KD-tree over one cloud (its hybrid search is about twice as fast as
    scipy's cKDTree for these k-nearest-within-radius queries, and multithreaded); scipy's
    cKDTree where Open3D is not installed (the same neighbours)."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self.scale = float(np.abs(points).max()) if len(points) else 0.0
        self._search = self._tree = None
        if len(points) and o3d is not None:
            self._search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
            self._search.hybrid_index()   # CPU: a KD-tree; the radius comes per query
        elif len(points):
            self._tree = cKDTree(points)

    def search(self, queries: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(M, k) indices of the k nearest points with d < radius (superset margin 1e-5),
        nearest first, len(points) for none; and their squared distances."""
        if (self._search is None and self._tree is None) or not len(queries):
            return np.full((len(queries), k), len(self.points)), np.full((len(queries), k), np.inf)
        bound = float(radius) * (1 + 1e-5) + 1e-7
        if self._tree is not None:
            distances, found = self._tree.query(queries, k=k, distance_upper_bound=bound)
            found, distances = found.reshape(len(queries), k), distances.reshape(len(queries), k)
            missing = found >= len(self.points)
            found[missing] = len(self.points)
            return found.astype(np.int64), np.where(missing, np.inf, distances * distances)
        if k == 1:   # the plain nearest-neighbour search is ~4x faster than a hybrid one here
            found, d2 = self._search.knn_search(o3d.core.Tensor(queries), 1)
            found, d2 = found.numpy().astype(np.int64), d2.numpy()
            missing = d2 >= bound * bound
        else:
            found, d2, _ = self._search.hybrid_search(o3d.core.Tensor(queries), bound, k)
            found, d2 = found.numpy().astype(np.int64), d2.numpy()
            missing = found < 0
        found[missing] = len(self.points)
        d2[missing] = np.inf
        return found, d2


def support_trees(supports: np.ndarray, s_lengths: np.ndarray) -> list[SupportIndex]:
    """One search index per cloud of a stacked batch (reusable across searches on a stage)."""
    return [SupportIndex(s) for s in _split(supports, s_lengths)]


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, q_lengths: np.ndarray,
                     s_lengths: np.ndarray, radius: float, limit: int,
                     trees: list[SupportIndex] | None = None) -> np.ndarray:
    """Neighbours of each query within its own cloud, strictly inside `radius`.

    Returns an (M, H) int64 table of indices into the stacked supports, sorted by distance,
    cut at `limit` (H = min(limit, largest neighbour count)), padded with len(supports).
    `trees`: the supports' `support_trees`, if already built.
    """
    trees = trees if trees is not None else support_trees(supports, s_lengths)
    radius32 = np.float32(radius)
    r2 = radius32 * radius32
    pad = len(supports)
    blocks, counts = [], []
    s_offsets = np.concatenate([[0], np.cumsum(s_lengths)])
    for b, (q, s) in enumerate(zip(_split(queries, q_lengths), _split(supports, s_lengths))):
        k = max(1, min(limit, len(s)))
        idx, d2 = trees[b].search(q, radius, k)
        valid = idx < len(s)
        # The reference's float32 distance test decides the thin shell where float32
        # roundings can disagree; everywhere else the distance already does.
        band = BOUNDARY_BAND * (float(radius) + trees[b].scale)
        qi, hi = np.nonzero(valid & (d2 > (float(radius) - band) ** 2))
        diff = s[idx[qi, hi]] - q[qi]
        shell_d2 = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        valid[qi, hi] = shell_d2 < r2
        idx = np.where(valid, idx + s_offsets[b], pad)
        # Points dropped by the float32 test sit at the end of their sorted row, except where
        # two roundings order two boundary points differently: re-pack those rows.
        gaps = np.nonzero((valid[:, 1:] & ~valid[:, :-1]).any(axis=1))[0]
        if len(gaps):
            order = np.argsort(~valid[gaps], axis=1, kind="stable")
            idx[gaps] = np.take_along_axis(idx[gaps], order, axis=1)
        blocks.append(idx)
        counts.append(valid.sum(axis=1))
    width = max(int(max((c.max() if len(c) else 0) for c in counts)), 0)
    # A cloud smaller than `limit` gives a narrower block: pad it to the common width.
    blocks = [np.pad(blk[:, :width], ((0, 0), (0, max(0, width - blk.shape[1]))), constant_values=pad)
              for blk in blocks]
    return np.concatenate(blocks, axis=0)


@dataclass
class PointPyramid:
    """Per-stage points, lengths and neighbour tables of a stacked batch."""
    points: list[np.ndarray]
    lengths: list[np.ndarray]
    neighbors: list[np.ndarray]
    subsampling: list[np.ndarray]
    upsampling: list[np.ndarray]


def stage_points(points: np.ndarray, lengths: np.ndarray, num_stages: int, voxel_size: float
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Points of every stage: stage 0 is the input, stage i the grid at voxel_size * 2^i."""
    points_list, lengths_list = [points], [lengths]
    for i in range(1, num_stages):
        points, lengths = grid_subsample(points, lengths, voxel_size * 2 ** i)
        points_list.append(points)
        lengths_list.append(lengths)
    return points_list, lengths_list


def build_pyramid(points: np.ndarray, lengths: np.ndarray, num_stages: int, voxel_size: float,
                  radius: float, neighbor_limits: list[int]) -> PointPyramid:
    """The reference's `precompute_data_stack_mode`: pyramid + neighbour/pool/upsample tables."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    lengths = np.asarray(lengths, dtype=np.int64)
    points_list, lengths_list = stage_points(points, lengths, num_stages, voxel_size)
    trees = [support_trees(p, n) for p, n in zip(points_list, lengths_list)]
    neighbors, subsampling, upsampling = [], [], []
    for i in range(num_stages):
        r = radius * 2 ** i
        cur, cur_len = points_list[i], lengths_list[i]
        neighbors.append(radius_neighbors(cur, cur, cur_len, cur_len, r, neighbor_limits[i], trees[i]))
        if i < num_stages - 1:
            sub, sub_len = points_list[i + 1], lengths_list[i + 1]
            subsampling.append(radius_neighbors(sub, cur, sub_len, cur_len, r, neighbor_limits[i], trees[i]))
            upsampling.append(radius_neighbors(cur, sub, cur_len, sub_len, 2 * r, 1, trees[i + 1]))
    return PointPyramid(points_list, lengths_list, neighbors, subsampling, upsampling)


def calibrate_neighbor_limits(clouds: list[tuple[np.ndarray, np.ndarray]], num_stages: int,
                              voxel_size: float, radius: float, keep_ratio: float = 0.8,
                              sample_threshold: int = 2000) -> list[int]:
    """KPConv's rule: per stage, the neighbour count that covers `keep_ratio` of neighbourhoods.

    `clouds` is a list of (stacked points, lengths) samples, e.g. registration pairs; samples
    are consumed until every stage has seen more than `sample_threshold` neighbourhoods.
    """
    hist_n = int(np.ceil(4 / 3 * np.pi * (radius / voxel_size + 1) ** 3))
    hists = np.zeros((num_stages, hist_n), dtype=np.int64)
    for points, lengths in clouds:
        points = np.ascontiguousarray(points, dtype=np.float32)
        points_list, lengths_list = stage_points(points, np.asarray(lengths), num_stages, voxel_size)
        for i in range(num_stages):
            table = radius_neighbors(points_list[i], points_list[i], lengths_list[i],
                                     lengths_list[i], radius * 2 ** i, hist_n)
            counts = np.sum(table < len(points_list[i]), axis=1)
            hists[i] += np.bincount(counts, minlength=hist_n)[:hist_n]
        if hists.sum(axis=1).min() > sample_threshold:
            break
    cum = np.cumsum(hists.T, axis=0)
    return [int(x) for x in np.sum(cum < keep_ratio * cum[hist_n - 1, :], axis=0)]
