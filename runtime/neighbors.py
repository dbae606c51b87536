"""Radius neighbours with a fixed limit, and the calibration of those limits.

A support point is a radius neighbour of a query when their Euclidean distance is strictly below
the radius (the rule of ``cKDTree.query`` with ``distance_upper_bound``). Each query keeps at most
``limit`` neighbours, the nearest ones, nearest first; unused slots hold the "shadow" index N (the
number of supports), so a network can gather from the supports with one zero row appended.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.subsample import check_points, check_positive, subsample_levels


THREADED_QUERY_MIN = 3000
"""Tree queries of fewer points run on one thread: SciPy starts its worker threads on every
call, which costs more than they save for small batches (k = 16 on a 60,000-point tree, 2 idle
cores, 1 vs 2 workers: 200 queries 0.3 vs 1.3 ms, 1,000 2.2 vs 2.8 ms, 3,000 6.0 vs 5.7 ms,
10,000 19 vs 12 ms). A query's coarse pyramid levels are such batches."""


def tree_workers(num_queries: int, workers: int) -> int:
    """The workers to give a tree query of ``num_queries`` points (``THREADED_QUERY_MIN``)."""
    return workers if num_queries >= THREADED_QUERY_MIN else 1


def check_limit(limit: object, what: str) -> int:
    """Return ``limit`` as an int when it is an integer >= 1, else raise UppnetError."""
    if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1:
        raise UppnetError(f"{what} must be an integer >= 1, got {limit!r}")
    return int(limit)


def query_tree_neighbors(tree: cKDTree, queries: np.ndarray, radius: float, limit: int,
                         workers: int = 1) -> np.ndarray:
    """Radius neighbours of ``queries`` among the points of an existing ``tree``.

    Args:
        tree: cKDTree over the N support points.
        queries: (M, 3) float array, finite (M may be 0).
        radius: search radius, > 0; neighbours have distance < radius.
        limit: number of neighbour slots per query, >= 1.
        workers: threads for the tree query (-1 = all cores).

    Returns:
        (M, limit) int64 support indices, nearest first, padded with N.
    """
    num_supports = int(tree.n)
    if queries.shape[0] == 0:
        return np.full((0, limit), num_supports, dtype=np.int64)
    _, indices = tree.query(queries, k=limit, distance_upper_bound=radius,
                            workers=tree_workers(queries.shape[0], workers))
    indices = np.asarray(indices, dtype=np.int64).reshape(queries.shape[0], limit)
    if num_supports == 0:
        indices[:] = 0
    return indices


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int,
                     workers: int = 1) -> np.ndarray:
    """The ``limit`` nearest supports within ``radius`` of every query.

    Args:
        queries: (M, 3) float array, finite (M may be 0).
        supports: (N, 3) float array, finite (N may be 0).
        radius: search radius, > 0; a support is a neighbour when its distance is < radius.
        limit: number of neighbour slots per query, >= 1 (may exceed N).
        workers: threads for the tree query (-1 = all cores).

    Returns:
        (M, limit) int64 indices into ``supports``, nearest first; slots without a neighbour hold
        N (the shadow index). When more than ``limit`` supports lie within the radius, the
        ``limit`` nearest are kept.

    Raises:
        UppnetError: wrong shapes, non-finite values, radius <= 0 or limit < 1.
    """
    queries = check_points(queries, "radius_neighbors: queries")
    supports = check_points(supports, "radius_neighbors: supports")
    radius = check_positive(radius, "radius_neighbors: radius")
    limit = check_limit(limit, "radius_neighbors: limit")
    return query_tree_neighbors(cKDTree(supports), queries, radius, limit, workers)


def _count_within(tree: cKDTree, queries: np.ndarray, radius: float, workers: int) -> np.ndarray:
    """Number of tree points within ``radius`` of each query: (M,) int64."""
    if queries.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    counts = tree.query_ball_point(queries, r=radius, return_length=True,
                                   workers=tree_workers(queries.shape[0], workers))
    return np.asarray(counts, dtype=np.int64).reshape(-1)


def _limit_from_counts(counts: list[np.ndarray], percentile: float) -> int:
    """ceil(percentile of all counts), at least 1."""
    joined = np.concatenate(counts) if counts else np.zeros(0, dtype=np.int64)
    if joined.size == 0:
        return 1
    return max(1, int(np.ceil(np.percentile(joined, percentile))))


def calibrate_neighbor_limits(clouds: list, config: ModelConfig, percentile: float = 95.0,
                              workers: int = 1) -> dict:
    """Neighbour and pooling limits that cover ``percentile`` % of the points of sample clouds.

    For every cloud the pyramid levels are built as in ``build_pyramid`` (level voxels
    ``config.geometry.level_voxels``), then every level-l point counts the level-l points within
    ``config.geometry.level_radii[l]`` (itself included), and every level-(l+1) point counts the level-l
    points within ``config.geometry.level_radii[l]`` (the pooling neighbourhood). The limit of a level is
    ``ceil(np.percentile(counts of all clouds, percentile))``, at least 1.

    Args:
        clouds: non-empty list of (N_i, 3) float arrays, finite.
        config: the model config (voxel, num_levels, radius_factor are used).
        percentile: in (0, 100].
        workers: threads for the tree queries (-1 = all cores).

    Returns:
        ``{"neighbor_limits": tuple of num_levels ints, "pool_limits": tuple of num_levels - 1
        ints}``.

    Raises:
        UppnetError: an empty list, a bad cloud, or a percentile outside (0, 100].
    """
    if not isinstance(clouds, (list, tuple)) or len(clouds) == 0:
        raise UppnetError("calibrate_neighbor_limits: clouds must be a non-empty list of (N, 3) arrays")
    percentile = float(percentile)
    if not np.isfinite(percentile) or not 0.0 < percentile <= 100.0:
        raise UppnetError(f"calibrate_neighbor_limits: percentile must be in (0, 100], got {percentile}")
    radii = config.geometry.level_radii
    neighbor_counts: list[list[np.ndarray]] = [[] for _ in range(config.geometry.num_levels)]
    pool_counts: list[list[np.ndarray]] = [[] for _ in range(config.geometry.num_levels - 1)]
    for index, cloud in enumerate(clouds):
        cloud = check_points(cloud, f"calibrate_neighbor_limits: cloud {index}")
        levels = subsample_levels(cloud, config.geometry.level_voxels)
        trees = [cKDTree(level) for level in levels]
        for level, tree in enumerate(trees):
            neighbor_counts[level].append(_count_within(tree, levels[level], radii[level], workers))
            if level + 1 < len(levels):
                pool_counts[level].append(
                    _count_within(tree, levels[level + 1], radii[level], workers))
    return {
        "neighbor_limits": tuple(_limit_from_counts(c, percentile) for c in neighbor_counts),
        "pool_limits": tuple(_limit_from_counts(c, percentile) for c in pool_counts),
    }
