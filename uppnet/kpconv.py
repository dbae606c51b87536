"""Rigid kernel point convolution (KPConv) with linear influence, and its normalised block.

For a query point q with neighbours x_k (k < K, padded with the shadow index N_s) and kernel
points p_j (j < J, in a ball of radius ``radius - sigma`` about the origin, so a kernel point's
influence stays inside the neighbourhood), the output is

    out(q) = (1 / n_q) sum_j W_j^T sum_k h(|x_k - q - p_j|) f(x_k),   h(d) = max(0, 1 - d / sigma)

with n_q the number of real neighbours of q (at least 1) and W_j (C_in x C_out) the weights of
kernel point j. Squared distances are computed as |x|^2 - 2 x.p + |p|^2 (no (N, K, J, 3)
tensor), gathers use ``index_select`` on the flattened neighbour indices, and the shadow index
reads an appended zero feature row, so padded slots contribute nothing. Every forward takes and
returns plain tensors with fixed-rank shapes (ONNX export, see NOTES.md).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uppnet.kernel_points import optimise_kernel_points
from uppnet_runtime.errors import UppnetError


def gather_rows(values: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """Rows of ``values`` (N, C) at ``indices`` (any shape, int64): shape indices.shape + (C,)."""
    flat = torch.index_select(values, 0, indices.reshape(-1))
    return flat.reshape(indices.shape + values.shape[1:])


def pad_shadow_row(values: torch.Tensor) -> torch.Tensor:
    """``values`` (N, C) with one zero row appended: (N + 1, C); row N is the shadow."""
    return torch.cat([values, torch.zeros_like(values[:1])], dim=0)


class KPConv(nn.Module):
    """Rigid KPConv layer (module docstring).

    Args:
        in_channels, out_channels: C_in, C_out.
        radius: neighbourhood radius of the level (metres).
        sigma: influence extent of a kernel point (metres), < radius.
        num_kernel_points: J.
        kernel_seed: seed of the kernel point disposition.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float,
                 num_kernel_points: int, kernel_seed: int = 0):
        super().__init__()
        if not 0.0 < sigma < radius:
            raise UppnetError(f"KPConv: need 0 < sigma < radius, got sigma={sigma}, radius={radius}")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.sigma = float(sigma)
        kernel = torch.tensor(optimise_kernel_points(num_kernel_points, seed=kernel_seed),
                              dtype=torch.float32) * float(radius - sigma)
        self.register_buffer("kernel_points", kernel)                              # (J, 3)
        self.register_buffer("kernel_sq_norms", (kernel * kernel).sum(dim=1))        # (J,)
        self.weight = nn.Parameter(torch.empty(num_kernel_points * in_channels, out_channels))
        bound = 1.0 / math.sqrt(num_kernel_points * in_channels)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, features: torch.Tensor, query_points: torch.Tensor,
                support_points: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
        """features (N_s, C_in) float32, query_points (N_q, 3), support_points (N_s, 3),
        neighbors (N_q, K) int64 into the supports, padded with N_s -> (N_q, C_out) float32."""
        num_supports = support_points.shape[0]
        points = pad_shadow_row(support_points)
        padded = pad_shadow_row(features)
        offsets = gather_rows(points, neighbors) - query_points.unsqueeze(1)         # (N_q, K, 3)
        squared = (offsets * offsets).sum(dim=2, keepdim=True)                       # (N_q, K, 1)
        cross = torch.matmul(offsets, self.kernel_points.t())                        # (N_q, K, J)
        distances = torch.sqrt(torch.clamp(squared - 2.0 * cross + self.kernel_sq_norms, min=0.0))
        influence = torch.relu(1.0 - distances / self.sigma)                         # (N_q, K, J)
        neighbor_features = gather_rows(padded, neighbors)                            # (N_q, K, C_in)
        weighted = torch.matmul(influence.transpose(1, 2), neighbor_features)        # (N_q, J, C_in)
        output = torch.matmul(weighted.reshape(weighted.shape[0], -1), self.weight)  # (N_q, C_out)
        real = (neighbors < num_supports).sum(dim=1, keepdim=True).to(output.dtype)
        return output / torch.clamp(real, min=1.0)


class PointGroupNorm(nn.Module):
    """GroupNorm over a point cloud's features (N, C): statistics over all N points of a group of
    channels (the cloud is one sample), so it works for one cloud at a time and exports."""

    def __init__(self, num_groups: int, channels: int):
        super().__init__()
        if channels % num_groups:
            raise UppnetError(f"GroupNorm: {channels} channels do not divide into {num_groups} groups")
        self.norm = nn.GroupNorm(num_groups, channels)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(N, C) -> (N, C)."""
        return self.norm(features.t().unsqueeze(0)).squeeze(0).t()


class KPConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU, with the KPConv forward signature."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float,
                 num_kernel_points: int, norm_groups: int, leaky_slope: float, kernel_seed: int = 0):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, radius, sigma, num_kernel_points, kernel_seed)
        self.norm = PointGroupNorm(norm_groups, out_channels)
        self.activation = nn.LeakyReLU(leaky_slope)

    def forward(self, features: torch.Tensor, query_points: torch.Tensor,
                support_points: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
        """Shapes as KPConv.forward."""
        return self.activation(self.norm(self.conv(features, query_points, support_points, neighbors)))


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU on (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, norm_groups: int, leaky_slope: float):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)
        self.norm = PointGroupNorm(norm_groups, out_channels)
        self.activation = nn.LeakyReLU(leaky_slope)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.activation(self.norm(self.linear(features)))
