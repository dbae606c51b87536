"""UPPNet: the learned blocks composed, and the training losses of one pair.

Blocks (each a module with plain-tensor forwards, exported one graph each):
    backbone        ``uppnet.backbone.Backbone``: encoder stages, decoder stages, super point head
    attention       ``uppnet.submap_proposal.ContextAttention``: self / cross / self, batched
                    over submaps
    proposal        ``uppnet.submap_proposal.SubmapProposal``: lift + GeM, descriptor attention,
                    distances
    super_matching  ``uppnet.super_point_matching.SuperPointMatching``: similarity + neighbour
                    similarity, slack
    point_matching  ``uppnet.point_matching.PointMatching``: patch similarity, slack

Training (``training_losses``) runs the backbone on both clouds, the attention and proposal on the
step's submaps (``PairSample.submap_members``), super point matching on the ground-truth best
submap (row 0) and point matching on the sampled ground-truth super point pairs, each followed by
the torch log-Sinkhorn, and returns L = L_s + lambda_g L_g + lambda_p L_p (``uppnet.losses``).
"""

from __future__ import annotations

import torch
from torch import nn

from uppnet.backbone import Backbone
from uppnet.kpconv import gather_rows, pad_shadow_row
from uppnet.losses import LossTerms, soft_label_nll
from uppnet.patches import neighbor_features, patch_features
from uppnet.point_matching import PointMatching
from uppnet.sinkhorn import log_sinkhorn
from uppnet.submap_proposal import ContextAttention, SubmapProposal
from uppnet.super_point_matching import SuperPointMatching
from uppnet.train_config import SupervisionConfig
from uppnet_runtime.config import ModelConfig


class UPPNet(nn.Module):
    """The network of UPPNet for one ModelConfig (module docstring)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.backbone = Backbone(config)
        self.attention = ContextAttention(config.network.super_dim, config.network.num_heads, config.network.attention_ffn_factor)
        self.proposal = SubmapProposal(config)
        self.super_matching = SuperPointMatching(config)
        self.point_matching = PointMatching(config)

    # --- pieces used by training and by the reference pipeline ------------------------------
    def input_features(self, points: torch.Tensor) -> torch.Tensor:
        """The input feature of every level-0 point: ones, (N_0, input_dim) float32."""
        return torch.ones(points.shape[0], self.config.network.input_dim, dtype=points.dtype,
                          device=points.device)

    def extract(self, points, neighbors, pools, upsamples) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone of one cloud from its pyramid tensors (level tuples) ->
        (point features (N_0, point_dim), super point features (N_{L-1}, super_dim))."""
        return self.backbone(self.input_features(points[0]), points, neighbors, pools, upsamples)

    @staticmethod
    def submap_features(super_features: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
        """(M, C) map super point features, (S, K) members padded with M -> (S, K, C)."""
        return gather_rows(pad_shadow_row(super_features), members)

    def super_scores(self, map_tokens: torch.Tensor, query_tokens: torch.Tensor,
                     map_neighbor: torch.Tensor, query_neighbor: torch.Tensor) -> torch.Tensor:
        """One submap: map_tokens (K, C), query_tokens (Q', C), neighbour features (K, c), (Q', c)
        -> super point scores (1, K, Q')."""
        return self.super_matching(map_tokens.unsqueeze(0), query_tokens.unsqueeze(0),
                                   map_neighbor.unsqueeze(0), query_neighbor.unsqueeze(0))

    def attention_per_submap(self, query_features: torch.Tensor, submap_features: torch.Tensor,
                             submap_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``attention`` run one submap at a time on its real members only, outputs padded back to
        (S, Q', C), (S, Kmax, C) with zero rows. The values at real tokens equal the batched call
        (padded keys get exactly zero weight there); the cost is sum_s K_s^2 instead of
        S Kmax^2. Training only: the row counts are data-dependent."""
        counts = submap_mask.sum(dim=1).tolist()
        width = submap_features.shape[1]
        query_rows, submap_rows = [], []
        for submap, count in enumerate(counts):
            query_tokens, submap_tokens = self.attention(
                query_features, submap_features[submap:submap + 1, :count],
                submap_mask[submap:submap + 1, :count])
            query_rows.append(query_tokens)
            submap_rows.append(nn.functional.pad(submap_tokens, (0, 0, 0, width - count)))
        return torch.cat(query_rows, dim=0), torch.cat(submap_rows, dim=0)

    # --- training ---------------------------------------------------------------------------
    def training_losses(self, sample, supervision: SupervisionConfig = SupervisionConfig()) -> LossTerms:
        """Losses of one ``PairSample`` (after ``to_torch()``); ``supervision`` gives the
        tracked Sinkhorn iterations and the loss weights."""
        iterations = self.config.matching.sinkhorn_iters
        tracked = supervision.train_sinkhorn_grad_iters
        map_point_features, map_super_features = self.extract(
            sample.map_points, sample.map_neighbors, sample.map_pools, sample.map_upsamples)
        query_point_features, query_super_features = self.extract(
            sample.query_points, sample.query_neighbors, sample.query_pools, sample.query_upsamples)

        members, member_mask = sample.submap_members, sample.submap_mask
        query_tokens, submap_tokens = self.attention_per_submap(
            query_super_features, self.submap_features(map_super_features, members), member_mask)

        # L_s: submaps of the step vs the query, slack row and column
        distances = self.proposal(query_tokens, submap_tokens, member_mask)
        submap_scores = self.proposal.scores(distances).reshape(1, -1, 1)
        submap_log = log_sinkhorn(submap_scores, self.proposal.slack, iterations,
                                   grad_iterations=tracked)
        loss_submap = soft_label_nll(submap_log[0], sample.submap_labels)

        # L_g: super point matching in the ground-truth best submap (row 0)
        map_neighbor = neighbor_features(map_point_features, sample.map_patches, sample.map_patch_mask)
        query_neighbor = neighbor_features(query_point_features, sample.query_patches,
                                           sample.query_patch_mask)
        best_neighbor = gather_rows(pad_shadow_row(map_neighbor), members[0])
        super_scores = self.super_scores(submap_tokens[0], query_tokens[0], best_neighbor, query_neighbor)
        super_log = log_sinkhorn(super_scores, self.super_matching.slack, iterations,
                                 row_mask=member_mask[:1], grad_iterations=tracked)
        loss_super = soft_label_nll(super_log[0], sample.super_labels)

        # L_p: point matching in the patches of the sampled ground-truth super point pairs
        map_patches = sample.map_patches[sample.patch_pairs[:, 0]]
        query_patches = sample.query_patches[sample.patch_pairs[:, 1]]
        point_scores = self.point_matching(patch_features(map_point_features, map_patches),
                                           patch_features(query_point_features, query_patches))
        point_log = log_sinkhorn(point_scores, self.point_matching.slack, iterations,
                                 row_mask=sample.map_patch_mask[sample.patch_pairs[:, 0]],
                                 col_mask=sample.query_patch_mask[sample.patch_pairs[:, 1]],
                                 grad_iterations=tracked)
        loss_point = soft_label_nll(point_log, sample.point_labels)

        total = loss_submap + supervision.lambda_g * loss_super + supervision.lambda_p * loss_point
        return LossTerms(total=total, submap=loss_submap, super_point=loss_super, point=loss_point)
