"""Voxel grid subsampling: one centroid per occupied voxel.

A point p falls in the voxel with integer coordinates ``floor(p / voxel)`` (computed in float64).
Each occupied voxel yields the mean of its points (accumulated in float64, returned as float32),
and optional per-point features are averaged the same way. The output is ordered by the voxel's
integer coordinates, lexicographically (x, then y, then z), so the result does not depend on the
order of the input points.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.errors import UppnetError

# Packed keys and integer voxel coordinates stay below 2^62, clear of int64 overflow.
_INT64_SAFE_LIMIT = float(2**62)


def check_points(points: object, what: str = "points") -> np.ndarray:
    """Return ``points`` as an (N, 3) float array, or raise UppnetError naming ``what``.

    Accepts any float or integer array of shape (N, 3) with finite values (N may be 0). The dtype
    is kept when it is floating point (no copy); integer input becomes float64.
    """
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise UppnetError(f"{what} must have shape (N, 3), got {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise UppnetError(f"{what} must be a numeric array, got dtype {array.dtype}")
    if not np.issubdtype(array.dtype, np.floating):
        array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise UppnetError(f"{what} contain non-finite values (NaN or inf)")
    return array


def check_positive(value: object, what: str) -> float:
    """Return ``value`` as a float when it is finite and > 0, else raise UppnetError."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UppnetError(f"{what} must be a positive number, got {value!r}") from None
    if not np.isfinite(number) or number <= 0.0:
        raise UppnetError(f"{what} must be a positive finite number, got {value!r}")
    return number


# Packed keys over at most this many cells (or this many per point) are ranked by one pass over
# a table of every cell instead of a sort: the same numbers, in linear time (the sort of a
# 120k-point scan's keys was the largest cost of its pyramid).
_DENSE_RANK_MIN_CELLS = 1 << 22
_DENSE_RANK_CELLS_PER_POINT = 16


def _dense_ranks(keys: np.ndarray, cells: int) -> tuple[np.ndarray, int]:
    """``np.unique(keys, return_inverse=True)``'s inverse and count for int64 ``keys`` in
    [0, cells), from an occupancy table of the cells."""
    occupied = np.zeros(cells, dtype=bool)
    occupied[keys] = True
    rank = np.cumsum(occupied, dtype=np.int64) - 1
    return rank[keys], int(rank[-1] + 1) if cells else 0


