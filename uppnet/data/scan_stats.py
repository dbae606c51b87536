"""How a scan looks to the model: the share of ground voxels and how scattered the rest is.

Both are measured on the scan voxelised at ``voxel`` (1 m, the model's voxel):

* ground: a voxel whose points lie on average less than ``ground_band`` above the lowest point of
  their ``ground_cell`` x ``ground_cell`` column (a local ground estimate);
* scattering: for each non-ground voxel with at least ``min_points`` points, lambda_3 / lambda_1 of
  its points' covariance (0 for a plane or a line, 1 for an isotropic cloud such as foliage);
  the mean over those voxels.

The same numbers for a real KITTI scan and a simulated one show how far the simulator is from real
data (``uppnet-data stats``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet.data.kitti import KittiSequence
from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class ScanStatsConfig:
    """voxel: analysis voxel (m); ground_cell: column size of the local ground estimate (m);
    ground_band: height above it that still counts as ground (m); min_points: points a voxel needs
    for its scattering; max_range: only points within this horizontal range (m), 0 = all."""

    voxel: float = 1.0
    ground_cell: float = 2.0
    ground_band: float = 0.3
    min_points: int = 5
    max_range: float = 0.0


@dataclass(frozen=True)
class ScanStats:
    """ground_share: fraction of occupied voxels that are ground; scattering: mean lambda3/lambda1
    of the non-ground voxels; voxels: occupied voxels; points: points analysed; reach: the 99th
    percentile of the points' horizontal range (m)."""

    ground_share: float
    scattering: float
    voxels: int
    points: int
    reach: float


def scan_statistics(points: np.ndarray, config: ScanStatsConfig = ScanStatsConfig()) -> ScanStats:
    """Statistics of one scan: points (N,3+) in its sensor frame (z up)."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    p = p[np.isfinite(p).all(axis=1)]
    horizontal = np.linalg.norm(p[:, :2], axis=1)
    if config.max_range > 0:
        p, horizontal = p[horizontal < config.max_range], horizontal[horizontal < config.max_range]
    if len(p) < config.min_points:
        raise UppnetError(f"scan_statistics: need at least {config.min_points} points, got {len(p)}")
    _, voxel_of, counts = np.unique(np.floor(p / config.voxel).astype(np.int64), axis=0,
                                    return_inverse=True, return_counts=True)
    voxel_of = voxel_of.ravel()
    _, column_of = np.unique(np.floor(p[:, :2] / config.ground_cell).astype(np.int64), axis=0,
                             return_inverse=True)
    column_of = column_of.ravel()
    lowest = np.full(column_of.max() + 1, np.inf)
    np.minimum.at(lowest, column_of, p[:, 2])
    height = np.bincount(voxel_of, p[:, 2] - lowest[column_of], len(counts)) / counts
    ground = height < config.ground_band
    mean = np.stack([np.bincount(voxel_of, p[:, k], len(counts)) for k in range(3)], 1) / counts[:, None]
    d = p - mean[voxel_of]
    covariance = np.stack([np.bincount(voxel_of, d[:, i] * d[:, j], len(counts))
                           for i in range(3) for j in range(3)], 1).reshape(-1, 3, 3) / counts[:, None, None]
    analysed = ~ground & (counts >= config.min_points)
    eigen = np.linalg.eigvalsh(covariance[analysed])  # ascending
    scattering = float(np.mean(eigen[:, 0] / np.maximum(eigen[:, 2], 1e-12))) if len(eigen) else 0.0
    return ScanStats(float(ground.mean()), scattering, int(len(counts)), int(len(p)),
                     float(np.percentile(horizontal, 99)))


@dataclass(frozen=True)
class SequenceStats:
    """Per-frame statistics of some frames of one sequence."""

    root: Path
    sequence: str
    frames: tuple[int, ...]
    stats: tuple[ScanStats, ...]

    def summary(self) -> str:
        ground = np.mean([s.ground_share for s in self.stats])
        scattering = np.mean([s.scattering for s in self.stats])
        reach = np.mean([s.reach for s in self.stats])
        points = np.mean([s.points for s in self.stats])
        return (f"{self.root}/{self.sequence} frames {list(self.frames)}: ground voxels {100 * ground:.1f}%, "
                f"scattering {scattering:.3f}, points {points:.0f}, 99% range {reach:.1f} m")


def sequence_statistics(root: Path, name: str, frames: list[int],
                        config: ScanStatsConfig = ScanStatsConfig()) -> SequenceStats:
    """``scan_statistics`` of the given frames of sequence ``name`` under a KITTI root."""
    sequence = KittiSequence(Path(root), name)
    stats = tuple(scan_statistics(sequence.load_scan(f), config) for f in frames)
    return SequenceStats(Path(root), name, tuple(frames), stats)
