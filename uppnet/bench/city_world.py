"""One simulated city for the city benchmark: a survey map of a whole world and query scans.

The world is one ``uppnet.data.world`` mesh of ``blocks`` street blocks (130 m each), so the
map is one place, not tiles of separate maps. A survey drive covers the road graph (a walk that
takes an untravelled road at every junction where one is left, otherwise the shortest way to the
nearest junction that still has one); every ``survey_hop``-th frame is simulated and fused into
the map (voxel ``map_voxel``), like the KITTI-UPP maps aggregate every hop-th frame. Queries are
single raw scans from frames ``survey_hop // 2`` off the survey frames (never in the map), spread
evenly along the drive. Everything is in world coordinates: a query's ground truth is its sensor
pose (scan -> map).

Written under ``out``: ``map.npy`` (N, 3) float32, ``queries/qNNN.npy`` (Q_i, 3) float32 and
``city.json`` (settings, world statistics, map area, drive length, per query the file and the
4 x 4 ground truth). ``make_city`` reuses a folder whose ``city.json`` has the same settings.
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import write_text_atomic

CITY_FILE = "city.json"


@dataclass(frozen=True)
class CityConfig:
    """blocks: world size in 130 m street blocks (NX, NY). seed: world and drive seed.
    survey_hop: metres (frames of 1 m) between the fused survey scans. map_voxel: voxel of the
    stored map (m). queries: query scans to draw. min_query_gap: least distance between two
    queries (m). sensor: the simulated LiDAR."""

    blocks: tuple[int, int] = (4, 4)
    seed: int = 0
    survey_hop: int = 10
    map_voxel: float = 0.5
    queries: int = 8
    min_query_gap: float = 40.0
    sensor: str = "hdl64"


def covering_route(nodes: np.ndarray, edges: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A node walk that travels every road at least once.

    nodes: (K, 2) junction positions; edges: (E, 2) node pairs. Returns (R,) int64 node indices:
    at a junction an untravelled road is taken when one is left (chosen at random), otherwise the
    walk goes by breadth-first search to the nearest junction that has one.
    """
    adjacency: dict[int, list[int]] = {}
    for a, b in edges:
        adjacency.setdefault(int(a), []).append(int(b))
        adjacency.setdefault(int(b), []).append(int(a))
    untravelled = {frozenset((int(a), int(b))) for a, b in edges}
    here = int(rng.integers(len(nodes)))
    while here not in adjacency:
        here = int(rng.integers(len(nodes)))
    route = [here]
    while untravelled:
        options = [n for n in adjacency[here] if frozenset((here, n)) in untravelled]
        if options:
            step = options[int(rng.integers(len(options)))]
            untravelled.discard(frozenset((here, step)))
            route.append(step)
            here = step
            continue
        previous = {here: here}
        queue, target = deque([here]), None
        while queue and target is None:
            node = queue.popleft()
            for n in adjacency[node]:
                if n in previous:
                    continue
                previous[n] = node
                if any(frozenset((n, m)) in untravelled for m in adjacency[n]):
                    target = n
                    break
                queue.append(n)
        if target is None:
            break
        path = [target]
        while path[-1] != here:
            path.append(previous[path[-1]])
        route.extend(path[-2::-1])
        here = target
    return np.asarray(route, dtype=np.int64)


def _query_frames(frames: int, hop: int, poses: np.ndarray, count: int, gap: float) -> list[int]:
    """Frames hop/2 off the survey frames, evenly spaced over the drive, ``gap`` m apart."""
    candidates = np.arange(hop // 2, frames, hop)
    chosen: list[int] = []
    for frame in candidates[np.linspace(0, len(candidates) - 1, 4 * count).astype(int)]:
        position = poses[frame, :2, 3]
        if all(np.linalg.norm(position - poses[c, :2, 3]) >= gap for c in chosen):
            chosen.append(int(frame))
    step = max(1, len(chosen) // count)
    return chosen[::step][:count]


def make_city(out: str | Path, config: CityConfig = CityConfig(), progress: bool = True) -> dict:
    """Build (or reuse) the city of ``config`` under ``out``; returns the ``city.json`` record."""
    from tqdm import tqdm

    from uppnet.data.aggregate import aggregate_scans
    from uppnet.data.lidar import get_sensor, simulate_scan
    from uppnet.data.styles import world_config
    from uppnet.data.trajectory import DriveConfig, lane_path, sensor_poses
    from uppnet.data.world import build_world

    out = Path(out)
    settings = {key: (list(value) if isinstance(value, tuple) else value)
                for key, value in asdict(config).items()}
    record_path = out / CITY_FILE
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        if record.get("settings") == settings:
            return record
    started = time.perf_counter()
    world = build_world(world_config("urban", tuple(config.blocks), seed=config.seed))
    rng = np.random.default_rng([config.seed, 13])
    route = covering_route(world.roads.nodes, world.roads.edges, rng)
    drive_config = DriveConfig()
    path = lane_path(world.roads, route, drive_config)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    frames = int(length / drive_config.step) - 20
    poses = sensor_poses(path, world.terrain, frames, rng, drive_config)
    sensor = get_sensor(config.sensor)
    survey = list(range(0, frames, config.survey_hop))

    def scans():
        for frame in tqdm(survey, desc=f"survey {config.blocks[0]}x{config.blocks[1]}",
                          unit="scan", disable=not progress):
            scan_rng = np.random.default_rng([config.seed, frame])
            yield simulate_scan(world.scene, world.materials, sensor, poses[frame], scan_rng, 1)

    map_points, _ = aggregate_scans(scans(), (poses[f] for f in survey), config.map_voxel)
    (out / "queries").mkdir(parents=True, exist_ok=True)
    np.save(out / "map.npy", np.asarray(map_points, dtype=np.float32))
    queries = []
    for number, frame in enumerate(_query_frames(frames, config.survey_hop, poses,
                                                 config.queries, config.min_query_gap)):
        scan_rng = np.random.default_rng([config.seed, frame, 1])
        scan = simulate_scan(world.scene, world.materials, sensor, poses[frame], scan_rng, 1)
        name = f"queries/q{number:03d}.npy"
        np.save(out / name, scan[:, :3].astype(np.float32))
        queries.append({"file": name, "frame": frame, "T": poses[frame].tolist()})
    low, high = map_points[:, :2].min(axis=0), map_points[:, :2].max(axis=0)
    record = {"settings": settings, "world_counts": world.counts, "drive_length_m": length,
              "survey_scans": len(survey), "map_points": int(map_points.shape[0]),
              "map_bbox_xy": [low.tolist(), high.tolist()],
              "map_area_km2": float(np.prod(high - low)) / 1e6,
              "build_seconds": time.perf_counter() - started, "queries": queries}
    write_text_atomic(record_path, json.dumps(record, indent=1) + "\n")
    return record
