"""The rounds of the search: each round matches, poses, verifies and decides (docs/architecture.md,
step 4), whatever kind it is.

* a learned round (``learned_rounds``) matches the next ranked submaps and takes the winner's
  RANSAC pose among every submap matched so far;
* a place round (``place_rounds``, run only when the search's policy says so) takes an aligned
  place's pose (``uppnet_runtime.place_pose``): it re-matches the submaps under that pose with
  the query turned to the place's yaw, refines the place's own pose and each turned match's
  pose, and keeps the one that the most learned correspondences support.

Both end in ``decide_round``: the pose refined by the ICP (``Refiner``, once per pose), its
evidence verified against the map (``uppnet_runtime.verification``), one ``SearchRound``.
Rounds are generators, so the search (``uppnet_runtime.search.run_search``) computes only the
rounds it reaches.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterator

import numpy as np

from uppnet_runtime.beside import BesideRunner
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.local_frame import LocalFrame, between_frames
from uppnet_runtime.map_cache import MapCache
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.place_pose import (place_pose, place_submap_ranks, supported_candidate,
                                       turned_candidate)
from uppnet_runtime.query import PreparedQuery
from uppnet_runtime.refine import IcpCriteria, IcpReport, map_normals, refine_point_to_plane
from uppnet_runtime.registration import PairRegistration, SubmapMatcher, decided_pair, register_sides
from uppnet_runtime.ranking import QueryPlaces
from uppnet_runtime.place_ranking import AlignedPlaces
from uppnet_runtime.places import PlaceConfig, QueryPlace
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.se3 import make_transform, rotation_about_z
from uppnet_runtime.timing import Stopwatch
from uppnet_runtime.verification import Calibration, verify_pair

__all__ = ["LearnedRounds", "Refiner", "RoundInputs", "SearchRound", "decide_round", "place_rounds"]


@dataclass(frozen=True, eq=False)
class SearchRound:
    """One decided round of the search.

    tried: learned submaps matched so far. transformation: (4, 4) float64 query -> map in the
    caller's frames (refined when the ICP ran); local_transformation: the same in the local
    frames; coarse_transformation: before the ICP, caller's frames. registered / confidence /
    reason / evidence: the verified decision, as in RegistrationResult. refinement: the ICP's
    numbers (None: not run). source: "matching" (a learned round) or "places" (a place round).
    pair: the PairRegistration whose ``chosen`` candidate the round answers with.
    """

    tried: int
    transformation: np.ndarray
    registered: bool
    confidence: float | None
    reason: str
    evidence: dict
    pair: PairRegistration
    refinement: IcpReport | None = None
    coarse_transformation: np.ndarray | None = None
    local_transformation: np.ndarray | None = None
    source: str = "matching"


class Refiner:
    """The final point-to-plane ICP of a query against the map, each coarse pose refined once
    (a later round whose winner is an earlier round's keeps its refinement, and its twin's)."""

    def __init__(self, map_cache: MapCache, query_points: np.ndarray, config: ModelConfig,
                 icp: IcpCriteria):
        self.map_cache, self.query_points, self.config, self.icp = (map_cache, query_points,
                                                                    config, icp)
        self._done: dict[int, IcpReport] = {}
        self._twins: dict[tuple[bytes, int], IcpReport] = {}

    def refine(self, coarse: np.ndarray, icp: IcpCriteria | None = None) -> IcpReport:
        """The ICP from ``coarse`` (4, 4) (``icp``: other settings, e.g. a wider reach)."""
        map_cloud, map_cache = self.map_cache.cloud, self.map_cache
        normals = map_cache.normals if map_cache.normals.shape[0] == map_cloud.points.shape[0] \
            else map_normals(map_cloud.points, self.config, self.icp)
        return refine_point_to_plane(self.query_points, map_cloud.points, normals, coarse,
                                     self.config, self.icp if icp is None else icp,
                                     map_cache.verifier.tree)

    def refine_twin(self, transformation: np.ndarray, stride: int = 1) -> IcpReport:
        """The ICP from the 180-degree twin of ``transformation`` (4, 4, local frames): the
        query turned by 180 degrees about the vertical axis through its centre first; its
        iterations align every ``stride``-th query point (``IcpCriteria.source_stride``)."""
        transformation = np.asarray(transformation, dtype=np.float64)
        key = (transformation.tobytes(), int(stride))
        if key not in self._twins:
            centre = self.query_points.mean(axis=0)
            half_turn = rotation_about_z(np.pi)
            twin = make_transform(half_turn, centre - half_turn @ centre)
            self._twins[key] = self.refine(transformation @ twin,
                                           replace(self.icp, source_stride=stride))
        return self._twins[key]

    def refine_winner(self, pair: PairRegistration) -> IcpReport:
        """The ICP of the winner's RANSAC pose, computed once per winning submap."""
        chosen = pair.chosen
        if chosen.submap_index not in self._done:
            self._done[chosen.submap_index] = self.refine(
                np.asarray(chosen.ransac.transformation, dtype=np.float64))
        return self._done[chosen.submap_index]


