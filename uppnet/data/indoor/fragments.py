"""3DMatch-style fragments and their 3DMatch / 3DLoMatch pairs.

For each scene of a split, frames [k F, (k+1) F) (F = ``frames_per_fragment``, 50 as in 3DMatch)
are back-projected (up to ``max_depth``), moved into the camera frame of the fragment's first
frame and fused as voxel centroids at ``voxel``: ``fragments/SCENE/cloud_bin_K.npy`` (3DMatch's
names, stored as .npy: the project's PLY reader takes seconds for a cloud this size; a last block
of fewer than F frames is left out). Every pair of fragments i < j of a scene
is measured under its ground truth T = P_i^-1 P_j (P: first camera-to-world; ``map ~= T @
query``, map = fragment i, query = fragment j) with 3DMatch's overlap, as Predator computed it for
3DLoMatch: both fragments voxelised at ``overlap_voxel`` (2.5 cm), the share of each one's points
that have a point of the other within ``overlap_radius`` (3.75 cm), the larger of the two shares.
Pairs above ``match_overlap`` (0.3) go to ``3dmatch/pairs.jsonl``, those in (``lo_overlap``,
``match_overlap``] (0.1-0.3) to ``3dlomatch/pairs.jsonl``, the rest nowhere.

Lines: ``kind`` "3dmatch" or "3dlomatch", ``overlap`` (the 3DMatch overlap), ``overlap_map_share``
and ``overlap_query_share``, ``map_fragment`` / ``query_fragment``, the scene's ``style`` and
``layout``, ``split``, ``map_voxel`` (= ``voxel``); ``sequence`` is the scene, ``query_frame`` the
query fragment's first frame, ``map_frames`` the map fragment's frames, ``range`` F, ``hop`` 1.
Resumable like the other builders (``parts/SCENE.jsonl``, ``build.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.indoor.scenes import IndoorScene
from uppnet.data.indoor.unbalanced import build_split_settings, check_settings, fuse_frames, scenes_of
from uppnet.data.pairs import PairRecord, load_pairs, parse_pair
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud, write_point_cloud
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample

KINDS = ("3dmatch", "3dlomatch")


@dataclass(frozen=True)
class FragmentCriteria:
    """Settings of the fragments and their pairs (see the module docstring; lengths in metres)."""

    frames_per_fragment: int = 50
    voxel: float = 0.015
    max_depth: float = 4.0
    overlap_voxel: float = 0.025
    overlap_radius: float = 0.0375
    match_overlap: float = 0.3
    lo_overlap: float = 0.1
    min_points: int = 2000

    def __post_init__(self) -> None:
        if self.frames_per_fragment < 1:
            raise UppnetError(f"--frames-per-fragment must be >= 1, got {self.frames_per_fragment}")
        if min(self.voxel, self.max_depth, self.overlap_voxel, self.overlap_radius) <= 0:
            raise UppnetError("voxels, the depth limit and the overlap radius must be positive")
        if not 0.0 <= self.lo_overlap < self.match_overlap < 1.0:
            raise UppnetError(f"need 0 <= lo overlap < match overlap < 1, got {self.lo_overlap}, {self.match_overlap}")


def overlap_ratio(map_points: np.ndarray, query_points: np.ndarray, transform: np.ndarray, voxel: float = 0.025,
                  radius: float = 0.0375) -> tuple[float, float, float]:
    """3DMatch's overlap of a pair (see the module docstring): (overlap, map share, query share)."""
    a = voxel_subsample(map_points, voxel)
    b = transform_points(transform, voxel_subsample(query_points, voxel))
    if not len(a) or not len(b):
        return 0.0, 0.0, 0.0
    from_b, _ = cKDTree(a).query(b, distance_upper_bound=radius)
    from_a, _ = cKDTree(b).query(a, distance_upper_bound=radius)
    share_b, share_a = float(np.mean(np.isfinite(from_b))), float(np.mean(np.isfinite(from_a)))
    return max(share_a, share_b), share_a, share_b


def overlap_kind(overlap: float, criteria: FragmentCriteria = FragmentCriteria()) -> str | None:
    """"3dmatch" above ``match_overlap``, "3dlomatch" in (lo, match], else None."""
    if overlap > criteria.match_overlap:
        return "3dmatch"
    if overlap > criteria.lo_overlap:
        return "3dlomatch"
    return None


