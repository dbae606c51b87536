"""Real-data pairs from the KITTI odometry excerpt (sequence 00, a few consecutive frames).

For every frame i: the query is scan i cropped to ``crop_radius`` metres (ground-plane distance)
around the sensor, under a random rotation (about all axes, up to ``max_rotation_deg``) and a random
horizontal offset; the map is the other frames aggregated in the frame-0 Velodyne frame (Velodyne
pose of frame j = Tr^-1 P_j Tr, read with ``uppnet.data.kitti.KittiSequence``) and voxelised at
``map_voxel``. Ground truth: map ~= T @ query with T = pose_i @ A^-1, A the applied motion.
Pairs are built in memory, deterministically from ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet.bench.evaluate import BenchPair
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import invert_transform, make_transform, random_rotation, transform_points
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


def real_pairs(root: str | Path, params: RealPairParams = RealPairParams(),
               seed: int = 0) -> list[BenchPair]:
    """The real pairs of the excerpt at ``root`` (one per frame), or UppnetError when absent."""
    from uppnet.data.kitti import KittiSequence
    from uppnet_runtime.metrics import point_imbalance, spatial_imbalance

    root = Path(root)
    if not excerpt_available(root):
        raise UppnetError("not a KITTI odometry folder (needs sequences/ and poses/)", root)
    sequence = KittiSequence(root, params.sequence)
    poses = sequence.velodyne_poses
    frames = [f for f in range(sequence.num_frames) if sequence.scan_path(f).is_file()]
    if len(frames) < 2:
        raise UppnetError("the excerpt needs at least two scans", sequence.folder)
    scans = {f: np.asarray(sequence.load_scan(f)[:, :3], dtype=np.float32) for f in frames}
    rng = np.random.default_rng(seed)
    index_name = f"real:{root.name}:seq{params.sequence}:r{params.crop_radius:g}:seed{seed}"
    pairs = []
    for frame in frames:
        others = [f for f in frames if f != frame]
        aggregated = np.concatenate([transform_points(poses[f], scans[f]) for f in others])
        map_points = voxel_subsample(aggregated, params.map_voxel)
        scan = scans[frame]
        query = scan[np.linalg.norm(scan[:, :2], axis=1) <= params.crop_radius]
        offset = np.zeros(3)
        offset[:2] = rng.uniform(-params.max_offset, params.max_offset, size=2)
        motion = make_transform(random_rotation(rng, params.max_rotation_deg), offset)
        moved = transform_points(motion, query).astype(np.float32)
        truth = poses[frame] @ invert_transform(motion)
        pairs.append(BenchPair(
            pair_id=f"{params.sequence}/{frame:06d}", index=index_name,
            load_map=(lambda m=map_points: m), load_query=(lambda q=moved: q), T=truth,
            map_key=f"{index_name}:without{frame}",
            rho_s=spatial_imbalance(map_points, moved), rho_p=point_imbalance(map_points, moved),
            sequence=params.sequence, query_frame=frame, range=len(others), hop=1))
    return pairs
