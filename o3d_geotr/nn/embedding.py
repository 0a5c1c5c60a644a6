"""Geometric structure embedding (paper eq. 3-5): pair distances + triplet angles.

Two evaluations of the same function:
- `GeometricStructureEmbedding.forward` is the straightforward path of the paper/reference:
  a sinusoid per (i, j) and per (i, j, x), each projected through d_t x d_t matrices.
- `GeometricStructureEmbedding.tabulated` evaluates the projected sinusoids from dense
  tables with linear interpolation. Each projected sinusoid is a fixed smooth function of a
  scalar, so a table with step h has error <= h^2/8 * max|f''| (about 1e-8 relative at the
  default step): the same embedding for a small fraction of the flops. Tests check both
  paths agree within 1e-5.
"""
from __future__ import annotations

import math

import torch
from torch import nn

# Table step in sinusoid-argument units (distance / sigma_d, angle / sigma_a). The highest
# sinusoid frequency is 1 rad per unit, so the interpolation error is <= h^2/8 * max|f''|,
# about 1e-7 of |f| here (tests bound it at 1e-5).
TABLE_STEP = 1.0 / 256
# Largest interpolation table; beyond it (clouds far larger than the model's scale) the
# distance term is evaluated directly.
MAX_TABLE_ENTRIES = 2 ** 16
# Bytes of one (rows, N, d_t) block built at once by the tabulated path. The lookups are
# memory-bound: blocks that stay in the CPU caches build about twice as fast as 16-row blocks
# of a 400-superpoint cloud (6.5 MB; measured on this project's 2-core box).
EMBEDDING_BLOCK_BYTES = 3 * 2 ** 20


def embedding_chunk_rows(num_points: int, dim: int, element_size: int = 4) -> int:
    """Rows per block so that one (rows, num_points, dim) block is about EMBEDDING_BLOCK_BYTES."""
    return max(1, EMBEDDING_BLOCK_BYTES // max(1, num_points * dim * element_size))


class SinusoidalPositionalEmbedding(nn.Module):
    """Interleaved [sin, cos] of x * div_term, as the reference (buffer name `div_term`)."""

    def __init__(self, d_model: int):
        super().__init__()
        if d_model % 2:
            raise ValueError(f"sinusoidal embedding needs an even dimension, got {d_model}")
        self.d_model = d_model
        div_term = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(10000.0) / d_model))
        self.register_buffer("div_term", div_term)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        omegas = x.reshape(-1, 1, 1) * self.div_term.view(1, -1, 1)
        emb = torch.cat([torch.sin(omegas), torch.cos(omegas)], dim=2)
        return emb.reshape(*x.shape, self.d_model)


def pairwise_sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """|x_i - y_j|^2 by the reference's expansion x2 - 2xy + y2, clamped at 0."""
    xy = torch.matmul(x, y.transpose(-1, -2))
    x2 = torch.sum(x ** 2, dim=-1).unsqueeze(-1)
    y2 = torch.sum(y ** 2, dim=-1).unsqueeze(-2)
    return (x2 - 2 * xy + y2).clamp(min=0.0)


def triplet_angles(points: torch.Tensor, anchors: slice, knn_indices: torch.Tensor) -> torch.Tensor:
    """Angles (rad) between p_x - p_i (x among the k nearest of i) and p_j - p_i, for rows i
    in `anchors`: shape (rows, N, k)."""
    centre = points[anchors].unsqueeze(1)                                   # (r, 1, 3)
    ref_vectors = (points[knn_indices[anchors]] - centre).unsqueeze(1)      # (r, 1, k, 3)
    anc_vectors = (points.unsqueeze(0) - centre).unsqueeze(2)               # (r, N, 1, 3)
    ref_vectors, anc_vectors = torch.broadcast_tensors(ref_vectors, anc_vectors)
    sin_values = torch.linalg.norm(torch.cross(ref_vectors, anc_vectors, dim=-1), dim=-1)
    cos_values = torch.sum(ref_vectors * anc_vectors, dim=-1)
    return torch.atan2(sin_values, cos_values)


