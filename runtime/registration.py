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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.correspondences import structured_filter, topk_candidates
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.ransac import RansacCriteria, RansacResult, ransac_rigid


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
