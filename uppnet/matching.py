"""Matching heads: similarity matrices and learned slack scores (paper Sec. 3.4 and 3.5).

Super point matching, for a submap's super points (rows) and the query's (columns):

    S = F'_S F'_Y^T / sqrt(C)  +  Fbar_S Fbar_Y^T / sqrt(c)

where F' are the attention outputs (C = super_dim) and Fbar the neighbour features: the point
features (c = point_dim) max-pooled over each super point's patch (its group, capped at
patch_size points). Point matching inside a pair of patches: S = F_X F_Y^T / sqrt(c). Dividing by
the square root of the width keeps the scores of unit-variance features at unit scale. Each head
owns the learned slack score z of its Sinkhorn (``slack``). Plain-tensor forwards (ONNX export).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uppnet.kpconv import gather_rows, pad_shadow_row
from uppnet_runtime.config import ModelConfig


def patch_features(point_features: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
    """Point features of patches: point_features (N, c), patches (..., P) int64 padded with N
    -> (..., P, c), zeros at padded slots."""
    return gather_rows(pad_shadow_row(point_features), patches)


def neighbor_features(point_features: torch.Tensor, patches: torch.Tensor,
                      patch_mask: torch.Tensor) -> torch.Tensor:
    """Max-pooled point features of every patch.

    point_features (N, c), patches (M, P) int64 padded with N, patch_mask (M, P) bool
    -> (M, c); a patch without points gives zeros.
    """
    features = patch_features(point_features, patches)                      # (M, P, c)
    lowest = torch.finfo(features.dtype).min
    masked = torch.where(patch_mask.unsqueeze(2), features, torch.full_like(features, lowest))
    pooled = masked.max(dim=1).values
    has_points = patch_mask.any(dim=1, keepdim=True)
    return torch.where(has_points, pooled, torch.zeros_like(pooled))


class SuperPointMatching(nn.Module):
    """forward(map_tokens (B, M, C), query_tokens (B, N, C), map_neighbor_features (B, M, c),
    query_neighbor_features (B, N, c)) -> scores (B, M, N)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.token_scale = 1.0 / math.sqrt(config.network.super_dim)
        self.neighbor_scale = 1.0 / math.sqrt(config.network.point_dim)
        self.slack = nn.Parameter(torch.tensor(float(config.network.slack_init)))

    def forward(self, map_tokens: torch.Tensor, query_tokens: torch.Tensor,
                map_neighbor_features: torch.Tensor,
                query_neighbor_features: torch.Tensor) -> torch.Tensor:
        similarity = torch.matmul(map_tokens, query_tokens.transpose(1, 2)) * self.token_scale
        neighbor = torch.matmul(map_neighbor_features,
                                query_neighbor_features.transpose(1, 2)) * self.neighbor_scale
        return similarity + neighbor


class PointMatching(nn.Module):
    """forward(map_patch_features (B, P, c), query_patch_features (B, P', c)) -> scores (B, P, P')."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.scale = 1.0 / math.sqrt(config.network.point_dim)
        self.slack = nn.Parameter(torch.tensor(float(config.network.slack_init)))

    def forward(self, map_patch_features: torch.Tensor,
                query_patch_features: torch.Tensor) -> torch.Tensor:
        return torch.matmul(map_patch_features, query_patch_features.transpose(1, 2)) * self.scale