def write_fragments(scene: IndoorScene, out: Path, criteria: FragmentCriteria) -> list[tuple[int, Path, list[int]]]:
    """The scene's fragments (index, path, frames), written when missing; fragments with fewer than
    ``min_points`` points are left out."""
    f = criteria.frames_per_fragment
    out_list = []
    for k in range(scene.num_frames // f):
        frames = list(range(k * f, (k + 1) * f))
        path = out / "fragments" / scene.name / f"cloud_bin_{k}.npy"
        if not path.is_file():
            points = fuse_frames(scene, frames, criteria.voxel, criteria.max_depth, np.linalg.inv(scene.poses[frames[0]]))
            write_point_cloud(path, points if len(points) else np.zeros((0, 3), dtype=np.float32))
        out_list.append((k, path, frames))
    return out_list


def build_scene_fragment_pairs(scene: IndoorScene, out: Path, criteria: FragmentCriteria, split: str) -> list[PairRecord]:
    fragments = write_fragments(scene, out, criteria)
    clouds = {k: read_point_cloud(path) for k, path, _ in fragments}
    fragments = [fr for fr in fragments if len(clouds[fr[0]]) >= criteria.min_points]
    records = []
    for a in range(len(fragments)):
        for b in range(a + 1, len(fragments)):
            (i, path_i, frames_i), (j, path_j, frames_j) = fragments[a], fragments[b]
            transform = np.linalg.inv(scene.poses[frames_i[0]]) @ scene.poses[frames_j[0]]
            overlap, share_map, share_query = overlap_ratio(clouds[i], clouds[j], transform, criteria.overlap_voxel,
                                                            criteria.overlap_radius)
            kind = overlap_kind(overlap, criteria)
            if kind is None:
                continue
            coarse_map = voxel_subsample(clouds[i], criteria.overlap_voxel)
            coarse_query = voxel_subsample(clouds[j], criteria.overlap_voxel)
            extra = {"kind": kind, "style": scene.style, "layout": scene.info.get("layout", "real"), "split": split,
                     "overlap_map_share": share_map, "overlap_query_share": share_query, "map_fragment": i,
                     "query_fragment": j, "map_voxel": criteria.voxel, "map_start": frames_i[0],
                     "n_map": int(len(clouds[i])), "n_query": int(len(clouds[j]))}
            records.append(PairRecord(map=path_i, query=path_j, T=transform,
                                      rho_s=float(spatial_imbalance(coarse_map, coarse_query)),
                                      rho_p=float(point_imbalance(coarse_map, coarse_query)), overlap=overlap,
                                      sequence=scene.name, query_frame=frames_j[0], map_frames=tuple(frames_i),
                                      range=criteria.frames_per_fragment, hop=1, extra=extra))
    return records


def build_fragment_split(root: Path, out: Path, split: str, criteria: FragmentCriteria = FragmentCriteria(),
                         scenes: list[str] | None = None, progress: bool = True) -> dict[str, Path]:
    """Build ``out/<split>/3dmatch/pairs.jsonl`` and ``.../3dlomatch/pairs.jsonl`` (resumable);
    returns {kind: index path} for the kinds that got pairs."""
    members = scenes_of(root, split, scenes)
    folder = Path(out) / split
    check_settings(folder, build_split_settings("fragments", criteria, root, [s.name for s in members]))
    indexes = {kind: folder / kind / "pairs.jsonl" for kind in KINDS}
    done = folder / "parts" / "done.json"
    if not done.is_file():
        for scene in tqdm(members, desc=f"fragments {split}", unit="scene", disable=not progress):
            part = folder / "parts" / f"{scene.name}.jsonl"
            if part.is_file():
                continue
            records = build_scene_fragment_pairs(scene, folder, criteria, split)
            write_text_atomic(part, "".join(json.dumps(r.to_json(folder)) + "\n" for r in records))
        lines = [json.loads(line) for s in members for line in (folder / "parts" / f"{s.name}.jsonl").read_text().splitlines()
                 if line.strip()]
        if not lines:
            raise UppnetError(f"no fragment pair of split '{split}' overlaps more than {criteria.lo_overlap:.0%}", folder)
        for kind, index in indexes.items():
            records = [parse_pair(line, folder, f"{kind} line", folder / "parts") for line in lines if line["kind"] == kind]
            if records:
                write_text_atomic(index, "".join(json.dumps(r.to_json(index.parent)) + "\n" for r in records))
                load_pairs(index)
        write_text_atomic(done, json.dumps({k: sum(line["kind"] == k for line in lines) for k in KINDS}) + "\n")
    return {kind: index for kind, index in indexes.items() if index.is_file()}
