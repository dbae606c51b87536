"""Real-data pairs from the KITTI odometry excerpt (sequence 00, a few consecutive frames).

For every frame i: the query is scan i cropped to ``crop_radius`` metres (ground-plane distance)
around the sensor, under a random rotation (about all axes, up to ``max_rotation_deg``) and a random
horizontal offset; the map is the other frames aggregated in the frame-0 Velodyne frame (Velodyne
pose of frame j = Tr^-1 P_j Tr, read with ``uppnet.data.kitti.KittiSequence``) and voxelised at
``map_voxel``. Ground truth: map ~= T @ query with T = pose_i @ A^-1, A the applied motion; the
sensor then stands at A's translation in query coordinates (``BenchPair.sensor_origin``).
Pairs are built in memory, deterministically from ``seed``.

``tilted_pairs`` builds the same pairs for the tilt experiment (``uppnet-bench tilt``): the
applied motion is a random yaw (any heading) and horizontal offset, then a tip by a SET angle
about a random horizontal axis, so the query's up axis is exactly that angle away from the map's.
Every angle reuses the same yaw, axis and offset per frame (and repeat): only the angle changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet.bench.evaluate import BenchPair
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import (axis_angle_rotation, invert_transform, make_transform,
                                random_rotation, rotation_about_z, transform_points)
from uppnet_runtime.subsample import voxel_subsample


@dataclass(frozen=True)
class RealPairParams:
    """crop_radius: query crop (m, ground-plane distance from the sensor).
    max_rotation_deg: largest random rotation angle of the query (180 = any rotation).
    max_offset: largest random horizontal offset of the query (m).
    map_voxel: voxel of the aggregated map (m).
    sequence: the KITTI sequence name inside the excerpt.
    """

    crop_radius: float = 25.0
    max_rotation_deg: float = 180.0
    max_offset: float = 10.0
    map_voxel: float = 0.1
    sequence: str = "00"


def excerpt_available(root: str | Path) -> bool:
    """True when ``root`` holds ``sequences/<seq>/velodyne`` and the poses."""
    root = Path(root)
    return (root / "sequences").is_dir() and (root / "poses").is_dir()


@dataclass(frozen=True, eq=False)
class _Excerpt:
    """The excerpt's scans (frame -> (N, 3) float32, Velodyne frame) and Velodyne poses."""

    root: Path
    frames: list[int]
    scans: dict
    poses: np.ndarray

    def map_without(self, frame: int, voxel: float) -> np.ndarray:
        """The other frames aggregated in the frame-0 Velodyne frame, voxelised."""
        others = [f for f in self.frames if f != frame]
        aggregated = np.concatenate([transform_points(self.poses[f], self.scans[f]) for f in others])
        return voxel_subsample(aggregated, voxel)

    def crop(self, frame: int, radius: float) -> np.ndarray:
        """Scan ``frame`` within ``radius`` (ground-plane distance) of the sensor."""
        scan = self.scans[frame]
        return scan[np.linalg.norm(scan[:, :2], axis=1) <= radius]


def _load_excerpt(root: Path, params: RealPairParams) -> _Excerpt:
    from uppnet.data.kitti import KittiSequence

    if not excerpt_available(root):
        raise UppnetError("not a KITTI odometry folder (needs sequences/ and poses/)", root)
    sequence = KittiSequence(root, params.sequence)
    frames = [f for f in range(sequence.num_frames) if sequence.scan_path(f).is_file()]
    if len(frames) < 2:
        raise UppnetError("the excerpt needs at least two scans", sequence.folder)
    scans = {f: np.asarray(sequence.load_scan(f)[:, :3], dtype=np.float32) for f in frames}
    return _Excerpt(root, frames, scans, sequence.velodyne_poses)