class ProjectedSinusoidTable:
    """f(x) = proj(sinusoid(x)) sampled at x = 0, h, 2h, ...; evaluated by linear interpolation
    as value[i] + frac * delta[i] (two row gathers and one multiply-add per lookup)."""

    def __init__(self, sinusoid: SinusoidalPositionalEmbedding, proj: nn.Linear, x_max: float,
                 step: float = TABLE_STEP):
        self.step = step
        count = int(math.ceil(max(x_max, 0.0) / step)) + 2
        grid = torch.arange(count, dtype=torch.float64, device=proj.weight.device) * step
        # Sinusoid and projection in float64 so the table itself adds no rounding.
        omegas = grid.unsqueeze(1) * sinusoid.div_term.double().unsqueeze(0)
        emb = torch.stack([torch.sin(omegas), torch.cos(omegas)], dim=2).reshape(count, -1)
        values = emb @ proj.weight.double().T + proj.bias.double()
        # Two contiguous 2-D tables: index_select on them is several times faster than on
        # one interleaved (T, 2, d) table.
        self.values = values[:-1].to(proj.weight.dtype).contiguous()
        self.deltas = (values[1:] - values[:-1]).to(proj.weight.dtype).contiguous()
        self.x_max = (count - 2) * step

    def locate(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(table row, fraction of the step towards the next row) of every entry of x."""
        position = x / self.step
        index = position.floor().clamp(0, len(self.values) - 1)
        return index.long(), position - index

    def __call__(self, x: torch.Tensor, out: torch.Tensor | None = None,
                 scratch: torch.Tensor | None = None) -> torch.Tensor:
        """f at every entry of x: shape x.shape + (d,).

        `out` and `scratch` ((x.numel(), d) buffers, no-grad only) are written instead of
        allocating: reusing cache-resident buffers is what makes the lookups fast.
        """
        index, frac = self.locate(x.reshape(-1))
        frac = frac.unsqueeze(1)
        values = torch.index_select(self.values, 0, index, out=out)
        deltas = torch.index_select(self.deltas, 0, index, out=scratch)
        return torch.addcmul(values, frac, deltas, out=out).reshape(*x.shape, -1)


class _MaxOfLookups(torch.autograd.Function):
    """Channel-wise max over the last axis of x of a table lookup, table(x).max(dim=-2): the
    training path of the angle term. Its backward adds each output gradient into the one table
    row its maximum came from; autograd through a chain of `torch.maximum` instead builds
    full-size masks per neighbour, the largest single cost of a training step. Ties (equal
    values from equal angles, e.g. j = i) send the gradient to one of the equal lookups, which
    index the same row with the same fraction: the table gradient is the same."""

    @staticmethod
    def forward(ctx, values: torch.Tensor, deltas: torch.Tensor, index: torch.Tensor, frac: torch.Tensor):
        """values, deltas: the (T, d) table; index, frac (..., k): `ProjectedSinusoidTable.locate`."""
        best = best_index = best_frac = None
        for j in range(index.shape[-1]):
            row, part = index[..., j].reshape(-1), frac[..., j].reshape(-1, 1)
            value = torch.addcmul(values.index_select(0, row), part, deltas.index_select(0, row))
            if best is None:
                best = value
                best_index = row.to(torch.int32).unsqueeze(1).expand_as(value).clone()
                best_frac = part.expand_as(value).clone()
            else:
                better = value > best
                best = torch.where(better, value, best)
                best_index = torch.where(better, row.to(torch.int32).unsqueeze(1), best_index)
                best_frac = torch.where(better, part, best_frac)
        ctx.save_for_backward(best_index, best_frac)
        ctx.table_shape = values.shape
        return best.reshape(*index.shape[:-1], values.shape[1])

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        best_index, best_frac = ctx.saved_tensors
        rows, dim = ctx.table_shape
        grad = grad.reshape(-1, dim)
        flat = (best_index.long() * dim + torch.arange(dim, device=grad.device)).reshape(-1)
        grad_values = grad.new_zeros(rows * dim).index_add_(0, flat, grad.reshape(-1))
        grad_deltas = grad.new_zeros(rows * dim).index_add_(0, flat, (grad * best_frac).reshape(-1))
        return grad_values.view(rows, dim), grad_deltas.view(rows, dim), None, None


class GeometricStructureEmbedding(nn.Module):
    """r_ij = proj_d(sin(rho_ij / sigma_d)) + max_x proj_a(sin(alpha^x_ij / sigma_a))."""

    def __init__(self, hidden_dim: int, sigma_d: float, sigma_a: float, angle_k: int,
                 reduction_a: str = "max"):
        super().__init__()
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        self.sigma_d, self.sigma_a, self.angle_k = sigma_d, sigma_a, angle_k
        self.factor_a = 180.0 / (sigma_a * math.pi)
        self.reduction_a = reduction_a
        self.embedding = SinusoidalPositionalEmbedding(hidden_dim)
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)
        self._tables: dict[str, tuple] = {}   # inference-time interpolation tables

    def _indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, N) distances and (N, k) nearest neighbours (self excluded) of an (N, 3) cloud."""
        dist = torch.sqrt(pairwise_sq_distances(points, points))
        k = min(self.angle_k, len(points) - 1)
        knn = dist.topk(k=k + 1, dim=1, largest=False)[1][:, 1:]
        return dist, knn

    def _reduce(self, angle_emb: torch.Tensor) -> torch.Tensor:
        return angle_emb.max(dim=-2)[0] if self.reduction_a == "max" else angle_emb.mean(dim=-2)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Straightforward (N, N, d_t) embedding of an (N, 3) cloud, as written in the paper."""
        dist, knn = self._indices(points)
        d_emb = self.proj_d(self.embedding(dist / self.sigma_d))
        angles = triplet_angles(points, slice(None), knn)
        a_emb = self._reduce(self.proj_a(self.embedding(angles * self.factor_a)))
        return d_emb + a_emb

    def _table(self, name: str, proj: nn.Linear, x_max: float) -> "ProjectedSinusoidTable":
        """A cached table for `proj`, rebuilt when the weights change or x_max grows."""
        key = (proj.weight._version, proj.bias._version, proj.weight.data_ptr(), proj.weight.device)
        cached = self._tables.get(name)
        if cached is None or cached[0] != key or cached[1].x_max < x_max or torch.is_grad_enabled():
            cached = (key, ProjectedSinusoidTable(self.embedding, proj, x_max))
            if not torch.is_grad_enabled():
                self._tables[name] = cached
        return cached[1]

    def tabulated(self, points: torch.Tensor):
        """The same embedding, row-chunk by row-chunk from interpolation tables.

        Returns (distances, knn, make_rows) where make_rows(rows: slice) gives the
        (rows, N, d_t) block; callers keep or recompute blocks as memory allows.
        """
        dist, knn = self._indices(points)
        d_max = float(dist.max()) / self.sigma_d if dist.numel() else 0.0
        if d_max / TABLE_STEP < MAX_TABLE_ENTRIES:
            d_table = self._table("distance", self.proj_d, d_max)
        else:
            def d_table(x: torch.Tensor, out: torch.Tensor | None = None,
                        scratch: torch.Tensor | None = None) -> torch.Tensor:
                return self.proj_d(self.embedding(x))   # direct: a table would be too large
        a_table = self._table("angle", self.proj_a, 180.0 / self.sigma_a)
        buffers: list[torch.Tensor] = []   # (accumulator, lookup, scratch), reused across blocks

        def scratch(size: int) -> tuple[torch.Tensor | None, ...]:
            if torch.is_grad_enabled():       # autograd needs fresh tensors
                return None, None, None
            if not buffers or len(buffers[0]) < size:
                buffers[:] = [points.new_empty(size, self.embedding.d_model) for _ in range(3)]
            return tuple(buffer[:size] for buffer in buffers)

        def make_rows(rows: slice) -> torch.Tensor:
            angles = triplet_angles(points, rows, knn) * self.factor_a        # (r, N, k)
            acc, lookup, tmp = scratch(angles[..., 0].numel())
            if torch.is_grad_enabled() and self.reduction_a == "max":
                reduced = _MaxOfLookups.apply(a_table.values, a_table.deltas, *a_table.locate(angles))
            else:
                combine = torch.maximum if self.reduction_a == "max" else torch.add
                # One neighbour at a time keeps blocks small; in no-grad mode the running
                # reduction stays in the accumulator buffer (out= aliasing its input).
                neighbours = angles.unbind(dim=-1)
                reduced = a_table(neighbours[0], acc, tmp)
                for x in neighbours[1:]:
                    reduced = combine(reduced, a_table(x, lookup, tmp), out=None if acc is None else reduced)
                if self.reduction_a == "mean":
                    reduced = reduced / angles.shape[-1]
            # The distance term goes to a cached buffer too: the fresh (uncached) block is
            # written once, by the final sum.
            return torch.add(d_table(dist[rows] / self.sigma_d, lookup, tmp), reduced)

        return dist, knn, make_rows
