"""The shared U-shaped KPConv backbone (paper Sec. 3.2, docs/design.md stage 3).

Levels l = 0 .. L-1 of a ``uppnet_runtime.pyramid.Pyramid`` (voxel * 2^l). Encoder stage l:

    l = 0:  KPConvBlock(input_dim -> C_0) on the level-0 neighbours
    l > 0:  strided KPConvBlock(C_{l-1} -> C_l) from level l-1 to level l on pools[l-1]
            (radius and sigma of level l-1, the level the supports live on)
    then ``encoder_blocks[l]`` residual KPConvBlocks (C_l -> C_l) on the level-l neighbours.

Decoder stage l (l = L-2 .. 0): nearest upsampling of the level-(l+1) features (pyramid.upsamples)
concatenated with the encoder's level-l features, then a unary block to C_l; the last stage (level
0) is a plain linear layer to ``point_dim``: the point features. The super point features are a
linear projection of the coarsest encoder output to ``super_dim``.

Every stage is its own nn.Module with a plain-tensor forward, so it exports as one ONNX graph.
"""

from __future__ import annotations

import torch
from torch import nn

from uppnet.kpconv import KPConvBlock, UnaryBlock, gather_rows
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError


class EncoderStage(nn.Module):
    """One encoder level: a (strided) KPConvBlock, then residual KPConvBlocks.

    forward(features (N_s, C_in), query_points (N_q, 3), support_points (N_s, 3),
            down_neighbors (N_q, K_d) int64 into the supports (pad N_s),
            neighbors (N_q, K) int64 into the query points (pad N_q)) -> (N_q, C_out)

    For level 0 the supports are the level's own points: pass the level-0 points twice and the
    level-0 neighbours twice.
    """

    def __init__(self, in_channels: int, out_channels: int, down_radius: float, down_sigma: float,
                 radius: float, sigma: float, num_blocks: int, config: ModelConfig):
        super().__init__()
        common = dict(num_kernel_points=config.network.kernel_points, norm_groups=config.network.norm_groups,
                      leaky_slope=config.network.leaky_slope, kernel_seed=config.network.kernel_seed)
        self.down = KPConvBlock(in_channels, out_channels, down_radius, down_sigma, **common)
        self.blocks = nn.ModuleList(
            KPConvBlock(out_channels, out_channels, radius, sigma, **common) for _ in range(num_blocks))

    def forward(self, features: torch.Tensor, query_points: torch.Tensor,
                support_points: torch.Tensor, down_neighbors: torch.Tensor,
                neighbors: torch.Tensor) -> torch.Tensor:
        output = self.down(features, query_points, support_points, down_neighbors)
        for block in self.blocks:
            output = output + block(output, query_points, query_points, neighbors)
        return output


class DecoderStage(nn.Module):
    """Nearest upsampling + skip concatenation + unary layer.

    forward(coarse_features (N_{l+1}, C_c), skip_features (N_l, C_s),
            upsample (N_l,) int64 into the coarse level) -> (N_l, C_out)
    ``final=True`` makes the layer a plain Linear (no norm, no activation).
    """

    def __init__(self, coarse_channels: int, skip_channels: int, out_channels: int,
                 config: ModelConfig, final: bool = False):
        super().__init__()
        width = coarse_channels + skip_channels
        if final:
            self.layer = nn.Linear(width, out_channels)
        else:
            self.layer = UnaryBlock(width, out_channels, config.network.norm_groups, config.network.leaky_slope)

    def forward(self, coarse_features: torch.Tensor, skip_features: torch.Tensor,
                upsample: torch.Tensor) -> torch.Tensor:
        upsampled = gather_rows(coarse_features, upsample)
        return self.layer(torch.cat([upsampled, skip_features], dim=1))


class SuperPointHead(nn.Module):
    """Linear projection of the coarsest encoder features: (M, C_{L-1}) -> (M, super_dim)."""

    def __init__(self, in_channels: int, super_dim: int):
        super().__init__()
        self.linear = nn.Linear(in_channels, super_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.linear(features)


class Backbone(nn.Module):
    """Encoder stages, decoder stages and the super point head (module docstring)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        levels = config.geometry.num_levels
        dims = tuple(int(d) for d in config.network.encoder_dims)
        blocks = tuple(int(b) for b in config.network.encoder_blocks)
        if len(dims) != levels or len(blocks) != levels:
            raise UppnetError(f"config: encoder_dims {dims} and encoder_blocks {blocks} need "
                              f"{levels} entries (num_levels)")
        radii, sigmas = config.geometry.level_radii, config.geometry.level_sigmas
        self.encoders = nn.ModuleList()
        for level in range(levels):
            source = max(level - 1, 0)
            in_channels = config.network.input_dim if level == 0 else dims[level - 1]
            self.encoders.append(EncoderStage(in_channels, dims[level], radii[source], sigmas[source],
                                              radii[level], sigmas[level], blocks[level], config))
        self.decoders = nn.ModuleList()  # decoders[l] produces level l, l = 0 .. L-2
        for level in range(levels - 1):
            final = level == 0
            self.decoders.append(DecoderStage(dims[level + 1], dims[level],
                                              config.network.point_dim if final else dims[level],
                                              config, final=final))
        self.super_head = SuperPointHead(dims[-1], config.network.super_dim)

    def forward(self, features: torch.Tensor, points: list[torch.Tensor] | tuple,
                neighbors: list[torch.Tensor] | tuple, pools: list[torch.Tensor] | tuple,
                upsamples: list[torch.Tensor] | tuple) -> tuple[torch.Tensor, torch.Tensor]:
        """features (N_0, input_dim) and the pyramid's tensors (level lists, see
        ``uppnet_runtime.pyramid.Pyramid``) -> (point features (N_0, point_dim),
        super point features (N_{L-1}, super_dim))."""
        skips = []
        current = features
        for level, encoder in enumerate(self.encoders):
            if level == 0:
                current = encoder(current, points[0], points[0], neighbors[0], neighbors[0])
            else:
                current = encoder(current, points[level], points[level - 1], pools[level - 1],
                                  neighbors[level])
            skips.append(current)
        super_features = self.super_head(current)
        for level in range(len(self.decoders) - 1, -1, -1):
            current = self.decoders[level](current, skips[level], upsamples[level])
        return current, super_features
