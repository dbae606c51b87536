"""NumPy post-processing shared by the torch reference pipeline and the ONNX pipeline.

From Sinkhorn outputs to correspondences, structured matching, RANSAC per proposed submap, the
choice among the candidates and the "not registered" decision (DESIGN steps 7-10):

* candidates are extracted per *query* element: every query super point (query point of a patch)
  keeps its top-k map partners by Sinkhorn probability (the paper's KNN search), then entries with
  probability <= threshold are dropped; the k's and thresholds come from ModelConfig;
* at most ``config.max_correspondences`` candidates (highest probability first) go on;
* structured matching (``uppnet_runtime.correspondences.structured_filter``, coherence mode) with
  tau = ``super_compatibility`` (super points) or ``point_compatibility`` (points);
* RANSAC (``uppnet_runtime.ransac.ransac_rigid``) maps query points onto map points; the
  candidate with the highest inlier ratio wins (ties: more inliers, then the earlier submap);
* a pair is registered when the winner has at least ``min_inliers`` inliers and an inlier ratio
  of at least ``min_inlier_ratio``; otherwise the result says why it is not.

``register_sides`` is the orchestration both pipelines share (DESIGN steps 4-10): submap tiling,
attention over every submap (one call per submap on its real members), proposal, and per proposed submap super point matching,
point matching and RANSAC, then the winner and the decision. The learned blocks come in through
a ``LearnedSteps`` object: the torch reference (``uppnet.pipeline``) passes torch-backed methods,
the runtime (``uppnet_runtime.pipeline``) onnxruntime-backed ones; everything else is this
module's NumPy code, so the two pipelines differ only in who evaluates the learned blocks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.correspondences import structured_filter, topk_candidates
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.ransac import RansacCriteria, RansacResult, ransac_rigid
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.sinkhorn import log_sinkhorn
from uppnet_runtime.submaps import Submaps, tile_submaps, whole_map_submap


@dataclass(frozen=True, eq=False)
class Matches:
    """Correspondences as index pairs.

    Attributes:
        map_index: (K,) int64 map indices. query_index: (K,) int64 query indices.
        scores: (K,) float64 Sinkhorn probabilities.
    """

    map_index: np.ndarray
    query_index: np.ndarray
    scores: np.ndarray

    @property
    def count(self) -> int:
        return int(self.map_index.shape[0])

    def subset(self, keep: np.ndarray) -> "Matches":
        return Matches(self.map_index[keep], self.query_index[keep], self.scores[keep])


@dataclass(frozen=True, eq=False)
class Candidate:
    """One proposed submap's registration hypothesis.

    Attributes:
        submap_index: the submap (index into the tiling).
        ransac: the RANSAC result (transformation maps query -> map).
        src: (K, 3) float64 query points of the final correspondences.
        dst: (K, 3) float64 map points.
    """

    submap_index: int
    ransac: RansacResult
    src: np.ndarray
    dst: np.ndarray


def _empty_matches() -> Matches:
    return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))


def _probabilities(log_assignment: np.ndarray) -> np.ndarray:
    """Inner block probabilities of (..., M+1, N+1) log assignments; -inf stays -inf (excluded)."""
    inner = np.asarray(log_assignment, dtype=np.float64)[..., :-1, :-1]
    with np.errstate(over="ignore"):
        return np.where(np.isfinite(inner), np.exp(inner), -np.inf)


def cap_matches(matches: Matches, limit: int) -> Matches:
    """The ``limit`` highest-scoring matches (ties: earlier first), in their original order."""
    if matches.count <= limit:
        return matches
    order = np.argsort(-matches.scores, kind="stable")[:limit]
    return matches.subset(np.sort(order))


def structured_matches(matches: Matches, map_points: np.ndarray, query_points: np.ndarray,
                       tau: float) -> Matches:
    """Keep the matches that pass structured matching (coherence); fewer than 3 stay as they are."""
    if matches.count < 3:
        return matches
    keep = structured_filter(query_points[matches.query_index], map_points[matches.map_index], tau,
                             mode="coherence")
    return matches.subset(keep)


def super_point_matches(log_assignment: np.ndarray, member_indices: np.ndarray,
                        map_super_points: np.ndarray, query_super_points: np.ndarray,
                        config: ModelConfig, use_structured: bool = True) -> Matches:
    """Super point correspondences of one submap.

    log_assignment: (K+1, Q'+1) float log Sinkhorn output, rows = the submap's member slots.
    member_indices: (K,) int64 map super point index of each row (padding >= M is ignored; those
        rows must be -inf in ``log_assignment``).
    map_super_points: (M, 3); query_super_points: (Q', 3).
    Returns Matches with map_index into the map super points, query_index into the query's.
    """
    probabilities = _probabilities(log_assignment)                     # (K, Q')
    if probabilities.shape != (member_indices.shape[0], query_super_points.shape[0]):
        raise UppnetError(f"super point matching: log assignment {np.shape(log_assignment)} does not "
                          f"fit {member_indices.shape[0]} members and {query_super_points.shape[0]} "
                          "query super points")
    query_rows, member_cols, scores = topk_candidates(probabilities.T, config.super_topk,
                                                      config.super_threshold)
    matches = Matches(member_indices[member_cols], query_rows, scores.astype(np.float64))
    matches = cap_matches(matches, config.max_correspondences)
    if use_structured:
        matches = structured_matches(matches, map_super_points, query_super_points,
                                     config.super_compatibility)
    return matches


def point_matches(log_assignments: np.ndarray, map_patches: np.ndarray, query_patches: np.ndarray,
                  map_points: np.ndarray, query_points: np.ndarray, config: ModelConfig,
                  use_structured: bool = True) -> Matches:
    """Point correspondences from the patch pairs of a submap's super point correspondences.

    log_assignments: (B, P+1, P'+1) log Sinkhorn outputs of the patch pairs.
    map_patches: (B, P) int64 level-0 map point indices (padding N); query_patches: (B, P') int64
        (padding Q). map_points (N, 3), query_points (Q, 3): level-0 points.
    Returns Matches (map_index into map_points, query_index into query_points), duplicates
    merged (highest probability kept), capped and structured-filtered over the whole submap.
    """
    num_pairs = log_assignments.shape[0]
    if num_pairs == 0:
        return _empty_matches()
    probabilities = _probabilities(log_assignments)                    # (B, P, P')
    patch, query_patch = probabilities.shape[1], probabilities.shape[2]
    by_query = probabilities.transpose(0, 2, 1).reshape(num_pairs * query_patch, patch)
    rows, cols, scores = topk_candidates(by_query, config.point_topk, config.point_threshold)
    pair = rows // query_patch
    map_index = map_patches[pair, cols]
    query_index = query_patches[pair, rows - pair * query_patch]
    real = (map_index < map_points.shape[0]) & (query_index < query_points.shape[0])
    map_index, query_index, scores = map_index[real], query_index[real], scores[real]
    if map_index.size == 0:
        return _empty_matches()
    # merge duplicates: keep the highest probability of each (map, query) pair
    order = np.lexsort((-scores, query_index, map_index))
    map_index, query_index, scores = map_index[order], query_index[order], scores[order]
    first = np.ones(map_index.size, dtype=bool)
    first[1:] = (map_index[1:] != map_index[:-1]) | (query_index[1:] != query_index[:-1])
    matches = Matches(map_index[first].astype(np.int64), query_index[first].astype(np.int64),
                      scores[first].astype(np.float64))
    matches = cap_matches(matches, config.max_correspondences)
    if use_structured:
        matches = structured_matches(matches, map_points, query_points, config.point_compatibility)
    return matches


def ransac_criteria(config: ModelConfig, seed: int = 0) -> RansacCriteria:
    """RansacCriteria from the config's pose fields."""
    return RansacCriteria(threshold=config.ransac_threshold, max_iterations=config.ransac_max_iterations,
                          confidence=config.ransac_confidence, seed=seed)


def estimate_candidate(submap_index: int, matches: Matches, map_points: np.ndarray,
                       query_points: np.ndarray, config: ModelConfig, seed: int = 0) -> Candidate:
    """RANSAC on one submap's point matches (query -> map)."""
    src = np.asarray(query_points, dtype=np.float64)[matches.query_index]
    dst = np.asarray(map_points, dtype=np.float64)[matches.map_index]
    return Candidate(submap_index, ransac_rigid(src, dst, ransac_criteria(config, seed)), src, dst)


def choose_candidate(candidates: list[Candidate]) -> int:
    """Index of the winning candidate: highest inlier ratio, then most inliers, then the first;
    -1 for an empty list."""
    best, best_key = -1, None
    for index, candidate in enumerate(candidates):
        key = (candidate.ransac.inlier_ratio, candidate.ransac.inlier_count)
        if best_key is None or key > best_key:
            best, best_key = index, key
    return best


def registration_decision(inlier_count: int, inlier_ratio: float, config: ModelConfig) -> tuple[bool, str]:
    """(registered, reason) from the winner's RANSAC evidence and the config's minimums."""
    if inlier_count < config.min_inliers:
        return False, f"not registered: {inlier_count} RANSAC inliers < min_inliers {config.min_inliers}"
    if inlier_ratio < config.min_inlier_ratio:
        return False, (f"not registered: inlier ratio {inlier_ratio:.3f} < min_inlier_ratio "
                       f"{config.min_inlier_ratio}")
    return True, f"registered: {inlier_count} inliers, inlier ratio {inlier_ratio:.3f}"


# --- the shared orchestration -------------------------------------------------------------------
def gather_padded(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (N, C) at ``indices`` (any shape, padded with N) -> indices.shape + (C,);
    the padding index reads a zero row."""
    padded = np.concatenate([values, np.zeros((1,) + values.shape[1:], dtype=values.dtype)])
    return padded[indices]


def neighbor_features(point_features: np.ndarray, patches: np.ndarray,
                      patch_mask: np.ndarray) -> np.ndarray:
    """Max-pooled point features (N, c) over each patch (M, P) (mask (M, P) bool) -> (M, c)
    float32; a patch without points gives zeros (the NumPy twin of uppnet.matching's)."""
    features = gather_padded(point_features, patches)                          # (M, P, c)
    lowest = np.finfo(features.dtype).min
    masked = np.where(patch_mask[:, :, None], features, lowest)
    pooled = masked.max(axis=1) if masked.shape[1] else np.full(
        (masked.shape[0], masked.shape[2]), lowest, dtype=features.dtype)
    return np.where(patch_mask.any(axis=1, keepdims=True), pooled, 0.0).astype(np.float32)


@dataclass(frozen=True, eq=False)
class CloudSide:
    """One cloud's inputs to matching: its pyramid, grouping and backbone outputs.

    Attributes:
        pyramid: the cloud's Pyramid (level 0 = the voxel-subsampled points).
        patches: (M, P) int64 level-0 point indices of each super point's group, padded with N_0.
        patch_mask: (M, P) bool, True for real patch slots.
        point_features: (N_0, point_dim) float32. super_features: (M, super_dim) float32.
        neighbor_features: (M, point_dim) float32, point features max-pooled over each patch.
    """

    pyramid: Pyramid
    patches: np.ndarray
    patch_mask: np.ndarray
    point_features: np.ndarray
    super_features: np.ndarray
    neighbor_features: np.ndarray

    @property
    def points(self) -> np.ndarray:
        """(N_0, 3) float32 level-0 points."""
        return self.pyramid.points[0]

    @property
    def super_points(self) -> np.ndarray:
        """(M, 3) float32 super points."""
        return self.pyramid.super_points


class LearnedSteps(Protocol):
    """The learned blocks a pipeline evaluates, as plain NumPy in and out (float32).

    super_slack / point_slack: the learned slack scores of the two Sinkhorns.
    """

    super_slack: float
    point_slack: float

    def backbone(self, pyramid: Pyramid) -> tuple[np.ndarray, np.ndarray]:
        """Pyramid -> (point features (N_0, point_dim), super point features (M, super_dim))."""

    def attention(self, query_features: np.ndarray, submap_features: np.ndarray,
                  submap_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """query (Q', C), submaps (S, K, C), mask (S, K) bool -> (query tokens (S, Q', C),
        submap tokens (S, K, C))."""

    def proposal_distances(self, query_tokens: np.ndarray, submap_tokens: np.ndarray,
                           submap_mask: np.ndarray) -> np.ndarray:
        """Attention outputs and the submap mask -> descriptor distances (S,)."""

    def super_point_scores(self, map_tokens: np.ndarray, query_tokens: np.ndarray,
                           map_neighbor: np.ndarray, query_neighbor: np.ndarray) -> np.ndarray:
        """One submap: tokens (K, C), (Q', C), neighbour features (K, c), (Q', c) -> (1, K, Q')."""

    def point_scores(self, map_patch_features: np.ndarray,
                     query_patch_features: np.ndarray) -> np.ndarray:
        """Patch point features (B, P, c), (B, P', c), B >= 1 -> point scores (B, P, P')."""


def cloud_side(steps: LearnedSteps, pyramid: Pyramid, patches: np.ndarray,
               patch_mask: np.ndarray) -> CloudSide:
    """The CloudSide of a cloud: ``steps.backbone`` on its pyramid plus the neighbour features
    of its grouping (patches (M, P) int64, patch_mask (M, P) bool)."""
    point_features, super_features = steps.backbone(pyramid)
    point_features = np.asarray(point_features, dtype=np.float32)
    return CloudSide(pyramid=pyramid, patches=patches, patch_mask=patch_mask,
                     point_features=point_features,
                     super_features=np.asarray(super_features, dtype=np.float32),
                     neighbor_features=neighbor_features(point_features, patches, patch_mask))


class Stopwatch:
    """Stage timings: ``lap(name)`` stores the seconds since the previous lap (or the start)
    under ``name``; ``add(name, seconds)`` accumulates; ``timings`` is the dict."""

    def __init__(self) -> None:
        self.start = self.clock = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = now - self.clock
        self.clock = now

    def add(self, name: str, seconds: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + seconds

    def restart(self) -> None:
        """Start the next lap now (time since the last lap is not counted anywhere)."""
        self.clock = time.perf_counter()

    def finish(self) -> dict[str, float]:
        """Store "total" (seconds since the start) and return the timings."""
        self.timings["total"] = time.perf_counter() - self.start
        return self.timings


@dataclass(frozen=True, eq=False)
class PairRegistration:
    """``register_sides``'s answer.

    chosen: the winning Candidate. candidates: every proposed submap's Candidate, in proposal
    order. submaps: the tiling. proposed: (k,) int64 submap indices, best proposal first.
    registered / reason: the decision on the winner.
    """

    chosen: Candidate
    candidates: tuple[Candidate, ...]
    submaps: Submaps
    proposed: np.ndarray
    registered: bool
    reason: str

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


def proposal_count(num_submaps: int, config: ModelConfig, topk: int | None, use_submaps: bool,
                   caller: str) -> int:
    """How many proposed submaps to try: every one without proposal, else min(topk, S)."""
    if not use_submaps:
        return num_submaps
    count = min(int(config.submap_topk if topk is None else topk), num_submaps)
    if count < 1:
        raise UppnetError(f"{caller}: topk must be >= 1, got {topk}")
    return count


def attention_per_submap(steps: LearnedSteps, query_features: np.ndarray,
                         map_super_features: np.ndarray,
                         submaps: Submaps) -> tuple[np.ndarray, np.ndarray]:
    """The attention of the query with every submap, one submap per call on its real members.

    query_features (Q', C), map_super_features (M, C) float32, submaps: the tiling.
    Returns (query tokens (S, Q', C), submap tokens (S, Kmax, C)) float32, zeros at padded
    member slots. A submap's real tokens do not depend on padding (padded keys get zero
    attention weight), so this gives the batched call's values without its S x Kmax^2 cost
    (the example pair: 6 submaps of 585-1192 members, 1.1 s batched, 0.54 s one by one, outputs
    bit-identical, onnxruntime, 1 thread).
    """
    counts = submaps.counts
    query_tokens: list[np.ndarray] = []
    submap_tokens = None
    for submap, count in enumerate(counts):
        members = submaps.members[submap:submap + 1, :count]
        query_one, submap_one = steps.attention(query_features,
                                                gather_padded(map_super_features, members),
                                                submaps.mask[submap:submap + 1, :count])
        query_one, submap_one = np.asarray(query_one), np.asarray(submap_one)
        if submap_tokens is None:
            submap_tokens = np.zeros((submaps.num_submaps, submaps.max_members,
                                      submap_one.shape[2]), dtype=submap_one.dtype)
        submap_tokens[submap, :count] = submap_one[0]
        query_tokens.append(query_one[0])
    return np.stack(query_tokens), submap_tokens


def register_sides(steps: LearnedSteps, map_side: CloudSide, query_side: CloudSide,
                   config: ModelConfig, *, seed: int = 0, topk: int | None = None,
                   use_submaps: bool = True, use_structured: bool = True,
                   stopwatch: Stopwatch | None = None, caller: str = "register") -> PairRegistration:
    """Steps 4-10 of the pipeline on two CloudSides (module docstring).

    Args:
        steps: the learned blocks (LearnedSteps).
        map_side, query_side: the two clouds' pyramids, groupings and backbone outputs.
        config: geometry, k's, thresholds, RANSAC and decision values.
        seed: RANSAC seed. topk: submaps to try (None: config.submap_topk).
        use_submaps: False = the whole map is one submap (the ablation without proposal).
        use_structured: False = no structured matching (the ablation).
        stopwatch: receives the laps "submaps", "attention", "proposal" and the sums
            "super_matching", "point_matching", "ransac" (None: not timed).
        caller: name in error messages.

    Returns:
        PairRegistration (the winner's transformation maps query -> map).
    """
    stopwatch = Stopwatch() if stopwatch is None else stopwatch
    map_level0, query_level0 = map_side.points, query_side.points
    map_super, query_super = map_side.super_points, query_side.super_points
    submaps = tile_submaps(map_super, query_level0, overlap=config.submap_overlap,
                           extent_quantile=config.submap_extent_quantile) if use_submaps \
        else whole_map_submap(map_super.shape[0])
    stopwatch.lap("submaps")

    query_tokens, submap_tokens = attention_per_submap(steps, query_side.super_features,
                                                       map_side.super_features, submaps)
    stopwatch.lap("attention")

    distances = np.asarray(steps.proposal_distances(query_tokens, submap_tokens, submaps.mask))
    count = proposal_count(submaps.num_submaps, config, topk, use_submaps, caller)
    proposed = np.argsort(distances, kind="stable")[:count]
    stopwatch.lap("proposal")

    super_slack, point_slack = float(steps.super_slack), float(steps.point_slack)
    candidates: list[Candidate] = []
    super_seconds = point_seconds = ransac_seconds = 0.0
    for submap in proposed:
        tick = time.perf_counter()
        members = submaps.members[submap]
        scores = steps.super_point_scores(submap_tokens[submap], query_tokens[submap],
                                          gather_padded(map_side.neighbor_features, members),
                                          query_side.neighbor_features)
        log_assignment = log_sinkhorn(np.asarray(scores), super_slack, config.sinkhorn_iters,
                                      row_mask=submaps.mask[submap][None])[0]
        supers = super_point_matches(log_assignment, members, map_super, query_super, config,
                                     use_structured=use_structured)
        tock = time.perf_counter()
        super_seconds += tock - tick

        if supers.count == 0:
            points = _empty_matches()
        else:
            map_patches = map_side.patches[supers.map_index]
            query_patches = query_side.patches[supers.query_index]
            point_scores = steps.point_scores(gather_padded(map_side.point_features, map_patches),
                                              gather_padded(query_side.point_features,
                                                            query_patches))
            point_log = log_sinkhorn(np.asarray(point_scores), point_slack, config.sinkhorn_iters,
                                     row_mask=map_side.patch_mask[supers.map_index],
                                     col_mask=query_side.patch_mask[supers.query_index])
            points = point_matches(point_log, map_patches, query_patches, map_level0,
                                   query_level0, config, use_structured=use_structured)
        tick = time.perf_counter()
        point_seconds += tick - tock

        candidates.append(estimate_candidate(int(submap), points, map_level0, query_level0,
                                             config, seed=seed))
        ransac_seconds += time.perf_counter() - tick
    stopwatch.add("super_matching", super_seconds)
    stopwatch.add("point_matching", point_seconds)
    stopwatch.add("ransac", ransac_seconds)
    stopwatch.restart()

    chosen = candidates[choose_candidate(candidates)]
    registered, reason = registration_decision(chosen.ransac.inlier_count,
                                               chosen.ransac.inlier_ratio, config)
    return PairRegistration(chosen=chosen, candidates=tuple(candidates), submaps=submaps,
                            proposed=proposed, registered=registered, reason=reason)
