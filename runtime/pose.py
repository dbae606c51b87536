"""Pose and decision (docs/design.md stage 10): RANSAC on one submap's point matches, the choice
among the proposed submaps' candidates and the "registered / not registered" decision.

The candidate with the highest inlier ratio wins (ties: more inliers, then the earlier submap); a
pair is registered when the winner has at least ``min_inliers`` inliers and an inlier ratio of at
least ``min_inlier_ratio``; otherwise the reason says which minimum failed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet_runtime.config import PoseConfig
from uppnet_runtime.matches import Matches
from uppnet_runtime.ransac import RansacCriteria, RansacResult, ransac_rigid
from uppnet_runtime.timing import Stopwatch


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


def ransac_criteria(pose: PoseConfig, seed: int = 0) -> RansacCriteria:
    """RansacCriteria from the pose section."""
    return RansacCriteria(threshold=pose.ransac_threshold, max_iterations=pose.ransac_max_iterations,
                          confidence=pose.ransac_confidence, seed=seed,
                          guided_candidates=pose.ransac_guided_candidates)


def estimate_candidate(submap_index: int, matches: Matches, map_points: np.ndarray,
                       query_points: np.ndarray, pose: PoseConfig, seed: int = 0,
                       profile: Stopwatch | None = None) -> Candidate:
    """RANSAC on one submap's point matches (query -> map), minimal sets drawn by match score;
    points (N, 3), (Q, 3). profile: receives the "ransac.*" sub-stage seconds (``ransac_rigid``)."""
    src = np.asarray(query_points, dtype=np.float64)[matches.query_index]
    dst = np.asarray(map_points, dtype=np.float64)[matches.map_index]
    return Candidate(submap_index, ransac_rigid(src, dst, ransac_criteria(pose, seed),
                                                profile=profile, scores=matches.scores), src, dst)


def choose_candidate(candidates: list[Candidate]) -> int:
    """Index of the winning candidate: highest inlier ratio, then most inliers, then the first;
    -1 for an empty list."""
    best, best_key = -1, None
    for index, candidate in enumerate(candidates):
        key = (candidate.ransac.inlier_ratio, candidate.ransac.inlier_count)
        if best_key is None or key > best_key:
            best, best_key = index, key
    return best


def registration_decision(inlier_count: int, inlier_ratio: float,
                          pose: PoseConfig) -> tuple[bool, str]:
    """(registered, reason) from the winner's RANSAC evidence and the pose section's minimums."""
    if inlier_count < pose.min_inliers:
        return False, f"not registered: {inlier_count} RANSAC inliers < min_inliers {pose.min_inliers}"
    if inlier_ratio < pose.min_inlier_ratio:
        return False, (f"not registered: inlier ratio {inlier_ratio:.3f} < min_inlier_ratio "
                       f"{pose.min_inlier_ratio}")
    return True, f"registered: {inlier_count} inliers, inlier ratio {inlier_ratio:.3f}"
