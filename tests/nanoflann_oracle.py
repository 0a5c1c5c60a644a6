"""Test oracle: the reference extension's radius search, tie order included.

The reference builds a nanoflann (v1.3) KD-tree (leaf size 10, middle split) per cloud and
sorts each query's hits with libstdc++ `std::sort` on distance. Among *equal* float32
distances the result order is whatever that tree walk and introsort produce; where such a
tie straddles the neighbour limit (or is the nearest point of an upsampling query) it decides
which point is kept, and GroupNorm then spreads the difference to every feature. Production
code breaks ties by index (`o3d_geotr.ops.pyramid`); this oracle reproduces the reference's
order so the golden vectors can be matched to float precision. Pure Python: tests only.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

LEAF_SIZE = 10
SORT_THRESHOLD = 16
F32 = np.float32


class NanoflannTree:
    """nanoflann KDTreeSingleIndexAdaptor::buildIndex on float32 points (middleSplit_)."""

    def __init__(self, points: np.ndarray):
        self.points = np.asarray(points, dtype=np.float32)
        self.vind = list(range(len(self.points)))
        self.nodes: dict[int, tuple] = {}   # internal node id -> (divfeat, divlow, divhigh)
        bbox = [[self.points[:, i].min(), self.points[:, i].max()] for i in range(3)]
        self.leaves: list[tuple[int, int, tuple]] = []   # (left, right, path to the leaf)
        self.root = self._divide(0, len(self.points), bbox, ())
        depth = max(len(path) for _, _, path in self.leaves)
        # Per point: its leaf's path (node ids, took child2?), padded, and its slot in vind.
        self.path_nodes = np.zeros((len(self.points), depth), dtype=np.int64)
        self.path_child2 = np.zeros((len(self.points), depth), dtype=bool)
        self.path_used = np.zeros((len(self.points), depth), dtype=bool)
        self.slot_of = np.zeros(len(self.points), dtype=np.int64)
        for left, right, path in self.leaves:
            members = self.vind[left:right]
            if path:
                self.path_nodes[members, :len(path)] = [n for n, _ in path]
                self.path_child2[members, :len(path)] = [c for _, c in path]
                self.path_used[members, :len(path)] = True
            self.slot_of[members] = np.arange(left, right)
        order = sorted(self.nodes)
        self.node_feat = np.array([self.nodes[n][0] for n in order], dtype=np.int64)
        self.node_divlow = np.array([self.nodes[n][1] for n in order], dtype=np.float32)
        self.node_divhigh = np.array([self.nodes[n][2] for n in order], dtype=np.float32)

    def _minmax(self, left: int, right: int, dim: int):
        values = self.points[self.vind[left:right], dim]
        return values.min(), values.max()

    def _partition(self, left0: int, count: int, dim: int, goes_left, left: int) -> int:
        """One sweep of nanoflann's planeSplit: move rows with goes_left(value) to the front."""
        ind, pts = self.vind, self.points
        get = lambda k: pts[ind[left0 + k], dim]  # noqa: E731
        right = count - 1
        while True:
            while left <= right and goes_left(get(left)):
                left += 1
            while right and left <= right and not goes_left(get(right)):
                right -= 1
            if left > right or not right:
                break
            ind[left0 + left], ind[left0 + right] = ind[left0 + right], ind[left0 + left]
            left += 1
            right -= 1
        return left

    def _plane_split(self, left0: int, count: int, dim: int, cutval):
        lim1 = self._partition(left0, count, dim, lambda v: v < cutval, 0)
        lim2 = self._partition(left0, count, dim, lambda v: v <= cutval, lim1)
        return lim1, lim2

    def _divide(self, left: int, right: int, bbox: list, path: tuple) -> None:
        """Build the subtree of vind[left:right]; `path` is ((node, went to child2), ...)."""
        if right - left <= LEAF_SIZE:
            members = self.points[self.vind[left:right]]
            for i in range(3):
                bbox[i][0], bbox[i][1] = members[:, i].min(), members[:, i].max()
            self.leaves.append((left, right, path))
            return
        count = right - left
        eps = F32(0.00001)
        spans = [F32(bbox[i][1] - bbox[i][0]) for i in range(3)]
        max_span = max(spans)
        max_spread, cutfeat = F32(-1), 0
        for i in range(3):
            if spans[i] > F32((F32(1) - eps) * max_span):
                lo, hi = self._minmax(left, right, i)
                spread = F32(hi - lo)
                if spread > max_spread:
                    cutfeat, max_spread = i, spread
        split_val = F32(F32(bbox[cutfeat][0] + bbox[cutfeat][1]) / F32(2))
        lo, hi = self._minmax(left, right, cutfeat)
        cutval = lo if split_val < lo else hi if split_val > hi else split_val
        lim1, lim2 = self._plane_split(left, count, cutfeat, cutval)
        half = count // 2
        index = lim1 if lim1 > half else lim2 if lim2 < half else half
        node = len(self.nodes)
        self.nodes[node] = None
        left_bbox = [list(b) for b in bbox]
        left_bbox[cutfeat][1] = cutval
        self._divide(left, left + index, left_bbox, path + ((node, False),))
        right_bbox = [list(b) for b in bbox]
        right_bbox[cutfeat][0] = cutval
        self._divide(left + index, right, right_bbox, path + ((node, True),))
        self.nodes[node] = (cutfeat, left_bbox[cutfeat][1], right_bbox[cutfeat][0])
        for i in range(3):
            bbox[i][0] = min(left_bbox[i][0], right_bbox[i][0])
            bbox[i][1] = max(left_bbox[i][1], right_bbox[i][1])

    def walk_order(self, query: np.ndarray, hits: list[int]) -> list[int]:
        """`hits` in the order the depth-first search visits them: the search enters the child
        the query prefers first, so leaves are visited in lexicographic order of
        (took the other child?) along their paths; points in a leaf in vind order.
        Pruning only skips subtrees without hits, so it does not change this order."""
        val = query[self.node_feat]
        best_child2 = ~((val - self.node_divlow) + (val - self.node_divhigh) < 0)
        hits = np.asarray(hits, dtype=np.int64)
        nodes = self.path_nodes[hits]
        other = (self.path_child2[hits] != best_child2[nodes]) & self.path_used[hits]
        keys = [self.slot_of[hits]] + [other[:, d] for d in range(other.shape[1] - 1, -1, -1)]
        return hits[np.lexsort(keys)].tolist()


