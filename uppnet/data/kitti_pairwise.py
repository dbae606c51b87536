"""Balanced KITTI odometry pairs: one scan against another at least 10 m away.

The pairwise protocol of the registration literature on KITTI (introduced with FCGF, Choy et al.,
ICCV 2019, and reused by Predator, CoFiNet and GeoTransformer; the paper's KITTI column): test
sequences 08-10, each pair two single scans whose sensor positions are at least 10 m apart, a
pair registered when RE < 5 deg and TE < 2 m. Here, for one sequence:

* Frames: walking along the sequence from frame 0, the current frame i is paired with the first
  later frame j whose position is at least ``min_distance`` from i's; the walk goes on from
  j + 1, so no scan is in two pairs. A frame with no partner ends the walk.
* Map and query: the earlier scan (i) is the map, the later (j) the query; both stay raw .bin
  scans where they lie in the KITTI root (the index names them by relative path; nothing is
  copied). T = Pvelo(i)^-1 Pvelo(j) takes the query into the map's sensor frame.
* Ground truth: the poses as given. The real KITTI poses are off by up to a metre between
  distant frames, which is why FCGF refines each pair's T with ICP; ``refine_ground_truth`` does
  the same (Open3D point-to-point ICP at a ``refine_distance`` radius on both scans voxelised at
  ``map_voxel``) and keeps the ICP shift in the index (``gt_refine_shift_m``). Simulated poses are
  exact: leave it off.
* Statistics as KITTI-UPP's (``kitti_upp.pair_statistics`` on both scans voxelised at
  ``map_voxel``): rho_s, rho_p (both about 1: the pairs are balanced) and the overlap.
* Index fields: ``range`` 1 and ``hop`` 1 (the map is one scan, so every pair is one row of
  ``uppnet-bench run``), ``frames_apart`` j - i, ``distance_m``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.kitti import KittiSequence, list_sequences
from uppnet.data.kitti_upp import SPLITS, pair_statistics
from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.subsample import voxel_subsample


@dataclass(frozen=True)
class PairwiseCriteria:
    """min_distance: metres between the two scans' sensor positions; map_voxel: voxel (m) of the
    statistics and of the ground-truth refinement; overlap_radius: metres for the overlap
    statistic; refine_ground_truth / refine_distance: ICP on the given T (real KITTI poses) with
    this correspondence radius (m)."""

    min_distance: float = 10.0
    map_voxel: float = 0.3
    overlap_radius: float = 1.0
    refine_ground_truth: bool = False
    refine_distance: float = 0.5

    def __post_init__(self) -> None:
        if not self.min_distance > 0:
            raise UppnetError(f"the minimum distance between scans must be positive, got {self.min_distance}")
        if not (self.map_voxel > 0 and self.overlap_radius > 0 and self.refine_distance > 0):
            raise UppnetError("voxel, overlap radius and refinement distance must be positive")


def select_pairwise_frames(positions: np.ndarray, min_distance: float) -> list[tuple[int, int]]:
    """(i, j) frame pairs with j the first frame after i at least ``min_distance`` from it.

    positions: (N,3) float64 sensor positions. The walk restarts at j + 1 (module docstring).
    """
    pairs: list[tuple[int, int]] = []
    current = 0
    while current < len(positions):
        far = np.flatnonzero(np.linalg.norm(positions[current + 1:] - positions[current], axis=1) >= min_distance)
        if far.size == 0:
            break
        partner = current + 1 + int(far[0])
        pairs.append((current, partner))
        current = partner + 1
    return pairs


def _refined(map_points: np.ndarray, query_points: np.ndarray, transform: np.ndarray,
             criteria: PairwiseCriteria) -> np.ndarray:
    """``transform`` refined by Open3D point-to-point ICP of the query onto the map (both (N,3))."""
    import open3d as o3d

    def cloud(points: np.ndarray):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))

    result = o3d.pipelines.registration.registration_icp(
        cloud(query_points), cloud(map_points), criteria.refine_distance, transform,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
    return np.asarray(result.transformation, dtype=np.float64)


def sequence_pairs(sequence: KittiSequence, criteria: PairwiseCriteria, progress: bool = True) -> list[PairRecord]:
    """The pairwise records of one sequence (paths absolute; ``to_json`` makes them relative)."""
    sequence.check_scans()
    positions = sequence.positions()
    records = []
    frames = select_pairwise_frames(positions, criteria.min_distance)
    for first, second in tqdm(frames, desc=f"kitti-pairwise {sequence.name}", unit="pair", disable=not progress):
        map_points = voxel_subsample(sequence.load_scan(first)[:, :3], criteria.map_voxel)
        query_points = sequence.load_scan(second)[:, :3]
        transform = np.linalg.inv(sequence.velodyne_poses[first]) @ sequence.velodyne_poses[second]
        extra = {"distance_m": float(np.linalg.norm(positions[second] - positions[first])),
                 "frames_apart": second - first}
        if criteria.refine_ground_truth:
            refined = _refined(map_points, voxel_subsample(query_points, criteria.map_voxel), transform, criteria)
            extra["gt_refine_shift_m"] = float(np.linalg.norm(refined[:3, 3] - transform[:3, 3]))
            transform = refined
        stats = pair_statistics(map_points, cKDTree(map_points), query_points, transform, criteria)
        extra.update({k: stats[k] for k in ("n_map", "n_query", "n_query_voxelised")})
        records.append(PairRecord(map=sequence.scan_path(first).resolve(), query=sequence.scan_path(second).resolve(),
                                  T=transform, rho_s=stats["rho_s"], rho_p=stats["rho_p"], overlap=stats["overlap"],
                                  sequence=sequence.name, query_frame=second, map_frames=(first,), range=1,
                                  hop=1, extra=extra))
    return records


def build_pairwise_split(root: Path, out: Path, split: str = "test", criteria: PairwiseCriteria = PairwiseCriteria(),
                         sequences: list[str] | None = None, progress: bool = True) -> Path:
    """Write ``out/<split>/pairs.jsonl`` of the KITTI root's sequences (default: the split's);
    resumable per sequence, refused when ``out`` was built with other settings. Returns the index."""
    root, folder = Path(root), Path(out) / split
    wanted = list(sequences) if sequences is not None else list(SPLITS[split])
    present = [s for s in wanted if s in set(list_sequences(root))]
    if not present:
        raise UppnetError(f"none of the sequences {wanted} found", root / "sequences")
    settings = {"protocol": "kitti-pairwise", "criteria": asdict(criteria), "root": str(root.resolve()),
                "sequences": present}
    settings_path, index = folder / "build.json", folder / "pairs.jsonl"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != settings:
            raise UppnetError("output was built with other settings; choose another --out", settings_path)
    else:
        write_text_atomic(settings_path, json.dumps(settings, indent=1) + "\n")
    for name in sorted(set(wanted) - set(present)):
        tqdm.write(f"kitti-pairwise: sequence {name} not in {root}, skipped")
    for name in present:
        part = folder / "parts" / f"{name}.jsonl"
        if not part.is_file():
            records = sequence_pairs(KittiSequence(root, name), criteria, progress)
            if not records:
                raise UppnetError(f"sequence {name} has no two scans {criteria.min_distance:g} m apart",
                                  root / "poses" / f"{name}.txt")
            part.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(part, "".join(json.dumps(r.to_json(folder)) + "\n" for r in records))
    write_text_atomic(index, "".join((folder / "parts" / f"{name}.jsonl").read_text() for name in present))
    load_pairs(index)
    return index
