"""Negative pairs: queries that show no place of their map (for the confidence and its false-accept rate).

From a positive KITTI-UPP index (its maps, queries and the KITTI root it was built from),
``build_negatives`` writes ``OUT/pairs.jsonl`` with ``count`` negative pairs of three kinds:

* ``other_sequence``: a query paired with a map of another sequence (another world: no overlap by
  construction, overlap recorded as 0);
* ``far_same_sequence``: a query paired with a map of its own sequence whose every frame is at
  least ``far_distance`` from the query's position; the true relative pose is known, so the overlap
  under it is measured (it must be at most ``max_overlap``) and kept as ``T_reference`` (not a
  registration target: with ~0 overlap, no transform is right);
* ``clutter_points`` / ``clutter_boxes``: a clutter scan of no place at all paired with a random
  map: uniform random points in a cylinder around the sensor, or a world of random boxes on a flat
  ground raycast with the simulated LiDAR. Written to ``OUT/queries/clutter_NNNNNN.bin``.

Every negative line has ``"negative": true``, ``"T": null`` and its ``kind``; maps and queries of
the positive index are referenced, not copied (paths relative to the negatives' index, e.g.
``../val/maps/06_000000.npy``). Seeded; a finished index is never rebuilt (``build.json`` holds the
settings, other settings into the same folder are refused) and clutter scans already written are
kept, so an interrupted run resumes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.kitti import KittiSequence, write_scan
from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample

KINDS = ("other_sequence", "far_same_sequence", "clutter")
NEGATIVE_STREAM = 0x4E6  # second seed word of the negatives' random stream


@dataclass(frozen=True)
class NegativeConfig:
    """count: negatives to write; seed: their random stream; shares: fraction of other_sequence,
    far_same_sequence and clutter negatives (a kind without candidates passes its share on, in
    that order, clutter last: it always has candidates); far_distance: metres from the query to
    the nearest frame of a far map; max_overlap: largest overlap (under the true pose) a far
    negative may have; overlap_radius: metres for that overlap (as KITTI-UPP's); clutter_points:
    point-count range of a random-point clutter scan; clutter_radius / clutter_height: its cylinder
    (m, z from -sensor height); clutter_boxes: box-count range of a box clutter world;
    clutter_box_size / clutter_box_height: their footprint side and height ranges (m);
    clutter_clearance: boxes keep this far from the sensor (m); clutter_sensor: the LiDAR that scans
    the box world; sensor_height: metres above its ground."""

    count: int = 100
    seed: int = 0
    shares: tuple[float, float, float] = (0.4, 0.4, 0.2)
    far_distance: float = 150.0
    max_overlap: float = 0.02
    overlap_radius: float = 1.0
    clutter_points: tuple[int, int] = (20_000, 120_000)
    clutter_radius: float = 60.0
    clutter_height: float = 6.0
    clutter_boxes: tuple[int, int] = (15, 60)
    clutter_box_size: tuple[float, float] = (1.0, 14.0)
    clutter_box_height: tuple[float, float] = (0.5, 20.0)
    clutter_clearance: float = 5.0
    clutter_sensor: str = "hdl64"
    sensor_height: float = 1.73

    def __post_init__(self) -> None:
        if self.count < 1:
            raise UppnetError(f"negatives: --count must be >= 1, got {self.count}")
        if len(self.shares) != len(KINDS) or min(self.shares) < 0 or sum(self.shares) <= 0:
            raise UppnetError(f"negatives: shares must be {len(KINDS)} non-negative numbers, got {self.shares}")

    def quotas(self) -> list[int]:
        """Negatives wanted of each kind (KINDS order), summing to ``count``."""
        shares = np.asarray(self.shares, dtype=np.float64) / sum(self.shares)
        quotas = np.floor(shares * self.count).astype(int)
        quotas[np.argmax(shares)] += self.count - quotas.sum()
        return [int(q) for q in quotas]


def random_point_clutter(rng: np.random.Generator, config: NegativeConfig) -> np.ndarray:
    """Uniform random points in a cylinder around the sensor: (n,4) float32 x, y, z, reflectance,
    n drawn from ``config.clutter_points``."""
    n = int(rng.integers(config.clutter_points[0], config.clutter_points[1] + 1))
    radius = config.clutter_radius * np.sqrt(rng.random(n))
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    z = rng.uniform(-config.sensor_height, config.clutter_height - config.sensor_height, n)
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle), z, rng.random(n)]).astype(np.float32)


def box_clutter(rng: np.random.Generator, config: NegativeConfig) -> np.ndarray:
    """A LiDAR scan of a world of random boxes on flat ground: (n,4) float32 in the sensor frame."""
    import open3d as o3d

    from uppnet.data.lidar import get_sensor, simulate_scan
    from uppnet.data.materials import Material
    from uppnet.data.meshes import MeshBuilder, boxes, height_grid

    extent = config.clutter_radius * 1.5
    builder = MeshBuilder()
    builder.add(height_grid((-extent, extent), (-extent, extent), extent / 8.0, lambda x, y: np.zeros_like(x)),
                Material.TERRAIN)
    n = int(rng.integers(config.clutter_boxes[0], config.clutter_boxes[1] + 1))
    radius = rng.uniform(config.clutter_clearance + config.clutter_box_size[1] / 2.0, config.clutter_radius, n)
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    centers = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    heights = rng.uniform(*config.clutter_box_height, n)
    builder.add(boxes(centers, rng.uniform(*config.clutter_box_size, (n, 2)),
                      np.column_stack([np.full(n, -0.1), heights]), rng.uniform(0.0, np.pi, n)), Material.FACADE)
    vertices, triangles, materials = builder.build()
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices)
    mesh.triangle.indices = o3d.core.Tensor(triangles)
    scene.add_triangles(mesh)
    pose = np.eye(4)
    pose[2, 3] = config.sensor_height
    return simulate_scan(scene, materials, get_sensor(config.clutter_sensor), pose, rng, threads=1)


def _imbalance(map_points: np.ndarray, query_points: np.ndarray, voxel: float) -> dict:
    """rho_s, rho_p and counts of a map (N,3) and a query (M,3) voxelised at ``voxel``."""
    query = voxel_subsample(query_points, voxel)
    return {"rho_s": float(spatial_imbalance(map_points, query)), "rho_p": float(point_imbalance(map_points, query)),
            "n_map": int(len(map_points)), "n_query": int(len(query_points)), "n_query_voxelised": int(len(query))}


def overlap_under(map_tree: cKDTree, query_points: np.ndarray, transform: np.ndarray, voxel: float,
                  radius: float) -> float:
    """Fraction of the query (M,3), voxelised at ``voxel`` and moved by ``transform`` (4,4), that
    has a map point within ``radius`` (KITTI-UPP's overlap)."""
    query = voxel_subsample(query_points, voxel)
    distance, _ = map_tree.query(transform_points(transform, query), distance_upper_bound=radius)
    return float(np.mean(np.isfinite(distance)))


def _negative(map_record: PairRecord, query: Path, sequence: str, query_frame: int, kind: str,
              map_points: np.ndarray, query_points: np.ndarray, overlap: float, extra: dict) -> PairRecord:
    voxel = float(map_record.extra.get("map_voxel", 0.2))
    stats = _imbalance(map_points, query_points, voxel)
    info = {"kind": kind, "map_sequence": map_record.sequence, "map_start": map_record.extra.get("map_start"),
            "map_voxel": voxel, **{k: stats[k] for k in ("n_map", "n_query", "n_query_voxelised")}, **extra}
    return PairRecord(map=map_record.map, query=query, T=None, rho_s=stats["rho_s"], rho_p=stats["rho_p"],
                      overlap=overlap, sequence=sequence, query_frame=query_frame,
                      map_frames=map_record.map_frames, range=map_record.range, hop=map_record.hop,
                      extra=info, negative=True)


class _MapCache:
    """The last map loaded (points and KD-tree): negatives are visited grouped by map."""

    def __init__(self) -> None:
        self.path: Path | None = None

    def get(self, record: PairRecord) -> tuple[np.ndarray, cKDTree]:
        if self.path != record.map:
            self.points = read_point_cloud(record.map)
            self.tree = cKDTree(self.points)
            self.path = record.map
        return self.points, self.tree


def _unique_maps(records: list[PairRecord]) -> list[PairRecord]:
    """One record per map file (the first), in index order."""
    seen, out = set(), []
    for record in records:
        if record.map not in seen:
            seen.add(record.map)
            out.append(record)
    return out


def _other_sequence(rng: np.random.Generator, records: list[PairRecord], maps: list[PairRecord], wanted: int,
                    cache: _MapCache, progress: bool) -> list[PairRecord]:
    candidates = [(q, m) for q in range(len(records)) for m in range(len(maps))
                  if maps[m].sequence != records[q].sequence]
    if not candidates:
        return []
    chosen = [candidates[i] for i in rng.permutation(len(candidates))[:wanted]]
    out = []
    for q, m in tqdm(sorted(chosen, key=lambda c: c[1]), desc="negatives: other sequence", unit="pair",
                     disable=not progress):
        map_points, _ = cache.get(maps[m])
        query = records[q]
        out.append(_negative(maps[m], query.query, query.sequence, query.query_frame, KINDS[0], map_points,
                             query.load_query(), 0.0, {}))
    return out


def _sequence_in(roots: list[Path], name: str) -> KittiSequence | None:
    """Sequence ``name`` of the first root that has its poses."""
    for root in roots:
        if (root / "poses" / f"{name}.txt").is_file():
            return KittiSequence(root, name)
    return None


def _far_same_sequence(rng: np.random.Generator, records: list[PairRecord], maps: list[PairRecord], wanted: int,
                       roots: list[Path], config: NegativeConfig, cache: _MapCache,
                       progress: bool) -> list[PairRecord]:
    if not roots or wanted == 0:
        return []
    sequences = {name: _sequence_in(roots, name) for name in sorted({r.sequence for r in records})}
    records = [r for r in records if sequences[r.sequence] is not None]
    candidates = []
    for q, query in enumerate(records):
        poses = sequences[query.sequence].velodyne_poses
        for m, map_record in enumerate(maps):
            if map_record.sequence != query.sequence:
                continue
            gap = np.linalg.norm(poses[list(map_record.map_frames), :3, 3] - poses[query.query_frame, :3, 3], axis=1)
            if gap.min() >= config.far_distance:
                candidates.append((q, m, float(gap.min())))
    out = []
    order = [candidates[i] for i in rng.permutation(len(candidates))]
    bar = tqdm(total=wanted, desc="negatives: far, same sequence", unit="pair", disable=not progress)
    for start in range(0, len(order), max(wanted, 1)):
        # verify in batches grouped by map (few map loads) until enough pass
        for q, m, gap in sorted(order[start:start + max(wanted, 1)], key=lambda c: c[1]):
            if len(out) >= wanted:
                break
            query, map_record = records[q], maps[m]
            poses = sequences[query.sequence].velodyne_poses
            reference = np.linalg.inv(poses[map_record.extra.get("map_start", map_record.map_frames[0])]) \
                @ poses[query.query_frame]
            map_points, tree = cache.get(map_record)
            query_points = query.load_query()
            overlap = overlap_under(tree, query_points, reference, float(map_record.extra.get("map_voxel", 0.2)),
                                    config.overlap_radius)
            if overlap > config.max_overlap:
                continue
            out.append(_negative(map_record, query.query, query.sequence, query.query_frame, KINDS[1], map_points,
                                 query_points, overlap,
                                 {"T_reference": [[float(v) for v in row] for row in reference],
                                  "min_distance": round(gap, 3)}))
            bar.update(1)
        if len(out) >= wanted:
            break
    bar.close()
    return out


def _clutter(rng: np.random.Generator, maps: list[PairRecord], wanted: int, start_id: int, out_folder: Path,
             config: NegativeConfig, cache: _MapCache, progress: bool) -> list[PairRecord]:
    plan = [(start_id + i, int(rng.integers(len(maps))), int(rng.integers(2 ** 31))) for i in range(wanted)]
    out = []
    for clutter_id, m, clutter_seed in tqdm(sorted(plan, key=lambda p: p[1]), desc="negatives: clutter",
                                            unit="scan", disable=not progress):
        kind = "clutter_points" if clutter_id % 2 == 0 else "clutter_boxes"
        path = out_folder / "queries" / f"clutter_{clutter_id:06d}.bin"
        if not path.is_file():
            scan_rng = np.random.default_rng([config.seed, NEGATIVE_STREAM, clutter_seed])
            scan = random_point_clutter(scan_rng, config) if kind == "clutter_points" else box_clutter(scan_rng, config)
            write_scan(path, scan)
        map_points, _ = cache.get(maps[m])
        out.append(_negative(maps[m], path, "clutter", -1, kind, map_points, read_point_cloud(path), 0.0,
                             {"clutter_id": clutter_id}))
    return out


def _index_roots(index: Path) -> list[Path]:
    """The KITTI roots recorded beside the index (build.json of a KITTI-UPP split, merge.json of a
    merged index) that still exist."""
    from uppnet.data.pairs import MERGE_FILE

    build, merge = index.parent / "build.json", index.parent / MERGE_FILE
    if merge.is_file():
        roots = json.loads(merge.read_text()).get("roots", [])
    elif build.is_file():
        roots = [json.loads(build.read_text()).get("root")]
    else:
        roots = []
    return [Path(r) for r in roots if r and Path(r).is_dir()]


def build_negatives(index: str | Path, out: str | Path, config: NegativeConfig = NegativeConfig(),
                    root: str | Path | list | None = None, progress: bool = True) -> Path:
    """Write ``out/pairs.jsonl`` with ``config.count`` negatives for the positive ``index``.

    root: the KITTI root(s) of the index (poses of the far same-sequence negatives; a sequence is
    taken from the first root that has it); default the ones recorded beside the index
    (build.json, or merge.json of ``merge_indexes``); without any, far negatives pass their share
    on. Returns the negatives' index path.
    """
    index, out = Path(index).resolve(), Path(out).resolve()
    records = load_pairs(index, include_negatives=False)
    if root is None:
        roots = _index_roots(index)
    else:
        roots = [Path(r).resolve() for r in (root if isinstance(root, (list, tuple)) else [root])]
    for r in roots:
        if not (r / "poses").is_dir():
            raise UppnetError("not a KITTI root (no poses folder) for the far negatives", r)
    settings = {"index": str(index), "roots": [str(r) for r in roots],
                "config": json.loads(json.dumps(asdict(config)))}
    target, settings_path = out / "pairs.jsonl", out / "build.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != settings:
            raise UppnetError("negatives were built with other settings; choose another --out", settings_path)
        if target.is_file():
            return target
    else:
        write_text_atomic(settings_path, json.dumps(settings, indent=1) + "\n")
    rng = np.random.default_rng([config.seed, NEGATIVE_STREAM])
    maps = _unique_maps(records)
    cache = _MapCache()
    quota_other, quota_far, _ = config.quotas()
    negatives = _other_sequence(rng, records, maps, quota_other, cache, progress)
    negatives += _far_same_sequence(rng, records, maps, quota_far + quota_other - len(negatives), roots, config,
                                    cache, progress)
    short = config.count - len(negatives)
    for kind, quota, got in ((KINDS[0], quota_other, sum(r.extra["kind"] == KINDS[0] for r in negatives)),
                             (KINDS[1], quota_far, sum(r.extra["kind"] == KINDS[1] for r in negatives))):
        if got < quota:
            tqdm.write(f"negatives: only {got} of {quota} {kind} candidates in {index}; the other kinds fill in")
    negatives += _clutter(rng, maps, short, 0, out, config, cache, progress)
    write_text_atomic(target, "".join(json.dumps(r.to_json(out)) + "\n" for r in negatives))
    load_pairs(target)
    return target
