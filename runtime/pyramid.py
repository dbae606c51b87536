"""The KPConv point pyramid: points, neighbours, pooling and upsampling indices per level.

Level 0 is the input subsampled at ``config.geometry.voxel``; level l is level l-1 subsampled at
``config.geometry.level_voxels[l]``. Every index array is int64 and uses the number of points of the level
it points into as its shadow (padding) index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.neighbors import query_tree_neighbors, tree_workers
from uppnet_runtime.subsample import check_points, subsample_levels


@dataclass(frozen=True, eq=False)
class Pyramid:
    """Network inputs of one cloud, for levels l = 0 .. L-1.

    Attributes:
        points: level l: (N_l, 3) float32 coordinates.
        neighbors: level l: (N_l, neighbor_limits[l]) int64 indices into points[l] within
            level_radii[l], nearest first, padded with N_l.
        pools: l = 0 .. L-2: (N_{l+1}, pool_limits[l]) int64 indices into points[l] within
            level_radii[l] of each level-(l+1) point, nearest first, padded with N_l.
        upsamples: l = 0 .. L-2: (N_l,) int64 index of the nearest level-(l+1) point of each
            level-l point.
    """

    points: tuple[np.ndarray, ...]
    neighbors: tuple[np.ndarray, ...]
    pools: tuple[np.ndarray, ...]
    upsamples: tuple[np.ndarray, ...]

    @property
    def num_levels(self) -> int:
        return len(self.points)

    @property
    def num_points(self) -> tuple[int, ...]:
        """N_l of every level."""
        return tuple(int(level.shape[0]) for level in self.points)

    @property
    def super_points(self) -> np.ndarray:
        """The coarsest level's points, (N_{L-1}, 3) float32."""
        return self.points[-1]

    def validate(self) -> None:
        """Check shapes, dtypes and index ranges; raise UppnetError on the first violation.

        Neighbour and pool indices must lie in [0, N_l] (N_l = padding), upsample indices in
        [0, N_{l+1}).
        """
        levels = self.num_levels
        if len(self.neighbors) != levels or len(self.pools) != levels - 1 \
                or len(self.upsamples) != levels - 1:
            raise UppnetError(
                f"pyramid: {levels} levels but {len(self.neighbors)} neighbour, "
                f"{len(self.pools)} pool and {len(self.upsamples)} upsample arrays")
        sizes = self.num_points
        for level in range(levels):
            points = self.points[level]
            if points.ndim != 2 or points.shape[1] != 3 or points.dtype != np.float32:
                raise UppnetError(f"pyramid: level {level} points are {points.dtype} {points.shape}, "
                                  "expected float32 (N, 3)")
            _check_indices(self.neighbors[level], sizes[level], sizes[level], True,
                           f"level {level} neighbours")
        for level in range(levels - 1):
            _check_indices(self.pools[level], sizes[level + 1], sizes[level], True,
                           f"level {level} pools")
            _check_indices(self.upsamples[level], sizes[level], sizes[level + 1], False,
                           f"level {level} upsamples")


def _check_indices(indices: np.ndarray, rows: int, size: int, padded: bool, what: str) -> None:
    expected_ndim = 2 if padded else 1
    if indices.dtype != np.int64 or indices.ndim != expected_ndim or indices.shape[0] != rows:
        raise UppnetError(f"pyramid: {what} are {indices.dtype} {indices.shape}, expected int64 "
                          f"with {rows} rows")
    if indices.size == 0:
        return
    high = size if padded else size - 1
    if int(indices.min()) < 0 or int(indices.max()) > high:
        raise UppnetError(f"pyramid: {what} out of range [0, {high}]")


def build_pyramid(points: np.ndarray, config: ModelConfig, workers: int = 1) -> Pyramid:
    """Build the pyramid of one cloud.

    Args:
        points: (N, 3) float array of finite coordinates, N >= 1.
        config: model config; uses level_voxels, level_radii, neighbor_limits, pool_limits.
        workers: threads for the tree queries (-1 = all cores).

    Returns:
        The Pyramid (see its attributes for shapes and dtypes).

    Raises:
        UppnetError: bad or empty input.
    """
    points = check_points(points, "build_pyramid: points")
    if points.shape[0] == 0:
        raise UppnetError("build_pyramid: the point cloud is empty")
    return pyramid_from_levels(subsample_levels(points, config.geometry.level_voxels), config,
                               workers)


def pyramid_from_levels(levels: tuple[np.ndarray, ...], config: ModelConfig,
                        workers: int = 1) -> Pyramid:
    """The Pyramid of given level points (``levels[l]``: (N_l, 3) float32, N_l >= 1, each level
    the voxel subsampling of the one before): neighbours, pools and upsamples as ``build_pyramid``.
    The map index builds tiles of a map from the whole map's levels with it."""
    levels = tuple(levels)
    trees = [cKDTree(level) for level in levels]
    radii = config.geometry.level_radii
    neighbors = tuple(
        query_tree_neighbors(trees[level], levels[level], radii[level],
                             config.geometry.neighbor_limits[level], workers)
        for level in range(len(levels)))
    pools = tuple(
        query_tree_neighbors(trees[level], levels[level + 1], radii[level],
                             config.geometry.pool_limits[level], workers)
        for level in range(len(levels) - 1))
    upsamples = tuple(
        np.asarray(trees[level + 1].query(levels[level], k=1,
                                          workers=tree_workers(len(levels[level]), workers))[1],
                   dtype=np.int64).reshape(-1)
        for level in range(len(levels) - 1))
    return Pyramid(points=levels, neighbors=neighbors, pools=pools, upsamples=upsamples)
