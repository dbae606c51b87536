"""Super point matching in one proposed submap (paper Sec. 3.4; docs/design.md stage 7).

The learned scores of the submap's attended tokens plus the neighbour similarity, a slack row and
column, Sinkhorn in log space, the top-k map partners of every query super point above the
threshold, the cap by score and structured matching with tau = ``super_compatibility``.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.config import MatchingConfig
from uppnet_runtime.correspondences import topk_candidates
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.matches import (Matches, MatchingCriteria, cap_matches, probabilities,
                                    structured_matches)
from uppnet_runtime.prepared_cloud import PreparedCloud, gather_padded
from uppnet_runtime.sinkhorn import log_sinkhorn
from uppnet_runtime.submap_proposal import Proposal
from uppnet_runtime.timing import Stopwatch


def super_point_matches(log_assignment: np.ndarray, member_indices: np.ndarray,
                        map_super_points: np.ndarray, query_super_points: np.ndarray,
                        matching: MatchingConfig, use_structured: bool = True,
                        profile: Stopwatch | None = None,
                        criteria: MatchingCriteria = MatchingCriteria()) -> Matches:
    """Super point correspondences of one submap from its Sinkhorn output.

    log_assignment: (K+1, Q'+1) float log Sinkhorn output, rows = the submap's member slots.
    member_indices: (K,) int64 map super point index of each row (padding >= M is ignored; those
        rows must be -inf in ``log_assignment``).
    map_super_points: (M, 3); query_super_points: (Q', 3).
    profile: receives "super_matching.topk", ".cap" and ".structured" seconds (None: not kept).
    criteria: ``candidate_limit(level="super")`` (before structured matching), ``super_cap`` (applied last) and
        ``structured_mode`` (``MatchingCriteria``).
    Returns Matches with map_index into the map super points, query_index into the query's.
    """
    profile = Stopwatch() if profile is None else profile
    with profile.stage("super_matching.topk"):
        scores_kq = probabilities(log_assignment)                      # (K, Q')
    if scores_kq.shape != (member_indices.shape[0], query_super_points.shape[0]):
        raise UppnetError(f"super point matching: log assignment {np.shape(log_assignment)} does not "
                          f"fit {member_indices.shape[0]} members and {query_super_points.shape[0]} "
                          "query super points")
    with profile.stage("super_matching.topk"):
        query_rows, member_cols, scores = topk_candidates(scores_kq.T, matching.super_topk,
                                                          matching.super_threshold)
        matches = Matches(member_indices[member_cols], query_rows, scores.astype(np.float64))
    with profile.stage("super_matching.cap"):
        matches = cap_matches(matches, criteria.candidate_limit(matching.max_correspondences,
                                                                   level="super"))
    if use_structured:
        with profile.stage("super_matching.structured"):
            matches = structured_matches(matches, map_super_points, query_super_points,
                                         matching.super_compatibility,
                                         mode=criteria.structured_mode,
                                         compatibility=criteria.compatibility)
    with profile.stage("super_matching.cap"):
        return cap_matches(matches, criteria.super_cap)


def match_super_points(blocks: LearnedBlocks, map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                       proposal: Proposal, submap: int, matching: MatchingConfig,
                       use_structured: bool = True, profile: Stopwatch | None = None,
                       criteria: MatchingCriteria = MatchingCriteria()) -> Matches:
    """The super point matches of submap ``submap`` of ``proposal`` (indices into the map's and
    the query's super points). profile: receives the "super_matching.*" sub-stage seconds
    ("scores": the learned block, "sinkhorn", then ``super_point_matches``'s). criteria: the
    Sinkhorn settings and the cap (``MatchingCriteria``)."""
    profile = Stopwatch() if profile is None else profile
    members = proposal.submaps.members[submap]
    with profile.stage("super_matching.scores"):
        scores = blocks.super_matching(
            proposal.submap_tokens[submap][None], proposal.query_tokens[submap][None],
            gather_padded(map_cloud.computed.neighbor_features, members)[None],
            query_cloud.computed.neighbor_features[None])
    with profile.stage("super_matching.sinkhorn"):
        log_assignment = log_sinkhorn(np.asarray(scores), float(blocks.super_slack),
                                      matching.sinkhorn_iters,
                                      row_mask=proposal.submaps.mask[submap][None],
                                      criteria=criteria.sinkhorn)[0]
    return super_point_matches(log_assignment, members, map_cloud.super_points,
                               query_cloud.super_points, matching, use_structured=use_structured,
                               profile=profile, criteria=criteria)
