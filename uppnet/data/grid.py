"""The paper's range x hop grid of test splits, with every query turned by a random yaw.

The paper's generalisation figures vary the map's extent (range) and density (hop) on the test
sequences 08-10: ranges 100, 200, 300, 400 at hops 25, 10, 5, 1, plus range 500 / hop 25 (its
ablation and runtime setting). ``build_grid`` builds each cell ``OUT/r<R>_h<H>/`` in two steps:

1. ``test/``: the KITTI-UPP split of the cell (``uppnet.data.kitti_upp.build_split``), upright:
   the simulated sensor drives level with the map, so the ground truth's rotation is a small yaw
   about the map's vertical plus the terrain's pitch and roll.
2. ``test-yaw/``: the same pairs with every query turned about the map's vertical by a yaw drawn
   uniformly in [0, 360) deg. The generator is seeded by (``yaw_seed``, sequence, query frame), so
   a query gets the same turn in every cell and the cells differ only in their maps. The turn is
   applied to the query's own coordinates, about its sensor origin, around the axis that is the
   map's vertical expressed in the query frame (``u = R^T e_z``, R = T's rotation):
   ``q' = A q`` and ``T' = T A^-1``, so ``T' q' = T q`` (the query still lands where it did) and
   ``R' = Rz(-yaw) R`` (the ground truth gains a pure turn about the map's vertical). The turned
   query is written as a KITTI ``.bin`` (x, y, z turned, reflectance kept) under
   ``test-yaw/queries/``; maps are shared with ``test/`` (referenced as ``../test/maps/...``).
   Each line records ``yaw_deg``, ``yaw_seed``, ``yaw_axis`` (u, query frame) and
   ``rho_s_upright``; ``rho_s`` is recomputed on the turned query (the bounding-box volume of the
   axis-aligned box changes with the turn), ``rho_p`` and ``overlap`` do not change.

``plan_grid`` writes ``OUT/plan.json`` first: the number of pairs of every cell of the paper's
grid (one pair per selected query, which depends only on the poses and the hop), so the cost of
the full benchmark can be stated before any cell is built.

Both steps resume: a finished cell is not rebuilt, a turned query already written is kept, and
other settings in an existing folder are refused (``build.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.kitti import KittiSequence, list_sequences
from uppnet.data.kitti_upp import SPLITS, UppCriteria, build_split, select_queries
from uppnet.data.pairs import PairRecord, load_pairs, relative_path
from uppnet_runtime.atomic import write_bytes_atomic, write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.metrics import spatial_imbalance
from uppnet_runtime.subsample import voxel_subsample

# The paper's cells: its Figure "KITTI-UPP with various imbalance factors" (ranges x hops) and
# its ablation / runtime setting (range 500 / hop 25).
GRID_RANGES = (100, 200, 300, 400)
GRID_HOPS = (25, 10, 5, 1)
EXTRA_CELLS = ((500, 25),)
DEFAULT_YAW_SEED = 0
SPLIT = "test"
UPRIGHT_FOLDER = "test"
YAW_FOLDER = "test-yaw"
KITTI_BIN_COLUMNS = 4  # x, y, z, reflectance


@dataclass(frozen=True)
class GridCell:
    """One (range, hop) cell of the grid."""

    range_: int
    hop: int

    @property
    def name(self) -> str:
        return f"r{self.range_}_h{self.hop}"

    def upright_index(self, out: Path) -> Path:
        return Path(out) / self.name / UPRIGHT_FOLDER / "pairs.jsonl"

    def yaw_index(self, out: Path) -> Path:
        return Path(out) / self.name / YAW_FOLDER / "pairs.jsonl"


def paper_cells() -> list[GridCell]:
    """Every cell of the paper's tables: ranges x hops, then range 500 / hop 25."""
    cells = [GridCell(r, h) for r in GRID_RANGES for h in GRID_HOPS]
    return cells + [GridCell(r, h) for r, h in EXTRA_CELLS if GridCell(r, h) not in cells]


