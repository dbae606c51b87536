"""Point matching head, the torch twin of ``uppnet_runtime.point_matching`` (paper Sec. 3.5).

Inside a pair of patches (their point features, ``uppnet.patches.patch_features``):

    S = F_X F_Y^T / sqrt(c)

with c = point_dim. Dividing by the square root of the width keeps the scores of unit-variance
features at unit scale. The head owns the learned slack score z of its Sinkhorn (``slack``).
Plain-tensor forward (ONNX export).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uppnet_runtime.config import ModelConfig


class PointMatching(nn.Module):
    """forward(map_patch_features (B, P, c), query_patch_features (B, P', c)) -> scores (B, P, P')."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.scale = 1.0 / math.sqrt(config.network.point_dim)
        self.slack = nn.Parameter(torch.tensor(float(config.network.slack_init)))

    def forward(self, map_patch_features: torch.Tensor,
                query_patch_features: torch.Tensor) -> torch.Tensor:
        return torch.matmul(map_patch_features, query_patch_features.transpose(1, 2)) * self.scale
