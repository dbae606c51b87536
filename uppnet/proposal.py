"""Submap proposal: lift + GeM global descriptors, descriptor attention, L2 distances (Sec. 3.3).

For submap s, with tokens F (the outputs of ``ContextAttention``):

    G_s   = GeM_p( max(eps, Lift(F_submap[s])) over the submap's members )      (D,)
    G_Y,s = GeM_p( max(eps, Lift(F_query[s]))  over the query's super points )  (D,)

with GeM_p(x) = (mean x^p)^(1/p), p learnable (clamped to >= 1), the same Lift (Linear C -> D)
and p for both sides. The query's tokens are the ones conditioned on submap s, so the query
descriptor is computed per submap (the paper's single query descriptor is the case without the
cross-attention). One self-attention transformer layer then runs across the map's S submap
descriptors (only the map's, as in the paper's architecture appendix), both descriptors are
L2-normalised, and

    d_s = || G'_s - G_Y,s ||_2  in [0, sqrt(2)]   (the lifted features are positive).

Inference keeps the k submaps with the smallest d. Training turns -beta d_s (beta learned,
``score_scale``) into the submap matching loss with the learned slack ``slack`` (see
``uppnet.losses``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uppnet.attention import TransformerLayer
from uppnet_runtime.config import ModelConfig


def gem_pool(features: torch.Tensor, p: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Generalised mean over dim 1: features (B, N, D) > 0, p scalar tensor, mask (B, N) bool or
    None (all valid) -> (B, D). A row without valid entries gives the mean of nothing = 0 ** (1/p)."""
    powered = torch.exp(p * torch.log(features))
    if mask is None:
        mean = powered.mean(dim=1)
    else:
        weights = mask.to(features.dtype).unsqueeze(2)
        count = torch.clamp(weights.sum(dim=1), min=1.0)
        mean = (powered * weights).sum(dim=1) / count
    return torch.exp(torch.log(torch.clamp(mean, min=torch.finfo(features.dtype).tiny)) / p)


class SubmapProposal(nn.Module):
    """Descriptors and distances of the query against every submap (module docstring).

    forward(query_tokens (S, Q', C), submap_tokens (S, Kmax, C), submap_mask (S, Kmax) bool)
        -> distances (S,) float32
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.eps = float(config.network.gem_eps)
        self.lift = nn.Linear(config.network.super_dim, config.network.descriptor_dim)
        self.p = nn.Parameter(torch.tensor(float(config.network.gem_p_init)))
        self.descriptor_attention = TransformerLayer(config.network.descriptor_dim, config.network.num_heads,
                                                     config.network.attention_ffn_factor)
        self.log_score_scale = nn.Parameter(torch.tensor(math.log(config.network.submap_distance_scale)))
        self.slack = nn.Parameter(torch.tensor(float(config.network.slack_init)))

    def descriptors(self, tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """(B, N, C) tokens -> (B, D) GeM descriptors (not normalised)."""
        lifted = torch.clamp(self.lift(tokens), min=self.eps)
        return gem_pool(lifted, torch.clamp(self.p, min=1.0), mask)

    def forward(self, query_tokens: torch.Tensor, submap_tokens: torch.Tensor,
                submap_mask: torch.Tensor) -> torch.Tensor:
        submap_descriptors = self.descriptors(submap_tokens, submap_mask).unsqueeze(0)  # (1, S, D)
        submap_descriptors = self.descriptor_attention(submap_descriptors, submap_descriptors)[0]
        query_descriptors = self.descriptors(query_tokens, None)                      # (S, D)
        submap_descriptors = nn.functional.normalize(submap_descriptors, dim=1)
        query_descriptors = nn.functional.normalize(query_descriptors, dim=1)
        return torch.linalg.vector_norm(submap_descriptors - query_descriptors, dim=1)

    def score_scale(self) -> torch.Tensor:
        """beta > 0, the learned factor of the submap scores -beta * d."""
        return torch.exp(self.log_score_scale)

    def scores(self, distances: torch.Tensor) -> torch.Tensor:
        """(S,) distances -> (S,) submap scores -beta * d."""
        return -self.score_scale() * distances
