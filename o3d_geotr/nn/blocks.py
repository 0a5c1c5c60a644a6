"""KPConv-FPN building blocks, with the reference's module names (so state_dict keys match)."""
from __future__ import annotations

import torch
from torch import nn

from .kpconv import InfluenceCache, KPConv, gather_rows, pad_zero_row


class GroupNorm(nn.Module):
    """GroupNorm over the channels of an (N, C) feature matrix (parameters under `norm`).

    Computed on the (N, C) layout directly (column sums, two-pass variance): the same
    statistics as nn.GroupNorm on the (1, C, N) transpose without its two transposing copies.
    """

    def __init__(self, num_groups: int, num_channels: int):
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, num_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        groups = self.norm.num_groups
        width = x.shape[1] // groups
        count = x.shape[0] * width
        mean = (x.sum(dim=0).view(groups, width).sum(dim=1) / count).repeat_interleave(width)
        centered = x - mean
        var = (centered * centered).sum(dim=0).view(groups, width).sum(dim=1) / count
        scale = torch.rsqrt(var + self.norm.eps).repeat_interleave(width) * self.norm.weight
        return torch.addcmul(self.norm.bias, centered, scale)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm (-> LeakyReLU(0.1))."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = GroupNorm(group_norm, out_channels)
        self.has_relu = has_relu

    def _finish(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x)
        return nn.functional.leaky_relu(x, 0.1) if self.has_relu else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._finish(self.mlp(x))

    def forward_upsampled(self, coarse, upsample_indices, skip) -> torch.Tensor:
        """Decoder use: forward(cat[nearest_upsample(coarse), skip])."""
        return self._finish(upsample_concat_linear(self.mlp, coarse, upsample_indices, skip))


def upsample_concat_linear(linear: nn.Linear, coarse: torch.Tensor, upsample_indices: torch.Tensor,
                           skip: torch.Tensor) -> torch.Tensor:
    """linear(cat[nearest_upsample(coarse), skip]) computed as upsample(W_c coarse) + W_s skip + b.

    Nearest upsampling is a row gather, so the coarse half of the product is done once per
    coarse point instead of once per fine point: the same values for ~1/4 of the flops.
    """
    split = coarse.shape[1]
    coarse_part = nearest_upsample(coarse @ linear.weight[:, :split].T, upsample_indices)
    return torch.addmm(linear.bias, skip, linear.weight[:, split:].T) + coarse_part


class LastUnaryBlock(nn.Module):
    """The decoder's final plain linear layer."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)

    def forward_upsampled(self, coarse, upsample_indices, skip) -> torch.Tensor:
        """Decoder use: forward(cat[nearest_upsample(coarse), skip])."""
        return upsample_concat_linear(self.mlp, coarse, upsample_indices, skip)


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float,
                 sigma: float, group_norm: int):
        super().__init__()
        self.KPConv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = GroupNorm(group_norm, out_channels)

    def forward(self, s_feats, q_points, s_points, neighbor_indices,
                cache: InfluenceCache | None = None) -> torch.Tensor:
        x = self.KPConv(s_feats, q_points, s_points, neighbor_indices, cache)
        return nn.functional.leaky_relu(self.norm(x), 0.1)


def maxpool(feats: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each row's neighbours (pads count as zero features, as in the reference).

    A running maximum over the neighbour slots: the same values as max() over the gathered
    (M, H, C) tensor, without materialising it. Under autograd the gathered max is used: its
    backward is one scatter, where each running `torch.maximum` would build full-size masks.
    """
    if torch.is_grad_enabled() and feats.requires_grad:
        return gather_rows(feats, neighbor_indices).max(dim=1)[0]
    padded = pad_zero_row(feats)
    slots = neighbor_indices.T.contiguous()
    out = torch.index_select(padded, 0, slots[0])
    for slot in slots[1:]:
        out = torch.maximum(out, torch.index_select(padded, 0, slot))
    return out


def nearest_upsample(feats: torch.Tensor, upsample_indices: torch.Tensor) -> torch.Tensor:
    """Copy each fine point the features of its nearest coarse point."""
    return gather_rows(feats, upsample_indices[:, 0])


class ResidualBlock(nn.Module):
    """KPConv bottleneck (C -> C/4 -> KPConv -> C) with a (max-pooled when strided) shortcut."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float,
                 sigma: float, group_norm: int, strided: bool = False):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else nn.Identity()
        self.KPConv = KPConv(mid, mid, kernel_size, radius, sigma)
        self.norm_conv = GroupNorm(group_norm, mid)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        self.unary_shortcut = (UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
                               if in_channels != out_channels else nn.Identity())

    def forward(self, s_feats, q_points, s_points, neighbor_indices,
                cache: InfluenceCache | None = None) -> torch.Tensor:
        x = self.unary1(s_feats)
        x = self.KPConv(x, q_points, s_points, neighbor_indices, cache)
        x = self.unary2(nn.functional.leaky_relu(self.norm_conv(x), 0.1))
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        return nn.functional.leaky_relu(x + self.unary_shortcut(shortcut), 0.1)