@dataclass(frozen=True, eq=False)
class RoundInputs:
    """What every round of one query reads.

    blocks, config: the learned blocks and the model config. criteria: the matching stages'
    runtime settings. map_cache: the map side (local map of an index included). query: the
    PreparedQuery (features computed). frames: (map frame, query frame). refiner: the ICP (None:
    refinement off). calibration / min_confidence: the decision. places: the query's place
    match, whose score of each pose is evidence (None: not measured). policy: the search's.
    stopwatch: receives "refine" and "verify".
    threads: workers of the place round's turned query. twin_margin: the fitness a registered
    pose must beat its 180-degree twin by (``VerificationSettings.twin_margin``; None: off);
    twin_stride: the query points the twin's ICP iterates on (``VerificationSettings``).
    extent: the scan's extent, for the evidence (``Evidence.extent``).
    beside: runs the twin's ICP beside the verification (``uppnet_runtime.beside``; None: after
    it, on the calling thread).
    """

    blocks: LearnedBlocks
    config: ModelConfig
    criteria: MatchingCriteria
    map_cache: MapCache
    query: PreparedQuery
    frames: tuple[LocalFrame, LocalFrame]
    refiner: Refiner | None
    calibration: Calibration | None
    min_confidence: float | None
    places: QueryPlaces | None
    policy: SearchPolicy
    stopwatch: Stopwatch
    threads: int = 1
    twin_margin: float | None = None
    twin_stride: int = 1
    extent: float | None = None
    beside: BesideRunner | None = None


def decide_round(inputs: RoundInputs, pair: PairRegistration, coarse: np.ndarray,
                 report: IcpReport | None, tried: int, source: str = "matching",
                 reason_suffix: str = "") -> SearchRound:
    """Verify the pose of ``pair``'s chosen candidate (``report``'s refined pose when the ICP
    ran, else ``coarse``; (4, 4) local frames) and decide: one SearchRound (``tried``: the
    learned submaps matched so far)."""
    transformation = coarse if report is None else report.transformation
    twin = None
    if report is not None and inputs.twin_margin is not None and inputs.beside is not None \
            and inputs.beside.overlaps:   # else only once the pose is registered
        twin = inputs.beside.submit(_twin_report, inputs, report)
    with inputs.stopwatch.stage("verify"):
        registered, confidence, reason, evidence = verify_pair(
            inputs.map_cache.verifier, inputs.query.points, pair, transformation,
            inputs.calibration, inputs.config.pose, inputs.min_confidence, inputs.query.rays,
            inputs.places, inputs.extent)
    twin = None if twin is None else twin.result()
    if registered and report is not None and inputs.twin_margin is not None:
        registered, reason = _beats_twin(inputs, report, evidence, reason, twin)
    return SearchRound(tried=tried,
                       transformation=between_frames(transformation, *inputs.frames),
                       registered=registered, confidence=confidence,
                       reason=reason + reason_suffix, evidence=evidence, pair=pair,
                       refinement=report,
                       coarse_transformation=between_frames(coarse, *inputs.frames),
                       local_transformation=transformation, source=source)


def _twin_report(inputs: RoundInputs, report: IcpReport) -> IcpReport:
    """The ICP of ``report``'s 180-degree twin (stage "refine")."""
    with inputs.stopwatch.stage("refine"):
        return inputs.refiner.refine_twin(report.transformation, inputs.twin_stride)


def _beats_twin(inputs: RoundInputs, report: IcpReport, evidence: dict,
                reason: str, twin: IcpReport | None = None) -> tuple[bool, str]:
    """(registered, reason) once the refined pose has met its 180-degree twin (``twin``: its
    ICP when already run, else run here): it stays registered when it fits the map better by
    ``inputs.twin_margin``; the twin's fitness goes into the winner's evidence."""
    if twin is None:
        twin = _twin_report(inputs, report)
    evidence["winner"]["twin_fitness"] = float(twin.fitness_after)
    lead = float(report.fitness_after) - float(twin.fitness_after)
    if lead >= inputs.twin_margin:
        return True, reason
    return False, (f"not registered: its 180-degree twin fits as well (fitness "
                   f"{report.fitness_after:.3f} vs {twin.fitness_after:.3f}, lead {lead:.3f} < "
                   f"twin_margin {inputs.twin_margin})")


