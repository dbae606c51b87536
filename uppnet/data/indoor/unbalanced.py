"""ScanNet-style unbalanced pairs: one depth frame (the query) against its scene's reconstruction.

For each scene of a split (``scenes.split_members``):

* **queries**: frames ``query_every // 2``, ``query_every // 2 + query_every``, ... whose image has
  at least ``min_valid`` valid pixels; each is back-projected, voxelised at ``query_voxel`` and
  stored in its camera frame (``queries/SCENE_FFFFFF.npy``);
* **map**: every other frame of the scene, back-projected up to ``map_max_depth`` (the near,
  less noisy part, as a TSDF fusion weights it), moved into the scene's world frame and fused as
  voxel centroids at ``map_voxel`` (``maps/SCENE.npy``): the dense reconstruction, which holds no
  query frame;
* **T** = the query's camera-to-world pose, so ``map ~= T @ query``; the map frame is the world
  (z up), as a ScanNet mesh;
* statistics on the query voxelised at the map voxel: ``rho_s``, ``rho_p`` and ``overlap`` (share of
  query points with a map point within ``overlap_radius`` under T).

Written like KITTI-UPP: ``OUT/<split>/pairs.jsonl``, ``maps/``, ``queries/``, ``parts/SCENE.jsonl``
(the resume points) and ``build.json`` (the settings; others are refused). Lines carry ``kind``
"scannet", the scene's ``style`` and ``layout``, ``split``, ``map_voxel`` and ``query_voxel``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.indoor.scenes import IndoorScene, split_members
from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud, write_point_cloud
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample


@dataclass(frozen=True)
class ScanNetCriteria:
    """Settings of the ScanNet-style pairs (see the module docstring; lengths in metres)."""

    map_voxel: float = 0.02
    map_max_depth: float = 4.0
    query_every: int = 20
    query_voxel: float = 0.01
    min_valid: float = 0.3
    overlap_radius: float = 0.05

    def __post_init__(self) -> None:
        if self.query_every < 2:
            raise UppnetError(f"--query-every must be >= 2, got {self.query_every}")
        if min(self.map_voxel, self.query_voxel, self.map_max_depth, self.overlap_radius) <= 0:
            raise UppnetError("voxels, the map depth limit and the overlap radius must be positive")
        if not 0.0 <= self.min_valid < 1.0:
            raise UppnetError(f"--min-valid must lie in [0, 1), got {self.min_valid}")


def fuse_frames(scene: IndoorScene, frames: list[int], voxel: float, max_depth: float, world_to_target: np.ndarray,
                batch_points: int = 3_000_000) -> np.ndarray:
    """Frames of ``scene`` back-projected (up to ``max_depth``), moved into the target frame and
    fused as voxel centroids at ``voxel``: (N,3) float32. Each frame is voxelised first, then the
    batches, then the whole."""
    parts, pending, count = [], [], 0
    for frame in frames:
        points = voxel_subsample(scene.points(frame, max_depth), voxel)
        if not len(points):
            continue
        pending.append(transform_points(world_to_target @ scene.poses[frame], points).astype(np.float32))
        count += len(points)
        if count >= batch_points:
            parts.append(voxel_subsample(np.vstack(pending), voxel))
            pending, count = [], 0
    if pending:
        parts.append(np.vstack(pending))
    if not parts:
        return np.zeros((0, 3), dtype=np.float32)
    return voxel_subsample(np.vstack(parts), voxel).astype(np.float32)


def select_query_frames(scene: IndoorScene, criteria: ScanNetCriteria) -> list[int]:
    frames = []
    pixels = scene.camera.width * scene.camera.height
    for frame in range(criteria.query_every // 2, scene.num_frames, criteria.query_every):
        if np.count_nonzero(scene.depth(frame)) >= criteria.min_valid * pixels:
            frames.append(frame)
    return frames


def build_scene_pairs(scene: IndoorScene, out: Path, criteria: ScanNetCriteria, split: str) -> list[PairRecord]:
    """Write one scene's map and queries under ``out``; its pair records."""
    queries = select_query_frames(scene, criteria)
    if not queries:
        return []
    excluded = set(queries)
    map_frames = [f for f in range(scene.num_frames) if f not in excluded]
    map_path = out / "maps" / f"{scene.name}.npy"
    if not map_path.is_file():
        write_point_cloud(map_path, fuse_frames(scene, map_frames, criteria.map_voxel, criteria.map_max_depth, np.eye(4)))
    map_points = read_point_cloud(map_path)
    tree = cKDTree(map_points)
    records = []
    for frame in queries:
        query_path = out / "queries" / f"{scene.name}_{frame:06d}.npy"
        if not query_path.is_file():
            write_point_cloud(query_path, voxel_subsample(scene.points(frame), criteria.query_voxel))
        query = read_point_cloud(query_path)
        transform = scene.poses[frame]
        coarse = voxel_subsample(query, criteria.map_voxel)
        distance, _ = tree.query(transform_points(transform, coarse), distance_upper_bound=criteria.overlap_radius)
        extra = {"kind": "scannet", "style": scene.style, "layout": scene.info.get("layout", "real"), "split": split,
                 "map_voxel": criteria.map_voxel, "query_voxel": criteria.query_voxel, "map_start": 0,
                 "n_map": int(len(map_points)), "n_query": int(len(query)), "n_query_voxelised": int(len(coarse))}
        records.append(PairRecord(map=map_path, query=query_path, T=transform,
                                  rho_s=float(spatial_imbalance(map_points, coarse)),
                                  rho_p=float(point_imbalance(map_points, coarse)),
                                  overlap=float(np.mean(np.isfinite(distance))), sequence=scene.name,
                                  query_frame=frame, map_frames=tuple(map_frames), range=scene.num_frames, hop=1,
                                  extra=extra))
    return records


