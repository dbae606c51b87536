"""Point matching inside the patch pairs of a submap's super point matches (paper Sec. 3.5;
docs/design.md stage 8).

For every super point match, the two patches' point features, the learned similarity with a slack
row and column, Sinkhorn, the top-k map partners of every query point above the threshold;
duplicates over patches merged, the cap by score and structured matching over the whole submap
with tau = ``point_compatibility``.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.config import MatchingConfig
from uppnet_runtime.correspondences import topk_candidates
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.matches import (Matches, MatchingCriteria, cap_matches,
                                    entry_probabilities, structured_matches)
from uppnet_runtime.prepared_cloud import PreparedCloud, gather_padded
from uppnet_runtime.sinkhorn import log_sinkhorn
from uppnet_runtime.timing import Stopwatch


def _merge_duplicates(map_index: np.ndarray, query_index: np.ndarray,
                      scores: np.ndarray) -> Matches:
    """One entry per (map, query) pair, the highest score kept, ordered by map then query index;
    (K,) arrays -> Matches. One sort of the pair keys and a maximum per run of equal keys
    (cheaper than a two-key lexsort, same values; the sort need not be stable, a run's maximum
    does not depend on its order)."""
    base = int(query_index.max()) + 1
    pair_key = map_index.astype(np.int64) * base + query_index          # (map, query) order
    order = np.argsort(pair_key)
    pair_key = pair_key[order]
    starts = np.flatnonzero(np.r_[True, pair_key[1:] != pair_key[:-1]])
    best = np.maximum.reduceat(scores[order], starts)
    pair_key = pair_key[starts]
    return Matches(pair_key // base, pair_key % base, best.astype(np.float64))


def point_matches(log_assignments: np.ndarray, map_patches: np.ndarray, query_patches: np.ndarray,
                  map_points: np.ndarray, query_points: np.ndarray, matching: MatchingConfig,
                  use_structured: bool = True, profile: Stopwatch | None = None,
                  criteria: MatchingCriteria = MatchingCriteria()) -> Matches:
    """Point correspondences from the patch pairs' Sinkhorn outputs.

    log_assignments: (B, P+1, P'+1) log Sinkhorn outputs of the patch pairs.
    map_patches: (B, P) int64 level-0 map point indices (padding N); query_patches: (B, P') int64
        (padding Q). map_points (N, 3), query_points (Q, 3): level-0 points.
    profile: receives "point_matching.topk", ".dedup" (merge and cap) and ".structured" seconds.
    criteria: ``candidate_limit`` (the cap before structured matching) and ``structured_mode``
        (the structured matching score, "coherence" or "count", ``structured_filter``).
    Returns Matches (map_index into map_points, query_index into query_points), duplicates
    merged (highest probability kept), capped and structured-filtered over the whole submap.
    """
    profile = Stopwatch() if profile is None else profile
    num_pairs = log_assignments.shape[0]
    if num_pairs == 0:
        return Matches.empty()
    with profile.stage("point_matching.topk"):
        by_query = np.asarray(log_assignments)[:, :-1, :-1].transpose(0, 2, 1)   # (B, P', P)
        # only the query slots with a valid entry (most patches are padded) go to the top-k,
        # and only their entries are turned into probabilities
        pair, slot = np.nonzero(np.isfinite(by_query).any(axis=2))       # (R,), (R,)
        rows, cols, scores = topk_candidates(entry_probabilities(by_query[pair, slot]),
                                             matching.point_topk, matching.point_threshold)
        map_index = map_patches[pair[rows], cols]
        query_index = query_patches[pair[rows], slot[rows]]
        real = (map_index < map_points.shape[0]) & (query_index < query_points.shape[0])
    if not real.any():
        return Matches.empty()
    with profile.stage("point_matching.dedup"):
        matches = _merge_duplicates(map_index[real], query_index[real], scores[real])
        matches = cap_matches(matches, criteria.candidate_limit(matching.max_correspondences))
    if use_structured:
        with profile.stage("point_matching.structured"):
            matches = structured_matches(matches, map_points, query_points,
                                         matching.point_compatibility,
                                         mode=criteria.structured_mode,
                                         compatibility=criteria.compatibility)
    return matches


def match_points(blocks: LearnedBlocks, map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                 super_matches: Matches, matching: MatchingConfig,
                 use_structured: bool = True, profile: Stopwatch | None = None,
                 criteria: MatchingCriteria = MatchingCriteria()) -> Matches:
    """The point matches (indices into the level-0 points) of one submap's super point matches.

    profile: receives the "point_matching.*" sub-stage seconds ("scores": patch gathering and the
    learned block, "sinkhorn", then ``point_matches``'s); None: not kept.
    criteria: the Sinkhorn settings and the structured matching score (``MatchingCriteria``).
    """
    profile = Stopwatch() if profile is None else profile
    if super_matches.count == 0:
        return Matches.empty()
    map_patches = map_cloud.patches[super_matches.map_index]
    query_patches = query_cloud.patches[super_matches.query_index]
    with profile.stage("point_matching.scores"):
        scores = blocks.point_matching(
            gather_padded(map_cloud.computed.point_features, map_patches),
            gather_padded(query_cloud.computed.point_features, query_patches))
    with profile.stage("point_matching.sinkhorn"):
        log_assignments = log_sinkhorn(np.asarray(scores), float(blocks.point_slack),
                                       matching.sinkhorn_iters,
                                       row_mask=map_cloud.patch_mask[super_matches.map_index],
                                       col_mask=query_cloud.patch_mask[super_matches.query_index],
                                       criteria=criteria.sinkhorn)
    return point_matches(log_assignments, map_patches, query_patches, map_cloud.points,
                         query_cloud.points, matching, use_structured=use_structured,
                         profile=profile, criteria=criteria)
