"""Geometric self-attention, feature cross-attention and their transformer (paper sec. 3.2).

Module and parameter names follow the reference so released state_dicts load unchanged.
The geometric term q_i . (W_p r_ij + b_p) of self-attention is evaluated per head as
(W_p^T q_i) . r_ij + q_i . b_p: the N x N x d_t embedding is never pushed through the d_t x d_t
projection, which is what makes the exact attention cheap (`GeometricBias`).
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F

# Budget for keeping (N, N, d_t) embedding rows across the self-attention layers; rows beyond
# it are rebuilt chunk by chunk in every layer (slower, bounded memory).
EMBEDDING_CACHE_BYTES = 768 * 2 ** 20


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(N, h*c) -> (h, N, c)."""
    return x.reshape(x.shape[0], num_heads, -1).transpose(0, 1)


class GeometricBias:
    """Geometric attention logits u_hi . r_ij for all (h, i, j) from a row-block embedding maker.

    Row blocks of r are kept while they fit EMBEDDING_CACHE_BYTES (reused by every
    self-attention layer); the blocks beyond it are rebuilt on each use.
    """

    def __init__(self, num_points: int, make_rows: Callable[[slice], torch.Tensor], chunk_rows: int,
                 activation: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.num_points, self.make_rows, self.chunk_rows = num_points, make_rows, chunk_rows
        self.activation = activation
        self.cached_bytes = 0
        self.blocks: dict[int, torch.Tensor] = {}

    def _block(self, start: int) -> torch.Tensor:
        block = self.blocks.get(start)
        if block is None:
            block = self.make_rows(slice(start, start + self.chunk_rows))
            if self.activation is not None:
                block = self.activation(block)
            size = block.numel() * block.element_size()
            if self.cached_bytes + size <= EMBEDDING_CACHE_BYTES:
                self.blocks[start] = block
                self.cached_bytes += size
        return block

    def logits(self, u: torch.Tensor) -> torch.Tensor:
        """u: (h, N, d_t) per-head query images -> (h, N, N) logits."""
        out = u.new_empty(u.shape[0], self.num_points, self.num_points)
        for start in range(0, self.num_points, self.chunk_rows):
            block = self._block(start)                                   # (r, N, d_t)
            rows = slice(start, start + block.shape[0])
            # (r, h, d_t) x (r, d_t, N) -> (r, h, N)
            out[:, rows] = torch.bmm(u[:, rows].transpose(0, 1), block.transpose(1, 2)).transpose(0, 1)
        return out


class MultiHeadAttention(nn.Module):
    """Plain multi-head attention of queries onto another cloud's features (cross-attention)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.d_model, self.num_heads = d_model, num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                extra_scores: torch.Tensor | float = 0.0) -> torch.Tensor:
        """softmax((q k^T + extra) / sqrt(d_head)) v for (h, N, c) heads -> (N, d)."""
        scores = (torch.matmul(q, k.transpose(1, 2)) + extra_scores) / math.sqrt(self.d_model / self.num_heads)
        hidden = torch.matmul(F.softmax(scores, dim=-1), v)
        return hidden.transpose(0, 1).reshape(q.shape[1], self.d_model)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        h = self.num_heads
        return self._attend(_heads(self.proj_q(x), h), _heads(self.proj_k(memory), h),
                            _heads(self.proj_v(memory), h))


class RPEMultiHeadAttention(MultiHeadAttention):
    """Self-attention with geometric embedding logits (reference `RPEMultiHeadAttention`).

    `proj_p` is the per-layer W^R of eq. 2; the lite model passes its shared projection instead.
    """

    def __init__(self, d_model: int, num_heads: int, has_projection: bool = True):
        super().__init__(d_model, num_heads)
        self.proj_p = nn.Linear(d_model, d_model) if has_projection else None

    def forward(self, x: torch.Tensor, embedding, projection: nn.Linear | None = None) -> torch.Tensor:
        """x: (N, d). `embedding` is an (N, N, d) tensor (straightforward path) or a GeometricBias."""
        projection = projection if projection is not None else self.proj_p
        h = self.num_heads
        q, k, v = (_heads(proj(x), h) for proj in (self.proj_q, self.proj_k, self.proj_v))
        if isinstance(embedding, torch.Tensor):
            p = _heads(projection(embedding).reshape(-1, self.d_model), h)
            p = p.reshape(h, x.shape[0], x.shape[0], -1)                    # (h, N, N, c)
            scores_p = torch.einsum("hnc,hnmc->hnm", q, p)
        else:
            w = projection.weight.reshape(h, -1, self.d_model)              # (h, c, d)
            u = torch.bmm(q, w)                                             # (h, N, d) = W_p^T q
            scores_p = embedding.logits(u)
            if projection.bias is not None:
                scores_p = scores_p + torch.sum(q * projection.bias.reshape(h, 1, -1), dim=-1, keepdim=True)
        return self._attend(q, k, v, scores_p)


class AttentionLayer(nn.Module):
    """attention -> linear -> residual + LayerNorm (reference `RPEAttentionLayer`/`AttentionLayer`)."""

    def __init__(self, attention: nn.Module, d_model: int):
        super().__init__()
        self.attention = attention
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        return self.norm(self.linear(self.attention(x, *args, **kwargs)) + x)


class AttentionOutput(nn.Module):
    """Feed-forward d -> 2d -> d with ReLU, residual + LayerNorm."""

    def __init__(self, d_model: int):
        super().__init__()
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.squeeze(F.relu(self.expand(x))))


class TransformerLayer(nn.Module):
    """One attention block followed by the feed-forward output block."""

    def __init__(self, attention: nn.Module, d_model: int):
        super().__init__()
        self.attention = AttentionLayer(attention, d_model)
        self.output = AttentionOutput(d_model)

    def forward(self, x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        return self.output(self.attention(x, *args, **kwargs))
