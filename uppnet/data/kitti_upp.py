"""The KITTI-UPP pair builder (paper Sec. 4.1 and appendix "Dataset").

For one sequence with N frames and criteria (range R, hop H):

* Map windows: R consecutive frames starting at 0, S, 2S, ... (stride S = R/2 rounded down to a
  multiple of H, at least H) while the window fits, plus one last window ending at the last frame
  when frames would be left uncovered (a sequence shorter than R gives one window of all frames).
  A map aggregates the frames {start + H*i : H*i < R} of its window.
* Queries: candidate frames are those H//2 after a multiple of H (all frames for H = 1); walking
  along the sequence, a candidate becomes a query when it is at least ``min_query_distance`` from
  the previous query's position. Every start is a multiple of H, so for H >= 2 no map frame is ever
  a query frame. For H = 1 there is no in-between frame: the query frames are then left out of
  every map (a map aggregates its window's frames minus all selected query frames).
* Pairing: each query goes to the map whose centre (mean position of its frames) is nearest to the
  query's position. Only maps that receive a query are written.
* Map frame: the Velodyne frame of the map's first frame. T = Pvelo(first)^-1 Pvelo(query).
* Stored: the map voxelised at ``map_voxel`` (centroids, with mean reflectance) as .npy (N,4) or
  .ply; the query as a byte copy of its raw .bin scan.
* Statistics (on the query voxelised at ``map_voxel``, so both clouds have the same resolution):
  rho_s and rho_p (runtime.metrics), and overlap = fraction of those query points that, moved by
  T, have a map point within ``overlap_radius``.
* Maps from another sensor (``map_root``): the maps are aggregated from the same sequence of a
  second root, simulated with the same seed, frames and world but another sensor; its poses must
  equal the query root's (``check_same_drive``), so T is unchanged.
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.aggregate import aggregate_scans
from uppnet.data.kitti import KittiSequence, list_sequences
from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.atomic import atomic_path, write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud, write_point_cloud
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05"),
    "val": ("06", "07"),
    "test": ("08", "09", "10"),
}


@dataclass(frozen=True)
class UppCriteria:
    """range_: frames per map window; hop: aggregate every hop-th frame; map_voxel: stored map
    resolution (m); map_format: "npy" or "ply"; min_query_distance: metres between consecutive
    queries; map_stride: frames between window starts (None: range_/2 rounded down to a multiple
    of hop); overlap_radius: metres for the overlap statistic."""

    range_: int = 300
    hop: int = 10
    map_voxel: float = 0.2
    map_format: str = "npy"
    min_query_distance: float = 10.0
    map_stride: int | None = None
    overlap_radius: float = 1.0

    def __post_init__(self) -> None:
        if self.range_ < 2 or self.hop < 1 or self.hop >= self.range_:
            raise UppnetError(f"need range >= 2 and 1 <= hop < range, got range {self.range_}, hop {self.hop}")
        if self.map_format not in ("npy", "ply"):
            raise UppnetError(f"map format must be npy or ply, got {self.map_format}")
        if self.map_voxel <= 0 or self.min_query_distance < 0 or self.overlap_radius <= 0:
            raise UppnetError("map voxel and overlap radius must be positive, query distance >= 0")

    @property
    def stride(self) -> int:
        if self.map_stride is not None:
            return max(self.hop, self.map_stride // self.hop * self.hop)
        return max(self.hop, (self.range_ // 2) // self.hop * self.hop)


@dataclass(frozen=True)
class MapWindow:
    """A map: its first frame and the frames it aggregates (sorted)."""

    start: int
    frames: tuple[int, ...]


def plan_windows(num_frames: int, criteria: UppCriteria) -> list[int]:
    """Start frames of the map windows (each a multiple of hop)."""
    if num_frames <= criteria.range_:
        return [0]
    starts = list(range(0, num_frames - criteria.range_ + 1, criteria.stride))
    if starts[-1] + criteria.range_ < num_frames:
        starts.append((num_frames - criteria.range_) // criteria.hop * criteria.hop)
    return sorted(set(starts))


def select_queries(positions: np.ndarray, criteria: UppCriteria) -> list[int]:
    """Query frames: candidates hop//2 off the map frames, at least min_query_distance apart.

    positions: (N,3) float64 sensor positions of all frames.
    """
    phase = criteria.hop // 2
    queries: list[int] = []
    for frame in range(phase, len(positions), criteria.hop):
        if not queries or np.linalg.norm(positions[frame] - positions[queries[-1]]) >= criteria.min_query_distance:
            queries.append(frame)
    return queries


def plan_maps(num_frames: int, queries: list[int], criteria: UppCriteria) -> list[MapWindow]:
    """The map windows with their aggregated frames; query frames are never map frames."""
    excluded = set(queries)
    windows = []
    for start in plan_windows(num_frames, criteria):
        end = min(start + criteria.range_, num_frames)
        frames = tuple(f for f in range(start, end, criteria.hop) if f not in excluded)
        if frames:
            windows.append(MapWindow(start, frames))
    return windows


def pair_queries(positions: np.ndarray, queries: list[int], windows: list[MapWindow]) -> list[int]:
    """For each query, the index of the window whose centre (mean frame position) is nearest."""
    centres = np.stack([positions[list(w.frames)].mean(axis=0) for w in windows])
    return [int(np.argmin(np.linalg.norm(centres - positions[q], axis=1))) for q in queries]


def pair_statistics(map_points: np.ndarray, map_tree: cKDTree, query_points: np.ndarray,
                    transform: np.ndarray, criteria: UppCriteria) -> dict:
    """rho_s, rho_p and overlap of one pair (see the module docstring). Inputs (N,3) / (M,3).

    criteria: its ``map_voxel`` and ``overlap_radius`` (a ``kitti_pairwise.PairwiseCriteria`` has
    both too)."""
    query = voxel_subsample(query_points, criteria.map_voxel)
    distance, _ = map_tree.query(transform_points(transform, query), distance_upper_bound=criteria.overlap_radius)
    return {"rho_s": float(spatial_imbalance(map_points, query)), "rho_p": float(point_imbalance(map_points, query)),
            "overlap": float(np.mean(np.isfinite(distance))), "n_map": int(len(map_points)),
            "n_query_voxelised": int(len(query)), "n_query": int(len(query_points))}


def check_same_drive(query_sequence: KittiSequence, map_sequence: KittiSequence,
                     tolerance: float = 1e-4) -> None:
    """UppnetError (one line) unless both sequences have the same poses (within ``tolerance`` m of
    the pose entries) and, when simulated, the same world (synth.json's world settings)."""
    from uppnet.data.synth import WORLD_KEYS, read_provenance

    where = map_sequence.root / "poses" / f"{map_sequence.name}.txt"
    query_poses, map_poses = query_sequence.velodyne_poses, map_sequence.velodyne_poses
    if len(query_poses) != len(map_poses):
        raise UppnetError(f"map root has {len(map_poses)} frames of sequence {map_sequence.name}, the query "
                          f"root {len(query_poses)}: simulate both with the same --frames and --seed", where)
    error = float(np.abs(query_poses - map_poses).max())
    if error > tolerance:
        raise UppnetError(f"poses of sequence {map_sequence.name} differ from the query root's by up to "
                          f"{error:.3g} m: not the same drive (simulate both with the same --seed, --frames, "
                          f"--style)", where)
    query_info, map_info = read_provenance(query_sequence.folder), read_provenance(map_sequence.folder)
    if query_info is not None and map_info is not None:
        differ = [k for k in WORLD_KEYS if query_info.get(k) != map_info.get(k)]
        if differ:
            raise UppnetError(f"sequence {map_sequence.name} was simulated in another world than the query "
                              f"root's (differs in {', '.join(differ)})", map_sequence.folder / "synth.json")


def _write_map(path: Path, sequence: KittiSequence, window: MapWindow, voxel: float) -> None:
    """Aggregate a window's frames in the Velodyne frame of its first frame; atomic write
    (``write_point_cloud`` writes through a partial file)."""
    world_to_map = np.linalg.inv(sequence.velodyne_poses[window.start])
    scans = (sequence.load_scan(f) for f in window.frames)
    poses = [world_to_map @ sequence.velodyne_poses[f] for f in window.frames]
    points, reflectance = aggregate_scans(scans, poses, voxel)
    write_point_cloud(path, points, reflectance)


def _copy_atomic(source: Path, destination: Path) -> None:
    with atomic_path(destination) as temporary:
        shutil.copyfile(source, temporary)


def build_sequence_pairs(sequence: KittiSequence, out: Path, criteria: UppCriteria,
                         progress: bool = True, map_sequence: KittiSequence | None = None) -> list[PairRecord]:
    """Write the maps and queries of one sequence under ``out`` and return its pair records.

    map_sequence: the same sequence of another root (another sensor) to aggregate the maps from;
    its poses must equal ``sequence``'s (default: ``sequence`` itself).
    """
    sequence.check_scans()
    if map_sequence is None:
        map_sequence = sequence
    else:
        check_same_drive(sequence, map_sequence)
        map_sequence.check_scans()
    positions = sequence.positions()
    queries = select_queries(positions, criteria)
    windows = plan_maps(sequence.num_frames, queries, criteria)
    owners = pair_queries(positions, queries, windows)
    records = []
    for w in tqdm(sorted(set(owners)), desc=f"kitti-upp {sequence.name}", unit="map", disable=not progress):
        window = windows[w]
        map_path = out / "maps" / f"{sequence.name}_{window.start:06d}.{criteria.map_format}"
        map_path.parent.mkdir(parents=True, exist_ok=True)
        if not map_path.is_file():
            _write_map(map_path, map_sequence, window, criteria.map_voxel)
        map_points = read_point_cloud(map_path)
        tree = cKDTree(map_points)
        map_pose_inv = np.linalg.inv(sequence.velodyne_poses[window.start])
        for query in (q for q, owner in zip(queries, owners) if owner == w):
            query_path = out / "queries" / f"{sequence.name}_{query:06d}.bin"
            query_path.parent.mkdir(parents=True, exist_ok=True)
            if not query_path.is_file():
                _copy_atomic(sequence.scan_path(query), query_path)
            transform = map_pose_inv @ sequence.velodyne_poses[query]
            stats = pair_statistics(map_points, tree, read_point_cloud(query_path), transform, criteria)
            extra = {k: stats[k] for k in ("n_map", "n_query", "n_query_voxelised")}
            extra.update(map_start=window.start, map_voxel=criteria.map_voxel)
            records.append(PairRecord(map=map_path, query=query_path, T=transform, rho_s=stats["rho_s"],
                                      rho_p=stats["rho_p"], overlap=stats["overlap"], sequence=sequence.name,
                                      query_frame=query, map_frames=window.frames, range=criteria.range_,
                                      hop=criteria.hop, extra=extra))
    return sorted(records, key=lambda r: r.query_frame)


def _build_settings(criteria: UppCriteria, root: Path, sequences: list[str], map_root: Path | None) -> dict:
    settings = {"criteria": {k: v for k, v in asdict(criteria).items()}, "stride": criteria.stride,
                "root": str(Path(root).resolve()), "sequences": sequences}
    if map_root is not None:
        settings["map_root"] = str(Path(map_root).resolve())
    return settings


def _build_part(root: Path, name: str, folder: Path, criteria: UppCriteria, progress: bool,
                map_root: Path | None = None) -> Path:
    """Build one sequence's pairs and write them to folder/parts/<name>.jsonl (atomic)."""
    map_sequence = None if map_root is None else KittiSequence(Path(map_root), name)
    records = build_sequence_pairs(KittiSequence(root, name), folder, criteria, progress, map_sequence)
    part = folder / "parts" / f"{name}.jsonl"
    write_text_atomic(part, "".join(json.dumps(r.to_json(folder)) + "\n" for r in records))
    return part


def build_split(root: Path, out: Path, split: str, criteria: UppCriteria,
                sequences: list[str] | None = None, progress: bool = True, workers: int = 1,
                map_root: Path | None = None) -> Path:
    """Build ``out/<split>/pairs.jsonl`` (+ maps/, queries/, parts/) from the KITTI root; resumable.

    sequences: override the split's KITTI sequences; workers: sequences built in parallel
    processes (each single-threaded); map_root: aggregate the maps from the same sequences of this
    root (another sensor, same drive: checked) instead of ``root``. Sequences of the split that
    the root lacks are skipped (with a note on stderr); none present is an error. Returns the
    index path.
    """
    root, folder = Path(root), Path(out) / split
    index = folder / "pairs.jsonl"
    wanted = list(sequences) if sequences is not None else list(SPLITS[split])
    present = [s for s in wanted if s in set(list_sequences(root))]
    if not present:
        raise UppnetError(f"none of the {split} sequences {wanted} found", root / "sequences")
    if map_root is not None:
        lacking = sorted(set(present) - set(list_sequences(Path(map_root))))
        if lacking:
            raise UppnetError(f"map root lacks sequences {lacking} of the query root", Path(map_root) / "sequences")
        for name in present:
            check_same_drive(KittiSequence(root, name), KittiSequence(Path(map_root), name))
    settings = _build_settings(criteria, root, present, map_root)
    settings_path = folder / "build.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != settings:
            raise UppnetError("output was built with other settings; choose another --out", settings_path)
        if index.is_file():
            return index
    else:
        write_text_atomic(settings_path, json.dumps(settings, indent=1) + "\n")
    for name in sorted(set(wanted) - set(present)):
        tqdm.write(f"kitti-upp: sequence {name} not in {root}, skipped")
    todo = [name for name in present if not (folder / "parts" / f"{name}.jsonl").is_file()]
    if workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(min(workers, len(todo))) as pool:
            jobs = [pool.submit(_build_part, root, name, folder, criteria, False, map_root) for name in todo]
            for job in tqdm(as_completed(jobs), total=len(jobs), desc=f"kitti-upp {split}",
                            unit="sequence", disable=not progress):
                job.result()
    else:
        for name in todo:
            _build_part(root, name, folder, criteria, progress, map_root)
    lines = [(folder / "parts" / f"{name}.jsonl").read_text() for name in present]
    write_text_atomic(index, "".join(lines))
    load_pairs(index)
    return index
