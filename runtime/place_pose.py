"""The pose that a top-down place match implies, as one more registration hypothesis.

The place ranking (``uppnet_runtime.place_ranking``) aligns the query's top-down structure cells
on the map's raster to a cell (2 m) and a yaw step (2 deg). That alignment is a coarse pose of
the levelled query: a yaw about the vertical and the sensor's x-y on the map; the height
comes from the ground around both sensors. When no learned round registers (the scan's
correspondences hold too few true matches, e.g. a look-alike patch the features confuse), the
Registrar refines the best aligned places' poses by ICP and verifies each like a learned
round, on the same evidence: its inlier count is the number of learned correspondences that
the pose explains (``supported_candidate``), so a pose that no learned match supports needs
strong geometric and place evidence to pass the calibration.

The learned features are not fully invariant to the query's yaw: a query whose matching fails
at its relative yaw can register once turned near the right yaw (docs/design.md, "Ranking
submaps by places, before attention"). So the place round also matches the submaps under the place's pose again with the query
turned to the place's yaw (``turned_candidate``), and those correspondences
join the ones the pose may explain.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.place_overlap import submap_overlap
from uppnet_runtime.place_ranking import AlignedPlaces
from uppnet_runtime.places import PlaceConfig, QueryPlace
from uppnet_runtime.pose import Candidate
from uppnet_runtime.ransac import RansacResult
from uppnet_runtime.se3 import make_transform, rotation_about_z
from uppnet_runtime.submaps import Submaps


def place_pose(aligned: AlignedPlaces, rank: int, query: QueryPlace, map_points: np.ndarray,
               query_points: np.ndarray, height_radius: float) -> np.ndarray:
    """(4, 4) float64 query -> map pose (both levelled local frames) of the aligned place
    ``rank`` (0: the best): a turn about z by its yaw, the query's sensor moved onto the
    place's sensor x-y, and the median height of the map's points within ``height_radius``
    (m, horizontally) of that place minus the query's around its sensor (0 when either has
    no point there). map_points (N, 3), query_points (Q, 3): level-0 points."""
    pose = make_transform(rotation_about_z(float(aligned.yaws[rank])), np.zeros(3))
    target_xy = np.asarray(aligned.sensors_xy[rank], dtype=np.float64)
    pose[:2, 3] = target_xy - pose[:2, :2] @ query.sensor_xy
    map_near = _heights_near(map_points, target_xy, height_radius)
    query_near = _heights_near(query_points, query.sensor_xy, height_radius)
    if map_near.size and query_near.size:
        pose[2, 3] = float(np.median(map_near) - np.median(query_near))
    return pose


def place_submap_ranks(aligned: AlignedPlaces, rank: int, query: QueryPlace,
                       submaps: Submaps, super_points: np.ndarray,
                       config: PlaceConfig = PlaceConfig()) -> np.ndarray:
    """(S,) float64 ranks (smaller first) of the submaps (members indexing the map's
    ``super_points`` (P, 3)) by the top-down overlap (``submap_overlap``) that the aligned
    place ``rank``'s pose gives each."""
    overlap = submap_overlap(query.footprint_xy, aligned.yaws[rank:rank + 1],
                             aligned.sensors_xy[rank:rank + 1], submaps, super_points,
                             config.overlap_reach)
    return -overlap[0].astype(np.float64)


def turned_candidate(candidate: Candidate, turn: np.ndarray) -> Candidate:
    """A Candidate found for the query turned by ``turn`` (4, 4, a rotation: turned = turn @
    query), expressed for the query itself: its pose composed with the turn, its query points
    turned back."""
    turn = np.asarray(turn, dtype=np.float64)
    ransac = candidate.ransac
    moved = RansacResult(transformation=np.asarray(ransac.transformation) @ turn,
                         inlier_count=ransac.inlier_count, inlier_ratio=ransac.inlier_ratio,
                         iterations=ransac.iterations, inliers=ransac.inliers)
    return Candidate(submap_index=candidate.submap_index, ransac=moved,
                     src=np.asarray(candidate.src, dtype=np.float64) @ turn[:3, :3],
                     dst=candidate.dst)


def _heights_near(points: np.ndarray, xy: np.ndarray, radius: float) -> np.ndarray:
    """z of the points within ``radius`` of ``xy`` (2,) in x-y."""
    points = np.asarray(points)
    offsets = points[:, :2].astype(np.float64) - xy
    return points[np.einsum("ij,ij->i", offsets, offsets) < radius * radius, 2]


def supported_candidate(candidates: tuple[Candidate, ...] | list[Candidate],
                        transformation: np.ndarray, threshold: float) -> Candidate:
    """The pose ``transformation`` (4, 4, query -> map) as a Candidate: of the learned
    candidates tried, the one whose correspondences the pose explains best (residual below
    ``threshold``, the RANSAC inlier threshold in metres), with those inliers as its count.

    Raises:
        ValueError: no candidates.
    """
    if not candidates:
        raise ValueError("supported_candidate needs at least one learned candidate")
    transformation = np.asarray(transformation, dtype=np.float64)
    best, best_inliers = None, None
    for candidate in candidates:
        moved = candidate.src @ transformation[:3, :3].T + transformation[:3, 3]
        inliers = np.linalg.norm(moved - candidate.dst, axis=1) < threshold
        if best is None or int(inliers.sum()) > int(best_inliers.sum()):
            best, best_inliers = candidate, inliers
    count = int(best_inliers.sum())
    ratio = count / best_inliers.size if best_inliers.size else 0.0
    return Candidate(submap_index=best.submap_index,
                     ransac=RansacResult(transformation=transformation.copy(), inlier_count=count,
                                         inlier_ratio=float(ratio), iterations=0,
                                         inliers=best_inliers),
                     src=best.src, dst=best.dst)