def _pair(excerpt: _Excerpt, frame: int, map_points: np.ndarray, query: np.ndarray,
          motion: np.ndarray, pair_id: str, index_name: str, map_key: str,
          params: RealPairParams, labels: dict | None = None) -> BenchPair:
    """The BenchPair of ``query`` moved by ``motion`` against ``map_points``."""
    from uppnet_runtime.metrics import point_imbalance, spatial_imbalance

    moved = transform_points(motion, query).astype(np.float32)
    truth = excerpt.poses[frame] @ invert_transform(motion)
    return BenchPair(
        pair_id=pair_id, index=index_name, load_map=(lambda m=map_points: m),
        load_query=(lambda q=moved: q), T=truth, map_key=map_key,
        rho_s=spatial_imbalance(map_points, moved), rho_p=point_imbalance(map_points, moved),
        sequence=params.sequence, query_frame=frame, range=len(excerpt.frames) - 1, hop=1,
        labels=dict(labels or {}), sensor_origin=tuple(float(v) for v in motion[:3, 3]))


def real_pairs(root: str | Path, params: RealPairParams = RealPairParams(),
               seed: int = 0) -> list[BenchPair]:
    """The real pairs of the excerpt at ``root`` (one per frame), or UppnetError when absent."""
    root = Path(root)
    excerpt = _load_excerpt(root, params)
    rng = np.random.default_rng(seed)
    index_name = f"real:{root.name}:seq{params.sequence}:r{params.crop_radius:g}:seed{seed}"
    pairs = []
    for frame in excerpt.frames:
        map_points = excerpt.map_without(frame, params.map_voxel)
        query = excerpt.crop(frame, params.crop_radius)
        offset = np.zeros(3)
        offset[:2] = rng.uniform(-params.max_offset, params.max_offset, size=2)
        motion = make_transform(random_rotation(rng, params.max_rotation_deg), offset)
        pairs.append(_pair(excerpt, frame, map_points, query, motion,
                           f"{params.sequence}/{frame:06d}", index_name,
                           f"{index_name}:without{frame}", params))
    return pairs


def tilt_rotation(angle_deg: float, heading_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_deg`` about the horizontal axis (cos h, sin h, 0): it turns the
    up axis (0, 0, 1) by exactly that angle (the identity for 0)."""
    axis = np.array([np.cos(heading_rad), np.sin(heading_rad), 0.0])
    return axis_angle_rotation(axis, np.deg2rad(float(angle_deg)))


def tilted_pairs(root: str | Path, angles_deg: tuple[float, ...],
                 params: RealPairParams = RealPairParams(), seed: int = 0,
                 repeats: int = 1) -> list[BenchPair]:
    """The tilt experiment's pairs: for every frame, repeat and angle, the cropped scan under
    ``tilt_rotation(angle, random axis heading) @ yaw`` and a random horizontal offset (module
    docstring). One index for all angles (so a map is prepared once per frame); every pair's
    ``labels`` hold ``tilt_deg`` and ``repeat``. UppnetError when the excerpt is absent."""
    if repeats < 1:
        raise UppnetError(f"tilt repeats must be >= 1, got {repeats}")
    if not angles_deg:
        raise UppnetError("the tilt experiment needs at least one angle")
    root = Path(root)
    excerpt = _load_excerpt(root, params)
    index_name = f"tilt:{root.name}:seq{params.sequence}:r{params.crop_radius:g}:seed{seed}"
    rng = np.random.default_rng(seed)
    pairs = []
    for frame in excerpt.frames:
        map_points = excerpt.map_without(frame, params.map_voxel)
        query = excerpt.crop(frame, params.crop_radius)
        for repeat in range(repeats):
            yaw, heading = rng.uniform(0.0, 2.0 * np.pi, size=2)
            offset = np.zeros(3)
            offset[:2] = rng.uniform(-params.max_offset, params.max_offset, size=2)
            for angle in angles_deg:
                motion = make_transform(tilt_rotation(angle, heading) @ rotation_about_z(yaw),
                                        offset)
                pairs.append(_pair(excerpt, frame, map_points, query, motion,
                                   f"{params.sequence}/{frame:06d}@tilt{float(angle):g}#{repeat}",
                                   index_name, f"{index_name}:without{frame}", params,
                                   {"tilt_deg": float(angle), "repeat": repeat}))
    return pairs