def _insertion_sort(a: list, lo: int, hi: int, key) -> None:
    for i in range(lo + 1, hi):
        val = a[i]
        if key(val) < key(a[lo]):
            a[lo + 1:i + 1] = a[lo:i]
            a[lo] = val
        else:
            j = i
            while key(val) < key(a[j - 1]):
                a[j] = a[j - 1]
                j -= 1
            a[j] = val


def _unguarded_insertion_sort(a: list, lo: int, hi: int, key) -> None:
    for i in range(lo, hi):
        val, j = a[i], i
        while key(val) < key(a[j - 1]):
            a[j] = a[j - 1]
            j -= 1
        a[j] = val


def _move_median_to_first(a, result, x, y, z, key) -> None:
    kx, ky, kz = key(a[x]), key(a[y]), key(a[z])
    if kx < ky:
        pick = y if ky < kz else (z if kx < kz else x)
    else:
        pick = x if kx < kz else (z if ky < kz else y)
    a[result], a[pick] = a[pick], a[result]


def _introsort_loop(a: list, first: int, last: int, depth: int, key) -> None:
    while last - first > SORT_THRESHOLD:
        if depth == 0:
            raise NotImplementedError("heap-sort fallback of std::sort not emulated")
        depth -= 1
        mid = first + (last - first) // 2
        _move_median_to_first(a, first, first + 1, mid, last - 1, key)
        pivot, lo, hi = key(a[first]), first + 1, last
        while True:
            while key(a[lo]) < pivot:
                lo += 1
            hi -= 1
            while pivot < key(a[hi]):
                hi -= 1
            if not lo < hi:
                break
            a[lo], a[hi] = a[hi], a[lo]
            lo += 1
        _introsort_loop(a, lo, last, depth, key)
        last = lo


def std_sort(a: list, key) -> list:
    """libstdc++ std::sort (introsort + final insertion sort), same unstable tie order."""
    a = list(a)
    n = len(a)
    if n > 1:
        _introsort_loop(a, 0, n, 2 * (n.bit_length() - 1), key)
        if n > SORT_THRESHOLD:
            _insertion_sort(a, 0, SORT_THRESHOLD, key)
            _unguarded_insertion_sort(a, SORT_THRESHOLD, n, key)
        else:
            _insertion_sort(a, 0, n, key)
    return a


def _split(points, lengths):
    return np.split(points, np.cumsum(lengths)[:-1])


def reference_radius_neighbors(queries, supports, q_lengths, s_lengths, radius: float,
                               limit: int) -> np.ndarray:
    """The reference's `radius_search(...)[:, :limit]`, tie order included.

    Rows without equal distances are sorted vectorised (any sort agrees there); rows with
    ties replay the tree walk and std::sort.
    """
    r2 = F32(F32(radius) * F32(radius))
    pad, offset, blocks = len(supports), 0, []
    for q, s in zip(_split(queries, q_lengths), _split(supports, s_lengths)):
        q, s = np.asarray(q, np.float32), np.asarray(s, np.float32)
        k = min(len(s), limit + 32)
        kd = cKDTree(s.astype(np.float64))
        _, idx = kd.query(q.astype(np.float64), k=k, distance_upper_bound=float(radius) * (1 + 1e-5) + 1e-7)
        idx = idx.reshape(len(q), k)
        safe = np.minimum(idx, len(s) - 1)
        diff = q[:, None, :] - s[safe]
        d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
        valid = (idx < len(s)) & (d2 < r2)
        d2 = np.where(valid, d2, np.inf)
        order = np.argsort(d2, axis=1, kind="stable")
        idx, d2 = np.take_along_axis(idx, order, 1), np.take_along_axis(d2, order, 1)
        rows = [list(r[np.isfinite(dd)]) for r, dd in zip(idx, d2)]
        tied = np.any((d2[:, 1:] == d2[:, :-1]) & np.isfinite(d2[:, 1:]), axis=1) | (k < len(s)) & valid[:, -1]
        tree = NanoflannTree(s) if tied.any() else None
        for i in np.nonzero(tied)[0]:
            cand = np.asarray(kd.query_ball_point(q[i].astype(np.float64), float(radius) * (1 + 1e-5) + 1e-7))
            diff = q[i] - s[cand]
            dist = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
            hits = dict(zip(cand[dist < r2].tolist(), dist[dist < r2].tolist()))
            rows[i] = std_sort(tree.walk_order(q[i], list(hits)), key=hits.get)
        blocks.append([[j + offset for j in r] for r in rows])
        offset += len(s)
    rows = [r for block in blocks for r in block]
    width = min(limit, max((len(r) for r in rows), default=0))
    table = np.full((len(rows), width), pad, dtype=np.int64)
    for i, r in enumerate(rows):
        r = r[:width]
        table[i, :len(r)] = r
    return table
