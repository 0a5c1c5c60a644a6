"""KPConv-FPN backbone with a configurable number of stages (3DMatch 4, KITTI 5, ModelNet 3)."""
from __future__ import annotations

import torch
from torch import nn

from .blocks import ConvBlock, LastUnaryBlock, ResidualBlock, UnaryBlock
from .kpconv import InfluenceCache


class KPConvFPN(nn.Module):
    """Encoder of `num_stages` KPConv stages and a nearest-upsampling decoder.

    Stage s (1-based) has init_dim * 2^s channels; decoders run from stage num_stages - 1 down to
    `last_decoder_stage`, whose output (`output_dim` channels) is the fine feature map.
    """

    def __init__(self, input_dim: int, output_dim: int, init_dim: int, kernel_size: int,
                 init_radius: float, init_sigma: float, group_norm: int, num_stages: int,
                 last_decoder_stage: int):
        super().__init__()
        self.num_stages, self.last_decoder_stage = num_stages, last_decoder_stage
        d, k, r, s, g = init_dim, kernel_size, init_radius, init_sigma, group_norm
        self.encoder1_1 = ConvBlock(input_dim, d, k, r, s, g)
        self.encoder1_2 = ResidualBlock(d, 2 * d, k, r, s, g)
        for stage in range(2, num_stages + 1):
            c_in, c_out = d * 2 ** (stage - 1), d * 2 ** stage
            r_prev, s_prev = r * 2 ** (stage - 2), s * 2 ** (stage - 2)
            r_cur, s_cur = r * 2 ** (stage - 1), s * 2 ** (stage - 1)
            setattr(self, f"encoder{stage}_1", ResidualBlock(c_in, c_in, k, r_prev, s_prev, g, strided=True))
            setattr(self, f"encoder{stage}_2", ResidualBlock(c_in, c_out, k, r_cur, s_cur, g))
            setattr(self, f"encoder{stage}_3", ResidualBlock(c_out, c_out, k, r_cur, s_cur, g))
        for stage in range(num_stages - 1, last_decoder_stage - 1, -1):
            c_in = d * 2 ** (stage + 1) + d * 2 ** stage
            decoder = (LastUnaryBlock(c_in, output_dim) if stage == last_decoder_stage
                       else UnaryBlock(c_in, d * 2 ** stage, g))
            setattr(self, f"decoder{stage}", decoder)

    def forward(self, feats: torch.Tensor, points: list[torch.Tensor], neighbors: list[torch.Tensor],
                subsampling: list[torch.Tensor], upsampling: list[torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (coarse features at the last stage, fine features at the last decoder)."""
        cache = InfluenceCache()
        x = self.encoder1_1(feats, points[0], points[0], neighbors[0], cache)
        x = self.encoder1_2(x, points[0], points[0], neighbors[0], cache)
        skips = [x]
        for stage in range(2, self.num_stages + 1):
            i = stage - 1
            x = getattr(self, f"encoder{stage}_1")(x, points[i], points[i - 1], subsampling[i - 1], cache)
            x = getattr(self, f"encoder{stage}_2")(x, points[i], points[i], neighbors[i], cache)
            x = getattr(self, f"encoder{stage}_3")(x, points[i], points[i], neighbors[i], cache)
            skips.append(x)
        coarse = latent = x
        for stage in range(self.num_stages - 1, self.last_decoder_stage - 1, -1):
            latent = getattr(self, f"decoder{stage}").forward_upsampled(
                latent, upsampling[stage - 1], skips[stage - 1])
        return coarse, latent