def parse_cells(text: str | None) -> list[GridCell]:
    """Cells from ``"all"`` / None (the paper's) or a comma list like ``"300x10,500x25"``."""
    if text is None or text.strip() == "all":
        return paper_cells()
    cells = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        range_, sep, hop = item.partition("x")
        try:
            cell = GridCell(int(range_), int(hop))
        except ValueError:
            raise UppnetError(f"a cell must look like RANGExHOP (e.g. 300x10), got {item!r}") from None
        if not sep or cell.hop < 1 or cell.range_ <= cell.hop:
            raise UppnetError(f"a cell needs 1 <= hop < range, got {item!r}")
        if cell not in cells:
            cells.append(cell)
    if not cells:
        raise UppnetError(f"no cells in {text!r}")
    return cells


def draw_yaw_deg(yaw_seed: int, sequence: str, query_frame: int) -> float:
    """The turn of one query in degrees, uniform in [0, 360), seeded by (seed, sequence, frame)."""
    words = [int(yaw_seed), *(ord(c) for c in str(sequence)), int(query_frame)]
    return float(np.random.default_rng(words).uniform(0.0, 360.0))


def rotation_about(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_deg`` about the unit vector ``axis`` (right hand; Rodrigues)."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    angle = np.deg2rad(angle_deg)
    cross = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * (cross @ cross)


def yaw_turn(T: np.ndarray, yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, T') for a query with ground truth ``T``: A (4, 4) turns the query's coordinates by
    ``yaw_deg`` about the map's vertical through the sensor origin; T' = T A^-1 is the turned
    query's ground truth (``T' @ A @ q == T @ q``)."""
    T = np.asarray(T, dtype=np.float64)
    axis = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    A = np.eye(4)
    A[:3, :3] = rotation_about(axis, yaw_deg)
    T_turned = T @ np.linalg.inv(A)
    return A, T_turned


def _write_turned_scan(source: Path, destination: Path, A: np.ndarray) -> np.ndarray:
    """Write ``source`` (a KITTI .bin) turned by A to ``destination`` (atomic); return xyz (N, 3)."""
    raw = np.fromfile(source, dtype=np.float32)
    if raw.size % KITTI_BIN_COLUMNS:
        raise UppnetError(f"not a KITTI scan: {raw.size} floats is not a multiple of "
                          f"{KITTI_BIN_COLUMNS}", source)
    scan = raw.reshape(-1, KITTI_BIN_COLUMNS).astype(np.float64)
    scan[:, :3] = scan[:, :3] @ A[:3, :3].T + A[:3, 3]
    write_bytes_atomic(destination, scan.astype(np.float32).tobytes())
    return scan[:, :3]


def build_yawed_split(source_index: Path, folder: Path, yaw_seed: int = DEFAULT_YAW_SEED,
                      progress: bool = True) -> Path:
    """``folder/pairs.jsonl``: the pairs of ``source_index`` with every query turned by its seeded
    yaw about the map's vertical (module docstring). Resumable; returns the index path."""
    source_index, folder = Path(source_index).resolve(), Path(folder).resolve()
    index = folder / "pairs.jsonl"
    settings = {"source": relative_path(source_index, folder), "yaw_seed": int(yaw_seed),
                "yaw": "uniform [0, 360) deg about the map's vertical, seeded by "
                       "(yaw_seed, sequence, query_frame)"}
    settings_path = folder / "build.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != settings:
            raise UppnetError("output was built with other settings; choose another folder",
                              settings_path)
        if index.is_file():
            return index
    else:
        write_text_atomic(settings_path, json.dumps(settings, indent=1) + "\n")
    records = load_pairs(source_index, include_negatives=False)
    by_map: dict[Path, list[PairRecord]] = {}
    for record in records:
        by_map.setdefault(record.map, []).append(record)
    turned: dict[int, dict] = {}
    for map_path, group in tqdm(by_map.items(), desc=f"yaw {folder.parent.name}", unit="map",
                                disable=not progress):
        map_points = read_point_cloud(map_path)
        for record in group:
            yaw = draw_yaw_deg(yaw_seed, record.sequence, record.query_frame)
            A, T_turned = yaw_turn(record.T, yaw)
            destination = folder / "queries" / record.query.name
            if destination.is_file():
                points = read_point_cloud(destination).astype(np.float64)
            else:
                points = _write_turned_scan(record.query, destination, A)
            voxel = float(record.extra.get("map_voxel", UppCriteria().map_voxel))
            rho_s = float(spatial_imbalance(map_points, voxel_subsample(points, voxel)))
            extra = {**record.extra, "yaw_deg": yaw, "yaw_seed": int(yaw_seed),
                     "yaw_axis": (record.T[:3, :3].T @ np.array([0.0, 0.0, 1.0])).tolist(),
                     "rho_s_upright": record.rho_s}
            line = PairRecord(map=record.map, query=destination, T=T_turned, rho_s=rho_s,
                              rho_p=record.rho_p, overlap=record.overlap,
                              sequence=record.sequence, query_frame=record.query_frame,
                              map_frames=record.map_frames, range=record.range, hop=record.hop,
                              extra=extra).to_json(folder)
            turned[id(record)] = line
    write_text_atomic(index, "".join(json.dumps(turned[id(r)]) + "\n" for r in records))
    load_pairs(index)
    return index


PLAN_FILE = "plan.json"


def plan_grid(root: Path, out: Path, cells: list[GridCell],
              sequences: list[str] | None = None) -> Path:
    """Write ``out/plan.json``: per cell (the paper's and ``cells``) the pairs each test sequence
    of ``root`` gives (no map is built: a pair per selected query). Returns its path."""
    wanted = list(sequences) if sequences is not None else list(SPLITS[SPLIT])
    present = [s for s in wanted if s in set(list_sequences(Path(root)))]
    if not present:
        raise UppnetError(f"none of the {SPLIT} sequences {wanted} found", Path(root) / "sequences")
    positions = {name: KittiSequence(Path(root), name).positions() for name in present}
    planned = {}
    for cell in list(dict.fromkeys(paper_cells() + list(cells))):
        criteria = UppCriteria(range_=cell.range_, hop=cell.hop)
        counts = {name: len(select_queries(positions[name], criteria)) for name in present}
        planned[cell.name] = {"range": cell.range_, "hop": cell.hop,
                              "pairs": int(sum(counts.values())), "per_sequence": counts}
    path = Path(out) / PLAN_FILE
    text = json.dumps({"sequences": present, "cells": planned}, indent=1) + "\n"
    if not path.is_file() or path.read_text() != text:  # a finished grid is left as it is
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, text)
    return path


def build_grid(root: Path, out: Path, cells: list[GridCell], yaw_seed: int = DEFAULT_YAW_SEED,
               workers: int = 1, sequences: list[str] | None = None,
               progress: bool = True) -> list[Path]:
    """Build every cell's upright and turned test split under ``out`` (module docstring) from the
    KITTI root ``root`` (after ``plan_grid``); returns the turned indexes in the order of
    ``cells``."""
    plan_grid(root, out, cells, sequences)
    indexes = []
    for cell in cells:
        criteria = UppCriteria(range_=cell.range_, hop=cell.hop)
        upright = build_split(Path(root), Path(out) / cell.name, SPLIT, criteria,
                              sequences=sequences, progress=progress, workers=workers)
        indexes.append(build_yawed_split(upright, upright.parent.parent / YAW_FOLDER, yaw_seed,
                                         progress=progress))
        if progress:
            tqdm.write(f"grid {cell.name}: {indexes[-1]}")
    return indexes
