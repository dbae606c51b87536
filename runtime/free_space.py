"""Does the map stand where the scan saw through? The free-space evidence of a pose.

Every return of a LiDAR scan at range r says that the ray from the sensor crossed empty space up
to r. Under a right pose the map's points lie on the scan's returns or behind them (occluded);
under a wrong pose on a look-alike place (an identical shed elsewhere on the site) the local
geometry fits, but the map's own surroundings (the next shed, a wall, a tree) stand inside the
scan's free space. The evidence is the share of the map points in directions the scan saw that
stand in its free space (violations / checked). A count alone does not carry across worlds: map
foliage (a tree canopy aggregated from many scans) puts many map points into the free space of a
right pose in a suburban world and few in an urban one, while the share stays small for right
poses in both and is larger for wrong ones (docs/design.md, "Measurements behind runtime
defaults"). Classical LiDAR map localisers
use the same visibility argument (free-space / ray-casting consistency); here it is one more
number for the calibrated confidence (``uppnet_runtime.verification``).

The scan's free space is binned by direction from the sensor in the levelled query frame
(azimuth x elevation bins); a bin's free range is its *nearest* return (conservative: any ray of
the bin got at least that far). A map point in a bin is a violation when it is closer to the
sensor than the bin's free range by more than ``tolerance`` voxels plus ``relative_tolerance`` of
that range. Directions within ``min_elevation_deg`` of the horizon are left out: there the rays
graze the ground, and one bin spans ground points tens of metres apart.

The check needs the sensor's position in the scan's coordinates (a LiDAR scan's origin by
default); a position outside the x-y bounding box of the scan's own points cannot be its sensor,
and the check is then skipped (``ScanRays.build`` returns None).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FreeSpaceCriteria:
    """The direction bins and tolerances of the free-space check (lengths in model voxels).

    azimuth_deg / elevation_deg: bin size. tolerance / relative_tolerance: how much closer than
    the bin's free range a map point must be to count. min_elevation_deg: directions this close to
    the horizon are not checked (grazing ground). min_range: returns nearer the sensor than this
    (the vehicle itself, the operator) carry no free space.
    """

    azimuth_deg: float = 0.5
    elevation_deg: float = 0.25
    tolerance: float = 1.0
    relative_tolerance: float = 0.2
    min_elevation_deg: float = 1.0
    min_range: float = 2.0


_AZIMUTH_BINS = 1 << 20      # key = elevation bin * _AZIMUTH_BINS + azimuth bin


@dataclass(frozen=True, eq=False)
class ScanRays:
    """The binned free space of one scan, in the levelled query frame.

    sensor: (3,) float64 sensor position. keys: (B,) sorted int64 direction bins that hold a
    return. free_range: (B,) float64 nearest return of each bin. max_range: farthest return.
    criteria, voxel: as built.
    """

    sensor: np.ndarray
    keys: np.ndarray
    free_range: np.ndarray
    max_range: float
    voxel: float
    criteria: FreeSpaceCriteria

    @classmethod
    def build(cls, scan_points: np.ndarray, sensor: np.ndarray, voxel: float,
              criteria: FreeSpaceCriteria = FreeSpaceCriteria()) -> "ScanRays | None":
        """The rays of (N, 3) scan points (every return, not voxelised) seen from ``sensor``
        (3,), both in the levelled query frame; None when the sensor lies outside the points'
        x-y bounding box or no return is usable."""
        points = np.asarray(scan_points, np.float64)
        sensor = np.asarray(sensor, np.float64).reshape(3)
        if points.shape[0] == 0 or np.any(sensor[:2] < points[:, :2].min(axis=0)) \
                or np.any(sensor[:2] > points[:, :2].max(axis=0)):
            return None
        keys, ranges = _direction_bins(points - sensor, criteria)
        usable = ranges >= criteria.min_range * voxel
        keys, ranges = keys[usable], ranges[usable]
        if keys.size == 0:
            return None
        order = np.argsort(keys, kind="stable")
        unique, first = np.unique(keys[order], return_index=True)
        return cls(sensor, unique, np.minimum.reduceat(ranges[order], first),
                   float(ranges.max()), float(voxel), criteria)

    def violations(self, points: np.ndarray) -> tuple[int, int]:
        """(violations, checked): how many of (M, 3) points (query frame) stand in the scan's
        free space, and how many lie in a direction the scan saw (and were checked)."""
        keys, ranges = _direction_bins(np.asarray(points, np.float64) - self.sensor, self.criteria)
        if keys.size == 0:
            return 0, 0
        position = np.searchsorted(self.keys, keys).clip(max=self.keys.size - 1)
        seen = self.keys[position] == keys
        bound = self.free_range[position[seen]]
        margin = self.criteria.tolerance * self.voxel + self.criteria.relative_tolerance * bound
        return int(np.count_nonzero(ranges[seen] < bound - margin)), int(np.count_nonzero(seen))


def _direction_bins(offsets: np.ndarray, criteria: FreeSpaceCriteria
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) int64 direction-bin keys and (K,) ranges of the (N, 3) offsets from the sensor whose
    elevation is at least ``min_elevation_deg`` from the horizon (the others dropped)."""
    ranges = np.linalg.norm(offsets, axis=1)
    elevation = np.degrees(np.arcsin(np.clip(offsets[:, 2] / np.maximum(ranges, 1e-12), -1, 1)))
    keep = np.abs(elevation) >= criteria.min_elevation_deg
    offsets, ranges, elevation = offsets[keep], ranges[keep], elevation[keep]
    azimuth = np.degrees(np.arctan2(offsets[:, 1], offsets[:, 0])) + 180.0
    azimuth_bin = np.floor(azimuth / criteria.azimuth_deg).astype(np.int64)
    elevation_bin = np.floor((elevation + 90.0) / criteria.elevation_deg).astype(np.int64)
    return elevation_bin * _AZIMUTH_BINS + azimuth_bin, ranges


def map_violations(rays: ScanRays, map_tree, transformation: np.ndarray) -> tuple[int, int]:
    """``rays.violations`` (violations, checked) of the map points within the scan's reach under
    ``transformation`` (4, 4, query frame -> map frame). map_tree: a cKDTree over the (N, 3) map
    points."""
    transformation = np.asarray(transformation, np.float64)
    rotation, translation = transformation[:3, :3], transformation[:3, 3]
    sensor_in_map = rotation @ rays.sensor + translation
    reach = rays.max_range + rays.criteria.tolerance * rays.voxel
    near = np.asarray(map_tree.query_ball_point(sensor_in_map, reach, return_sorted=False),
                      dtype=np.int64)
    if near.size == 0:
        return 0, 0
    in_query = (np.asarray(map_tree.data, np.float64)[near] - translation) @ rotation
    return rays.violations(in_query)
