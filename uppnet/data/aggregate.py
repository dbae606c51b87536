"""Aggregating scans into one map cloud: move each scan into the map frame, then voxelise."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample


def aggregate_scans(scans: Iterable[np.ndarray], poses_in_map: Iterable[np.ndarray], voxel: float,
                    batch_points: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Fuse scans into a voxelised map.

    scans: each (N_i,4) float32 x, y, z, reflectance in its sensor frame; poses_in_map: each (4,4)
    taking that scan's coordinates into the map frame; voxel: map resolution (m). Scans are
    voxelised in batches of about ``batch_points`` points (then once more together) to bound
    memory; the result is the centroid of each occupied voxel.
    Returns points (M,3) float32 and mean reflectance (M,) float32.
    """
    parts_xyz, parts_r, pending_xyz, pending_r, pending = [], [], [], [], 0
    for scan, pose in zip(scans, poses_in_map):
        pending_xyz.append(transform_points(pose, scan[:, :3]).astype(np.float32))
        pending_r.append(scan[:, 3])
        pending += len(scan)
        if pending >= batch_points:
            xyz, r = voxel_subsample(np.vstack(pending_xyz), voxel, np.concatenate(pending_r))
            parts_xyz.append(xyz)
            parts_r.append(r)
            pending_xyz, pending_r, pending = [], [], 0
    if pending_xyz:
        parts_xyz.append(np.vstack(pending_xyz))
        parts_r.append(np.concatenate(pending_r))
    return voxel_subsample(np.vstack(parts_xyz), voxel, np.concatenate(parts_r))
