"""Data: a simulated LiDAR world in KITTI layout, a KITTI reader and the KITTI-UPP pair builder."""

from __future__ import annotations

import numpy as np

from uppnet_runtime.errors import UppnetError


def synthetic_pair(seed: int = 0, range_: int = 60, hop: int = 10, sensor: str = "hdl64",
                   map_voxel: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One real, small KITTI-UPP style pair from the simulator (a few seconds).

    Builds a 3 x 3 block world (seed ``seed``), drives ``range_`` frames, aggregates frames
    {0, hop, 2*hop, ...} into a map voxelised at ``map_voxel`` in the Velodyne frame of frame 0,
    and takes as query the raw scan of the frame ``hop // 2`` after the map frame nearest the middle
    (for hop 1: the middle frame, left out of the map).
    Returns map_points (N,3) float32, query_points (M,3) float32 (sensor frame) and the ground
    truth T (4,4) float64 with map ~= T @ query.
    """
    from uppnet.data.aggregate import aggregate_scans
    from uppnet.data.lidar import get_sensor, simulate_scan
    from uppnet.data.trajectory import drive
    from uppnet.data.world import build_world
    from uppnet.data.world_parts import WorldConfig

    if range_ < 2 or hop < 1 or hop >= range_:
        raise UppnetError(f"synthetic_pair: need range_ >= 2 and 1 <= hop < range_, got {range_}, {hop}")
    model = get_sensor(sensor)
    world = build_world(WorldConfig(seed=seed, blocks=(3, 3), block_spacing=110.0))
    poses = drive(world.roads, world.terrain, range_, seed=seed)
    rng = np.random.default_rng(seed)
    map_frames = list(range(0, range_, hop))
    middle = map_frames[len(map_frames) // 2]
    query_frame = min(middle + hop // 2, range_ - 1)
    map_frames = [f for f in map_frames if f != query_frame]
    world_to_map = np.linalg.inv(poses[0])
    scans = [simulate_scan(world.scene, world.materials, model, poses[f], rng, threads=1) for f in map_frames]
    map_points, _ = aggregate_scans(scans, [world_to_map @ poses[f] for f in map_frames], map_voxel)
    query = simulate_scan(world.scene, world.materials, model, poses[query_frame], rng, threads=1)
    return map_points, np.ascontiguousarray(query[:, :3]), world_to_map @ poses[query_frame]


__all__ = ["synthetic_pair"]