class LearnedRounds:
    """The learned rounds, iterated lazily: round i matches the ranked submaps up to
    ``ends[i]`` and answers with the winner among every submap matched so far, refined (when the
    winner has at least 3 inliers) and verified. ``last_pair``: the pair of the last round
    made (the learned correspondences a place round's pose may explain)."""

    def __init__(self, inputs: RoundInputs, matcher: SubmapMatcher, ends: list[int]):
        self.inputs, self.matcher, self.ends = inputs, matcher, ends
        self.last_pair: PairRegistration | None = None

    def __iter__(self) -> Iterator[SearchRound]:
        inputs, matcher = self.inputs, self.matcher
        candidates = []
        for end in self.ends:
            candidates += matcher.match(matcher.proposal.proposed[len(candidates):end])
            pair = decided_pair(candidates, matcher.proposal_until(end), inputs.config.pose)
            self.last_pair = pair
            coarse = np.asarray(pair.chosen.ransac.transformation, dtype=np.float64)
            report = None
            if inputs.refiner is not None and pair.chosen.ransac.inlier_count >= 3:
                with inputs.stopwatch.stage("refine"):
                    report = inputs.refiner.refine_winner(pair)
            yield decide_round(inputs, pair, coarse, report, tried=len(candidates))


def place_rounds(inputs: RoundInputs, learned: LearnedRounds,
                 places: QueryPlaces) -> Iterator[SearchRound]:
    """The place rounds, one per aligned place (best first, ``places.config.pose_hypotheses``
    at most), after the learned rounds (whose last pair holds the learned correspondences)."""
    pair = learned.last_pair
    if pair is None:
        return
    with inputs.stopwatch.stage("places"):
        aligned = places.aligned_places()
    for rank in range(min(places.config.pose_hypotheses, aligned.scores.size)):
        yield _place_round(inputs, pair, aligned, rank, places.query, places.config)


def _turned_candidates(inputs: RoundInputs, pair: PairRegistration,
                       aligned: AlignedPlaces, rank: int, query_place: QueryPlace,
                       config: PlaceConfig) -> list:
    """The candidates of the ``config.pose_submaps`` submaps under the aligned place ``rank``'s
    pose, matched with the query turned to the place's yaw (moved back to the query's frame)."""
    if not config.pose_submaps:
        return []
    turn = make_transform(rotation_about_z(float(aligned.yaws[rank])), np.zeros(3))
    with inputs.stopwatch.stage("backbone"):
        turned = inputs.query.turned(turn, inputs.config, inputs.blocks.backbone, inputs.threads)
    ranks = place_submap_ranks(aligned, rank, query_place, pair.submaps,
                               inputs.map_cache.cloud.super_points, config)
    # the re-match is the fixed mode with structured matching, whatever the learned rounds used
    policy = inputs.policy.replace(topk=min(config.pose_submaps, pair.submaps.num_submaps),
                                    use_structured=True)
    rematched = register_sides(inputs.blocks, inputs.map_cache.cloud, turned, inputs.config,
                               policy, submaps=pair.submaps, ranked=ranks,
                               criteria=inputs.criteria, stopwatch=inputs.stopwatch)
    return [turned_candidate(c, turn) for c in rematched.candidates]


def _place_round(inputs: RoundInputs, pair: PairRegistration,
                 aligned: AlignedPlaces, rank: int, query_place: QueryPlace,
                 config: PlaceConfig) -> SearchRound:
    """The aligned place ``rank`` as a round: the hypotheses (the place's own pose through a
    wide ICP then the final one; each turned match's RANSAC pose through the final ICP), the
    one the most learned correspondences support, verified."""
    turned = _turned_candidates(inputs, pair, aligned, rank, query_place, config)
    candidates = list(pair.candidates) + turned
    refiner = inputs.refiner
    with inputs.stopwatch.stage("refine"):
        coarse = place_pose(aligned, rank, query_place, inputs.map_cache.cloud.points,
                            inputs.query.points, config.pose_height_radius)
        wide = refiner.refine(coarse, replace(refiner.icp, distance_voxels=config.pose_reach_voxels))
        hypotheses = [(coarse, refiner.refine(wide.transformation))]
        for candidate in turned:
            if candidate.ransac.inlier_count >= 3:
                start = np.asarray(candidate.ransac.transformation, dtype=np.float64)
                hypotheses.append((start, refiner.refine(start)))
    threshold = inputs.config.pose.ransac_threshold
    supported = [supported_candidate(candidates, report.transformation, threshold)
                 for _, report in hypotheses]
    best = max(range(len(hypotheses)), key=lambda i: (supported[i].ransac.inlier_count, -i))
    (coarse, report), chosen = hypotheses[best], supported[best]
    place_pair = replace(pair, chosen=chosen, candidates=tuple(candidates) + (chosen,))
    return decide_round(inputs, place_pair, coarse, report, tried=len(pair.candidates),
                        source="places",
                        reason_suffix=f"; pose from the top-down place match (rank {rank + 1})")
