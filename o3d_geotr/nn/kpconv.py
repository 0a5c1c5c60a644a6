"""Rigid kernel point convolution (KPConv) with the reference's linear influence and its
feature-dependent normalisation (divide by the number of neighbours with positive feature sum).
"""
from __future__ import annotations

import torch
from torch import nn

# Rows of the query table processed at once: bounds the gathered (rows, H, C) features. 1024
# rows keep each block of the 3DMatch model under glibc's 32 MB mmap threshold, so blocks are
# reused from the heap instead of being page-faulted in afresh (1.26 -> 1.21 s on the demo pair).
KPCONV_CHUNK_ROWS = 1024


def pad_zero_row(feats: torch.Tensor) -> torch.Tensor:
    """`feats` with a zero row appended: the row neighbour tables' pad index points at."""
    return torch.cat([feats, feats.new_zeros((1,) + feats.shape[1:])], dim=0)


def select_rows(table: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """`table[indices]` for an integer index tensor of any shape, by `index_select` (several
    times faster than advanced indexing for row gathers on CPU; the same values)."""
    rows = torch.index_select(table, 0, indices.reshape(-1))
    return rows.reshape(*indices.shape, *table.shape[1:])


def gather_rows(feats: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """`feats[indices]` where index len(feats) (the pad) gives a zero row."""
    return select_rows(pad_zero_row(feats), indices)


def kernel_influences(q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor,
                      kernel_points: torch.Tensor, sigma: float) -> torch.Tensor:
    """(M, H, K) linear influence max(0, 1 - |p_h - q - x_k| / sigma) (pads get 0).

    |o - x|^2 is expanded as |o|^2 - 2 o.x + |x|^2: one (M*H, 3) x (3, K) product instead of
    an (M, H, K, 3) difference tensor. Rows go in cache-sized chunks: the element-wise passes
    then run on cached data (stage 1 of the demo pair: 33 ms instead of 70 ms).
    """
    padded = torch.cat([s_points, s_points.new_full((1, 3), 1e6)], dim=0)
    out = q_points.new_empty(len(neighbor_indices), neighbor_indices.shape[1], len(kernel_points))
    sq_kernel = (kernel_points * kernel_points).sum(dim=1)
    for start in range(0, len(neighbor_indices), KPCONV_CHUNK_ROWS):
        rows = slice(start, start + KPCONV_CHUNK_ROWS)
        offsets = select_rows(padded, neighbor_indices[rows]) - q_points[rows].unsqueeze(1)   # (m, H, 3)
        sq = torch.matmul(offsets, kernel_points.T).mul_(-2.0)
        sq += (offsets * offsets).sum(dim=2, keepdim=True)
        sq += sq_kernel
        out[rows] = sq.clamp_(min=0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_(min=0.0)
    return out


class InfluenceCache:
    """Kernel influences shared by the convolutions of one forward pass that see the same
    neighbourhoods, kernel points and sigma (e.g. the two convs of each stage)."""

    def __init__(self):
        self.entries: list[tuple] = []

    def get(self, q_points, s_points, neighbor_indices, kernel_points, sigma) -> torch.Tensor:
        for neighbors, kernel, sig, value in self.entries:
            if neighbors is neighbor_indices and sig == sigma and torch.equal(kernel, kernel_points):
                return value
        value = kernel_influences(q_points, s_points, neighbor_indices, kernel_points, sigma)
        self.entries.append((neighbor_indices, kernel_points, sigma, value))
        return value


class KPConv(nn.Module):
    """KPConv layer; parameter names match the reference (`weights`, `bias`, `kernel_points`)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float,
                 sigma: float, bias: bool = True):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.radius, self.sigma = kernel_size, radius, sigma
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", torch.zeros(kernel_size, 3))
        nn.init.kaiming_uniform_(self.weights, a=5 ** 0.5)

    def forward(self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor,
                neighbor_indices: torch.Tensor, cache: InfluenceCache | None = None) -> torch.Tensor:
        if cache is not None:
            influences = cache.get(q_points, s_points, neighbor_indices, self.kernel_points, self.sigma)
        else:
            influences = kernel_influences(q_points, s_points, neighbor_indices, self.kernel_points, self.sigma)
        flat_weights = self.weights.reshape(-1, self.out_channels)                 # (K*C, O)
        positive = gather_rows((s_feats.sum(dim=1) > 0).to(s_feats.dtype).unsqueeze(1),
                               neighbor_indices).sum(dim=(1, 2))                   # (M,)
        padded = pad_zero_row(s_feats)
        outputs = []
        for start in range(0, len(q_points), KPCONV_CHUNK_ROWS):
            rows = slice(start, start + KPCONV_CHUNK_ROWS)
            weighted = torch.bmm(influences[rows].transpose(1, 2),
                                 select_rows(padded, neighbor_indices[rows]))     # (m, K, C)
            outputs.append(weighted.reshape(weighted.shape[0], -1) @ flat_weights)
        output = torch.cat(outputs, dim=0) if outputs else s_feats.new_zeros(0, self.out_channels)
        output = output / torch.clamp(positive, min=1.0).unsqueeze(1)
        return output + self.bias if self.bias is not None else output
