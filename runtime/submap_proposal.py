"""Submap proposal (paper Sec. 3.3; docs/design.md stages 4-6): tile the map around super points
at the query's extent, attend the query with the submaps, and rank the submaps by descriptor
distance (the learned proposal) or by a ranking made outside the network (``ranked_proposal``);
the search (``uppnet_runtime.search``) decides how many of the ranked submaps are matched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet_runtime.config import MatchingConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.prepared_cloud import PreparedCloud, gather_padded
from uppnet_runtime.submaps import Submaps, tile_submaps, whole_map_submap


@dataclass(frozen=True, eq=False)
class Proposal:
    """The tiling, the attention outputs and the ranking.

    submaps: the tiling (S submaps). query_tokens: (S, Q', C) float32, the query attended with
    each submap. submap_tokens: (S, Kmax, C) float32 (zeros at padded slots). distances: (S,)
    descriptor distances. proposed: (k,) int64 submap indices, best first.
    """

    submaps: Submaps
    query_tokens: np.ndarray
    submap_tokens: np.ndarray
    distances: np.ndarray
    proposed: np.ndarray


class SubmapAttention:
    """The attention of the query with the submaps, computed on demand: the query's first
    self-attention once, then one submap per call on its real members (``attend``).

    query_features (Q', C), map_super_features (M, C) float32, submaps: the tiling.
    ``query_tokens`` (S, Q', C) and ``submap_tokens`` (S, Kmax, C) float32 hold the attended
    submaps' outputs, zeros elsewhere and at padded member slots. A submap's real tokens do not
    depend on padding (padded keys get zero attention weight), so this gives the batched call's
    values without its S x Kmax^2 cost.
    """

    def __init__(self, blocks: LearnedBlocks, query_features: np.ndarray,
                 map_super_features: np.ndarray, submaps: Submaps):
        self.blocks, self.submaps = blocks, submaps
        self.map_super_features = map_super_features
        self.attended_query = np.asarray(blocks.query_attention(query_features))
        self.query_tokens: np.ndarray | None = None
        self.submap_tokens: np.ndarray | None = None
        self.done = np.zeros(submaps.num_submaps, dtype=bool)

    def attend(self, which) -> None:
        """Compute the attention of the submaps ``which`` (indices) not yet attended."""
        submaps = self.submaps
        for submap in np.asarray(which, dtype=np.int64).reshape(-1):
            if self.done[submap]:
                continue
            count = int(submaps.counts[submap])
            members = submaps.members[submap:submap + 1, :count]
            query_one, submap_one = self.blocks.attention(
                self.attended_query, gather_padded(self.map_super_features, members),
                submaps.mask[submap:submap + 1, :count])
            query_one, submap_one = np.asarray(query_one), np.asarray(submap_one)
            if self.submap_tokens is None:
                self.query_tokens = np.zeros((submaps.num_submaps,) + query_one.shape[1:],
                                             dtype=query_one.dtype)
                self.submap_tokens = np.zeros((submaps.num_submaps, submaps.max_members,
                                               submap_one.shape[2]), dtype=submap_one.dtype)
            self.submap_tokens[submap, :count] = submap_one[0]
            self.query_tokens[submap] = query_one[0]
            self.done[submap] = True


def attention_per_submap(blocks: LearnedBlocks, query_features: np.ndarray,
                         map_super_features: np.ndarray,
                         submaps: Submaps) -> tuple[np.ndarray, np.ndarray]:
    """The attention of the query with every submap (``SubmapAttention``): (query tokens
    (S, Q', C), submap tokens (S, Kmax, C)) float32, zeros at padded member slots."""
    attention = SubmapAttention(blocks, query_features, map_super_features, submaps)
    attention.attend(np.arange(submaps.num_submaps))
    return attention.query_tokens, attention.submap_tokens


def tile_for_query(map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                   matching: MatchingConfig, use_submaps: bool = True) -> Submaps:
    """The map's submaps at the query's extent (or the whole map as one submap)."""
    if not use_submaps:
        return whole_map_submap(map_cloud.super_points.shape[0])
    return tile_submaps(map_cloud.super_points, query_cloud.points,
                        overlap=matching.submap_overlap,
                        extent_quantile=matching.submap_extent_quantile)


def ranked_proposal(submaps: Submaps, ranked: np.ndarray, count: int) -> Proposal:
    """A Proposal from a ranking made outside the network (``ranked`` (S,) float, smaller
    first; ties by submap index): the ``count`` first, no attention outputs yet (the caller
    fills ``query_tokens`` / ``submap_tokens`` for the submaps it tries, ``SubmapAttention``)."""
    ranked = np.asarray(ranked, dtype=np.float64).reshape(-1)
    if ranked.shape[0] != submaps.num_submaps:
        raise UppnetError(f"ranked_proposal: {ranked.shape[0]} ranks for "
                          f"{submaps.num_submaps} submaps")
    empty = np.zeros((submaps.num_submaps, 0, 0), dtype=np.float32)
    return Proposal(submaps=submaps, query_tokens=empty, submap_tokens=empty,
                    distances=ranked.astype(np.float32),
                    proposed=np.argsort(ranked, kind="stable")[:count].astype(np.int64))


def rank_submaps(blocks: LearnedBlocks, submaps: Submaps, query_tokens: np.ndarray,
                 submap_tokens: np.ndarray, count: int) -> Proposal:
    """The ``count`` submaps of nearest descriptor (best first) from the attention outputs
    (``attention_per_submap``)."""
    distances = np.asarray(blocks.proposal(query_tokens, submap_tokens, submaps.mask))
    proposed = np.argsort(distances, kind="stable")[:count].astype(np.int64)
    return Proposal(submaps=submaps, query_tokens=query_tokens, submap_tokens=submap_tokens,
                    distances=distances, proposed=proposed)