def build_split_settings(kind: str, criteria, root: Path, scenes: list[str]) -> dict:
    # "scenes_root", not "root": uppnet.data.negatives reads "root" as a KITTI root
    return {"builder": kind, "criteria": asdict(criteria), "scenes_root": str(Path(root).resolve()), "scenes": scenes}


def check_settings(folder: Path, settings: dict) -> None:
    """Write ``folder/build.json``, or refuse when it holds other settings."""
    path = folder / "build.json"
    settings = json.loads(json.dumps(settings))
    if path.is_file():
        if json.loads(path.read_text()) != settings:
            raise UppnetError("output was built with other settings; choose another --out", path)
    else:
        write_text_atomic(path, json.dumps(settings, indent=1) + "\n")


def scenes_of(root: Path, split: str, scenes: list[str] | None) -> list[IndoorScene]:
    names = list(scenes) if scenes else split_members(root, split)
    found = [IndoorScene(Path(root) / "scenes" / n) for n in names]
    missing = [s.name for s in found if not (s.folder / "pose").is_dir()]
    if missing:
        raise UppnetError(f"scenes not found: {', '.join(missing[:5])}", Path(root) / "scenes")
    if not found:
        raise UppnetError(f"split '{split}' holds no scenes", Path(root) / "splits.json")
    return found


def build_scannet_split(root: Path, out: Path, split: str, criteria: ScanNetCriteria = ScanNetCriteria(),
                        scenes: list[str] | None = None, progress: bool = True) -> Path:
    """Build ``out/<split>/pairs.jsonl`` (resumable); returns the index path."""
    members = scenes_of(root, split, scenes)
    folder = Path(out) / split
    index = folder / "pairs.jsonl"
    check_settings(folder, build_split_settings("scannet", criteria, root, [s.name for s in members]))
    if index.is_file():
        return index
    for scene in tqdm(members, desc=f"scannet pairs {split}", unit="scene", disable=not progress):
        part = folder / "parts" / f"{scene.name}.jsonl"
        if part.is_file():
            continue
        records = build_scene_pairs(scene, folder, criteria, split)
        write_text_atomic(part, "".join(json.dumps(r.to_json(folder)) + "\n" for r in records))
    text = "".join((folder / "parts" / f"{s.name}.jsonl").read_text() for s in members)
    if not text.strip():
        raise UppnetError(f"no frame of split '{split}' has {criteria.min_valid:.0%} valid pixels", folder)
    write_text_atomic(index, text)
    load_pairs(index)
    return index
