"""The query made ready once: its frame, its levelled points, its pyramid and groups, the rays
of its free space and where its sensor stood (docs/architecture.md, step 1).

Everything after this step reads the ``PreparedQuery``: the runtime's search, the torch
reference, the calibration and the benchmarks prepare a query the same way, with
``prepare_query``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UnusableCloud
from uppnet_runtime.free_space import FreeSpaceCriteria, ScanRays
from uppnet_runtime.io import UppnetWarning
from uppnet_runtime.local_frame import LocalFrame, make_frame
from uppnet_runtime.prepared_cloud import Backbone, PreparedCloud, prepare_cloud
from uppnet_runtime.subsample import count_voxels
from uppnet_runtime.timing import Stopwatch

__all__ = ["PreparedQuery", "check_usable", "prepare_query", "sensor_xy"]


@dataclass(frozen=True, eq=False)
class PreparedQuery:
    """A query ready for matching.

    frame: the LocalFrame (caller -> levelled local coordinates). local: (Q, 3) float64, every
    point of the scan in that frame (not voxelised). cloud: the PreparedCloud of ``local``
    (float32; features once ``with_features`` ran). rays: the scan's free space seen from its
    sensor (None: sensor unknown or the check is off). sensor_xy: (2,) float64, where the
    scanner stood in the local frame (``sensor_xy``).
    """

    frame: LocalFrame
    local: np.ndarray
    cloud: PreparedCloud
    rays: ScanRays | None
    sensor_xy: np.ndarray

    @property
    def points(self) -> np.ndarray:
        """(N_0, 3) float32 level-0 (voxelised) points."""
        return self.cloud.points

    def with_features(self, backbone: Backbone) -> "PreparedQuery":
        """A copy whose cloud carries the backbone's features."""
        return replace(self, cloud=self.cloud.with_features(backbone))

    def turned(self, turn: np.ndarray, config: ModelConfig, backbone: Backbone,
               workers: int = 1) -> PreparedCloud:
        """The cloud of the query turned by the (4, 4) rotation ``turn`` about its local
        origin, with features (the place round's re-match)."""
        turned = (self.local @ turn[:3, :3].T).astype(np.float32)
        return prepare_cloud(turned, config, backbone, workers=workers)


def check_usable(points: np.ndarray, config: ModelConfig, which: str) -> None:
    """UnusableCloud when the voxel grid leaves fewer than ``pose.min_points`` of (N, 3)
    ``points``; ``which`` ("map" / "query") names the cloud in the message."""
    voxel, least = config.geometry.voxel, config.pose.min_points
    occupied = count_voxels(points, voxel)
    if occupied < least:
        raise UnusableCloud(f"{which}: {occupied} points after the {voxel:g} voxel grid "
                            f"(at least {least} needed)", which)


def sensor_xy(frame: LocalFrame, local_points: np.ndarray) -> np.ndarray:
    """Where the scanner stood, in the query's local frame: the caller's origin (a LiDAR scan's
    sensor) when it lies inside the points' x-y bounding box, else that box's centre (2,)."""
    origin = frame.to_local(np.zeros((1, 3)))[0, :2]
    xy = np.asarray(local_points[:, :2], dtype=np.float64)
    low, high = xy.min(axis=0), xy.max(axis=0)
    if np.all(origin >= low) and np.all(origin <= high):
        return origin
    return 0.5 * (low + high)


def prepare_query(points: np.ndarray, config: ModelConfig, *, level: bool = True,
                  gravity: np.ndarray | None = None,
                  sensor_origin: np.ndarray | tuple | None = (0.0, 0.0, 0.0),
                  free_space: FreeSpaceCriteria | None = FreeSpaceCriteria(),
                  workers: int = 1, stopwatch: Stopwatch | None = None) -> PreparedQuery:
    """The PreparedQuery of (Q, 3) caller ``points`` (no features yet).

    level / gravity: the levelling (``uppnet_runtime.local_frame.make_frame``; gravity (3,)
    points down in query coordinates). sensor_origin: (3,) where the scanner stood in query
    coordinates (None: unknown; a position outside the scan's x-y extent skips the free-space
    check with a warning). free_space: the check's criteria (None: off). stopwatch: receives
    "level", "pyramid" and "verify" (the rays).

    Raises:
        UnusableCloud: fewer than ``pose.min_points`` points after the voxel grid.
    """
    stopwatch = Stopwatch() if stopwatch is None else stopwatch
    query64 = np.asarray(points, dtype=np.float64)
    check_usable(query64, config, "query")
    with stopwatch.stage("level"):
        frame = make_frame(query64, config.geometry.voxel, level, gravity)
    with stopwatch.stage("pyramid"):
        local = frame.to_local(query64)
        cloud = prepare_cloud(local.astype(np.float32), config, workers=workers)
    rays = None
    if sensor_origin is not None and free_space is not None:
        with stopwatch.stage("verify"):
            sensor = frame.to_local(np.asarray(sensor_origin, np.float64).reshape(1, 3))[0]
            rays = ScanRays.build(local, sensor, config.geometry.voxel, free_space)
        if rays is None:
            warnings.warn(f"sensor origin {np.round(sensor_origin, 3).tolist()} lies outside "
                          "the scan's x-y extent: the free-space check is skipped "
                          "(--sensor-origin)", UppnetWarning, stacklevel=3)
    return PreparedQuery(frame=frame, local=local, cloud=cloud, rays=rays,
                         sensor_xy=sensor_xy(frame, cloud.points))
