"""Submap tiling of the map's super points (paper Sec. 3.3, "Building submaps").

The submap size follows the query, never a fixed value. With c the centre of the query's x-y
bounding box, the half-size is

    v = quantile_q( || (x, y) - c ||_2  over the query points ),   q = ``extent_quantile`` (1 = max)

i.e. the radius of the ground-plane disc about c that holds (a fraction q of) the query. The disc
does not change when the query turns about z, so a square of half-size v holds the query whatever
its yaw in the map.

Centres lie on a regular x-y grid of stride ``2 v (1 - overlap)`` (= v for the default 50%
overlap), centred on the map's x-y bounding box, with as few centres per axis as cover the box
(one centre when the box is narrower than 2v). Along an axis, adjacent submaps then share the
fraction ``overlap`` of their extent, which is the paper's |S_i ∩ S_j| / |S_i| ≈ 0.5.

A submap holds the map super points within L-infinity distance v of its centre in x-y (any z).
Empty submaps are dropped. Members are stored as a padded (S, Kmax) int64 array (ascending super
point indices, padded with M = the number of map super points) with a bool mask.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.subsample import check_points


@dataclass(frozen=True, eq=False)
class Submaps:
    """Overlapping submaps of a map.

    Attributes:
        centers: (S, 2) float64 x-y centres.
        half_size: v, the L-infinity half-size of every submap (map units).
        members: (S, Kmax) int64 map super point indices, ascending, padded with M.
        mask: (S, Kmax) bool, True for real members.
    """

    centers: np.ndarray
    half_size: float
    members: np.ndarray
    mask: np.ndarray

    @property
    def num_submaps(self) -> int:
        return int(self.members.shape[0])

    @property
    def max_members(self) -> int:
        return int(self.members.shape[1])

    @property
    def counts(self) -> np.ndarray:
        """(S,) int64 number of members of every submap."""
        return self.mask.sum(axis=1).astype(np.int64)

    def member_matrix(self, num_super_points: int) -> np.ndarray:
        """(S, M) bool, entry (s, m) = map super point m belongs to submap s."""
        matrix = np.zeros((self.num_submaps, num_super_points + 1), dtype=bool)
        rows = np.repeat(np.arange(self.num_submaps), self.max_members)
        matrix[rows, self.members.reshape(-1)] = True
        return matrix[:, :num_super_points]


def whole_map_submap(num_super_points: int) -> Submaps:
    """The ablation without submap proposal: one submap holding every map super point
    (centre (0, 0), infinite half-size, members 0..M-1, no padding)."""
    members = np.arange(num_super_points, dtype=np.int64)[None, :]
    return Submaps(centers=np.zeros((1, 2)), half_size=float("inf"), members=members,
                   mask=np.ones_like(members, dtype=bool))


def query_half_size(query_points: np.ndarray, extent_quantile: float = 1.0) -> float:
    """The submap half-size v of a query (module docstring).

    query_points: (Q, 3) float, Q >= 1. extent_quantile: in (0, 1]; 1 = the farthest point.
    Returns v > 0 (a query whose points all share one x-y position gives the smallest positive
    float, so the tiling still works).
    """
    query_points = check_points(query_points, "query_half_size: query_points")
    if query_points.shape[0] == 0:
        raise UppnetError("query_half_size: the query has no points")
    if not 0.0 < extent_quantile <= 1.0:
        raise UppnetError(f"query_half_size: extent_quantile must be in (0, 1], got {extent_quantile}")
    xy = query_points[:, :2].astype(np.float64)
    centre = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    radii = np.linalg.norm(xy - centre, axis=1)
    half_size = float(np.quantile(radii, extent_quantile))
    return max(half_size, float(np.finfo(np.float64).tiny))


def _axis_centres(low: float, high: float, half_size: float, stride: float) -> np.ndarray:
    """Centres along one axis: the fewest on a ``stride`` grid whose squares cover [low, high]."""
    extent = high - low
    if extent <= 2.0 * half_size:
        return np.array([0.5 * (low + high)])
    count = int(math.ceil((extent - 2.0 * half_size) / stride - 1e-9)) + 1
    first = 0.5 * (low + high) - 0.5 * (count - 1) * stride
    return first + stride * np.arange(count)


def tile_submaps(map_super_points: np.ndarray, query_points: np.ndarray, overlap: float = 0.5,
                 extent_quantile: float = 1.0) -> Submaps:
    """Tile the map into overlapping submaps sized by the query.

    Args:
        map_super_points: (M, 3) float, M >= 1, the map's super points.
        query_points: (Q, 3) float, Q >= 1, the query (its level-0 points in the pipelines);
            only its x-y extent is used.
        overlap: fraction in [0, 1) shared by adjacent submaps along an axis (paper: 0.5).
        extent_quantile: see ``query_half_size``.

    Returns:
        Submaps with at least one submap; submaps without members are dropped.
    """
    map_super_points = _checked(map_super_points, overlap, "tile_submaps")
    return _tile(map_super_points, query_half_size(query_points, extent_quantile), overlap)


def _checked(map_super_points: np.ndarray, overlap: float, caller: str) -> np.ndarray:
    """The (M, 3) super points as ``check_points`` gives them, M >= 1, and overlap in [0, 1);
    UppnetError naming ``caller`` otherwise."""
    map_super_points = check_points(map_super_points, f"{caller}: map_super_points")
    if map_super_points.shape[0] == 0:
        raise UppnetError(f"{caller}: the map has no super points")
    if not 0.0 <= overlap < 1.0:
        raise UppnetError(f"{caller}: overlap must be in [0, 1), got {overlap}")
    return map_super_points


def _tile(map_super_points: np.ndarray, half_size: float, overlap: float) -> Submaps:
    """The Submaps of checked (M, 3) super points at half-size v (``tile_submaps``), built from
    the (point, submap) pairs of ``_members_on_grid``: memory that grows with the members, not
    with S x M."""
    xy = map_super_points[:, :2].astype(np.float64)
    lines = _grid_lines(xy, half_size, overlap)
    centers = _grid_centres(lines)
    num_super = map_super_points.shape[0]
    point, submap = _members_on_grid(xy, lines, half_size, overlap)
    counts = np.bincount(submap, minlength=centers.shape[0])
    keep = counts > 0
    renumber = np.cumsum(keep) - 1
    centers, counts, submap = centers[keep], counts[keep], renumber[submap]
    order = np.lexsort((point, submap))                   # by submap, then ascending point
    point, submap = point[order], submap[order]
    members = np.full((centers.shape[0], int(counts.max())), num_super, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    members[submap, np.arange(point.size) - starts[submap]] = point
    return Submaps(centers=centers, half_size=float(half_size), members=members,
                   mask=members < num_super)


def _members_on_grid(xy: np.ndarray, lines: tuple[np.ndarray, np.ndarray], half_size: float,
                     overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """Every (point, submap) pair with the point (M, 2) within L-infinity distance v of the
    centre (``_grid_centres`` of the grid ``lines`` (xs, ys): centre s = ix * ny + iy): (K,)
    int64 each. Along each axis a point lies within v of at most 1 / (1 - overlap) + 1 grid
    lines; those near it (found by a sorted search, one line of margin either side) are tested
    in the same float64 arithmetic as |x - c| <= v, so the pairs are those of the (S, M) test,
    without it."""
    width = int(math.floor(1.0 / (1.0 - overlap))) + 3
    near = []
    for values, axis_lines in zip(xy.T, lines):
        index = np.searchsorted(axis_lines, values - half_size)[:, None] - 1 + np.arange(width)
        valid = (index >= 0) & (index < axis_lines.size)
        index = np.clip(index, 0, axis_lines.size - 1)
        near.append((index, valid & (np.abs(values[:, None] - axis_lines[index]) <= half_size)))
    (ix, in_x), (iy, in_y) = near
    inside = in_x[:, :, None] & in_y[:, None, :]                          # (M, W, W)
    point, a, b = np.nonzero(inside)
    return point.astype(np.int64), (ix[point, a] * lines[1].size + iy[point, b]).astype(np.int64)


def _grid_lines(xy: np.ndarray, half_size: float, overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """The x and the y of the centres of the square tiles of half-size v covering (M, 2) ``xy``,
    spaced 2 v (1 - overlap) apart on both axes, each ascending."""
    stride = 2.0 * half_size * (1.0 - overlap)
    low, high = xy.min(axis=0), xy.max(axis=0)
    return (_axis_centres(low[0], high[0], half_size, stride),
            _axis_centres(low[1], high[1], half_size, stride))


def _grid_centres(lines: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(S, 2) float64 centres of the square tiles on the grid ``lines`` (``_grid_lines``):
    centre s = ix * ny + iy."""
    xs, ys = lines
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


def tile_at_half_size(map_super_points: np.ndarray, half_size: float,
                      overlap: float = 0.5) -> Submaps:
    """``tile_submaps`` for a given half-size v instead of a query (the map index tiles city maps
    of 10^5-10^6 super points at its half-sizes).

    map_super_points: (M, 3) float, M >= 1; half_size: v > 0; overlap: as ``tile_submaps``.
    Returns the Submaps ``tile_submaps`` gives for a query of half-size v (the same centres; a
    member is a super point within L-infinity distance v of the centre in x-y).
    """
    map_super_points = _checked(map_super_points, overlap, "tile_at_half_size")
    if not (np.isfinite(half_size) and half_size > 0):
        raise UppnetError(f"tile_at_half_size: half_size must be positive, got {half_size}")
    return _tile(map_super_points, float(half_size), overlap)
