"""One pair registered from two prepared clouds: the paper's steps in order (docs/design.md, "Pipeline stages", steps 4-10), shared by the ONNX runtime (``uppnet_runtime.pipeline``) and the torch reference
(``uppnet.pipeline``), which differ only in the ``LearnedBlocks`` they pass:

    submap proposal        uppnet_runtime.submap_proposal
    super point matching   uppnet_runtime.super_point_matching
    point matching         uppnet_runtime.point_matching
    structured matching    uppnet_runtime.matches (inside both matching stages)
    pose and decision      uppnet_runtime.pose
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.point_matching import match_points
from uppnet_runtime.pose import Candidate, choose_candidate, estimate_candidate, registration_decision
from uppnet_runtime.prepared_cloud import PreparedCloud
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.submap_proposal import (Proposal, SearchCriteria, SubmapAttention,
                                            proposal_count, rank_submaps, ranked_proposal,
                                            tile_for_query)
from uppnet_runtime.submaps import Submaps
from uppnet_runtime.super_point_matching import match_super_points
from uppnet_runtime.timing import Stopwatch


@dataclass(frozen=True, eq=False)
class PairRegistration:
    """``register_sides``'s answer.

    chosen: the winning Candidate. candidates: every proposed submap's Candidate, in proposal
    order. proposal: the tiling, attention outputs and ranking (``proposal.proposed``: the
    submaps tried, best first). registered / reason: the decision on the winner.
    """

    chosen: Candidate
    candidates: tuple[Candidate, ...]
    proposal: Proposal
    registered: bool
    reason: str

    @property
    def submaps(self):
        return self.proposal.submaps

    @property
    def proposed(self) -> np.ndarray:
        return self.proposal.proposed

    def result(self, timings: dict[str, float],
               transformation: np.ndarray | None = None) -> RegistrationResult:
        """The RegistrationResult (transformation: the winner's unless given, (4, 4))."""
        chosen = self.chosen
        transformation = chosen.ransac.transformation if transformation is None else transformation
        return RegistrationResult(
            transformation=transformation, registered=self.registered, reason=self.reason,
            inlier_count=chosen.ransac.inlier_count, inlier_ratio=chosen.ransac.inlier_ratio,
            submap_index=chosen.submap_index, num_correspondences=int(chosen.src.shape[0]),
            timings=timings, correspondences=(chosen.src, chosen.dst))


def register_sides(blocks: LearnedBlocks, map_cloud: PreparedCloud, query_cloud: PreparedCloud,
                   config: ModelConfig, *, seed: int = 0, topk: int | None = None,
                   use_submaps: bool = True, use_structured: bool = True,
                   stopwatch: Stopwatch | None = None, caller: str = "register",
                   profile: Stopwatch | None = None,
                   criteria: MatchingCriteria = MatchingCriteria(),
                   search: SearchCriteria | None = None,
                   settled: Callable[[PairRegistration], bool] | None = None,
                   submaps: Submaps | None = None,
                   ranked: np.ndarray | None = None) -> PairRegistration:
    """Register two prepared clouds whose features are computed.

    Args:
        blocks: the learned blocks. map_cloud, query_cloud: PreparedClouds with features.
        config: the model config. seed: RANSAC seed. topk: submaps to try (None: the config's).
        use_submaps: False = the whole map is one submap (the ablation without proposal).
        use_structured: False = no structured matching (the ablation).
        stopwatch: receives the stages "submaps", "attention", "proposal", "super_matching",
            "point_matching", "ransac" (None: not timed). caller: name in error messages.
        profile: receives the sub-stages of the last three ("super_matching.sinkhorn",
            "point_matching.structured", "ransac.scoring", ...; benchmarks/bench_runtime.py
            prints them); None: not kept. criteria: the matching stages' runtime settings.
        search, settled: the adaptive search (used when both are given, ``topk`` is None and
            submaps are on): the ranked submaps are tried in ``search.rounds``; after each round
            ``settled(pair so far)`` says whether the answer stands (the caller's verification)
            and the search stops there. Otherwise the fixed mode tries the first ``topk``.
        submaps: the tiling (None: ``tile_for_query``). ranked: (S,) float, a ranking of the
            submaps made outside the network (smaller first, e.g. the place ranking's negated
            scores): the learned proposal is then skipped and each round attends only the
            submaps it tries (None: the paper's cross-attention proposal over every submap).

    Returns:
        PairRegistration (the winner's transformation maps query -> map) of every submap tried.

    Raises:
        UppnetError: topk < 1 (before any work is done).
    """
    stopwatch = Stopwatch() if stopwatch is None else stopwatch
    profile = Stopwatch() if profile is None else profile
    matching, pose = config.matching, config.pose
    adaptive = search is not None and settled is not None and topk is None and use_submaps
    with stopwatch.stage("submaps"):
        if submaps is None:
            submaps = tile_for_query(map_cloud, query_cloud, matching, use_submaps)
        count = proposal_count(submaps.num_submaps, matching, topk, use_submaps, caller)
        rounds = search.rounds(submaps.num_submaps, count) if adaptive else [count]
    with stopwatch.stage("attention"):
        attention = SubmapAttention(blocks, query_cloud.computed.super_features,
                                    map_cloud.computed.super_features, submaps)
        if ranked is None:
            attention.attend(np.arange(submaps.num_submaps))
    with stopwatch.stage("proposal"):
        if ranked is None:
            proposal = rank_submaps(blocks, submaps, attention.query_tokens,
                                    attention.submap_tokens, rounds[-1])
        else:
            proposal = ranked_proposal(submaps, ranked, rounds[-1])

    candidates: list[Candidate] = []
    for end in rounds:
        if ranked is not None:
            with stopwatch.stage("attention"):
                attention.attend(proposal.proposed[len(candidates):end])
            proposal = replace(proposal, query_tokens=attention.query_tokens,
                               submap_tokens=attention.submap_tokens)
        for submap in proposal.proposed[len(candidates):end]:
            with stopwatch.stage("super_matching"):
                supers = match_super_points(blocks, map_cloud, query_cloud, proposal, int(submap),
                                            matching, use_structured, profile=profile,
                                            criteria=criteria)
            with stopwatch.stage("point_matching"):
                points = match_points(blocks, map_cloud, query_cloud, supers, matching,
                                      use_structured, profile=profile, criteria=criteria)
            with stopwatch.stage("ransac"):
                candidates.append(estimate_candidate(int(submap), points, map_cloud.points,
                                                     query_cloud.points, pose, seed=seed,
                                                     profile=profile))
        pair = _decided(candidates, replace(proposal, proposed=proposal.proposed[:end]), pose)
        if adaptive and settled(pair) and search.stop_when_registered:
            break
    return pair


def _decided(candidates: list[Candidate], proposal: Proposal, pose) -> PairRegistration:
    """The PairRegistration of the candidates so far: the winner and the minimum-based decision."""
    chosen = candidates[choose_candidate(candidates)]
    registered, reason = registration_decision(chosen.ransac.inlier_count,
                                               chosen.ransac.inlier_ratio, pose)
    return PairRegistration(chosen=chosen, candidates=tuple(candidates), proposal=proposal,
                            registered=registered, reason=reason)
