"""Point-to-node grouping: every point joins its nearest super point.

The group (patch) of a super point lists its assigned points, nearest first, capped at a fixed
patch size and padded with N (the number of points) so patches of all super points stack into one
(M, P) array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.neighbors import check_limit, tree_workers
from uppnet_runtime.subsample import check_points


@dataclass(frozen=True, eq=False)
class Grouping:
    """Groups of N points around M super points.

    Attributes:
        assignment: (N,) int64, index of the nearest super point of each point.
        patches: (M, P) int64 point indices of each group, nearest first, padded with N.
        mask: (M, P) bool, True for real entries of ``patches``.
    """

    assignment: np.ndarray
    patches: np.ndarray
    mask: np.ndarray


def group_points(points: np.ndarray, super_points: np.ndarray, patch_size: int,
                 workers: int = 1) -> Grouping:
    """Assign every point to its nearest super point and list each group's nearest points.

    Args:
        points: (N, 3) float array, finite (N may be 0).
        super_points: (M, 3) float array, finite, M >= 1.
        patch_size: P, the number of slots per group, >= 1. A group with more than P points keeps
            the P nearest to its super point.
        workers: threads for the tree query (-1 = all cores).

    Returns:
        The Grouping. Points at equal distance keep their input order.

    Raises:
        UppnetError: wrong shapes, non-finite values, no super points, or patch_size < 1.
    """
    points = check_points(points, "group_points: points")
    super_points = check_points(super_points, "group_points: super_points")
    patch_size = check_limit(patch_size, "group_points: patch_size")
    num_points, num_super = points.shape[0], super_points.shape[0]
    if num_super == 0:
        raise UppnetError("group_points: super_points is empty")

    patches = np.full((num_super, patch_size), num_points, dtype=np.int64)
    if num_points == 0:
        return Grouping(assignment=np.zeros(0, dtype=np.int64), patches=patches,
                        mask=np.zeros((num_super, patch_size), dtype=bool))

    distances, assignment = cKDTree(super_points).query(
        points, k=1, workers=tree_workers(points.shape[0], workers))
    assignment = np.asarray(assignment, dtype=np.int64).reshape(-1)
    distances = np.asarray(distances).reshape(-1)

    # Sort by group, then by distance (lexsort is stable, so ties keep input order).
    order = np.lexsort((distances, assignment))
    sorted_groups = assignment[order]
    group_sizes = np.bincount(assignment, minlength=num_super)
    group_starts = np.cumsum(group_sizes) - group_sizes
    rank = np.arange(num_points, dtype=np.int64) - group_starts[sorted_groups]
    kept = rank < patch_size
    patches[sorted_groups[kept], rank[kept]] = order[kept]
    return Grouping(assignment=assignment, patches=patches, mask=patches < num_points)