def _voxel_groups(points: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """Group index of each point, (N,) int64 in [0, M), numbered in lexicographic voxel order."""
    # one row per axis, (3, N): reductions along contiguous rows are several times faster than
    # along the columns of an (N, 3) array
    scaled = np.floor(np.ascontiguousarray(points.T, dtype=np.float64) / voxel)
    if max(-scaled.min(), scaled.max()) >= _INT64_SAFE_LIMIT:
        raise UppnetError(f"voxel_subsample: coordinates too large for voxel {voxel}")
    rows = scaled.astype(np.int64)
    low = rows.min(axis=1)
    rows -= low[:, None]
    extent = rows.max(axis=1) + 1
    coords = rows.T
    # Pack (x, y, z) into one int64 key whose numeric order is the lexicographic order of the
    # coordinates; fall back to row-wise unique for clouds too large to pack.
    cells = float(extent[0]) * float(extent[1]) * float(extent[2])
    if cells < _INT64_SAFE_LIMIT:
        keys = (coords[:, 0] * extent[1] + coords[:, 1]) * extent[2] + coords[:, 2]
        if cells <= max(_DENSE_RANK_MIN_CELLS, _DENSE_RANK_CELLS_PER_POINT * keys.size):
            return _dense_ranks(keys, int(cells))
        unique_keys, inverse = np.unique(keys, return_inverse=True)
        return inverse.reshape(-1).astype(np.int64, copy=False), int(unique_keys.size)
    unique_coords, inverse = np.unique(coords, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64, copy=False), int(unique_coords.shape[0])


def first_in_each_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Index of the first point of every occupied voxel, (M,) int64 ascending (the points in
    their own order, one per voxel); empty for no points."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] == 0:
        return np.zeros(0, np.int64)
    _, first = np.unique(_voxel_groups(points, voxel)[0], return_index=True)
    return np.sort(first).astype(np.int64, copy=False)


def _group_means(values: np.ndarray, groups: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per-group mean of the columns of ``values`` (N, C): (M, C) float64."""
    num_groups = counts.size
    means = np.empty((num_groups, values.shape[1]), dtype=np.float64)
    for column in range(values.shape[1]):
        sums = np.bincount(groups, weights=values[:, column].astype(np.float64, copy=False),
                           minlength=num_groups)
        means[:, column] = sums / counts
    return means


def count_voxels(points: np.ndarray, voxel: float) -> int:
    """How many voxels of edge ``voxel`` the (N, 3) points occupy (0 for no points)."""
    points = np.asarray(points, dtype=np.float64)
    return 0 if points.shape[0] == 0 else _voxel_groups(points - points.min(axis=0), voxel)[1]


def voxel_subsample(points: np.ndarray, voxel: float, features: np.ndarray | None = None):
    """Replace the points of every occupied voxel by their centroid.

    Args:
        points: (N, 3) float array of finite coordinates (N may be 0).
        voxel: edge length of the cubic voxels, > 0 (same unit as ``points``).
        features: optional (N, C) or (N,) numeric array of finite per-point features, averaged per
            voxel like the coordinates.

    Returns:
        ``centroids`` (M, 3) float32, ordered by the voxel's integer coordinates
        ``floor(p / voxel)`` lexicographically (x, then y, then z); and, when ``features`` is
        given, ``(centroids, mean_features)`` with mean_features (M, C) float32 (or (M,) float32
        for 1-D features).

    Raises:
        UppnetError: wrong shapes, non-finite values, or a voxel size that is not positive.
    """
    points = check_points(points, "voxel_subsample: points")
    voxel = check_positive(voxel, "voxel_subsample: voxel")
    feature_array = None
    if features is not None:
        feature_array = np.asarray(features)
        if feature_array.ndim not in (1, 2) or feature_array.shape[0] != points.shape[0]:
            raise UppnetError(
                f"voxel_subsample: features must have shape ({points.shape[0]}, C), "
                f"got {feature_array.shape}")
        if not (np.issubdtype(feature_array.dtype, np.floating)
                or np.issubdtype(feature_array.dtype, np.integer)):
            raise UppnetError(
                f"voxel_subsample: features must be numeric, got dtype {feature_array.dtype}")
        if not np.isfinite(feature_array).all():
            raise UppnetError("voxel_subsample: features contain non-finite values (NaN or inf)")

    if points.shape[0] == 0:
        centroids = np.zeros((0, 3), dtype=np.float32)
        if feature_array is None:
            return centroids
        return centroids, np.zeros(feature_array.shape, dtype=np.float32)

    groups, num_groups = _voxel_groups(points, voxel)
    counts = np.bincount(groups, minlength=num_groups).astype(np.float64)
    centroids = _group_means(points, groups, counts).astype(np.float32)
    if feature_array is None:
        return centroids
    feature_columns = feature_array.reshape(points.shape[0], -1)
    mean_features = _group_means(feature_columns, groups, counts).astype(np.float32)
    if feature_array.ndim == 1:
        mean_features = mean_features.reshape(-1)
    return centroids, mean_features


def subsample_levels(points: np.ndarray, level_voxels: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """Points of every pyramid level: level 0 = voxel_subsample(points, level_voxels[0]) and
    level l = voxel_subsample(level l-1, level_voxels[l]).

    Args:
        points: (N, 3) float array, finite.
        level_voxels: voxel size of each level, each > 0.

    Returns:
        One (N_l, 3) float32 array per level.
    """
    levels = []
    current = points
    for voxel in level_voxels:
        current = voxel_subsample(current, voxel)
        levels.append(current)
    return tuple(levels)
