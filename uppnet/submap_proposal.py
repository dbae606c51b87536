"""Submap proposal, the torch twin of ``uppnet_runtime.submap_proposal``: the context attention
between the query and each submap, then the GeM descriptors and their distances (Sec. 3.3).

Context attention (``ContextAttention``): a sequence of self-, cross- and self-attention layers
over the super point features of the query (Q' tokens) and of every submap (up to Kmax tokens,
padded, with a mask), batched over the S submaps, so the cost is S x (Q' + Kmax)^2: linear in the
number of submaps. Self-attention layers share their weights between the query and the submaps;
the cross layer updates both sides from the previous layer's features (query <- submap and
submap <- query). The first self-attention of the query does not depend on the submap, so it runs
once and is broadcast to the S submaps (and the runtime runs it once per query:
``ContextAttention.attend_query``).

Each layer is a transformer layer: x <- LayerNorm(x + W_o MHA(x, source)), then
x <- LayerNorm(x + FFN(x)) with FFN = Linear(C, f C) -> ReLU -> Linear(f C, C). Multi-head attention
is written out with matmuls: scores = Q K^T / sqrt(C / H) per head, padded keys get a large
negative bias added before the softmax (their weight underflows to exactly 0). Plain-tensor
forwards, fixed ranks (ONNX export).

Proposal (``SubmapProposal``): lift + GeM global descriptors, descriptor attention, L2 distances.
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

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError

#: Score given to padded keys before the softmax (exp underflows to exactly 0 in float32).
MASKED_SCORE = -1e9


class MultiHeadAttention(nn.Module):
    """Multi-head attention of tokens x over source tokens.

    forward(x (B, N_x, C), source (B, N_s, C), source_mask (B, N_s) bool or None) -> (B, N_x, C)
    """

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise UppnetError(f"attention: {dim} channels do not split into {num_heads} heads")
        self.num_heads = int(num_heads)
        self.head_dim = dim // num_heads
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)

    def _split(self, tokens: torch.Tensor) -> torch.Tensor:
        batch = tokens.shape[0]
        return tokens.reshape(batch, -1, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(self, x: torch.Tensor, source: torch.Tensor,
                source_mask: torch.Tensor | None = None) -> torch.Tensor:
        queries = self._split(self.query(x))            # (B, H, N_x, d)
        keys = self._split(self.key(source))            # (B, H, N_s, d)
        values = self._split(self.value(source))        # (B, H, N_s, d)
        scores = torch.matmul(queries, keys.transpose(2, 3)) / math.sqrt(self.head_dim)
        if source_mask is not None:
            # additive bias: 0 for real keys, MASKED_SCORE for padded ones
            bias = (1.0 - source_mask.to(scores.dtype)) * MASKED_SCORE          # (B, N_s)
            scores = scores + bias[:, None, None, :]
        weights = torch.softmax(scores, dim=-1)
        messages = torch.matmul(weights, values)        # (B, H, N_x, d)
        return messages.transpose(1, 2).reshape(x.shape[0], -1, self.num_heads * self.head_dim)


class TransformerLayer(nn.Module):
    """Attention + feed-forward with residuals and LayerNorm (module docstring).

    forward(x (B, N_x, C), source (B, N_s, C), source_mask (B, N_s) bool or None) -> (B, N_x, C)
    """

    def __init__(self, dim: int, num_heads: int, ffn_factor: int):
        super().__init__()
        self.attention = MultiHeadAttention(dim, num_heads)
        self.output = nn.Linear(dim, dim)
        self.norm_attention = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_factor * dim), nn.ReLU(),
                                 nn.Linear(ffn_factor * dim, dim))
        self.norm_ffn = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, source: torch.Tensor,
                source_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm_attention(x + self.output(self.attention(x, source, source_mask)))
        return self.norm_ffn(x + self.ffn(x))


class ContextAttention(nn.Module):
    """Self / cross / self attention between the query and every submap.

    forward(query_features (Q', C), submap_features (S, Kmax, C), submap_mask (S, Kmax) bool)
        -> (query_tokens (S, Q', C), submap_tokens (S, Kmax, C))

    ``query_tokens[s]`` are the query's super point features conditioned on submap s. Padded
    submap tokens come out finite but meaningless; consumers mask them. The two halves are
    exported as separate graphs (the runtime attends the query once per query and then each
    submap with it): ``attend_query`` (the query's first self-attention, which no submap
    changes) and ``attend_submaps`` (everything after it); ``forward`` is the two in a row.
    """

    def __init__(self, dim: int, num_heads: int, ffn_factor: int):
        super().__init__()
        self.self_first = TransformerLayer(dim, num_heads, ffn_factor)
        self.cross = TransformerLayer(dim, num_heads, ffn_factor)
        self.self_last = TransformerLayer(dim, num_heads, ffn_factor)

    def attend_query(self, query_features: torch.Tensor) -> torch.Tensor:
        """query_features (Q', C) -> the query after the first self-attention, (Q', C)."""
        query = query_features.unsqueeze(0)                                      # (1, Q', C)
        return self.self_first(query, query)[0]

    def attend_submaps(self, attended_query: torch.Tensor, submap_features: torch.Tensor,
                       submap_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """attended_query (Q', C) from ``attend_query``, submap_features (S, Kmax, C),
        submap_mask (S, Kmax) -> (query_tokens (S, Q', C), submap_tokens (S, Kmax, C))."""
        query = attended_query.unsqueeze(0).expand(submap_features.shape[0], -1, -1)
        submap = self.self_first(submap_features, submap_features, submap_mask)
        query, submap = (self.cross(query, submap, submap_mask), self.cross(submap, query))
        query = self.self_last(query, query)
        submap = self.self_last(submap, submap, submap_mask)
        return query, submap

    def forward(self, query_features: torch.Tensor, submap_features: torch.Tensor,
                submap_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.attend_submaps(self.attend_query(query_features), submap_features,
                                   submap_mask)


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
