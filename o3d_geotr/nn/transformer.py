"""The geometric transformer: in_proj -> interleaved geometric self / feature cross attention
-> out_proj (reference `GeometricTransformer`), with the "lite" shared variant of sec. 3.2."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .attention import GeometricBias, MultiHeadAttention, RPEMultiHeadAttention, TransformerLayer
from .embedding import GeometricStructureEmbedding, embedding_chunk_rows

LITE_SLOPE = 0.1


class ConditionalTransformer(nn.Module):
    """Blocks 'self' (geometric) and 'cross'; cross blocks update ref first, then src sees the
    updated ref (the reference's sequential order). Parameters live under `layers.<i>`."""

    def __init__(self, blocks: list[str], d_model: int, num_heads: int, lite: bool):
        super().__init__()
        for block in blocks:
            if block not in ("self", "cross"):
                raise ValueError(f"transformer block must be 'self' or 'cross', got {block!r}")
        self.blocks = list(blocks)
        self.layers = nn.ModuleList(
            TransformerLayer(RPEMultiHeadAttention(d_model, num_heads, has_projection=not lite), d_model)
            if block == "self" else TransformerLayer(MultiHeadAttention(d_model, num_heads), d_model)
            for block in blocks)

    def forward(self, feats0, feats1, embedding0, embedding1, projection=None):
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                feats0 = layer(feats0, embedding0, projection)
                feats1 = layer(feats1, embedding1, projection)
            else:
                feats0 = layer(feats0, feats1)
                feats1 = layer(feats1, feats0)
        return feats0, feats1


class GeometricTransformer(nn.Module):
    """Superpoint feature transformer conditioned on the geometric structure embedding."""

    def __init__(self, input_dim: int, output_dim: int, hidden_dim: int, num_heads: int,
                 blocks: list[str], sigma_d: float, sigma_a: float, angle_k: int,
                 reduction_a: str = "max", lite: bool = False):
        super().__init__()
        self.lite = lite
        self.embedding = GeometricStructureEmbedding(hidden_dim, sigma_d, sigma_a, angle_k, reduction_a)
        if lite:  # the shared W^R of the lite model
            self.embedding.proj_r = nn.Linear(hidden_dim, hidden_dim)
        self.in_proj = nn.Linear(input_dim, hidden_dim)
        self.transformer = ConditionalTransformer(blocks, hidden_dim, num_heads, lite)
        self.out_proj = nn.Linear(hidden_dim, output_dim)

    def _activation(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x, LITE_SLOPE)

    def _embed(self, points: torch.Tensor, tabulated: bool):
        if not tabulated:
            emb = self.embedding(points)
            return self._activation(emb) if self.lite else emb
        _, _, make_rows = self.embedding.tabulated(points)
        return GeometricBias(len(points), make_rows,
                             embedding_chunk_rows(len(points), self.embedding.embedding.d_model),
                             self._activation if self.lite else None)

    def forward(self, ref_points: torch.Tensor, src_points: torch.Tensor, ref_feats: torch.Tensor,
                src_feats: torch.Tensor, tabulated: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3) points and (N, input_dim) features of each cloud -> (N, output_dim) features.

        tabulated=False runs the straightforward O(N^2 d_t^2) path of the paper.
        """
        ref_emb = self._embed(ref_points, tabulated)
        src_emb = self._embed(src_points, tabulated)
        projection = self.embedding.proj_r if self.lite else None
        ref, src = self.transformer(self.in_proj(ref_feats), self.in_proj(src_feats),
                                    ref_emb, src_emb, projection)
        return self.out_proj(ref), self.out_proj(src)
