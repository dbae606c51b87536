"""Super point matching head, the torch twin of ``uppnet_runtime.super_point_matching`` (paper
Sec. 3.4).

For a submap's super points (rows) and the query's (columns):

    S = F'_S F'_Y^T / sqrt(C)  +  Fbar_S Fbar_Y^T / sqrt(c)

where F' are the attention outputs (C = super_dim) and Fbar the neighbour features: the point
features (c = point_dim) max-pooled over each super point's patch (its group, capped at
patch_size points; ``uppnet.patches.neighbor_features``). Dividing by the square root of the
width keeps the scores of unit-variance features at unit scale. The head owns the learned slack
score z of its Sinkhorn (``slack``). Plain-tensor forward (ONNX export).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uppnet_runtime.config import ModelConfig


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
