"""One pair matched from two prepared clouds: the paper's steps 4-10 (docs/design.md,
"Pipeline"), shared by the ONNX runtime and the torch reference, which differ only in the
``LearnedBlocks`` they pass:

    submap proposal        uppnet_runtime.submap_proposal
    super point matching   uppnet_runtime.super_point_matching
    point matching         uppnet_runtime.point_matching
    structured matching    uppnet_runtime.matches (inside both matching stages)
    pose                   uppnet_runtime.pose

``SubmapMatcher`` holds one query's tiling, attention and ranking and matches the submaps it is
asked for; the search (``uppnet_runtime.rounds``) asks for them round by round.
``register_sides`` is the fixed mode in one call.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.point_matching import match_points
from uppnet_runtime.pose import Candidate, choose_candidate, estimate_candidate, registration_decision
from uppnet_runtime.prepared_cloud import PreparedCloud
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.submap_proposal import (Proposal, SubmapAttention, rank_submaps,
                                            ranked_proposal, tile_for_query)
from uppnet_runtime.submaps import Submaps
from uppnet_runtime.super_point_matching import match_super_points
from uppnet_runtime.timing import Stopwatch


@dataclass(frozen=True, eq=False)
class PairRegistration:
    """The candidates of the submaps matched so far and their winner.

    chosen: the winning Candidate. candidates: every matched submap's Candidate, in proposal
    order. proposal: the tiling, attention outputs and ranking (``proposal.proposed``: the
    submaps tried, best first). meets_minimums / minimums_reason: whether the winner clears
    RANSAC's minimums (``PoseConfig.min_inliers`` / ``min_inlier_ratio``); the verified decision
    is the round's (``uppnet_runtime.rounds.SearchRound.registered``).
    """

    chosen: Candidate
    candidates: tuple[Candidate, ...]
    proposal: Proposal
    meets_minimums: bool
    minimums_reason: str

    @property
    def submaps(self) -> Submaps:
        return self.proposal.submaps

    @property
    def proposed(self) -> np.ndarray:
        return self.proposal.proposed

    def result(self, timings: dict[str, float],
               transformation: np.ndarray | None = None) -> RegistrationResult:
        """The RegistrationResult of the winner, decided by the minimums (transformation: the
        winner's unless given, (4, 4))."""
        chosen = self.chosen
        transformation = chosen.ransac.transformation if transformation is None else transformation
        return RegistrationResult(
            transformation=transformation, registered=self.meets_minimums,
            reason=self.minimums_reason, inlier_count=chosen.ransac.inlier_count,
            inlier_ratio=chosen.ransac.inlier_ratio, submap_index=chosen.submap_index,
            num_correspondences=int(chosen.src.shape[0]), timings=timings,
            correspondences=(chosen.src, chosen.dst))


def decided_pair(candidates: list[Candidate], proposal: Proposal, pose) -> PairRegistration:
    """The PairRegistration of ``candidates``: the winner and the minimums' decision on it."""
    chosen = candidates[choose_candidate(candidates)]
    meets, reason = registration_decision(chosen.ransac.inlier_count,
                                          chosen.ransac.inlier_ratio, pose)
    return PairRegistration(chosen=chosen, candidates=tuple(candidates), proposal=proposal,
                            meets_minimums=meets, minimums_reason=reason)


class SubmapMatcher:
    """One query's submap proposal and the matching of the submaps asked for.

    blocks: the learned blocks. map_cloud, query_cloud: PreparedClouds with features.
    submaps: the tiling. ranked: (S,) float, a ranking made outside the network (smaller first,
    e.g. the place ranking's negated scores): the learned proposal is then skipped and only the
    submaps matched are attended; None: the paper's cross-attention proposal over every submap.
    count: how many submaps the proposal keeps. stopwatch: receives "attention", "proposal",
    "super_matching", "point_matching", "ransac"; profile: their sub-stages
    ("super_matching.sinkhorn", "ransac.scoring", ...).
    """

    def __init__(self, blocks: LearnedBlocks, map_cloud: PreparedCloud,
                 query_cloud: PreparedCloud, config: ModelConfig, submaps: Submaps,
                 ranked: np.ndarray | None, count: int, policy: SearchPolicy,
                 criteria: MatchingCriteria = MatchingCriteria(),
                 stopwatch: Stopwatch | None = None, profile: Stopwatch | None = None):
        self.blocks, self.config, self.policy, self.criteria = blocks, config, policy, criteria
        self.map_cloud, self.query_cloud = map_cloud, query_cloud
        self.stopwatch = Stopwatch() if stopwatch is None else stopwatch
        self.profile = Stopwatch() if profile is None else profile
        self.learned_ranking = ranked is None
        with self.stopwatch.stage("attention"):
            self.attention = SubmapAttention(blocks, query_cloud.computed.super_features,
                                             map_cloud.computed.super_features, submaps)
            if self.learned_ranking:
                self.attention.attend(np.arange(submaps.num_submaps))
        with self.stopwatch.stage("proposal"):
            if self.learned_ranking:
                self.proposal = rank_submaps(blocks, submaps, self.attention.query_tokens,
                                             self.attention.submap_tokens, count)
            else:
                self.proposal = ranked_proposal(submaps, ranked, count)

    def proposal_until(self, end: int) -> Proposal:
        """The proposal cut to its ``end`` first submaps."""
        return replace(self.proposal, proposed=self.proposal.proposed[:end])

    def match(self, submaps: np.ndarray) -> list[Candidate]:
        """The Candidates (RANSAC on the structured point matches) of the ``submaps`` (indices)."""
        stopwatch, matching = self.stopwatch, self.config.matching
        structured = self.policy.use_structured
        if not self.learned_ranking:
            with stopwatch.stage("attention"):
                self.attention.attend(submaps)
            self.proposal = replace(self.proposal, query_tokens=self.attention.query_tokens,
                                    submap_tokens=self.attention.submap_tokens)
        candidates = []
        for submap in np.asarray(submaps, dtype=np.int64).reshape(-1):
            with stopwatch.stage("super_matching"):
                supers = match_super_points(self.blocks, self.map_cloud, self.query_cloud,
                                            self.proposal, int(submap), matching, structured,
                                            profile=self.profile, criteria=self.criteria)
            with stopwatch.stage("point_matching"):
                points = match_points(self.blocks, self.map_cloud, self.query_cloud, supers,
                                      matching, structured, profile=self.profile,
                                      criteria=self.criteria)
            with stopwatch.stage("ransac"):
                candidates.append(estimate_candidate(
                    int(submap), points, self.map_cloud.points, self.query_cloud.points,
                    self.config.pose, seed=self.policy.seed, profile=self.profile))
        return candidates


def submap_matcher(blocks: LearnedBlocks, map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                   config: ModelConfig, policy: SearchPolicy, *, submaps: Submaps | None = None,
                   ranked: np.ndarray | None = None,
                   criteria: MatchingCriteria = MatchingCriteria(),
                   stopwatch: Stopwatch | None = None,
                   profile: Stopwatch | None = None) -> tuple[SubmapMatcher, list[int]]:
    """The SubmapMatcher of a query (tiled at its extent unless ``submaps`` is given; stage
    "submaps") and the policy's round ends over it."""
    stopwatch = Stopwatch() if stopwatch is None else stopwatch
    with stopwatch.stage("submaps"):
        if submaps is None:
            submaps = tile_for_query(map_cloud, query_cloud, config.matching, policy.use_submaps)
        ends = policy.round_ends(submaps.num_submaps, config.matching)
    matcher = SubmapMatcher(blocks, map_cloud, query_cloud, config, submaps, ranked, ends[-1],
                            policy, criteria, stopwatch, profile)
    return matcher, ends


def register_sides(blocks: LearnedBlocks, map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                   config: ModelConfig, policy: SearchPolicy = SearchPolicy(topk=None), *,
                   submaps: Submaps | None = None, ranked: np.ndarray | None = None,
                   criteria: MatchingCriteria = MatchingCriteria(),
                   stopwatch: Stopwatch | None = None,
                   profile: Stopwatch | None = None) -> PairRegistration:
    """Match two prepared clouds (features computed) in one round: the ``policy.topk`` best
    submaps (None: the model's ``submap_topk``), or the whole map without submaps; no
    verification. Returns the PairRegistration (the winner's transformation maps query ->
    map)."""
    if policy.adaptive:
        policy = policy.replace(topk=config.matching.submap_topk)
    matcher, ends = submap_matcher(blocks, map_cloud, query_cloud, config, policy,
                                   submaps=submaps, ranked=ranked, criteria=criteria,
                                   stopwatch=stopwatch, profile=profile)
    candidates = matcher.match(matcher.proposal.proposed[:ends[-1]])
    return decided_pair(candidates, matcher.proposal_until(ends[-1]), config.pose)
